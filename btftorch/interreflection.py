"""Diffuse interreflection on a height map: the light a texel receives from the surface
itself, which a direct render (shadows, one lobe) leaves out and a real or path-traced
capture holds (crevices and the feet of walls are filled by the light of their neighbours).

One bounce of Lambertian light, in texel space:

1. :func:`bounce_hits`, once a height map: from every texel, BOUNCE_RAYS stratified
   cosine-weighted directions about its normal, marched on the max-mipmap core; where each
   meets the surface again (or nothing: it sees the sky, which holds no light here);
2. :func:`indirect_maps`, once a light: the direct Lambertian radiance of every texel
   (cast shadows included) gathered at those hits, times the texel's albedo:
   L_ind(P) = albedo(P) x mean over the rays of L_direct(hit) (a cosine-weighted estimate of
   the irradiance, in the renderer's units: a white texel facing the light is 1.0);
3. :meth:`Bounce.images`: those maps read at the points the views see (the renderer's hits),
   as rectified images to add to a render; each light's map made once a job.

Measured against Mitsuba 3 path tracing (BENCHMARKS.md, issue 18), with the true height and
albedo of the stones entry at 128 x 128: the direct render 29.99 dB, with this bounce 33.43 dB
(a second bounce added 0.02 dB in a fixed-step trial). The surface is taken as periodic (the
rays wrap around the tile).
"""

from __future__ import annotations

import math

import torch

from .brdf import Brdf
from .heightfield import bilinear, height_slopes, slope_normal
from .maxmip import Rays, build_max_mipmap
from .render import light_keys, march_maxmip, render

#: Rays a texel; stratified (a square number). 64 at 128 x 128: 1.7 s for every texel's rays.
BOUNCE_RAYS = 64
#: Rays start this far (texels) above the surface, off its own patch.
BIAS = 1e-3
#: A ray with less horizontal travel than this per unit length is vertical: it escapes.
_VERTICAL = 1e-4
#: Texels gathered together (memory: rays x channels x lights of them at once).
CHUNK = 1 << 14


def cosine_directions(normals: torch.Tensor, rays: int, *, seed: int = 0) -> torch.Tensor:
    """Unit directions (P, rays, 3), stratified and cosine-weighted about each of the unit
    normals (P, 3); `rays` is rounded down to a square. The same strata for every texel,
    each jittered once (seed).

    >>> d = cosine_directions(torch.tensor([[0.0, 0.0, 1.0]]), 16)
    >>> d.shape, bool((d[..., 2] > 0).all()), round(float(d.norm(dim=-1).max()), 5)
    (torch.Size([1, 16, 3]), True, 1.0)
    """
    k = max(1, int(math.isqrt(rays)))
    # Drawn on the CPU, whatever the device: the same directions everywhere.
    g = torch.Generator().manual_seed(seed)
    strata = torch.arange(k, device="cpu")
    u1 = (strata.repeat_interleave(k) + torch.rand(k * k, generator=g, device="cpu")) / k
    u2 = (strata.repeat(k) + torch.rand(k * k, generator=g, device="cpu")) / k
    r, phi = u1.sqrt(), 2 * math.pi * u2
    local = torch.stack((r * phi.cos(), r * phi.sin(), (1 - u1).clamp_min(0).sqrt()), -1).to(normals)
    # A tangent frame per normal; y is never parallel to a normal of a height map (n_z > 0).
    y = torch.tensor([0.0, 1.0, 0.0], device=normals.device, dtype=normals.dtype).expand_as(normals)
    t = torch.nn.functional.normalize(torch.linalg.cross(y, normals), dim=-1)
    b = torch.linalg.cross(normals, t)
    return local[None, :, :1] * t[:, None] + local[None, :, 1:2] * b[:, None] + local[None, :, 2:] * normals[:, None]


def bounce_hits(height: torch.Tensor, *, rays: int = BOUNCE_RAYS, seed: int = 0) -> torch.Tensor:
    """Where the bounce rays of every texel of a periodic height map (H, W) meet the surface:
    (H * W, rays', 2) (column, row), NaN where a ray escapes (rays' = rays rounded down to a
    square).

    >>> bool(bounce_hits(torch.zeros(8, 8), rays=4).isnan().all())  # a plane sees only sky
    True
    """
    h, w = height.shape
    z = height.to(torch.float32)
    normals = slope_normal(*height_slopes(z)).reshape(-1, 3)
    d = cosine_directions(normals, rays, seed=seed)
    p, m = d.shape[:2]
    rows, cols = torch.meshgrid(
        torch.arange(h, dtype=torch.float32, device=z.device),
        torch.arange(w, dtype=torch.float32, device=z.device),
        indexing="ij",
    )
    sin = torch.hypot(d[..., 0], d[..., 1])
    marched = sin > _VERTICAL
    oz = (z.reshape(-1, 1) + BIAS).expand(p, m)
    slope = d[..., 2] / sin.clamp_min(_VERTICAL)  # rise per texel of horizontal travel
    top, bottom = float(z.max()), float(z.min())
    # Rising rays end above the highest texel, falling ones below the lowest: they meet it.
    reach = torch.where(slope > 0, (top - oz) / slope.clamp_min(1e-12), (oz - bottom) / (-slope).clamp_min(1e-12))
    # A ray that rises or falls very slowly would wrap the tile many times: four tiles bound the
    # march (such grazing rays carry little of the cosine weight).
    reach = reach.clamp(0, 4 * max(h, w))
    sel = marched.reshape(-1).nonzero().squeeze(1)
    ex = lambda x: x.reshape(-1)[sel]  # noqa: E731 - per ray
    rays_ = Rays(
        ex(cols.reshape(-1, 1).expand(p, m)),
        ex(rows.reshape(-1, 1).expand(p, m)),
        ex(oz),
        ex(d[..., 0] / sin.clamp_min(_VERTICAL)),
        ex(-d[..., 1] / sin.clamp_min(_VERTICAL)),
        ex(slope),
        ex(reach),
    )
    t, _ = march_maxmip(build_max_mipmap(z), rays_)
    out = torch.full((p * m, 2), math.nan, device=z.device)
    met = torch.isfinite(t)
    out[sel[met], 0] = rays_.ou[met] + t[met] * rays_.du[met]
    out[sel[met], 1] = rays_.ov[met] + t[met] * rays_.dv[met]
    return out.reshape(p, m, 2)


def indirect_maps(
    height: torch.Tensor,
    albedo: torch.Tensor,
    lights: torch.Tensor,
    hits: torch.Tensor,
    *,
    normals: torch.Tensor | None = None,
) -> torch.Tensor:
    """One bounce of diffuse light per texel (L, C, H, W) under L lights (L, 2) radians
    (theta_l, phi_l), from :func:`bounce_hits` of the height (H, W); albedo (C, H, W);
    normals (3, H, W) or None: what shades the direct light (as :func:`render`)."""
    h, w = height.shape
    c = albedo.shape[0]
    if not len(lights):
        return albedo.new_zeros(0, c, h, w)
    top_view = torch.cat((lights, torch.zeros_like(lights)), 1).to(torch.float32)
    # Seen from above, each pixel of a rectified image is its texel: the texels' direct,
    # view-independent (Lambertian) radiance, cast shadows included.
    direct = render(height, albedo, top_view, brdf=Brdf(), normals=normals).images
    field = direct.permute(2, 3, 0, 1).reshape(h, w, -1)
    met = ~hits[..., 0].isnan()
    col = torch.where(met, hits[..., 0], torch.zeros_like(hits[..., 0]))
    row = torch.where(met, hits[..., 1], torch.zeros_like(hits[..., 1]))
    gathered = torch.empty(h * w, field.shape[-1], device=field.device)
    for start in range(0, h * w, CHUNK):
        part = slice(start, min(start + CHUNK, h * w))
        m = col[part].shape[1]
        got = bilinear(field, col[part].reshape(-1), row[part].reshape(-1)).reshape(-1, m, field.shape[-1])
        gathered[part] = (got * met[part, :, None]).mean(1)
    irradiance = gathered.reshape(h, w, len(lights), c).permute(2, 3, 0, 1)
    return irradiance * albedo[None]


class Bounce:
    """One bounce of diffuse light on a height map (H, W) of albedo (C, H, W), normals (3, H, W)
    or None shading the direct light: the bounce rays marched once, each light's map made once
    and kept (a job's lights recur: ubo81's 6561 configurations have 81).

    >>> bounce = Bounce(torch.zeros(8, 8), torch.ones(1, 8, 8), rays=4)
    >>> made = render(torch.zeros(8, 8), torch.ones(1, 8, 8), torch.tensor([[0.5, 0.0, 0.3, 1.0]]))
    >>> float(bounce.images(torch.tensor([[0.5, 0.0, 0.3, 1.0]]), made.hit).abs().max())
    0.0
    """

    def __init__(self, height: torch.Tensor, albedo: torch.Tensor, *, normals=None, rays: int = BOUNCE_RAYS):
        self.height, self.albedo, self.normals = height, albedo, normals
        self.hits = bounce_hits(height, rays=rays)
        self._maps: dict[tuple[float, float], torch.Tensor] = {}

    def images(self, configs: torch.Tensor, view_hits: torch.Tensor) -> torch.Tensor:
        """The interreflected light (N, C, H, W) of rectified images at configs (N, 4) radians
        whose view rays hit the surface at view_hits (N, 3, H, W) (a render's ``hit``)."""
        keys = light_keys(configs)
        new = list(dict.fromkeys(k for k in keys if k not in self._maps))
        if new:
            lights = torch.tensor(new, dtype=torch.float32, device=self.height.device)
            for key, made in zip(new, indirect_maps(self.height, self.albedo, lights, self.hits, normals=self.normals)):
                self._maps[key] = made
        n, _, h, w = view_hits.shape
        out = torch.empty(n, self.albedo.shape[0], h, w, device=self.albedo.device)
        for i, key in enumerate(keys):
            got = bilinear(self._maps[key].permute(1, 2, 0), view_hits[i, 0].reshape(-1), view_hits[i, 1].reshape(-1))
            out[i] = got.T.reshape(-1, h, w)
        return out
