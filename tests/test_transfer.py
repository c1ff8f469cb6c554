"""Registered transfer (btftorch.transfer): samples carried through the recovered geometry.
Known answers: a captured configuration reproduces its sample, the result moves continuously
between samples, and it carries what the model misses (a lobe the recovery does not have)."""

from __future__ import annotations

import math

import pytest
import torch

from btftorch import btfsynth, btfsynth_methods, datasets, geometry, transfer
from btftorch.brdf import Brdf
from btftorch.errors import BtfInputError
from btftorch.metrics import psnr
from btftorch.render import render


def _material(size: int = 32, *, specular: float = 0.0):
    truth = datasets.synthetic_truth("stones", (size, size), seed=1)
    truth.brdf = Brdf(specular=specular, roughness=0.2)
    return truth


def _configs(rows) -> torch.Tensor:
    return torch.deg2rad(torch.tensor(rows, dtype=torch.float64))


SAMPLES = _configs(
    [[30, 0, 0, 0], [40, 90, 20, 45], [50, 180, 30, 200], [35, 270, 10, 120], [60, 45, 40, 300], [45, 135, 25, 10]]
)


def _transfer(truth, samples_images, targets, *, brdf=None, method="transfer"):
    return btfsynth_methods.synthesize_btf(
        targets,
        samples_images,
        SAMPLES,
        height=truth.height,
        albedo=truth.albedo,
        brdf=truth.brdf if brdf is None else brdf,
        method=method,
        rotate=False,
        k=3,
    )[0]


def test_a_captured_configuration_reproduces_its_sample():
    truth = _material(specular=0.3)
    images = render(truth.height, truth.albedo, SAMPLES.float(), brdf=truth.brdf).images
    # The recovery has no lobe: the model is wrong, the sample still comes back as captured.
    out = _transfer(truth, images, SAMPLES[[1, 4]], brdf=Brdf())
    torch.testing.assert_close(out, images[[1, 4]], atol=2e-3, rtol=0)


def test_the_transfer_moves_continuously_between_two_samples():
    truth = _material()
    images = render(truth.height, truth.albedo, SAMPLES.float(), brdf=truth.brdf).images
    a, b = SAMPLES[1], SAMPLES[5]
    path = torch.stack([a + (b - a) * t for t in torch.linspace(0, 1, 41, dtype=torch.float64)])
    out = _transfer(truth, images, path)
    # Pixels at occluding edges change surfaces as the view moves, in any BTF: measure the
    # mean change a step against the render's own along the same path.
    steps = (out[1:] - out[:-1]).abs().mean((1, 2, 3))
    made = render(truth.height, truth.albedo, path.float(), brdf=truth.brdf).images
    own = (made[1:] - made[:-1]).abs().mean((1, 2, 3))
    assert steps.max() < 2 * own.max() + 2e-3, (steps.max(), own.max())
    assert steps.max() < 0.25 * (out[-1] - out[0]).abs().mean()


def test_it_carries_a_lobe_the_model_misses_where_the_render_cannot():
    truth = _material(specular=0.5)
    images = render(truth.height, truth.albedo, SAMPLES.float(), brdf=truth.brdf).images
    # Targets a few degrees from the samples: the captured gloss is nearly the same there.
    near = SAMPLES[[0, 2, 3]] + torch.deg2rad(torch.tensor([4.0, 6.0, 0.0, 0.0], dtype=torch.float64))
    wanted = render(truth.height, truth.albedo, near.float(), brdf=truth.brdf).images
    lambert = Brdf()
    carried = _transfer(truth, images, near, brdf=lambert)
    rendered = render(truth.height, truth.albedo, near.float(), brdf=lambert).images
    assert psnr(carried, wanted) > psnr(rendered, wanted) + 5, (psnr(carried, wanted), psnr(rendered, wanted))


def test_the_transfer_needs_the_captured_surface():
    truth = _material()
    images = render(truth.height, truth.albedo, SAMPLES.float()).images
    with pytest.raises(BtfInputError, match="cannot make a new one"):
        btfsynth_methods.synthesize_btf(
            SAMPLES[:1], images, SAMPLES, height=truth.height, albedo=truth.albedo, method="transfer", mode="synthesize"
        )
    with pytest.raises(BtfInputError, match="needs the recovered albedo"):
        btfsynth_methods.synthesize_btf(SAMPLES[:1], images, SAMPLES, height=truth.height, method="transfer")


def test_auto_scores_the_hybrid_on_an_object():
    truth = _material()
    images = render(truth.height, truth.albedo, SAMPLES.float(), brdf=truth.brdf).images
    best, scores = btfsynth.select_method(
        images[:4],
        SAMPLES[:4],
        images[4:],
        SAMPLES[4:],
        candidates=btfsynth.OBJECT_CANDIDATES,
        height=truth.height,
        albedo=truth.albedo,
        rotate=False,
    )
    assert (
        "hybrid/template" in scores
        and "transfer/template" not in scores
        and all(math.isfinite(v) for v in scores.values())
    )
    assert scores["/".join(best)] == max(scores.values())


def _residual(truth, samples_images, targets, *, brdf=None):
    return _transfer(truth, samples_images, targets, brdf=brdf, method="residual")


def test_the_residual_reproduces_a_captured_sample_the_model_gets_wrong():
    truth = _material(specular=0.3)
    images = render(truth.height, truth.albedo, SAMPLES.float(), brdf=truth.brdf).images
    out = _residual(truth, images, SAMPLES[[1, 4]], brdf=Brdf())  # the recovery has no lobe
    torch.testing.assert_close(out, images[[1, 4]], atol=2e-3, rtol=0)


def test_the_residual_carries_what_every_sample_shows_the_model_misses():
    # every capture is the model plus 0.05 (an ambient term no lobe has): a target between the
    # samples gets 0.05 times the kriging's total weight there, wherever some sample sees the
    # point, whichever samples those are
    truth = _material()
    rendered = render(truth.height, truth.albedo, SAMPLES.float(), brdf=truth.brdf)
    model = rendered.images
    nugget = transfer.choose_nugget(transfer.samples(model + 0.05, rendered, SAMPLES))
    assert nugget == min(transfer.KRIGING_NUGGETS)  # a residual every sample shares: trust them
    between = SAMPLES[[0, 2]] * 0.5 + SAMPLES[[3, 5]] * 0.5
    out = _residual(truth, model + 0.05, between)
    made = render(truth.height, truth.albedo, between.float(), brdf=truth.brdf)
    among = geometry.config_distance(SAMPLES, SAMPLES)
    scale = transfer.KRIGING_SPACINGS * transfer.spacing(among)
    weights = transfer.kriging_weights(geometry.config_distance(between, SAMPLES), among, scale=scale, noise=nugget)
    total = weights.sum(1)
    assert (0.5 < total).all() and (total < 1.2).all(), total
    added = out - made.images
    torch.testing.assert_close(added.median(3).values.median(2).values[:, 0], 0.05 * total.float(), atol=1e-5, rtol=0)
    assert (added - 0.05 * total.float()[:, None, None, None]).abs().quantile(0.9) < 1e-5
    # farther from the samples (a grazing view none is near), less of it, by the same rule
    far = _configs([[85, 0, 85, 180]])
    lone = _residual(truth, model + 0.05, far)
    rendered = render(truth.height, truth.albedo, far.float(), brdf=truth.brdf).images
    fading = transfer.kriging_weights(geometry.config_distance(far, SAMPLES), among, scale=scale, noise=nugget).sum(1)
    assert fading < 0.5 * total.min()
    assert ((lone - rendered) - 0.05 * fading.float()).abs().quantile(0.9) < 1e-5


def test_kriging_weights_interpolate_and_fade():
    among = geometry.config_distance(SAMPLES, SAMPLES)
    scale = transfer.KRIGING_SPACINGS * transfer.spacing(among)
    # at a sample: that sample alone
    at = transfer.kriging_weights(among[[2, 4]], among, scale=scale)
    torch.testing.assert_close(at, torch.eye(6, dtype=at.dtype)[[2, 4]], atol=1e-6, rtol=0)
    # between two samples the weights are continuous and favour the nearer; far away they vanish
    a, b = SAMPLES[1], SAMPLES[5]
    path = torch.stack([a + (b - a) * t for t in torch.linspace(0.1, 0.9, 81, dtype=torch.float64)])
    w = transfer.kriging_weights(geometry.config_distance(path, SAMPLES), among, scale=scale)
    assert (w[1:] - w[:-1]).abs().max() < 0.05
    assert w[0, 1] > w[0, 5] and w[-1, 5] > w[-1, 1]
    far = transfer.kriging_weights(torch.full((1, 6), 4 * scale, dtype=torch.float64), among, scale=scale)
    assert far.abs().max() < 1e-2


def test_the_residual_moves_continuously_between_two_samples():
    # Continuous, not smooth everywhere: within EXACT_SCALE of a sample it turns to that sample
    # quickly. So the test: the largest step along the path shrinks as the path is sampled
    # finer (a jump would not), to the render's own steps away from the samples.
    truth = _material()
    images = render(truth.height, truth.albedo, SAMPLES.float(), brdf=Brdf(specular=0.4, roughness=0.2)).images
    a, b = SAMPLES[1], SAMPLES[5]

    def largest_step(count: int) -> float:
        path = torch.stack([a + (b - a) * t for t in torch.linspace(0, 1, count, dtype=torch.float64)])
        out = _residual(truth, images, path)
        return float((out[1:] - out[:-1]).abs().mean((1, 2, 3)).max())

    coarse, fine = largest_step(21), largest_step(401)
    assert fine < coarse / 5, (coarse, fine)


def test_the_hybrid_reproduces_a_captured_sample_and_lies_between_its_halves():
    truth = _material(specular=0.3)
    images = render(truth.height, truth.albedo, SAMPLES.float(), brdf=truth.brdf).images
    out = _transfer(truth, images, SAMPLES[[1, 4]], brdf=Brdf(), method="hybrid")  # no lobe in the recovery
    torch.testing.assert_close(out, images[[1, 4]], atol=2e-3, rtol=0)
    between = SAMPLES[[0, 2]] * 0.5 + SAMPLES[[3, 5]] * 0.5
    halves = [_transfer(truth, images, between, brdf=Brdf(), method=m) for m in ("transfer", "residual")]
    torch.testing.assert_close(_transfer(truth, images, between, brdf=Brdf(), method="hybrid"), sum(halves) / 2)


def test_the_nugget_follows_the_samples_noise():
    # Each sample's residual its own noise, shared by none: the largest nugget (predict 0).
    truth = _material()
    rendered = render(truth.height, truth.albedo, SAMPLES.float(), brdf=truth.brdf)
    noise = 0.05 * torch.randn(rendered.images.shape, generator=torch.Generator().manual_seed(0))
    assert transfer.choose_nugget(transfer.samples(rendered.images + noise, rendered, SAMPLES)) == max(
        transfer.KRIGING_NUGGETS
    )
    # Too few samples to leave one out: the default.
    two = transfer.samples(
        rendered.images[:2], rendered._replace(images=rendered.images[:2], hit=rendered.hit[:2]), SAMPLES[:2]
    )
    assert transfer.choose_nugget(two) == transfer.KRIGING_NOISE
