import itertools

import pytest
import torch

from btftorch import blockcopy
from btftorch.blockcopy import align_gray, block_copy, feature_priority, to_gray
from btftorch.errors import BtfInputError


def _noise(*shape, seed=0):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed))


def _texture(h, w, seed=0):
    """A smooth colour texture plus a little noise (no repeated blocks, no exact ties)."""
    base = torch.nn.functional.avg_pool2d(_noise(1, 3, h + 4, w + 4, seed=seed), 5, 1)[0]
    return base + 0.2 * _noise(3, h, w, seed=seed + 1)


def _grid(h, w):
    return torch.stack(torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij"))


def _check_copy(res, ref, sizes):
    """Every pixel filled, by a block of an allowed size, with the reference at its source."""
    _, h, w = res.output.shape
    assert res.source.shape == (2, h, w) and res.source.dtype == torch.int64
    assert res.block_size.shape == (h, w) and res.error.shape == (h, w)
    assert bool((res.source[0] >= 0).all() and (res.source[0] < ref.shape[1]).all())
    assert bool((res.source[1] >= 0).all() and (res.source[1] < ref.shape[2]).all())
    assert torch.equal(res.output, ref[:, res.source[0], res.source[1]])
    assert set(res.block_size.unique().tolist()) <= set(sizes)
    assert bool((res.error >= 0).all())


# ----------------------------------------------------------------------------- known answers


@pytest.mark.parametrize("radius", [0, 3, None])
@pytest.mark.parametrize("periodic", [False, True])
def test_template_equal_to_gray_reference_reproduces_it(radius, periodic):
    ref = _noise(3, 30, 36)
    res = block_copy(to_gray(ref), ref, block_sizes=(8, 4), search_radius=radius, periodic=periodic)
    assert torch.equal(res.output, ref)
    assert torch.equal(res.source, _grid(30, 36))
    assert float(res.error.max()) < 1e-6


@pytest.mark.parametrize("radius", [None, 9])
def test_shifted_periodic_reference_is_unshifted(radius):
    image = _noise(3, 32, 40, seed=3)
    ref = torch.roll(image, (5, -7), (1, 2))  # ref[q] = image[q - (5, -7)]
    res = block_copy(to_gray(image), ref, block_sizes=(8, 4), periodic=True, search_radius=radius)
    assert torch.equal(res.output, image)
    grid = _grid(32, 40)
    assert torch.equal(res.source[0], (grid[0] + 5) % 32)
    assert torch.equal(res.source[1], (grid[1] - 7) % 40)


def test_blocks_copy_reference_at_source_and_never_overwrite():
    ref = _texture(48, 56, seed=1)
    tmpl = to_gray(torch.roll(_texture(48, 56, seed=1), (2, -3), (1, 2))) * 1.5 + 0.1
    res = block_copy(tmpl, ref, block_sizes=(12, 6, 3), search_radius=5)
    _check_copy(res, ref, (12, 6, 3))
    # the first pixel served gets its whole block as one verbatim copy: nothing later
    # overwrites it
    p = int(blockcopy._ranks(feature_priority(tmpl)).argmax())
    py, px = p // 56, p % 56
    s = int(res.block_size[py, px])
    rows = slice(max(0, py - s // 2), py - s // 2 + s)
    cols = slice(max(0, px - s // 2), px - s // 2 + s)
    offset = res.source[:, rows, cols] - _grid(48, 56)[:, rows, cols]
    assert bool((offset == offset[:, :1, :1]).all())
    assert bool((res.block_size[rows, cols] == s).all())
    # and its error is the block's mean squared gray difference, template against reference
    src = res.source[:, rows, cols]
    residual = (tmpl[0, rows, cols] - res.gray[0][src[0], src[1]]).square().mean()
    assert float(res.error[py, px]) == pytest.approx(float(residual), rel=1e-4, abs=1e-7)


@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("ref_shape", [(37, 53), (45, 41), (24, 70)])
def test_odd_sizes_and_other_reference_sizes_are_filled(periodic, ref_shape):
    ref = _texture(*ref_shape, seed=2)
    tmpl = to_gray(_texture(37, 53, seed=5))
    for radius in (4, None):
        res = block_copy(tmpl, ref, block_sizes=(9, 4), search_radius=radius, periodic=periodic)
        assert res.output.shape == (3, 37, 53)
        _check_copy(res, ref, (9, 4))


def test_meanstd_alignment_undoes_affine_gray_changes():
    ref = _noise(3, 28, 34, seed=4)
    tmpl = to_gray(ref)
    changed = 0.4 * ref + 0.3  # every channel: gray becomes 0.4 g + 0.3
    res = block_copy(tmpl, changed, block_sizes=(8, 4), search_radius=3)
    assert torch.equal(res.source, _grid(28, 34)) and torch.equal(res.output, changed)
    # and matches like the original on an unrelated template
    other = to_gray(_texture(28, 34, seed=9))
    a = block_copy(other, ref, block_sizes=(8, 4), search_radius=4)
    b = block_copy(other, changed, block_sizes=(8, 4), search_radius=4)
    assert torch.equal(a.source, b.source) and torch.equal(a.block_size, b.block_size)
    torch.testing.assert_close(align_gray(to_gray(changed), other), align_gray(to_gray(ref), other))


def test_histogram_alignment_is_monotone_and_takes_the_template_histogram():
    g = _noise(1, 20, 25, seed=6)
    g[0, :3] = 0.5  # ties
    t = _noise(1, 17, 31, seed=7) ** 3
    a = align_gray(g, t, method="histogram")
    order = g.flatten().argsort()
    assert bool((a.flatten()[order].diff() >= 0).all())
    assert bool((a[0, :3] == a[0, 0]).all())
    assert float(a.min()) == float(t.min()) and float(a.max()) == float(t.max())
    # same size, distinct values: exactly the template's values
    t2 = _noise(1, 20, 25, seed=8)
    a2 = align_gray(_noise(1, 20, 25, seed=9), t2, method="histogram")
    assert torch.equal(a2.flatten().sort()[0], t2.flatten().sort()[0])
    # any increasing change of the reference aligns to the same gray: the same copy
    ref = _noise(1, 30, 30, seed=10) + 0.1
    tmpl = to_gray(_texture(30, 30, seed=11))
    r1 = block_copy(tmpl, ref, block_sizes=(6, 3), align="histogram", search_radius=4)
    r2 = block_copy(tmpl, ref.square() * 3, block_sizes=(6, 3), align="histogram", search_radius=4)
    assert torch.equal(r1.gray, r2.gray) and torch.equal(r1.source, r2.source)


@pytest.mark.parametrize("periodic", [False, True])
def test_search_radius_bounds_the_source_offset(periodic):
    ref = _texture(40, 44, seed=12)
    tmpl = to_gray(_texture(40, 44, seed=13))
    for radius in (0, 2, 5):
        res = block_copy(tmpl, ref, block_sizes=(8, 4), search_radius=radius, periodic=periodic)
        d = (res.source - _grid(40, 44)).abs()
        if periodic:
            d = torch.minimum(d, torch.tensor([40, 44])[:, None, None] - d)
        assert int(d.max()) <= radius
        if radius == 0:  # only the same place: the reference itself
            assert torch.equal(res.output, ref)
        if radius == 5:  # and the radius is used
            assert int(d.max()) == 5


def test_deterministic_and_independent_of_chunk():
    ref = _texture(36, 40, seed=14)
    tmpl = to_gray(_texture(36, 40, seed=15))
    a = block_copy(tmpl, ref, search_radius=4, block_sizes=(8, 4))
    b = block_copy(tmpl, ref, search_radius=4, block_sizes=(8, 4))
    c = block_copy(tmpl, ref, search_radius=4, block_sizes=(8, 4), chunk=3000)
    for x in (b, c):
        assert torch.equal(a.output, x.output) and torch.equal(a.source, x.source)
        assert torch.equal(a.block_size, x.block_size)
    torch.testing.assert_close(a.error, c.error)


def test_size_bias_and_hole_fraction_steer_the_sizes():
    ref = _texture(32, 32, seed=16)
    tmpl = to_gray(_texture(32, 32, seed=17))
    large = block_copy(tmpl, ref, block_sizes=(8, 4, 2), size_bias=1e9, hole_fraction=0.0)
    assert bool((large.block_size == 8).all())
    small = block_copy(tmpl, ref, block_sizes=(8, 4, 2), hole_fraction=1.0)
    assert bool((small.block_size == 2).all())
    # without bias smaller blocks fit better, so they win more pixels
    plain = block_copy(tmpl, ref, block_sizes=(8, 4, 2), size_bias=0.0, hole_fraction=0.0)
    assert int((plain.block_size == 8).sum()) < int((large.block_size == 8).sum())


# ----------------------------------------------------------------------------- building blocks


def _brute_match(t, g, p, s, radius, periodic, anchor):
    """Lowest mean squared difference of the block of side s centred at p, by brute force;
    the window is centred on p moved to where a block of side ``anchor`` fits."""
    (h, w), (hr, wr) = t.shape, g.shape
    u = torch.arange(s) - s // 2
    rows, cols = p[0] + u, p[1] + u
    if periodic:
        iy, ix = torch.ones(s, dtype=torch.bool), torch.ones(s, dtype=torch.bool)
    else:
        iy, ix = (rows >= 0) & (rows < h), (cols >= 0) & (cols < w)
    uy, ux = u[iy], u[ix]
    block = t[(rows % h)[iy][:, None], (cols % w)[ix][None]]
    best = float("inf")
    bmin = (-int(uy[0]), -int(ux[0])) if not periodic else (0, 0)
    bmax = (hr - 1 - int(uy[-1]), wr - 1 - int(ux[-1])) if not periodic else (hr - 1, wr - 1)
    amin = [min(anchor // 2, p[0]), min(anchor // 2, p[1])]  # where the clipped block fits
    amax = [hr - 1 - min(anchor - 1 - anchor // 2, h - 1 - p[0]), wr - 1 - min(anchor - 1 - anchor // 2, w - 1 - p[1])]
    c = [min(max(p[i], amin[i]), amax[i]) for i in (0, 1)]
    for by, bx in itertools.product(range(bmin[0], bmax[0] + 1), range(bmin[1], bmax[1] + 1)):
        if radius is not None:
            dy, dx = abs(by - p[0] % hr), abs(bx - p[1] % wr)
            if periodic:
                dy, dx = min(dy, hr - dy), min(dx, wr - dx)
            else:
                dy, dx = abs(by - c[0]), abs(bx - c[1])
            if max(dy, dx) > radius:
                continue
        other = g[((by + uy) % hr)[:, None], ((bx + ux) % wr)[None]]
        best = min(best, float((block - other).square().mean()))
    return best


@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("radius", [2, 7, None])
def test_matcher_agrees_with_brute_force(periodic, radius):
    t = _noise(19, 23, seed=18) - 0.5
    g = _noise(21, 17, seed=19) - 0.5
    sizes = (7, 4, 1)
    points = [(0, 0), (18, 22), (3, 20), (9, 11), (17, 1), (1, 12)]
    py = torch.tensor([p[0] for p in points])
    px = torch.tensor([p[1] for p in points])
    matcher = blockcopy._Matcher(t, g, sizes, radius, periodic, chunk=5000)
    cost, by, bx = matcher.match(py, px, sizes)
    for j, s in enumerate(sizes):
        for i, p in enumerate(points):
            want = _brute_match(t, g, p, s, radius, periodic, sizes[0])
            assert cost[j, i].item() == pytest.approx(want, abs=1e-5)
    # any subset of the sides gives the same matches
    for k in range(3):
        c1, y1, x1 = matcher.match(py, px, sizes[k : k + 1])
        torch.testing.assert_close(c1[0], cost[k])
        assert torch.equal(y1[0], by[k]) and torch.equal(x1[0], bx[k])


@pytest.mark.parametrize("sparse_limit", [0, 10**9])
@pytest.mark.parametrize("periodic", [False, True])
def test_candidates_are_the_priority_greedy_set(monkeypatch, sparse_limit, periodic):
    monkeypatch.setattr(blockcopy, "_SPARSE_LIMIT", sparse_limit)
    h, w, reach = 17, 22, 3
    ranks = blockcopy._ranks(_noise(h, w, seed=20))
    filled = _noise(h, w, seed=21) < 0.3
    got = blockcopy._candidates(ranks, filled, reach, periodic).tolist()
    taken = []
    for i in ranks.flatten().argsort(descending=True).tolist():
        if filled.flatten()[i]:
            continue
        ok = True
        for j in taken:
            dy, dx = abs(i // w - j // w), abs(i % w - j % w)
            if periodic:
                dy, dx = min(dy, h - dy), min(dx, w - dx)
            ok &= max(dy, dx) > reach
        if ok:
            taken.append(i)
    assert got == sorted(taken)


def test_priority_ties_go_in_raster_order():
    ranks = blockcopy._ranks(torch.tensor([[1.0, 2.0, 2.0], [0.0, 2.0, 1.0]]))
    assert ranks.tolist() == [[2.0, 5.0, 4.0], [0.0, 3.0, 1.0]]


# ----------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"template": torch.zeros(3, 16, 16)}, "template"),
        ({"reference": torch.zeros(16, 16)}, "reference"),
        ({"reference": torch.full((3, 16, 16), float("nan"))}, "reference"),
        ({"block_sizes": (32, 8)}, "block_sizes"),
        ({"block_sizes": (8, 4), "reference": torch.zeros(3, 7, 30)}, "block_sizes"),
        ({"block_sizes": ()}, "block_sizes"),
        ({"block_sizes": (4, 0)}, "block_sizes"),
        ({"align": "gamma"}, "align"),
        ({"size_bias": -1}, "size_bias"),
        ({"search_radius": -2}, "search_radius"),
        ({"search_radius": 2.5}, "search_radius"),
        ({"periodic": 1}, "periodic"),
        ({"hole_fraction": 2}, "hole_fraction"),
        ({"priority": torch.zeros(8, 8)}, "priority"),
        ({"chunk": 0}, "chunk"),
    ],
)
def test_bad_inputs_raise_naming_the_parameter(kwargs, name):
    args = {"template": torch.zeros(1, 16, 16), "reference": torch.zeros(3, 16, 16), "block_sizes": (8, 4)}
    args.update(kwargs)
    with pytest.raises(BtfInputError, match=name):
        block_copy(args.pop("template"), args.pop("reference"), **args)
    with pytest.raises(BtfInputError, match="align"):
        align_gray(torch.zeros(4, 4), torch.zeros(4, 4), method="equalize")


def _overlap(p, s, q, t, n, periodic):
    """Whether blocks of sides s, t centred at p, q overlap along an axis of length n."""
    a = {(p - s // 2 + k) % n if periodic else p - s // 2 + k for k in range(s)}
    b = {(q - t // 2 + k) % n if periodic else q - t // 2 + k for k in range(t)}
    return bool(a & b)


@pytest.mark.parametrize("periodic", [False, True])
def test_resolve_takes_the_priority_greedy_blocks_of_their_own_size(periodic):
    h, w, foot = 23, 19, 4
    ranks = blockcopy._ranks(_noise(h, w, seed=22))
    cand = blockcopy._candidates(ranks, torch.zeros(h, w, dtype=torch.bool), foot - 1, periodic)
    s = torch.tensor([8, 4, 2, 3, 7])[torch.randint(5, (cand.numel(),), generator=torch.Generator().manual_seed(23))]
    rank = ranks.flatten()[cand]
    got = blockcopy._resolve(cand, s, rank, foot, (h, w), periodic)
    taken = []
    for i in rank.argsort(descending=True).tolist():
        y, x = divmod(int(cand[i]), w)
        if not any(
            _overlap(y, int(s[i]), yj, sj, h, periodic) and _overlap(x, int(s[i]), xj, sj, w, periodic)
            for yj, xj, sj in taken
        ):
            taken.append((y, x, int(s[i])))
    want = {(y * w + x) for y, x, _ in taken}
    assert set(cand[got].tolist()) == want
    assert 0 < got.sum() < cand.numel()
