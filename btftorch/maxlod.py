"""Marching a quadric displaced by a height table: the max-LOD traversal of its relief shell
and the fixed-step reference (:func:`march_shell`, for :func:`btftorch.surfaces.render_geometric`).

Rays march through the shell between the base surface and its offset by the relief's
thickness, in world units. The LOD marcher bounds the relief over each segment's uv
footprint with the table's level-of-detail maps (:mod:`btftorch.lod`) and skips what the
bound clears, in closed form against the offset quadric; both marchers run on the core of
:mod:`btftorch.march` (driver, fixed step, bisection) and the samplers of
:mod:`btftorch.heightfield`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from .heightfield import bilinear_corners, neighbourhoods
from .lod import LodHeight, bound_texels, flat_levels, interpolate
from .march import bisect, drive, fixed_step, float32_spacing
from .quadrics import Quadric, inside_interval, offset_surface

#: A segment sweeping more longitude than this (radians) passes next to the pole axis: its u
#: footprint is taken as the whole period.
_WIDE_SWEEP = 3.0
#: View rays start with the step whose uv footprint is about this many texels.
_START_TEXELS = 2.0
#: A ray that never leaves the shell is followed this many table periods (H + W texels each).
_PERIODS = 4
#: A direction's part along the surface is taken as at least this (a ray along the normal
#: has a zero footprint and would start at an unbounded step).
_MIN_ACROSS = 1e-12


class Relief(NamedTuple):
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


def relief_of(quadric: Quadric, lod: LodHeight, *, step: float, interpolation: str) -> Relief:
    """The marchers' view of `quadric` displaced by `lod`, marching `step` texels."""
    return Relief(
        quadric.kind,
        quadric.radius,
        lod.amplitude * float(lod.levels[0]),
        step / lod.scale,
        lod.amplitude,
        lod.scale,
        tuple(lod.table.shape),
        lod.table[..., None],
        neighbourhoods(lod.table, 2),
        neighbourhoods(lod.table, 3),
        flat_levels(lod),
        len(lod.levels) - 1,
        interpolation,
    )


def _lift(g: Relief, x, y, z):
    """Height of points above the base surface, along its normal lines."""
    if g.kind == "plane":
        return z
    if g.kind == "sphere":
        return torch.sqrt(x * x + y * y + z * z) - g.radius
    return torch.hypot(x, z) - g.radius


def _uv(g: Relief, x, y, z):
    if g.kind == "plane":
        return x, y
    u = g.radius * torch.atan2(x, z)
    if g.kind == "cylinder":
        return u, y
    return u, g.radius * torch.atan2(y, torch.hypot(x, z))


def _gap(g: Relief, x, y, z, u, v):
    """Height of points above the displaced surface (<= 0: inside the solid)."""
    s = g.scale
    if g.interpolation == "bilinear":
        relief = bilinear_corners(g.corners, g.size, u * s, -v * s)
    else:
        relief = interpolate(g.table, u * s, -v * s, g.interpolation)[:, 0]
    return _lift(g, x, y, z) - g.amplitude * relief


# Ray rows: origin (3), direction (3), t_end, base (1: the ray meets the base surface at
# t_end), the lift quadratic (ca, cb, cl: see _below), t_pole and v_pole (sphere: where the
# latitude along the ray peaks, and v there), k_max (coarsest step exponent).
_OX, _OY, _OZ, _DX, _DY, _DZ, _TEND, _BASE, _CA, _CB, _CL, _TPOLE, _VPOLE, _KMAX = range(14)
# State rows: status (_MARCHING, _HIT, _MISSED), t, k (step = step * 2^k), bracket lo, hi,
# run (1: the last iteration skipped its segment).
_STATUS, _T, _K, _LO, _HI, _RUN = range(6)
_MARCHING, _HIT, _MISSED = 0.0, 1.0, 2.0


def _below(g: Relief, ca, cb, cl, level):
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
        return (
            torch.where(cb < 0, root, torch.where(cb > 0, -inf, flat_in)),
            torch.where(cb < 0, inf, torch.where(cb > 0, root, flat_out)),
        )
    c = (cl - level) * (cl + level + 2 * g.radius)
    disc = cb * cb - ca * c
    sq = torch.sqrt(disc.clamp_min(0))
    q = -(cb + torch.where(cb >= 0, sq, -sq))
    r1, r2 = q / ca, c / q
    two = (disc > 0) & (ca > 0)
    # A ray along the cylinder's axis keeps its lift: below the level everywhere or nowhere.
    along = (ca == 0) & (c <= 0)
    return (
        torch.where(two, torch.minimum(r1, r2), torch.where(along, -inf, inf)),
        torch.where(two, torch.maximum(r1, r2), torch.where(along, inf, -inf)),
    )


def _at(rays: torch.Tensor, t: torch.Tensor):
    """Points (x, y, z) of the rays at t."""
    return (
        torch.addcmul(rays[_OX], t, rays[_DX]),
        torch.addcmul(rays[_OY], t, rays[_DY]),
        torch.addcmul(rays[_OZ], t, rays[_DZ]),
    )


def _footprint(g: Relief, rays: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor, u1, v1):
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


def _lod_step(g: Relief, rays: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """One iteration of the LOD marcher over every ray: test the segment [t, t + step 2^k].

    B, the LOD bound over the segment's uv footprint, bounds the relief there, so the ray is
    outside the relief up to where its lift first falls to B (t_b, in closed form, see
    _below). If that is past the segment, the segment is skipped and the next one is twice
    as long; otherwise the ray moves on to t_b and the step halves; at the finest step the
    segment's end is tested against the surface instead (a crossing is bracketed in
    [t_b, end] for bisection).
    """
    status, t, k, lo, hi, run = state.unbind(0)
    active = status == _MARCHING
    t_end = rays[_TEND]
    t1 = torch.minimum(t + g.step * torch.exp2(k), t_end)
    x1, y1, z1 = _at(rays, t1)
    u1, v1 = _uv(g, x1, y1, z1)
    bound = g.amplitude * bound_texels(
        g.flat, g.n, g.blocks, g.size, *_footprint(g, rays, t, t1, u1, v1), g.interpolation
    )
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
    return torch.stack(
        (
            torch.where(hit, _HIT, torch.where(missed, _MISSED, status)),
            torch.where(advance, t1, torch.where(descend, t_b, t)),
            torch.where(descend, k - 1, torch.where(climb, torch.minimum(k + 1, rays[_KMAX]), k)),
            torch.where(hit, torch.maximum(t, torch.minimum(t_b, t1)), lo),
            torch.where(hit, t1, hi),
            skipped.to(t.dtype),
        )
    )


def _fixed_step(g: Relief, rays: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """One iteration of the reference marcher: a step of g.step, testing the new point."""
    status, t, k, lo, hi, run = state.unbind(0)
    active = status == _MARCHING
    t1, crossed, at_end = fixed_step(lambda t: _inside(g, rays, t), t, rays[_TEND], g.step, active)
    # Unlike a heightfield's, this shell can end on the base surface, which lies inside the
    # relief: reaching it is a hit.
    hit = crossed | (active & at_end & (rays[_BASE] > 0))
    missed = active & at_end & ~hit
    return torch.stack(
        (
            torch.where(hit, _HIT, torch.where(missed, _MISSED, status)),
            torch.where(active, t1, t),
            k,
            torch.where(hit, t, lo),
            torch.where(hit, t1, hi),
            run,
        )
    )


def march_iterations_bound(length: float, step: float, start_exponent: float) -> int:
    """The most iterations either marcher takes for rays of at most `length` (world units),
    with a finest step of at least two float32 ulps of `length` (see march_shell).

    Every advance moves a ray by at least `step` or ends it; the LOD marcher's descents (one
    exponent each) come from the start exponent or follow a climb (one exponent, on an
    advance); so at most 2 (length / step + 1) + start_exponent + 1 iterations, the fixed
    marcher half of that.

    >>> march_iterations_bound(1.0, 0.25, 3)
    14
    """
    return 2 * (math.ceil(length / step) + 1) + int(start_exponent) + 1


def _inside(g: Relief, rays: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The rays at t are on or inside the displaced surface (R,) bool."""
    x, y, z = _at(rays, t)
    return _gap(g, x, y, z, *_uv(g, x, y, z)) <= 0


def _bisect(g: Relief, rays: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, iterations: int) -> torch.Tensor:
    """Refine crossings bracketed in [lo, hi] (outside at lo, inside at hi); returns hi."""
    return bisect(lambda t: _inside(g, rays, t), lo, hi, iterations)


def march_shell(
    g: Relief,
    base_q: Quadric,
    origins: torch.Tensor,
    directions: torch.Tensor,
    *,
    method: str,
    refine: int,
    shadow: bool,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """First crossings of rays (R, 3) float64 (unit directions) with the displaced surface.

    Returns t (R,) float64 (inf on a miss), the rebased origins (R, 3) float64 that t is
    measured from, and the work. Rays march from their entry into the shell to where they
    leave it or meet the base surface (which lies inside the relief, so meeting it is a hit).
    shadow: the rays leave the surface toward the light; any crossing will do (t is then not
    the first one) and the LOD marcher starts at the finest step. Other rays start with the
    step whose uv footprint is about _START_TEXELS texels, where the bound gets informative.
    """
    t_in, t_out = inside_interval(offset_surface(base_q, g.thickness), origins, directions)
    b_in, b_out = inside_interval(base_q, origins, directions)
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
    rays = torch.stack(
        (ox, oy, oz, dx, dy, dz, length, meets_base[idx].to(ox.dtype), ca, cb, cl, t_pole, v_pole, k_max)
    ).to(torch.float32)
    n = idx.numel()
    zeros = torch.zeros(n, dtype=torch.float32, device=rays.device)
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
        reach = _START_TEXELS / (g.scale * g.step * across.to(torch.float32).clamp_min(_MIN_ACROSS))
        k0 = torch.floor(torch.log2(reach.clamp_min(1))).clamp_max(rays[_KMAX])
    state = torch.stack((zeros, zeros, k0, zeros, zeros, zeros))
    # Inference mode trims the dispatcher's work per operation, which is most of a small batch's.
    with torch.inference_mode():
        longest = float(rays[_TEND].max())
        # A step below float32's spacing of t would leave t where it is: never shorter than two ulps.
        g = g._replace(any_hit=shadow, step=max(g.step, 2 * float32_spacing(longest)))
        bound = march_iterations_bound(longest, g.step, float(rays[_KMAX].max()))
        step_fn = _lod_step if method == "lod" else _fixed_step
        final, _, work = drive(
            lambda r, s: step_fn(g, r, s),
            rays,
            state,
            finished=lambda r, s: s[_STATUS] != _MARCHING,
            max_iterations=bound,
        )
        hit = (final[_STATUS] == _HIT).nonzero().squeeze(1)
        t_hit = _bisect(g, rays[:, hit], final[_LO, hit], final[_HI, hit], refine)
    t = torch.full((n,), math.inf, dtype=torch.float64, device=rays.device)
    t[hit] = t_hit.to(torch.float64)
    result[idx] = t
    return result, rebased, work
