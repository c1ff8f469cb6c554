"""Height-map synthesis: each test checks a property with a known answer."""

from __future__ import annotations

import pytest
import torch

from btftorch import heightsynth as HS
from btftorch import heightsynth_sampler as sampler
from btftorch.errors import BtfInputError
from btftorch.metrics import copy_offsets, copy_regions, nearest_patches
from btftorch.procedural import make_height

# 96 x 96 from 64 x 64: the finest level uses the k-coherence candidates, the coarser ones
# the exhaustive search (small grids), so both paths of the fast method run.
EX_SIZE, OUT_SIZE = 64, 96


@pytest.fixture(scope="module")
def stones():
    return make_height("stones", EX_SIZE, seed=0)


@pytest.fixture(scope="module")
def fast(stones):
    return sampler.synthesize_height(stones, OUT_SIZE, seed=0)


def _seam_ratio(h: torch.Tensor) -> float:
    """Mean jump across the wrap seams over the mean interior neighbour difference: about 1
    for a map that tiles, far above 1 where the opposite edges are unrelated."""
    interior = torch.cat([(h[:, 1:] - h[:, :-1]).abs().flatten(), (h[1:] - h[:-1]).abs().flatten()])
    seam = torch.cat([(h[:, 0] - h[:, -1]).abs(), (h[0] - h[-1]).abs()])
    return float(seam.mean() / interior.mean())


# ----------------------------------------------------------------------------- values


@pytest.mark.parametrize("method", sampler.METHODS)
def test_values_are_copied_from_the_source(stones, method):
    res = sampler.synthesize_height(stones, (40, 48), method=method, seed=3)
    assert res.height.dtype == torch.float32 and res.source.dtype == torch.int64
    assert tuple(res.height.shape) == (40, 48) and tuple(res.source.shape) == (2, 40, 48)
    assert bool((res.source[0] >= 0).all() and (res.source[0] < EX_SIZE).all())
    assert bool((res.source[1] >= 0).all() and (res.source[1] < EX_SIZE).all())
    assert torch.equal(res.height, stones[res.source[0], res.source[1]])
    assert bool(torch.isin(res.height, stones).all())
    assert res.extra is None


def test_seed_determines_the_output(stones, fast):
    again = sampler.synthesize_height(stones, OUT_SIZE, seed=0)
    assert torch.equal(again.source, fast.source) and torch.equal(again.height, fast.height)
    other = sampler.synthesize_height(stones, OUT_SIZE, seed=1)
    assert (other.source != fast.source).any(0).double().mean() > 0.5


def test_no_verbatim_copy(stones, fast):
    # the synthesis' own copies (offsets of its source map, modulo the periodic exemplar)
    fig = copy_regions(copy_offsets(fast.source, period=tuple(stones.shape)), exemplar_area=stones.numel(), large=0.1)
    assert fig["largest_copy"] < 0.2 and fig["large_copy_share"] < 0.5


def test_fast_is_as_coherent_as_exhaustive(stones, fast):
    ref = sampler.synthesize_height(stones, OUT_SIZE, method="exhaustive", seed=0)
    coh_fast = float(nearest_patches(fast.height, stones).output_dist.mean())
    coh_ref = float(nearest_patches(ref.height, stones).output_dist.mean())
    assert coh_fast <= 1.25 * coh_ref
    # and far from no structure: shuffled texels score about 1
    assert coh_fast < 0.3


@pytest.mark.parametrize("search", ["all", "candidates"])
def test_epsilon_rule(search):
    # squared distances 1, 1.05, 1.2, 3 from the query: with epsilon 0.1 only the first two
    # qualify, and the draw is uniform between them
    ex = torch.tensor([[1.0, 0.0], [0.0, 1.05**0.5], [1.2**0.5, 0.0], [0.0, 3.0**0.5]])
    a = torch.zeros(4000, 2)
    gen = torch.Generator().manual_seed(0)
    if search == "all":
        got = sampler._search_all(a, ex, ex.square().sum(1), 0.1, gen)
    else:
        cand = torch.tensor([3, 2, 1, 0]).expand(4000, 4)
        got = sampler._search_candidates(a, ex, cand, torch.ones(4000, 4, dtype=torch.bool), 0.1, gen)
    count = torch.bincount(got, minlength=4)
    assert count[2] == 0 and count[3] == 0
    assert abs(int(count[0]) - 2000) < 200


def test_coherence_sets_find_exact_repeats():
    # an exemplar that is itself a 2 x 2 tiling: every texel has exact copies 16 texels away,
    # outside the exclusion radius, which the propagation search must find
    tile = make_height("bumps", 16, seed=0)
    ex = tile.repeat(2, 2)
    offs, weights = sampler._window(5, 5 / 3, 1, ex.device)
    vec, _ = sampler._exemplar_vectors(ex[None], offs, 1, weights, None)
    sets = sampler._coherence_sets(vec, 3, (32, 32), 2, None, torch.Generator().manual_seed(0), 1 << 20)
    assert torch.equal(sets[:, 0], torch.arange(32 * 32))
    d = (vec[sets[:, 1]] - vec).square().sum(1)
    assert (d < 1e-10).double().mean() > 0.95
    dy = (sets[:, 1:] // 32 - torch.arange(1024)[:, None] // 32).abs()
    dx = (sets[:, 1:] % 32 - torch.arange(1024)[:, None] % 32).abs()
    near = (torch.minimum(dy, 32 - dy) <= 2) & (torch.minimum(dx, 32 - dx) <= 2)
    assert not bool(near.any())


# ----------------------------------------------------------------------------- tiling and sizes


def test_periodic_output_tiles(stones, fast):
    assert 0.5 < _seam_ratio(fast.height) < 1.5
    # the control: the same synthesis without wrapping has unrelated opposite edges
    loose = sampler.synthesize_height(stones, OUT_SIZE, periodic=False, seed=0)
    assert _seam_ratio(loose.height) > 2.0
    assert torch.equal(loose.height, stones[loose.source[0], loose.source[1]])


@pytest.mark.parametrize("size, periodic", [((37, 53), True), ((37, 53), False), ((1, 7), True), ((5, 1), False)])
def test_any_size(stones, size, periodic):
    res = sampler.synthesize_height(stones, size, periodic=periodic, seed=2)
    assert tuple(res.height.shape) == size and tuple(res.source.shape) == (2, *size)
    assert torch.equal(res.height, stones[res.source[0], res.source[1]])


def test_odd_size_tiles(stones):
    res = sampler.synthesize_height(stones, (37, 53), seed=4)
    assert 0.5 < _seam_ratio(res.height) < 1.5


# ----------------------------------------------------------------------------- extra channels


def test_extra_channels_copied_from_the_same_source(stones):
    extra = torch.stack((stones.square(), torch.sin(3 * stones), torch.ones_like(stones)))
    res = sampler.synthesize_height(stones, (40, 56), extra=extra, seed=5)
    assert tuple(res.extra.shape) == (3, 40, 56) and res.extra.dtype == torch.float32
    assert torch.equal(res.extra, extra[:, res.source[0], res.source[1]])
    # the joint copy keeps the exemplar's texel-wise relation of height and channels
    assert torch.equal(res.extra[0], res.height.square())
    assert torch.equal(res.extra[1], torch.sin(3 * res.height))


def test_extra_weight_steers_the_match():
    # the height is a blank with faint noise; the extra channel alone holds the structure,
    # so only a weighted extra channel makes the synthesis copy its patches coherently
    gen = torch.Generator().manual_seed(0)
    height = 1e-3 * torch.randn(48, 48, generator=gen)
    extra = make_height("stones", 48, seed=2)[None]
    weighted = sampler.synthesize_height(height, 64, extra=extra, extra_weight=10.0, seed=0)
    ignored = sampler.synthesize_height(height, 64, extra=extra, extra_weight=0.0, seed=0)
    coh_w = float(nearest_patches(weighted.extra, extra).output_dist.mean())
    coh_0 = float(nearest_patches(ignored.extra, extra).output_dist.mean())
    assert coh_w < 0.5 * coh_0


# ----------------------------------------------------------------------------- failure check


def test_check_synthesis_flags_garbage(stones, fast):
    assert HS.check_synthesis(fast.height, stones) is None
    gen = torch.Generator().manual_seed(1)
    garbage = fast.height.flatten()[torch.randperm(fast.height.numel(), generator=gen)]
    msg = HS.check_synthesis(garbage.reshape(fast.height.shape), stones)
    assert msg is not None and "patch distance" in msg


def test_check_synthesis_flags_broken_structure():
    # grooves run along the columns; bands of 8 rows shifted sideways at random keep every
    # patch plausible but break the grooves' continuity: only the autocorrelation sees it
    ex = make_height("grooves", 64, seed=0)
    tiled = ex.repeat(2, 2)
    gen = torch.Generator().manual_seed(0)
    shifts = torch.randint(16, (16,), generator=gen).tolist()
    broken = torch.cat([torch.roll(tiled[8 * i : 8 * i + 8], s, dims=1) for i, s in enumerate(shifts)])
    assert HS.check_synthesis(tiled, ex) is None
    msg = HS.check_synthesis(broken, ex)
    assert msg is not None and "autocorrelation distance" in msg


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(exemplar=torch.randn(4, 30), size=16), "patch"),
        (dict(exemplar=torch.full((32, 32), 2.5), size=16), "constant"),
        (
            dict(
                exemplar=torch.randn(32, 32).index_put_((torch.tensor(3), torch.tensor(4)), torch.tensor(float("nan"))),
                size=16,
            ),
            "NaN",
        ),
        (
            dict(
                exemplar=torch.randn(32, 32).index_put_((torch.tensor(0), torch.tensor(0)), torch.tensor(float("inf"))),
                size=16,
            ),
            "Inf",
        ),
        (dict(exemplar=torch.randn(3, 32, 32), size=16), "exemplar"),
        (dict(size=0), "size"),
        (dict(size=(16,)), "size"),
        (dict(size=(16, 2.5)), "size"),
        (dict(patch=4), "patch"),
        (dict(patch=1), "patch"),
        (dict(epsilon=-0.1), "epsilon"),
        (dict(levels=0), "levels"),
        (dict(passes=0), "passes"),
        (dict(candidates=0), "candidates"),
        (dict(jitter=float("nan")), "jitter"),
        (dict(method="fastest"), "method"),
        (dict(extra=torch.rand(3, 16, 16)), "extra"),
        (dict(extra=torch.rand(16, 16)), "extra"),
        (dict(seed=1.5), "seed"),
    ],
)
def test_bad_input(kwargs, key):
    args = dict(exemplar=torch.randn(32, 32, generator=torch.Generator().manual_seed(0)), size=16)
    args.update(kwargs)
    with pytest.raises(BtfInputError, match=key):
        sampler.synthesize_height(args.pop("exemplar"), args.pop("size"), **args)
