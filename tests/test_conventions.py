"""Tests of btftorch.conventions: directions, angle-named files, the UBO81 set."""

from __future__ import annotations

import math

import pytest
import torch

from btftorch.conventions import (
    CONFIG_KEYS,
    UBO81_RINGS,
    angles,
    canonical_name,
    check_config_degrees,
    direction,
    format_angle,
    parse_angle_name,
    ubo81_degrees,
)

# ----------------------------------------------------------------------------- directions


def test_direction_angles_round_trip():
    g = torch.Generator().manual_seed(0)
    theta = torch.rand(500, generator=g, dtype=torch.float64) * (math.pi - 2e-3) + 1e-3
    phi = torch.rand(500, generator=g, dtype=torch.float64) * 2 * math.pi
    omega = direction(theta, phi)
    assert omega.shape == (500, 3)
    torch.testing.assert_close(omega.norm(dim=-1), torch.ones(500, dtype=torch.float64))
    t2, p2 = angles(omega)
    torch.testing.assert_close(t2, theta, atol=1e-9, rtol=0)
    # phi compared on the circle (2 pi - eps and 0 are the same azimuth).
    dphi = torch.remainder(p2 - phi + math.pi, 2 * math.pi) - math.pi
    assert dphi.abs().max() < 1e-9
    assert ((p2 >= 0) & (p2 < 2 * math.pi)).all()
    # And the other way round; angles() accepts any length.
    torch.testing.assert_close(direction(*angles(3.5 * omega)), omega, atol=1e-12, rtol=0)


def test_direction_formula_and_axes():
    t, p = torch.tensor(0.7, dtype=torch.float64), torch.tensor(2.1, dtype=torch.float64)
    expected = torch.tensor(
        [math.sin(0.7) * math.cos(2.1), math.sin(0.7) * math.sin(2.1), math.cos(0.7)], dtype=torch.float64
    )
    torch.testing.assert_close(direction(t, p), expected)
    # theta = 0 is +z whatever phi.
    for phi in (0.0, 1.0, math.pi, 5.0):
        torch.testing.assert_close(direction(torch.tensor(0.0), torch.tensor(phi)), torch.tensor([0.0, 0.0, 1.0]))
    half = torch.tensor(math.pi / 2, dtype=torch.float64)
    # phi = 0 is +x (image right), phi = 90 is +y (image up), counter-clockwise.
    torch.testing.assert_close(
        direction(half, torch.tensor(0.0, dtype=torch.float64)),
        torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
        atol=1e-15,
        rtol=0,
    )
    torch.testing.assert_close(
        direction(half, half), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-15, rtol=0
    )
    torch.testing.assert_close(
        direction(half, torch.tensor(math.pi, dtype=torch.float64)),
        torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64),
        atol=1e-15,
        rtol=0,
    )


def test_angles_of_axes_and_poles():
    t, p = angles(
        torch.tensor(
            [[0.0, 0.0, 1.0], [0.0, 0.0, -2.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 1.0]],
            dtype=torch.float64,
        )
    )
    torch.testing.assert_close(
        t, torch.tensor([0, math.pi, math.pi / 2, math.pi / 2, math.pi / 2, math.pi / 4], dtype=torch.float64)
    )
    torch.testing.assert_close(p, torch.tensor([0, 0, math.pi / 2, 3 * math.pi / 2, 0, math.pi], dtype=torch.float64))


# ----------------------------------------------------------------------------- names


@pytest.mark.parametrize(
    "angles_deg", [(45, 90, 0, 0), (0, 0, 75, 345), (7.5, 337.5, 15, 22.5), (60, 0, 30, 120), (89, 359, 1, 1)]
)
def test_canonical_name_parses_back(angles_deg):
    name = canonical_name(*angles_deg, "exr")
    got = parse_angle_name(name)
    assert got == dict(zip(CONFIG_KEYS, map(float, angles_deg)))
    assert name.endswith(".exr")


def test_canonical_name_format():
    assert canonical_name(45, 90, 0, 0, "exr") == "tl045_pl090_tv000_pv000.exr"
    assert canonical_name(45.0, 90.0, 0.0, 345.0, ".png") == "tl045_pl090_tv000_pv345.png"
    assert canonical_name(7.5, 0, 0, 0, "exr") == "tl7.5_pl000_tv000_pv000.exr"
    assert format_angle(7.5) == "7.5"
    assert format_angle(5) == "005"
    assert format_angle(120.25) == "120.25"


@pytest.mark.parametrize(
    "path",
    [
        "tl045_pl090_tv030_pv120.exr",
        "pv120_tv030_pl090_tl045.exr",
        "tl045-pl090-tv030-pv120.png",
        "tl045 pl090 tv030 pv120.jpg",
        "img_tl045 pl090-tv030_pv120.tiff",
        "00001 tv030 tl045 pl090 pv120.jpg",
        "sub/dir/tl045_pl090_tv030_pv120.exr",
        "tv030_pv120/00008 tl045 pl090 tv030 pv120.jpg",
        "tv030_pv120/tl045_pl090.jpg",
        "tv030_pv120\\tl045_pl090.jpg",
    ],
)
def test_parse_tokens_any_order_and_separators(path):
    assert parse_angle_name(path) == {"theta_l": 45.0, "phi_l": 90.0, "theta_v": 30.0, "phi_v": 120.0}


def test_parse_per_view_subfolder_example():
    got = parse_angle_name("tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg")
    assert got == {"theta_l": 0.0, "phi_l": 0.0, "theta_v": 30.0, "phi_v": 30.0}


def test_parse_decimals_kept():
    got = parse_angle_name("tl7.5_pl337.5_tv12.25_pv0.exr")
    assert got == {"theta_l": 7.5, "phi_l": 337.5, "theta_v": 12.25, "phi_v": 0.0}


@pytest.mark.parametrize(
    "path",
    [
        "mask.png",
        "manifest.json",
        "notes/readme.txt",
        "height.exr",
        "tl_file.png",
        "total045.exr",
        "photos/IMG_0001.JPG",
    ],
)
def test_parse_no_tokens_returns_none(path):
    assert parse_angle_name(path) is None


@pytest.mark.parametrize(
    "path, message",
    [
        ("tv030_pv030/00008 tl000 pl000 tv045 pv030.jpg", "folder and file name disagree on tv"),
        ("tv030_pv030/tl000_pl000_tv030_pv060.jpg", "folder and file name disagree on pv"),
        ("tl000_tl010_pl000_tv000_pv000.exr", "names tl twice"),
        ("tl000_pl000_tv000_pv000_pv000.exr", "names pv twice"),  # even with the same value
        ("tl000_pl000.exr", "does not name theta_v, phi_v"),
        ("tl000_pl000_tv000.exr", "does not name phi_v"),
    ],
)
def test_parse_bad_names_raise(path, message):
    with pytest.raises(ValueError, match=message):
        parse_angle_name(path)


# ----------------------------------------------------------------------------- ubo81


def test_ubo81_rings():
    d = ubo81_degrees()
    assert d.shape == (81, 2)
    assert [n for _, n in UBO81_RINGS] == [1, 6, 12, 18, 20, 24]
    thetas = [0, 15, 30, 45, 60, 75]
    counts = [int((d[:, 0] == t).sum()) for t in thetas]
    assert counts == [1, 6, 12, 18, 20, 24]
    start = 0
    for t, n in zip(thetas, counts):
        ring = d[start : start + n]
        assert (ring[:, 0] == t).all()  # ring by ring
        assert ring[0, 1] == 0  # first of each ring at phi = 0
        torch.testing.assert_close(ring[:, 1], torch.arange(n, dtype=torch.float64) * 360.0 / n)
        start += n


# ----------------------------------------------------------------------------- config checks


def test_check_config_degrees():
    check_config_degrees(torch.tensor([[0.0, 0, 89.9, 359]]), "x")
    for bad, message in (
        ([[90.0, 0, 0, 0]], "theta must be in"),
        ([[0.0, 0, 90, 0]], "theta must be in"),
        ([[-1.0, 0, 0, 0]], "theta must be in"),
        ([[float("inf"), 0, 0, 0]], "must be finite"),
        ([[0.0, 0, 0]], "must be rows of"),
        ([0.0, 0, 0, 0], "must be rows of"),
    ):
        with pytest.raises(ValueError, match=f"where: .*{message}"):
            check_config_degrees(torch.tensor(bad), "where")
