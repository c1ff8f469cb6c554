"""Scene rendering with a BTF: the appearance of a surface from the images a scene needs.

A functionally defined surface (:mod:`btftorch.surfaces`: a quadric base carrying a height
table) can be pictured two ways:

- **geometric** (:func:`btftorch.surfaces.render_geometric`): ray cast the displaced surface
  with its real mesostructure, shadows and BRDF; the reference picture;
- **with the BTF** (:func:`render_btf_scenes`): ray cast only the smooth *reference surface* and
  look every pixel's colour up in the BTF at its texel and its local (light, view)
  configuration. The BTF already holds the relief's shadows, occlusion and parallax.

Driven by the scene: the configurations the picture needs are gathered from its pixels and
quantised to a tolerance (:func:`quantize_configs`), and only those BTF images are made
(:func:`btftorch.btfsynth_methods.synthesize_btf`); the tolerance trades their number against the error.

The stage (:func:`run`) models no more than its pictures need: a BTF pays over many frames,
casting the recovered material directly may be cheaper for one, so it prices both (a few
BTF images timed, one shape cast) and takes the cheaper unless scene.path says which.

Geometry. A rectified BTF image shows at texel (c, r) what the view ray through that point of
the reference plane (the relief's mean height, CONVENTIONS.md) hits. The base surface of
:mod:`btftorch.surfaces` is the relief's lowest point instead, so the BTF path traces the base
moved out by amplitude * mean(table): the surface the BTF's texels live on. Texel coordinates
are (u * scale, -v * scale) on the base surface's (u, v) (for the sphere and the cylinder, the
reference surface's (u, v) scaled back by radius / (radius + offset)).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import torch

from . import btfsynth, btfsynth_methods
from .config import BtfsynthConfig, SceneConfig
from .configsets import UBO81_CONFIGS
from .conventions import to_device
from .errors import BtfInputError
from .heightfield import bilinear
from .metrics import psnr, ssim
from .photometric import raised
from .samplesets import SampleSet
from .surfaces import Camera, LodHeight, build_lod, cylinder, plane, render_geometric, sphere, trace_base
from .viz import scene_panels

if TYPE_CHECKING:
    from .datasets import GroundTruth
    from .hfs_solver import HfsResult

log = logging.getLogger(__name__)

#: Largest theta (radians) looked up in the BTF: grazing views at silhouettes are clamped
#: here (the renderer and the templates need theta < 90 degrees).
MAX_THETA = math.radians(85.0)
#: Snapped angles (radians) closer than this are one configuration: float64 noise of the grid.
_SAME_RAD = 1e-9


def quantize_configs(configs: torch.Tensor, tolerance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Configurations (P, 4) radians snapped to a grid of directions `tolerance` radians apart.

    Each direction's theta is rounded to a multiple of the tolerance (at most MAX_THETA) and
    its phi to one of round(2 pi sin(theta) / tolerance) even steps (none at theta = 0), so
    neighbouring grid directions are about `tolerance` apart everywhere on the hemisphere.
    Returns (unique (U, 4), inverse (P,)): configs[p] became unique[inverse[p]].

    >>> c = torch.deg2rad(torch.tensor([[30.0, 10, 0, 0], [31, 9, 0, 7], [60, 10, 20, 0]]))
    >>> unique, inverse = quantize_configs(c.double(), math.radians(5))
    >>> len(unique), inverse.tolist()
    (2, [0, 0, 1])
    """
    if not tolerance > 0:
        raise BtfInputError(f"scene.tolerance must be positive, got {tolerance}")
    c = configs.double()
    snapped = []
    for theta, phi in ((c[:, 0], c[:, 1]), (c[:, 2], c[:, 3])):
        theta_q = (torch.round(theta / tolerance) * tolerance).clamp(0, MAX_THETA)
        steps = torch.round(2 * math.pi * torch.sin(theta_q) / tolerance).clamp_min(1)
        phi_q = torch.remainder(torch.round(phi / (2 * math.pi) * steps), steps) * (2 * math.pi / steps)
        snapped += [theta_q, torch.where(theta_q > 0, phi_q, torch.zeros_like(phi_q))]
    grid = torch.stack(snapped, 1)
    key = torch.round(grid / _SAME_RAD).long()
    _, inverse = torch.unique(key, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), len(grid), dtype=torch.long, device=grid.device).scatter_reduce(
        0, inverse, torch.arange(len(grid), device=grid.device), reduce="amin"
    )
    return grid[first], inverse


class SceneConfigs(NamedTuple):
    """What a picture needs of a BTF: the configurations (U, 4) radians, the index (H, W)
    into them of every lit pixel (-1 elsewhere), texel coordinates (2, H, W) (column, row)
    and the mask (H, W) of pixels on the surface."""

    configs: torch.Tensor
    index: torch.Tensor
    texel: torch.Tensor
    mask: torch.Tensor


def reference_surface(kind: str, radius: float, offset: float, camera: Camera) -> tuple:
    """The base surface moved out by `offset` world units, as (quadric, camera, uv scale).

    The plane is moved by moving the camera the other way (the plane preset is z = 0); the
    sphere and the cylinder grow their radius, and their (u, v) shrink back by uv scale.
    """
    if kind == "plane":
        shift = lambda p: (p[0], p[1], p[2] - offset)  # noqa: E731
        return plane(), replace(camera, position=shift(camera.position), look_at=shift(camera.look_at)), 1.0
    make = {"sphere": sphere, "cylinder": cylinder}.get(kind)
    if make is None:
        raise BtfInputError(f"scene: BTF rendering supports plane, sphere and cylinder, got {kind!r}")
    return make(radius + offset), camera, radius / (radius + offset)


def scene_configs(
    kind: str,
    lod: LodHeight,
    camera: Camera,
    light_dir,
    *,
    size: tuple[int, int],
    tolerance: float,
    radius: float = 1.0,
) -> SceneConfigs:
    """The configurations the picture of a `kind` base surface (radius for sphere and
    cylinder) carrying `lod` needs, quantised to `tolerance` radians (:func:`quantize_configs`)."""
    offset = lod.amplitude * float(lod.table.mean())
    quadric, cam, uv_scale = reference_surface(kind, radius, offset, camera)
    trace = trace_base(quadric, cam, light_dir, size=size, device=lod.table.device)
    lit = trace.mask & (trace.configs[..., 0] < math.pi / 2)
    configs, inverse = (
        quantize_configs(trace.configs[lit].double(), tolerance)
        if lit.any()
        else (
            torch.zeros(0, 4, dtype=torch.float64, device=lit.device),
            torch.zeros(0, dtype=torch.long, device=lit.device),
        )
    )
    index = torch.full(lit.shape, -1, dtype=torch.long, device=lit.device)
    index[lit] = inverse
    texel = torch.stack((trace.uv[0], -trace.uv[1])) * (uv_scale * lod.scale)
    return SceneConfigs(configs, index, texel, trace.mask)


def lookup_btf(needed: SceneConfigs, btf: torch.Tensor) -> torch.Tensor:
    """The picture (C, H, W): each lit pixel reads BTF image btf[index] (U, C, Ht, Wt) at its
    texel (bilinear, periodic); unlit and empty pixels are 0."""
    lit = needed.index >= 0
    out = torch.zeros(btf.shape[1], *lit.shape, device=btf.device)
    if not lit.any():
        return out
    # Texel (c, r) is the centre of pixel (r, c); its coordinates are wrapped in float64, in
    # which the base tracing computed them.
    out[:, lit] = bilinear(
        btf.permute(0, 2, 3, 1), needed.texel[0][lit].double(), needed.texel[1][lit].double(), layer=needed.index[lit]
    ).T
    return out


class BtfRender(NamedTuple):
    """A picture :func:`render_btf_scenes` returns: the picture (C, H, W), the configurations it
    needs (U, 4) radians, the seconds spent making them (synthesis) and looking them up (shading, the
    tracing included), and btfsynth's warnings."""

    images: torch.Tensor
    configs: torch.Tensor
    time_synthesis_s: float
    time_shading_s: float
    warnings: list


def needed_configs(
    kinds: list[str],
    lod: LodHeight,
    camera: Camera,
    light_dir,
    *,
    size: tuple[int, int],
    tolerance: float,
    radius: float,
) -> tuple[list[SceneConfigs], torch.Tensor]:
    """What the pictures of `kind` surfaces (each in `kinds`) need of one BTF: each picture's
    :class:`SceneConfigs` with its index moved onto the union of their configurations, and
    that union (U, 4) radians (quantised again at `tolerance`)."""
    needs = [
        scene_configs(kind, lod, camera, light_dir, size=size, tolerance=tolerance, radius=radius) for kind in kinds
    ]
    every = torch.cat([need.configs for need in needs])
    if not len(every):
        return needs, every
    union, inverse = quantize_configs(every, tolerance)
    moved, start = [], 0
    for need in needs:
        own = inverse[start : start + len(need.configs)]
        start += len(need.configs)
        index = torch.where(need.index >= 0, own[need.index.clamp_min(0)], -1) if len(own) else need.index
        moved.append(need._replace(index=index))
    return moved, union


def synthesize_union(
    union: torch.Tensor, samples: torch.Tensor, sample_configs: torch.Tensor, **synthesis
) -> tuple[torch.Tensor, list]:
    """The BTF images (U, C, Ht, Wt) at the union (U, 4) radians, and btfsynth's warnings."""
    if not len(union):
        return torch.zeros(0, samples.shape[1], *samples.shape[-2:], device=samples.device), []
    btf, _, warnings = btfsynth_methods.synthesize_btf(union, samples, sample_configs, **synthesis)
    return btf, warnings


def render_btf_scenes(
    kinds: list[str],
    lod: LodHeight,
    camera: Camera,
    light_dir,
    *,
    samples: torch.Tensor,
    sample_configs: torch.Tensor,
    size: tuple[int, int],
    tolerance: float,
    radius: float = 1.0,
    **synthesis,
) -> tuple[list[BtfRender], torch.Tensor]:
    """Pictures of `kind` surfaces (each in `kinds`) carrying the relief of `lod`, from one BTF
    made for the union of the configurations their pictures need; returns the pictures and
    that union (U, 4) radians.

    samples (N, C, Ht, Wt) at sample_configs (N, 4) radians: the material's captured images,
    the table being its height (same texels). synthesis: keywords of
    :func:`btftorch.btfsynth_methods.synthesize_btf` (height, albedo, brdf, method, k, ...);
    only the configurations the pictures need (at `tolerance` radians) are synthesized.
    """
    t0 = time.perf_counter()
    needs, union = needed_configs(kinds, lod, camera, light_dir, size=size, tolerance=tolerance, radius=radius)
    t_trace = (time.perf_counter() - t0) / len(kinds)
    t1 = time.perf_counter()
    btf, warnings = synthesize_union(union, samples, sample_configs, **synthesis)
    t_synth = time.perf_counter() - t1
    pictures = []
    for need in needs:
        t2 = time.perf_counter()
        picture = lookup_btf(need, btf)
        pictures.append(BtfRender(picture, need.configs, t_synth, t_trace + time.perf_counter() - t2, warnings))
    return pictures, union


# ----------------------------------------------------------------------------- the stage

#: The base surfaces the scene stage pictures, by the names of scene.shapes.
QUADRICS = {"plane": plane, "sphere": sphere, "cylinder": cylinder}
#: Seconds per texel of one BTF image by each btfsynth method, and of a picture's surface
#: pixel cast or looked up: this 2-core machine's throughput (BENCHMARKS.md: btfsynth's time
#: per image at 128 x 128, the scene stage's casts and look-ups). The path is chosen from
#: these counts, not from timings taken on the spot, so the same config always takes the same
#: path (and makes the same pictures) whatever the machine's load.
SECONDS_PER_TEXEL = {
    "blockcopy": 35e-6,
    "nearest": 0.6e-6,
    "blend": 1.0e-6,
    "render": 8.5e-6,
    "transfer": 7e-6,
    "residual": 20e-6,
    "hybrid": 27e-6,
}
CAST_SECONDS_PER_PIXEL = 35e-6
LOOKUP_SECONDS_PER_PIXEL = 2e-6


class PathCosts(NamedTuple):
    """What one picture of every shape costs by each path (seconds, before doing either).

    btf_build: the union's configurations x the method's time per image (its texels x
    SECONDS_PER_TEXEL). btf_frame: a frame from a built BTF, the look-up of every surface
    pixel. cast: casting the recovered material at every surface pixel.
    """

    configs: int
    per_image: float
    btf_build: float
    btf_frame: float
    cast: float

    @property
    def btf(self) -> float:
        return self.btf_build + self.btf_frame

    def break_even_frames(self) -> float:
        """Frames after which the BTF is cheaper: N = btf_build / (cast - btf_frame), where N
        frames cost btf_build + N btf_frame by the BTF and N cast by casting; infinite where a
        cast costs no more than a look-up."""
        saving = self.cast - self.btf_frame
        return self.btf_build / saving if saving > 0 else math.inf


def choose_path(setting: str, costs: PathCosts) -> str:
    """`setting` (btf | cast), or for auto the path that pictures one frame cheaper."""
    if setting != "auto":
        return str(setting)
    return "cast" if costs.cast < costs.btf else "btf"


@dataclass
class SceneOutputs:
    """What the scene stage made: per shape its geometric reference and its picture (C, H, W);
    the path taken (btf | cast), the BTF's method, and what metrics.json records of the stage."""

    pictures: dict[str, tuple[torch.Tensor, torch.Tensor]]
    path: str
    method: str
    configs_union: int
    figures: dict


def run(
    sc: SceneConfig,
    bc: BtfsynthConfig,
    *,
    samples: SampleSet,
    isotropic: bool,
    recovered: HfsResult,
    truth: GroundTruth | None,
    choice: tuple[str, str] | None = None,
    device: torch.device | None = None,
) -> SceneOutputs:
    """Each scene shape pictured from the recovered material by the cheaper path, and scored
    against the geometric reference: the ray cast of the true relief (synthetic data) or of
    the recovered one.

    Paths (scene.path): btf synthesizes a BTF for the union of the configurations the
    pictures need from the samples and the recovery with btfsynth's options, by the btfsynth
    stage's `choice` of (method, shading) where it ran (else btfsynth.method, blockcopy for
    auto), and looks every picture up in it; cast ray casts the recovered height, albedo and
    lobe directly (:func:`render_geometric`); auto prices both first (:class:`PathCosts`, from
    the counts of configurations, texels and surface pixels) and takes the cheaper for one
    frame. A BTF pays over many frames: after N = build / (cast - look-up) of them, infinite
    (recorded as null) where a cast costs no more than a look-up. device: where the inputs
    are moved, once (None: the recovery's).
    """
    device = recovered.height.device if device is None else device
    samples, recovered, truth = (to_device(x, device) for x in (samples, recovered, truth))
    relief = truth if truth is not None else recovered
    method, shading = choice or (bc.method, bc.shading)
    method = "blockcopy" if method == "auto" else method
    shapes = [str(shape) for shape in sc.shapes]
    size, tolerance = tuple(sc.size), math.radians(sc.tolerance_deg)
    lods = {
        "relief": build_lod(relief.height, scale=sc.texels_per_unit, amplitude=1.0 / sc.texels_per_unit),
    }
    # The cast path pictures the model; on captured data that is the reference relief itself.
    lods["model"] = (
        lods["relief"]
        if relief is recovered
        else build_lod(recovered.height, scale=sc.texels_per_unit, amplitude=1.0 / sc.texels_per_unit)
    )
    materials = {"relief": relief, "model": recovered}
    theta, phi = (math.radians(a) for a in sc.light)
    light = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
    camera = Camera(
        position=(0.0, 0.0, sc.distance), fov=math.radians(sc.fov_deg), orthographic=sc.orthographic, width=sc.width
    )
    casts: dict[tuple[str, str], tuple[torch.Tensor, float]] = {}

    def cast(shape: str, which: str) -> tuple[torch.Tensor, float]:
        """The picture of `shape` ray cast with the relief or the model, and its seconds; once each."""
        key = (shape, "model" if lods[which] is lods["model"] else which)
        if key not in casts:
            t0 = time.perf_counter()
            quadric = QUADRICS[shape]() if shape == "plane" else QUADRICS[shape](sc.radius)
            geo = render_geometric(
                quadric,
                lods[which],
                camera,
                light,
                albedo=materials[which].albedo,
                brdf=materials[which].brdf,
                size=size,
            )
            # The truth is linear; a recovery's albedo is in its values' space (hfs response).
            response = 1.0 if materials[which] is truth else recovered.response
            casts[key] = (raised(geo.images, 1 / response), time.perf_counter() - t0)
        return casts[key]

    # Today's BTF path traces the reference surface of the reference relief: kept as it was.
    t0 = time.perf_counter()
    needs, union = needed_configs(
        shapes, lods["relief"], camera, light, size=size, tolerance=tolerance, radius=sc.radius
    )
    t_trace = time.perf_counter() - t0
    synthesis = dict(
        height=recovered.height,
        albedo=recovered.albedo,
        brdf=recovered.brdf,
        method=method,
        shading=shading,
        isotropic=isotropic,
        periodic=True,
        response=recovered.response,
        **btfsynth.synthesis_options(bc),
    )

    pixels = sum(int(need.mask.sum()) for need in needs)
    per_image = SECONDS_PER_TEXEL[method] * recovered.height.numel()
    costs = PathCosts(
        len(union),
        per_image,
        len(union) * per_image,
        LOOKUP_SECONDS_PER_PIXEL * pixels,
        CAST_SECONDS_PER_PIXEL * pixels,
    )
    path = choose_path(sc.path, costs)
    frames = costs.break_even_frames()
    log.info(
        "scene: BTF %d configurations x %.2f s = %.1f s (+ %.2f s a frame) against casting %d x %.2f s = %.1f s: "
        "%s%s; %s",
        costs.configs,
        per_image,
        costs.btf_build,
        costs.btf_frame,
        len(shapes),
        costs.cast / len(shapes),
        costs.cast,
        "casting" if path == "cast" else "building the BTF",
        "" if sc.path == "auto" else f" (scene.path={sc.path})",
        f"a BTF pays after {math.ceil(frames)} frames"
        if math.isfinite(frames)
        else "a BTF never pays (a cast costs no more than a look-up)",
    )

    t_synth, shown, warnings = 0.0, {}, []
    if path == "btf":
        t1 = time.perf_counter()
        btf, warnings = synthesize_union(union, samples.images, samples.configs, progress=True, **synthesis)
        t_synth = time.perf_counter() - t1
        for shape, need in zip(shapes, needs):
            t2 = time.perf_counter()
            shown[shape] = (lookup_btf(need, btf), t_trace / len(shapes) + time.perf_counter() - t2)
    else:
        shown = {shape: cast(shape, "model") for shape in shapes}
    figures: dict = {
        "path": path,
        "method": method,
        "shading": shading,
        "tolerance_deg": sc.tolerance_deg,
        "configs_union": len(union),
        "configs_full_ubo81": UBO81_CONFIGS,
        "cost_btf_s": costs.btf,
        "cost_cast_s": costs.cast,
        "cost_btf_build_s": costs.btf_build,
        "cost_btf_frame_s": costs.btf_frame,
        "break_even_frames": frames if math.isfinite(frames) else None,
        "time_synthesis_s": t_synth,
        "warnings": warnings,
        "shapes": {},
    }
    pictures = {}
    for shape, need in zip(shapes, needs):
        reference, t_reference = cast(shape, "relief")
        picture, t_picture = shown[shape]
        pictures[shape] = (reference, picture)
        entry = {"configs_needed": len(need.configs)}
        # On captured data the cast path's picture is its own reference: no score to give.
        if not (path == "cast" and lods["relief"] is lods["model"]):
            entry.update(score(picture, reference))
        entry["time_geometric_s"] = t_reference
        entry["time_btf_shading_s" if path == "btf" else "time_cast_s"] = t_picture
        figures["shapes"][shape] = entry
    return SceneOutputs(pictures, path, method, len(union), figures)


def score(picture: torch.Tensor, geometric: torch.Tensor) -> dict:
    """PSNR (dB) and SSIM of a BTF picture against the geometric one (C, H, W) of the same scene."""
    a, b = picture.clamp(0, 1)[None], geometric.clamp(0, 1)[None]
    return {"psnr_db": psnr(a, b), "ssim": ssim(a, b)}


def write_outputs(folder: Path, outputs: SceneOutputs, sc: SceneConfig) -> None:
    """scenes.png: each shape's geometric reference, its picture, and their difference, side by side."""
    # Pictures are drawn on the CPU.
    panels = [(shape, reference.cpu(), picture.cpu()) for shape, (reference, picture) in outputs.pictures.items()]
    shown = (
        f"BTF ({outputs.method}, {outputs.configs_union} configurations at {sc.tolerance_deg:g} deg)"
        if outputs.path == "btf"
        else "cast of the recovered relief"
    )
    scene_panels(folder / "scenes.png", panels, title=f"geometric (ray cast relief) | {shown} | |difference|")
