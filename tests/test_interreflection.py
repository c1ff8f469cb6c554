"""One bounce of diffuse light on a height map (btftorch.interreflection) and its use by the
hfs stage and the btfsynth methods."""

import math

import torch

from btftorch import hfs, interreflection
from btftorch.btfsynth_methods import synthesize_btf
from btftorch.config import SolverConfig
from btftorch.metrics import height_rmse
from btftorch.procedural import stones
from btftorch.render import render
from btftorch.samplesets import SampleSet


def corrugation(size=32, amplitude=4.0, period=16):
    x = torch.arange(size, dtype=torch.float32)
    return amplitude * torch.cos(2 * math.pi * x / period)[None].expand(size, size).contiguous()


def lit_from(*lights):
    rows = [[t, p, 0.0, 0.0] for t, p in lights]
    return torch.deg2rad(torch.tensor(rows, dtype=torch.float64)).float()


def test_the_directions_are_cosine_weighted_about_the_normal():
    n = torch.nn.functional.normalize(torch.tensor([[0.3, -0.2, 0.9]]), dim=-1)
    d = interreflection.cosine_directions(n, 1024)
    cos = (d @ n[0])[0]
    assert bool((cos > 0).all())
    # E[cos] = 2/3 under a cosine-weighted hemisphere, E[cos^2] = 1/2.
    assert abs(cos.mean().item() - 2 / 3) < 0.01
    assert abs(cos.square().mean().item() - 0.5) < 0.01


def test_crests_see_the_sky_and_troughs_their_neighbours():
    height = corrugation()
    hits = interreflection.bounce_hits(height)
    met = ~hits[..., 0].isnan()
    crest, trough = met.reshape(32, 32, -1)[:, 0], met.reshape(32, 32, -1)[:, 8]
    assert crest.float().mean() < 0.02
    assert trough.float().mean() > 0.2


def test_a_uniformly_lit_plane_gets_no_bounce_and_a_groove_at_most_its_albedo():
    albedo = torch.full((1, 32, 32), 0.5)
    overhead = lit_from((0, 0))
    flat = interreflection.indirect_maps(
        torch.zeros(32, 32), albedo, overhead[:, :2], interreflection.bounce_hits(torch.zeros(32, 32))
    )
    assert float(flat.abs().max()) == 0.0
    height = corrugation()
    bounced = interreflection.indirect_maps(height, albedo, overhead[:, :2], interreflection.bounce_hits(height))
    direct = render(height, albedo, overhead).images
    # Each ray brings at most the brightest direct radiance, times the albedo.
    assert float(bounced.max()) <= 0.5 * float(direct.max()) + 1e-6
    assert float(bounced[..., 8].mean()) > float(bounced[..., 0].mean())


def test_the_images_read_each_lights_map_at_the_views_hits():
    height = corrugation()
    albedo = torch.full((3, 32, 32), 0.6)
    configs = lit_from((40, 0), (40, 0), (20, 90))
    configs[1, 2] = math.radians(30)  # the same light seen obliquely
    made = render(height, albedo, configs)
    bounce = interreflection.Bounce(height, albedo)
    images = bounce.images(configs, made.hit)
    maps = interreflection.indirect_maps(height, albedo, configs[[0, 2], :2], bounce.hits)
    torch.testing.assert_close(images[0], maps[0])  # seen from above, a pixel is its texel
    torch.testing.assert_close(images[2], maps[1])
    assert not torch.allclose(images[1], images[0])
    assert len(bounce._maps) == 2  # one map a light
    torch.testing.assert_close(bounce.images(configs[2:], made.hit[2:]), images[2:])


def _tile(size=32):
    # Deep stones of a bright albedo: a bounce of 11 % of the direct light, most of it at
    # the walls' feet (a shallow, dark tile's is taken up by the first recovery's lobe).
    height = stones(size, seed=1, amplitude=8.0, cell_size=32.0)
    albedo = torch.full((3, size, size), 0.8)
    lights = [(t, p) for t in (25, 45, 60) for p in (0, 90, 180, 270)]
    return height, albedo, lit_from(*lights)


def test_the_hfs_stage_leaves_samples_without_interreflection_alone():
    height, albedo, configs = _tile()
    images = render(height, albedo, configs).images
    samples = SampleSet(images=images, configs=configs.double())
    sc = SolverConfig(method="hfs", max_iter=10)
    with_it = hfs.recover(samples, sc, capture="tile")
    without = hfs.recover(samples, SolverConfig(method="hfs", max_iter=10, interreflection=False), capture="tile")
    assert with_it.interreflection == 0.0
    assert torch.equal(with_it.height, without.height)


def test_the_hfs_stage_models_the_interreflection_its_samples_show():
    height, albedo, configs = _tile()
    made = render(height, albedo, configs)
    bounced = interreflection.Bounce(height, albedo).images(configs, made.hit)
    samples = SampleSet(images=made.images + bounced, configs=configs.double())
    on = hfs.recover(samples, SolverConfig(method="hfs", max_iter=10), capture="tile")
    off = hfs.recover(samples, SolverConfig(method="hfs", max_iter=10, interreflection=False), capture="tile")
    assert on.interreflection == 1.0 and off.interreflection == 0.0
    assert height_rmse(on.height, height) < height_rmse(off.height, height)


def test_a_recovery_like_an_earlier_one_takes_its_model_instead_of_choosing(monkeypatch):
    height, albedo, configs = _tile()
    made = render(height, albedo, configs)
    bounced = interreflection.Bounce(height, albedo).images(configs, made.hit)
    samples = SampleSet(images=made.images + bounced, configs=configs.double())
    sc = SolverConfig(method="hfs", max_iter=10)
    whole = hfs.recover(samples, sc, capture="tile")
    assert whole.interreflection == 1.0 and whole.start == "baseline"
    calls = []
    solve = hfs.solve
    monkeypatch.setattr(hfs, "solve", lambda *a, **kw: calls.append(kw) or solve(*a, **kw))
    part = samples.subset(torch.arange(10))
    # btfsynth auto's refit: the bounce is modelled without the test, from the kept start and coat.
    refit = hfs.recover(part, sc, capture="tile", like=whole)
    assert refit.interreflection == 1.0 and len(calls) == 2
    assert all(kw["start"] == "baseline" and kw["coating"] == 0.0 for kw in calls)
    calls.clear()
    direct = hfs.recover(part, sc, capture="tile", like=hfs.HfsResult(height, albedo, start="baseline"))
    assert direct.interreflection == 0.0 and len(calls) == 1  # an earlier choice of direct light only


def test_the_btfsynth_render_adds_the_recoverys_interreflection():
    height, albedo, configs = _tile(16)
    targets = lit_from((30, 45), (50, 200))
    targets[1, 2] = math.radians(40)
    options = dict(height=height, albedo=albedo, method="render", rotate=False)
    plain = synthesize_btf(targets.double(), torch.zeros(len(configs), 3, 16, 16), configs.double(), **options)[0]
    lit = synthesize_btf(
        targets.double(), torch.zeros(len(configs), 3, 16, 16), configs.double(), interreflection=1.0, **options
    )[0]
    made = render(height, albedo, targets)
    expected = made.images + interreflection.Bounce(height, albedo).images(targets, made.hit)
    torch.testing.assert_close(plain, made.images)
    torch.testing.assert_close(lit, expected)
