"""Texture statistics of btftorch.metrics: each test checks a figure with a known answer, on
controls: identical textures, a 2 x 2 tiling (a verbatim copy), shuffled texels (no
structure), analytic shifts and cosines."""

from __future__ import annotations

import math

import pytest
import torch

from btftorch import metrics as M
from btftorch.errors import BtfInputError
from btftorch.procedural import make_height


@pytest.fixture(scope="module")
def stones():
    return make_height("stones", 64, seed=0)


def _shuffled(x: torch.Tensor, seed: int = 0) -> torch.Tensor:
    perm = torch.randperm(x.numel(), generator=torch.Generator().manual_seed(seed))
    return x.flatten()[perm].reshape(x.shape)


# ----------------------------------------------------------------------------- histogram


def test_histogram_shift_is_the_shift(stones):
    # W1 between a distribution and its translate is the translation, whatever the sizes
    assert M.histogram_wasserstein(stones, stones.repeat(2, 3) + 0.375) == pytest.approx(0.375, abs=1e-6)
    assert M.histogram_wasserstein(stones - 1.5, stones) == pytest.approx(1.5, abs=1e-6)


def test_histogram_analytic_two_point():
    # half the mass at 0 in both; the other half sits at 1 against 3: W1 = 0.5 * 2
    a = torch.tensor([[0.0, 1.0], [0.0, 1.0]])
    b = torch.tensor([[0.0, 3.0, 0.0], [3.0, 0.0, 3.0]])
    assert M.histogram_wasserstein(a, b) == pytest.approx(1.0, abs=1e-12)


def test_histogram_channels_averaged():
    a = torch.zeros(2, 4, 4)
    b = torch.stack((torch.full((4, 4), 1.0), torch.full((4, 4), 3.0)))
    assert M.histogram_wasserstein(a, b) == pytest.approx(2.0)


# ----------------------------------------------------------------------------- spectrum


def test_spectrum_peak_of_a_cosine():
    # 0.125 cycles per texel along x: all the power sits in ring ceil(0.125 * 2 * 16) - 1 = 3
    h, w = 48, 64
    x = torch.cos(2 * math.pi * torch.arange(float(w)) / 8).expand(h, w)
    logp, count = M.radial_log_spectrum(x, bins=16)
    assert int(torch.where(count > 0, logp[0], -torch.inf).argmax()) == 3
    # Parseval: the power's mean over all H W frequencies is the variance, 1/2, and it all
    # lies in that ring, so the ring's mean power is (H W / 2) / (texels in the ring)
    assert float(10 ** logp[0, 3]) == pytest.approx(0.5 * h * w / int(count[3]), rel=1e-5)


def test_spectrum_controls(stones):
    assert M.spectrum_distance(stones, stones) == 0.0
    assert M.spectrum_distance(stones, stones.repeat(2, 2)) < 0.05  # a copy, 4x the area
    assert M.spectrum_distance(stones, _shuffled(stones)) > 1.0  # white against red


def test_spectrum_scale_is_log_power():
    # doubling the amplitude multiplies the power by 4: log10(4) in every ring (white noise:
    # no ring is near the floor, where both would sit on it)
    x = torch.randn(32, 32, generator=torch.Generator().manual_seed(1))
    assert M.spectrum_distance(x, 2 * x, bins=8) == pytest.approx(math.log10(4), abs=1e-6)
    # a smooth texture's empty high rings sit on the floor, 1e-6 of the variance, on both sides
    b = make_height("bumps", 32, seed=1)
    assert M.spectrum_distance(b, 2 * b, bins=8) < math.log10(4)


# ----------------------------------------------------------------------------- autocorrelation


def test_autocorrelation_of_a_cosine_is_a_cosine():
    x = torch.cos(2 * math.pi * torch.arange(40.0) / 8)[None, :].expand(24, 40)
    r = M.autocorrelation(x, lag=5)[0]
    lags = torch.arange(-5, 6, dtype=torch.float64)
    expected = torch.cos(2 * math.pi * lags / 8)[None, :].expand(11, 11)
    assert torch.allclose(r, expected, atol=1e-9)


def test_autocorrelation_controls(stones):
    assert M.autocorrelation_distance(stones, stones.repeat(2, 2), lag=8) < 1e-9
    other = make_height("stones", 96, seed=1)
    same_family = M.autocorrelation_distance(stones, other, lag=8)
    assert M.autocorrelation_distance(stones, _shuffled(stones), lag=8) > 2 * same_family


def test_autocorrelation_lag_too_large(stones):
    with pytest.raises(BtfInputError, match="lag"):
        M.autocorrelation(stones, lag=32)


# ----------------------------------------------------------------------------- patches


def test_nearest_patches_finds_a_crop(stones):
    nn = M.nearest_patches(stones[10:40, 5:45], stones, patch=5)
    assert nn.source.shape == (2, 26, 36)
    grid = torch.stack(torch.meshgrid(torch.arange(26), torch.arange(36), indexing="ij"))
    expected = grid + torch.tensor([10, 5]).view(2, 1, 1)
    assert (nn.source == expected).double().mean() > 0.99
    assert float(nn.output_dist.max()) < 1e-2


def test_coherence_controls(stones):
    tiled = M.texture_metrics(stones.repeat(2, 2), stones, patch=5, lag=8)
    same = M.texture_metrics(stones, stones, patch=5, lag=8)
    shuffled = M.texture_metrics(_shuffled(stones).repeat(2, 2), stones, patch=5, lag=8)
    assert same["coherence"] < 1e-2 and same["completeness"] < 1e-2
    assert same["hist_w1"] == 0.0 and same["spectrum_dist"] == 0.0 and same["autocorr_dist"] == 0.0
    assert tiled["completeness"] < 1e-2  # every exemplar patch is in the tiling
    assert shuffled["coherence"] > 0.5 and shuffled["coherence"] > 20 * tiled["coherence"]
    assert shuffled["completeness"] > 0.5


def test_coherence_is_in_exemplar_std_units(stones):
    # scaling both textures changes nothing: patches are divided by the exemplar's std
    a = M.nearest_patches(_shuffled(stones, 3), stones, patch=5).output_dist.mean()
    b = M.nearest_patches(10 * _shuffled(stones, 3), 10 * stones, patch=5).output_dist.mean()
    assert float(a) == pytest.approx(float(b), rel=1e-4)


# ----------------------------------------------------------------------------- verbatim copies


def test_tiled_exemplar_is_a_verbatim_copy(stones):
    m = M.texture_metrics(stones.repeat(2, 2), stones, patch=5, lag=8, large=0.25)
    # each quadrant copies the whole exemplar but for the patches across its seams
    assert m["largest_copy"] == pytest.approx((60 / 64) ** 2, abs=0.03)
    assert m["large_copy_share"] > 0.9


def test_shuffled_has_no_copy(stones):
    m = M.texture_metrics(_shuffled(stones), stones, patch=5, lag=8)
    assert m["largest_copy"] < 0.01 and m["large_copy_share"] == 0.0


def test_constant_regions_known_labels():
    checker = (torch.arange(6)[:, None] + torch.arange(5)[None, :]) % 2
    # 4-connectivity: diagonal neighbours are not connected, so every texel is alone
    assert torch.equal(M.constant_regions(checker[None]), torch.arange(30).reshape(6, 5))
    # a one-texel-wide snake through a 9 x 9 field: one region, 41 texels
    snake = torch.zeros(9, 9, dtype=torch.long)
    snake[0::2, :] = 1
    snake[1::4, -1] = 1
    snake[3::4, 0] = 1
    lab = M.constant_regions(snake[None])
    size = torch.bincount(lab.flatten())
    assert int(size.max()) == 5 * 9 + 4 and int(lab[8, 8]) == 0


def test_copy_regions_known_areas():
    off = torch.zeros(2, 10, 10, dtype=torch.long)
    off[0, :, 5:] = torch.arange(1, 51).reshape(10, 5)  # right half: all different
    fig = M.copy_regions(off, exemplar_area=100, large=0.3)
    assert fig == {"largest_copy": 0.5, "large_copy_share": 0.5}


def test_copy_offsets_wrap_with_period():
    # a copy that runs across the exemplar's right edge: one offset modulo the period
    cols = (torch.arange(6) + 3) % 5
    src = torch.stack((torch.zeros(2, 6, dtype=torch.long), cols.expand(2, 6)))
    assert M.copy_offsets(src, period=(5, 5))[1].unique().tolist() == [3]
    assert len(M.copy_offsets(src)[1].unique()) == 2


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "call, key",
    [
        (lambda x: M.histogram_wasserstein(x, torch.zeros(2, 4, 4)), "channels"),
        (lambda x: M.spectrum_distance(x, x.clone().fill_(float("nan"))), "NaN"),
        (lambda x: M.nearest_patches(x[:4, :4], x, patch=5), "patch"),
        (lambda x: M.texture_metrics(x, x.flatten()), "exemplar"),
        (lambda x: M.copy_regions(torch.zeros(2, 3, 3, dtype=torch.long), exemplar_area=0), "exemplar_area"),
        (lambda x: M.radial_log_spectrum(x, bins=0), "bins"),
    ],
)
def test_bad_input(stones, call, key):
    with pytest.raises(BtfInputError, match=key):
        call(stones)
