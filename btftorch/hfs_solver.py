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
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import kornia
import torch
import torch.nn.functional as F

from .brdf import Brdf, ggx_lobe
from .errors import BtfInputError
from .geometry import config_directions
from .hfs_options import HfsOptions
from .integration import integrate_normals, integrate_normals_masked
from .metrics import normals_from_height
from .photometric import check_lights, light_matrix, photometric_stereo
from .render import render

log = logging.getLogger(__name__)

NORMAL, SHADOW, HIGHLIGHT = 0, 1, 2

#: Share of the squared residual a fitted lobe must explain to be kept.
LOBE_MIN_GAIN = 0.02
#: ... and no lobe is fitted where Lambert leaves under this relative RMS residual.
LOBE_MIN_RESIDUAL = 0.01

#: Pyramid depth of the flat start tried when a glossy lobe is found (see solve).
GLOSSY_LEVELS = 3
#: ... also tried when the solution leaves this relative RMS residual on lit samples.
GLOSSY_RESIDUAL = 0.15

#: Roughness values tried when fitting the glossy lobe (GGX alpha, log-spaced 0.04 .. 0.5).
#: Rougher lobes vary with the normal almost like Lambert does and trade off against the
#: albedo: fitted to Lambertian images they take large, meaningless values.
ROUGHNESS_GRID = tuple(round(0.04 * 12.5 ** (i / 9), 4) for i in range(10))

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
    border is free). method: what made it."""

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

    def height_normals(self) -> torch.Tensor:
        """Unit normals (3, H, W) of the height (one-sided at a free border)."""
        return normals_from_height(self.height, periodic=self.periodic)

    def surface_normals(self) -> torch.Tensor:
        """The recovery's normals (3, H, W): the per-pixel ones where made, else the height's."""
        return self.height_normals() if self.normals is None else self.normals


# ----------------------------------------------------------------------------- energy


def _second_differences(z: torch.Tensor, periodic: bool = True) -> torch.Tensor:
    """z_xx^2 + z_yy^2 + 2 z_xy^2 (H, W); on a free boundary (not periodic) only the
    differences whose texels all lie in the map count (the rest are 0)."""
    if periodic:
        zxx = torch.roll(z, -1, 1) - 2 * z + torch.roll(z, 1, 1)
        zyy = torch.roll(z, -1, 0) - 2 * z + torch.roll(z, 1, 0)
        zxy = torch.roll(z, (-1, -1), (0, 1)) - torch.roll(z, -1, 0) - torch.roll(z, -1, 1) + z
    else:
        zxx = F.pad(z[:, 2:] - 2 * z[:, 1:-1] + z[:, :-2], (1, 1))
        zyy = F.pad(z[2:] - 2 * z[1:-1] + z[:-2], (0, 0, 1, 1))
        zxy = F.pad(z[1:, 1:] - z[1:, :-1] - z[:-1, 1:] + z[:-1, :-1], (0, 1, 0, 1))
    return zxx.square() + zyy.square() + 2 * zxy.square()


def edge_weights(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """Smoothness weights (H, W) in (0, 1]: low at intensity edges of the mean image (kornia)."""
    mean = images.mean((0, 1))
    mean = mean / mean.mean().clamp_min(1e-8)
    grad = kornia.filters.spatial_gradient(mean[None, None], normalized=True)[0, 0]
    return torch.exp(-(grad.square().sum(0)) / sigma**2)


def _normal_field(z: torch.Tensor, k: int, hits: torch.Tensor | None, periodic: bool = True) -> torch.Tensor:
    """Normals (1 or K, 3, H, W) of height z at each pixel, or at its rectified hit (K, H, W, 2)."""
    n = normals_from_height(z, periodic=periodic)
    if hits is None:
        return n[None]
    padded = F.pad(n[None], (2, 2, 2, 2), mode="circular" if periodic else "replicate").expand(k, -1, -1, -1)
    sampled = F.grid_sample(padded, hits, mode="bilinear", align_corners=True)
    return sampled * torch.rsqrt(sampled.square().sum(1, keepdim=True).clamp_min(1e-16))


def _dot(n: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """n . d (K, H, W) of normals (1 or K, 3, H, W) and directions (K, 3)."""
    return sum(n[:, i] * d[:, i, None, None] for i in range(3))


@dataclass(frozen=True)
class Lobe:
    """A global GGX lobe in the model: specular on the renderer's scale, views (K, 3) unit."""

    specular: float
    roughness: float
    views: torch.Tensor


def _shading(z, lights, hits, lobe: Lobe | None = None, periodic: bool = True):
    """max(0, n . l) (K, H, W) of height z, and the lobe's term per unit specular (or None)."""
    n = _normal_field(z, lights.shape[0], hits, periodic)
    cos_i = _dot(n, lights)
    if lobe is None or lobe.specular <= 0:
        return cos_i.clamp_min(0), None
    half = F.normalize(lights + lobe.views, dim=-1)
    return cos_i.clamp_min(0), ggx_lobe(cos_i, _dot(n, lobe.views), _dot(n, half), lobe.roughness)


def _albedo(images, e, shade, weights, prior, mu):
    num = (weights[:, None] * images * e[:, :, None, None] * shade[:, None]).sum(0) + mu * prior
    den = (weights[:, None] * (e[:, :, None, None] * shade[:, None]) ** 2).sum(0) + mu
    return num / den


def _diffuse_part(images, e, spec):
    """The images less the lobe's prediction (spec (K, H, W) already times specular), or as is."""
    return images if spec is None else images - e[:, :, None, None] * spec[:, None]


def energy_terms(z, images, e, lights, weights, prior, mu, smooth_w, lam, hits=None, lobe=None, *, periodic=True):
    """(data, smoothness, albedo) of height z under the current weights; see the module docstring.

    periodic: the height tiles; otherwise its border is free (one-sided slopes there)."""
    shade, spec = _shading(z, lights, hits, lobe, periodic)
    if spec is not None:
        spec = lobe.specular * spec
    albedo = _albedo(_diffuse_part(images, e, spec), e, shade, weights, prior, mu)
    pred = _predict(albedo, e, shade, spec)
    # Sums, not means: L-BFGS's gradient tolerance is absolute, and per-pixel means make the
    # gradient of a 256 x 256 map look converged before the first step.
    data = (weights[:, None] * (images - pred).square()).sum() / images.shape[0]
    smooth = lam * (smooth_w * _second_differences(z, periodic)).sum()
    return data, smooth, albedo


def _predict(albedo, e, shade, spec):
    """Modelled images (K, C, H, W): Lambert plus the lobe (spec (K, H, W) times specular, or None)."""
    diffuse = albedo[None] * shade[:, None]
    return e[:, :, None, None] * (diffuse if spec is None else diffuse + spec[:, None])


def fit_lobe(images, e, lights, views, z, albedo_weights, hits=None, *, grid=ROUGHNESS_GRID, periodic=True) -> Lobe:
    """The global GGX lobe (specular >= 0, roughness in grid's range) that best explains the images.

    For each roughness the albedo per pixel and channel and the one specular are a linear
    least-squares problem: projecting every pixel's samples off its albedo direction leaves a
    1D fit for the specular. The roughness is the best of the grid, refined by a golden-section
    search. albedo_weights (K, H, W) say which samples count (shadows none).
    No lobe (specular 0) unless the best one removes LOBE_MIN_GAIN of the squared residual.
    """
    with torch.no_grad():
        shade, _ = _shading(z, lights, hits, None, periodic)
        diffuse = e[:, :, None, None] * shade[:, None]
        w = albedo_weights[:, None]
        den = (w * diffuse.square()).sum(0).clamp_min(1e-12)

        def off_albedo(x):
            return x - diffuse * ((w * diffuse * x).sum(0) / den)

        obs = off_albedo(images)
        err_none = (w * obs.square()).sum().item()
        if err_none <= (LOBE_MIN_RESIDUAL * images.mean().item()) ** 2 * (w.sum().item() * images.shape[1]):
            return Lobe(0.0, grid[0], views)  # Lambert explains the images already

        def fit(roughness: float) -> tuple[float, float]:
            _, lobe = _shading(z, lights, hits, Lobe(1.0, roughness, views), periodic)
            basis = off_albedo(e[:, :, None, None] * lobe[:, None])
            ks = max(0.0, ((w * obs * basis).sum() / (w * basis.square()).sum().clamp_min(1e-12)).item())
            return (w * (obs - ks * basis).square()).sum().item(), ks

        errs = [fit(r)[0] for r in grid]
        i = min(range(len(grid)), key=errs.__getitem__)
        # Golden-section search in log roughness between the best grid value's neighbours.
        lo, hi = math.log(grid[max(i - 1, 0)]), math.log(grid[min(i + 1, len(grid) - 1)])
        g = (math.sqrt(5) - 1) / 2
        left, right = hi - g * (hi - lo), lo + g * (hi - lo)
        f_left, f_right = fit(math.exp(left))[0], fit(math.exp(right))[0]
        for _ in range(10):
            if f_left < f_right:
                hi, right, f_right = right, left, f_left
                left = hi - g * (hi - lo)
                f_left = fit(math.exp(left))[0]
            else:
                lo, left, f_left = left, right, f_right
                right = lo + g * (hi - lo)
                f_right = fit(math.exp(right))[0]
        roughness = math.exp((lo + hi) / 2)
        best_err, ks = fit(roughness)
        best = Lobe(ks, roughness, views)
        none = Lobe(0.0, grid[0], views)
    # A lobe that barely helps is the model bending to noise or shadow, not a highlight.
    return best if best_err < (1 - LOBE_MIN_GAIN) * err_none else none


# ----------------------------------------------------------------------------- classification


def classify(
    images, e, lights, z, albedo, opts: HfsOptions, configs, hits=None, lobe=None, cast=None, *, periodic=True
):
    """Classes and weights (K, H, W) of every sample under height z, albedo (C, H, W) and lobe.

    Highlights are samples brighter than the model's prediction (Lambert, plus the fitted
    lobe if any) by the margin: what the model cannot explain. cast (K, H, W) bool: the cast
    shadows of z if already known (otherwise rendered when opts.cast_shadows).
    """
    with torch.no_grad():
        shade, spec = _shading(z, lights, hits, lobe, periodic)
        if spec is not None:
            spec = lobe.specular * spec
        diffuse = _predict(albedo, e, shade, spec).mean(1)
        observed = images.mean(1)
        scale = (albedo[None] * e[:, :, None, None]).mean(1)
        classes = torch.full(observed.shape, NORMAL, dtype=torch.uint8)
        dark = (observed < opts.shadow_ratio * diffuse) | (shade < opts.attached_cos)
        if opts.cast_shadows:
            dark |= cast_shadows(z, configs, periodic=periodic) if cast is None else cast
        bright = observed > diffuse + opts.highlight_margin * scale
        classes[bright] = HIGHLIGHT
        classes[dark] = SHADOW
        weights = torch.ones_like(observed)
        weights[classes == SHADOW] = opts.shadow_weight
        weights[classes == HIGHLIGHT] = opts.highlight_weight
    return classes, weights


def cast_shadows(z: torch.Tensor, configs: torch.Tensor, *, periodic: bool = True) -> torch.Tensor:
    """(K, H, W) bool: each pixel's surface point is in cast shadow of height z (the renderer's
    test; beyond a free border the height extends outward)."""
    boundary = "periodic" if periodic else "clamp"
    return render(z, torch.ones(1, *z.shape), configs.to(torch.float32), boundary=boundary).shadow


# ----------------------------------------------------------------------------- solver


def _hit_grid(z: torch.Tensor, configs: torch.Tensor, periodic: bool = True) -> torch.Tensor | None:
    """Grid-sample coordinates (K, H, W, 2) of each rectified pixel's hit on height z, padded by 2."""
    if (configs[:, 2] == 0).all():
        return None
    h, w = z.shape
    boundary = "periodic" if periodic else "clamp"
    hit = render(z.detach(), torch.ones(1, h, w), configs.to(torch.float32), shadows=False, boundary=boundary).hit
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


def _start(name: str, images, lights, e, valid, periodic: bool = True):
    """Initial height (H, W) and albedo prior (C, H, W) of a named start; on a free boundary
    the normals are integrated inside the mask `valid` (H, W) with a free edge."""
    if name == "flat":
        return torch.zeros(images.shape[-2:]), images.mean(0) / e.mean(0)[:, None, None]
    trim = ROBUST_TRIM if name == "robust" else 0.0
    n0, rho0 = photometric_stereo(images, lights, e, drop_dark=trim, drop_bright=trim)
    z0 = integrate_normals(n0) if periodic else integrate_normals_masked(n0, valid > 0.5)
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
) -> HfsResult:
    """Height (H, W) and albedo (C, H, W) from images (K, C, H, W) under configs (K, 4) radians.

    mask (H, W) bool: pixels outside carry no data term. periodic: the surface tiles (a
    rectified tile); otherwise (a captured object) the height has a free boundary at the image
    border, its cast shadows see the border extended outward, and the start integrates the
    normals inside the mask. Deterministic (no random choice).
    With opts.specular="fit" a global GGX lobe joins the model (:func:`fit_lobe`, refitted
    between stages); it is returned as result.brdf.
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
    e = torch.ones(k, c) if intensity is None else intensity.to(torch.float32)
    images = images.to(torch.float32)
    valid = (torch.ones(h, w, dtype=torch.bool) if mask is None else mask).to(torch.float32)

    init = opts.init
    if init != "flat" and warnings:
        init = "flat"
        warnings.append("starting from a flat height: the baseline needs non-coplanar lights")
    z, albedo, lobe, classes, weights, energy = _solve_from(
        init, _levels(h, w, opts.levels), images, e, lights, views, configs, valid, periodic, opts
    )
    residual = _residual(images, e, lights, z, albedo, _hit_grid(z, configs, periodic), lobe, periodic)
    lit = (classes != SHADOW) & (valid > 0.5)
    rel = (residual[lit].square().mean().sqrt() / images.mean().clamp_min(1e-8)).item()
    glossy = lobe is not None and lobe.specular > 0
    if opts.specular == "fit" and init != "flat" and (glossy or rel > GLOSSY_RESIDUAL):
        # A glossy lobe bends the baseline's normals toward the half vectors, a basin the
        # descent does not leave (it may even hide the lobe); a flat start climbing the
        # pyramid often does better. Keep whichever explains the samples that neither
        # solution calls shadow better.
        other = _solve_from(
            "flat",
            _levels(h, w, max(opts.levels, GLOSSY_LEVELS)),
            images,
            e,
            lights,
            views,
            configs,
            valid,
            periodic,
            opts,
        )
        hits = _hit_grid(other[0], configs, periodic)
        other_residual = _residual(images, e, lights, *other[:2], hits, other[2], periodic)
        common = lit & (other[3] != SHADOW)
        mine, theirs = residual[common].square().mean().item(), other_residual[common].square().mean().item()
        log.info("residual from the %s start %.4g, from a flat start %.4g", init, mine, theirs)
        if theirs < mine:
            (z, albedo, lobe, classes, weights, energy), residual = other, other_residual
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
        brdf=Brdf() if lobe is None else Brdf(specular=lobe.specular, roughness=lobe.roughness),
    )


def _solve_from(start, levels, images, e, lights, views, configs, valid, periodic, opts):
    """Coarse to fine from a named start; returns z, albedo, lobe, classes, weights, energy rows."""
    z, rho0 = _start(start, images, lights, e, valid, periodic)
    pyramid = [(images, valid, rho0)]
    for _ in range(levels - 1):
        pyramid.append(tuple(_down(x) for x in pyramid[-1]))
        z = _down(z[None])[0] / 2
    energy: list = []
    for level in range(levels - 1, -1, -1):
        im, va, rho = pyramid[level]
        if z.shape != im.shape[-2:]:
            z = _up_height(z, im.shape[-2:], periodic)
        smooth_w = edge_weights(im, opts.edge_sigma)
        z, albedo, lobe, classes, weights = _solve_level(
            im, e, lights, views, configs, z, rho, va > 0.5, periodic, smooth_w, opts, level, energy
        )
    return z, albedo, lobe, classes, weights, energy


def _refit(images, e, lights, views, configs, z, albedo, rho0, smooth_w, opts, hits, valid, periodic, fit=True):
    """Between stages: the lobe (if fitted) from non-shadow samples, then the albedo and classes under it.

    Returns lobe (or None), albedo, classes, weights.
    """
    cast = cast_shadows(z, configs, periodic=periodic) if opts.cast_shadows else None
    classes, weights = classify(images, e, lights, z, albedo, opts, configs, hits, cast=cast, periodic=periodic)
    if opts.specular != "fit" or not fit:
        return None, albedo, classes, weights
    lobe = fit_lobe(images, e, lights, views, z, ((classes != SHADOW) & valid).float(), hits, periodic=periodic)
    with torch.no_grad():
        albedo = energy_terms(
            z, images, e, lights, weights * valid, rho0, opts.albedo_prior, smooth_w, 0.0, hits, lobe, periodic=periodic
        )[2]
    classes, weights = classify(images, e, lights, z, albedo, opts, configs, hits, lobe, cast, periodic=periodic)
    return lobe, albedo, classes, weights


def _solve_level(images, e, lights, views, configs, z0, rho0, valid, periodic, smooth_w, opts, level, energy):
    """Continuation stages at one pyramid level; appends to energy.

    Returns z, albedo, lobe (or None), classes, weights.
    """
    z = z0.clone().requires_grad_(True)
    hits = _hit_grid(z0, configs, periodic)
    # Not on a flat start: with every normal up, a lobe of the light direction alone "explains"
    # each image's overall brightness.
    lobe, _, classes, weights = _refit(
        images, e, lights, views, configs, z0, rho0, rho0, smooth_w, opts, hits, valid, periodic, bool(z0.std() > 0)
    )
    lam = opts.smoothness
    for stage in range(opts.stages):
        w_all = weights * valid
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

        def remembered():
            return next((r for r in recent if torch.equal(r[0], z)), None)

        def closure():
            hit = remembered()
            if hit is not None:
                z.grad = hit[2].clone()
                return hit[1]
            optimizer.zero_grad()
            data, smooth, _ = energy_terms(
                z, images, e, lights, w_all, rho0, opts.albedo_prior, smooth_w, lam, hits, lobe, periodic=periodic
            )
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
            hits = _hit_grid(z.detach(), configs, periodic)
            _, _, albedo = energy_terms(
                z, images, e, lights, w_all, rho0, opts.albedo_prior, smooth_w, lam, hits, lobe, periodic=periodic
            )
            lobe, albedo, classes, weights = _refit(
                images, e, lights, views, configs, z.detach(), albedo, rho0, smooth_w, opts, hits, valid, periodic
            )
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
    return z.detach(), albedo.detach(), lobe, classes, weights


def _residual(images, e, lights, z, albedo, hits, lobe, periodic=True):
    with torch.no_grad():
        shade, spec = _shading(z, lights, hits, lobe, periodic)
        pred = _predict(albedo, e, shade, None if spec is None else lobe.specular * spec)
        return (images - pred).square().mean(1).sqrt()
