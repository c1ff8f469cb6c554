"""Per-pixel relighting baselines of fixed-view captures: what the RTI and photometric-stereo
fields fit pixel by pixel, without a surface.

* Polynomial texture maps (Malzbender et al., SIGGRAPH 2001): each pixel's value is a
  biquadratic of the light's projected direction (l_u, l_v) = (l_x, l_y),
  a0 l_u^2 + a1 l_v^2 + a2 l_u l_v + a3 l_u + a4 l_v + a5, fitted per pixel and channel.
* Least-squares Lambertian relighting: each pixel's albedo times max(0, n . l), with n and
  albedo from least-squares photometric stereo on the same images (no shadows).

Both are fits of images under lights (K, 3) (unit, the frame of CONVENTIONS) and relight to
new lights; both solve each pixel's least squares in one batched solve.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .errors import BtfInputError
from .photometric import photometric_stereo

#: A PTM has six coefficients per pixel and channel: at least that many images.
PTM_TERMS = 6


def _ptm_basis(lights: torch.Tensor) -> torch.Tensor:
    """The biquadratic basis (K, 6) of unit light directions (K, 3)."""
    lu, lv = lights[:, 0], lights[:, 1]
    return torch.stack((lu * lu, lv * lv, lu * lv, lu, lv, torch.ones_like(lu)), 1)


def fit_ptm(images: torch.Tensor, lights: torch.Tensor) -> torch.Tensor:
    """PTM coefficients (6, C, H, W) of images (K, C, H, W) under unit lights (K, 3), K >= 6.

    >>> lights = torch.nn.functional.normalize(torch.tensor(
    ...     [[0.1, 0.2, 1], [0.5, 0.0, 1], [-0.4, 0.3, 1], [0.0, -0.6, 1], [0.3, 0.3, 1], [-0.2, -0.1, 1]]), dim=1)
    >>> coefficients = torch.arange(6.0).reshape(6, 1, 1, 1)
    >>> images = relight_ptm(coefficients, lights)
    >>> torch.allclose(fit_ptm(images, lights), coefficients, atol=1e-4)
    True
    """
    k = images.shape[0]
    if lights.shape != (k, 3):
        raise BtfInputError(f"lights must be ({k}, 3) for {k} images, got {tuple(lights.shape)}")
    if k < PTM_TERMS:
        raise BtfInputError(f"a polynomial texture map needs at least {PTM_TERMS} images, got {k}")
    basis = _ptm_basis(lights.double())
    solution = torch.linalg.lstsq(basis, images.double().reshape(k, -1)).solution
    return solution.reshape(PTM_TERMS, *images.shape[1:]).to(torch.float32)


def relight_ptm(coefficients: torch.Tensor, lights: torch.Tensor) -> torch.Tensor:
    """Images (N, C, H, W) of PTM coefficients (6, C, H, W) under unit lights (N, 3)."""
    basis = _ptm_basis(lights.to(coefficients.dtype))
    return torch.einsum("nt,tchw->nchw", basis, coefficients)


class LambertFit(NamedTuple):
    """Per-pixel least-squares Lambertian fit: unit normals (3, H, W), albedo (C, H, W)."""

    normals: torch.Tensor
    albedo: torch.Tensor


def fit_lambert(images: torch.Tensor, lights: torch.Tensor) -> LambertFit:
    """Least-squares photometric stereo (Woodham) of images (K, C, H, W) under unit lights
    (K, 3), K >= 3: the normal from the channel mean, the albedo per channel."""
    normals, albedo = photometric_stereo(images, lights.to(torch.float32))
    return LambertFit(normals, albedo)


def relight_lambert(fit: LambertFit, lights: torch.Tensor) -> torch.Tensor:
    """Images (N, C, H, W): albedo x max(0, n . l) under unit lights (N, 3), no shadows."""
    shading = torch.einsum("nk,khw->nhw", lights.to(fit.normals.dtype), fit.normals).clamp_min(0)
    return fit.albedo[None] * shading[:, None]
