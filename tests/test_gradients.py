"""The gradient L-BFGS descends: the height-from-shading energy's autograd gradient against
finite differences (torch.autograd.gradcheck, double precision, small maps), with and
without the glossy lobe, at fixed and rectified oblique views."""

from __future__ import annotations

import math

import pytest
import torch

from btftorch import hfs_model
from btftorch.geometry import config_directions


def _problem(seed: int, views_deg: float):
    """A 6 x 6 height map, 4 images under lights within 40 deg, views at views_deg, in float64.

    Slopes are small and the lights high, so every n . l is well above 0: the energy is
    smooth there (the clamp max(0, n . l) has no kink to trip the finite differences)."""
    g = torch.Generator().manual_seed(seed)
    z = 0.3 * torch.rand(6, 6, generator=g, dtype=torch.float64)
    configs = torch.deg2rad(
        torch.tensor(
            [[30.0, 10, views_deg, 0], [40, 100, views_deg, 90], [35, 200, views_deg, 180], [25, 290, views_deg, 270]],
            dtype=torch.float64,
        )
    )
    lights, views = config_directions(configs)
    images = 0.2 + 0.6 * torch.rand(4, 3, 6, 6, generator=g, dtype=torch.float64)
    weights = 0.5 + torch.rand(4, 6, 6, generator=g, dtype=torch.float64)
    prior = torch.full((3, 6, 6), 0.5, dtype=torch.float64)
    smooth_w = 0.5 + 0.5 * torch.rand(6, 6, generator=g, dtype=torch.float64)
    e = torch.ones(4, 3, dtype=torch.float64)
    hits = None
    if views_deg > 0:
        # Rectified pixels sample the normals at fixed hit points (constants of the energy).
        u = torch.arange(6, dtype=torch.float64) + 2.3
        grid = torch.stack(torch.meshgrid(u, u, indexing="xy"), -1)
        hits = (grid / 9 * 2 - 1).expand(4, -1, -1, -1).contiguous()
    return z, images, e, lights, views, weights, prior, smooth_w, hits


@pytest.mark.parametrize("views_deg", [0.0, 30.0])
@pytest.mark.parametrize("glossy", [False, True])
def test_the_energy_gradient_matches_finite_differences(views_deg, glossy):
    z, images, e, lights, views, weights, prior, smooth_w, hits = _problem(1, views_deg)
    lobe = hfs_model.Lobe(0.3, 0.25, views) if glossy else None

    def energy(height):
        data, smooth, _ = hfs_model.energy_terms(
            height, images, e, lights, weights, prior, 1e-3, smooth_w, 0.01, hits, lobe
        )
        return data + smooth

    assert torch.autograd.gradcheck(energy, (z.clone().requires_grad_(True),), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_the_smoothness_term_alone_has_its_analytic_gradient():
    # lambda sum s (zxx^2 + zyy^2 + 2 zxy^2) on a periodic map: for s = 1 and a single texel
    # raised by h, the energy is lambda h^2 (4 + 1 + 1 + 4 + 1 + 1 + 2 (1 + 1 + 1 + 1)) = 20 lambda h^2.
    z = torch.zeros(8, 8, dtype=torch.float64)
    z[3, 4] = 0.5
    z.requires_grad_(True)
    weights = torch.zeros(1, 8, 8, dtype=torch.float64)  # no data term
    images = torch.zeros(1, 1, 8, 8, dtype=torch.float64)
    lights = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    data, smooth, _ = hfs_model.energy_terms(
        z,
        images,
        torch.ones(1, 1, dtype=torch.float64),
        lights,
        weights,
        torch.zeros(1, 8, 8, dtype=torch.float64),
        1.0,
        torch.ones(8, 8, dtype=torch.float64),
        0.1,
    )
    assert float(data.detach()) == 0.0
    assert float(smooth.detach()) == pytest.approx(20 * 0.1 * 0.25)
    smooth.backward()
    assert float(z.grad[3, 4]) == pytest.approx(2 * 20 * 0.1 * 0.5)
    assert math.isclose(float(z.grad.sum()), 0.0, abs_tol=1e-12)  # a constant shift costs nothing
