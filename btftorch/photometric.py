"""Per-pixel photometric stereo (Woodham 1980): normals and albedo from images under known
distant lights, each pixel on its own, and the baseline height a user would pick from them
(least squares, then Frankot-Chellappa integration).
"""

from __future__ import annotations

import torch

from .errors import BtfInputError
from .geometry import config_directions
from .integration import MIN_NZ, integrate_normals

#: Lights whose (K, 3) matrix has a smaller ratio of least to largest singular value are
#: taken as coplanar: they do not determine a normal.
COPLANAR_RATIO = 0.02


def light_matrix(configs: torch.Tensor) -> torch.Tensor:
    """Unit light directions (K, 3) of configurations (K, 4) in radians."""
    return config_directions(configs.to(torch.float64))[0].to(torch.float32)


def check_lights(lights: torch.Tensor, *, regularised: bool) -> list[str]:
    """Refuse fewer than 3 lights; coplanar lights are an error unless a regulariser helps.

    Returns warnings (strings). The conditioning figure is the ratio of the smallest to the
    largest singular value of the (K, 3) light matrix (0: coplanar, 1: ideal).
    """
    k = lights.shape[0]
    if k < 3:
        raise BtfInputError(f"height from shading needs at least 3 lights, got {k}")
    sv = torch.linalg.svdvals(lights.double())
    ratio = (sv[-1] / sv[0]).item()
    if ratio < COPLANAR_RATIO:
        msg = (
            f"the {k} lights are nearly coplanar (singular-value ratio {ratio:.3g} < {COPLANAR_RATIO}): "
            "their directions do not determine the normals"
        )
        if not regularised:
            raise BtfInputError(msg)
        return [msg + "; the smoothness term decides what the images cannot"]
    return []


def photometric_stereo(
    images: torch.Tensor,
    lights: torch.Tensor,
    intensity: torch.Tensor | None = None,
    *,
    drop_dark: float = 0.0,
    drop_bright: float = 0.0,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares normals (3, H, W) and albedo (C, H, W) (Woodham).

    images (K, C, H, W); lights (K, 3) unit; intensity (K, C) or None. The normal comes from
    the channel mean, the albedo per channel. With the defaults every sample counts (the
    baseline, no outlier handling); drop_dark / drop_bright leave out that share of each
    pixel's darkest / brightest samples (shadows, highlights), keeping at least 3. weights
    (K, H, W) > 0: each sample's weight in the fit (e.g. height from shading's classes).

    >>> rows = [[0.0, 0, 1], [0.5, 0, 1], [0, 0.5, 1], [-0.4, -0.3, 1]]
    >>> lights = torch.nn.functional.normalize(torch.tensor(rows), dim=1)
    >>> n = torch.nn.functional.normalize(torch.tensor([0.2, -0.1, 1.0]), dim=0)
    >>> images = 0.5 * (lights @ n).clamp_min(0).reshape(4, 1, 1, 1)
    >>> normals, albedo = photometric_stereo(images, lights)
    >>> torch.allclose(normals[:, 0, 0], n, atol=1e-5), round(albedo.item(), 5)
    (True, 0.5)
    """
    check_lights(lights, regularised=False)
    k, c, h, w = images.shape
    e = images.new_ones(k, c) if intensity is None else intensity
    gray = (images / e[:, :, None, None]).mean(1).reshape(k, -1)  # (K, HW)
    n_dark = min(int(drop_dark * k), k - 3)
    n_bright = min(int(drop_bright * k), k - 3 - n_dark)
    rank = gray.argsort(0).argsort(0)
    keep = ((rank >= n_dark) & (rank < k - n_bright)).to(torch.float64)  # (K, HW)
    if weights is not None:
        keep = keep * weights.reshape(k, -1).double()
    lk = lights.double()
    # Per-pixel normal equations: each pixel may keep a different subset of lights.
    ata = torch.einsum("kp,ki,kj->pij", keep, lk, lk)
    atb = torch.einsum("kp,ki,kp->pi", keep, lk, gray.double())
    g = torch.linalg.solve(ata, atb).T.float()  # (3, HW)
    n = g / g.norm(dim=0, keepdim=True).clamp_min(1e-8)
    n = torch.where(n[2:3] > MIN_NZ, n, n.new_tensor([[0.0], [0.0], [1.0]]))
    n = n / n.norm(dim=0, keepdim=True)
    shading = (lights @ n).clamp_min(0) * keep.float()
    flat = images.reshape(k, c, -1)
    albedo = (flat * e[:, :, None] * shading[:, None]).sum(0) / ((e[:, :, None] * shading[:, None]) ** 2).sum(
        0
    ).clamp_min(1e-8)
    return n.reshape(3, h, w), albedo.reshape(c, h, w)


def baseline(
    images: torch.Tensor, configs: torch.Tensor, intensity: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The baseline a user would pick: LS photometric stereo + Frankot-Chellappa. (height, albedo)."""
    n, albedo = photometric_stereo(images, light_matrix(configs), intensity)
    return integrate_normals(n), albedo
