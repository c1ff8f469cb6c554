"""Functionally defined surfaces: a quadric base surface carrying a height-table perturbation.

The paper's geometric model (section "height maps and scalar perturbation functions"): a
second-order base surface, displaced along its normal by a perturbation function whose
values come from a 2D table of heights. For fast ray casting the table gets level-of-detail
maps: level n is the table (2^n x 2^n), level k - 1 holds the max of 2 x 2 values of level k,
level 0 the max of the whole map. A ray caster bounds the perturbation over the interval it
must cross with the level that the interval's projected size calls for (coarser for larger),
and below the finest level the table is interpolated (bilinear or bicubic).

Frames and units. The world frame is right-handed, in any length unit ("world units").
Each parametric base surface (plane, sphere, cylinder) has texture coordinates (u, v) in
world units along the surface and a tangent frame (tangent, bitangent, normal), which plays
the part of the surface frame of CONVENTIONS.md: tangent = x (image right), bitangent = y
(image up), normal = z. A height table (H, W) is laid on (u, v) with `scale` texels per world
unit: texel (column, row) = (u * scale, -v * scale), periodic, so table columns run along the
tangent and rows downward against the bitangent, as in a rectified image. Table values are in
texels (CONVENTIONS.md); `amplitude` turns them into world units, so amplitude = 1 / scale
keeps the relief true to scale and larger values exaggerate it.

Relief convention: the table is shifted so that its minimum is 0; the base surface is the
lowest point of the relief (not its mean, unlike the reference plane of CONVENTIONS.md) and
the displaced surface is base + amplitude * perturbation along the base normal, inside a
shell between the base and its offset by amplitude * max.

Ray casting (:func:`render_geometric`) marches through that shell, skipping what the LOD
bounds clear, and refines crossings by bisection; :func:`trace_base` gives the per-pixel BTF
lookup (texel and local light and view directions) on the bare base surface.

Angles are radians, directions unit vectors. The quadric functions keep their inputs' dtype;
camera rays are float64, pictures and LOD maps float32.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F

from .conventions import angles
from .metrics import height_slopes
# The Catmull-Rom weights of the heightfield renderer, so that both interpolate alike.
from .render import Brdf, _catmull_rom, shade

KINDS = ("general", "plane", "sphere", "cylinder", "ellipsoid", "paraboloid")
#: Base surfaces with a closed-form parameterization and offset shell: the ones that can be
#: displaced and traced for BTF rendering.
PARAMETRIC = ("plane", "sphere", "cylinder")
INTERPOLATIONS = ("bilinear", "bicubic")
METHODS = ("lod", "fixed")
#: A Catmull-Rom value is at most (1 + 9/32) times the max of its 4 x 4 taps when all taps are
#: >= 0 (the shifted table): the negative weights of one axis sum to at most 1/8.
_BICUBIC_OVERSHOOT = 1 + 9 / 32
#: Shadow rays start this high (texels) above their hit point along the base normal, against
#: self-shadowing from the bisection's residual.
_SHADOW_BIAS = 0.01
#: A segment sweeping more longitude than this (radians) passes next to the pole axis: its u
#: footprint is taken as the whole period.
_WIDE_SWEEP = 3.0
#: View rays start with the step whose uv footprint is about this many texels.
_START_TEXELS = 2.0
#: Largest LOD exponent n (maps up to 2^n wide): flat float32 indices stay exact.
_MAX_EXPONENT = 11
#: A ray that never leaves the shell is followed this many table periods (H + W texels each).
_PERIODS = 4


# ----------------------------------------------------------------------------- quadrics


@dataclass(frozen=True)
class Quadric:
    """The surface f(p) = p^T A p + b . p + c = 0 in world coordinates.

    a: A as 3 rows of 3 floats (symmetric); b: 3 floats; c: a float. f < 0 is the inside (the
    solid), so grad f = 2 A p + b points outward. `kind` names a preset (see KINDS); the
    parametric kinds (plane, sphere, cylinder) must hold their preset's coefficients for
    `radius`, since their parameterization and shell rely on it. Build them with
    :func:`plane`, :func:`sphere`, :func:`cylinder`, :func:`ellipsoid`, :func:`paraboloid`.

    >>> sphere(2.0).c
    -4.0
    """

    a: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    b: tuple = (0.0, 0.0, 0.0)
    c: float = 0.0
    kind: str = "general"
    radius: float = 0.0

    def __post_init__(self):
        a = torch.as_tensor(self.a, dtype=torch.float64)
        b = torch.as_tensor(self.b, dtype=torch.float64)
        if a.shape != (3, 3) or b.shape != (3,):
            raise ValueError(f"Quadric: a must be 3 x 3 and b 3 values, got {tuple(a.shape)} and {tuple(b.shape)}")
        if not (torch.isfinite(a).all() and torch.isfinite(b).all() and math.isfinite(self.c)):
            raise ValueError("Quadric: coefficients must be finite")
        if not torch.equal(a, a.T):
            raise ValueError("Quadric: a must be symmetric")
        if self.kind not in KINDS:
            raise ValueError(f"Quadric: kind must be one of {KINDS}, got {self.kind!r}")
        if self.kind in PARAMETRIC and (a.tolist(), b.tolist(), float(self.c)) != _preset(self.kind, self.radius):
            raise ValueError(f"Quadric: a {self.kind} must hold the coefficients of {self.kind}(radius); "
                             "use the preset functions")


def _preset(kind: str, radius: float) -> tuple[list, list, float]:
    zero = [[0.0] * 3 for _ in range(3)]
    if kind == "plane":
        return zero, [0.0, 0.0, 1.0], 0.0
    r2 = float(radius) ** 2
    diag = (1.0, 1.0, 1.0) if kind == "sphere" else (1.0, 0.0, 1.0)
    return [[diag[i] if i == j else 0.0 for j in range(3)] for i in range(3)], [0.0, 0.0, 0.0], -r2


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value}")
    return value


def _diagonal(d: Sequence[float]) -> tuple:
    return tuple(tuple(float(d[i]) if i == j else 0.0 for j in range(3)) for i in range(3))


def plane() -> Quadric:
    """The plane z = 0 (f = z): outward normal +z, u = x, v = y."""
    a, b, c = _preset("plane", 0.0)
    return Quadric(tuple(map(tuple, a)), tuple(b), c, kind="plane")


def sphere(radius: float) -> Quadric:
    """The sphere |p| = radius about the origin; poles on the y axis (see :func:`parameterize`)."""
    radius = _positive("sphere radius", radius)
    a, b, c = _preset("sphere", radius)
    return Quadric(tuple(map(tuple, a)), tuple(b), c, kind="sphere", radius=radius)


def cylinder(radius: float) -> Quadric:
    """The infinite cylinder x^2 + z^2 = radius^2 about the y axis."""
    radius = _positive("cylinder radius", radius)
    a, b, c = _preset("cylinder", radius)
    return Quadric(tuple(map(tuple, a)), tuple(b), c, kind="cylinder", radius=radius)


def ellipsoid(a: float, b: float, c: float) -> Quadric:
    """The ellipsoid (x/a)^2 + (y/b)^2 + (z/c)^2 = 1 (semi-axes along x, y, z)."""
    axes = [_positive(f"ellipsoid semi-axis {n}", v) for n, v in zip("abc", (a, b, c))]
    return Quadric(_diagonal([1 / s ** 2 for s in axes]), (0.0, 0.0, 0.0), -1.0, kind="ellipsoid")


def paraboloid(curvature: float = 1.0) -> Quadric:
    """The dome z = -curvature (x^2 + y^2) / 2: apex at the origin, outward normal +z there."""
    k = _positive("paraboloid curvature", curvature)
    return Quadric(_diagonal([k / 2, k / 2, 0.0]), (0.0, 0.0, 1.0), 0.0, kind="paraboloid")


def _coefficients(q: Quadric, dtype: torch.dtype):
    return torch.tensor(q.a, dtype=dtype), torch.tensor(q.b, dtype=dtype), q.c


def _check_points(name: str, x: torch.Tensor) -> None:
    if x.ndim < 1 or x.shape[-1] != 3:
        raise ValueError(f"{name} must be (..., 3), got shape {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} must be finite")


def _quadratic(q: Quadric, origin: torch.Tensor, direction: torch.Tensor):
    """f(origin + t direction) = qa t^2 + qb t + qc: the three coefficients, each (...,)."""
    a, b, c = _coefficients(q, origin.dtype)
    ad = direction @ a
    qa = (direction * ad).sum(-1)
    qb = 2 * (origin * ad).sum(-1) + direction @ b
    qc = (origin * (origin @ a)).sum(-1) + origin @ b + c
    return qa, qb, qc


def _roots(qa, qb, qc):
    """Real roots (lo, hi) of qa t^2 + qb t + qc, NaN where missing (one root: lo = hi)."""
    disc = qb * qb - 4 * qa * qc
    sq = torch.sqrt(disc.clamp_min(0))
    # Stable form: q = -(qb + sign(qb) sqrt(disc)) / 2, roots q / qa and qc / q.
    qq = -0.5 * (qb + torch.where(qb >= 0, sq, -sq))
    nan = torch.full_like(qa, math.nan)
    linear = qa == 0
    r1 = torch.where(linear, -qc / qb, qq / qa)
    r2 = torch.where(linear, -qc / qb, qc / qq)
    real = torch.where(linear, qb != 0, disc >= 0)
    lo = torch.where(real, torch.minimum(r1, r2), nan)
    hi = torch.where(real, torch.maximum(r1, r2), nan)
    return lo, hi


def intersect(quadric: Quadric, origin: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """Nearest t > 0 with origin + t direction on the surface (...,), inf on a miss.

    origin, direction: (..., 3) (direction need not be unit; t is in its lengths). Tangent
    rays count as hits; a ray lying in the surface misses.

    >>> o = torch.tensor([[0.0, 0.0, 5.0], [0.0, 3.0, 5.0]]); d = torch.tensor([[0.0, 0.0, -1.0]] * 2)
    >>> intersect(sphere(2.0), o, d)
    tensor([3., inf])
    """
    _check_points("origin", origin)
    _check_points("direction", direction)
    if (direction.abs().sum(-1) == 0).any():
        raise ValueError("direction must be nonzero")
    lo, hi = _roots(*_quadratic(quadric, origin, direction))
    inf = torch.full_like(lo, math.inf)
    return torch.where(lo > 0, lo, torch.where(hi > 0, hi, inf))


def _inside(q: Quadric, origin: torch.Tensor, direction: torch.Tensor):
    """Interval (t_in, t_out) (each (R,)) where the ray is inside the solid f < 0.

    For quadrics whose f grows without bound along every line (sphere, cylinder, ellipsoid)
    or is linear along it (plane): one interval, possibly unbounded; t_in > t_out where empty.
    """
    qa, qb, qc = _quadratic(q, origin, direction)
    lo, hi = _roots(qa, qb, qc)
    inf = torch.full_like(qa, math.inf)
    # Linear f (qb t + qc): inside beyond the root on the side where f falls; everywhere or
    # nowhere where f is constant along the ray.
    flat_in, flat_out = torch.where(qc < 0, -inf, inf), torch.where(qc < 0, inf, -inf)
    lin_in = torch.where(qb < 0, lo, torch.where(qb > 0, -inf, flat_in))
    lin_out = torch.where(qb < 0, inf, torch.where(qb > 0, lo, flat_out))
    # Quadratic: inside between two distinct roots.
    two = hi > lo
    quad_in, quad_out = torch.where(two, lo, inf), torch.where(two, hi, -inf)
    linear = qa == 0
    return torch.where(linear, lin_in, quad_in), torch.where(linear, lin_out, quad_out)


def normal(quadric: Quadric, points: torch.Tensor) -> torch.Tensor:
    """Unit outward normals (..., 3) of the surface at points (..., 3): grad f / |grad f|.

    >>> normal(cylinder(1.0), torch.tensor([[0.0, 5.0, 1.0]]))
    tensor([[0., 0., 1.]])
    """
    _check_points("points", points)
    a, b, _ = _coefficients(quadric, points.dtype)
    return F.normalize(2 * points @ a + b, dim=-1)


class SurfaceFrame(NamedTuple):
    """Texture coordinates u, v (...,) in world units and the tangent frame, each (..., 3).

    tangent = d p / d u, bitangent = d p / d v (directions), normal = tangent x bitangent,
    outward: the x, y, z of the surface frame of CONVENTIONS.md.
    """

    u: torch.Tensor
    v: torch.Tensor
    tangent: torch.Tensor
    bitangent: torch.Tensor
    normal: torch.Tensor


def parameterize(quadric: Quadric, points: torch.Tensor) -> SurfaceFrame:
    """Texture coordinates and tangent frame of the parametric base surfaces at points (..., 3).

    Points off the surface map to their foot along the surface normal lines (plane: straight
    down; sphere: toward the centre; cylinder: toward the axis).

    * plane: (u, v) = (x, y); frame +x, +y, +z everywhere.
    * sphere: longitude lon = atan2(x, z) (0 on the +z side, growing toward +x) and latitude
      lat = atan2(y, hypot(x, z)) (poles on the y axis); (u, v) = radius * (lon, lat). The
      seam is the half-meridian at lon = +-pi (the -z side), where u jumps by 2 pi radius; the
      table is continuous across it only when 2 pi radius * scale is a multiple of its width.
      u is arc length only on the equator: a parallel at latitude lat is cos(lat) times
      shorter, so the table shrinks across toward the poles, where every u meets in one point
      (the frame there uses lon = 0 at the exact pole: tangent +x).
    * cylinder: angle a = atan2(x, z), (u, v) = (radius * a, y): arc length and axis
      coordinate, exact everywhere; seam at a = +-pi (the -z side), no poles.

    >>> f = parameterize(sphere(2.0), torch.tensor([[0.0, 0.0, 2.0], [2.0, 0.0, 0.0]]))
    >>> f.u, f.v
    (tensor([0.0000, 3.1416]), tensor([0., 0.]))
    >>> [round(x, 6) + 0.0 for x in f.tangent[1].tolist()], [round(x, 6) + 0.0 for x in f.normal[1].tolist()]
    ([0.0, 0.0, -1.0], [1.0, 0.0, 0.0])
    """
    _check_points("points", points)
    x, y, z = points.unbind(-1)
    if quadric.kind == "plane":
        one, zero = torch.ones_like(x), torch.zeros_like(x)
        return SurfaceFrame(x, y, torch.stack((one, zero, zero), -1), torch.stack((zero, one, zero), -1),
                            torch.stack((zero, zero, one), -1))
    if quadric.kind not in PARAMETRIC:
        raise ValueError(f"parameterize supports the {', '.join(PARAMETRIC)} quadrics, got {quadric.kind!r}")
    r = quadric.radius
    lon = torch.atan2(x, z)
    sin_a, cos_a = torch.sin(lon), torch.cos(lon)
    zero = torch.zeros_like(x)
    tangent = torch.stack((cos_a, zero, -sin_a), -1)
    if quadric.kind == "cylinder":
        n = torch.stack((sin_a, zero, cos_a), -1)
        return SurfaceFrame(r * lon, y, tangent, torch.stack((zero, torch.ones_like(x), zero), -1), n)
    rho = torch.hypot(x, z)
    lat = torch.atan2(y, rho)
    n = torch.stack((torch.cos(lat) * sin_a, torch.sin(lat), torch.cos(lat) * cos_a), -1)
    return SurfaceFrame(r * lon, r * lat, tangent, torch.linalg.cross(n, tangent), n)


def _offset(quadric: Quadric, distance: float) -> Quadric:
    """The base surface moved `distance` outward along its normal (same kind)."""
    if quadric.kind == "plane":
        return Quadric(quadric.a, quadric.b, quadric.c - distance, kind="general")
    return Quadric(quadric.a, quadric.b, -(quadric.radius + distance) ** 2, kind="general")


# ----------------------------------------------------------------------------- perturbation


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
        raise ValueError(f"height table must be (H, W) with H, W >= 1, got shape {tuple(table.shape)}")
    if not torch.isfinite(table).all():
        raise ValueError("height table holds NaN or Inf values")
    scale = _positive("scale", scale)
    amplitude = float(amplitude)
    if not (math.isfinite(amplitude) and amplitude >= 0):
        raise ValueError(f"amplitude must be a number >= 0, got {amplitude}")
    t = table.to(torch.float32)
    offset = float(t.min())
    t = (t - offset).contiguous()
    exponent = max(_pad_exponent(s) for s in t.shape)
    if exponent > _MAX_EXPONENT:
        raise ValueError(f"height table {tuple(t.shape)} is too large: its LOD maps would be "
                         f"{1 << exponent} wide, at most {1 << _MAX_EXPONENT} are supported")
    side = 1 << exponent
    rows, cols = t.shape
    padded = t.repeat(-(-side // rows), -(-side // cols))[:side, :side].contiguous()
    levels = [padded]
    while levels[0].shape[0] > 1:
        levels.insert(0, F.max_pool2d(levels[0][None, None], 2)[0, 0])
    return LodHeight(t, levels, scale, amplitude, offset)


def _flat_levels(lod: LodHeight) -> torch.Tensor:
    """All levels in one tensor, level 0 first: level k starts at (4^k - 1) / 3."""
    return torch.cat([lv.reshape(-1) for lv in lod.levels])


def _neighbourhoods(table: torch.Tensor, size: int) -> torch.Tensor:
    """(size^2, H * W): the size x size texels (periodic, row-major) from each texel on.

    Gathered with index_select along dim 1 (much faster than indexing), each texel of the
    neighbourhood comes out as one contiguous row, as the arithmetic after it needs."""
    blocks = [torch.roll(table, (-i, -j), (0, 1)).reshape(-1) for i in range(size) for j in range(size)]
    return torch.stack(blocks)


def _cell_of(col, row, size: tuple[int, int]):
    """Row-major index (R,) int64 of the texel cell holding texel coordinates (R,), and the
    position in it (a, b) in [0, 1)."""
    h, w = size
    cw, rw = torch.remainder(col, w), torch.remainder(row, h)
    cf, rf = torch.floor(cw), torch.floor(rw)
    # remainder can round up to the period itself: keep such points in the last cell.
    cf, rf = cf.clamp_max(w - 1), rf.clamp_max(h - 1)
    return (rf * w + cf).to(torch.int64), cw - cf, rw - rf


def _bilinear_at(corners: torch.Tensor, size: tuple[int, int], col, row):
    """Bilinear values (R,) from per-cell corners (4, H * W) (see _neighbourhoods)."""
    cell, a, b = _cell_of(col, row, size)
    h00, h01, h10, h11 = torch.index_select(corners, 1, cell)
    return torch.lerp(torch.lerp(h00, h01, a), torch.lerp(h10, h11, a), b)


def _profile3(p0, p1, p2, f0, f1, f2):
    """A piecewise-linear profile through p0, p1, p2 (at 0, 1, 2) at f0, f1 in [0, 1] and
    f2 in [0, 2]."""
    last = torch.where(f2 <= 1, torch.lerp(p0, p1, f2), torch.lerp(p1, p2, f2 - 1))
    return torch.lerp(p0, p1, f0), torch.lerp(p0, p1, f1), last


def _bilinear_max(blocks: torch.Tensor, cell, fx0, fy0, fx2, fy2):
    """Max of the bilinear interpolant over texel rectangles (R,) within 2 x 2 cells: from
    (fx0, fy0) to (fx2, fy2) (in [0, 2]) relative to the corner of their first cell (`cell`),
    with the 3 x 3 texel blocks (9, H * W) of _neighbourhoods. On each cell's part of a
    rectangle the interpolant, linear along each axis, peaks at a corner: one of the 3 x 3
    points made of the rectangle's edges and the grid lines between them."""
    b = torch.index_select(blocks, 1, cell)  # (9, R): rows of 3 texels
    at_y = torch.stack(_profile3(b[0:3], b[3:6], b[6:9], fy0, fy2.clamp_max(1), fy2))  # (y point, column, R)
    return torch.stack(_profile3(at_y[:, 0], at_y[:, 1], at_y[:, 2], fx0, fx2.clamp_max(1), fx2)).amax((0, 1))


def _bound_texels(flat, n: int, blocks: torch.Tensor, size: tuple[int, int], c0, r0, c1, r1,
                  interpolation: str):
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


def _check_interpolation(interpolation: str) -> None:
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")


def lod_bound(lod: LodHeight, u0: torch.Tensor, v0: torch.Tensor, u1: torch.Tensor, v1: torch.Tensor, *,
              interpolation: str = "bilinear") -> torch.Tensor:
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
    _check_interpolation(interpolation)
    u0, v0, u1, v1 = torch.broadcast_tensors(*(torch.as_tensor(x, dtype=torch.float32) for x in (u0, v0, u1, v1)))
    if (u1 < u0).any() or (v1 < v0).any():
        raise ValueError("lod_bound needs u0 <= u1 and v0 <= v1")
    s = lod.scale
    shape = u0.shape
    bound = _bound_texels(_flat_levels(lod), len(lod.levels) - 1, _neighbourhoods(lod.table, 3),
                          tuple(lod.table.shape),
                          (u0 * s).reshape(-1), (-v1 * s).reshape(-1), (u1 * s).reshape(-1),
                          (-v0 * s).reshape(-1), interpolation)
    return bound.reshape(shape)


def _interp(field: torch.Tensor, col: torch.Tensor, row: torch.Tensor, interpolation: str) -> torch.Tensor:
    """Periodic interpolation of an (H, W, K) field at texel coordinates (R,): (R, K)."""
    h, w, k = field.shape
    flat = field.reshape(h * w, k)
    cw, rw = torch.remainder(col, w), torch.remainder(row, h)
    cf, rf = torch.floor(cw), torch.floor(rw)
    a, b = (cw - cf)[:, None], (rw - rf)[:, None]
    # remainder can round up to the period itself: the index wraps, the fraction stays 0.
    c0, r0 = cf.to(torch.int64) % w, rf.to(torch.int64) % h
    if interpolation == "bilinear":
        c1, r1 = (c0 + 1) % w, (r0 + 1) % h
        top = torch.lerp(flat[r0 * w + c0], flat[r0 * w + c1], a)
        return torch.lerp(top, torch.lerp(flat[r1 * w + c0], flat[r1 * w + c1], a), b)
    taps = torch.arange(-1, 3)
    cols = (c0[:, None] + taps) % w
    rows = (r0[:, None] + taps) % h
    values = flat[rows[:, :, None] * w + cols[:, None, :]]  # (R, 4, 4, K)
    return torch.einsum("rijk,ri,rj->rk", values, _catmull_rom(b[:, 0]), _catmull_rom(a[:, 0]))


def sample(lod: LodHeight, u: torch.Tensor, v: torch.Tensor, *, interpolation: str = "bilinear") -> torch.Tensor:
    """Perturbation (table units, >= 0 for bilinear) at (u, v) world units; shape of u.

    Texel (column, row) = (u * scale, -v * scale), periodic; "bilinear" between texel centres
    or "bicubic" (Catmull-Rom through them, may overshoot).

    >>> lod = build_lod(torch.tensor([[0.0, 2.0], [4.0, 6.0]]), scale=1.0, amplitude=1.0)
    >>> sample(lod, torch.tensor([0.5, 0.0]), torch.tensor([0.0, -0.5]))
    tensor([1., 2.])
    """
    _check_interpolation(interpolation)
    u, v = torch.broadcast_tensors(torch.as_tensor(u, dtype=torch.float32), torch.as_tensor(v, dtype=torch.float32))
    col, row = (u * lod.scale).reshape(-1), (-v * lod.scale).reshape(-1)
    return _interp(lod.table[..., None], col, row, interpolation)[:, 0].reshape(u.shape)


# ----------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class Camera:
    """A pinhole (perspective) or orthographic camera in world coordinates.

    position, look_at, up: 3 floats each (up need only not be parallel to the view
    direction). fov: vertical field of view (radians, perspective). orthographic: parallel
    rays along the view direction over a view `width` world units wide (height from the
    image's aspect ratio).
    """

    position: tuple = (0.0, 0.0, 5.0)
    look_at: tuple = (0.0, 0.0, 0.0)
    up: tuple = (0.0, 1.0, 0.0)
    fov: float = math.radians(40.0)
    orthographic: bool = False
    width: float = 2.0

    def __post_init__(self):
        for name in ("position", "look_at", "up"):
            value = torch.as_tensor(getattr(self, name), dtype=torch.float64)
            if value.shape != (3,) or not torch.isfinite(value).all():
                raise ValueError(f"Camera: {name} must be 3 finite numbers, got {getattr(self, name)!r}")
        forward = torch.tensor(self.look_at, dtype=torch.float64) - torch.tensor(self.position, dtype=torch.float64)
        if forward.norm() == 0:
            raise ValueError("Camera: look_at must differ from position")
        if torch.linalg.cross(forward, torch.tensor(self.up, dtype=torch.float64)).norm() < 1e-9 * forward.norm():
            raise ValueError("Camera: up must not be parallel to the view direction")
        if not self.orthographic and not 0 < self.fov < math.pi:
            raise ValueError(f"Camera: fov must be in (0, pi) radians, got {self.fov}")
        if self.orthographic:
            _positive("Camera: width", self.width)


def _check_size(size) -> tuple[int, int]:
    if len(size) != 2 or any(int(s) != s or s < 1 for s in size):
        raise ValueError(f"size must be (H, W) positive integers, got {size!r}")
    return int(size[0]), int(size[1])


def camera_rays(camera: Camera, *, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Origins and unit directions (H * W, 3) float64 of the rays through the pixel centres.

    Row-major pixels, row 0 at the top of the image (along `up`), column 0 at the left.

    >>> o, d = camera_rays(Camera(position=(0.0, 0.0, 3.0), orthographic=True, width=2.0), size=(2, 2))
    >>> o[0].tolist(), d[0].tolist()
    ([-0.5, 0.5, 3.0], [0.0, 0.0, -1.0])
    """
    rows, cols = _check_size(size)
    pos = torch.tensor(camera.position, dtype=torch.float64)
    forward = F.normalize(torch.tensor(camera.look_at, dtype=torch.float64) - pos, dim=0)
    right = F.normalize(torch.linalg.cross(forward, torch.tensor(camera.up, dtype=torch.float64)), dim=0)
    up = torch.linalg.cross(right, forward)
    x = ((torch.arange(cols, dtype=torch.float64) + 0.5) / cols * 2 - 1)[None, :].expand(rows, cols).reshape(-1, 1)
    y = (1 - (torch.arange(rows, dtype=torch.float64) + 0.5) / rows * 2)[:, None].expand(rows, cols).reshape(-1, 1)
    if camera.orthographic:
        half_w = camera.width / 2
        origins = pos + x * half_w * right + y * (half_w * rows / cols) * up
        return origins, forward.expand_as(origins).clone()
    half_h = math.tan(camera.fov / 2)
    directions = F.normalize(forward + x * (half_h * cols / rows) * right + y * half_h * up, dim=-1)
    return pos.expand_as(directions).clone(), directions


def _light(light_dir) -> torch.Tensor:
    light = torch.as_tensor(light_dir, dtype=torch.float64)
    if light.shape != (3,) or not torch.isfinite(light).all() or light.norm() == 0:
        raise ValueError(f"light_dir must be 3 finite numbers, not all zero, got {light_dir!r}")
    return light / light.norm()


# ----------------------------------------------------------------------------- base tracing


class BaseTrace(NamedTuple):
    """What :func:`trace_base` returns for an (H, W) image.

    mask: (H, W) bool, the pixel's ray hits the base surface. uv: (2, H, W) world units.
    point: (3, H, W) world hit points. configs: (H, W, 4) radians (theta_l, phi_l, theta_v,
    phi_v) of the light and view directions in the local tangent frame (tangent = x,
    bitangent = y, normal = z). Where mask is False every value is 0. theta_l >= pi / 2
    where the surface faces away from the light (attached shadow: shade black); theta_v >
    pi / 2 only where the camera sees the surface from behind (a plane from below).
    """

    mask: torch.Tensor
    uv: torch.Tensor
    point: torch.Tensor
    configs: torch.Tensor


def trace_base(quadric: Quadric, camera: Camera, light_dir, *, size: tuple[int, int]) -> BaseTrace:
    """Per-pixel BTF lookup parameters on a parametric base surface under a distant light.

    light_dir: 3 numbers, world frame, toward the light. A BTF looked up at configuration
    configs[r, c] and texel (u * scale, -v * scale) shades pixel (r, c) (times the light's
    strength), the table frame matching CONVENTIONS.md (see the module docstring).

    >>> cam = Camera(position=(0.0, 0.0, 4.0), orthographic=True, width=2.0)
    >>> tr = trace_base(plane(), cam, (1.0, 0.0, 1.0), size=(2, 2))
    >>> [round(math.degrees(a)) for a in tr.configs[0, 0].tolist()], tr.uv[:, 0, 0].tolist()
    ([45, 0, 0, 0], [-0.5, 0.5])
    """
    if quadric.kind not in PARAMETRIC:
        raise ValueError(f"trace_base supports the {', '.join(PARAMETRIC)} quadrics, got {quadric.kind!r}")
    rows, cols = _check_size(size)
    light = _light(light_dir)
    origins, directions = camera_rays(camera, size=(rows, cols))
    t = intersect(quadric, origins, directions)
    mask = torch.isfinite(t)
    point = torch.where(mask[:, None], origins + torch.where(mask, t, 0)[:, None] * directions, 0)
    frame = parameterize(quadric, point)
    basis = torch.stack((frame.tangent, frame.bitangent, frame.normal), 1)  # (R, 3 axes, 3)
    theta_l, phi_l = angles(basis @ light)
    theta_v, phi_v = angles((basis @ -directions[..., None])[..., 0])
    configs = torch.stack((theta_l, phi_l, theta_v, phi_v), -1) * mask[:, None]
    uv = torch.stack((frame.u, frame.v)) * mask
    return BaseTrace(mask.reshape(rows, cols), uv.reshape(2, rows, cols).float(),
                     (point.T * mask).reshape(3, rows, cols).float(), configs.reshape(rows, cols, 4).float())


# ----------------------------------------------------------------------------- ray marching


class _Relief(NamedTuple):
    """What the marchers need of a displaced parametric surface (world units unless said)."""

    kind: str
    radius: float
    thickness: float  # amplitude * max of the table: the shell's depth
    step: float  # finest / fixed step along the ray
    amplitude: float
    scale: float
    size: tuple  # (H, W) of the table
    table: torch.Tensor  # (H, W, 1), for bicubic
    corners: torch.Tensor  # (4, H * W) per-cell corners, for bilinear
    blocks: torch.Tensor  # (9, H * W) 3 x 3 texel blocks, for the bilinear max
    flat: torch.Tensor  # LOD levels
    n: int
    interpolation: str
    any_hit: bool = False  # shadow rays: any crossing will do


def _relief(quadric: Quadric, lod: LodHeight, *, step: float, interpolation: str) -> _Relief:
    """The marchers' view of `quadric` displaced by `lod`, marching `step` texels."""
    return _Relief(quadric.kind, quadric.radius, lod.amplitude * float(lod.levels[0]), step / lod.scale,
                   lod.amplitude, lod.scale, tuple(lod.table.shape), lod.table[..., None],
                   _neighbourhoods(lod.table, 2), _neighbourhoods(lod.table, 3), _flat_levels(lod),
                   len(lod.levels) - 1, interpolation)


def _lift(g: _Relief, x, y, z):
    """Height of points above the base surface, along its normal lines."""
    if g.kind == "plane":
        return z
    if g.kind == "sphere":
        return torch.sqrt(x * x + y * y + z * z) - g.radius
    return torch.hypot(x, z) - g.radius


def _uv(g: _Relief, x, y, z):
    if g.kind == "plane":
        return x, y
    u = g.radius * torch.atan2(x, z)
    if g.kind == "cylinder":
        return u, y
    return u, g.radius * torch.atan2(y, torch.hypot(x, z))


def _gap(g: _Relief, x, y, z, u, v):
    """Height of points above the displaced surface (<= 0: inside the solid)."""
    s = g.scale
    if g.interpolation == "bilinear":
        relief = _bilinear_at(g.corners, g.size, u * s, -v * s)
    else:
        relief = _interp(g.table, u * s, -v * s, g.interpolation)[:, 0]
    return _lift(g, x, y, z) - g.amplitude * relief


# Ray rows: origin (3), direction (3), t_end, base (1: the ray meets the base surface at
# t_end), the lift quadratic (ca, cb, cl: see _below), t_pole and v_pole (sphere: where the
# latitude along the ray peaks, and v there), k_max (coarsest step exponent).
_OX, _OY, _OZ, _DX, _DY, _DZ, _TEND, _BASE, _CA, _CB, _CL, _TPOLE, _VPOLE, _KMAX = range(14)
# State rows: status (0 marching, 1 hit, 2 missed), t, k (step = step * 2^k), bracket lo, hi,
# run (1: the last iteration skipped its segment).
_STATUS, _T, _K, _LO, _HI, _RUN = range(6)


def _below(g: _Relief, ca, cb, cl, level):
    """Interval (t_in, t_out) of each ray where its lift is <= level (empty: t_in > t_out).

    Lift <= level is the base surface offset by `level`: a half-space, ball or cylinder, so
    the interval comes in closed form. Plane: lift = cl + cb t. Sphere and cylinder: with a
    = ca, b = cb, |p(t)|^2 (xz-part for the cylinder) = rho0^2 + 2 b t + a t^2 and cl the
    lift at t = 0, lift <= level where a t^2 + 2 b t + c <= 0, c = (cl - level) (cl + level +
    2 r) (factored so that c keeps its precision when cl is near level).
    """
    inf = torch.full_like(cl, math.inf)
    if g.kind == "plane":
        root = (level - cl) / cb
        flat_in, flat_out = torch.where(cl <= level, -inf, inf), torch.where(cl <= level, inf, -inf)
        return (torch.where(cb < 0, root, torch.where(cb > 0, -inf, flat_in)),
                torch.where(cb < 0, inf, torch.where(cb > 0, root, flat_out)))
    c = (cl - level) * (cl + level + 2 * g.radius)
    disc = cb * cb - ca * c
    sq = torch.sqrt(disc.clamp_min(0))
    q = -(cb + torch.where(cb >= 0, sq, -sq))
    r1, r2 = q / ca, c / q
    two = (disc > 0) & (ca > 0)
    # A ray along the cylinder's axis keeps its lift: below the level everywhere or nowhere.
    along = (ca == 0) & (c <= 0)
    return (torch.where(two, torch.minimum(r1, r2), torch.where(along, -inf, inf)),
            torch.where(two, torch.maximum(r1, r2), torch.where(along, inf, -inf)))


def _at(rays: torch.Tensor, t: torch.Tensor):
    """Points (x, y, z) of the rays at t."""
    return (torch.addcmul(rays[_OX], t, rays[_DX]), torch.addcmul(rays[_OY], t, rays[_DY]),
            torch.addcmul(rays[_OZ], t, rays[_DZ]))


def _footprint(g: _Relief, rays: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor, u1, v1):
    """Texel rectangle (c0, r0, c1, r1) covering the uv of the ray points in [t0, t1]; u1, v1:
    the uv at t1."""
    u0, v0 = _uv(g, *_at(rays, t0))
    s = g.scale
    if g.kind == "plane":
        ua, ub = torch.minimum(u0, u1), torch.maximum(u0, u1)
    else:
        # Longitude is monotonic along a line: the footprint runs from u0 by the wrapped
        # difference; past the seam (or sweeping round the pole axis) it is the whole period.
        half = math.pi * g.radius
        du = torch.remainder(u1 - u0 + half, 2 * half) - half
        ue = u0 + du
        whole = (ue.abs() > half) | (du.abs() > _WIDE_SWEEP * g.radius)
        ua = torch.where(whole, 0.0, torch.minimum(u0, ue))
        ub = torch.where(whole, g.size[1] / s, torch.maximum(u0, ue))
    va, vb = torch.minimum(v0, v1), torch.maximum(v0, v1)
    if g.kind == "sphere":
        t_pole, v_pole = rays[_TPOLE], rays[_VPOLE]
        pole = (t_pole >= t0) & (t_pole <= t1)
        va = torch.where(pole, torch.minimum(va, v_pole), va)
        vb = torch.where(pole, torch.maximum(vb, v_pole), vb)
    return ua * s, -vb * s, ub * s, -va * s


def _lod_step(g: _Relief, rays: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """One iteration of the LOD marcher over every ray: test the segment [t, t + step 2^k].

    B, the LOD bound over the segment's uv footprint, bounds the relief there, so the ray is
    outside the relief up to where its lift first falls to B (t_b, in closed form, see
    _below). If that is past the segment, the segment is skipped and the next one is twice
    as long; otherwise the ray moves on to t_b and the step halves; at the finest step the
    segment's end is tested against the surface instead (a crossing is bracketed in
    [t_b, end] for bisection).
    """
    status, t, k, lo, hi, run = state.unbind(0)
    active = status == 0
    t_end = rays[_TEND]
    t1 = torch.minimum(t + g.step * torch.exp2(k), t_end)
    x1, y1, z1 = _at(rays, t1)
    u1, v1 = _uv(g, x1, y1, z1)
    bound = g.amplitude * _bound_texels(g.flat, g.n, g.blocks, g.size, *_footprint(g, rays, t, t1, u1, v1),
                                        g.interpolation)
    t_in, t_out = _below(g, rays[_CA], rays[_CB], rays[_CL], bound)
    t_b = torch.where(t < t_in, t_in, torch.where(t <= t_out, t, math.inf))
    skip = t_b >= t1
    finest = k == 0
    # A shadow ray needs any crossing, not the first: its end point is tested at every level.
    crossed = (finest | g.any_hit) & ~skip & (_gap(g, x1, y1, z1, u1, v1) <= 0)
    at_end = t1 >= t_end
    advance = active & (skip | finest)
    hit = active & (crossed | (advance & at_end & (rays[_BASE] > 0)))
    missed = advance & at_end & ~hit
    descend = active & ~advance
    skipped = active & skip
    # Climb only on a second skip in a row: a ray skimming the relief would otherwise climb
    # after every skip and fail at once, two iterations per segment.
    climb = skipped & (run > 0)
    return torch.stack((
        torch.where(hit, 1.0, torch.where(missed, 2.0, status)),
        torch.where(advance, t1, torch.where(descend, t_b, t)),
        torch.where(descend, k - 1, torch.where(climb, torch.minimum(k + 1, rays[_KMAX]), k)),
        torch.where(hit, torch.maximum(t, torch.minimum(t_b, t1)), lo), torch.where(hit, t1, hi),
        skipped.to(t.dtype),
    ))


def _fixed_step(g: _Relief, rays: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """One iteration of the reference marcher: a step of g.step, testing the new point."""
    t_end, base = rays[_TEND], rays[_BASE]
    status, t, k, lo, hi, run = state.unbind(0)
    active = status == 0
    t1 = torch.minimum(t + g.step, t_end)
    x1, y1, z1 = _at(rays, t1)
    at_end = t1 >= t_end
    hit = active & ((_gap(g, x1, y1, z1, *_uv(g, x1, y1, z1)) <= 0) | (at_end & (base > 0)))
    missed = active & at_end & ~hit
    return torch.stack((
        torch.where(hit, 1.0, torch.where(missed, 2.0, status)),
        torch.where(active, t1, t), k,
        torch.where(hit, t, lo), torch.where(hit, t1, hi), run,
    ))


def float32_spacing(x: float) -> float:
    """float32's ulp at |x| (at least at 1): a step this long or longer always moves a ray on."""
    return math.ulp(max(abs(x), 1.0)) * 2.0 ** 29  # float32 keeps 29 bits fewer than float64


def march_iterations_bound(length: float, step: float, start_exponent: float) -> int:
    """The most iterations either marcher takes for rays of at most `length` (world units),
    with a finest step of at least two float32 ulps of `length` (see _march).

    Every advance moves a ray by at least `step` or ends it; the LOD marcher's descents (one
    exponent each) come from the start exponent or follow a climb (one exponent, on an
    advance); so at most 2 (length / step + 1) + start_exponent + 1 iterations, the fixed
    marcher half of that.

    >>> march_iterations_bound(1.0, 0.25, 3)
    14
    """
    return 2 * (math.ceil(length / step) + 1) + int(start_exponent) + 1


def _drive(step_fn, g: _Relief, rays: torch.Tensor, state: torch.Tensor, *, max_iterations: int):
    """Iterate step_fn until every ray is done; returns the final state (S, R) and the work:
    iterations summed over the rays still marching (independent of timing and chunking).

    Finished rays are dropped once they are a quarter of the batch, which keeps the batch
    small without paying for a compaction every iteration. max_iterations: the bound of
    :func:`march_iterations_bound`; a ray still marching past it is a bug.
    """
    out = state.clone()
    ids = torch.arange(state.shape[1])
    work = 0
    marching = ids.numel()
    for _ in range(max_iterations):
        if not ids.numel():
            return out, work
        work += marching
        state = step_fn(g, rays, state)
        done = state[_STATUS] != 0
        n_done = int(done.sum())
        marching = ids.numel() - n_done
        if n_done * 4 >= ids.numel():
            out[:, ids[done]] = state[:, done]
            keep = ~done
            ids, rays, state = ids[keep], rays[:, keep], state[:, keep]
    raise RuntimeError(f"{ids.numel()} rays still marching after {max_iterations} iterations, past the "
                       f"marcher's bound (a bug): the first has constants {rays[:, 0].tolist()} and state "
                       f"{state[:, 0].tolist()}")


def _bisect(g: _Relief, rays: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, iterations: int) -> torch.Tensor:
    """Refine crossings bracketed in [lo, hi] (outside at lo, inside at hi); returns hi."""
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        x, y, z = _at(rays, mid)
        inside = _gap(g, x, y, z, *_uv(g, x, y, z)) <= 0
        hi = torch.where(inside, mid, hi)
        lo = torch.where(inside, lo, mid)
    return hi


def _march(g: _Relief, base_q: Quadric, origins: torch.Tensor, directions: torch.Tensor, *, method: str,
           refine: int, shadow: bool) -> tuple[torch.Tensor, torch.Tensor, int]:
    """First crossings of rays (R, 3) float64 (unit directions) with the displaced surface.

    Returns t (R,) float64 (inf on a miss), the rebased origins (R, 3) float64 that t is
    measured from, and the work. Rays march from their entry into the shell to where they
    leave it or meet the base surface (which lies inside the relief, so meeting it is a hit).
    shadow: the rays leave the surface toward the light; any crossing will do (t is then not
    the first one) and the LOD marcher starts at the finest step. Other rays start with the
    step whose uv footprint is about _START_TEXELS texels, where the bound gets informative.
    """
    t_in, t_out = _inside(_offset(base_q, g.thickness), origins, directions)
    b_in, b_out = _inside(base_q, origins, directions)
    start = t_in.clamp_min(0)
    meets_base = (b_in < b_out) & (b_out > start) & (b_in < t_out)
    end = torch.where(meets_base, torch.maximum(b_in, start), t_out)
    live = (start <= end) & torch.isfinite(start)
    result = torch.full_like(start, math.inf)
    rebased = origins.clone()
    if not live.any():
        return result, rebased, 0
    idx = live.nonzero().squeeze(1)
    o = origins[idx] + start[idx, None] * directions[idx]
    rebased[idx] = o
    d = directions[idx]
    # Only a ray that never leaves an open shell (level over a plane, along a cylinder's axis)
    # has no end: it is followed for _PERIODS table periods.
    cap = _PERIODS * sum(g.size) / g.scale
    length = torch.where(torch.isfinite(end[idx]), end[idx] - start[idx], cap)
    ox, oy, oz = o.unbind(1)
    dx, dy, dz = d.unbind(1)
    inf = torch.full_like(ox, math.inf)
    if g.kind == "plane":
        ca, cb, cl = torch.zeros_like(ox), dz, oz
    elif g.kind == "sphere":
        ca, cb, cl = torch.ones_like(ox), (o * d).sum(1), o.norm(dim=1) - g.radius
    else:
        ca, cb, cl = dx * dx + dz * dz, ox * dx + oz * dz, torch.hypot(ox, oz) - g.radius
    t_pole, v_pole = inf.clone(), torch.zeros_like(ox)
    if g.kind == "sphere":
        # d/dt of y / rho vanishes where (dy B - y0 A) t = y0 B - dy C: one root, where the
        # latitude along the line peaks (A, B, C: the line's xz-plane quadratic).
        qa, qb, qc = dx * dx + dz * dz, ox * dx + oz * dz, ox * ox + oz * oz
        den = dy * qb - oy * qa
        t_pole = torch.where(den != 0, (oy * qb - dy * qc) / den, inf)
        tp = torch.where(torch.isfinite(t_pole), t_pole, 0)
        v_pole = g.radius * torch.atan2(oy + tp * dy, torch.hypot(ox + tp * dx, oz + tp * dz))
    k_max = torch.ceil(torch.log2((length / g.step).clamp_min(1)))
    rays = torch.stack((ox, oy, oz, dx, dy, dz, length, meets_base[idx].to(ox.dtype), ca, cb, cl, t_pole, v_pole,
                        k_max)).to(torch.float32)
    n = idx.numel()
    zeros = torch.zeros(n, dtype=torch.float32)
    if shadow or method == "fixed":
        k0 = zeros
    else:
        # Footprint per unit of ray length: the direction's part along the surface.
        if g.kind == "plane":
            across = torch.hypot(dx, dy)
        else:
            axis = o.clone()
            if g.kind == "cylinder":
                axis[:, 1] = 0
            across = torch.sqrt((1 - (d * F.normalize(axis, dim=1)).sum(1).square()).clamp_min(0))
        reach = _START_TEXELS / (g.scale * g.step * across.to(torch.float32).clamp_min(1e-12))
        k0 = torch.floor(torch.log2(reach.clamp_min(1))).clamp_max(rays[_KMAX])
    state = torch.stack((zeros, zeros, k0, zeros, zeros, zeros))
    # Inference mode trims the dispatcher's work per operation, which is most of a small batch's.
    with torch.inference_mode():
        longest = float(rays[_TEND].max())
        # A step below float32's spacing of t would leave t where it is: never shorter than two ulps.
        g = g._replace(any_hit=shadow, step=max(g.step, 2 * float32_spacing(longest)))
        bound = march_iterations_bound(longest, g.step, float(rays[_KMAX].max()))
        final, work = _drive(_lod_step if method == "lod" else _fixed_step, g, rays, state, max_iterations=bound)
        hit = (final[_STATUS] == 1).nonzero().squeeze(1)
        t_hit = _bisect(g, rays[:, hit], final[_LO, hit], final[_HI, hit], refine)
    t = torch.full((n,), math.inf, dtype=torch.float64)
    t[hit] = t_hit.to(torch.float64)
    result[idx] = t
    return result, rebased, work


# ----------------------------------------------------------------------------- rendering


class GeometricRender(NamedTuple):
    """What :func:`render_geometric` returns for an (H, W) image with C channels.

    images: (C, H, W) linear radiance, 0 where no surface is hit. mask: (H, W) bool, hit.
    point: (3, H, W) world hit points on the displaced surface. normal: (3, H, W) its unit
    normals. uv: (2, H, W) texture coordinates (world units). shadow: (H, W) bool, the hit is
    in cast shadow (facing away from the light is shading, not listed). All 0 / False where
    mask is False. view_steps, shadow_steps: march iterations summed over the view and the
    shadow rays (the work, independent of timing).
    """

    images: torch.Tensor
    mask: torch.Tensor
    point: torch.Tensor
    normal: torch.Tensor
    uv: torch.Tensor
    shadow: torch.Tensor
    view_steps: int
    shadow_steps: int


def _albedo_of(albedo):
    """(constant (C,), None) or (None, texture (H, W, C)) from a number (C = 1), (C,) or a
    (C, Ht, Wt) texture."""
    a = torch.as_tensor(albedo, dtype=torch.float32)
    if not torch.isfinite(a).all():
        raise ValueError("albedo must be finite")
    if a.ndim <= 1 and a.numel() >= 1:
        return a.reshape(-1), None
    if a.ndim == 3 and min(a.shape) >= 1:
        return None, a.permute(1, 2, 0).contiguous()
    raise ValueError(f"albedo must be a number, (C,) or a (C, Ht, Wt) texture, got shape {tuple(a.shape)}")


def _shade_hits(quadric: Quadric, lod: LodHeight, slopes: torch.Tensor, point: torch.Tensor, directions, light,
                albedo_const, albedo_tex, brdf: Brdf, interpolation: str):
    """Radiance (R, C), displaced normals (R, 3) and uv (R, 2) at hit points (R, 3) float64."""
    frame = parameterize(quadric, point)
    s = lod.scale
    col, row = (frame.u * s).float(), (-frame.v * s).float()
    field = _interp(slopes, col, row, interpolation)
    disp = lod.amplitude * field[:, 0]
    h_u = lod.amplitude * s * field[:, 1]
    h_v = lod.amplitude * s * field[:, 2]
    n, tangent, bitangent = (x.float() for x in (frame.normal, frame.tangent, frame.bitangent))
    # Normal of p + h n: n - h_u / |P_u| t - h_v / |P_v| b, where the base's stretch |p_u|
    # (sphere: cos(lat)) grows with the displacement by the curvature across the direction.
    stretch_u, stretch_v = torch.ones_like(disp), torch.ones_like(disp)
    if quadric.kind != "plane":
        stretch_u = 1 + disp / quadric.radius
    if quadric.kind == "sphere":
        stretch_v = stretch_u
        stretch_u = stretch_u * torch.hypot(n[:, 0], n[:, 2]).clamp_min(1e-6)
    shaded_normal = F.normalize(n - (h_u / stretch_u)[:, None] * tangent - (h_v / stretch_v)[:, None] * bitangent,
                                dim=-1)
    if albedo_tex is None:
        rho = albedo_const.expand(point.shape[0], -1)
    else:
        th, tw = albedo_tex.shape[:2]
        rows_h, cols_w = lod.table.shape
        rho = _interp(albedo_tex, col * (tw / cols_w), row * (th / rows_h), "bilinear")
    value = shade(shaded_normal, rho, light.float(), -directions.float(), brdf)
    return value, shaded_normal, torch.stack((frame.u, frame.v), 1).float()


def render_geometric(quadric: Quadric, lod: LodHeight, camera: Camera, light_dir, *, albedo=0.8,
                     brdf: Brdf = Brdf(), method: str = "lod", step: float = 0.05, shadows: bool = True,
                     size: tuple[int, int] = (256, 256), interpolation: str = "bilinear", refine: int = 8,
                     chunk: int = 1 << 18) -> GeometricRender:
    """Ray-cast picture of a base surface displaced by amplitude * perturbation along its normal.

    quadric: plane, sphere or cylinder (others raise ValueError). lod: :func:`build_lod` of
    the height table. camera: :class:`Camera`. light_dir: 3 numbers, world frame, toward a
    distant white light of unit strength. albedo: a number (one channel), (C,) or a texture
    (C, Ht, Wt) stretched over one period of the table (bilinear, periodic). brdf: Lambert
    plus GGX, shaded by :func:`btftorch.render.shade`. Normals come from the table's
    central-difference slopes, interpolated like the heights, in the tangent frame.

    Rays march through the shell between the base surface and its offset by amplitude * max.
    method "lod": each iteration tests the segment [t, t + step 2^k] against the LOD bound B
    over its uv footprint (:func:`lod_bound`); the ray is outside the relief until its
    height above the base falls to B (a quadric intersection, in closed form). A segment
    cleared that way is skipped (and the step doubles after two skips in a row); otherwise
    the ray moves to where it meets B and the step halves, down to `step`, where the
    segment's end is tested and a crossing bisected. method "fixed": the reference, a test
    every `step`, then bisection. Both find the first crossing to within one `step` (a
    sliver thinner than that between two tests can be missed by both).

    step: the finest (lod) and only (fixed) step along the ray, texels (world step = step /
    scale). The lod marcher's cost grows with log(1 / step), the fixed one's with 1 / step.
    shadows: a second march from each lit hit toward the light (for "lod", any crossing
    found at any level ends it). interpolation: of the table between texels ("bicubic"
    bounds are looser). refine: bisection iterations (hits to within step / 2^refine).
    chunk: rays per batch (bounds the memory, about 0.5 kB a ray).
    Returns a :class:`GeometricRender`.

    >>> lod = build_lod(torch.zeros(4, 4), scale=1.0, amplitude=1.0)
    >>> cam = Camera(position=(0.0, 0.0, 4.0), orthographic=True, width=2.0)
    >>> r = render_geometric(plane(), lod, cam, (0.0, 1.0, 1.0), albedo=0.5, size=(2, 2))
    >>> round(r.images[0, 0, 0].item(), 6), r.mask.all().item()
    (0.353553, True)
    """
    if quadric.kind not in PARAMETRIC:
        raise ValueError(f"render_geometric displaces the {', '.join(PARAMETRIC)} quadrics only, got "
                         f"{quadric.kind!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    _check_interpolation(interpolation)
    step = _positive("step", step)
    if int(refine) != refine or refine < 0:
        raise ValueError(f"refine must be an integer >= 0, got {refine!r}")
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    rows, cols = _check_size(size)
    light = _light(light_dir)
    albedo_const, albedo_tex = _albedo_of(albedo)
    channels = albedo_const.numel() if albedo_tex is None else albedo_tex.shape[2]

    g = _relief(quadric, lod, step=step, interpolation=interpolation)
    dh_dx, dh_dy = height_slopes(lod.table)
    slopes = torch.stack((lod.table, dh_dx, dh_dy), -1)
    bias = _SHADOW_BIAS / lod.scale

    origins, directions = camera_rays(camera, size=(rows, cols))
    pixels = rows * cols
    images = torch.zeros(pixels, channels)
    mask = torch.zeros(pixels, dtype=torch.bool)
    points, normals = torch.zeros(pixels, 3), torch.zeros(pixels, 3)
    uvs = torch.zeros(pixels, 2)
    shadow = torch.zeros(pixels, dtype=torch.bool)
    view_work = shadow_work = 0
    for first in range(0, pixels, chunk):
        sl = slice(first, min(first + chunk, pixels))
        t, rebased, work = _march(g, quadric, origins[sl], directions[sl], method=method, refine=refine,
                                  shadow=False)
        view_work += work
        hit = torch.isfinite(t)
        ids = hit.nonzero().squeeze(1) + first
        if not ids.numel():
            continue
        p = rebased[hit] + t[hit, None] * directions[ids]
        value, n_shaded, uv = _shade_hits(quadric, lod, slopes, p, directions[ids], light, albedo_const,
                                          albedo_tex, brdf, interpolation)
        if shadows:
            lit = (n_shaded.double() @ light) > 0
            if lit.any():
                start = p[lit] + bias * normal(quadric, p[lit])
                t_sh, _, work = _march(g, quadric, start, light.expand_as(start), method=method, refine=0,
                                       shadow=True)
                shadow_work += work
                blocked = torch.zeros_like(lit)
                blocked[lit] = torch.isfinite(t_sh)
                shadow[ids] = blocked
                value = value * (~blocked)[:, None]
        images[ids] = value
        mask[ids] = True
        points[ids] = p.float()
        normals[ids] = n_shaded
        uvs[ids] = uv
    return GeometricRender(images.T.reshape(channels, rows, cols), mask.reshape(rows, cols),
                           points.T.reshape(3, rows, cols), normals.T.reshape(3, rows, cols),
                           uvs.T.reshape(2, rows, cols), shadow.reshape(rows, cols), view_work, shadow_work)
