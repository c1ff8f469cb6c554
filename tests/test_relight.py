"""Per-pixel relighting baselines (btftorch.relight): known answers on made-up captures."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from btftorch import relight
from btftorch.errors import BtfInputError


def _lights(count: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = (torch.rand(count, 2, generator=g) - 0.5) * 1.2
    return F.normalize(torch.cat((xy, torch.ones(count, 1)), 1), dim=1)


def test_a_ptm_is_recovered_from_its_own_images_and_relights_new_lights_exactly():
    g = torch.Generator().manual_seed(0)
    coefficients = torch.randn(6, 3, 5, 4, generator=g)
    fitted = relight.fit_ptm(relight.relight_ptm(coefficients, _lights(12, 1)), _lights(12, 1))
    torch.testing.assert_close(fitted, coefficients, atol=1e-4, rtol=1e-4)
    new = _lights(5, 2)
    torch.testing.assert_close(
        relight.relight_ptm(fitted, new), relight.relight_ptm(coefficients, new), atol=1e-4, rtol=1e-4
    )
    with pytest.raises(BtfInputError, match="at least 6 images"):
        relight.fit_ptm(torch.rand(5, 3, 2, 2), _lights(5, 3))


def test_lambertian_relighting_is_exact_on_a_lambertian_capture():
    g = torch.Generator().manual_seed(4)
    normals = F.normalize(torch.cat((0.3 * torch.randn(2, 6, 6, generator=g), torch.ones(1, 6, 6))), dim=0)
    albedo = 0.2 + 0.6 * torch.rand(3, 6, 6, generator=g)
    truth = relight.LambertFit(normals, albedo)
    lights = F.normalize(torch.tensor([[0.1, 0.1, 1.0], [0.4, -0.2, 1.0], [-0.3, 0.3, 1.0], [0.0, -0.4, 1.0]]), dim=1)
    fit = relight.fit_lambert(relight.relight_lambert(truth, lights), lights)
    torch.testing.assert_close(fit.normals, normals, atol=1e-4, rtol=0)
    new = F.normalize(torch.tensor([[0.2, 0.0, 1.0], [-0.1, 0.5, 1.0]]), dim=1)
    torch.testing.assert_close(
        relight.relight_lambert(fit, new), relight.relight_lambert(truth, new), atol=1e-4, rtol=0
    )
