"""Free-boundary integration of normals on a mask (btftorch.integration): known non-periodic
surfaces recovered inside a mask, where the periodic Frankot-Chellappa integration bends."""

from __future__ import annotations

import torch

from btftorch.integration import integrate_normals, integrate_normals_masked


def _grid(size: int):
    rows, cols = torch.meshgrid(
        torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64), indexing="ij"
    )
    return rows, cols


def _disc(size: int, radius: float) -> torch.Tensor:
    rows, cols = _grid(size)
    c = (size - 1) / 2
    return (rows - c) ** 2 + (cols - c) ** 2 <= radius**2


def _rms(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    d = (a.double() - b.double())[mask]
    return float((d - d.mean()).square().mean().sqrt())


def test_a_tilted_plane_in_a_disc_is_recovered_exactly():
    rows, cols = _grid(40)
    height = 0.3 * cols - 0.2 * rows  # dz/dx = 0.3, dz/dy = +0.2 (y is up)
    normal = torch.tensor([-0.3, -0.2, 1.0], dtype=torch.float64)
    normals = (normal / normal.norm())[:, None, None].expand(3, 40, 40)
    mask = _disc(40, 15)
    z = integrate_normals_masked(normals, mask)
    assert _rms(z, height, mask) < 1e-5
    assert abs(float(z[mask].mean())) < 1e-5 and (z[~mask] == 0).all()
    # The periodic integration cannot hold a tilt at all: the plane's wrap-around is a cliff.
    assert _rms(integrate_normals(normals.float()), height, mask) > 1.0


def test_a_hemisphere_in_its_silhouette_is_recovered_within_a_small_error():
    size, radius = 64, 24.0
    rows, cols = _grid(size)
    c = (size - 1) / 2
    x, y = cols - c, -(rows - c)
    mask = _disc(size, 20.0)  # inside the silhouette: slopes stay finite
    height = torch.sqrt((radius**2 - x**2 - y**2).clamp_min(0))
    normals = torch.stack((x, y, height)) / radius
    normals = torch.where(mask, normals, torch.zeros_like(normals))  # no data outside, as in a capture
    z = integrate_normals_masked(normals, mask)
    relief = float(height[mask].max() - height[mask].min())
    assert _rms(z, height, mask) < 0.01 * relief, _rms(z, height, mask)
    # Frankot-Chellappa over the whole (zeroed) image, for comparison.
    assert _rms(integrate_normals(normals.float()), height, mask) > 10 * _rms(z, height, mask)


def test_separate_parts_keep_their_own_slopes():
    normals = torch.zeros(3, 12, 20, dtype=torch.float64)
    normals[2] = 1.0
    mask = torch.zeros(12, 20, dtype=torch.bool)
    mask[2:10, 1:8] = True
    mask[2:10, 12:19] = True
    tilt = torch.tensor([-0.5, 0.0, 1.0], dtype=torch.float64)
    normals[:, :, 12:] = (tilt / tilt.norm())[:, None, None]
    z = integrate_normals_masked(normals, mask)
    assert abs(float(z[mask].mean())) < 1e-5
    assert torch.allclose(z[2:10, 1:8], z[2, 1], atol=1e-5)  # the flat part is flat
    assert torch.allclose(z[5, 13] - z[5, 12], torch.tensor(0.5), atol=1e-5)
