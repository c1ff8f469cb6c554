"""The maximum-mipmap traversal of a heightfield in texture space (Tevs et al. 2008).

The pyramid (:func:`build_max_mipmap`), the ray batch (:class:`Rays`), one traversal step
over a batch (:func:`maxmip_step`, driven by :mod:`btftorch.render` through
:func:`btftorch.march.drive`) and its proven step bound (:func:`march_steps_bound`). Level 0
holds, per bilinear cell, the max of its four corners; level k the max of 2 x 2 cells of
level k - 1 (ceil pooling: a map that is not 2^n wide behaves as padded with -inf). A ray
that stays above a cell's max over the interval it spends in the cell skips the cell and
climbs one level; otherwise it descends, and at level 0 the first intersection with the
bilinear patch is solved exactly (a quadratic in t).
"""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from .errors import BtfInputError
from .heightfield import neighbourhoods, wrap

log = logging.getLogger(__name__)

#: A march of more steps than this per ray is refused before it starts (a relief whose rays
#: cross millions of cells: a height map given in the wrong unit); above _WARN_STEPS it
#: is warned about.
MAX_STEPS = 1_000_000
_WARN_STEPS = 100_000

#: Tolerance of the traversal, along the ray (texels of t): a ray this close to a cell
#: border, ahead of it, is taken to be in the next cell, and hits this far past a cell's
#: exit count in the cell. It grows with the float32 rounding of the ray's position (see
#: maxmip_step's push ahead), so that every step crosses a border however far the ray has gone.
_ADVANCE = 1e-4
#: ... plus this share of the magnitudes in o + t d: 16 float32 ulps, a margin over the few
#: ulps that computing a position and its exit distance can lose.
_ROUNDING = 2.0**-19


class MaxMipmap(NamedTuple):
    """Max pyramid of a (periodic) height map, every level flattened into one tensor.

    flat: all levels, level 0 first, row-major. offsets, widths, rows: (levels,) int64.
    corners: (4, H * W) heights of each bilinear cell's corners (h00, h01, h10, h11),
    :func:`btftorch.heightfield.neighbourhoods`.
    size: (H, W) of the wrapped domain (cells == texels).
    """

    flat: torch.Tensor
    offsets: torch.Tensor
    widths: torch.Tensor
    rows: torch.Tensor
    corners: torch.Tensor
    size: tuple[int, int]


def build_max_mipmap(height: torch.Tensor) -> MaxMipmap:
    """Max pyramid of a periodic (H, W) height map, down to one cell holding the global max."""
    h = height.to(torch.float32)
    corners = neighbourhoods(h, 2)
    level = corners.amax(dim=0).reshape(h.shape)
    levels = [level]
    while max(level.shape) > 1:
        level = F.max_pool2d(level[None, None], 2, stride=2, ceil_mode=True)[0, 0]
        levels.append(level)
    sizes = torch.tensor([lv.numel() for lv in levels], device=h.device)
    offsets = torch.cumsum(sizes, 0) - sizes
    return MaxMipmap(
        flat=torch.cat([lv.reshape(-1) for lv in levels]),
        offsets=offsets,
        widths=torch.tensor([lv.shape[1] for lv in levels], device=h.device),
        rows=torch.tensor([lv.shape[0] for lv in levels], device=h.device),
        corners=corners,
        size=(h.shape[0], h.shape[1]),
    )


class Rays(NamedTuple):
    """A batch of R rays: origin (ou, ov, oz), direction (du, dv, dz), length t_max; all (R,)."""

    ou: torch.Tensor
    ov: torch.Tensor
    oz: torch.Tensor
    du: torch.Tensor
    dv: torch.Tensor
    dz: torch.Tensor
    t_max: torch.Tensor


def _patch_along_ray(corners, a0, b0, du, dv, z0, dz):
    """(A, B, C) of f(s) = h - z = C s^2 + B s + A: the bilinear patch of corners (4, ...)
    (h00, h01, h10, h11) minus the ray a = a0 + du s, b = b0 + dv s, z = z0 + dz s."""
    h00, h01, h10, h11 = corners.unbind(0)
    e1 = h01 - h00
    e2 = h10 - h00
    e3 = h00 - h01 - h10 + h11
    a_coef = h00 + e1 * a0 + e2 * b0 + e3 * a0 * b0 - z0
    b_coef = e1 * du + e2 * dv + e3 * (a0 * dv + b0 * du) - dz
    return a_coef, b_coef, e3 * du * dv


def _first_root(corners, a0, b0, du, dv, z0, dz, span, reach):
    """First s in [0, span + reach] where the bilinear patch rises to the ray; inf where none.

    Patch h(a, b) = h00 + e1 a + e2 b + e3 a b in local coordinates a, b in [0, 1], ray
    a = a0 + du s, b = b0 + dv s, z = z0 + dz s: f(s) = h - z = C s^2 + B s + A.
    """
    a_coef, b_coef, c_coef = _patch_along_ray(corners, a0, b0, du, dv, z0, dz)
    inf = torch.full_like(a0, math.inf)
    disc = b_coef * b_coef - 4 * c_coef * a_coef
    sq = torch.sqrt(disc.clamp_min(0))
    # Stable quadratic roots: q = -(B + sign(B) sqrt(disc)) / 2, roots q / C and A / q.
    q = -0.5 * (b_coef + torch.where(b_coef >= 0, sq, -sq))
    r1 = torch.where(c_coef != 0, q / c_coef, inf)
    r2 = torch.where(q != 0, a_coef / q, inf)
    # Roots up to `reach` past the exit count here: a hit exactly on a border (rounding puts
    # it either side) must not be missed.
    end = span + reach
    r1 = torch.where((disc >= 0) & (r1 >= 0) & (r1 <= end), r1, inf)
    r2 = torch.where((disc >= 0) & (r2 >= 0) & (r2 <= end), r2, inf)
    root = torch.minimum(r1, r2)
    return torch.where(a_coef >= 0, torch.zeros_like(a0), root)


def _cell(x: torch.Tensor, d: torch.Tensor, size: torch.Tensor, period: int):
    """Wrapped coordinate and index of the cell (of `size` texels) a ray moving by d enters at x.

    A point on a cell border belongs to the cell ahead of the ray, so the distance to the exit
    is never zero and a ray never stalls on a border.
    """
    xw = wrap(x, period)
    backward = d < 0
    xw = torch.where(backward & (xw == 0), torch.full_like(xw, period), xw)
    index = torch.where(backward, torch.ceil(xw / size) - 1, torch.floor(xw / size))
    return xw, index


def _nudges(o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-ray constants (base, per unit of cell size) of how far ahead (signed, texels) a
    coordinate o + t d is pushed to find its cell: eps d along the ray (added per step), plus
    the coordinate's own rounding, _ROUNDING (|o| + cell size), so that an axis the ray hardly
    moves along (e.g. running on a column's border) is pushed by next to nothing."""
    sign = torch.sign(d) * _ROUNDING
    return sign * o.abs(), sign


def pack_rays(rays: Rays) -> torch.Tensor:
    """The per-ray constants (13, R) that :func:`maxmip_step` reads."""
    (base_u, per_u), (base_v, per_v) = _nudges(rays.ou, rays.du), _nudges(rays.ov, rays.dv)
    return torch.stack((*rays, 1 / rays.du.abs(), 1 / rays.dv.abs(), base_u, base_v, per_u, per_v))


def _enter(rays, t, level_f, flat, offsets, widths, rows, rows_h: int, cols_w: int):
    """The cell a ray at t is in at its level: what both traversals (:func:`maxmip_step`,
    :func:`lift_step`) read of it. Returns the position in the level-0 cell (a0, b0), the exit
    distances along u and v, the cell's coordinates (cu, cv) at the level, its size, the
    tolerance eps, the cell's max and its level-0 index."""
    ou, ov, _, du, dv, _, _, inv_du, inv_dv, base_u, base_v, per_u, per_v = rays.unbind(0)
    level = level_f.to(torch.int64)
    size = torch.exp2(level_f)
    eps = _ADVANCE + _ROUNDING * t
    ahead_u = du * eps + base_u + per_u * size
    ahead_v = dv * eps + base_v + per_v * size
    u, cu = _cell(ou + t * du + ahead_u, du, size, cols_w)
    v, cv = _cell(ov + t * dv + ahead_v, dv, size, rows_h)
    u, v = u - ahead_u, v - ahead_v  # the true position, in the frame of the cell found
    # inv_du is +inf for a ray that never crosses a u border.
    exit_u = torch.where(du > 0, torch.clamp_max(cu * size + size, cols_w) - u, u - cu * size)
    exit_v = torch.where(dv > 0, torch.clamp_max(cv * size + size, rows_h) - v, v - cv * size)
    exit_u = torch.where(du == 0, inv_du, exit_u * inv_du)
    exit_v = torch.where(dv == 0, inv_dv, exit_v * inv_dv)
    width = widths[level]
    cu_i = cu.to(torch.int64).clamp(min=0).minimum(width - 1)
    cv_i = cv.to(torch.int64).clamp(min=0).minimum(rows[level] - 1)
    cell_max = flat[offsets[level] + cv_i * width + cu_i]
    cell0 = cv_i.clamp_max(rows_h - 1) * cols_w + cu_i.clamp_max(cols_w - 1)
    return u - cu, v - cv, exit_u, exit_v, cu, cv, size, eps, cell_max, cell0


def _next_level(level_f, descend, advance, exit_u, exit_v, du, dv, cu, cv, size, rows_h: int, cols_w: int, top: int):
    """The level after a step: one down on a descent; on an advance one up when the border
    crossed is also a border of the parent cell (Tevs et al.); a sibling cell inside the same
    parent is tested at the same level."""
    across_u = exit_u <= exit_v
    border = torch.where(across_u, torch.where(du > 0, cu + 1, cu), torch.where(dv > 0, cv + 1, cv))
    leaves_parent = (torch.remainder(border, 2) == 0) | (border * size >= torch.where(across_u, cols_w, rows_h))
    climbed = torch.where(leaves_parent, (level_f + 1).clamp_max(top), level_f)
    return torch.where(descend, level_f - 1, torch.where(advance, climbed, level_f))


def maxmip_step(rays, state, flat, offsets, widths, rows, corners, rows_h: int, cols_w: int, top: int):
    """One traversal step of every ray; returns the new state.

    rays (13, R): ou, ov, oz, du, dv, dz, t_max, 1 / |du|, 1 / |dv|, then the nudges of u and
    v (:func:`_nudges`: base u, base v, per size u, per size v). state (3, R): t, level, t_hit.
    A ray is done once t > t_max (it is then :func:`parked` and left alone).
    Written without data-dependent shapes so that torch.compile fuses it into one loop.

    Progress: the cell is found from the position pushed ahead (ahead_u, ahead_v) by more
    than float32 rounding can move it, the exit distance from the true position, so every
    exit lies ahead by more than t's own spacing and a ray moved to its exit is in the next cell at the next
    step: each advance crosses a cell border (see march_steps_bound).
    """
    oz, du, dv, dz, t_max = rays[2], rays[3], rays[4], rays[5], rays[6]
    t, level_f, t_hit = state.unbind(0)
    active = t <= t_max
    a0, b0, exit_u, exit_v, cu, cv, size, eps, cell_max, cell0 = _enter(
        rays, t, level_f, flat, offsets, widths, rows, rows_h, cols_w
    )
    t_exit = torch.minimum(t + torch.minimum(exit_u, exit_v), t_max)
    z_t = oz + dz * t
    # The lowest point of the ray in the cell, reaching eps past the exit like the root
    # search, so a hit exactly on the border is not lost to rounding.
    z_low = torch.where(dz < 0, oz + dz * (t_exit + eps), z_t)
    may_hit = (z_low <= cell_max) & active
    finest = may_hit & (level_f == 0)
    s = _first_root(torch.index_select(corners, 1, cell0), a0, b0, du, dv, z_t, dz, t_exit - t, eps)
    found = finest & torch.isfinite(s)
    t_hit = torch.where(found, t + s, t_hit)
    advance = active & (~may_hit | (finest & ~found))
    level_f = _next_level(
        level_f, may_hit & (level_f > 0), advance, exit_u, exit_v, du, dv, cu, cv, size, rows_h, cols_w, top
    )
    done = found | (advance & (t_exit >= t_max))
    t = torch.where(done, parked(t_max), torch.where(advance, t_exit, t))
    return torch.stack((t, level_f, t_hit))


def _highest_above(corners, a0, b0, du, dv, z0, dz, span):
    """max over s in [0, span] of the bilinear patch minus the ray (the f(s) = C s^2 + B s + A
    of :func:`_first_root`): at the ends, or at the vertex when f is concave there."""
    a_coef, b_coef, c_coef = _patch_along_ray(corners, a0, b0, du, dv, z0, dz)
    ends = torch.maximum(a_coef, a_coef + span * (b_coef + span * c_coef))
    vertex = -b_coef / (2 * c_coef).clamp_max(-1e-30)
    inside = (c_coef < 0) & (vertex > 0) & (vertex < span)
    return torch.where(inside, torch.maximum(ends, a_coef - b_coef * b_coef / (4 * c_coef).clamp_max(-1e-30)), ends)


def lift_step(rays, state, flat, offsets, widths, rows, corners, rows_h: int, cols_w: int, top: int):
    """One step of the lift traversal (the shadow field of :mod:`btftorch.render`): how far
    a rising ray must be raised to clear the surface, max over t of h(o + t d) - (oz + t dz).

    rays (13, R) as :func:`maxmip_step` (dz > 0, t_max the unraised ray's reach to the top);
    state (3, R): t, level, lift. The ray is the unraised one plus lift, so its reach is
    t_max - lift / dz; cells entirely below the raised ray are skipped (their surface minus
    the ray is below the lift found so far, which only grows), and at level 0 the patch's
    highest point above the ray, exactly, raises it. Every level-0 cell is resolved in one
    step, so the traversal takes no more steps than :func:`maxmip_step` on the same ray.
    """
    oz, du, dv, dz, t_max = rays[2], rays[3], rays[4], rays[5], rays[6]
    t, level_f, lift = state.unbind(0)
    reach = t_max - lift / dz
    active = t <= reach
    a0, b0, exit_u, exit_v, cu, cv, size, eps, cell_max, cell0 = _enter(
        rays, t, level_f, flat, offsets, widths, rows, rows_h, cols_w
    )
    t_exit = torch.minimum(t + torch.minimum(exit_u, exit_v), reach)
    z_t = oz + lift + dz * t
    may_hit = (z_t <= cell_max) & active
    finest = may_hit & (level_f == 0)
    above = _highest_above(torch.index_select(corners, 1, cell0), a0, b0, du, dv, z_t, dz, t_exit - t)
    lift = torch.where(finest, lift + above.clamp_min(0), lift)
    advance = active & (~may_hit | finest)
    level_f = _next_level(
        level_f, may_hit & (level_f > 0), advance, exit_u, exit_v, du, dv, cu, cv, size, rows_h, cols_w, top
    )
    done = advance & (t_exit >= t_max - lift / dz)
    t = torch.where(done, parked(t_max), torch.where(advance, t_exit, t))
    return torch.stack((t, level_f, lift))


def parked(t_max: torch.Tensor) -> torch.Tensor:
    """Where a done ray (a hit, or the end reached) is parked: past t_max, which is how the
    texture-space marchers, whose state has no status row, tell a done ray. 2 t_max + 1 stays
    past t_max in float32 at any length, where t_max + a little would round back onto it."""
    return 2 * t_max + 1


def march_steps_bound(t_max: torch.Tensor, du: torch.Tensor, dv: torch.Tensor, levels: int) -> torch.Tensor:
    """The most max-mipmap traversal steps a ray can take (per ray, float64): the bound the
    marcher is held to.

    A ray of horizontal length t_max and direction (du, dv) crosses at most
    t_max (|du| + |dv|) + 4 texel borders (the period's edge is one of them, and the
    tolerance may count one more at each end); every advance crosses at least one border
    and no border twice, every descent (one level a step) comes from the start level or
    follows a climb (one level, on an advance), and a hit ends the ray: at most
    2 borders + levels + 1 steps. The horizontal length is the relief times tan(theta), so
    a periodic map with a huge relief legitimately crosses many tiles.

    >>> int(march_steps_bound(torch.tensor([10.0]), torch.tensor([1.0]), torch.tensor([0.0]), 4))
    33
    """
    borders = torch.ceil(t_max.double() * (du.double().abs() + dv.double().abs())) + 4
    return 2 * borders + levels + 1


def march_cost(
    relief: float, configs: torch.Tensor, *, shadows: bool = True, levels: int = 0, step: float | None = None
) -> tuple[int, float]:
    """(most steps a ray may take, its horizontal travel in texels) to render a height map of
    `relief` texels (max - min) under configs (N, 4) radians: view rays travel relief x
    tan(theta_v), shadow rays relief x tan(theta_l). step None: the max-mipmap marcher
    (:func:`march_steps_bound`), else the fixed-step marcher of that step.

    >>> steps, travel = march_cost(2.0, torch.tensor([[0.0, 0.0, math.pi / 4, 0.0]]), levels=3)
    >>> steps, round(travel, 6)
    (18, 2.0)
    """
    thetas = configs[:, [0, 2]] if shadows else configs[:, 2:3]
    travel = relief * math.tan(float(thetas.max())) if len(configs) else 0.0
    if step is not None:
        return math.ceil(travel / step) + 2, travel
    # A bound of Python numbers: worked out on the CPU, wherever the images are.
    diagonal = torch.tensor([math.sqrt(0.5)], dtype=torch.float64, device="cpu")
    return int(march_steps_bound(torch.tensor([travel], device="cpu"), diagonal, diagonal, levels)), travel


def check_march_cost(
    relief: float, configs: torch.Tensor, *, shadows: bool, levels: int, step: float | None, texel: float = 1.0
) -> None:
    """Refuse a render whose rays would take more than MAX_STEPS steps each (warn above
    _WARN_STEPS): the relief, in texels, is then far beyond what the map's size makes
    plausible, most often a height map in another unit. texel: grid texels per map texel."""
    steps, travel = march_cost(relief, configs, shadows=shadows, levels=levels, step=step)
    if steps <= _WARN_STEPS:
        return
    theta = math.degrees(float((configs[:, [0, 2]] if shadows else configs[:, 2:3]).max()))
    what = (
        f"height: a relief of {relief * texel:.4g} texels seen or lit at up to {theta:.1f} deg makes rays "
        f"travel up to {travel * texel:.4g} texels, {steps} marching steps each"
    )
    if steps > MAX_STEPS:
        raise BtfInputError(
            f"{what} (more than {MAX_STEPS}): heights are in texels (1 = one texel width); "
            "scale the height map or lower theta"
        )
    log.warning("%s: the render will be slow", what)
