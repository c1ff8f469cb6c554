"""Directions and configurations: conversions, direction sets and configuration distances.

All angles are radians here (degrees only on disk and in configs). A configuration is a row
(theta_l, phi_l, theta_v, phi_v); batches are (N, 4) tensors.
"""

from __future__ import annotations

import math

import torch

from .conventions import direction, ubo81_degrees
from .errors import BtfInputError

TWO_PI = 2 * math.pi


def ubo81(dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The 81 UBO2003 directions as (81, 2) [theta, phi] in radians."""
    return torch.deg2rad(ubo81_degrees()).to(dtype)


def config_directions(configs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit light and view directions (N, 3) each, of configurations (N, 4) in radians."""
    return direction(configs[:, 0], configs[:, 1]), direction(configs[:, 2], configs[:, 3])


def all_pairs(lights: torch.Tensor, views: torch.Tensor) -> torch.Tensor:
    """Every (light, view) pair of direction sets (L, 2) and (V, 2): configurations (V * L, 4).

    View-major: row v * L + l holds light l under view v, as a Bonn BTF is stored.
    """
    per_view = views.repeat_interleave(lights.shape[0], dim=0)
    per_light = lights.repeat(views.shape[0], 1)
    return torch.cat((per_light, per_view), dim=1)


def group_by_view(configs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(view index (N,), order (N,)) of configs (N, 4): each configuration's view among the
    distinct (theta_v, phi_v), and the positions grouped by view, in their order within a view
    (chunks of whole views share the view's rays).

    >>> group_by_view(torch.tensor([[0.1, 0.0, 0.5, 1.0], [0.2, 0.0, 0.0, 0.0], [0.3, 0.0, 0.5, 1.0]]))
    (tensor([1, 0, 1]), tensor([1, 0, 2]))
    """
    view_of = torch.unique(configs[:, 2:], dim=0, return_inverse=True)[1]
    return view_of, torch.sort(view_of, stable=True).indices


def rotate_configs(configs: torch.Tensor, r: torch.Tensor | float) -> torch.Tensor:
    """Configurations rotated by r (radians, broadcast over rows) about the normal."""
    out = configs.clone()
    r = torch.as_tensor(r, dtype=configs.dtype, device=configs.device)
    out[..., 1] = torch.remainder(configs[..., 1] + r, TWO_PI)
    out[..., 3] = torch.remainder(configs[..., 3] + r, TWO_PI)
    return out


def mirror_configs(configs: torch.Tensor) -> torch.Tensor:
    """Configurations mirrored in the x-z plane (phi -> -phi for light and view)."""
    out = configs.clone()
    out[..., 1] = torch.remainder(-configs[..., 1], TWO_PI)
    out[..., 3] = torch.remainder(-configs[..., 3], TWO_PI)
    return out


def config_distance(
    c1: torch.Tensor, c2: torch.Tensor, *, weight_light: float = 1.0, weight_view: float = 1.0
) -> torch.Tensor:
    """Plain 4D distance between every row of c1 (N, 4) and c2 (M, 4): (N, M).

    d^2 = w_l |omega_l1 - omega_l2|^2 + w_v |omega_v1 - omega_v2|^2 (chordal distances of the
    unit directions): the distance for anisotropic materials, where azimuth is absolute.
    """
    l1, v1 = config_directions(c1)
    l2, v2 = config_directions(c2)
    d2 = weight_light * torch.cdist(l1, l2).square() + weight_view * torch.cdist(v1, v2).square()
    return d2.clamp_min(0).sqrt()


def dist_iso(
    c1: torch.Tensor, c2: torch.Tensor, *, weight_light: float = 1.0, weight_view: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The paper's isotropic distance, eq. (1): min over r of dist(C1, C2(r)), dist(mirror C1, C2(r)).

    C2(r) is C2 rotated by r about the normal; the inner distance is :func:`config_distance`.
    Returns (distance (N, M), r (N, M) in [0, 2 pi), mirrored (N, M) bool): rotating sample
    C2 by r, and then mirroring it when the flag is set, gives the configuration nearest C1.

    The minimum over r is closed-form: with s = sin(theta), c = cos(theta) per direction,
    d^2(r) = sum_k w_k (2 - 2 c1k c2k) - 2 Re(exp(-i r) Z), Z = sum_k w_k s1k s2k exp(i (phi1k - phi2k)),
    smallest at r = arg Z.

    >>> c = torch.tensor([[0.5, 0.3, 0.2, 1.0]], dtype=torch.float64)
    >>> d, r, m = dist_iso(c, rotate_configs(c, 1.0))
    >>> round(d.item(), 9), round((TWO_PI - r.item()), 6)
    (0.0, 1.0)
    """
    best_d, best_r = _min_over_rotation(c1, c2, weight_light, weight_view)
    mir_d, mir_r = _min_over_rotation(mirror_configs(c1), c2, weight_light, weight_view)
    mirrored = mir_d < best_d - 1e-12
    distance = torch.where(mirrored, mir_d, best_d)
    rotation = torch.where(mirrored, mir_r, best_r)
    return distance, rotation, mirrored


def _min_over_rotation(c1, c2, weight_light, weight_view):
    t1l, p1l, t1v, p1v = c1[:, None, :].unbind(-1)
    t2l, p2l, t2v, p2v = c2[None, :, :].unbind(-1)
    const = weight_light * (2 - 2 * torch.cos(t1l) * torch.cos(t2l)) + weight_view * (
        2 - 2 * torch.cos(t1v) * torch.cos(t2v)
    )
    a = weight_light * torch.sin(t1l) * torch.sin(t2l)
    b = weight_view * torch.sin(t1v) * torch.sin(t2v)
    zx = a * torch.cos(p1l - p2l) + b * torch.cos(p1v - p2v)
    zy = a * torch.sin(p1l - p2l) + b * torch.sin(p1v - p2v)
    d2 = (const - 2 * torch.hypot(zx, zy)).clamp_min(0)
    return d2.sqrt(), torch.remainder(torch.atan2(zy, zx), TWO_PI)


def spread_subset(directions: torch.Tensor, count: int, *, seed: int = 0) -> torch.Tensor:
    """Indices (count,) of `count` of the unit directions (N, 3), spread over the sphere by
    farthest-point selection: a seeded random first, then each next the direction farthest
    (largest angle) from all chosen so far, ties to the lower index. In the order chosen.

    >>> ring = torch.stack([torch.tensor([math.cos(a), math.sin(a), 1.0]) / math.sqrt(2)
    ...                     for a in torch.arange(8) * math.pi / 4])
    >>> spread_subset(ring, 4, seed=0).tolist()  # every other one, 90 degrees of azimuth apart
    [4, 0, 2, 6]
    """
    n = directions.shape[0]
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= n:
        raise BtfInputError(f"the number of directions to pick must be an integer in [1, {n}], got {count!r}")
    unit = directions.double() / directions.double().norm(dim=1, keepdim=True)
    first = int(torch.randint(n, (1,), generator=torch.Generator().manual_seed(seed), device="cpu"))
    chosen = [first]
    nearest = (unit @ unit[first]).clamp(-1, 1)  # cosine to the nearest chosen direction
    for _ in range(count - 1):
        nearest[chosen] = 2.0  # never again
        pick = int(torch.argmin(nearest))
        chosen.append(pick)
        nearest = torch.maximum(nearest, (unit @ unit[pick]).clamp(-1, 1))
    return torch.tensor(chosen, device=directions.device)


def light_vectors(lights: torch.Tensor, size: tuple[int, int], distance: float, *, stride: int = 1) -> torch.Tensor:
    """Per-texel light vectors (K, 3, H, W) of lights (K, 3) unit, each at `distance` texels from
    the image centre along its direction: the unit direction from the texel (on z = 0; x right,
    y up, rows go down) toward the light, times the inverse-square falloff relative to the
    centre. distance inf: the distant lights themselves at every texel (an RTI dome's lights are
    not: its radius is a few image widths, so the light's direction and irradiance drift across
    the field). stride: only every stride-th row and column of the image, as
    ``light_vectors(...)[..., ::stride, ::stride]`` without making the rest.

    >>> up = torch.tensor([[0.0, 0.0, 1.0]])
    >>> torch.equal(light_vectors(up, (3, 3), math.inf)[0, :, 0, 0], up[0])
    True
    >>> near = light_vectors(up, (3, 3), 1.0)[0]  # a light one texel above the centre
    >>> near[:, 1, 1].tolist(), [round(v, 4) for v in near[:, 1, 2].tolist()]  # centre; one texel right
    ([0.0, 0.0, 1.0], [-0.3536, 0.0, 0.3536])
    """
    k = lights.shape[0]
    h, w = size
    x = torch.arange(0, w, stride, dtype=lights.dtype, device=lights.device) - (w - 1) / 2
    y = (h - 1) / 2 - torch.arange(0, h, stride, dtype=lights.dtype, device=lights.device)
    if math.isinf(distance):
        return lights[:, :, None, None].expand(k, 3, len(y), len(x))
    h, w = len(y), len(x)
    texel = torch.stack((x[None].expand(h, w), y[:, None].expand(h, w), torch.zeros_like(x[None].expand(h, w))))
    to_light = distance * lights[:, :, None, None] - texel[None]
    reach = to_light.norm(dim=1, keepdim=True)
    return to_light / reach * (distance / reach).square()
