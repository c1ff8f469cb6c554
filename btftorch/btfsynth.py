"""BTF synthesis: images of the material for wanted (light, view) configurations.

For each target configuration C1 (the paper's step 4, after Liu, Yu & Shum 2001):

1. **References**: the k captured samples nearest C1. Isotropic materials use the paper's
   distance dist_iso (:func:`btftorch.geometry.dist_iso`: the minimum over rotations r about
   the normal, and over mirroring); anisotropic ones the plain 4D distance, no rotation.
2. **Warp**: rectified samples (CONVENTIONS: pixel = texel) only need I1 -> I2, the rotation
   by r about the normal (and the mirror in the x-z plane when flagged), done with kornia on
   the periodic tiling so that no border enters. Outputs are rectified too, so the last
   re-projection for a camera view is the identity.
3. **Template and copying**: the gray template of the height map for C1 (the renderer, with
   shadows, the fitted lobe and the gray of the recovered albedo when known), and blocks of the warped colour reference copied where its
   gray version matches the template best (:func:`btftorch.blockcopy.block_copy`).
4. **Blending**: the k results weighted by distance, continuously (:func:`blend_weights`).

Baselines of the same group: ``nearest`` (the warped nearest sample), ``blend`` (the
weighted warped references, no template) and ``render`` (the recovered height and albedo
rendered with the fitted BRDF).
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import kornia
import torch
from tqdm import tqdm

from .blockcopy import block_copy, to_gray
from .errors import BtfInputError
from .geometry import config_distance, dist_iso
from .render import Brdf, render

log = logging.getLogger(__name__)

METHODS = ("blockcopy", "nearest", "blend", "render")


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


def reference_set(targets: torch.Tensor, samples: torch.Tensor, *, k: int = 3, isotropic: bool = True,
                  weight_light: float = 1.0, weight_view: float = 1.0) -> References:
    """The k nearest samples (N, 4 radians) of each target (M, 4 radians) and how to warp them.

    >>> s = torch.tensor([[0.3, 0.0, 0.0, 0.0], [0.9, 0.0, 0.0, 0.0]], dtype=torch.float64)
    >>> ref = reference_set(torch.tensor([[0.3, 1.0, 0.0, 0.0]], dtype=torch.float64), s, k=1)
    >>> ref.index.tolist(), round(ref.rotation.item(), 6)
    ([[0]], 1.0)
    """
    if targets.ndim != 2 or targets.shape[1] != 4 or len(targets) == 0:
        raise BtfInputError(f"btfsynth.configs: need a non-empty (M, 4) list of directions, got {tuple(targets.shape)}")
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
    return References(index=index, distance=sorted_d[:, :k], rotation=rotation.gather(1, index),
                      mirrored=mirrored.gather(1, index), weight=blend_weights(sorted_d[:, : k + 1], k))


def warp_reference(images: torch.Tensor, rotation: torch.Tensor, mirrored: torch.Tensor, *,
                   periodic: bool = True) -> torch.Tensor:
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
        turned = kornia.geometry.transform.rotate(tiled, degrees, padding_mode="zeros")[..., h:2 * h, w:2 * w]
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
    msg = (f"{far} of {len(refs.distance)} requested configurations have no sample within "
           f"{max_distance:g} (farthest nearest sample at distance {worst:.3f}): the samples are too "
           "sparse for them")
    log.warning("%s", msg)
    return msg


def synthesize(targets: torch.Tensor, images: torch.Tensor, configs: torch.Tensor, *,
               height: torch.Tensor | None = None, albedo: torch.Tensor | None = None, brdf: Brdf = Brdf(),
               method: str = "blockcopy", k: int = 3, isotropic: bool = True, periodic: bool = True,
               block_sizes: tuple[int, ...] = (16, 8, 4), search_radius: int | None = 16,
               align: str = "meanstd", max_distance: float = 0.5, batch: int = 8,
               progress: bool = False) -> tuple[torch.Tensor, References, list[str]]:
    """BTF images (M, C, H, W) at targets (M, 4) radians from rectified samples.

    images (N, C, H, W) with configs (N, 4) radians; height (H, W) texels (for the template,
    and for method "render" with albedo (C, H, W)); brdf: the material's fitted lobe, used by
    the template and the render. Methods: "blockcopy" (the paper), "nearest", "blend",
    "render" (see the module docstring). periodic: the surface tiles (warps, the template's
    and render's boundary, and block matching wrap); otherwise borders reflect or clamp.
    Returns the images, the references chosen and the warnings (e.g. targets far from every
    sample).
    """
    if method not in METHODS:
        raise BtfInputError(f"btfsynth.method must be one of {', '.join(METHODS)}, got '{method}'")
    n, c, h, w = images.shape
    needs_height = method in ("blockcopy", "render")
    if needs_height and height is None:
        raise BtfInputError(f"btfsynth.method={method} needs a height map (run the hfs stage first)")
    if needs_height and tuple(height.shape) != (h, w):
        raise BtfInputError(f"the height map is {tuple(height.shape)} but the samples are {h} x {w}: "
                            "they must be the same size")
    refs = reference_set(targets, configs, k=1 if method == "nearest" else k, isotropic=isotropic)
    warnings = [m for m in [check_coverage(refs, max_distance=max_distance)] if m]
    targets32 = targets.to(torch.float32)
    boundary = "periodic" if periodic else "clamp"
    if method == "render":
        if albedo is None:
            raise BtfInputError("btfsynth.method=render needs the recovered albedo (run the hfs stage first)")
        return render(height, albedo, targets32, brdf=brdf, boundary=boundary).images, refs, warnings
    # The gray template carries the recovered albedo when known: the reference's gray holds
    # the albedo too, and a white template makes every albedo edge look like a mismatch.
    template_albedo = (torch.ones(1, h, w) if albedo is None or method != "blockcopy"
                       else to_gray(albedo.clamp_min(0)))
    out = torch.empty(len(targets), c, h, w)
    steps = range(0, len(targets), batch)
    for start in tqdm(steps, desc="btfsynth", disable=not progress, unit="batch"):
        stop = min(start + batch, len(targets))
        templates = (render(height, template_albedo, targets32[start:stop], brdf=brdf, boundary=boundary).images
                     if method == "blockcopy" else None)
        for m in range(start, stop):
            warped = warp_reference(images[refs.index[m]], refs.rotation[m], refs.mirrored[m], periodic=periodic)
            if method == "blockcopy":
                warped = torch.stack([block_copy(templates[m - start], ref, block_sizes=block_sizes, align=align,
                                                 search_radius=search_radius, periodic=periodic).output
                                      for ref in warped])
            out[m] = (refs.weight[m].to(warped.dtype)[:, None, None, None] * warped).sum(0)
    return out, refs, warnings
