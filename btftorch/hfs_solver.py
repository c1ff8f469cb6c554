"""Height from shading: a height map and albedo from images under known lights.

The unknown is the height map z itself (Leclerc & Bobick 1991), not the normals. Energy:

    E(z) = sum_k sum_ijc w_ijk (I_ijkc - e_kc (rho_ijc max(0, n_ij(z) . l_k) + k_s L_ijk(z)))^2 / K
         + lambda * sum_ij s_ij (z_xx^2 + z_yy^2 + 2 z_xy^2)

with n(z) the renderer's normals (central differences, y up), e_k the light intensity,
k_s L the global GGX lobe of the renderer (specular k_s and roughness fitted between stages
by :func:`fit_lobe`; none with specular="off"), and the albedo rho eliminated in closed form
per pixel and channel on the images less the lobe, pulled toward the robust albedo rho_0 by
the regulariser mu (rho = (sum w (I - e k_s L) e s + mu rho_0) / (sum w e^2 s^2 + mu)).
s_ij = exp(-|grad I|^2 / sigma^2) relaxes the smoothness at intensity edges of the mean
input image. w_ijk are the weights of each sample's class: normal (1), shadow (dark against
the prediction, attached, or in cast shadow of the current height under the renderer's
shadow test) and highlight (brighter than the model's prediction by a margin), recomputed
between stages (iteratively reweighted). L-BFGS with a strong-Wolfe line search solves each
stage, coarse to fine over an image pyramid, while lambda falls stage by stage.

Images with theta_v > 0 are rectified: their pixels show the view ray's hit, which the
renderer gives for the current height at each stage; the shading there is sampled from the
normal field. The baseline is least-squares photometric stereo (Woodham 1980) integrated by
Frankot-Chellappa.

At real sizes, when asked (a side above HfsOptions.fine_schedule_above_texels; 0, off, by default), the full
schedule, the choice between the baseline and the flat start included, runs on the pyramid
level of at most full_schedule_texels a side; every finer level starts from the baseline
start at that level plus the upsampled coarser correction, z_l = start_l + up(z_{l+1} -
start_{l+1}), and runs a short schedule (fine_stages x fine_max_iter iterations with the
full schedule's last fine_stages lambdas; the lobe kept, cast shadows upsampled from the
coarser level, the hits marched at each stage's start). That path, its coarse level
included, evaluates the data term from per-stage sums over the samples, the shading fused
in, chunk by chunk of pixels with its gradient in closed form
(:class:`btftorch.hfs_model._ShadedData`); its short schedule classifies by
:func:`btftorch.hfs_model.fast_shading`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F

from .brdf import Brdf
from .errors import BtfInputError
from .geometry import config_directions
from .hfs_model import (
    NORMAL,
    SHADOW,
    cast_shadows,
    classify,
    data_moments,
    edge_weights,
    energy_terms,
    fit_coat,
    fit_lobe,
    predict,
    shading,
)
from .hfs_options import HfsOptions
from .integration import integrate_normals, integrate_normals_masked
from .metrics import normals_from_height
from .photometric import check_lights, light_matrix, photometric_stereo
from .render import render

log = logging.getLogger(__name__)

#: Pyramid depth of the flat start tried when a glossy lobe is found (see solve).
GLOSSY_LEVELS = 3
#: ... also tried when the solution leaves this relative RMS residual on lit samples.
GLOSSY_RESIDUAL = 0.15


#: The robust start leaves out this share of each pixel's darkest and of its brightest samples.
ROBUST_TRIM = 0.25
#: A warning when more than this share of the samples are outliers ...
WARN_OUTLIER_SHARE = 0.5
#: ... or the model leaves more than this relative RMS residual on the normal samples.
WARN_RESIDUAL = 0.25


@dataclass
class HfsResult:
    """height (H, W) texels, zero-mean; albedo (C, H, W); classes (K, H, W) uint8 (0 normal,
    1 shadow, 2 highlight); weights (K, H, W); residual (K, H, W) RMS over channels;
    energy: one row per L-BFGS iteration (level, stage, iteration, energy); warnings; brdf:
    the fitted glossy lobe (specular 0 when off), on the renderer's scale. classes, weights
    and residual are None where no solve made them (the baseline, a recovery read back).
    normals (3, H, W): per-pixel unit normals where the method made them (photometric), else
    None (the height's own, :meth:`surface_normals`). periodic: the height tiles (else its
    border is free). method: what made it. interreflection: the strength (0: none) of the one
    bounce of diffuse light the model includes (:func:`btftorch.hfs.with_interreflection`).
    start: the start the solve kept (baseline, robust or flat; "" where no solve made it).
    light_distance: texels from the image centre to the lights the recovery modelled (inf:
    distant; :func:`btftorch.geometry.light_vectors`). response: the exponent the samples'
    values were raised to before they were modelled (1: as decoded;
    :func:`btftorch.photometric.choose_response`): the albedo is in that space, and so is
    every render of the recovery until raised to 1 / response."""

    height: torch.Tensor
    albedo: torch.Tensor
    normals: torch.Tensor | None = None
    periodic: bool = True
    method: str = "hfs"
    classes: torch.Tensor | None = None
    weights: torch.Tensor | None = None
    residual: torch.Tensor | None = None
    energy: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    brdf: Brdf = Brdf()
    interreflection: float = 0.0
    start: str = ""
    light_distance: float = math.inf
    response: float = 1.0

    def height_normals(self) -> torch.Tensor:
        """Unit normals (3, H, W) of the height (one-sided at a free border)."""
        return normals_from_height(self.height, periodic=self.periodic)

    def surface_normals(self) -> torch.Tensor:
        """The recovery's normals (3, H, W): the per-pixel ones where made, else the height's."""
        return self.height_normals() if self.normals is None else self.normals


# ----------------------------------------------------------------------------- solver


@dataclass(frozen=True)
class _Problem:
    """What one pyramid level of a solve fits: images (K, C, H, W) under lights (K, 3) of
    intensity e (K, C), seen from views (K, 3) at configs (K, 4) radians; valid (H, W) the
    mask as a float (a coarser level's is the finer one's average); periodic: the surface tiles."""

    images: torch.Tensor
    e: torch.Tensor
    lights: torch.Tensor
    views: torch.Tensor
    configs: torch.Tensor
    valid: torch.Tensor
    periodic: bool

    @property
    def inside(self) -> torch.Tensor:
        """The texels (H, W) bool whose samples are data."""
        return self.valid > 0.5

    def down(self) -> _Problem:
        """The next coarser level: images and mask averaged over 2 x 2 texels."""
        return replace(self, images=_down(self.images), valid=_down(self.valid))


def _hit_grid(z: torch.Tensor, configs: torch.Tensor, periodic: bool = True) -> torch.Tensor | None:
    """Grid-sample coordinates (K, H, W, 2) of each rectified pixel's hit on height z, padded by 2."""
    if (configs[:, 2] == 0).all():
        return None
    h, w = z.shape
    boundary = "periodic" if periodic else "clamp"
    hit = render(z.detach(), z.new_ones(1, h, w), configs.to(torch.float32), shadows=False, boundary=boundary).hit
    if periodic:
        u, v = torch.remainder(hit[:, 0], w) + 2, torch.remainder(hit[:, 1], h) + 2
    else:
        u, v = hit[:, 0].clamp(0, w - 1) + 2, hit[:, 1].clamp(0, h - 1) + 2
    return torch.stack((u / (w + 3) * 2 - 1, v / (h + 3) * 2 - 1), dim=-1)


def _down(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(x, 2) if x.ndim == 4 else F.avg_pool2d(x[None], 2)[0]


def _up_height(z: torch.Tensor, size: tuple[int, int], periodic: bool = True) -> torch.Tensor:
    padded = F.pad(z[None, None], (1, 1, 1, 1), mode="circular" if periodic else "replicate")
    up = F.interpolate(padded, scale_factor=2, mode="bilinear", align_corners=False)[0, 0, 2:-2, 2:-2]
    return 2 * up[: size[0], : size[1]]


def _levels(h: int, w: int, wanted: int) -> int:
    """Pyramid depth: at most `wanted`, the coarsest level at least 16 texels, sizes halving exactly."""
    levels = max(1, min(wanted, 1 + int(math.log2(max(1, min(h, w) // 16)))))
    while levels > 1 and (h % 2 ** (levels - 1) or w % 2 ** (levels - 1)):
        levels -= 1
    return levels


def _start(name: str, p: _Problem):
    """Initial height (H, W) and albedo prior (C, H, W) of a named start; on a free boundary
    the normals are integrated inside the mask with a free edge."""
    if name == "flat":
        return p.images.new_zeros(p.images.shape[-2:]), p.images.mean(0) / p.e.mean(0)[:, None, None]
    trim = ROBUST_TRIM if name == "robust" else 0.0
    n0, rho0 = photometric_stereo(p.images, p.lights, p.e, drop_dark=trim, drop_bright=trim)
    z0 = integrate_normals(n0) if p.periodic else integrate_normals_masked(n0, p.inside)
    check_finite(z0, f"the {name} start (least-squares normals, integrated)")
    return z0, rho0


def check_finite(z: torch.Tensor, where: str) -> None:
    """Refuse a height that is not finite where it appears, before the renderer sees it (a bug)."""
    bad = ~torch.isfinite(z)
    if bad.any():
        raise RuntimeError(f"height from shading: {where} holds {int(bad.sum())} non-finite heights")


def solve(
    images: torch.Tensor,
    configs: torch.Tensor,
    *,
    intensity: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    periodic: bool = True,
    opts: HfsOptions = HfsOptions(),
    coating: float | None = None,
    start: str | None = None,
) -> HfsResult:
    """Height (H, W) and albedo (C, H, W) from images (K, C, H, W) under configs (K, 4) radians.

    mask (H, W) bool: pixels outside carry no data term. periodic: the surface tiles (a
    rectified tile); otherwise (a captured object) the height has a free boundary at the image
    border, its cast shadows see the border extended outward, and the start integrates the
    normals inside the mask. Deterministic (no random choice).
    With opts.specular="fit" a global GGX lobe joins the model (:func:`fit_lobe`, refitted
    between stages); it is returned as result.brdf. coating: None to choose the lobe's clear
    coat on the final height (and then solve again under it); else the coat to solve under from
    the start (0: none), as a second solve of the same material takes the first one's (the
    bounce's, :func:`btftorch.hfs.with_interreflection`). Large maps on the fused data term,
    which cannot model a coat, always choose. start: None to start from opts.init and try a flat
    start beside it where a glossy lobe is found (the better one is kept, result.start); else
    the start to solve from alone, as a solve of the same material takes an earlier one's.
    """
    k, c, h, w = images.shape
    if configs.shape != (k, 4):
        raise ValueError(f"configs must be ({k}, 4), got {tuple(configs.shape)}")
    if opts.init not in ("baseline", "robust", "flat"):
        raise BtfInputError(f"solver.init must be baseline, robust or flat, got '{opts.init}'")
    if opts.specular not in ("fit", "off"):
        raise BtfInputError(f"solver.specular must be fit or off, got '{opts.specular}'")
    lights = light_matrix(configs)
    views = config_directions(configs.to(torch.float64))[1].to(torch.float32)
    warnings = check_lights(lights, regularised=opts.smoothness > 0)
    e = torch.ones(k, c, device=images.device) if intensity is None else intensity.to(torch.float32)
    images = images.to(torch.float32)
    valid = (torch.ones(h, w, dtype=torch.bool, device=images.device) if mask is None else mask).to(torch.float32)

    init = opts.init if start is None else start
    # A flat start given in place of the user's is the alternative an earlier solve kept
    # (below): it climbs that alternative's pyramid again.
    flat_pyramid = init == "flat" and opts.init != "flat"
    if init != "flat" and warnings:
        init = "flat"
        warnings.append("starting from a flat height: the baseline needs non-coplanar lights")
    problem = _Problem(images, e, lights, views, configs, valid, periodic)
    fine = _fine_levels(h, w, opts)
    known = coating is not None and not fine and opts.specular == "fit"
    if fine:
        z, albedo, lobe, classes, weights, energy, residual, won = _solve_large(
            init, fine, problem, opts, alternative=start is None, flat_pyramid=flat_pyramid
        )
    else:
        z, albedo, lobe, classes, weights, energy, residual, _, won = _solve_decided(
            init,
            None,
            problem,
            opts,
            coating=coating if known else 0.0,
            alternative=start is None,
            flat_pyramid=flat_pyramid,
        )
    # The coat is chosen on the final height, where the recovery is at its best: chosen at an
    # early stage it bent the height of our own uncoated glossy truth (normal error +16-23 %).
    if not known and opts.specular == "fit" and lobe is not None and lobe.specular > 0:
        hits = _hit_grid(z, configs, periodic)
        coat = fit_coat(
            images,
            e,
            lights,
            views,
            z,
            ((classes != SHADOW) & (valid > 0.5)).float(),
            weights * valid,
            hits,
            albedo,
            opts.albedo_prior,
            periodic=periodic,
        )
        if coat is not None:
            lobe, albedo = coat
            residual = _residual(problem, z, albedo, hits, lobe)
            log.info("hfs: the lobe fits better under a clear coat of index %.2f", lobe.coating)
            # The height under the coat: solved again with a coated lobe at every refit, where
            # the data term can model it (not the fused one of large maps); its start is chosen
            # again, under the model that is kept.
            again = (
                None
                if fine
                else _solve_decided(
                    init,
                    None,
                    problem,
                    opts,
                    coating=lobe.coating,
                    alternative=start is None,
                    flat_pyramid=flat_pyramid,
                )
            )
            if again is not None and again[2] is not None and again[2].specular > 0:
                z, albedo, lobe, classes, weights, energy, residual, _, won = again
                log.info("hfs: the height solved again under the coat")
    outliers = (classes != NORMAL).float().mean().item()
    if outliers > WARN_OUTLIER_SHARE:
        warnings.append(
            f"{100 * outliers:.0f}% of the samples are shadow or highlight outliers: "
            "the dominant-diffuse assumption may not hold"
        )
    rel = (residual[classes == NORMAL].square().mean().sqrt() / images.mean().clamp_min(1e-8)).item()
    if rel > WARN_RESIDUAL:
        model = "diffuse + lobe" if lobe is not None and lobe.specular > 0 else "diffuse"
        warnings.append(f"the {model} model leaves a relative RMS residual of {rel:.2f} on normal samples")
    for msg in warnings:
        log.warning("%s", msg)
    z = z - z.mean()
    return HfsResult(
        height=z,
        albedo=torch.nan_to_num(albedo),
        classes=classes,
        weights=weights,
        residual=torch.nan_to_num(residual),
        periodic=periodic,
        energy=energy,
        warnings=warnings,
        brdf=Brdf() if lobe is None else Brdf(specular=lobe.specular, roughness=lobe.roughness, coating=lobe.coating),
        start=won,
    )


def _fine_levels(h: int, w: int, opts: HfsOptions) -> int:
    """How many pyramid levels above the full schedule's level an h x w image gets (0: none):
    only with a side above opts.fine_schedule_above_texels, down to sides of at most
    opts.full_schedule_texels (at least 16), sizes halving exactly."""
    if opts.fine_schedule_above_texels <= 0 or max(h, w) <= opts.fine_schedule_above_texels:
        return 0
    target = max(16, opts.full_schedule_texels)
    fine = 0
    while max(h, w) > target and h % 2 == 0 and w % 2 == 0 and min(h, w) >= 32:
        h, w, fine = h // 2, w // 2, fine + 1
    return fine


def _solve_decided(init, given, p: _Problem, opts, moments=False, coating=0.0, alternative=True, flat_pyramid=False):
    """The full schedule from start init (its height and albedo prior `given`, or None to make
    them; on the flat alternative's pyramid where `flat_pyramid`), then, with `alternative`
    and if a glossy lobe is found or the fit is poor, from a flat start on a pyramid: the one
    that explains the lit samples better is kept.

    Returns z, albedo, lobe, classes, weights, energy, residual, cast shadows (or None), and
    the name of the start kept."""
    h, w = p.images.shape[-2:]
    flat_levels = max(opts.levels, GLOSSY_LEVELS)
    first = _solve_from(
        init, _levels(h, w, flat_levels if flat_pyramid else opts.levels), p, opts, given, moments, coating
    )
    z, albedo, lobe, classes = first[:4]
    residual = _residual(p, z, albedo, _hit_grid(z, p.configs, p.periodic), lobe)
    lit = (classes != SHADOW) & p.inside
    rel = (residual[lit].square().mean().sqrt() / p.images.mean().clamp_min(1e-8)).item()
    glossy = lobe is not None and lobe.specular > 0
    won = init
    if alternative and opts.specular == "fit" and init != "flat" and (glossy or rel > GLOSSY_RESIDUAL):
        # A glossy lobe bends the baseline's normals toward the half vectors, a basin the
        # descent does not leave (it may even hide the lobe); a flat start climbing the
        # pyramid often does better. Keep whichever explains the samples that neither
        # solution calls shadow better.
        other = _solve_from("flat", _levels(h, w, flat_levels), p, opts, moments=moments, coating=coating)
        hits = _hit_grid(other[0], p.configs, p.periodic)
        other_residual = _residual(p, *other[:2], hits, other[2])
        common = lit & (other[3] != SHADOW)
        mine, theirs = residual[common].square().mean().item(), other_residual[common].square().mean().item()
        log.info("residual from the %s start %.4g, from a flat start %.4g", init, mine, theirs)
        if theirs < mine:
            first, residual, won = other, other_residual, "flat"
    z, albedo, lobe, classes, weights, energy, cast = first
    return z, albedo, lobe, classes, weights, energy, residual, cast, won


def _solve_large(init, fine, p: _Problem, opts, alternative=True, flat_pyramid=False):
    """The size-aware schedule (see HfsOptions): the full schedule `fine` pyramid levels down
    (:func:`_solve_decided`, `alternative` and `flat_pyramid` as there), then each finer level
    from its start plus the upsampled correction, a short schedule.

    Returns z, albedo, lobe, classes, weights, energy, residual, the start kept."""
    pyramid = [(p, *_start(init, p))]
    for _ in range(fine):
        finer, z0, rho = pyramid[-1]
        pyramid.append((finer.down(), _down(z0[None])[0] / 2, _down(rho)))
    coarse, z0, rho = pyramid[fine]
    z, albedo, lobe, classes, weights, energy, _, cast, won = _solve_decided(
        init, (z0, rho), coarse, opts, moments=True, alternative=alternative, flat_pyramid=flat_pyramid
    )
    for row in energy:
        row["level"] += fine
    log.info(
        "hfs: the %s start kept at %d x %d; %d finer levels",
        won,
        coarse.images.shape[-1],
        coarse.images.shape[-2],
        fine,
    )
    # The full schedule's last fine_stages smoothness weights.
    lam = opts.smoothness * opts.smoothness_decay ** max(0, opts.stages - opts.fine_stages)
    short = replace(opts, stages=opts.fine_stages, max_iter=opts.fine_max_iter)
    for level in range(fine - 1, -1, -1):
        at, z0, rho = pyramid[level]
        size = at.images.shape[-2:]
        # The start at this level keeps its own high frequencies; the coarser solve corrects
        # its low ones (a flat start's solution is a correction of the baseline's too).
        z = z0 + _up_height(z - pyramid[level + 1][1], size, p.periodic)
        if cast is not None:
            cast = F.interpolate(cast[None].float(), size=size, mode="nearest")[0] > 0.5
        smooth_w = edge_weights(at.images, opts.edge_sigma)
        z, albedo, lobe, classes, weights, cast, hits = _solve_level(
            at, z, rho, smooth_w, short, level, energy, lam=lam, lobe=lobe, cast=cast
        )
    residual = _residual(p, z, albedo, hits, lobe)
    return z, albedo, lobe, classes, weights, energy, residual, won


def _solve_from(start, levels, p: _Problem, opts, given=None, moments=False, coating=0.0):
    """Coarse to fine from a named start (its height and albedo prior `given`, or None to make
    them); returns z, albedo, lobe, classes, weights, energy rows, cast shadows (or None)."""
    z, rho0 = _start(start, p) if given is None else given
    pyramid = [(p, rho0)]
    for _ in range(levels - 1):
        finer, rho = pyramid[-1]
        pyramid.append((finer.down(), _down(rho)))
        z = _down(z[None])[0] / 2
    energy: list = []
    for level in range(levels - 1, -1, -1):
        at, rho = pyramid[level]
        if z.shape != at.images.shape[-2:]:
            z = _up_height(z, at.images.shape[-2:], p.periodic)
        smooth_w = edge_weights(at.images, opts.edge_sigma)
        z, albedo, lobe, classes, weights, cast, _ = _solve_level(
            at, z, rho, smooth_w, opts, level, energy, moments=moments, coating=coating
        )
    return z, albedo, lobe, classes, weights, energy, cast


def _refit(p: _Problem, z, albedo, rho0, smooth_w, opts, hits, fit=True, coating=0.0):
    """Between stages: the lobe (if fitted) from non-shadow samples, then the albedo and classes under it.

    coating: the lobe's clear coat (:class:`btftorch.brdf.Brdf`; 0: none), which the next
    stages' data term then models.
    Returns lobe (or None), albedo, classes, weights, cast shadows (or None).
    """
    cast = cast_shadows(z, p.configs, periodic=p.periodic) if opts.cast_shadows else None
    classes, weights = classify(
        p.images, p.e, p.lights, z, albedo, opts, p.configs, hits, cast=cast, periodic=p.periodic
    )
    if opts.specular != "fit" or not fit:
        return None, albedo, classes, weights, cast
    lit = ((classes != SHADOW) & p.inside).float()
    lobe = fit_lobe(p.images, p.e, p.lights, p.views, z, lit, hits, periodic=p.periodic, coating=coating)
    with torch.no_grad():
        albedo = energy_terms(
            z,
            p.images,
            p.e,
            p.lights,
            weights * p.inside,
            rho0,
            opts.albedo_prior,
            smooth_w,
            0.0,
            hits,
            lobe,
            periodic=p.periodic,
        )[2]
    classes, weights = classify(
        p.images, p.e, p.lights, z, albedo, opts, p.configs, hits, lobe, cast, periodic=p.periodic
    )
    return lobe, albedo, classes, weights, cast


def _keep_lobe(p: _Problem, z, albedo, rho0, smooth_w, opts, hits, lobe, cast):
    """Between stages of a short schedule: classes under the kept lobe and cast shadows, then
    the albedo under them from the sums the next stage's data term needs (made here once).
    Returns albedo, classes, weights, those sums (:func:`btftorch.hfs_model.data_moments`)."""
    classes, weights = classify(
        p.images, p.e, p.lights, z, albedo, opts, p.configs, hits, lobe, cast, periodic=p.periodic, fast=True
    )
    m = data_moments(p.images, p.e, weights * p.inside, rho0, opts.albedo_prior)
    with torch.no_grad():
        albedo = energy_terms(
            z, p.images, p.e, p.lights, None, rho0, None, smooth_w, 0.0, hits, lobe, periodic=p.periodic, moments=m
        )[2]
    return albedo, classes, weights, m


def _solve_level(p: _Problem, z0, rho0, smooth_w, opts, level, energy, moments=False, coating=0.0, **short):
    """Continuation stages at one pyramid level; appends to energy.

    moments: the data term from per-stage sums (:func:`btftorch.hfs_model.data_moments`).
    short (lam, lobe, cast: the smoothness to start from, the lobe and cast shadows (K, H, W)
    or None): a short schedule that keeps the lobe and cast shadows and marches the
    rectified views' hits only between its stages, not after the last.
    Returns z, albedo, lobe (or None), classes, weights, cast shadows (or None), hits.
    """
    z = z0.clone().requires_grad_(True)
    hits = _hit_grid(z0, p.configs, p.periodic)

    def refit(z_now, albedo_now, fit=True):
        """_refit at the stage's current hits, with the solve's coat."""
        return _refit(p, z_now, albedo_now, rho0, smooth_w, opts, hits, fit, coating=coating)

    if short:
        lam, lobe, cast = short["lam"], short["lobe"], short["cast"]
        albedo = _keep_lobe(p, z0, rho0, rho0, smooth_w, opts, hits, lobe, cast)[0]
        albedo, classes, weights, m = _keep_lobe(p, z0, albedo, rho0, smooth_w, opts, hits, lobe, cast)
    else:
        # Not on a flat start: with every normal up, a lobe of the light direction alone "explains"
        # each image's overall brightness.
        lobe, _, classes, weights, cast = refit(z0, rho0, bool(z0.std() > 0))
        lam = opts.smoothness
    for stage in range(opts.stages):
        w_all = weights * p.inside
        # One iteration a call, so every accepted step is logged; max_eval must be given, or
        # torch derives 1 from max_iter and the line search never searches.
        optimizer = torch.optim.LBFGS(
            [z],
            lr=1,
            max_iter=1,
            max_eval=opts.line_search_evals,
            history_size=opts.history,
            tolerance_grad=1e-10,
            tolerance_change=1e-14,
            line_search_fn="strong_wolfe",
        )
        # L-BFGS starts each step by evaluating the point its last line search accepted, which
        # that search has evaluated already (bit for bit: both are x + t d): remember recent
        # evaluations instead of paying a forward and backward pass twice per iteration.
        recent: list = []
        if not short:
            m = data_moments(p.images, p.e, w_all, rho0, opts.albedo_prior) if moments else None

        def remembered():
            return next((r for r in recent if torch.equal(r[0], z)), None)

        def terms():
            """The stage's energy terms at z, with the hits and sums the stage has now."""
            return energy_terms(
                z,
                p.images,
                p.e,
                p.lights,
                w_all,
                rho0,
                opts.albedo_prior,
                smooth_w,
                lam,
                hits,
                lobe,
                periodic=p.periodic,
                moments=m,
            )

        def closure():
            hit = remembered()
            if hit is not None:
                z.grad = hit[2].clone()
                return hit[1]
            optimizer.zero_grad()
            data, smooth, _ = terms()
            loss = data + smooth
            loss.backward()
            recent.insert(0, (z.detach().clone(), loss.detach(), z.grad.clone(), (data.item(), smooth.item())))
            del recent[4:]
            return loss.detach()

        last = closure().item()
        for it in range(opts.max_iter):
            before = z.detach().clone()
            optimizer.step(closure)
            closure()  # the accepted point: normally remembered, so free
            _, loss, _, (data_value, smooth_value) = remembered()
            value = loss.item()
            if not math.isfinite(value) or value > last:
                with torch.no_grad():
                    z.copy_(before)  # keep the last accepted, finite step
                break
            energy.append(
                {
                    "level": level,
                    "stage": stage,
                    "iteration": it,
                    "energy": value,
                    "data": data_value,
                    "smoothness": smooth_value,
                    "lambda": lam,
                }
            )
            if last - value <= 1e-9 * max(1.0, abs(last)):
                break
            last = value
        check_finite(z.detach(), f"level {level}, stage {stage} (after {len(energy)} iterations in all)")
        with torch.no_grad():
            if not short or stage < opts.stages - 1:
                hits = _hit_grid(z.detach(), p.configs, p.periodic)
            _, _, albedo = terms()
            if short:
                albedo, classes, weights, m = _keep_lobe(p, z.detach(), albedo, rho0, smooth_w, opts, hits, lobe, cast)
            else:
                lobe, albedo, classes, weights, cast = refit(z.detach(), albedo)
        done = [row for row in energy if row["level"] == level and row["stage"] == stage]
        log.info(
            "hfs %d x %d, stage %d of %d: %d L-BFGS iterations, energy %.5g, %.0f%% of the samples outliers",
            z.shape[1],
            z.shape[0],
            stage + 1,
            opts.stages,
            len(done),
            done[-1]["energy"] if done else last,
            100 * float((classes != NORMAL).float().mean()),
        )
        lam *= opts.smoothness_decay
    return z.detach(), albedo.detach(), lobe, classes, weights, cast, hits


def _residual(p: _Problem, z, albedo, hits, lobe):
    """RMS over channels (K, H, W) of what the model at height z leaves of the images."""
    with torch.no_grad():
        shade, spec = shading(z, p.lights, hits, lobe, p.periodic)
        pred = predict(albedo, p.e, shade, None if spec is None else lobe.specular * spec)
        return (p.images - pred).square().mean(1).sqrt()
