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

Ray casting (:func:`render_geometric`) marches through that shell (:mod:`btftorch.maxlod`),
skipping what the LOD bounds clear, and refines crossings by bisection (the driver, fixed
step, bisection and shadow bias of :mod:`btftorch.march`, the samplers and slope normals of
:mod:`btftorch.heightfield` and the shading of :func:`btftorch.brdf.radiance`, shared with
the heightfield renderer); :func:`trace_base` gives the per-pixel BTF lookup (texel and local
light and view directions) on the bare base surface.

Angles are radians, directions unit vectors. The quadric functions keep their inputs' dtype;
camera rays are float64, pictures and LOD maps float32.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .brdf import Brdf, radiance
from .camera import Camera, camera_rays, check_size, light_direction
from .conventions import angles
from .errors import BtfInputError
from .heightfield import height_slopes, slope_normal
from .lod import INTERPOLATIONS, LodHeight, build_lod, check_interpolation, interpolate, lod_bound, sample
from .march import shadow_bias
from .maxlod import march_shell, relief_of
from .quadrics import (
    KINDS,
    PARAMETRIC,
    Quadric,
    SurfaceFrame,
    cylinder,
    intersect,
    normal,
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
    "normal",
    "parameterize",
    "plane",
    "render_geometric",
    "sample",
    "sphere",
    "trace_base",
]

METHODS = ("lod", "fixed")
#: A sphere's cos(latitude), its u stretch, is taken as at least this (at the poles u is
#: degenerate and the stretch would divide by zero).
_MIN_COS_LATITUDE = 1e-6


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


def trace_base(
    quadric: Quadric, camera: Camera, light_dir, *, size: tuple[int, int], device: torch.device | str = "cpu"
) -> BaseTrace:
    """Per-pixel BTF lookup parameters on a parametric base surface under a distant light,
    traced on `device`.

    light_dir: 3 numbers, world frame, toward the light. A BTF looked up at configuration
    configs[r, c] and texel (u * scale, -v * scale) shades pixel (r, c) (times the light's
    strength), the table frame matching CONVENTIONS.md (see the module docstring).

    >>> cam = Camera(position=(0.0, 0.0, 4.0), orthographic=True, width=2.0)
    >>> tr = trace_base(plane(), cam, (1.0, 0.0, 1.0), size=(2, 2))
    >>> import math
    >>> [round(math.degrees(a)) for a in tr.configs[0, 0].tolist()], tr.uv[:, 0, 0].tolist()
    ([45, 0, 0, 0], [-0.5, 0.5])
    """
    if quadric.kind not in PARAMETRIC:
        raise BtfInputError(f"trace_base supports the {', '.join(PARAMETRIC)} quadrics, got {quadric.kind!r}")
    rows, cols = check_size(size)
    light = light_direction(light_dir, device)
    origins, directions = camera_rays(camera, size=(rows, cols), device=device)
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


def _albedo_of(albedo, device: torch.device):
    """(constant (C,), None) or (None, texture (H, W, C)) on `device` from a number (C = 1),
    (C,) or a (C, Ht, Wt) texture."""
    a = torch.as_tensor(albedo, dtype=torch.float32, device=device)
    if not torch.isfinite(a).all():
        raise BtfInputError("albedo must be finite")
    if a.ndim <= 1 and a.numel() >= 1:
        return a.reshape(-1), None
    if a.ndim == 3 and min(a.shape) >= 1:
        return None, a.permute(1, 2, 0).contiguous()
    raise BtfInputError(f"albedo must be a number, (C,) or a (C, Ht, Wt) texture, got shape {tuple(a.shape)}")


def _hit_surface(
    quadric: Quadric, lod: LodHeight, slopes: torch.Tensor, point: torch.Tensor, albedo_const, albedo_tex, interpolation
):
    """Displaced unit normals (R, 3), albedo (R, C) and uv (R, 2) at hit points (R, 3) float64."""
    frame = parameterize(quadric, point)
    s = lod.scale
    col, row = (frame.u * s).float(), (-frame.v * s).float()
    field = interpolate(slopes, col, row, interpolation)
    disp = lod.amplitude * field[:, 0]
    h_u = lod.amplitude * s * field[:, 1]
    h_v = lod.amplitude * s * field[:, 2]
    n, tangent, bitangent = (x.float() for x in (frame.normal, frame.tangent, frame.bitangent))
    # Normal of p + h n: n - h_u / |P_u| t - h_v / |P_v| b, where the base's stretch |p_u|
    # (sphere: cos(lat)) grows with the displacement by the curvature across the direction;
    # the texture-space heightfield is flat and unstretched, so this stays here.
    stretch_u, stretch_v = torch.ones_like(disp), torch.ones_like(disp)
    if quadric.kind != "plane":
        stretch_u = 1 + disp / quadric.radius
    if quadric.kind == "sphere":
        stretch_v = stretch_u
        stretch_u = stretch_u * torch.hypot(n[:, 0], n[:, 2]).clamp_min(_MIN_COS_LATITUDE)
    shaded_normal = slope_normal(h_u / stretch_u, h_v / stretch_v, (tangent, bitangent, n))
    if albedo_tex is None:
        rho = albedo_const.expand(point.shape[0], -1)
    else:
        th, tw = albedo_tex.shape[:2]
        rows_h, cols_w = lod.table.shape
        rho = interpolate(albedo_tex, col * (tw / cols_w), row * (th / rows_h), "bilinear")
    return shaded_normal, rho, torch.stack((frame.u, frame.v), 1).float()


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
    dev = lod.table.device
    light = light_direction(light_dir, dev)
    albedo_const, albedo_tex = _albedo_of(albedo, dev)
    channels = albedo_const.numel() if albedo_tex is None else albedo_tex.shape[2]

    g = relief_of(quadric, lod, step=step, interpolation=interpolation)
    dh_dx, dh_dy = height_slopes(lod.table)
    slopes = torch.stack((lod.table, dh_dx, dh_dy), -1)
    # A hit is bisected to within step / 2^refine along its view ray.
    bias = shadow_bias(step / 2**refine) / lod.scale  # world units

    origins, directions = camera_rays(camera, size=(rows, cols), device=dev)
    pixels = rows * cols
    images = torch.zeros(pixels, channels, device=dev)
    mask = torch.zeros(pixels, dtype=torch.bool, device=dev)
    points, normals = torch.zeros(pixels, 3, device=dev), torch.zeros(pixels, 3, device=dev)
    uvs = torch.zeros(pixels, 2, device=dev)
    shadow = torch.zeros(pixels, dtype=torch.bool, device=dev)
    view_work = shadow_work = 0
    for first in range(0, pixels, chunk):
        sl = slice(first, min(first + chunk, pixels))
        t, rebased, work = march_shell(
            g, quadric, origins[sl], directions[sl], method=method, refine=refine, shadow=False
        )
        view_work += work
        hit = torch.isfinite(t)
        ids = hit.nonzero().squeeze(1) + first
        if not ids.numel():
            continue
        p = rebased[hit] + t[hit, None] * directions[ids]
        n_shaded, rho, uv = _hit_surface(quadric, lod, slopes, p, albedo_const, albedo_tex, interpolation)
        blocked = None
        if shadows:
            lit = (n_shaded.double() @ light) > 0
            if lit.any():
                start = p[lit] + bias * normal(quadric, p[lit])
                t_sh, _, work = march_shell(
                    g, quadric, start, light.expand_as(start), method=method, refine=0, shadow=True
                )
                shadow_work += work
                blocked = torch.zeros_like(lit)
                blocked[lit] = torch.isfinite(t_sh)
                shadow[ids] = blocked
        images[ids] = radiance(n_shaded, rho, light.float(), -directions[ids].float(), brdf, blocked)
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
