"""Level-of-detail max maps of a periodic height table and the bounds a ray caster reads.

Level n is the table (2^n x 2^n, tiled), level k - 1 holds the max of 2 x 2 values of level k,
level 0 the max of the whole map; a ray caster bounds the perturbation over the interval it
must cross with the level that the interval's projected size calls for (coarser for larger),
and below the finest level the table is interpolated (bilinear or bicubic). Table values are
in texels, laid on (u, v) with `scale` texels per world unit (see :mod:`btftorch.surfaces`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from .errors import BtfInputError
from .heightfield import bicubic, bilinear, neighbourhoods
from .quadrics import positive_number

INTERPOLATIONS = ("bilinear", "bicubic")
#: A Catmull-Rom value is at most (1 + 9/32) times the max of its 4 x 4 taps when all taps are
#: >= 0 (the shifted table): the negative weights of one axis sum to at most 1/8.
_BICUBIC_OVERSHOOT = 1 + 9 / 32
#: Largest LOD exponent n (maps up to 2^n wide): flat float32 indices stay exact.
_MAX_EXPONENT = 11


class LodHeight(NamedTuple):
    """A height table with its level-of-detail max maps (the paper's order).

    table: (H, W) float32, the input shifted so that its minimum is 0 (texels).
    levels: n + 1 tensors, level k (2^k, 2^k); level n is the table tiled periodically to
    2^n x 2^n, level k - 1 holds the max of each 2 x 2 block of level k, level 0 (1, 1) the
    global max. 2^n is a multiple of each side that is a power of two (the tiling stays
    periodic) and at least twice any other side, so every interval shorter than a period
    lies inside the tiling without wrapping.
    scale: texels per world unit of u and v. amplitude: world units per table unit.
    offset: the input's minimum (input = table + offset).
    """

    table: torch.Tensor
    levels: list
    scale: float
    amplitude: float
    offset: float


def _pad_exponent(side: int) -> int:
    if side & (side - 1) == 0:
        return (side - 1).bit_length()
    return (2 * side - 1).bit_length()


def build_lod(table: torch.Tensor, *, scale: float, amplitude: float) -> LodHeight:
    """Level-of-detail max maps of a periodic height table (H, W) in texels.

    >>> lod = build_lod(torch.arange(16.0).reshape(4, 4), scale=2.0, amplitude=0.5)
    >>> [tuple(lv.shape) for lv in lod.levels], lod.levels[1].tolist(), lod.levels[0].item()
    ([(1, 1), (2, 2), (4, 4)], [[5.0, 7.0], [13.0, 15.0]], 15.0)
    """
    if table.ndim != 2 or table.numel() == 0:
        raise BtfInputError(f"height table must be (H, W) with H, W >= 1, got shape {tuple(table.shape)}")
    if not torch.isfinite(table).all():
        raise BtfInputError("height table holds NaN or Inf values")
    scale = positive_number("scale", scale)
    amplitude = float(amplitude)
    if not (math.isfinite(amplitude) and amplitude >= 0):
        raise BtfInputError(f"amplitude must be a number >= 0, got {amplitude}")
    t = table.to(torch.float32)
    offset = float(t.min())
    t = (t - offset).contiguous()
    exponent = max(_pad_exponent(s) for s in t.shape)
    if exponent > _MAX_EXPONENT:
        raise BtfInputError(
            f"height table {tuple(t.shape)} is too large: its LOD maps would be "
            f"{1 << exponent} wide, at most {1 << _MAX_EXPONENT} are supported"
        )
    side = 1 << exponent
    rows, cols = t.shape
    padded = t.repeat(-(-side // rows), -(-side // cols))[:side, :side].contiguous()
    levels = [padded]
    while levels[0].shape[0] > 1:
        levels.insert(0, F.max_pool2d(levels[0][None, None], 2)[0, 0])
    return LodHeight(t, levels, scale, amplitude, offset)


def flat_levels(lod: LodHeight) -> torch.Tensor:
    """All levels in one tensor, level 0 first: level k starts at (4^k - 1) / 3."""
    return torch.cat([lv.reshape(-1) for lv in lod.levels])


def _profile3(p0, p1, p2, f0, f1, f2):
    """A piecewise-linear profile through p0, p1, p2 (at 0, 1, 2) at f0, f1 in [0, 1] and
    f2 in [0, 2]."""
    last = torch.where(f2 <= 1, torch.lerp(p0, p1, f2), torch.lerp(p1, p2, f2 - 1))
    return torch.lerp(p0, p1, f0), torch.lerp(p0, p1, f1), last


def _bilinear_max(blocks: torch.Tensor, cell, fx0, fy0, fx2, fy2):
    """Max of the bilinear interpolant over texel rectangles (R,) within 2 x 2 cells: from
    (fx0, fy0) to (fx2, fy2) (in [0, 2]) relative to the corner of their first cell (`cell`),
    with the 3 x 3 texel blocks (9, H * W) of :func:`btftorch.heightfield.neighbourhoods`. On each cell's part of a
    rectangle the interpolant, linear along each axis, peaks at a corner: one of the 3 x 3
    points made of the rectangle's edges and the grid lines between them."""
    b = torch.index_select(blocks, 1, cell)  # (9, R): rows of 3 texels
    at_y = torch.stack(_profile3(b[0:3], b[3:6], b[6:9], fy0, fy2.clamp_max(1), fy2))  # (y point, column, R)
    return torch.stack(_profile3(at_y[:, 0], at_y[:, 1], at_y[:, 2], fx0, fx2.clamp_max(1), fx2)).amax((0, 1))


def bound_texels(flat, n: int, blocks: torch.Tensor, size: tuple[int, int], c0, r0, c1, r1, interpolation: str):
    """Upper bound (R,) of the interpolated table over texel rectangles [c0, c1] x [r0, r1].

    The interpolant there lies within the hull of texels a..b per axis (a = floor(c0), b =
    floor(c1) + 1 for bilinear; one more each side for bicubic). Texels a..b meet at most 2
    cells of 2^m texels when 2^m >= b - a, so the level with the smallest such cells gives at
    most 2 x 2 cells: their max bounds the rectangle (cell indices wrap, which is exact where
    the tiling is periodic and never needed elsewhere, see LodHeight). Below the finest
    level, on a rectangle within 2 x 2 texel cells, the bilinear bound is the interpolant's
    exact max.
    """
    h, w = size
    lo, hi = (0, 1) if interpolation == "bilinear" else (1, 2)
    fc0, fr0, fc1, fr1 = torch.floor(c0), torch.floor(r0), torch.floor(c1), torch.floor(r1)
    # b - a per axis; a whole period (or more) is the period, which keeps the indices in range.
    span_c = (fc1 - fc0 + (lo + hi)).clamp_max(w - 1)
    span_r = (fr1 - fr0 + (lo + hi)).clamp_max(h - 1)
    # m = ceil(log2(span)) (0 for a span of 0 or 1) = the bit length of span - 1.
    m = torch.frexp((torch.maximum(span_c, span_r) - 1).clamp_min(0)).exponent.clamp(0, n)
    cell_size = torch.exp2(m.to(c0.dtype))
    cells = (1 << n) / cell_size
    ac, ar = torch.remainder(fc0 - lo, w), torch.remainder(fr0 - lo, h)
    ic0, ir0 = torch.floor(ac / cell_size), torch.floor(ar / cell_size)
    ic1, ir1 = torch.floor((ac + span_c) / cell_size), torch.floor((ar + span_r) / cell_size)
    ic1, ir1 = torch.where(ic1 >= cells, ic1 - cells, ic1), torch.where(ir1 >= cells, ir1 - cells, ir1)
    # Level k = n - m starts at (4^k - 1) / 3 in flat; float32 indices are exact below 2^24
    # (build_lod keeps n <= _MAX_EXPONENT).
    row0 = (cells * cells - 1) / 3 + ir0 * cells
    row1 = row0 + (ir1 - ir0) * cells
    index = torch.stack((row0 + ic0, row0 + ic1, row1 + ic0, row1 + ic1)).to(torch.int64)
    # torch.take: several times faster than indexing for gathers like these.
    bound = torch.take(flat, index).amax(0)
    if interpolation == "bicubic":
        return bound * _BICUBIC_OVERSHOOT
    small = (fc1 - fc0 <= 1) & (fr1 - fr0 <= 1)
    exact = _bilinear_max(blocks, (ar * w + ac).to(torch.int64), c0 - fc0, r0 - fr0, c1 - fc0, r1 - fr0)
    return torch.where(small, exact, bound)


def check_interpolation(interpolation: str) -> None:
    if interpolation not in INTERPOLATIONS:
        raise BtfInputError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")


def lod_bound(
    lod: LodHeight,
    u0: torch.Tensor,
    v0: torch.Tensor,
    u1: torch.Tensor,
    v1: torch.Tensor,
    *,
    interpolation: str = "bilinear",
) -> torch.Tensor:
    """Upper bound of the perturbation (table units) over uv rectangles [u0, u1] x [v0, v1].

    u0, v0, u1, v1: (R,) world units, u0 <= u1, v0 <= v1. The level follows the rectangle's
    size (2 x 2 cells of the first level whose cells are at least as large; coarser for
    larger rectangles), and below the finest level, on rectangles within 2 x 2 texel cells,
    the bilinear bound is the exact max of the interpolant. The bound is never below the
    true max of the interpolated table (:func:`sample`) and at most the global max. Bicubic
    values can overshoot their taps: their bound is the taps' max times 1 + 9/32.

    >>> lod = build_lod(torch.tensor([[0.0, 1.0, 0.0, 0.0]] * 4), scale=1.0, amplitude=1.0)
    >>> lod_bound(lod, torch.tensor([0.0, 2.0, 0.0]), torch.zeros(3), torch.tensor([0.2, 2.5, 3.0]), torch.zeros(3))
    tensor([0.2000, 0.0000, 1.0000])
    """
    check_interpolation(interpolation)
    u0, v0, u1, v1 = torch.broadcast_tensors(*(torch.as_tensor(x, dtype=torch.float32) for x in (u0, v0, u1, v1)))
    if (u1 < u0).any() or (v1 < v0).any():
        raise BtfInputError("lod_bound needs u0 <= u1 and v0 <= v1")
    s = lod.scale
    shape = u0.shape
    bound = bound_texels(
        flat_levels(lod),
        len(lod.levels) - 1,
        neighbourhoods(lod.table, 3),
        tuple(lod.table.shape),
        (u0 * s).reshape(-1),
        (-v1 * s).reshape(-1),
        (u1 * s).reshape(-1),
        (-v0 * s).reshape(-1),
        interpolation,
    )
    return bound.reshape(shape)


def interpolate(field: torch.Tensor, col: torch.Tensor, row: torch.Tensor, interpolation: str) -> torch.Tensor:
    """Periodic interpolation of an (H, W, K) field at texel coordinates (R,): (R, K)."""
    return (bilinear if interpolation == "bilinear" else bicubic)(field, col, row)


def sample(lod: LodHeight, u: torch.Tensor, v: torch.Tensor, *, interpolation: str = "bilinear") -> torch.Tensor:
    """Perturbation (table units, >= 0 for bilinear) at (u, v) world units; shape of u.

    Texel (column, row) = (u * scale, -v * scale), periodic; "bilinear" between texel centres
    or "bicubic" (Catmull-Rom through them, may overshoot).

    >>> lod = build_lod(torch.tensor([[0.0, 2.0], [4.0, 6.0]]), scale=1.0, amplitude=1.0)
    >>> sample(lod, torch.tensor([0.5, 0.0]), torch.tensor([0.0, -0.5]))
    tensor([1., 2.])
    """
    check_interpolation(interpolation)
    u, v = torch.broadcast_tensors(torch.as_tensor(u, dtype=torch.float32), torch.as_tensor(v, dtype=torch.float32))
    col, row = (u * lod.scale).reshape(-1), (-v * lod.scale).reshape(-1)
    return interpolate(lod.table[..., None], col, row, interpolation)[:, 0].reshape(u.shape)
