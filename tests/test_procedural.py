"""Procedural materials: each test checks a property with a known answer."""

from __future__ import annotations

import pytest
import torch

from btftorch import procedural as P
from btftorch.errors import BtfInputError

SIZE = (48, 80)  # not powers of two, not square
FAMILY_NAMES = ("bumps", "stones", "weave", "grooves", "cracks")


def _seam_ratios(h: torch.Tensor) -> tuple[float, float]:
    """The jumps across the wrap seams (|h[:, 0] - h[:, -1]| and |h[0] - h[-1]|) against the
    interior neighbour differences: (90th percentile of the seam over the 99.5th
    percentile of the interior, seam max over interior max).

    In a periodic map the seam is just one more line of neighbour differences, so its
    largest jump exceeds the interior 99.5th percentile by chance most of the time (it is
    the max of ~250 draws); its 90th percentile does not, nor does its max go far beyond
    the interior max. A broken seam fails both by far.
    """
    interior = torch.cat([(h[:, 1:] - h[:, :-1]).abs().flatten(), (h[1:, :] - h[:-1, :]).abs().flatten()]).double()
    seam = torch.cat([(h[:, 0] - h[:, -1]).abs(), (h[0, :] - h[-1, :]).abs()]).double()
    return (
        float(torch.quantile(seam, 0.9) / torch.quantile(interior, 0.995)),
        float(seam.max() / interior.max()),
    )


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    # The maps here are tiny: intra-op threads only add overhead, which on a busy
    # two-core machine made this module 3x slower. Restored afterwards.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def maps():
    return {f: P.make_height(f, SIZE, seed=7) for f in FAMILY_NAMES}


def test_families_registered():
    assert set(P.FAMILIES) == set(FAMILY_NAMES)
    for name, func in P.FAMILIES.items():
        assert callable(func), name


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_height_basic(maps, family):
    h = maps[family]
    assert h.dtype == torch.float32
    assert tuple(h.shape) == SIZE
    assert bool(torch.isfinite(h).all())
    assert abs(float(h.double().mean())) < 1e-5
    default_amp = P.FAMILIES[family].__kwdefaults__["amplitude"]
    assert float(h.max() - h.min()) == pytest.approx(default_amp, rel=1e-5)  # peak-to-peak


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_amplitude_is_peak_to_peak(family):
    h = P.make_height(family, (40, 56), seed=1, amplitude=2.5)
    assert float(h.max() - h.min()) == pytest.approx(2.5, rel=1e-5)


@pytest.mark.parametrize("family", FAMILY_NAMES)
@pytest.mark.parametrize("seed", [7, 8])
def test_periodic_seam(family, seed):
    h = P.make_height(family, SIZE, seed=seed)
    typical, worst = _seam_ratios(h)
    assert typical <= 1.0
    assert worst <= 1.25
    # the same holds for the map rolled by half: the seam is not a special place
    typical, worst = _seam_ratios(torch.roll(h, (SIZE[0] // 2, SIZE[1] // 2), (0, 1)))
    assert typical <= 1.0 and worst <= 1.25


def test_seam_check_detects_a_non_periodic_map():
    # A crop of a larger periodic map does not tile: the check must see its seam.
    for family in ("bumps", "stones"):
        big = P.make_height(family, (96, 160), seed=3)
        typical, worst = _seam_ratios(big[:48, :80])
        assert typical > 1.2 and worst > 1.5, family


@pytest.mark.parametrize("family", ["weave", "grooves"])
def test_exact_tiling(family):
    # weave and grooves repeat bit for bit: a map twice the size is the map tiled 2 x 2
    # (same seed: the per-thread and per-groove draws are the same when the counts are).
    kw = {"variation": 0.0} if family == "weave" else {"depth_spread": 0.0, "roughness": 0.0}
    h = P.make_height(family, (32, 64), seed=0, period=16.0, **kw)
    h2 = P.make_height(family, (64, 128), seed=0, period=16.0, **kw)
    assert torch.allclose(h2, h.repeat(2, 2), atol=1e-5)


def test_size_int_and_odd_sizes():
    assert tuple(P.make_height("stones", 37, seed=0).shape) == (37, 37)
    for family in FAMILY_NAMES:
        h = P.make_height(family, (29, 51), seed=2)
        assert tuple(h.shape) == (29, 51) and bool(torch.isfinite(h).all())


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_deterministic_by_seed(family):
    a = P.make_height(family, SIZE, seed=11)
    b = P.make_height(family, SIZE, seed=11)
    c = P.make_height(family, SIZE, seed=12)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_no_global_rng_use():
    torch.manual_seed(123)
    before = torch.rand(3)
    torch.manual_seed(123)
    for family in FAMILY_NAMES:
        P.make_height(family, SIZE, seed=1)
    P.add_noise(torch.full((1, 3, 8, 8), 0.5), sigma=0.1, seed=0)
    assert torch.equal(torch.rand(3), before)


def test_grooves_anisotropic():
    h = P.grooves((64, 96), seed=0, angle_deg=0.0)
    dx = (torch.roll(h, -1, 1) - h).abs().mean()
    dy = (torch.roll(h, -1, 0) - h).abs().mean()
    assert float(dx) > 5.0 * float(dy)
    h90 = P.grooves((64, 96), seed=0, angle_deg=90.0)
    dx = (torch.roll(h90, -1, 1) - h90).abs().mean()
    dy = (torch.roll(h90, -1, 0) - h90).abs().mean()
    assert float(dy) > 5.0 * float(dx)


def test_grooves_wave_vector_integer_and_counted():
    mx, my, period, angle = P.grooves_wave_vector((64, 96), period=16.0, angle_deg=0.0)
    assert (mx, my, period, angle) == (6, 0, 16.0, 0.0)
    mx, my, period, angle = P.grooves_wave_vector((64, 64), period=16.0, angle_deg=45.0)
    assert (mx, my) == (3, 3) and angle == pytest.approx(45.0)
    # six grooves across the width at angle 0: six minima along a row
    h = P.grooves((64, 96), seed=0, depth_spread=0.0, roughness=0.0)
    row = h[10]
    minima = (row < torch.roll(row, 1)) & (row <= torch.roll(row, -1))
    assert int(minima.sum()) == 6


def test_stones_steeper_than_bumps():
    def max_slope(h):
        return float(torch.maximum((torch.roll(h, -1, 1) - h).abs(), (torch.roll(h, -1, 0) - h).abs()).max())

    s = P.stones(SIZE, seed=0, amplitude=4.0)
    b = P.bumps(SIZE, seed=0, amplitude=4.0)
    assert max_slope(s) > 2.0 * max_slope(b)


def test_stone_labels_match_and_are_cells():
    h, labels = P.stones(SIZE, seed=4, return_labels=True)
    assert labels.dtype == torch.int64 and tuple(labels.shape) == SIZE
    assert torch.equal(labels, P.stone_labels(SIZE, seed=4))
    # round(48/32) x round(80/32) = 2 x 2 stones, all present
    assert set(labels.unique().tolist()) == {0, 1, 2, 3}
    # the highest texel of each stone is well above the mortar (the minimum)
    for k in range(4):
        assert float(h[labels == k].max() - h.min()) > 2.0


def test_weave_thread_count_even():
    # 80 / 16 = 5 threads would not tile a plain weave: 4 or 6 are used. At pitch 20 the
    # map repeats every 40 texels along x.
    h = P.weave((48, 80), seed=0, period=16.0, variation=0.0)
    assert torch.allclose(h[:, :40], h[:, 40:], atol=1e-5)


def test_cracks_mostly_flat_with_deep_narrow_cracks():
    h = P.cracks((96, 96), seed=0, amplitude=4.0)
    med = h.median()
    deep = h < med - 1.0
    assert 0.005 < float(deep.double().mean()) < 0.15  # narrow
    assert float((h - med).abs().lt(0.3).double().mean()) > 0.7  # mostly flat


def test_unknown_family_raises():
    with pytest.raises(BtfInputError, match="marble") as info:
        P.make_height("marble", SIZE, seed=0)
    assert "stones" in str(info.value)
    with pytest.raises(BtfInputError, match="wiggle"):
        P.make_height("bumps", SIZE, seed=0, wiggle=1.0)


def test_bad_parameters_raise():
    with pytest.raises(BtfInputError, match="amplitude"):
        P.bumps(SIZE, seed=0, amplitude=-1.0)
    with pytest.raises(BtfInputError, match="size"):
        P.bumps((0, 5), seed=0)


def test_albedo_uniform():
    a = P.albedo_uniform(SIZE, color=(0.2, 0.4, 0.6))
    assert a.dtype == torch.float32 and tuple(a.shape) == (3, *SIZE)
    assert torch.allclose(a[:, 5, 7], torch.tensor([0.2, 0.4, 0.6]))
    assert float(a.std(dim=(1, 2)).max()) == 0.0


def test_albedo_per_feature_constant_inside_labels():
    labels = P.stone_labels((64, 64), seed=1, cell_size=16.0)
    a = P.albedo_per_feature(labels, seed=0)
    assert a.dtype == torch.float32 and tuple(a.shape) == (3, 64, 64)
    assert float(a.min()) > 0.0 and float(a.max()) <= 1.0
    n = int(labels.max()) + 1
    means = torch.stack([a[:, labels == k].mean(1) for k in range(n)])
    within = torch.stack([a[:, labels == k].std(1) for k in range(n)]).mean()
    between = means.std(0).mean()
    assert float(within) < 0.25 * float(between)
    assert torch.equal(a, P.albedo_per_feature(labels, seed=0))


def test_albedo_from_height_follows_height():
    h = P.bumps(SIZE, seed=0)
    a = P.albedo_from_height(h)
    assert a.dtype == torch.float32 and tuple(a.shape) == (3, *SIZE)
    assert float(a.min()) > 0.0 and float(a.max()) <= 1.0
    lo, hi = torch.unravel_index(h.argmin(), SIZE), torch.unravel_index(h.argmax(), SIZE)
    assert torch.allclose(a[:, lo[0], lo[1]], torch.tensor([0.25, 0.2, 0.15]), atol=1e-6)
    assert torch.allclose(a[:, hi[0], hi[1]], torch.tensor([0.8, 0.75, 0.7]), atol=1e-6)
    corr = torch.corrcoef(torch.stack([h.flatten(), a[0].flatten()]))[0, 1]
    assert float(corr) > 0.9


def test_make_albedo_dispatch():
    h = P.stones(SIZE, seed=0)
    for kind in ("uniform", "per_feature", "height"):
        a = P.make_albedo(kind, h, seed=0)
        assert a.dtype == torch.float32 and tuple(a.shape) == (3, *SIZE)
        assert float(a.min()) > 0.0 and float(a.max()) <= 1.0
    labels = torch.zeros(SIZE, dtype=torch.int64)
    labels[:, 40:] = 1
    a = P.make_albedo("per_feature", h, seed=0, labels=labels, noise=0.0)
    assert float(a[:, :, :40].std(dim=(1, 2)).max()) == 0.0
    with pytest.raises(BtfInputError, match="chalk") as info:
        P.make_albedo("chalk", h, seed=0)
    assert "per_feature" in str(info.value)


def test_add_noise():
    img = torch.full((2, 3, 64, 64), 0.5)
    a = P.add_noise(img, sigma=0.05, seed=3)
    assert a.dtype == img.dtype and a.shape == img.shape
    assert torch.equal(a, P.add_noise(img, sigma=0.05, seed=3))
    assert not torch.equal(a, P.add_noise(img, sigma=0.05, seed=4))
    assert float((a - img).std()) == pytest.approx(0.05, rel=0.03)
    assert float((a - img).mean()) == pytest.approx(0.0, abs=0.002)
    assert torch.equal(img, torch.full_like(img, 0.5))  # input untouched
    dark = P.add_noise(torch.zeros(1, 1, 32, 32), sigma=0.1, seed=0)
    assert float(dark.min()) == 0.0
    assert 0.4 < float((dark == 0).double().mean()) < 0.6  # half of the noise clamped
