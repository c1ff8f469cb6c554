"""The size-aware path's data term (issue 20): the fused shading and moments of
hfs_model._ShadedData against autograd through the direct residual, in float64."""

import pytest
import torch

from btftorch import hfs_model, hfs_solver, photometric
from btftorch.geometry import config_directions
from btftorch.hfs_options import HfsOptions


def _case(oblique: bool, periodic: bool, seed: int = 0):
    """Random images, weights and prior for 7 samples of a 13 x 11 map whose slopes reach past
    the lights, so that attached shadows, back-facing half vectors and lit texels all occur."""
    g = torch.Generator().manual_seed(seed)
    k, h, w = 7, 13, 11
    theta_v = 0.9 * torch.rand(k, generator=g) if oblique else torch.zeros(k)
    phi = 6.28 * torch.rand(k, 2, generator=g)
    cfg = torch.stack([1.3 * torch.rand(k, generator=g), phi[:, 0], theta_v, phi[:, 1]], 1)
    z0 = 1.5 * torch.randn(h, w, generator=g, dtype=torch.float64)
    hits = hfs_solver._hit_grid(z0.float(), cfg, periodic)
    assert (hits is None) != oblique
    return {
        "z0": z0,
        "cfg": cfg,
        "images": torch.rand(k, 3, h, w, generator=g, dtype=torch.float64),
        "e": 0.5 + torch.rand(k, 3, generator=g, dtype=torch.float64),
        "weights": torch.rand(k, h, w, generator=g, dtype=torch.float64),
        "prior": torch.rand(3, h, w, generator=g, dtype=torch.float64),
        "smooth_w": torch.rand(h, w, generator=g, dtype=torch.float64),
        "hits": None if hits is None else hits.double(),
    }


def _evaluate(case, lobe, periodic, moments):
    z = case["z0"].clone().requires_grad_(True)
    lights = photometric.light_matrix(case["cfg"]).double()
    m = hfs_model.data_moments(case["images"], case["e"], case["weights"], case["prior"], 0.05) if moments else None
    data, smooth, albedo = hfs_model.energy_terms(
        z,
        case["images"],
        case["e"],
        lights,
        case["weights"],
        case["prior"],
        0.05,
        case["smooth_w"],
        0.01,
        case["hits"],
        lobe,
        periodic=periodic,
        moments=m,
    )
    (data + smooth).backward()
    return data.detach(), z.grad, albedo


@pytest.mark.parametrize("chunk", [2**17, 40])
@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("oblique", [False, True])
@pytest.mark.parametrize("glossy", [False, True])
def test_the_fused_data_term_equals_autograds(glossy, oblique, periodic, chunk, monkeypatch):
    """Value, gradient and albedo within 1e-10, in one chunk and in many (40 elements: 5
    pixels of 7 samples a chunk, the last one short)."""
    monkeypatch.setattr(hfs_model, "CHUNK_ELEMENTS", chunk)
    case = _case(oblique, periodic)
    lobe = hfs_model.Lobe(0.3, 0.25, config_directions(case["cfg"].double())[1]) if glossy else None
    direct = _evaluate(case, lobe, periodic, moments=False)
    fused = _evaluate(case, lobe, periodic, moments=True)
    assert direct[1].abs().max() > 0.1  # a gradient worth comparing
    for a, b in zip(direct, fused):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("roughness", [1e-4, 0.04, 0.9])
def test_the_fused_lobe_gradient_holds_across_roughness(roughness):
    """The GGX derivatives at a roughness below its clamp (1e-3), sharp and broad lobes."""
    case = _case(True, True, seed=3)
    lobe = hfs_model.Lobe(0.5, roughness, config_directions(case["cfg"].double())[1])
    direct = _evaluate(case, lobe, True, moments=False)
    fused = _evaluate(case, lobe, True, moments=True)
    for a, b in zip(direct, fused):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


def test_the_fused_data_term_without_a_gradient_gives_the_same_values():
    """Under no_grad the forward pass skips the gradient, not the value."""
    case = _case(True, True, seed=1)
    lobe = hfs_model.Lobe(0.3, 0.25, config_directions(case["cfg"].double())[1])
    data, _, albedo = _evaluate(case, lobe, True, moments=True)
    lights = photometric.light_matrix(case["cfg"]).double()
    m = hfs_model.data_moments(case["images"], case["e"], case["weights"], case["prior"], 0.05)
    with torch.no_grad():
        data_ng, _, albedo_ng = hfs_model.energy_terms(
            case["z0"], None, None, lights, None, None, 0.05, case["smooth_w"], 0.01, case["hits"], lobe, moments=m
        )
    assert torch.equal(data, data_ng) and torch.equal(albedo, albedo_ng)


@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("oblique", [False, True])
@pytest.mark.parametrize("glossy", [False, True])
def test_fast_shading_and_classes_equal_the_direct_ones(glossy, oblique, periodic, monkeypatch):
    """fast_shading against shading (the lobe times its specular), in many chunks, and the
    classes and weights classify gives with fast=True against those without."""
    monkeypatch.setattr(hfs_model, "CHUNK_ELEMENTS", 40)
    case = _case(oblique, periodic, seed=2)
    lobe = hfs_model.Lobe(0.3, 0.25, config_directions(case["cfg"].double())[1]) if glossy else None
    lights = photometric.light_matrix(case["cfg"]).double()
    shade, spec = hfs_model.shading(case["z0"], lights, case["hits"], lobe, periodic)
    fast_shade, fast_spec = hfs_model.fast_shading(case["z0"], lights, case["hits"], lobe, periodic)
    torch.testing.assert_close(fast_shade, shade, atol=1e-12, rtol=1e-12)
    if glossy:
        torch.testing.assert_close(fast_spec, lobe.specular * spec, atol=1e-12, rtol=1e-12)
    else:
        assert fast_spec is None
    opts = HfsOptions(cast_shadows=False)
    args = (case["images"], case["e"], lights, case["z0"], case["prior"], opts, case["cfg"], case["hits"], lobe)
    direct = hfs_model.classify(*args, periodic=periodic)
    fast = hfs_model.classify(*args, periodic=periodic, fast=True)
    assert len(direct[0].unique()) == 3  # every class occurs
    assert torch.equal(direct[0], fast[0]) and torch.equal(direct[1], fast[1])
