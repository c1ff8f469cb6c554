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

from .brdf import MIN_COSINE, MIN_ROUGHNESS, coating_factors, ggx_lobe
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
#: The clear coat's index of refraction that :func:`fit_coat` tries: Mitsuba roughplastic's
#: default (polypropylene); plastics, lacquers and varnishes lie near it (1.45-1.6).
COATING_IOR = 1.49
#: Share of the uncoated lobe's squared residual the coat must remove to be kept: our own
#: (uncoated) truth must keep the uncoated model.
COATING_MIN_GAIN = 0.02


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


def _padded(n: torch.Tensor, periodic: bool) -> torch.Tensor:
    """Normals (3, H, W) padded by 2 texels, as the rectified hits' grid coordinates expect."""
    return F.pad(n[None], (2, 2, 2, 2), mode="circular" if periodic else "replicate")[0]


def _normal_field(z: torch.Tensor, k: int, hits: torch.Tensor | None, periodic: bool = True) -> torch.Tensor:
    """Normals (1 or K, 3, H, W) of height z at each pixel, or at its rectified hit (K, H, W, 2)."""
    n = normals_from_height(z, periodic=periodic)
    if hits is None:
        return n[None]
    padded = _padded(n, periodic)[None].expand(k, -1, -1, -1)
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
    """A global GGX lobe in the model: specular on the renderer's scale, views (K, 3) unit;
    coating: the index of a clear coat over it all (:class:`btftorch.brdf.Brdf`) or 0."""

    specular: float
    roughness: float
    views: torch.Tensor
    coating: float = 0.0


def shading(z, lights, hits, lobe: Lobe | None = None, periodic: bool = True):
    """max(0, n . l) (K, H, W) of height z, and the lobe's term per unit specular (or None);
    under a coated lobe both times what the coat lets through and reflects."""
    n = _normal_field(z, lights.shape[0], hits, periodic)
    cos_i = _dot(n, lights)
    if lobe is None or (lobe.specular <= 0 and lobe.coating <= 0):
        return cos_i.clamp_min(0), None
    cosines = _lobe_cosines(n, cos_i, lights, lobe.views)
    through, reflected = _coat(cosines, lights, lobe.views, lobe.coating)
    spec = ggx_lobe(*cosines, lobe.roughness) * reflected if lobe.specular > 0 else None
    return cos_i.clamp_min(0) * through, spec


def _coat(cosines, lights, views, coating: float):
    """:func:`btftorch.brdf.coating_factors` at the cosines :func:`_lobe_cosines` makes, with
    the lights' cosines with the half vectors (K, 1, 1)."""
    cos_lh = (lights * F.normalize(lights + views, dim=-1)).sum(-1)[:, None, None]
    return coating_factors(cosines[0], cosines[1], cos_lh, coating)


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
    sum_c w e I (K, N) hold the same in the images' dtype for the gradient."""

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
    # Few passes over (K, C, H W): each is some 100 MB at 512 x 512 x 16 samples.
    wei = img * w[:, None]
    ii = wei[0] * img[0]
    for i in range(1, k):
        ii.addcmul_(wei[i], img[i])
    wei.mul_(e64[:, :, None])
    wei_g = wei.to(images.dtype)
    return Moments(
        wei=wei,
        w=w,
        e2=e64.square(),
        ii=ii,
        prior=mu * prior.reshape(c, -1).double(),
        mu=mu,
        wei_g=wei_g,
        w_g=w.to(images.dtype),
        e2_g=e64.square().to(images.dtype),
        wei_c=wei_g.sum(1),
    )


#: Samples x pixels that one chunk of :class:`_ShadedData` holds: a chunk's temporaries (1 MB
#: in float32) stay in the cache and in reused heap memory; whole (K, H, W) temporaries at 512
#: x 512 and up exceed glibc's mmap threshold (32 MB), and each fresh one pays its page
#: faults. Measured at 512 x 16 and 1024 x 8: 2^18 about 8 % faster than 2^17.
CHUNK_ELEMENTS = 2**18


def _lobe_dirs(lights: torch.Tensor, lobe: Lobe | None) -> torch.Tensor:
    """(rows, K, 3): the lights, and with a lobe (specular > 0) the views and half vectors."""
    if lobe is not None and lobe.coating > 0:
        raise ValueError("the fused data term has no coat: a coated lobe needs the autograd data term")
    if lobe is None or lobe.specular <= 0:
        return lights[None]
    views = lobe.views.to(lights.dtype)
    return torch.stack((lights, views, F.normalize(lights + views, dim=-1)))


def _fused_normals(z: torch.Tensor, hits: torch.Tensor | None, periodic: bool):
    """The normals of z as :class:`_ShadedData` takes them, (3, H W) or padded (3, H + 4, W +
    4), and the grid (1, K H, W, 2) of the rectified hits (K, H, W, 2) or None."""
    n = normals_from_height(z, periodic=periodic)
    if hits is None:
        return n.reshape(3, -1), None
    return _padded(n, periodic), hits.reshape(1, -1, *hits.shape[2:])


def _sample(normals: torch.Tensor, grid: torch.Tensor | None, k: int) -> torch.Tensor:
    """The normals per pixel (3, N), or sampled at the hits (3, K, N), not normalised."""
    if grid is None:
        return normals
    return F.grid_sample(normals[None], grid, mode="bilinear", align_corners=True).view(3, k, -1)


def fast_shading(
    z: torch.Tensor, lights: torch.Tensor, hits: torch.Tensor | None, lobe: Lobe | None, periodic: bool = True
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`shading`'s values without a gradient, chunk by chunk and rounded differently,
    (K, H, W) each: max(0, n . l) and the lobe's term times its specular (or None)."""
    k = lights.shape[0]
    normals, grid = _fused_normals(z, hits, periodic)
    n = _sample(normals, grid, k)
    dirs = _lobe_dirs(lights.to(z.dtype), lobe)
    shade = n.new_empty(k, n.shape[-1])
    spec = None if dirs.shape[0] == 1 else torch.empty_like(shade)
    step = max(1, CHUNK_ELEMENTS // k)
    for sl in (slice(p, p + step) for p in range(0, n.shape[-1], step)):
        cos = _cosines(n[..., sl], dirs)[0]
        shade[:, sl] = cos[0].clamp_min(0)
        if spec is not None:
            spec[:, sl] = _ggx(cos, lobe.specular, lobe.roughness, False)[0]
    return shade.view(k, *z.shape), None if spec is None else spec.view(k, *z.shape)


def _cosines(n: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Cosines (rows, K, P) of dirs (rows, K, 3) with normals n: (3, P) unit, one per pixel
    for every sample, or (3, K, P) samples of them, normalised here (1 / |n| (K, P) returned)."""
    rows, k = dirs.shape[:2]
    if n.ndim == 2:
        return (dirs.reshape(-1, 3) @ n).reshape(rows, k, -1), None
    inv = (n[0] * n[0]).addcmul_(n[1], n[1]).addcmul_(n[2], n[2]).clamp_min_(1e-16).rsqrt_()
    cos = n.new_empty(rows, *n.shape[1:])
    for j in range(rows):
        d = dirs[j, :, :, None]
        torch.mul(n[0], d[:, 0], out=cos[j]).addcmul_(n[1], d[:, 1]).addcmul_(n[2], d[:, 2]).mul_(inv)
    return cos, inv


def _ggx(cos: torch.Tensor, specular: float, roughness: float, grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """specular * ggx_lobe (K, P) of cosines (3, K, P) (light, view, half), rounded
    differently; with grad also its derivatives by the three cosines (3, K, P).

    With c the cosines clamped as ggx_lobe clamps them, a2 the squared roughness, r = sqrt(a2
    + (1 - a2) c^2) and t = max(0, c_h)^2 (a2 - 1) + 1, the lobe is specular a2 c_i / ((c_i +
    r_i) (c_o + r_o) t^2) (the view's 1 / c_o cancels in its Smith term), and its logarithmic
    derivatives are a2 / (r_i c_i (c_i + r_i)), -(r_o + (1 - a2) c_o) / (r_o (c_o + r_o)) and
    4 (1 - a2) max(0, c_h) / t: 0 where a clamp binds."""
    a2 = max(roughness, MIN_ROUGHNESS) ** 2
    c = cos[:2].clamp_min(MIN_COSINE)
    r = c.square().mul_(1 - a2).add_(a2).sqrt_()
    cr = c + r
    half = cos[2].clamp_min(0)
    t = half.square().mul_(a2 - 1).add_(1)
    spec = ((specular * a2) * c[0]).div_(cr[0] * cr[1] * t.square()).masked_fill_(cos[0] <= 0, 0)
    if not grad:
        return spec, None
    dlog = torch.empty_like(cos)
    torch.reciprocal(r[0] * c[0] * cr[0], out=dlog[0]).mul_(a2)
    torch.div(r[1].add(c[1], alpha=1 - a2), r[1] * cr[1], out=dlog[1]).neg_()
    dlog[:2].masked_fill_(cos[:2] < MIN_COSINE, 0)
    torch.div(half.mul_(4 * (1 - a2)), t, out=dlog[2])
    return spec, dlog.mul_(spec)


def _contract(x: torch.Tensor, by: torch.Tensor) -> torch.Tensor:
    """sum_k x_kcp by_kp (C, P) of a chunk: its (K, C, P) product stays in the cache."""
    return (x * by[:, None]).sum(0)


class _ShadedData(torch.autograd.Function):
    """The data term with the albedo eliminated, from the normals and :class:`Moments`:
    forward(normals, moments, dirs, specular, roughness, grid) -> (data, albedo (C, H W)).

    normals (3, H W) per pixel, or (3, H + 4, W + 4) padded and sampled at the rectified hits
    grid (1, K H, W, 2); dirs (rows, K, 3) as :func:`_lobe_dirs` makes them. The shading
    (cosines, Lambert and GGX terms), the albedo, the data term and its gradient by the
    normals run chunk by chunk of pixels, the gradient in closed form, made in the forward
    pass while the chunk is in the cache (L-BFGS asks for it at every evaluation): in the
    direct form some 70 element-wise passes over (K, H, W) tensors and their autograd.

    With a = e s (shade s) and D = I - e L (L the lobe times specular), rho = (S_DA + mu
    rho_0) / den, den = S_AA + mu, and g = 2 (rho S_AA - S_DA), the derivatives of the term
    by S_DA, S_AA and S_DD are alpha = -2 rho + g / den, beta = rho^2 - g rho / den and 1;
    the chain rule through the sums gives the gradient by s and L, the cosines' by the
    normals, and a sample's normalisation n = m / |m| takes the radial part (n . dn =
    cosines . their gradient) off."""

    @staticmethod
    def forward(ctx, normals, m: Moments, dirs, specular: float, roughness: float, grid):
        k = dirs.shape[1]
        n = _sample(normals, grid, k)
        c, size = m.prior.shape
        albedo = n.new_empty(c, size)
        grad_n = torch.empty_like(n) if ctx.needs_input_grad[0] else None
        data = n.new_zeros((), dtype=torch.float64)
        step = max(1, CHUNK_ELEMENTS // k)
        for sl in (slice(p, p + step) for p in range(0, size, step)):
            cos, inv = _cosines(n[..., sl], dirs)
            shade = cos[0].clamp_min(0)
            s = shade.double()
            w, wei = m.w[:, sl], m.wei[..., sl]
            ws = w * s
            s_aa = m.e2.T @ (ws * s)
            s_da = _contract(wei, s)
            s_dd = m.ii[:, sl]
            spec = None
            if dirs.shape[0] == 3:
                spec, dspec = _ggx(cos, specular, roughness, grad_n is not None)
                lobe = spec.double()
                wl = w * lobe
                s_da -= m.e2.T @ (wl * s)
                s_dd = s_dd - 2 * _contract(wei, lobe) + m.e2.T @ (wl * lobe)
            den = s_aa + m.mu
            rho = (s_da + m.prior[:, sl]) / den
            data += (s_dd - 2 * rho * s_da + rho.square() * s_aa).sum()
            albedo[:, sl] = rho
            if grad_n is None:
                continue
            # 2 (rho S_AA - S_DA), from the definition of rho without the cancelling difference.
            g = 2 * (m.prior[:, sl] - m.mu * rho)
            alpha = (-2 * rho + g / den).to(n.dtype)
            beta = (rho.square() - g * rho / den).to(n.dtype)
            w = m.w_g[:, sl]
            d_s = (m.wei_g[..., sl] * alpha).sum(1).addcmul_(w * shade, m.e2_g @ beta, value=2)
            if spec is None:
                grad_cos = d_s.masked_fill_(cos[0] < 0, 0)[None]
            else:
                wl, e_alpha = w * spec, m.e2_g @ alpha
                d_s.addcmul_(wl, e_alpha, value=-1).masked_fill_(cos[0] < 0, 0)
                grad_cos = dspec.mul_(2 * wl * m.e2_g.sum(1, keepdim=True) - w * shade * e_alpha - 2 * m.wei_c[:, sl])
                grad_cos[0] += d_s
            _normals_grad(n[..., sl], dirs, cos, inv, grad_cos, grad_n[..., sl])
        ctx.save_for_backward(normals, grad_n, grid)
        ctx.samples = k
        ctx.mark_non_differentiable(albedo)
        return (data / k).to(n.dtype), albedo

    @staticmethod
    def backward(ctx, grad_data, _grad_albedo):
        normals, grad_n, grid = ctx.saved_tensors
        if grid is not None:
            # Linear in its gradient: the scale goes on after, on the smaller grid of normals.
            grad_n = torch.ops.aten.grid_sampler_2d_backward(
                grad_n.view(1, 3, *grid.shape[1:3]), normals[None], grid, 0, 0, True, [True, False]
            )[0][0]
        return grad_n * (grad_data / ctx.samples), None, None, None, None, None


def _normals_grad(
    n: torch.Tensor,
    dirs: torch.Tensor,
    cos: torch.Tensor,
    inv: torch.Tensor | None,
    grad_cos: torch.Tensor,
    out: torch.Tensor,
) -> None:
    """out (3, P) or (3, K, P): the gradient by the normals n of a function of their cosines
    cos with dirs (rows, K, 3), from its gradient grad_cos (rows, K, P) by them; inv: 1 / |n|
    of samples (which :func:`_cosines` normalised), None for unit normals per pixel."""
    rows, k = dirs.shape[:2]
    if inv is None:
        # One normal per pixel for every sample: the sum over them is a matrix product.
        torch.mm(dirs.reshape(-1, 3).T, grad_cos.reshape(rows * k, -1), out=out)
        return
    # The clamp of |m|^2 never binds: a height's normals have n_z > 0 and the samples are
    # convex combinations of them.
    radial = (cos * grad_cos).sum(0).mul_(inv)
    for i in range(3):
        row = torch.mul(grad_cos[0], dirs[0, :, i, None], out=out[i])
        for j in range(1, rows):
            row.addcmul_(grad_cos[j], dirs[j, :, i, None])
        row.addcmul_(n[i], radial, value=-1).mul_(inv)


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
    (:func:`data_moments`; those arguments are then not read) by :class:`_ShadedData`, the
    shading included and its gradient in closed form, instead of by autograd through the
    (K, C, H, W) products."""
    # Sums, not means: L-BFGS's gradient tolerance is absolute, and per-pixel means make the
    # gradient of a 256 x 256 map look converged before the first step.
    if moments is not None:
        normals, grid = _fused_normals(z, hits, periodic)
        dirs = _lobe_dirs(lights.to(z.dtype), lobe)
        specular, roughness = (0.0, 0.0) if dirs.shape[0] == 1 else (lobe.specular, lobe.roughness)
        data, albedo = _ShadedData.apply(normals, moments, dirs, specular, roughness, grid)
        smooth = lam * (smooth_w * _second_differences(z, periodic)).sum()
        return data, smooth, albedo.reshape(-1, *z.shape)
    shade, spec = shading(z, lights, hits, lobe, periodic)
    if spec is not None:
        spec = lobe.specular * spec
    albedo = _albedo(_diffuse_part(images, e, spec), e, shade, weights, prior, mu)
    pred = predict(albedo, e, shade, spec)
    data = (weights[:, None] * (images - pred).square()).sum() / images.shape[0]
    smooth = lam * (smooth_w * _second_differences(z, periodic)).sum()
    return data, smooth, albedo


def predict(albedo, e, shade, spec):
    """Modelled images (K, C, H, W): Lambert plus the lobe (spec (K, H, W) times specular, or None)."""
    diffuse = albedo[None] * shade[:, None]
    return e[:, :, None, None] * (diffuse if spec is None else diffuse + spec[:, None])


def fit_lobe(
    images, e, lights, views, z, albedo_weights, hits=None, *, grid=ROUGHNESS_GRID, periodic=True, coating=0.0
) -> Lobe:
    """The global GGX lobe (specular >= 0, roughness in grid's range) that best explains the images.

    For each roughness the albedo per pixel and channel and the one specular are a linear
    least-squares problem: projecting every pixel's samples off its albedo direction leaves a
    1D fit for the specular. The roughness is the best of the grid, refined by a golden-section
    search. albedo_weights (K, H, W) say which samples count (shadows none). coating: the
    lobe and the diffuse term under a clear coat of this index (0: none).
    No lobe (specular 0) unless the best one removes LOBE_MIN_GAIN of the squared residual.
    """
    return _fit_lobe(images, e, lights, views, z, albedo_weights, hits, grid, periodic, coating)[0]


def _fit_lobe(images, e, lights, views, z, albedo_weights, hits, grid, periodic, coating) -> tuple[Lobe, float]:
    """:func:`fit_lobe`'s lobe and the weighted squared residual it leaves."""
    with torch.no_grad():
        n = _normal_field(z, lights.shape[0], hits, periodic)
        cos_i = _dot(n, lights)
        # The cosines do not depend on the roughness: made once, not at each of some 30 fits.
        cosines = _lobe_cosines(n, cos_i, lights, views)
        through, reflected = _coat(cosines, lights, views, coating)
        shade = cos_i.clamp_min(0) * through
        diffuse = e[:, :, None, None] * shade[:, None]
        w = albedo_weights[:, None]
        den = (w * diffuse.square()).sum(0).clamp_min(1e-12)

        def off_albedo(x):
            return x - diffuse * ((w * diffuse * x).sum(0) / den)

        obs = off_albedo(images)
        none = Lobe(0.0, grid[0], views)
        err_none = (w * obs.square()).sum().item()
        if err_none <= (LOBE_MIN_RESIDUAL * images.mean().item()) ** 2 * (w.sum().item() * images.shape[1]):
            return none, err_none  # Lambert explains the images already

        def fit(roughness: float) -> tuple[float, float]:
            basis = off_albedo(e[:, :, None, None] * (ggx_lobe(*cosines, roughness) * reflected)[:, None])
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
    # A lobe that barely helps is the model bending to noise or shadow, not a highlight.
    if best_err < (1 - LOBE_MIN_GAIN) * err_none:
        return Lobe(ks, roughness, views, coating), best_err
    return none, err_none


def fit_coat(
    images, e, lights, views, z, lobe_weights, albedo_weights, hits, prior, mu, *, periodic=True
) -> tuple[Lobe, torch.Tensor] | None:
    """The lobe under a clear coat of COATING_IOR, and the albedo (C, H, W) under it, on height
    z, where they leave COATING_MIN_GAIN less squared residual than the uncoated lobe fitted the
    same way (:func:`fit_lobe`, lobe_weights (K, H, W): shadows 0); else None.

    The albedo is the data term's closed form (albedo_weights (K, H, W), prior (C, H, W) with
    weight mu). The height is the caller's: the solver's next stages solve it under the coat.
    """
    plain, err_plain = _fit_lobe(images, e, lights, views, z, lobe_weights, hits, ROUGHNESS_GRID, periodic, 0.0)
    coated, err_coated = _fit_lobe(
        images, e, lights, views, z, lobe_weights, hits, ROUGHNESS_GRID, periodic, COATING_IOR
    )
    if plain.specular <= 0 or coated.specular <= 0 or err_coated >= (1 - COATING_MIN_GAIN) * err_plain:
        return None
    with torch.no_grad():
        shade, spec = shading(z, lights, hits, coated, periodic)
        albedo = _albedo(_diffuse_part(images, e, coated.specular * spec), e, shade, albedo_weights, prior, mu)
    return coated, albedo


# ----------------------------------------------------------------------------- classification


def classify(
    images,
    e,
    lights,
    z,
    albedo,
    opts: HfsOptions,
    configs,
    hits=None,
    lobe=None,
    cast=None,
    *,
    periodic=True,
    fast: bool = False,
):
    """Classes and weights (K, H, W) of every sample under height z, albedo (C, H, W) and lobe.

    Highlights are samples brighter than the model's prediction (Lambert, plus the fitted
    lobe if any) by the margin: what the model cannot explain. cast (K, H, W) bool: the cast
    shadows of z if already known (otherwise rendered when opts.cast_shadows). fast: the
    shading by :func:`fast_shading` and the means over the channels by a matrix product (no
    (K, C, H, W) temporaries), rounded differently.
    """
    with torch.no_grad():
        if fast:
            c = e.shape[1]
            shade, spec = fast_shading(z, lights, hits, lobe, periodic)
            scale = (e @ albedo.reshape(c, -1)).div_(c).view_as(shade)
            diffuse = scale * shade if spec is None else (scale * shade).addcmul_(e.mean(1)[:, None, None], spec)
        else:
            shade, spec = shading(z, lights, hits, lobe, periodic)
            if spec is not None:
                spec = lobe.specular * spec
            diffuse = predict(albedo, e, shade, spec).mean(1)
            scale = (albedo[None] * e[:, :, None, None]).mean(1)
        observed = images.mean(1)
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
