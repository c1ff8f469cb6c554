"""Tests of btftorch.geometry: direction sets, pairs, configuration distances."""

from __future__ import annotations

import math

import pytest
import torch

from btftorch.conventions import angles
from btftorch.geometry import (
    TWO_PI,
    all_pairs,
    config_directions,
    config_distance,
    dist_iso,
    mirror_configs,
    rotate_configs,
    ubo81,
)

F64 = torch.float64


def random_configs(n, seed, theta_max=math.radians(85)):
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(n, 2, generator=g, dtype=F64) * theta_max
    p = torch.rand(n, 2, generator=g, dtype=F64) * TWO_PI
    return torch.stack((t[:, 0], p[:, 0], t[:, 1], p[:, 1]), dim=1)


def same_directions(a, b, atol=1e-9):
    la, va = config_directions(a)
    lb, vb = config_directions(b)
    return bool(((la - lb).abs().max() < atol) and ((va - vb).abs().max() < atol))


# ----------------------------------------------------------------------------- sets and pairs


def test_ubo81_radians():
    d = ubo81()
    assert d.shape == (81, 2) and d.dtype == F64
    counts = [int((torch.rad2deg(d[:, 0]).round() == t).sum()) for t in (0, 15, 30, 45, 60, 75)]
    assert counts == [1, 6, 12, 18, 20, 24]
    assert ubo81(torch.float32).dtype == torch.float32


def test_all_pairs_view_major():
    lights = torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], dtype=F64)
    views = torch.tensor([[1.1, 1.2], [1.3, 1.4]], dtype=F64)
    pairs = all_pairs(lights, views)
    assert pairs.shape == (6, 4)
    for v in range(2):
        for light in range(3):
            assert torch.equal(pairs[v * 3 + light], torch.cat((lights[light], views[v])))
    full = all_pairs(ubo81(), ubo81())
    assert full.shape == (81 * 81, 4)
    assert torch.equal(full[81 * 5 + 7], torch.cat((ubo81()[7], ubo81()[5])))


def configs_from_directions(omega_l, omega_v):
    """Configurations (N, 4) radians of light and view vectors (N, 3) of any length."""
    return torch.stack((*angles(omega_l), *angles(omega_v)), dim=-1)


# ----------------------------------------------------------------------------- config_distance


def test_config_distance_basic():
    c1 = random_configs(7, 2)
    c2 = random_configs(5, 3)
    d = config_distance(c1, c2)
    assert d.shape == (7, 5)
    assert config_distance(c1, c1).diagonal().abs().max() < 1e-6
    torch.testing.assert_close(config_distance(c2, c1), d.T)
    assert (d >= 0).all()


def test_config_distance_hand_computed():
    h = math.pi / 2
    c1 = torch.tensor([[0.0, 0.0, 0.0, 0.0]], dtype=F64)
    c2 = torch.tensor(
        [
            [h, 0.0, 0.0, 0.0],  # light +z -> +x: chord sqrt 2
            [h, 0.0, h, h],  # and view +z -> +y: sqrt(2 + 2)
            [0.0, 1.0, 0.0, 2.0],
        ],
        dtype=F64,
    )  # azimuth at the pole: nothing
    d = config_distance(c1, c2)
    torch.testing.assert_close(d, torch.tensor([[math.sqrt(2), 2.0, 0.0]], dtype=F64), atol=1e-7, rtol=0)
    d = config_distance(c1, c2, weight_light=0.25, weight_view=3.0)
    torch.testing.assert_close(
        d, torch.tensor([[math.sqrt(0.5), math.sqrt(0.5 + 6), 0.0]], dtype=F64), atol=1e-7, rtol=0
    )
    # Azimuth is absolute: light (45, 0) vs (45, 180) differ by the chord 2 sin 45.
    a = torch.tensor([[math.pi / 4, 0.0, 0.3, 1.0]], dtype=F64)
    b = torch.tensor([[math.pi / 4, math.pi, 0.3, 1.0]], dtype=F64)
    torch.testing.assert_close(config_distance(a, b), torch.tensor([[2 * math.sin(math.pi / 4)]], dtype=F64))


# ----------------------------------------------------------------------------- dist_iso


@pytest.mark.parametrize("r", [0.0, 0.3, 1.0, math.pi, 4.0, 6.2])
def test_dist_iso_rotated_copy_is_zero(r):
    c1 = random_configs(6, 4, theta_max=math.radians(80))
    c1[:, [0, 2]] += math.radians(5)  # away from the pole, where the rotation is defined
    c2 = rotate_configs(c1, r)
    d, rot, mir = dist_iso(c1, c2)
    assert d.shape == rot.shape == mir.shape == (6, 6)
    assert d.diagonal().abs().max() < 1e-6
    assert not mir.diagonal().any()
    diag_rot = rot.diagonal()
    assert ((diag_rot >= 0) & (diag_rot < TWO_PI)).all()
    # The returned rotation maps C2 back onto C1.
    back = rotate_configs(c2, diag_rot)
    assert same_directions(back, c1, atol=1e-6)


def test_dist_iso_docstring_example():
    c = torch.tensor([[0.5, 0.3, 0.2, 1.0]], dtype=F64)
    d, r, m = dist_iso(c, rotate_configs(c, 1.0))
    assert abs(d.item()) < 1e-7
    assert abs(TWO_PI - r.item() - 1.0) < 1e-6
    assert not m.item()


def test_dist_iso_mirror():
    # Light and view azimuths differ by 70 degrees: no rotation maps the mirror image onto C1.
    c1 = torch.tensor([[math.radians(40), math.radians(10), math.radians(60), math.radians(80)]], dtype=F64)
    for r in (0.0, 0.9, 3.0, 5.5):
        c2 = rotate_configs(mirror_configs(c1), r)
        d, rot, mir = dist_iso(c1, c2)
        assert d.item() < 1e-6
        assert mir.item()
        # Without mirroring, no rotation gets close (brute force).
        rs = torch.linspace(0, TWO_PI, 3601, dtype=F64)[:-1]
        plain = config_distance(c1, rotate_configs(c2.repeat(rs.numel(), 1), rs))
        assert plain.min() > 0.1
        # Rotate C2 by r, then mirror: C1.
        back = mirror_configs(rotate_configs(c2, rot[0, 0]))
        assert same_directions(back, c1, atol=1e-6)


def _brute_force(c1, c2, wl=1.0, wv=1.0, n=3600):
    rs = torch.arange(n, dtype=F64) * (TWO_PI / n)
    best = torch.full((c1.shape[0], c2.shape[0]), math.inf, dtype=F64)
    for first in (c1, mirror_configs(c1)):
        for r in rs:
            d = config_distance(first, rotate_configs(c2, r), weight_light=wl, weight_view=wv)
            best = torch.minimum(best, d)
    return best


@pytest.mark.parametrize("seed, wl, wv", [(5, 1.0, 1.0), (6, 0.3, 2.0)])
def test_dist_iso_matches_brute_force(seed, wl, wv):
    c1 = random_configs(9, seed)
    c2 = random_configs(11, seed + 100)
    d, rot, mir = dist_iso(c1, c2, weight_light=wl, weight_view=wv)
    brute = _brute_force(c1, c2, wl, wv)
    assert (d - brute).abs().max() < 1e-3
    assert (d - brute).max() <= 1e-6  # the closed form is the true minimum
    # The returned (rotation, mirror) realise the returned distance.
    l2, v2 = config_directions(rotate_configs(c2[None].expand(9, -1, -1).reshape(-1, 4), rot.reshape(-1)))
    moved = configs_from_directions(l2, v2)
    moved = torch.where(mir.reshape(-1, 1), mirror_configs(moved), moved)
    realised = torch.stack(
        [
            config_distance(c1[i : i + 1], moved[i * 11 + j : i * 11 + j + 1], weight_light=wl, weight_view=wv)[0, 0]
            for i in range(9)
            for j in range(11)
        ]
    ).reshape(9, 11)
    torch.testing.assert_close(realised, d, atol=1e-6, rtol=0)
    # Never larger than the plain (anisotropic) distance.
    assert (d <= config_distance(c1, c2, weight_light=wl, weight_view=wv) + 1e-9).all()


def test_dist_iso_shapes_and_symmetry():
    c1 = random_configs(3, 7)
    c2 = random_configs(8, 8)
    d, r, m = dist_iso(c1, c2)
    assert d.shape == r.shape == m.shape == (3, 8)
    assert m.dtype == torch.bool
    d2, _, _ = dist_iso(c2, c1)
    assert d2.shape == (8, 3)
    torch.testing.assert_close(d2, d.T, atol=1e-9, rtol=0)


def test_spread_subset_picks_far_apart_directions_deterministically():
    from btftorch.errors import BtfInputError
    from btftorch.geometry import spread_subset

    lights = config_directions(random_configs(96, 5))[0]
    picked = spread_subset(lights, 8, seed=3)
    assert torch.equal(picked, spread_subset(lights, 8, seed=3)) and len(set(picked.tolist())) == 8

    def min_angle(index):
        cos = lights[index] @ lights[index].T
        return float(torch.acos(cos.fill_diagonal_(-1).max().clamp(-1, 1)))

    # farther apart than any of 200 random draws of 8 (greedy farthest point is a 2-approximation)
    g = torch.Generator().manual_seed(0)
    random_best = max(min_angle(torch.randperm(96, generator=g)[:8]) for _ in range(200))
    assert min_angle(picked) >= random_best
    assert sorted(spread_subset(lights, 96).tolist()) == list(range(96))
    with pytest.raises(BtfInputError, match=r"in \[1, 96\]"):
        spread_subset(lights, 97)
