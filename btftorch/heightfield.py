"""Periodic height fields on the texel grid: wrapping, slopes and their normals, bilinear and
bicubic sampling.

The geometry both ray marchers (:mod:`btftorch.render` in texture space, :mod:`btftorch.surfaces`
on quadrics) and the BTF lookup of :mod:`btftorch.scene` share. A field (H, W) or (H, W, K)
holds values at texel centres; texel coordinates (col, row) are continuous, texel (c, r) at
(c, r), and wrap with periods W and H. Between centres a field is bilinear, or Catmull-Rom
bicubic where asked (third-order accurate, may overshoot its taps).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def wrap(x: torch.Tensor, period: float) -> torch.Tensor:
    """x modulo period in [0, period); a tiny negative x would otherwise round to period."""
    xw = x - torch.floor(x / period) * period
    return torch.where(xw >= period, xw - period, xw)


def height_slopes(height: torch.Tensor, *, periodic: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Surface-frame slopes (dh/dx, dh/dy) of a height map (..., H, W) in texels.

    Central differences; y is up, so dh/dy = -dh/drow. A periodic map wraps around; otherwise
    (a free border, at least 2 x 2) the border texels take one-sided differences.

    >>> ramp = torch.arange(4.0).expand(3, 4)
    >>> height_slopes(ramp, periodic=False)[0][0].tolist(), height_slopes(ramp)[0][0].tolist()
    ([1.0, 1.0, 1.0, 1.0], [-1.0, 1.0, 1.0, -1.0])
    """
    if not periodic:
        return torch.gradient(height, dim=-1)[0], -torch.gradient(height, dim=-2)[0]
    dh_dx = 0.5 * (torch.roll(height, -1, -1) - torch.roll(height, 1, -1))
    dh_dy = -0.5 * (torch.roll(height, -1, -2) - torch.roll(height, 1, -2))
    return dh_dx, dh_dy


def slope_normal(
    h_u: torch.Tensor, h_v: torch.Tensor, frame: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
) -> torch.Tensor:
    """Unit normals (..., 3) of a surface displaced by h along the normal n of a local frame
    (tangent t, bitangent b, n; each (..., 3)), from the slopes h_u, h_v (...,) along t and b:
    n - h_u t - h_v b, normalised. frame None: the texture-space heightfield, the plane case
    (t, b, n) = (x, y, z), where the normal is (-h_u, -h_v, 1) without the products.

    >>> slope_normal(torch.tensor([0.75]), torch.tensor([0.0])).tolist()
    [[-0.6000000238418579, -0.0, 0.800000011920929]]
    """
    if frame is None:
        return F.normalize(torch.stack((-h_u, -h_v, torch.ones_like(h_u)), -1), dim=-1)
    t, b, n = frame
    return F.normalize(n - h_u[..., None] * t - h_v[..., None] * b, dim=-1)


def neighbourhoods(table: torch.Tensor, size: int) -> torch.Tensor:
    """(size^2, H * W): the size x size texels (periodic, row-major) from each texel on; size
    2 gives the corners (h00, h01, h10, h11) of each bilinear cell (:func:`bilinear_corners`).

    Gathered with index_select along dim 1 (much faster than indexing), each texel of the
    neighbourhood comes out as one contiguous row, as the arithmetic after it needs."""
    blocks = [torch.roll(table, (-i, -j), (0, 1)).reshape(-1) for i in range(size) for j in range(size)]
    return torch.stack(blocks)


def _cell(col: torch.Tensor, row: torch.Tensor, size: tuple[int, int]):
    """Column and row (R,) of the cell holding texel coordinates (R,), as floats, and the
    position in it (a, b) in [0, 1].

    Fewest operations (the marchers sample every step): a remainder that rounds up to the
    period itself stays in the last cell at a = 1, the same value as the first cell at a = 0.
    """
    rows_h, cols_w = size
    cw, rw = torch.remainder(col, cols_w), torch.remainder(row, rows_h)
    cf, rf = torch.floor(cw).clamp_max(cols_w - 1), torch.floor(rw).clamp_max(rows_h - 1)
    return cf, rf, cw - cf, rw - rf


def bilinear_corners(
    corners: torch.Tensor, size: tuple[int, int], col: torch.Tensor, row: torch.Tensor
) -> torch.Tensor:
    """Bilinear values (R,) at texel coordinates (R,) of the scalar field of (H, W) `size`
    whose cell corners (4, H * W) (:func:`neighbourhoods` of size 2) are `corners`."""
    cf, rf, a, b = _cell(col, row, size)
    # Float products of texel indices stay exact below 2^24 texels.
    h00, h01, h10, h11 = torch.index_select(corners, 1, (rf * size[1] + cf).to(torch.int64))
    return torch.lerp(torch.lerp(h00, h01, a), torch.lerp(h10, h11, a), b)


def bilinear(
    field: torch.Tensor, col: torch.Tensor, row: torch.Tensor, layer: torch.Tensor | None = None
) -> torch.Tensor:
    """Bilinear, periodic samples (R, K) of a field (H, W, K) at texel coordinates (R,).

    layer: with a stack of fields (L, H, W, K), the field (R,) int64 each point reads.
    """
    rows_h, cols_w, k = field.shape[-3:]
    cf, rf, a, b = _cell(col, row, (rows_h, cols_w))
    c0, r0 = cf.to(torch.int64), rf.to(torch.int64)
    a, b = a.to(field.dtype)[:, None], b.to(field.dtype)[:, None]
    c1 = (c0 + 1) % cols_w
    r1 = (r0 + 1) % rows_h
    if layer is not None:
        r0, r1 = r0 + layer * rows_h, r1 + layer * rows_h
    flat = field.reshape(-1, k)
    top = torch.lerp(flat[r0 * cols_w + c0], flat[r0 * cols_w + c1], a)
    bottom = torch.lerp(flat[r1 * cols_w + c0], flat[r1 * cols_w + c1], a)
    return torch.lerp(top, bottom, b)


def catmull_rom(t: torch.Tensor) -> torch.Tensor:
    """Weights (len(t), 4) of samples at -1, 0, 1, 2 for positions t in [0, 1)."""
    t2, t3 = t * t, t * t * t
    return 0.5 * torch.stack((-t3 + 2 * t2 - t, 3 * t3 - 5 * t2 + 2, -3 * t3 + 4 * t2 + t, t3 - t2), dim=1)


def bicubic(field: torch.Tensor, col: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
    """Catmull-Rom, periodic samples (R, K) of a field (H, W, K) at texel coordinates (R,)."""
    rows_h, cols_w, k = field.shape
    cf, rf, a, b = _cell(col, row, (rows_h, cols_w))
    c0, r0 = cf.to(torch.int64), rf.to(torch.int64)
    taps = torch.arange(-1, 3, device=col.device)
    cols = (c0[:, None] + taps) % cols_w
    rows = (r0[:, None] + taps) % rows_h
    values = field.reshape(-1, k)[rows[:, :, None] * cols_w + cols[:, None, :]]  # (R, 4, 4, K)
    return torch.einsum("rijk,ri,rj->rk", values, catmull_rom(b), catmull_rom(a))


def _refine_axis(x: torch.Tensor, scale: int, dim: int) -> torch.Tensor:
    taps = torch.stack([torch.roll(x, -k, dims=dim) for k in (-1, 0, 1, 2)], dim=-1)
    weights = catmull_rom(torch.arange(scale, dtype=x.dtype, device=x.device) / scale)  # (scale, 4)
    # (..., n, ..., scale) -> (..., n, scale, ...): fine index = scale * i + phase.
    fine = torch.einsum("...k,sk->...s", taps, weights).movedim(-1, x.ndim + dim + 1)
    shape = list(x.shape)
    shape[dim] *= scale
    return fine.reshape(shape)


def refine_bicubic(image: torch.Tensor, scale: int) -> torch.Tensor:
    """Periodic Catmull-Rom refinement of (H, W) or (C, H, W): (.., scale H, scale W).

    The bicubic interpolant through the texel centres, sampled every 1 / scale texel: fine
    texel (scale r, scale c) is texel (r, c) exactly. Third-order accurate, so slopes taken
    on the fine grid follow smooth surfaces closely.
    """
    return _refine_axis(_refine_axis(image, scale, -1), scale, -2)
