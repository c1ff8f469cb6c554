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
bounds clear, and refines crossings by bisection (the driver, bisection and shadow bias of
:mod:`btftorch.march`, the samplers of :mod:`btftorch.heightfield`, shared with the
heightfield renderer); :func:`trace_base` gives the per-pixel BTF lookup (texel and local
light and view directions) on the bare base surface.

Angles are radians, directions unit vectors. The quadric functions keep their inputs' dtype;
camera rays are float64, pictures and LOD maps float32.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from .brdf import Brdf, radiance
from .camera import Camera, camera_rays, check_size, light_direction
from .conventions import angles
from .errors import BtfInputError
from .heightfield import bilinear_corners, height_slopes, neighbourhoods
from .lod import (
    INTERPOLATIONS,
    LodHeight,
    bound_texels,
    build_lod,
    check_interpolation,
    flat_levels,
    interpolate,
    lod_bound,
    sample,
)
from .march import bisect, drive, float32_spacing, shadow_bias
from .quadrics import (
    KINDS,
    PARAMETRIC,
    Quadric,
    SurfaceFrame,
    cylinder,
    inside_interval,
    intersect,
    normal,
    offset_surface,
    parameterize,
    plane,
    positive_number,
    sphere,
)

#: The public surface API, whichever module of the split holds it.
__all__ = [
    "BaseTrace",
    "Camera",
    "GeometricRender",
    "INTERPOLATIONS",
    "KINDS",
    "LodHeight",
    "METHODS",
    "PARAMETRIC",
    "Quadric",
    "SurfaceFrame",
    "build_lod",
    "camera_rays",
    "cylinder",
    "intersect",
    "lod_bound",
    "march_iterations_bound",
    "normal",
    "parameterize",
    "plane",
    "render_geometric",
    "sample",
    "sphere",
    "trace_base",
]

METHODS = ("lod", "fixed")
#: A segment sweeping more longitude than this (radians) passes next to the pole axis: its u
#: footprint is taken as the whole period.
_WIDE_SWEEP = 3.0
#: View rays start with the step whose uv footprint is about this many texels.
_START_TEXELS = 2.0
#: A ray that never leaves the shell is followed this many table periods (H + W texels each).
_PERIODS = 4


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
        raise BtfInputError(f"trace_base supports the {', '.join(PARAMETRIC)} quadrics, got {quadric.kind!r}")
    rows, cols = check_size(size)
    light = light_direction(light_dir)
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
    return BaseTrace(
        mask.reshape(rows, cols),
        uv.reshape(2, rows, cols).float(),
        (point.T * mask).reshape(3, rows, cols).float(),
        configs.reshape(rows, cols, 4).float(),
    )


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
    return _Relief(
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
        relief = bilinear_corners(g.corners, g.size, u * s, -v * s)
    else:
        relief = interpolate(g.table, u * s, -v * s, g.interpolation)[:, 0]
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
            torch.where(hit, 1.0, torch.where(missed, 2.0, status)),
            torch.where(advance, t1, torch.where(descend, t_b, t)),
            torch.where(descend, k - 1, torch.where(climb, torch.minimum(k + 1, rays[_KMAX]), k)),
            torch.where(hit, torch.maximum(t, torch.minimum(t_b, t1)), lo),
            torch.where(hit, t1, hi),
            skipped.to(t.dtype),
        )
    )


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
    return torch.stack(
        (
            torch.where(hit, 1.0, torch.where(missed, 2.0, status)),
            torch.where(active, t1, t),
            k,
            torch.where(hit, t, lo),
            torch.where(hit, t1, hi),
            run,
        )
    )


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


def _bisect(g: _Relief, rays: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, iterations: int) -> torch.Tensor:
    """Refine crossings bracketed in [lo, hi] (outside at lo, inside at hi); returns hi."""

    def inside(t):
        x, y, z = _at(rays, t)
        return _gap(g, x, y, z, *_uv(g, x, y, z)) <= 0

    return bisect(inside, lo, hi, iterations)


def _march(
    g: _Relief,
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
        step_fn = _lod_step if method == "lod" else _fixed_step
        final, _, work = drive(
            lambda r, s: step_fn(g, r, s), rays, state, finished=lambda r, s: s[_STATUS] != 0, max_iterations=bound
        )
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
        raise BtfInputError("albedo must be finite")
    if a.ndim <= 1 and a.numel() >= 1:
        return a.reshape(-1), None
    if a.ndim == 3 and min(a.shape) >= 1:
        return None, a.permute(1, 2, 0).contiguous()
    raise BtfInputError(f"albedo must be a number, (C,) or a (C, Ht, Wt) texture, got shape {tuple(a.shape)}")


def _shade_hits(
    quadric: Quadric,
    lod: LodHeight,
    slopes: torch.Tensor,
    point: torch.Tensor,
    directions,
    light,
    albedo_const,
    albedo_tex,
    brdf: Brdf,
    interpolation: str,
):
    """Radiance (R, C), displaced normals (R, 3) and uv (R, 2) at hit points (R, 3) float64."""
    frame = parameterize(quadric, point)
    s = lod.scale
    col, row = (frame.u * s).float(), (-frame.v * s).float()
    field = interpolate(slopes, col, row, interpolation)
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
    shaded_normal = F.normalize(
        n - (h_u / stretch_u)[:, None] * tangent - (h_v / stretch_v)[:, None] * bitangent, dim=-1
    )
    if albedo_tex is None:
        rho = albedo_const.expand(point.shape[0], -1)
    else:
        th, tw = albedo_tex.shape[:2]
        rows_h, cols_w = lod.table.shape
        rho = interpolate(albedo_tex, col * (tw / cols_w), row * (th / rows_h), "bilinear")
    value = radiance(shaded_normal, rho, light.float(), -directions.float(), brdf)
    return value, shaded_normal, torch.stack((frame.u, frame.v), 1).float()


def render_geometric(
    quadric: Quadric,
    lod: LodHeight,
    camera: Camera,
    light_dir,
    *,
    albedo=0.8,
    brdf: Brdf = Brdf(),
    method: str = "lod",
    step: float = 0.05,
    shadows: bool = True,
    size: tuple[int, int] = (256, 256),
    interpolation: str = "bilinear",
    refine: int = 8,
    chunk: int = 1 << 18,
) -> GeometricRender:
    """Ray-cast picture of a base surface displaced by amplitude * perturbation along its normal.

    quadric: plane, sphere or cylinder (others raise BtfInputError). lod: :func:`build_lod` of
    the height table. camera: :class:`Camera`. light_dir: 3 numbers, world frame, toward a
    distant white light of unit strength. albedo: a number (one channel), (C,) or a texture
    (C, Ht, Wt) stretched over one period of the table (bilinear, periodic). brdf: Lambert
    plus GGX, shaded by :func:`btftorch.brdf.radiance`. Normals come from the table's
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
        raise BtfInputError(
            f"quadric: render_geometric displaces the {', '.join(PARAMETRIC)} quadrics only, got {quadric.kind!r}"
        )
    if method not in METHODS:
        raise BtfInputError(f"method must be one of {METHODS}, got {method!r}")
    check_interpolation(interpolation)
    step = positive_number("step", step)
    if int(refine) != refine or refine < 0:
        raise BtfInputError(f"refine must be an integer >= 0, got {refine!r}")
    if int(chunk) != chunk or chunk < 1:
        raise BtfInputError(f"chunk must be a positive integer, got {chunk!r}")
    rows, cols = check_size(size)
    light = light_direction(light_dir)
    albedo_const, albedo_tex = _albedo_of(albedo)
    channels = albedo_const.numel() if albedo_tex is None else albedo_tex.shape[2]

    g = _relief(quadric, lod, step=step, interpolation=interpolation)
    dh_dx, dh_dy = height_slopes(lod.table)
    slopes = torch.stack((lod.table, dh_dx, dh_dy), -1)
    # A hit is bisected to within step / 2^refine along its view ray.
    bias = shadow_bias(step / 2**refine) / lod.scale  # world units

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
        t, rebased, work = _march(g, quadric, origins[sl], directions[sl], method=method, refine=refine, shadow=False)
        view_work += work
        hit = torch.isfinite(t)
        ids = hit.nonzero().squeeze(1) + first
        if not ids.numel():
            continue
        p = rebased[hit] + t[hit, None] * directions[ids]
        value, n_shaded, uv = _shade_hits(
            quadric, lod, slopes, p, directions[ids], light, albedo_const, albedo_tex, brdf, interpolation
        )
        if shadows:
            lit = (n_shaded.double() @ light) > 0
            if lit.any():
                start = p[lit] + bias * normal(quadric, p[lit])
                t_sh, _, work = _march(g, quadric, start, light.expand_as(start), method=method, refine=0, shadow=True)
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
    return GeometricRender(
        images.T.reshape(channels, rows, cols),
        mask.reshape(rows, cols),
        points.T.reshape(3, rows, cols),
        normals.T.reshape(3, rows, cols),
        uvs.T.reshape(2, rows, cols),
        shadow.reshape(rows, cols),
        view_work,
        shadow_work,
    )
