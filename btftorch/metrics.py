"""Accuracy figures on tensors: normals, heights, images, texture statistics. The bottom
layer: no stage imports.

Normals of a height map follow the renderer's convention (central differences on the
periodic grid, y up), so a recovered map and its ground truth are compared like for like.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import kornia
import torch
import torch.nn.functional as F

from .errors import BtfInputError
from .heightfield import height_slopes


def normals_from_height(height: torch.Tensor, *, periodic: bool = True) -> torch.Tensor:
    """Unit normals (3, H, W) of a height map (H, W) in texels: (-dh/dx, -dh/dy, 1); a map
    that does not tile takes one-sided differences at its border (see height_slopes)."""
    dh_dx, dh_dy = height_slopes(height, periodic=periodic)
    # The norm is known in closed form; torch's norm over the leading dim is ~10x slower.
    inv = torch.rsqrt(1 + dh_dx.square() + dh_dy.square())
    return torch.stack((-dh_dx * inv, -dh_dy * inv, inv))


def angular_error(n_est: torch.Tensor, n_true: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Angle (degrees) between unit normal fields (3, H, W), per pixel (H, W), or the masked values."""
    cos = (n_est * n_true).sum(0).clamp(-1, 1)
    err = torch.rad2deg(torch.acos(cos))
    return err[mask] if mask is not None else err


def normal_error_stats(n_est: torch.Tensor, n_true: torch.Tensor, mask: torch.Tensor | None = None) -> dict:
    """Mean and median angular error (degrees) of normal fields (3, H, W)."""
    err = angular_error(n_est, n_true, mask).reshape(-1).double()
    return {"normal_mean_deg": err.mean().item(), "normal_median_deg": err.median().item()}


def height_rmse(h_est: torch.Tensor, h_true: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """RMSE (texels) of two height maps (H, W) after removing each one's mean (over the mask)."""
    if mask is None:
        mask = torch.ones_like(h_true, dtype=torch.bool)
    a = h_est[mask].double()
    b = h_true[mask].double()
    return ((a - a.mean()) - (b - b.mean())).square().mean().sqrt().item()


def psnr(images: torch.Tensor, reference: torch.Tensor, *, peak: float = 1.0) -> float:
    """PSNR (dB) of images against a reference of the same shape; peak 1 = white Lambertian."""
    return kornia.metrics.psnr(images.float(), reference.float(), peak).item()


def ssim_map(images: torch.Tensor, reference: torch.Tensor, *, window: int = 7, peak: float = 1.0) -> torch.Tensor:
    """Per-pixel SSIM (N, C, H, W) (kornia, Gaussian window) of images against a reference of the same shape."""
    return kornia.metrics.ssim(images.float(), reference.float(), window, max_val=peak)


def ssim(
    images: torch.Tensor,
    reference: torch.Tensor,
    *,
    window: int = 7,
    peak: float = 1.0,
    mask: torch.Tensor | None = None,
) -> float:
    """Mean SSIM (kornia, Gaussian window) of images (N, C, H, W) against a reference of the same shape.

    mask: (H, W) bool, the valid texels; the mean is then over the texels whose whole window
    is valid (a window that reaches an invalid texel would carry its values in).
    """
    values = ssim_map(images, reference, window=window, peak=peak)
    if mask is None:
        return values.mean().item()
    inside = -torch.nn.functional.max_pool2d(-mask.float()[None, None], window, stride=1, padding=window // 2)
    return values[(inside[0, 0] > 0.5).expand_as(values)].mean().item()


def masked_psnr(images: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor, *, peak: float = 1.0) -> float:
    """PSNR (dB) over the texels of mask (H, W) or (N, H, W) bool, all channels of images (N, C, H, W).

    >>> a = torch.zeros(1, 3, 4, 4); b = a.clone(); b[..., 0] = 1.0
    >>> mask = torch.ones(4, 4, dtype=torch.bool); mask[:, 0] = False
    >>> masked_psnr(a, b, mask)
    120.0
    """
    m = (mask[None] if mask.ndim == 2 else mask)[:, None].expand_as(images)
    mse = (images - reference)[m].double().square().mean().clamp_min(1e-12)
    return float(10 * torch.log10(peak**2 / mse))


# ----------------------------------------------------------------------------- texture statistics
#
# Figures that compare a synthesised texture with its exemplar, for textures of different
# sizes: (H, W) maps or (C, H, W) stacks of channels (the same C on both sides). Spectra and
# autocorrelations treat a texture as one period of a tiling (circular FFT), as the height
# maps of docs/CONVENTIONS.md are; patches never wrap, so the patch figures do not
# assume it.


def _texture(name: str, x) -> torch.Tensor:
    """(C, H, W) float64 view of a finite texture (H, W) or (C, H, W); BtfInputError else."""
    if not isinstance(x, torch.Tensor) or x.dim() not in (2, 3) or x.numel() == 0:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise BtfInputError(f"{name} must be a non-empty tensor (H, W) or (C, H, W), got {shape}")
    if x.is_complex() or not bool(torch.isfinite(x).all()):
        raise BtfInputError(f"{name} must hold finite real values (NaN or Inf found)")
    x = x.detach().to(torch.float64)
    return x[None] if x.dim() == 2 else x


def _pair(a, b, names=("a", "b")) -> tuple[torch.Tensor, torch.Tensor]:
    a, b = _texture(names[0], a), _texture(names[1], b)
    if a.shape[0] != b.shape[0]:
        raise BtfInputError(
            f"{names[0]} and {names[1]} must have the same number of channels, got {a.shape[0]} and {b.shape[0]}"
        )
    return a, b


def histogram_wasserstein(a: torch.Tensor, b: torch.Tensor) -> float:
    """1D Wasserstein-1 distance between the value distributions of two textures.

    W1 = integral of |F_a(v) - F_b(v)| dv over the values v (F the empirical CDFs), exact for
    any two sample sizes; per channel, then averaged over channels. Units of the values
    (texels for heights): b = a + c scores exactly |c|.

    Examples
    --------
    >>> a = torch.arange(16.0).reshape(4, 4)
    >>> round(histogram_wasserstein(a, a + 0.5), 6)
    0.5
    """
    a, b = _pair(a, b)
    total = 0.0
    for ca, cb in zip(a.flatten(1), b.flatten(1)):  # loop over channels
        sa, sb = ca.sort().values, cb.sort().values
        grid = torch.cat((sa, sb)).sort().values
        cdf_a = torch.searchsorted(sa, grid[:-1], right=True).double() / sa.numel()
        cdf_b = torch.searchsorted(sb, grid[:-1], right=True).double() / sb.numel()
        total += float(((cdf_a - cdf_b).abs() * grid.diff()).sum())
    return total / a.shape[0]


def radial_log_spectrum(texture: torch.Tensor, *, bins: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """Radially averaged power spectrum of a texture (H, W) or (C, H, W), log10.

    The power is |FFT(x - mean)|^2 / (H W) (so its mean over all frequencies is the
    variance, whatever the size) averaged over rings of the frequency magnitude in cycles
    per texel: ``bins`` equal rings over (0, 0.5]. The frequency axis is the same for every
    size, so profiles of textures of different sizes compare directly. Returns (log10 power
    (C, bins), count (bins,)): rings that hold no frequency of this size have count 0 and
    power -inf.

    Examples
    --------
    >>> x = torch.cos(2 * torch.pi * torch.arange(32.0) / 4).expand(32, 32)  # 0.25 cycles/texel
    >>> logp, count = radial_log_spectrum(x, bins=8)
    >>> int(logp[0].argmax())  # ring 3 of 8 holds (0.1875, 0.25]
    3
    """
    x = _texture("texture", texture)
    bins = _positive_int("bins", bins)
    c, h, w = x.shape
    power = torch.fft.fft2(x - x.mean(dim=(1, 2), keepdim=True)).abs().square() / (h * w)
    f = torch.sqrt(
        torch.fft.fftfreq(h, dtype=torch.float64, device=x.device)[:, None] ** 2
        + torch.fft.fftfreq(w, dtype=torch.float64, device=x.device)[None, :] ** 2
    )
    ring = torch.ceil(f * (2 * bins)).long() - 1  # ring i holds (i, i + 1] / (2 bins)
    inside = (f > 0) & (ring < bins)
    ring = ring[inside]
    count = torch.bincount(ring, minlength=bins)
    total = torch.zeros((c, bins), dtype=torch.float64, device=x.device).index_add_(1, ring, power[:, inside])
    mean = total / count.clamp_min(1)
    return torch.where(count > 0, torch.log10(mean), -torch.inf), count


def spectrum_distance(a: torch.Tensor, b: torch.Tensor, *, bins: int = 32) -> float:
    """RMS difference (decades, log10) of the radial power spectra of two textures.

    Over the rings that both sizes populate (see :func:`radial_log_spectrum`) and over
    channels. Power below 1e-6 of the larger variance counts as that floor (60 dB: finer
    ripples are invisible in a height map), so smooth and flat textures score finitely.
    A 2 x 2 tiling of a texture scores near 0 against it (its power sits at every other
    frequency, four times as strong: the same on average over a ring, up to how the ring
    cuts the two frequency grids; about 0.01 for 128 x 128 height maps, where another
    sample of the same family scores about 0.1 and shuffled texels 0.6 to 5).

    Examples
    --------
    >>> x = torch.randn(32, 32, generator=torch.Generator().manual_seed(0))
    >>> spectrum_distance(x, x) == 0.0, spectrum_distance(x, x.repeat(2, 2), bins=8) < 0.05
    (True, True)
    """
    ta, tb = _pair(a, b)
    la, ca = radial_log_spectrum(ta, bins=bins)
    lb, cb = radial_log_spectrum(tb, bins=bins)
    both = (ca > 0) & (cb > 0)
    if not bool(both.any()):
        raise BtfInputError(f"spectrum_distance: no frequency ring in common with bins={bins}; use fewer bins")
    floor = math.log10(max(float(ta.var()), float(tb.var()), 1e-300)) - 6.0
    diff = la[:, both].clamp_min(floor) - lb[:, both].clamp_min(floor)
    return float(diff.square().mean().sqrt())


def autocorrelation(texture: torch.Tensor, *, lag: int = 16) -> torch.Tensor:
    """Normalised circular autocorrelation of a texture, lags -lag..lag: (C, 2 lag + 1, 2 lag + 1).

    Per channel: the autocovariance (via FFT, the texture taken as one period) over the
    variance, so the centre (lag 0) is 1; a constant channel gives zeros. ``lag`` must be
    below half of both sides.

    Examples
    --------
    >>> x = torch.randn(64, 64, generator=torch.Generator().manual_seed(0))
    >>> r = autocorrelation(x, lag=2)
    >>> tuple(r.shape), float(r[0, 2, 2])
    ((1, 5, 5), 1.0)
    """
    x = _texture("texture", texture)
    _, h, w = x.shape
    lag = _positive_int("lag", lag)
    if 2 * lag >= min(h, w):
        raise BtfInputError(f"lag must be below half the texture's smaller side, got lag={lag} for a {h}x{w} texture")
    x = x - x.mean(dim=(1, 2), keepdim=True)
    acov = torch.fft.ifft2(torch.fft.fft2(x).abs().square()).real / (h * w)
    var = acov[:, :1, :1]
    k = torch.arange(-lag, lag + 1, device=x.device)
    window = acov[:, (k % h)[:, None], (k % w)[None, :]]
    return torch.where(var > 0, window / var.clamp_min(1e-300), torch.zeros_like(window))


def autocorrelation_distance(a: torch.Tensor, b: torch.Tensor, *, lag: int = 16) -> float:
    """RMS difference of the normalised autocorrelations (lags -lag..lag) of two textures.

    Dimensionless (autocorrelations lie in [-1, 1]); textures of different sizes compare on
    the same window of lags in texels.

    Examples
    --------
    >>> x = torch.randn(32, 32, generator=torch.Generator().manual_seed(0))
    >>> autocorrelation_distance(x, x.repeat(2, 3), lag=8) < 1e-9
    True
    """
    ta, tb = _pair(a, b)
    return float((autocorrelation(ta, lag=lag) - autocorrelation(tb, lag=lag)).square().mean().sqrt())


class NearestPatches(NamedTuple):
    """Nearest-neighbour patches between an output and an exemplar (see :func:`nearest_patches`).

    All patches are whole (no wrap); a patch is named by its top-left texel.
    """

    #: (h, w) RMS per-value distance of each output patch to its nearest exemplar patch, in
    #: units of the exemplar's standard deviation; h, w = H - patch + 1, W - patch + 1.
    output_dist: torch.Tensor
    #: (2, h, w) int64 (row, col) of the nearest exemplar patch of each output patch.
    source: torch.Tensor
    #: (he, we) distance of each exemplar patch to its nearest output patch (same units).
    exemplar_dist: torch.Tensor


def _patches(x: torch.Tensor, patch: int) -> torch.Tensor:
    """(L, C patch^2) float32 whole patches of (C, H, W), row-major over their top-left texel."""
    return F.unfold(x[None].float(), patch)[0].T.contiguous()


def nearest_patches(
    output: torch.Tensor, exemplar: torch.Tensor, *, patch: int = 7, chunk: int = 1 << 22
) -> NearestPatches:
    """Nearest patches both ways between ``output`` and ``exemplar`` ((H, W) or (C, H, W)).

    Each channel of both textures is centred and divided by the exemplar's standard
    deviation of that channel, so distances read the same for every family; the distance of
    two patches is the RMS difference of their values. Exhaustive: unfold, then torch.cdist
    over blocks of output patches of at most ``chunk`` distances each.

    Examples
    --------
    >>> ex = torch.randn(16, 16, generator=torch.Generator().manual_seed(0))
    >>> nn = nearest_patches(ex[2:12, 3:13], ex, patch=5)
    >>> nn.source[:, 0, 0].tolist(), float(nn.output_dist.max()) < 1e-2
    ([2, 3], True)
    """
    out, ex = _pair(output, exemplar, ("output", "exemplar"))
    patch = _positive_int("patch", patch)
    for name, t in (("output", out), ("exemplar", ex)):
        if min(t.shape[1:]) < patch:
            raise BtfInputError(f"{name} ({t.shape[1]}x{t.shape[2]}) is smaller than the patch ({patch}x{patch})")
    mean = ex.mean(dim=(1, 2), keepdim=True)
    std = ex.std(dim=(1, 2), keepdim=True).clamp_min(1e-12)
    po = _patches((out - mean) / std, patch)
    pe = _patches((ex - mean) / std, patch)
    dim = po.shape[1]
    step = max(1, int(chunk) // pe.shape[0])
    out_d, out_i = [], []
    ex_d = torch.full((pe.shape[0],), torch.inf, device=pe.device)
    for i0 in range(0, po.shape[0], step):  # blocks of output patches bound the memory
        d = torch.cdist(po[i0 : i0 + step], pe, compute_mode="use_mm_for_euclid_dist")
        best = d.min(dim=1)
        out_d.append(best.values)
        out_i.append(best.indices)
        ex_d = torch.minimum(ex_d, d.min(dim=0).values)
    h, w = out.shape[1] - patch + 1, out.shape[2] - patch + 1
    we = ex.shape[2] - patch + 1
    idx = torch.cat(out_i).reshape(h, w)
    scale = 1.0 / math.sqrt(dim)
    return NearestPatches(
        output_dist=torch.cat(out_d).reshape(h, w) * scale,
        source=torch.stack((idx // we, idx % we)),
        exemplar_dist=ex_d.reshape(ex.shape[1] - patch + 1, we) * scale,
    )


def copy_offsets(source: torch.Tensor, *, period: tuple[int, int] | None = None) -> torch.Tensor:
    """Copy offsets (2, h, w) int64 = source - own position of a source map (2, h, w).

    ``source`` holds the (row, col) each texel (or patch) was copied from: the
    ``source`` of :func:`nearest_patches`, or the source map of a synthesis. ``period``
    (exemplar rows, cols): take offsets modulo it, for sources into a periodic exemplar
    (a copy that runs across the exemplar's wrap keeps one offset).

    Examples
    --------
    >>> src = torch.stack(torch.meshgrid(torch.arange(3), torch.arange(3), indexing="ij")) + 5
    >>> copy_offsets(src, period=(4, 4))[:, 0, 0].tolist()
    [1, 1]
    """
    if source.dim() != 3 or source.shape[0] != 2:
        raise BtfInputError(f"source must be (2, h, w), got {tuple(source.shape)}")
    h, w = source.shape[1:]
    rows, cols = torch.arange(h, device=source.device), torch.arange(w, device=source.device)
    grid = torch.stack(torch.meshgrid(rows, cols, indexing="ij"))
    off = source.long() - grid
    if period is not None:
        off = off % torch.tensor(period, dtype=torch.long, device=off.device).view(2, 1, 1)
    return off


def constant_regions(offset: torch.Tensor) -> torch.Tensor:
    """Labels (h, w) int64 of the 4-connected regions of equal value of a field (k, h, w).

    A region's label is the smallest row-major index of its texels. Label propagation on the
    whole image at once: each round takes the smallest label among equal neighbours, then
    follows labels to their labels (pointer jumping), so a region of diameter n settles in
    about log n rounds; the loop is over rounds only.

    Examples
    --------
    >>> f = torch.tensor([[[0, 0, 1], [1, 0, 1], [0, 1, 1]]])
    >>> constant_regions(f).tolist()
    [[0, 0, 2], [3, 0, 2], [6, 2, 2]]
    """
    if offset.dim() != 3:
        raise BtfInputError(f"offset must be (k, h, w), got {tuple(offset.shape)}")
    _, h, w = offset.shape
    same_right = (offset[:, :, 1:] == offset[:, :, :-1]).all(0)
    same_down = (offset[:, 1:, :] == offset[:, :-1, :]).all(0)
    lab = torch.arange(h * w, device=offset.device).reshape(h, w)
    while True:
        new = lab.clone()
        new[:, 1:] = torch.where(same_right, torch.minimum(new[:, 1:], lab[:, :-1]), new[:, 1:])
        new[:, :-1] = torch.where(same_right, torch.minimum(new[:, :-1], lab[:, 1:]), new[:, :-1])
        new[1:, :] = torch.where(same_down, torch.minimum(new[1:, :], lab[:-1, :]), new[1:, :])
        new[:-1, :] = torch.where(same_down, torch.minimum(new[:-1, :], lab[1:, :]), new[:-1, :])
        flat = new.flatten()
        # labels point at texels of the same region, so following them stays in the region
        flat = flat[flat[flat]]
        new = flat.reshape(h, w)
        if torch.equal(new, lab):
            return lab
        lab = new


def copy_regions(offset: torch.Tensor, *, exemplar_area: int, large: float = 0.05) -> dict[str, float]:
    """Verbatim-copy figures of a copy-offset field (2, h, w) (see :func:`copy_offsets`).

    A verbatim copy is a connected region of equal copy offset. Returns
    ``largest_copy``: the largest region's area over ``exemplar_area`` (texels; 1 means a
    region as large as the exemplar) and ``large_copy_share``: the fraction of the field's
    texels that lie in regions of at least ``large`` x exemplar_area.

    Examples
    --------
    >>> off = torch.zeros(2, 4, 4, dtype=torch.long)
    >>> off[:, :, 2:] = 1  # two 4 x 2 copies
    >>> copy_regions(off, exemplar_area=16, large=0.25)
    {'largest_copy': 0.5, 'large_copy_share': 1.0}
    """
    if not (isinstance(exemplar_area, int) and exemplar_area > 0):
        raise BtfInputError(f"exemplar_area must be a positive int, got {exemplar_area!r}")
    large = float(large)
    if not 0.0 < large <= 1.0:
        raise BtfInputError(f"large must lie in (0, 1], got {large!r}")
    lab = constant_regions(offset).flatten()
    size = torch.bincount(lab, minlength=lab.numel())
    return {
        "largest_copy": float(size.max()) / exemplar_area,
        "large_copy_share": float((size[lab] >= large * exemplar_area).double().mean()),
    }


def texture_metrics(
    output: torch.Tensor, exemplar: torch.Tensor, *, patch: int = 7, lag: int = 16, bins: int = 32, large: float = 0.05
) -> dict[str, float]:
    """All texture figures of ``output`` against ``exemplar`` ((H, W) or (C, H, W)) as floats.

    ``hist_w1`` (value units), ``spectrum_dist`` (decades), ``autocorr_dist``, ``coherence``
    (mean distance of output patches to their nearest exemplar patch, exemplar std units),
    ``completeness`` (the same from exemplar patches to the output), ``largest_copy`` and
    ``large_copy_share`` (from the nearest-patch offsets; see :func:`copy_regions`). The
    ``lag`` is clipped to below half the smaller side of either texture.

    Examples
    --------
    >>> ex = torch.randn(24, 24, generator=torch.Generator().manual_seed(0))
    >>> m = texture_metrics(ex, ex, patch=5, lag=4)
    >>> m["hist_w1"], m["spectrum_dist"], m["largest_copy"] > 0.6
    (0.0, 0.0, True)
    """
    out, ex = _pair(output, exemplar, ("output", "exemplar"))
    lag = min(_positive_int("lag", lag), (min(out.shape[1:] + ex.shape[1:]) - 1) // 2)
    nn = nearest_patches(out, ex, patch=patch)
    figures = {
        "hist_w1": histogram_wasserstein(out, ex),
        "spectrum_dist": spectrum_distance(out, ex, bins=bins),
        "autocorr_dist": autocorrelation_distance(out, ex, lag=max(lag, 1)),
        "coherence": float(nn.output_dist.mean()),
        "completeness": float(nn.exemplar_dist.mean()),
    }
    figures.update(copy_regions(copy_offsets(nn.source), exemplar_area=ex.shape[1] * ex.shape[2], large=large))
    return figures


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise BtfInputError(f"{name} must be a positive int, got {value!r}")
    return value
