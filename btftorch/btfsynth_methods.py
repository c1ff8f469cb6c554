"""The BTF synthesis methods: images of the material for wanted (light, view) configurations.

For each target configuration C1 (the paper's step 4, after Liu, Yu & Shum 2001):

1. **References**: the k captured samples nearest C1. Isotropic materials use the paper's
   distance dist_iso (:func:`btftorch.geometry.dist_iso`: the minimum over rotations r about
   the normal, and over mirroring); anisotropic ones the plain 4D distance, no rotation.
2. **Warp**: rectified samples (CONVENTIONS: pixel = texel) only need I1 -> I2, the rotation
   by r about the normal (and the mirror in the x-z plane when flagged), done with kornia on
   the periodic tiling so that no border enters. Outputs are rectified too, so the last
   re-projection for a camera view is the identity.
3. **Template and copying**: the gray template of the height map for C1 (the renderer, with
   shadows, the fitted lobe and the gray of the recovered albedo when known), and blocks of the
   warped colour reference copied where its gray version matches the template best
   (:func:`btftorch.blockcopy.block_copy`).
4. **Blending**: the k results weighted by distance, continuously (:func:`blend_weights`).

Baselines of the same group: ``nearest`` (the warped nearest sample), ``blend`` (the
weighted warped references, no template) and ``render`` (the recovered height and albedo
rendered with the fitted BRDF); and the methods that register the samples through the
recovered geometry, ``transfer``, ``residual`` and their mean ``hybrid``
(:mod:`btftorch.transfer`). Which method a job uses is chosen in :mod:`btftorch.btfsynth`
(the stage).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator

import torch

from .blockcopy import block_copy, to_gray
from .brdf import Brdf
from .errors import BtfInputError
from .geometry import config_directions
from .interreflection import Bounce
from .metrics import normals_from_height
from .photometric import near_light_ratio, raised
from .progress import Progress
from .references import References, canonical_configs, check_coverage, check_targets, reference_set, warp_reference
from .render import SHADOW_METHODS, RenderResult, ShadowFields, render
from .transfer import KRIGING_NOISE, choose_nugget, coverage_of, residual, samples, transfer, transfer_weights

__all__ = [
    "METHODS",
    "MODELLED",
    "MODES",
    "NEEDS_HEIGHT",
    "REGISTERED",
    "SHADINGS",
    "shade_by_template",
    "synthesize_btf",
]

log = logging.getLogger(__name__)

METHODS = ("blockcopy", "nearest", "blend", "render", "transfer", "residual", "hybrid")
#: The methods that register the captured samples through the recovered geometry.
REGISTERED = ("transfer", "residual", "hybrid")
#: The methods whose images are renders of the recovery (height, albedo, lobe), alone or with
#: the registered samples.
MODELLED = ("render", *REGISTERED)
#: The methods that make the BTF at the height map's size: block copying (its template) and
#: the modelled ones.
NEEDS_HEIGHT = ("blockcopy", *MODELLED)
MODES = ("reconstruct", "synthesize")
SHADINGS = ("template", "reference")


def shade_by_template(
    copied: torch.Tensor, template: torch.Tensor, *, specular: torch.Tensor | None = None, floor: float = 1e-3
) -> torch.Tensor:
    """Copied colour blocks (C, H, W) given the template's shading (1, H, W): each pixel keeps
    its chromaticity (colour over gray) and takes the template's gray value.

    Copying verbatim keeps the shading of the reference's own light and view; where that is
    far from the target (sparse samples), this is the render's shading with copied detail.
    specular (1, H, W): the template's glossy part, which is white (the lobe has no albedo):
    only the rest takes the copy's colour. Pixels darker than ``floor`` in the copy have no
    chromaticity to keep and take the template's value in every channel.

    >>> out = shade_by_template(torch.tensor([[[0.2]], [[0.1]], [[0.1]]]), torch.tensor([[[0.5]]]))
    >>> [round(v, 4) for v in out.flatten().tolist()], round(float(to_gray(out)), 4)
    ([0.8247, 0.4123, 0.4123], 0.5)
    """
    gray = to_gray(copied)
    chroma = torch.where(gray > floor, copied / gray.clamp_min(floor), torch.ones_like(copied))
    if specular is None:
        return chroma * template
    return chroma * (template - specular) + specular


def synthesize_btf(
    targets: torch.Tensor,
    images: torch.Tensor,
    configs: torch.Tensor,
    *,
    height: torch.Tensor | None = None,
    albedo: torch.Tensor | None = None,
    brdf: Brdf = Brdf(),
    normals: torch.Tensor | None = None,
    method: str = "blockcopy",
    mode: str = "reconstruct",
    k: int = 3,
    isotropic: bool = True,
    rotate: bool | None = None,
    economy: bool = False,
    periodic: bool = True,
    block_sizes: tuple[int, ...] = (16, 8, 4),
    search_radius: int | None = 16,
    align: str = "meanstd",
    shading: str = "template",
    max_distance: float = 0.5,
    batch: int = 8,
    write: Callable[[torch.Tensor, torch.Tensor], None] | None = None,
    progress: bool = False,
    shadow_method: str = "auto",
    planned: torch.Tensor | None = None,
    interreflection: float = 0.0,
    light_distance: float = math.inf,
    response: float = 1.0,
) -> tuple[torch.Tensor, References, list[str]]:
    """BTF images (M, C, H, W) at targets (M, 4) radians from rectified samples.

    images (N, C, H', W') with configs (N, 4) radians; height (H, W) texels (for the template,
    and for the :data:`MODELLED` methods with albedo (C, H, W)); brdf: the material's
    fitted lobe, used by the template and the render; normals (3, H, W): per-pixel normals
    that shade the template and the render in place of the height's (the height still casts
    the shadows). Methods: "blockcopy" (the paper), "nearest", "blend", "render", "transfer"
    (the samples registered through the recovered geometry, :mod:`btftorch.transfer`; its
    references are never rotated: registration needs the same surface point), "residual"
    (the render plus the registered samples' residuals, kriged over all of them:
    :func:`btftorch.transfer.residual`), "hybrid" (the mean of the two).

    mode: "reconstruct" (the captured surface: height and samples the same size, H' = H) or
    "synthesize" (a new surface, any size; blockcopy and render only; blocks are searched
    over the whole reference, search_radius is not used).
    isotropic and rotate: references are rotated (and mirrored) to the target when
    ``rotate`` (None: when isotropic); rotating anisotropic samples is an error.
    economy (isotropic only): synthesize each distinct (theta_l, theta_v, |phi_l - phi_v|)
    once and rotate the result to the other azimuths (:func:`canonical_configs`); the
    images are then rotated copies, equal in statistics but not texel for texel.
    shading: what a copied block's gray value comes from: "reference" (verbatim, the paper)
    or "template" (:func:`shade_by_template`; without an albedo the white template is
    scaled to the copy's mean gray).
    periodic: the surface tiles (warps, the template's and render's boundary, and block
    matching wrap); otherwise borders reflect or clamp.
    write: called as write(indices (b,), images (b, C, H, W)) for every batch as it is made;
    the images are then not kept (the returned tensor is empty): memory stays bounded for
    large BTFs (under the economy by the canonical images, which the rotations read).
    shadow_method: the renders' of the targets (:func:`btftorch.render.render`): under
    "auto" a light gets its shadow field when the job's targets use it often enough (ubo81:
    81 times), and the fields are kept for the whole job. planned (P, 4) radians or None
    (the targets): every configuration of the job that auto counts, the targets among them;
    a resumed job passes all of its configurations, so it renders what a fresh run renders.
    interreflection: the strength of the one bounce of diffuse light that the renders of
    the :data:`MODELLED` methods add (:mod:`btftorch.interreflection`; the
    recovery's, :func:`btftorch.hfs.with_interreflection`); 0: direct light only.
    light_distance: texels from the image centre to the lights of those renders (an object
    capture's, the recovery's; :func:`btftorch.photometric.near_light_ratio`); inf: distant.
    response: the exponent of the values the recovery modelled (its albedo's space,
    :func:`btftorch.photometric.choose_response`): every method works on the samples raised
    to it, and what it makes is raised to 1 / response, back to the samples' values.
    Returns the images, the references chosen (for the canonical targets under the
    economy) and the warnings (e.g. targets far from every sample).
    """
    if method not in METHODS:
        raise BtfInputError(f"btfsynth.method must be one of {', '.join(METHODS)}, got '{method}'")
    if mode not in MODES:
        raise BtfInputError(f"btfsynth.mode must be one of {', '.join(MODES)}, got '{mode}'")
    if shading not in SHADINGS:
        raise BtfInputError(f"btfsynth.shading must be one of {', '.join(SHADINGS)}, got '{shading}'")
    if shadow_method not in SHADOW_METHODS:
        raise BtfInputError(f"shadow_method must be one of {', '.join(SHADOW_METHODS)}, got '{shadow_method}'")
    rotate = isotropic if rotate is None else rotate
    if (rotate or economy) and not isotropic:
        raise BtfInputError(
            "btfsynth: the material is anisotropic (dataset.isotropic=false): its samples "
            "cannot be rotated (set btfsynth.rotate and btfsynth.economy to false)"
        )
    check_targets(targets)
    n, c, h, w = images.shape
    needs_height = method in NEEDS_HEIGHT
    registered = method in REGISTERED
    if needs_height and height is None:
        raise BtfInputError(f"btfsynth.method={method} needs a height map (run the hfs stage first)")
    if mode == "reconstruct" and needs_height and tuple(height.shape) != (h, w):
        raise BtfInputError(
            f"the height map is {tuple(height.shape)} but the samples are {h} x {w}: "
            "in reconstruct mode they must be the same size"
        )
    if normals is not None and (height is None or tuple(normals.shape) != (3, *height.shape)):
        raise BtfInputError(f"normals must be (3, H, W) of the height map, got {tuple(normals.shape)}")
    if mode == "synthesize" and (not needs_height or registered):
        raise BtfInputError(
            f"btfsynth.method={method} copies the captured surface and cannot make a new one: "
            "use blockcopy or render in synthesize mode"
        )
    if method in MODELLED and albedo is None:
        raise BtfInputError(f"btfsynth.method={method} needs the recovered albedo (run the hfs stage first)")
    if not response > 0:
        raise BtfInputError(f"response must be a positive exponent, got {response}")
    size = tuple(height.shape) if needs_height else (h, w)

    def back(made: torch.Tensor) -> torch.Tensor:
        return raised(made, 1 / response)

    images = raised(images, response)
    if mode == "synthesize":
        search_radius = None  # a new surface's texels have no place in the samples: search them all
    made, planned = targets, targets if planned is None else planned
    if economy:
        made, inverse, rotation, mirrored = canonical_configs(targets)
        planned = canonical_configs(planned)[0]
    refs = reference_set(
        made,
        configs,
        k={"residual": n, "hybrid": n, "transfer": min(k + 1, n), "nearest": 1}.get(method, k),
        isotropic=rotate and not registered,
    )
    warnings = [m for m in [check_coverage(refs, max_distance=max_distance)] if m]
    batches = _batches(
        made,
        images,
        refs,
        height=height,
        albedo=albedo,
        brdf=brdf,
        normals=normals,
        sample_configs=configs,
        max_distance=max_distance,
        method=method,
        k=k,
        periodic=periodic,
        block_sizes=block_sizes,
        search_radius=search_radius,
        align=align,
        shading=shading,
        batch=batch,
        size=size,
        shadow_method=shadow_method,
        planned=planned,
        interreflection=interreflection,
        light_distance=light_distance,
    )
    bar = Progress(len(targets), desc="btfsynth", unit="image", enabled=progress)
    keep = write is None or economy
    out = torch.empty(len(made) if keep else 0, c, *size, device=images.device)
    for index, result in batches:
        if not economy:
            result = back(result)
        if keep:
            out[index] = result
        else:
            write(index, result)
        bar.update(0 if economy else len(index))
    if economy:
        full = torch.empty(0 if write else len(targets), c, *size, device=images.device)
        for start in range(0, len(targets), batch):
            index = torch.arange(start, min(start + batch, len(targets)), device=targets.device)
            turned = back(warp_reference(out[inverse[index]], rotation[index], mirrored[index], periodic=periodic))
            if write:
                write(index, turned)
            else:
                full[index] = turned
            bar.update(len(index))
        out = full
    bar.close()
    return out, refs, warnings


def _batches(
    targets,
    images,
    refs,
    *,
    height,
    albedo,
    brdf,
    normals,
    sample_configs,
    max_distance,
    method,
    k,
    periodic,
    block_sizes,
    search_radius,
    align,
    shading,
    batch,
    size,
    shadow_method,
    planned,
    interreflection,
    light_distance,
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """(indices (b,), images (b, C, H, W)) of the targets, batch by batch."""
    targets32 = targets.to(torch.float32)
    boundary = "periodic" if periodic else "clamp"
    c = images.shape[1]
    # The gray template carries the recovered albedo when known: the reference's gray holds
    # the albedo too, and a white template makes every albedo edge look like a mismatch.
    template_albedo = (
        torch.ones(1, *size, device=images.device)
        if albedo is None or method != "blockcopy"
        else to_gray(albedo.clamp_min(0))
    )
    bounce = Bounce(height, albedo, normals=normals) if interreflection > 0 and method in MODELLED else None

    shading_normals = None
    if not math.isinf(light_distance) and method in MODELLED:
        shading_normals = normals if normals is not None else normals_from_height(height, periodic=periodic)

    def modelled(configs: torch.Tensor, **shadowing) -> RenderResult:
        made = render(height, albedo, configs, brdf=brdf, normals=normals, boundary=boundary, **shadowing)
        if shading_normals is not None:
            lights = config_directions(configs.double())[0].to(shading_normals)
            made = made._replace(images=made.images * near_light_ratio(shading_normals, lights, light_distance))
        if bounce is None:
            return made
        return made._replace(images=made.images + interreflection * bounce.images(configs, made.hit))

    known = None
    if method in REGISTERED:  # the model at every sample and what is read of it, once
        known = samples(images, modelled(sample_configs.to(torch.float32)), sample_configs)
    # The residual's nugget: chosen on a tile, whose samples' noise varies from none to the
    # synthetic suite's; fixed on an object capture (not periodic), whose sparse dome makes the
    # leave-one-out an extrapolation (RTI item1 from 8 lights: it chose 3, 1.6 dB below 0.1).
    nugget = KRIGING_NOISE
    if method in ("residual", "hybrid") and periodic:
        nugget = choose_nugget(known, periodic=periodic)
        log.info("btfsynth: the residual's kriging nugget %g, chosen by its samples' leave-one-out", nugget)
    # The targets' lights recur across batches (every view of ubo81 has the same 81): their
    # shadow fields are kept for the job, counted over all of its configurations.
    fields = None if height is None else ShadowFields(height, planned=planned.to(torch.float32), boundary=boundary)
    shadowing = {"shadow_method": shadow_method, "shadow_fields": fields}
    for start in range(0, len(targets), batch):
        index = torch.arange(start, min(start + batch, len(targets)), device=targets.device)
        if method in MODELLED:
            made = modelled(targets32[index], **shadowing)
            if method == "render":
                yield index, made.images
            else:
                parts = []
                if method in ("transfer", "hybrid"):
                    coverage = coverage_of(refs.distance[index, 0], max_distance)
                    # k + 1 references: the last only tapers the weights.
                    distance = refs.distance[index, : k + 1]
                    if distance.shape[1] == 1:
                        distance = torch.cat((distance, 2 * distance + 1), 1)
                    nearest = refs.index[index, : distance.shape[1] - 1]
                    parts.append(
                        transfer(made, nearest, transfer_weights(distance), coverage, known, periodic=periodic)
                    )
                if method in ("residual", "hybrid"):
                    # every sample is a reference: its distance in the order of the samples
                    order = refs.index[index].argsort(dim=1)
                    distance = refs.distance[index].gather(1, order)
                    parts.append(residual(made, distance, known, periodic=periodic, noise=nugget))
                # hybrid: the mean of the two, whose errors on real captures are partly independent
                yield index, sum(parts) / len(parts)
            continue
        templates = glossy = None
        if method == "blockcopy":
            # A second channel of zero albedo renders the lobe alone, in the same march.
            both = render(
                height,
                torch.cat((template_albedo, template_albedo.new_zeros(1, *size))),
                targets32[index],
                brdf=brdf,
                normals=normals,
                boundary=boundary,
                **shadowing,
            ).images
            templates = both[:, :1]
            glossy = both[:, 1:] if shading == "template" and brdf.specular > 0 else None
        out = torch.empty(len(index), c, *size, device=images.device)
        for j, m in enumerate(index.tolist()):
            warped = warp_reference(images[refs.index[m]], refs.rotation[m], refs.mirrored[m], periodic=periodic)
            if method == "blockcopy":
                template = templates[j]
                copies = [
                    block_copy(
                        template,
                        ref,
                        block_sizes=block_sizes,
                        align=align,
                        search_radius=search_radius,
                        periodic=periodic,
                    ).output
                    for ref in warped
                ]
                if shading == "template":
                    spec = None if glossy is None else glossy[j]
                    diffuse = template if spec is None else template - spec
                    # Without an albedo the white template's diffuse part is scaled to each copy.
                    copies = [
                        shade_by_template(
                            cp,
                            (diffuse if albedo is not None else diffuse * _gain(cp, diffuse))
                            + (0 if spec is None else spec),
                            specular=spec,
                        )
                        for cp in copies
                    ]
                warped = torch.stack(copies)
            out[j] = (refs.weight[m].to(warped.dtype)[:, None, None, None] * warped).sum(0)
        yield index, out


def _gain(copied: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
    """The global scale of a white-albedo template to the copy's gray (the albedo left out)."""
    return to_gray(copied).mean() / template.mean().clamp_min(1e-12)
