"""Heightfield renderer: rectified images of a height map with occlusion, cast shadows and a BRDF.

Geometry. A height map (H, W) holds heights (texel units) at texel centres; between centres
the surface is bilinear. Grid coordinates are (u, v) = (column, row), so the surface frame of
CONVENTIONS.md is x = u, y = -v. Pixel (r, c) of a rectified image shows what the view ray
through the reference-plane point (u, v, z) = (c, r, 0) hits first.

Rays. Every ray is P(t) = O + t D with a horizontal direction of unit length, so t is the
horizontal distance travelled and D_z the slope. View rays start above the highest point and
descend; shadow rays leave the hit point toward the light and rise until they clear the
highest point.

Acceleration. The maximum mipmap (Tevs et al. 2008; the paper's level-of-detail maps, see
:mod:`btftorch.maxmip`), the first level tested following the length of the interval the
ray has to cover. A plain fixed-step marcher over the same surface is kept as the
reference. Both run on the core they share with the surface caster (:mod:`btftorch.march`:
batch driver, fixed step, bisection, shadow bias; :mod:`btftorch.heightfield`: samplers,
slopes and their normals; :func:`btftorch.brdf.radiance`: shading). Cast shadows do not depend
on the view: a light's :func:`shadow_field`, kept across calls by :class:`ShadowFields`, serves them all.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from typing import NamedTuple

import torch
import torch.nn.functional as F

from .brdf import Brdf, radiance
from .conventions import BOUNDARIES
from .errors import BtfInputError
from .geometry import config_directions, group_by_view
from .heightfield import bilinear, bilinear_corners, height_slopes, neighbourhoods, refine_bicubic, slope_normal
from .march import bisect, drive, fixed_step, float32_spacing, shadow_bias
from .maxmip import (  # noqa: F401 - MAX_STEPS and march_cost are read from here
    MAX_STEPS,
    MaxMipmap,
    Rays,
    build_max_mipmap,
    check_march_cost,
    lift_step,
    march_cost,
    march_steps_bound,
    maxmip_step,
    pack_rays,
    parked,
)
from .progress import Progress

log = logging.getLogger(__name__)

#: Refinement of the grid for interpolation="bicubic".
BICUBIC_SCALE = 4
#: A normal map's z is capped below at this when it becomes slopes (a grazing normal).
MIN_NORMAL_Z = 1e-3
#: Pixels rendered together; bounds the working memory (about 150 bytes a pixel).
DEFAULT_CHUNK = 1 << 19
#: Bisection iterations of the fixed-step marcher's hits: within step / 2^10.
_FIXED_REFINE = 10
#: View rays start this far (texels) above the highest point and end as far below the lowest.
_RELIEF_MARGIN = 1e-3
#: A horizontal direction component below this is zero (phi = 90 degrees up to rounding), and a
#: direction whose horizontal part is below _VERTICAL is vertical (no march).
_SNAP = 1e-6
_VERTICAL = 1e-7
#: sin(theta) is clamped to at least this where it divides, which only a vertical direction
#: (masked out by _VERTICAL) reaches.
_MIN_SIN = 1e-12
#: boundary="clamp" pads the map by the rays' reach plus this many texels (the bilinear cell a
#: ray ends in, and one for rounding), at most this many map sizes on each side, which bounds
#: the padded map's memory (25 times the map's) for a huge relief.
_CLAMP_SPARE_TEXELS = 2
_CLAMP_MAX_SIZES = 2
#: render(shadow_method=...): "march" (a shadow ray per pixel and configuration, exact),
#: "field" (a shadow field per light, :class:`ShadowFields`), "auto" (the field for the lights
#: whose configurations are counted to pay for it: FIELD_BREAK_EVEN).
SHADOW_METHODS = ("auto", "march", "field")
#: Shadow-field nodes per map texel along each axis: 2 makes a field 3 times dearer and is no
#: closer to the march, the undecided cells being marched (scripts/bench_fields.py).
FIELD_SUPERSAMPLE = 1
#: "auto" gives a light its field when it is used by at least FIELD_BREAK_EVEN x supersample^2
#: configurations: a field (one lift ray per node) costs about one shadow march, and each use
#: still marches its undecided cells and looks the rest up, about half a march (256 x 256
#: stones, scripts/bench_fields.py).
FIELD_BREAK_EVEN = 3.0
#: Bytes of fields a :class:`ShadowFields` keeps: under "auto" the lights past it (the least
#: used first) are marched; under "field" they are computed where needed and not kept.
FIELD_MAX_BYTES = 1 << 30
#: A cell is undecided (marched) when a shadowed node lies within this many texels of it: a
#: crease of the bilinear surface just past a cell casts a shadow no corner's ray meets.
_FIELD_RING_TEXELS = 1


class RenderResult(NamedTuple):
    """What :func:`render` returns, for N configurations of an (H, W) map.

    images: (N, C, H, W) linear radiance. hit: (N, 3, H, W) the first hit of each pixel's view
    ray as (column, row, height) in texels (columns and rows unwrapped, may leave [0, W)).
    shadow: (N, H, W) bool, the hit point is in cast shadow (attached shadow is shading, not
    listed here). steps: traversal steps taken by the slowest ray batch (diagnostics).
    """

    images: torch.Tensor
    hit: torch.Tensor
    shadow: torch.Tensor
    steps: int


def _below(rays, corners, size: tuple[int, int]):
    """The test "on or under the surface at t" (R,) of rays (7, R): ou, ov, oz, du, dv, dz, t_max."""
    ou, ov, oz, du, dv, dz, _ = rays.unbind(0)
    return lambda t: bilinear_corners(corners, size, ou + t * du, ov + t * dv) >= oz + t * dz


def _fixed_step(rays, state, corners, step: float, rows_h: int, cols_w: int):
    """One fixed step of every ray (rays (7, R), state (2, R): t, t_hit).

    The texture-space state has no status row (it shares _run with the max-mipmap step): a
    done ray is parked past t_max, which also keeps its later steps inactive.
    """
    t_max = rays[6]
    t, t_hit = state.unbind(0)
    t1, hit, at_end = fixed_step(_below(rays, corners, (rows_h, cols_w)), t, t_max, step, t <= t_max)
    return torch.stack((torch.where(hit | at_end, parked(t_max), t1), torch.where(hit, t1, t_hit)))


def _bisect(rays, lo, hi, corners, iterations: int, rows_h: int, cols_w: int):
    """Refine hits bracketed in [lo, hi] (R,) of rays (7, R) by bisection."""
    return bisect(_below(rays, corners, (rows_h, cols_w)), lo, hi, iterations)


_COMPILED: dict[str, object] = {}


def _kernel(name: str, compiled: bool):
    """The step function `name`, fused by torch.compile when asked (compiled once a process).

    Calls with a size-1 dimension run eagerly: torch.compile specialises sizes 0 and 1, so
    they would cost a second compile (tens of seconds) for a trivial batch.
    """
    fn = {"maxmip": maxmip_step, "lift": lift_step, "fixed": _fixed_step, "bisect": _bisect, "shade": _shade_hits}[name]
    if not compiled:
        return fn
    if name not in _COMPILED:
        fused = torch.compile(fn, dynamic=True)

        def call(*args):
            tiny = any(isinstance(a, torch.Tensor) and 1 in a.shape for a in args)
            return (fn if tiny else fused)(*args)

        _COMPILED[name] = call
    return _COMPILED[name]


def _run(
    step, rays: torch.Tensor, state: torch.Tensor, consts: tuple, *, compact_every: int, max_steps: int
) -> tuple[torch.Tensor, int]:
    """Drive `step` until every ray is past t_max (row 6 of rays); returns t_hit (R,), steps.

    rays (F, R) per-ray constants; state (S, R) with t first and t_hit last; max_steps: the
    proven bound of the traversal for these rays (see :func:`btftorch.march.drive`).
    """
    final, steps, _ = drive(
        lambda r, s: step(r, s, *consts),
        rays,
        state,
        finished=lambda r, s: s[0] > r[6],
        max_iterations=max_steps,
        compact_every=compact_every,
    )
    return final[-1], steps


def march_maxmip(
    pyr: MaxMipmap, rays: Rays, *, compiled: bool = False, compact_every: int = 4, lift: bool = False
) -> tuple[torch.Tensor, int]:
    """First-hit distance t (R,) of each ray (inf where it reaches t_max unhit), and steps.

    lift: instead, how far (texels, >= 0) each rising ray must be raised to clear the surface
    (:func:`btftorch.maxmip.lift_step`). Every ray ends within :func:`march_steps_bound`
    steps (checked: past it is a bug)."""
    rows_h, cols_w = pyr.size
    top = pyr.offsets.numel() - 1
    n = rays.ou.shape[0]
    packed = pack_rays(rays)
    level = torch.ceil(torch.log2(rays.t_max.clamp_min(1))).clamp(0, top)
    state = torch.stack((torch.zeros_like(level), level, torch.full_like(level, 0.0 if lift else math.inf)))
    consts = (pyr.flat, pyr.offsets, pyr.widths, pyr.rows, pyr.corners, rows_h, cols_w, top)
    bound = int(march_steps_bound(rays.t_max, rays.du, rays.dv, top).max()) + compact_every if n else 0
    step = _kernel("lift" if lift else "maxmip", compiled)
    return _run(step, packed, state, consts, compact_every=compact_every, max_steps=bound)


def march_fixed(
    pyr: MaxMipmap,
    rays: Rays,
    *,
    step: float = 0.1,
    refine: int = _FIXED_REFINE,
    compiled: bool = False,
    compact_every: int = 8,
) -> tuple[torch.Tensor, int]:
    """Reference marcher: samples every `step` texels, then bisects the bracketing step."""
    rows_h, cols_w = pyr.size
    n = rays.ou.shape[0]
    packed = torch.stack(tuple(rays))
    state = torch.stack((torch.zeros(n, device=packed.device), torch.full((n,), math.inf, device=packed.device)))
    # A step below float32's spacing of t would leave t where it is: never shorter than two
    # ulps of the longest ray; then one step a `step` (the last parks the ray), two to spare
    # for the rounding of the sums t + step.
    t_max = float(rays.t_max.max()) if n else 0.0
    step = max(step, 2 * float32_spacing(t_max))
    bound = math.ceil(t_max / step) + 2 + compact_every
    t_hit, steps = _run(
        _kernel("fixed", compiled),
        packed,
        state,
        (pyr.corners, step, rows_h, cols_w),
        compact_every=compact_every,
        max_steps=bound,
    )
    hit = (torch.isfinite(t_hit) & (t_hit > 0)).nonzero().squeeze(1)
    if hit.numel():
        hi = t_hit[hit]
        t_hit[hit] = _kernel("bisect", compiled)(
            packed[:, hit], (hi - step).clamp_min(0), hi, pyr.corners, refine, rows_h, cols_w
        )
    return t_hit, steps


def _pad_for_clamp(height: torch.Tensor, margin: int) -> torch.Tensor:
    return F.pad(height[None, None], (margin, margin, margin, margin), mode="replicate")[0, 0]


def _texel_field(height: torch.Tensor, albedo: torch.Tensor, slopes: torch.Tensor | None) -> torch.Tensor:
    """Per-texel shading data (H, W, 2 + C): surface-frame slopes dh/dx, dh/dy (the height's,
    or `slopes` (2, H, W) of a normal map), then albedo."""
    if slopes is None:
        slopes = torch.stack(height_slopes(height))
    return torch.cat((slopes, albedo), 0).permute(1, 2, 0).contiguous()


def normal_slopes(normals: torch.Tensor) -> torch.Tensor:
    """The slopes (dh/dx, dh/dy) (2, H, W) a unit normal map (3, H, W) shades with: -n_x / n_z,
    -n_y / n_z, the normal's z capped below at MIN_NORMAL_Z (a grazing normal, unbounded slope).

    >>> normal_slopes(torch.tensor([-0.6, 0.0, 0.8]).reshape(3, 1, 1)).flatten().tolist()
    [0.75, -0.0]
    """
    return -normals[:2] / normals[2:3].clamp_min(MIN_NORMAL_Z)


def _shade_hits(field, hit_u, hit_v, in_shadow, omega_l, omega_v, brdf: Brdf):
    """Radiance (K, P, C) at hit points (K, P) from the texel field, for K direction pairs (K, 3)."""
    k, p = hit_u.shape
    data = bilinear(field, hit_u.reshape(-1), hit_v.reshape(-1)).reshape(k, p, -1)
    # Texture space is the plane case (t, b, n = x, y, z): no frame, and no curvature stretch.
    normal = slope_normal(data[..., 0], data[..., 1])
    return radiance(normal, data[..., 2:], omega_l[:, None], omega_v[:, None], brdf, in_shadow)


def _check_inputs(height, albedo, configs, light_intensity, boundary):
    if height.ndim != 2:
        raise BtfInputError(f"height must be (H, W), got shape {tuple(height.shape)}")
    if albedo.ndim != 3 or albedo.shape[1:] != height.shape:
        raise BtfInputError(f"albedo must be (C, {height.shape[0]}, {height.shape[1]}), got {tuple(albedo.shape)}")
    if configs.ndim != 2 or configs.shape[1] != 4:
        raise BtfInputError(f"configs must be (N, 4) radians, got {tuple(configs.shape)}")
    if not (torch.isfinite(height).all() and torch.isfinite(configs).all()):
        raise BtfInputError("height and configs must be finite")
    thetas = configs[:, [0, 2]]
    if (thetas < 0).any() or (thetas >= math.pi / 2).any():
        raise BtfInputError("configs: theta_l and theta_v must lie in [0, pi/2)")
    if light_intensity is not None and light_intensity.shape != (configs.shape[0], albedo.shape[0]):
        raise BtfInputError(f"light_intensity must be (N, C) = ({configs.shape[0]}, {albedo.shape[0]})")
    if boundary not in BOUNDARIES:
        raise BtfInputError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")


def render(
    height: torch.Tensor,
    albedo: torch.Tensor,
    configs: torch.Tensor,
    *,
    brdf: Brdf = Brdf(),
    light_intensity: torch.Tensor | None = None,
    boundary: str = "periodic",
    shadows: bool = True,
    method: str = "maxmip",
    step: float = 0.1,
    interpolation: str = "bilinear",
    compiled: bool = False,
    chunk: int = DEFAULT_CHUNK,
    progress: bool = False,
    normals: torch.Tensor | None = None,
    shadow_method: str = "march",
    shadow_fields: ShadowFields | None = None,
) -> RenderResult:
    """Rectified images of a height map under N (light, view) configurations.

    height (H, W) in texels; albedo (C, H, W); configs (N, 4) radians
    (theta_l, phi_l, theta_v, phi_v); light_intensity (N, C) or None for white unit light.
    boundary: "periodic" (the sample tiles) or "clamp" (edges extend outward).
    method: "maxmip" (maximum-mipmap traversal) or "fixed" (reference, `step` texels).
    interpolation: the surface between texel centres, "bilinear" (exact intersection) or
    "bicubic" (Catmull-Rom, refined BICUBIC_SCALE times and marched as bilinear: smoother
    silhouettes and normals for BICUBIC_SCALE^2 times the cells).
    compiled: fuse the marchers with torch.compile (pays off above ~10 M pixels).
    chunk: pixels rendered together (bounds memory). progress: a bar on a terminal and lines in the log.
    normals (3, H, W) unit, or None: a normal map that shades in place of the height's own
    normals (the height still decides visibility and cast shadows).
    shadow_method: "march" (a shadow ray per pixel and configuration, exact), "field" (the
    hit's cell in its light's :func:`shadow_field`: shadowed where its four nodes are, lit
    where no node within _FIELD_RING_TEXELS is, marched in between; unlike the march only
    where a shadow thinner than a texel slips between nodes), "auto" (the field for the
    lights that recur enough, :meth:`ShadowFields.chosen`: counted, never timed).
    shadow_fields: the fields kept across calls (:class:`ShadowFields` of this height map);
    None: made for this call alone.
    Returns a :class:`RenderResult`; images (N, C, H, W).

    >>> h = torch.zeros(8, 8); rho = torch.full((1, 8, 8), 0.5)
    >>> c = torch.tensor([[math.pi / 3, 0.0, 0.0, 0.0]])
    >>> round(render(h, rho, c).images[0, 0, 3, 3].item(), 6)
    0.25
    """
    _check_inputs(height, albedo, configs, light_intensity, boundary)
    if normals is not None and normals.shape != (3, *height.shape):
        raise BtfInputError(f"normals must be (3, {height.shape[0]}, {height.shape[1]}), got {tuple(normals.shape)}")
    if method not in ("maxmip", "fixed"):
        raise BtfInputError(f"method must be 'maxmip' or 'fixed', got {method!r}")
    if interpolation not in ("bilinear", "bicubic"):
        raise BtfInputError(f"interpolation must be 'bilinear' or 'bicubic', got {interpolation!r}")
    if shadow_method not in SHADOW_METHODS:
        raise BtfInputError(f"shadow_method must be one of {SHADOW_METHODS}, got {shadow_method!r}")
    if shadow_fields is not None:
        shadow_fields.check(height.to(torch.float32), boundary, interpolation)
    by_field = torch.zeros(configs.shape[0], dtype=torch.bool, device=configs.device)
    if shadows and shadow_method != "march":
        keys = light_keys(configs)
        if shadow_fields is None:
            shadow_fields = ShadowFields(height, boundary=boundary, interpolation=interpolation)
        chosen = set(keys) if shadow_method == "field" else shadow_fields.chosen(keys)
        by_field = (configs[:, 0] > 0) & torch.tensor([k in chosen for k in keys], device=configs.device)
    rows_h, cols_w = height.shape
    height = height.to(torch.float32)
    albedo = albedo.to(torch.float32)
    slopes = None if normals is None else normal_slopes(normals.to(torch.float32))
    margin = 0
    if boundary == "clamp":
        reach = float(height.max() - height.min()) * math.tan(float(configs[:, [0, 2]].max()))
        margin = min(int(math.ceil(reach)) + _CLAMP_SPARE_TEXELS, _CLAMP_MAX_SIZES * max(rows_h, cols_w))
        height = _pad_for_clamp(height, margin)
        albedo = F.pad(albedo[None], (margin,) * 4, mode="replicate")[0]
        if slopes is not None:
            slopes = F.pad(slopes[None], (margin,) * 4, mode="replicate")[0]
    # Bicubic: march a bilinear surface over a grid refined `scale` times by bicubic
    # interpolation; lengths (heights included) are in fine texels until the hits come out.
    scale = BICUBIC_SCALE if interpolation == "bicubic" else 1
    if scale > 1:
        height = refine_bicubic(height, scale) * scale
        albedo = refine_bicubic(albedo, scale).clamp_min(0)
        slopes = None if slopes is None else refine_bicubic(slopes, scale)
    pyr = build_max_mipmap(height)
    field = _texel_field(height, albedo, slopes)
    z_top = float(height.max()) + _RELIEF_MARGIN
    z_bottom = float(height.min()) - _RELIEF_MARGIN
    check_march_cost(
        z_top - z_bottom,
        configs,
        shadows=shadows,
        levels=pyr.offsets.numel() - 1,
        step=None if method == "maxmip" else step * scale,
        texel=1.0 / scale,
    )
    if method == "maxmip":
        march = lambda p, r: march_maxmip(p, r, compiled=compiled)  # noqa: E731
        hit_uncertainty = 0.0  # the bilinear patch is intersected exactly
    else:
        march = lambda p, r: march_fixed(p, r, step=step * scale, compiled=compiled)  # noqa: E731
        hit_uncertainty = step / 2**_FIXED_REFINE
    bias = shadow_bias(hit_uncertainty) * scale  # grid texels

    n_cfg = configs.shape[0]
    n_chan = albedo.shape[0]
    omega_l, omega_v = (w.to(torch.float32) for w in config_directions(configs.to(torch.float64)))
    rr, cc = torch.meshgrid(
        (torch.arange(rows_h, dtype=torch.float32, device=height.device) + margin) * scale,
        (torch.arange(cols_w, dtype=torch.float32, device=height.device) + margin) * scale,
        indexing="ij",
    )
    rr, cc = rr.reshape(-1), cc.reshape(-1)
    pixels = rr.numel()
    images = rr.new_empty(n_cfg, n_chan, pixels)
    hits = rr.new_empty(n_cfg, 3, pixels)
    shadow_out = torch.zeros(n_cfg, pixels, dtype=torch.bool, device=rr.device)
    per_chunk = max(1, chunk // pixels)
    max_steps = 0
    # Configurations of one view (ubo81: 81 lights a view) share its view rays: chunks follow
    # the configurations grouped by view, each view is marched once, in the chunk that meets
    # it first, and its hits are kept for the next chunk, where the same view goes on.
    view_of, order = group_by_view(configs)
    some_config = view_of.new_empty(int(view_of.max()) + 1 if n_cfg else 0).scatter_(
        0, view_of, torch.arange(n_cfg, device=view_of.device)
    )
    kept: dict[int, torch.Tensor] = {}
    bar = Progress(n_cfg, desc="render", unit="image", enabled=progress)
    for first in range(0, n_cfg, per_chunk):
        idx = order[first : first + per_chunk]
        wl, wv = omega_l[idx], omega_v[idx]
        chunk_views = torch.unique_consecutive(view_of[idx]).tolist()
        new = [v for v in chunk_views if v not in kept]
        if new:
            hit_u, hit_v, hit_z, steps = _view_hits(pyr, march, omega_v[some_config[new]], cc, rr, z_top, z_bottom)
            max_steps = max(max_steps, steps)
            kept.update(zip(new, torch.stack((hit_u, hit_v, hit_z), 1)))
        kept = {v: kept[v] for v in chunk_views}
        hit_u, hit_v, hit_z = torch.stack([kept[v] for v in view_of[idx].tolist()], 1).unbind(0)
        in_shadow = torch.zeros_like(hit_u, dtype=torch.bool)
        if shadows:
            # Marched where the field leaves the pixel undecided and for the lights without one.
            undecided = None
            fielded = by_field[idx].nonzero().squeeze(1)
            if fielded.numel():
                lights = [keys[i] for i in idx[fielded].tolist()]
                sure, undecided_there = _field_shadow(
                    shadow_fields, lights, wl[fielded], hit_u[fielded], hit_v[fielded], scale=scale, margin=margin,
                    bias=bias / scale, chunk=chunk, compiled=compiled,
                )  # fmt: skip
                in_shadow[fielded] = sure
                undecided = torch.ones_like(in_shadow)
                undecided[fielded] = undecided_there
            marched, steps = _shadow_test(pyr, march, wl, hit_u, hit_v, hit_z, z_top, bias, only=undecided)
            in_shadow |= marched
            max_steps = max(max_steps, steps)
        value = _kernel("shade", compiled)(field, hit_u, hit_v, in_shadow, wl, wv, brdf)
        if light_intensity is not None:
            value = value * light_intensity[idx].to(torch.float32)[:, None, :]
        images[idx] = value.permute(0, 2, 1)
        hits[idx] = torch.stack((hit_u / scale - margin, hit_v / scale - margin, hit_z / scale), 1)
        shadow_out[idx] = in_shadow
        bar.update(len(idx))
    bar.close()
    return RenderResult(
        images=images.reshape(n_cfg, n_chan, rows_h, cols_w),
        hit=hits.reshape(n_cfg, 3, rows_h, cols_w),
        shadow=shadow_out.reshape(n_cfg, rows_h, cols_w),
        steps=max_steps,
    )


def _snap(d: torch.Tensor) -> torch.Tensor:
    """Direction components that are zero up to rounding (phi = 90 degrees), made exactly zero."""
    return torch.where(d.abs() < _SNAP, torch.zeros_like(d), d)


def _view_hits(pyr, march, omega_v, cc, rr, z_top, z_bottom):
    """First hits (K, P) of the view rays of K view directions through P reference-plane points."""
    k, p = omega_v.shape[0], cc.numel()
    sin_v = torch.hypot(omega_v[:, 0], omega_v[:, 1])
    tan_v = sin_v / omega_v[:, 2]
    oblique = sin_v > _VERTICAL
    # Horizontal travel toward -omega_v, in grid axes (u = x, v = -y).
    du = _snap(torch.where(oblique, -omega_v[:, 0] / sin_v.clamp_min(_MIN_SIN), torch.zeros_like(sin_v)))
    dv = _snap(torch.where(oblique, omega_v[:, 1] / sin_v.clamp_min(_MIN_SIN), torch.zeros_like(sin_v)))
    start = z_top * tan_v
    ou = cc[None] - du[:, None] * start[:, None]
    ov = rr[None] - dv[:, None] * start[:, None]
    hit_u = cc.expand(k, p).clone()
    hit_v = rr.expand(k, p).clone()
    steps = 0
    if oblique.any():
        sel = oblique.nonzero().squeeze(1)
        m = sel.numel()
        ex = lambda x: x[sel, None].expand(m, p).reshape(-1)  # noqa: E731 - per-direction to per-ray
        rays = Rays(
            ou[sel].reshape(-1),
            ov[sel].reshape(-1),
            torch.full((m * p,), z_top, device=cc.device),
            ex(du),
            ex(dv),
            ex(-1 / tan_v),
            ex((z_top - z_bottom) * tan_v),
        )
        t, steps = march(pyr, rays)
        # A view ray always meets the surface before z_bottom; inf only from rounding.
        t = torch.where(torch.isfinite(t), t, rays.t_max)
        hit_u[sel] = (rays.ou + t * rays.du).reshape(m, p)
        hit_v[sel] = (rays.ov + t * rays.dv).reshape(m, p)
    hit_z = bilinear_corners(pyr.corners, pyr.size, hit_u.reshape(-1), hit_v.reshape(-1)).reshape(k, p)
    return hit_u, hit_v, hit_z, steps


def _shadow_test(pyr, march, omega_l, hit_u, hit_v, hit_z, z_top, bias: float, only=None):
    """Cast-shadow flags (K, P) of hit points for K light directions, the rays starting
    `bias` grid texels above them; only (K, P) bool or None: the points marched (the others
    are left unshadowed)."""
    k, p = hit_u.shape
    sin_l = torch.hypot(omega_l[:, 0], omega_l[:, 1])
    tan_l = sin_l / omega_l[:, 2]
    du = _snap(omega_l[:, 0] / sin_l.clamp_min(_MIN_SIN))
    dv = _snap(-omega_l[:, 1] / sin_l.clamp_min(_MIN_SIN))
    oz = hit_z + bias
    t_max = (z_top - oz).clamp_min(0) * tan_l[:, None]
    in_shadow = torch.zeros(k, p, dtype=torch.bool, device=hit_u.device)
    candidate = (t_max > 0) & (sin_l[:, None] > _VERTICAL)
    if only is not None:
        candidate &= only
    if not candidate.any():
        return in_shadow, 0
    sel = candidate.reshape(-1).nonzero().squeeze(1)
    ex = lambda x: x[:, None].expand(k, p).reshape(-1)[sel]  # noqa: E731 - per-direction to per-ray
    rays = Rays(
        hit_u.reshape(-1)[sel],
        hit_v.reshape(-1)[sel],
        oz.reshape(-1)[sel],
        ex(du),
        ex(dv),
        ex(1 / tan_l),
        t_max.reshape(-1)[sel],
    )
    t, steps = march(pyr, rays)
    in_shadow.view(-1)[sel] = torch.isfinite(t)
    return in_shadow, steps


def light_keys(configs: torch.Tensor) -> list[tuple[float, float]]:
    """Each configuration's light (theta_l, phi_l) as float32 values: the name its field is kept under."""
    return [tuple(x) for x in configs[:, :2].to(torch.float32).tolist()]


def shadow_field(
    height: torch.Tensor,
    omega_l: torch.Tensor,
    *,
    boundary: str = "periodic",
    interpolation: str = "bilinear",
    supersample: int = FIELD_SUPERSAMPLE,
    margin: int = 0,
    chunk: int = DEFAULT_CHUNK,
    compiled: bool = False,
) -> torch.Tensor:
    """Shadow fields (L, s (H + 2 margin), s (W + 2 margin)) of a height map (H, W) in texels
    for L directional lights omega_l (L, 3) (unit, toward the light), s = supersample.

    A directional light sees a point p = (u, v, z) iff z >= S(u, v) = max over t >= 0 of
    h((u, v) + t d) - t cot(theta_l), d the light's horizontal direction: S depends on the
    light alone, not on the view. The field holds S - h (texels, >= 0) at nodes every 1 / s
    texel, node (i, j) at (column, row) = (j / s - margin, i / s - margin); a point of the
    surface is in cast shadow where S - h exceeds the shadow bias. One lift ray per node
    (:func:`btftorch.maxmip.lift_step`) on the surface the render marches (interpolation).
    margin: texels past the map's edges the nodes reach, for boundary="clamp" (view rays hit
    outside the map there); a periodic map wraps, margin is then 0.

    >>> round(float(shadow_field(torch.zeros(4, 4), torch.tensor([[0.6, 0.0, 0.8]])).max()), 6)
    0.0
    """
    if height.ndim != 2 or omega_l.ndim != 2 or omega_l.shape[1] != 3 or (omega_l[:, 2] <= 0).any():
        raise BtfInputError(f"height (H, W) and omega_l (L, 3) above the plane, got {height.shape}, {omega_l.shape}")
    rows_h, cols_w = height.shape
    omega_l = omega_l.to(torch.float32)
    sin_l = torch.hypot(omega_l[:, 0], omega_l[:, 1])
    tan_l = sin_l / omega_l[:, 2]
    h = height.to(torch.float32)
    pad = margin = margin if boundary == "clamp" else 0
    if boundary == "clamp":
        reach = float(h.max() - h.min()) * (float(tan_l.max()) if len(tan_l) else 0.0)
        pad += min(int(math.ceil(reach)) + _CLAMP_SPARE_TEXELS, _CLAMP_MAX_SIZES * max(rows_h, cols_w))
        h = _pad_for_clamp(h, pad)
    scale = BICUBIC_SCALE if interpolation == "bicubic" else 1
    if scale > 1:
        h = refine_bicubic(h, scale) * scale
    pyr = build_max_mipmap(h)
    z_top = float(h.max()) + _RELIEF_MARGIN
    theta = torch.atan2(sin_l, omega_l[:, 2])[:, None]
    check_march_cost(
        z_top - float(h.min()), theta.expand(-1, 4), shadows=True, levels=pyr.offsets.numel() - 1, step=None
    )
    s = int(supersample)
    rows_f, cols_f = s * (rows_h + 2 * margin), s * (cols_w + 2 * margin)
    node_v, node_u = torch.meshgrid(
        *[(torch.arange(n, device=h.device) / s + (pad - margin)) * scale for n in (rows_f, cols_f)], indexing="ij"
    )
    node_u, node_v = node_u.reshape(-1), node_v.reshape(-1)
    node_z = bilinear_corners(pyr.corners, pyr.size, node_u, node_v)
    nodes = node_u.numel()
    out = node_z.new_zeros(omega_l.shape[0], nodes)
    # Rays toward the light, in grid axes (u = x, v = -y); a vertical light shadows nothing.
    du = _snap(omega_l[:, 0] / sin_l.clamp_min(_MIN_SIN))
    dv = _snap(-omega_l[:, 1] / sin_l.clamp_min(_MIN_SIN))
    oblique = (sin_l > _VERTICAL).nonzero().squeeze(1)
    total = oblique.numel() * nodes
    for first in range(0, total, max(1, chunk)):
        ray = torch.arange(first, min(first + chunk, total), device=h.device)
        light, node = oblique[ray // nodes], ray % nodes
        t_max = (z_top - node_z[node]).clamp_min(0) * tan_l[light]
        keep = t_max > 0
        light, node = light[keep], node[keep]
        rays = Rays(node_u[node], node_v[node], node_z[node], du[light], dv[light], 1 / tan_l[light], t_max[keep])
        lift, _ = march_maxmip(pyr, rays, compiled=compiled, lift=True)
        out[light, node] = lift / scale
    return out.reshape(-1, rows_f, cols_f)


class ShadowFields:
    """Shadow fields (:func:`shadow_field`) of one height map, kept across :func:`render`
    calls: pass the same object to every call that renders the map (the BTF stage renders its
    targets batch by batch, and each light recurs in every view).

    height (H, W) texels, boundary and interpolation: those of the renders (checked).
    planned (N, 4) radians or None: every configuration the calls will render; "auto" counts
    each light's uses there (None: in each call). supersample: nodes per texel along each
    axis. max_bytes: the fields kept at most (FIELD_MAX_BYTES).
    """

    def __init__(
        self,
        height: torch.Tensor,
        *,
        planned: torch.Tensor | None = None,
        boundary: str = "periodic",
        interpolation: str = "bilinear",
        supersample: int = FIELD_SUPERSAMPLE,
        max_bytes: int = FIELD_MAX_BYTES,
    ) -> None:
        if int(supersample) != supersample or supersample < 1:
            raise BtfInputError(f"supersample must be a positive integer, got {supersample!r}")
        self.height = height.detach().to(torch.float32).clone()
        self.boundary, self.interpolation = boundary, interpolation
        self.supersample, self.max_bytes = int(supersample), max_bytes
        self.uses = None if planned is None else Counter(light_keys(planned))
        self._kept: dict[tuple[float, float], tuple[int, torch.Tensor]] = {}
        self._bytes = 0

    def check(self, height: torch.Tensor, boundary: str, interpolation: str) -> None:
        """Refuse a render of another map, boundary or interpolation than the fields'."""
        if (boundary, interpolation) != (self.boundary, self.interpolation) or not torch.equal(height, self.height):
            raise BtfInputError("shadow_fields: made for another height map, boundary or interpolation")

    def chosen(self, keys: list[tuple[float, float]]) -> set[tuple[float, float]]:
        """The lights among `keys` that shadow_method="auto" gives a field: those used at least
        FIELD_BREAK_EVEN x supersample^2 times (counted in `planned`, else in `keys`), the
        most used first (then by angle) while their fields fit in max_bytes."""
        uses = Counter(keys) if self.uses is None else self.uses
        paying = [k for k in uses if uses[k] >= FIELD_BREAK_EVEN * self.supersample**2]
        fit = self.max_bytes // (4 * self.supersample**2 * self.height.numel())
        return set(sorted(paying, key=lambda k: (-uses[k], k))[:fit]) & set(keys)

    def get(self, keys, omega_l, margin: int, *, chunk: int, compiled: bool) -> list[tuple[int, torch.Tensor]]:
        """(margin, field) of each light `keys` (directions omega_l (L, 3)), made where missing
        (or kept with less margin than `margin` texels) and kept while they fit."""
        margin = margin if self.boundary == "clamp" else 0
        missing = [i for i, k in enumerate(keys) if k not in self._kept or self._kept[k][0] < margin]
        fresh = {}
        if missing:
            options = {"boundary": self.boundary, "interpolation": self.interpolation, "margin": margin}
            made = shadow_field(
                self.height, omega_l[missing], supersample=self.supersample, chunk=chunk, compiled=compiled, **options
            )
            for i, field in zip(missing, made):
                if keys[i] in self._kept:
                    self._bytes -= self._kept.pop(keys[i])[1].numel() * 4
                fresh[keys[i]] = (margin, field)
                if self._bytes + field.numel() * 4 <= self.max_bytes:
                    self._kept[keys[i]] = fresh[keys[i]]
                    self._bytes += field.numel() * 4
        return [fresh[k] if k in fresh else self._kept[k] for k in keys]


def _field_shadow(fields: ShadowFields, keys, omega_l, hit_u, hit_v, *, scale, margin, bias, chunk, compiled):
    """(shadowed, undecided) (K, P) bool of hits (K, P) (grid texels) by the fields of their
    lights keys (K,) (directions omega_l (K, 3)), bias in texels: shadowed where all four
    corners of the field's cell are, lit where none is, undecided (to march) in between."""
    distinct = list(dict.fromkeys(keys))
    first = [keys.index(k) for k in distinct]
    got = fields.get(distinct, omega_l[first], margin, chunk=chunk, compiled=compiled)
    shadowed = torch.empty(hit_u.shape, dtype=torch.bool, device=hit_u.device)
    undecided = torch.empty(hit_u.shape, dtype=torch.bool, device=hit_u.device)
    s = fields.supersample
    for key, (field_margin, field) in zip(distinct, got):
        rows = torch.tensor([i for i, k in enumerate(keys) if k == key], device=hit_u.device)
        col = (hit_u[rows] / scale - margin + field_margin) * s
        row = (hit_v[rows] / scale - margin + field_margin) * s
        rows_f, cols_f = field.shape
        if fields.boundary == "clamp":  # the last cell along each axis would wrap: never entered
            c0 = col.clamp(0, max(cols_f - 2, 0)).floor()
            r0 = row.clamp(0, max(rows_f - 2, 0)).floor()
        else:
            c0 = torch.remainder(col, cols_f).floor().clamp_max(cols_f - 1)
            r0 = torch.remainder(row, rows_f).floor().clamp_max(rows_f - 1)
        dark = field > bias
        cell = (r0 * cols_f + c0).to(torch.int64)
        shadowed[rows] = neighbourhoods(dark, 2).all(0)[cell]
        ring = round(_FIELD_RING_TEXELS * s)
        near = neighbourhoods(torch.roll(dark, (ring, ring), (0, 1)), 2 + 2 * ring).any(0)
        undecided[rows] = near[cell] & ~shadowed[rows]
    return shadowed, undecided
