"""References of a target configuration: the captured samples nearest it, and the warps that
bring each into the target's place (steps 1, 2 and 4 of :mod:`btftorch.btfsynth_methods`).

Isotropic materials use the paper's distance dist_iso (:func:`btftorch.geometry.dist_iso`:
the minimum over rotations r about the normal, and over mirroring); anisotropic ones the
plain 4D distance, no rotation. Rectified samples (CONVENTIONS: pixel = texel) only need the
rotation by r about the normal (and the mirror in the x-z plane when flagged), done with
kornia on the periodic tiling so that no border enters. Several references are blended by
distance, continuously (:func:`blend_weights`).
"""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import kornia
import torch

from .errors import BtfInputError
from .geometry import TWO_PI, config_distance, dist_iso

log = logging.getLogger(__name__)


class References(NamedTuple):
    """The k samples chosen for each of M targets.

    index (M, k) int64 into the samples, nearest first; distance (M, k) (the distance of
    :func:`btftorch.geometry.dist_iso` or :func:`~btftorch.geometry.config_distance`);
    rotation (M, k) radians: rotate the sample by it about the normal; mirrored (M, k) bool:
    then mirror it (phi -> -phi); weight (M, k): blending weights, summing to 1 per target.
    """

    index: torch.Tensor
    distance: torch.Tensor
    rotation: torch.Tensor
    mirrored: torch.Tensor
    weight: torch.Tensor


def blend_weights(distance: torch.Tensor, k: int) -> torch.Tensor:
    """Weights (M, k) of the k nearest of sorted distances (M, n), n >= k, summing to 1.

    w_i = (1 - d_i / d_next)^2 with d_next the distance of the first sample left out (or twice
    the farthest kept, when none is left out), then normalised: a reference's weight falls
    to 0 as it is about to leave the set, so the blend changes continuously as the target
    moves. An exact match (d_1 = 0) gets all the weight.

    >>> blend_weights(torch.tensor([[0.0, 1.0, 2.0]]), 2)
    tensor([[1., 0.]])
    >>> blend_weights(torch.tensor([[1.0, 1.0, 2.0]]), 2)
    tensor([[0.5000, 0.5000]])
    """
    kept = distance[:, :k]
    nxt = distance[:, k] if distance.shape[1] > k else 2 * kept[:, -1]
    raw = (1 - kept / nxt[:, None].clamp_min(1e-12)).clamp_min(0).square()
    exact = kept[:, :1] <= 1e-9
    raw = torch.where(exact, (kept <= 1e-9).to(raw.dtype), raw)
    total = raw.sum(1, keepdim=True)
    # All kept tie with the next one: no distance tells them apart, share equally.
    return torch.where(total > 0, raw / total.clamp_min(1e-30), torch.full_like(raw, 1.0 / k))


def check_targets(targets: torch.Tensor) -> None:
    """Refuse anything but a non-empty (M, 4) list of target configurations."""
    if targets.ndim != 2 or targets.shape[1] != 4 or len(targets) == 0:
        raise BtfInputError(f"btfsynth.configs: need a non-empty (M, 4) list of directions, got {tuple(targets.shape)}")


def reference_set(
    targets: torch.Tensor,
    samples: torch.Tensor,
    *,
    k: int = 3,
    isotropic: bool = True,
    weight_light: float = 1.0,
    weight_view: float = 1.0,
) -> References:
    """The k nearest samples (N, 4 radians) of each target (M, 4 radians) and how to warp them.

    >>> s = torch.tensor([[0.3, 0.0, 0.0, 0.0], [0.9, 0.0, 0.0, 0.0]], dtype=torch.float64)
    >>> ref = reference_set(torch.tensor([[0.3, 1.0, 0.0, 0.0]], dtype=torch.float64), s, k=1)
    >>> ref.index.tolist(), round(ref.rotation.item(), 6)
    ([[0]], 1.0)
    """
    check_targets(targets)
    n = samples.shape[0]
    if not 1 <= k <= n:
        raise BtfInputError(f"btfsynth.k must be between 1 and the {n} samples, got {k}")
    t, s = targets.double(), samples.double()
    if isotropic:
        distance, rotation, mirrored = dist_iso(t, s, weight_light=weight_light, weight_view=weight_view)
    else:
        distance = config_distance(t, s, weight_light=weight_light, weight_view=weight_view)
        rotation, mirrored = torch.zeros_like(distance), torch.zeros_like(distance, dtype=torch.bool)
    order = distance.argsort(dim=1, stable=True)
    sorted_d = distance.gather(1, order)
    index = order[:, :k]
    return References(
        index=index,
        distance=sorted_d[:, :k],
        rotation=rotation.gather(1, index),
        mirrored=mirrored.gather(1, index),
        weight=blend_weights(sorted_d[:, : k + 1], k),
    )


def warp_reference(
    images: torch.Tensor, rotation: torch.Tensor, mirrored: torch.Tensor, *, periodic: bool = True
) -> torch.Tensor:
    """Rectified images (B, C, H, W) rotated by rotation (B,) radians about the normal, then
    mirrored (phi -> -phi: rows flipped, y being up) where mirrored (B,) is set.

    The image content turns counter-clockwise as displayed (x right, y up), as the
    configuration's azimuths grow. Periodic images are rotated as their 3 x 3 tiling, so the
    corners come from the neighbouring tiles; others reflect at the border.
    """
    b, c, h, w = images.shape
    degrees = torch.rad2deg(rotation.to(images.dtype)).reshape(b)
    if periodic:
        tiled = images.repeat(1, 1, 3, 3)
        turned = kornia.geometry.transform.rotate(tiled, degrees, padding_mode="zeros")[..., h : 2 * h, w : 2 * w]
    else:
        turned = kornia.geometry.transform.rotate(images, degrees, padding_mode="reflection")
    # Exact quarter turns (and none) are permutations: keep them exact, free of resampling.
    quarter = torch.round(degrees / 90)
    exact = (degrees - 90 * quarter).abs() < 1e-6
    if h == w:
        for i in torch.nonzero(exact).flatten().tolist():
            turned[i] = torch.rot90(images[i], int(quarter[i]) % 4, dims=(-2, -1))
    return torch.where(mirrored.reshape(b, 1, 1, 1), turned.flip(-2), turned)


def check_coverage(refs: References, *, max_distance: float) -> str | None:
    """A warning when some target's nearest sample is farther than max_distance (the sampling
    is too sparse for the request); the method still produces output."""
    worst = refs.distance[:, 0].max().item()
    if worst <= max_distance:
        return None
    far = int((refs.distance[:, 0] > max_distance).sum())
    msg = (
        f"{far} of {len(refs.distance)} requested configurations have no sample within "
        f"{max_distance:g} (farthest nearest sample at distance {worst:.3f}): the samples are too "
        "sparse for them"
    )
    log.warning("%s", msg)
    return msg


def canonical_configs(targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The isotropic economy: targets (M, 4) radians reduced to the subspace an isotropic BTF
    depends on, (theta_l, theta_v, |phi_l - phi_v|).

    Returns (canonical (U, 4), inverse (M,) into it, rotation (M,) radians, mirrored (M,)
    bool): canonical[inverse[m]] rotated by rotation[m] about the normal, then mirrored where
    flagged (as :func:`warp_reference` does to an image), is targets[m]. Canonical rows put
    the view at phi_v = 0 (the light at phi_l = 0 when the view is normal) and the azimuth
    difference in [0, pi]; angles are rounded to 1e-6 rad to find equal rows.

    >>> t = torch.deg2rad(torch.tensor([[30.0, 90, 45, 0], [30, 180, 45, 90], [30, 270, 45, 0]]))
    >>> can, inv, rot, mir = canonical_configs(t.double())
    >>> len(can), inv.tolist(), mir.tolist()
    (1, [0, 0, 0], [False, False, True])
    """
    t = targets.double()
    tl, pl, tv, pv = t.unbind(1)
    normal_view = tv < 1e-9
    base = torch.where(normal_view, pl, pv)  # the azimuth that goes to 0
    delta = torch.where(normal_view | (tl < 1e-9), torch.zeros_like(pl), torch.remainder(pl - pv, TWO_PI))
    mirrored = delta > math.pi + 1e-9
    delta = torch.where(mirrored, TWO_PI - delta, delta)
    zero = torch.zeros_like(tl)
    canonical = torch.stack((tl, delta, tv, zero), 1)
    key = torch.round(canonical / 1e-6).long()
    unique, inverse = torch.unique(key, dim=0, return_inverse=True)
    first = torch.full((len(unique),), len(t), dtype=torch.long, device=t.device).scatter_reduce(
        0, inverse, torch.arange(len(t), device=t.device), reduce="amin"
    )
    # Mirroring phi -> -phi comes after the rotation: rotate the canonical by -base, then mirror.
    rotation = torch.remainder(torch.where(mirrored, -base, base), TWO_PI)
    return canonical[first], inverse, rotation, mirrored
