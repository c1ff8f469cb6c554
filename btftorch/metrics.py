"""Accuracy figures on tensors: normals, heights, images. The bottom layer: no stage imports.

Normals of a height map follow the renderer's convention (central differences on the
periodic grid, y up), so a recovered map and its ground truth are compared like for like.
"""

from __future__ import annotations

import kornia
import torch


def height_slopes(height: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Surface-frame slopes (dh/dx, dh/dy) of a periodic height map (..., H, W) in texels.

    Central differences; y is up, so dh/dy = -dh/drow.
    """
    dh_dx = 0.5 * (torch.roll(height, -1, -1) - torch.roll(height, 1, -1))
    dh_dy = -0.5 * (torch.roll(height, -1, -2) - torch.roll(height, 1, -2))
    return dh_dx, dh_dy


def normals_from_height(height: torch.Tensor) -> torch.Tensor:
    """Unit normals (3, H, W) of a periodic height map (H, W) in texels: (-dh/dx, -dh/dy, 1)."""
    dh_dx, dh_dy = height_slopes(height)
    # The norm is known in closed form; torch's norm over the leading dim is ~10x slower.
    inv = torch.rsqrt(1 + dh_dx.square() + dh_dy.square())
    return torch.stack((-dh_dx * inv, -dh_dy * inv, inv))


def angular_error(n_est: torch.Tensor, n_true: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Angle (degrees) between unit normal fields (3, H, W), per pixel (H, W), or the masked values."""
    cos = (n_est * n_true).sum(0).clamp(-1, 1)
    err = torch.rad2deg(torch.acos(cos))
    return err[mask] if mask is not None else err


def normal_error_stats(n_est: torch.Tensor, n_true: torch.Tensor, mask: torch.Tensor | None = None) -> dict:
    """Mean and median angular error (degrees) of normal fields (3, H, W)."""
    err = angular_error(n_est, n_true, mask).reshape(-1).double()
    return {"normal_mean_deg": err.mean().item(), "normal_median_deg": err.median().item()}


def height_rmse(h_est: torch.Tensor, h_true: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """RMSE (texels) of two height maps (H, W) after removing each one's mean (over the mask)."""
    if mask is None:
        mask = torch.ones_like(h_true, dtype=torch.bool)
    a = h_est[mask].double()
    b = h_true[mask].double()
    return ((a - a.mean()) - (b - b.mean())).square().mean().sqrt().item()


def psnr(images: torch.Tensor, reference: torch.Tensor, *, peak: float = 1.0) -> float:
    """PSNR (dB) of images against a reference of the same shape; peak 1 = white Lambertian."""
    return kornia.metrics.psnr(images.float(), reference.float(), peak).item()
