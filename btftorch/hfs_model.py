"""The model of height from shading: its energy, the albedo eliminated in closed form, the
fitted glossy lobe, and the classes of samples (normal, shadow, highlight) with their weights.

:mod:`btftorch.hfs_solver` minimises this energy (its docstring states it); the functions here
are what one evaluation, one refit between stages and one classification compute.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import kornia
import torch
import torch.nn.functional as F

from .brdf import ggx_lobe
from .hfs_options import HfsOptions
from .metrics import normals_from_height
from .render import render

NORMAL, SHADOW, HIGHLIGHT = 0, 1, 2

#: Share of the squared residual a fitted lobe must explain to be kept.
LOBE_MIN_GAIN = 0.02
#: ... and no lobe is fitted where Lambert leaves under this relative RMS residual.
LOBE_MIN_RESIDUAL = 0.01
#: Roughness values tried when fitting the glossy lobe (GGX alpha, log-spaced 0.04 .. 0.5).
#: Rougher lobes vary with the normal almost like Lambert does and trade off against the
#: albedo: fitted to Lambertian images they take large, meaningless values.
ROUGHNESS_GRID = tuple(round(0.04 * 12.5 ** (i / 9), 4) for i in range(10))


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
    # unbind, not three selects: each select's backward writes a zero-filled (K, 3, H, W)
    # tensor (measured: 7 % of an evaluation at 512 x 512 x 16 views); the values are the same.
    nx, ny, nz = n.unbind(1)
    return nx * d[:, 0, None, None] + ny * d[:, 1, None, None] + nz * d[:, 2, None, None]


@dataclass(frozen=True)
class Lobe:
    """A global GGX lobe in the model: specular on the renderer's scale, views (K, 3) unit."""

    specular: float
    roughness: float
    views: torch.Tensor


def shading(z, lights, hits, lobe: Lobe | None = None, periodic: bool = True):
    """max(0, n . l) (K, H, W) of height z, and the lobe's term per unit specular (or None)."""
    n = _normal_field(z, lights.shape[0], hits, periodic)
    cos_i = _dot(n, lights)
    if lobe is None or lobe.specular <= 0:
        return cos_i.clamp_min(0), None
    return cos_i.clamp_min(0), ggx_lobe(*_lobe_cosines(n, cos_i, lights, lobe.views), lobe.roughness)


def _lobe_cosines(n, cos_i, lights, views):
    """The cosines ggx_lobe takes: of the normals n with the lights (cos_i, given), views and half vectors."""
    half = F.normalize(lights + views, dim=-1)
    return cos_i, _dot(n, views), _dot(n, half)


def _albedo(images, e, shade, weights, prior, mu):
    num = (weights[:, None] * images * e[:, :, None, None] * shade[:, None]).sum(0) + mu * prior
    den = (weights[:, None] * (e[:, :, None, None] * shade[:, None]) ** 2).sum(0) + mu
    return num / den


def _diffuse_part(images, e, spec):
    """The images less the lobe's prediction (spec (K, H, W) already times specular), or as is."""
    return images if spec is None else images - e[:, :, None, None] * spec[:, None]


@dataclass(frozen=True)
class Moments:
    """The sums over the samples that the data term needs and the height does not change,
    made once per stage by :func:`data_moments`. With a = e s (shade s) and D = I - e L (the
    lobe L, times specular), per pixel and channel sum_k w (D - rho a)^2 =
    S_DD - 2 rho S_DA + rho^2 S_AA, and each S is a contraction of s and L over the samples
    with these: wei = w e I (K, C, N), w (K, N), e2 = e^2 (K, C), ii = sum_k w I^2 (C, N);
    prior = mu rho_0 (C, N). Those are float64: the data term is their difference, which
    cancels to the residual. The gradient does not cancel so: wei_g, w_g, e2_g and wei_c =
    sum_c w e I (K, N) hold the same in the images' dtype for the backward pass."""

    wei: torch.Tensor
    w: torch.Tensor
    e2: torch.Tensor
    ii: torch.Tensor
    prior: torch.Tensor
    mu: float
    wei_g: torch.Tensor
    w_g: torch.Tensor
    e2_g: torch.Tensor
    wei_c: torch.Tensor


def data_moments(images, e, weights, prior, mu) -> Moments:
    """The Moments of images (K, C, H, W), intensities e (K, C), weights (K, H, W), albedo prior (C, H, W)."""
    k, c = images.shape[:2]
    img = images.reshape(k, c, -1).double()
    w = weights.reshape(k, -1).double()
    e64 = e.double()
    wei = w[:, None] * e64[:, :, None] * img
    wei_g = wei.to(images.dtype)
    return Moments(
        wei=wei,
        w=w,
        e2=e64.square(),
        ii=(w[:, None] * img.square()).sum(0),
        prior=mu * prior.reshape(c, -1).double(),
        mu=mu,
        wei_g=wei_g,
        w_g=w.to(images.dtype),
        e2_g=e64.square().to(images.dtype),
        wei_c=wei_g.sum(1),
    )


def _contract(x: torch.Tensor, by: torch.Tensor) -> torch.Tensor:
    """sum_k x_kcn by_kn (C, N): one pass over x, where x * by[:, None] would write a (K, C, N) tensor."""
    out = x[0] * by[0]
    for i in range(1, x.shape[0]):
        out.addcmul_(x[i], by[i])
    return out


class _MomentData(torch.autograd.Function):
    """The data term with the albedo eliminated, from :class:`Moments`: forward(shade (K, H,
    W), spec (K, H, W) times specular or None, moments) -> (data, albedo (C, H, W)).

    A few contractions over the samples instead of some 30 passes over (K, C, H, W) tensors
    and their autograd: the same value and gradient, rounded differently (BENCHMARKS.md,
    issue 20: half the CPU of an evaluation with its gradient at 512 x 512, 16 oblique
    samples). With rho = (S_DA + mu rho_0) / den, den = S_AA + mu, and g = 2 (rho S_AA - S_DA),
    the derivatives by S_DA, S_AA and S_DD are alpha = -2 rho + g / den, beta = rho^2 - g rho /
    den and 1, and the chain rule through the contractions gives the gradient by s and L."""

    @staticmethod
    def forward(ctx, shade, spec, m: Moments):
        k, h, w = shade.shape
        s = shade.reshape(k, -1).double()
        ws = m.w * s
        s_aa = m.e2.T @ (ws * s)
        s_da = _contract(m.wei, s)
        s_dd = m.ii
        if spec is not None:
            lobe = spec.reshape(k, -1).double()
            wl = m.w * lobe
            s_da = s_da - m.e2.T @ (wl * s)
            s_dd = s_dd - 2 * _contract(m.wei, lobe) + m.e2.T @ (wl * lobe)
        den = s_aa + m.mu
        rho = (s_da + m.prior) / den
        data = (s_dd - 2 * rho * s_da + rho.square() * s_aa).sum() / k
        # 2 (rho S_AA - S_DA), from the definition of rho without the cancelling difference.
        g = 2 * (m.prior - m.mu * rho)
        alpha = (-2 * rho + g / den).to(shade.dtype)
        beta = (rho.square() - g * rho / den).to(shade.dtype)
        ctx.save_for_backward(shade, spec, alpha, beta)
        ctx.m = m
        albedo = rho.to(shade.dtype).reshape(-1, h, w)
        ctx.mark_non_differentiable(albedo)
        return data.to(shade.dtype), albedo

    @staticmethod
    def backward(ctx, grad_data, _grad_albedo):
        shade, spec, alpha, beta = ctx.saved_tensors
        m = ctx.m
        k = shade.shape[0]
        s = shade.reshape(k, -1)
        scale = grad_data / k
        e_alpha = m.e2_g @ alpha  # (K, N)
        d_s = sum(m.wei_g[:, i] * alpha[i] for i in range(alpha.shape[0])) + 2 * m.w_g * s * (m.e2_g @ beta)
        d_spec = None
        if spec is not None:
            lobe = spec.reshape(k, -1)
            d_s = d_s - m.w_g * lobe * e_alpha
            d_spec = scale * (2 * m.w_g * lobe * m.e2_g.sum(1, keepdim=True) - m.w_g * s * e_alpha - 2 * m.wei_c)
            d_spec = d_spec.reshape(spec.shape)
        return (scale * d_s).reshape(shade.shape), d_spec, None


def energy_terms(
    z,
    images,
    e,
    lights,
    weights,
    prior,
    mu,
    smooth_w,
    lam,
    hits=None,
    lobe=None,
    *,
    periodic=True,
    moments: Moments | None = None,
):
    """(data, smoothness, albedo) of height z under the current weights; see the module docstring.

    periodic: the height tiles; otherwise its border is free (one-sided slopes there).
    moments: the data term from these sums of images, e, weights, prior and mu
    (:func:`data_moments`; those arguments are then not read) by :class:`_MomentData`, its
    gradient in closed form, instead of by autograd through the (K, C, H, W) products."""
    shade, spec = shading(z, lights, hits, lobe, periodic)
    if spec is not None:
        spec = lobe.specular * spec
    # Sums, not means: L-BFGS's gradient tolerance is absolute, and per-pixel means make the
    # gradient of a 256 x 256 map look converged before the first step.
    if moments is not None:
        data, albedo = _MomentData.apply(shade, spec, moments)
        smooth = lam * (smooth_w * _second_differences(z, periodic)).sum()
        return data, smooth, albedo
    albedo = _albedo(_diffuse_part(images, e, spec), e, shade, weights, prior, mu)
    pred = predict(albedo, e, shade, spec)
    data = (weights[:, None] * (images - pred).square()).sum() / images.shape[0]
    smooth = lam * (smooth_w * _second_differences(z, periodic)).sum()
    return data, smooth, albedo


def predict(albedo, e, shade, spec):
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
        n = _normal_field(z, lights.shape[0], hits, periodic)
        cos_i = _dot(n, lights)
        # The cosines do not depend on the roughness: made once, not at each of some 30 fits.
        cosines = _lobe_cosines(n, cos_i, lights, views)
        shade = cos_i.clamp_min(0)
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
            basis = off_albedo(e[:, :, None, None] * ggx_lobe(*cosines, roughness)[:, None])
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
        shade, spec = shading(z, lights, hits, lobe, periodic)
        if spec is not None:
            spec = lobe.specular * spec
        diffuse = predict(albedo, e, shade, spec).mean(1)
        observed = images.mean(1)
        scale = (albedo[None] * e[:, :, None, None]).mean(1)
        classes = torch.full(observed.shape, NORMAL, dtype=torch.uint8, device=observed.device)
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
    return render(z, torch.ones(1, *z.shape, device=z.device), configs.to(torch.float32), boundary=boundary).shadow
