"""Known-answer tests of the heightfield renderer (btftorch.render).

Frames (CONVENTIONS.md): x = image right (+column), y = image up (-row), z = normal; phi from
+x toward +y; one texel = one unit of height. Rectified images: pixel (r, c) shows what the
view ray through the reference-plane point (c, r, 0) hits first.
"""

from __future__ import annotations

import math

import pytest
import torch

from btftorch.brdf import Brdf
from btftorch.errors import BtfInputError
from btftorch.heightfield import refine_bicubic
from btftorch.maxmip import build_max_mipmap
from btftorch.procedural import bumps
from btftorch.render import render


def cfg(*rows):
    """Configurations (N, 4) in radians from rows of degrees (theta_l, phi_l, theta_v, phi_v)."""
    return torch.deg2rad(torch.tensor(rows, dtype=torch.float64)).to(torch.float32)


def box_map(shape, rows, cols, h):
    """Flat ground (0) with a box of height h on texels rows[0]..rows[1], cols[0]..cols[1]."""
    height = torch.zeros(shape)
    height[rows[0] : rows[1] + 1, cols[0] : cols[1] + 1] = h
    return height


def gen(seed):
    return torch.Generator().manual_seed(seed)


# ----------------------------------------------------------------------------- 1. flat plane


FLAT_NORMAL_VIEW = ([0, 0, 0, 0], [30, 45, 0, 0], [60, 200, 0, 0], [80, 10, 0, 0], [89, 300, 0, 0])
FLAT_OBLIQUE_VIEW = (
    [45, 90, 75, 0],
    [80, 270, 75, 123],
    [20, 300, 40, 181],
    [0, 0, 75, 250],
    [80, 135, 60, 90],
    [60, 0, 30, 45],
)


def _flat_case(rows):
    H, W = 32, 40
    height = torch.zeros(H, W)
    albedo = torch.rand(3, H, W, generator=gen(0)) * 0.9 + 0.05
    configs = cfg(*rows)
    res = render(height, albedo, configs)
    n = configs.shape[0]
    assert res.images.shape == (n, 3, H, W)
    assert res.hit.shape == (n, 3, H, W)
    assert res.shadow.shape == (n, H, W)
    cos_l = torch.cos(configs[:, 0].double()).float()
    expected = albedo[None] * cos_l[:, None, None, None]
    rr, cc = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    return res, expected, rr.expand(n, H, W), cc.expand(n, H, W)


def test_flat_plane_normal_view_exact():
    res, expected, rr, cc = _flat_case(FLAT_NORMAL_VIEW)
    torch.testing.assert_close(res.images, expected, atol=1e-5, rtol=0)
    assert not res.shadow.any()
    # At theta_v = 0 pixel = texel: hit == (c, r, 0) exactly.
    assert torch.equal(res.hit[:, 0], cc)
    assert torch.equal(res.hit[:, 1], rr)
    assert torch.equal(res.hit[:, 2], torch.zeros_like(rr))


def test_flat_plane_oblique_view_exact():
    res, expected, rr, cc = _flat_case(FLAT_OBLIQUE_VIEW)
    torch.testing.assert_close(res.images, expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(res.hit[:, 0], cc, atol=1e-5, rtol=0)
    torch.testing.assert_close(res.hit[:, 1], rr, atol=1e-5, rtol=0)


def test_raised_flat_plane_is_seen_shifted_toward_the_camera():
    """The view ray through (c, r, 0) meets a plane at height z0 at horizontal distance
    z0 tan(theta_v) from (c, r), toward the camera (omega_v); periodic maps wrap."""
    H, W, z0 = 32, 40, 3.0
    albedo = torch.rand(3, H, W, generator=gen(1))
    configs = cfg([40, 10, 45, 0], [70, 100, 45, 90], [20, 300, 45, 180], [0, 0, 45, 270])
    res = render(torch.full((H, W), z0), albedo, configs)
    assert not res.shadow.any()
    cos_l = torch.cos(configs[:, 0].double()).float()
    # tan 45 = 1: shift by 3 texels along omega_v = (cos pv, sin pv) in (x, y) = (column, -row).
    shifts = [(0, 3), (-3, 0), (0, -3), (3, 0)]  # (rows, columns) of the texel seen
    for i, (dr, dc) in enumerate(shifts):
        expected = torch.roll(albedo, (-dr, -dc), (1, 2)) * cos_l[i]
        torch.testing.assert_close(res.images[i], expected, atol=2e-4, rtol=0)
        rr, cc = torch.meshgrid(
            torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij"
        )
        torch.testing.assert_close(res.hit[i, 0], cc + dc, atol=2e-4, rtol=0)
        torch.testing.assert_close(res.hit[i, 1], rr + dr, atol=2e-4, rtol=0)
        torch.testing.assert_close(res.hit[i, 2], torch.full((H, W), z0), atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------- 2./3. box shadow


@pytest.mark.parametrize("boundary", ["periodic", "clamp"])
@pytest.mark.parametrize("theta_l", [45.0, 60.0])
def test_box_shadow_from_plus_x_falls_left(theta_l, boundary):
    H, W, h = 32, 64, 6.0
    r0, r1, c0, c1 = 12, 19, 40, 47
    height = box_map((H, W), (r0, r1), (c0, c1), h)
    albedo = torch.full((1, H, W), 0.5)
    res = render(height, albedo, cfg([theta_l, 0, 0, 0]), boundary=boundary)
    shadow = res.shadow[0]
    # Only rows of the box, only ground left of the box (columns < c0; c0 - 1 is the foot of
    # the bilinear ramp, the box's bottom edge).
    rows, cols = shadow.nonzero(as_tuple=True)
    assert rows.numel() > 0
    assert rows.min() >= r0 and rows.max() <= r1
    assert cols.max() <= c0 - 1
    # The shadow is the same in every row of the box, contiguous from the box's foot.
    for r in range(r0, r1 + 1):
        shadowed = shadow[r].nonzero().squeeze(1)
        assert shadowed.max() == c0 - 1
        assert torch.equal(shadowed, torch.arange(int(shadowed.min()), c0))
        # A ray from ground column c rises 1 / tan(theta_l) per texel and clears the box top
        # (height h, reached at column c0) iff c0 - c > h tan(theta_l): the tip lies h tan
        # theta_l left of the ramp top, so h tan theta_l - 1 left of the bottom edge c0 - 1.
        tip = int(shadowed.min())
        length_from_bottom_edge = (c0 - 1) - tip + 1  # shadowed ground texels, foot included
        assert abs(length_from_bottom_edge - h * math.tan(math.radians(theta_l))) <= 1.0
    # Shadowed pixels are black, the rest of the ground is lit Lambert.
    img = res.images[0, 0]
    assert torch.all(img[shadow] == 0)
    # Ground texels not next to the box (those have a central-difference slope) and lit.
    near_box = torch.nn.functional.max_pool2d(height[None, None], 3, 1, 1)[0, 0] > 0
    ground = ~near_box & ~shadow
    torch.testing.assert_close(
        img[ground], torch.full_like(img[ground], 0.5 * math.cos(math.radians(theta_l))), atol=1e-5, rtol=0
    )
    # No shadow on the lit (+x) side of the box.
    assert not shadow[:, c1 + 1 :].any()


def test_box_shadow_from_image_top_falls_toward_higher_rows():
    H, W, h, theta_l = 64, 32, 6.0, 60.0
    r0, r1, c0, c1 = 12, 19, 10, 17
    height = box_map((H, W), (r0, r1), (c0, c1), h)
    res = render(height, torch.ones(1, H, W), cfg([theta_l, 90, 0, 0]))
    shadow = res.shadow[0]
    rows, cols = shadow.nonzero(as_tuple=True)
    assert rows.numel() > 0
    assert cols.min() >= c0 and cols.max() <= c1
    assert rows.min() >= r1 + 1  # below the box in the image (image bottom = -y)
    for c in range(c0, c1 + 1):
        shadowed = shadow[:, c].nonzero().squeeze(1)
        assert shadowed.min() == r1 + 1
        assert torch.equal(shadowed, torch.arange(r1 + 1, int(shadowed.max()) + 1))
        length = int(shadowed.max()) - (r1 + 1) + 1
        assert abs(length - h * math.tan(math.radians(theta_l))) <= 1.0
    # And from phi_l = 270 (image bottom) it falls toward lower rows.
    res = render(height, torch.ones(1, H, W), cfg([theta_l, 270, 0, 0]))
    rows, _ = res.shadow[0].nonzero(as_tuple=True)
    assert rows.numel() > 0 and rows.max() <= r0 - 1


def test_box_shadow_from_minus_x_falls_right():
    H, W, h, theta_l = 32, 64, 6.0, 45.0
    r0, r1, c0, c1 = 12, 19, 10, 17
    height = box_map((H, W), (r0, r1), (c0, c1), h)
    res = render(height, torch.ones(1, H, W), cfg([theta_l, 180, 0, 0]))
    rows, cols = res.shadow[0].nonzero(as_tuple=True)
    assert rows.numel() > 0
    assert rows.min() >= r0 and rows.max() <= r1
    assert cols.min() == c1 + 1
    assert abs((cols.max() - c1) - h * math.tan(math.radians(theta_l))) <= 1.0


# ----------------------------------------------------------------------------- 4. sinusoids


def _lambert(normal, light):
    return (normal * light[:, None, None]).sum(0).clamp_min(0)


def _unit(*comps):
    n = torch.stack(comps).double()
    return n / n.norm(dim=0, keepdim=True)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_sinusoid_shading_matches_analytic_normal(axis):
    H = W = 64
    P, A = 32, 1.5
    k = 2 * math.pi / P
    idx = torch.arange(W, dtype=torch.float64)
    wave = A * torch.sin(k * idx)
    slope_true = A * k * torch.cos(k * idx)  # d/dcolumn (or d/drow) of the sine
    slope_cd = A * math.sin(k) * torch.cos(k * idx)  # central difference = true * sinc(k)
    if axis == "x":
        height = wave[None, :].expand(H, W)
        zeros = torch.zeros(H, W, dtype=torch.float64)
        # n ∝ (-dh/dx, -dh/dy, 1), dh/dx = d/dcolumn.
        n_true = _unit(-slope_true[None, :].expand(H, W), zeros, torch.ones(H, W))
        n_cd = _unit(-slope_cd[None, :].expand(H, W), zeros, torch.ones(H, W))
        lights = [(45, 0), (60, 180), (30, 45), (70, 0), (70, 180)]
    else:
        height = wave[:, None].expand(H, W)
        zeros = torch.zeros(H, W, dtype=torch.float64)
        # y = up = -row: dh/dy = -dh/drow, so n ∝ (0, +dh/drow, 1).
        n_true = _unit(zeros, slope_true[:, None].expand(H, W), torch.ones(H, W))
        n_cd = _unit(zeros, slope_cd[:, None].expand(H, W), torch.ones(H, W))
        lights = [(45, 90), (60, 270), (30, 135), (70, 90), (70, 270)]
    height = height.float().contiguous()
    albedo = torch.rand(3, H, W, generator=gen(2)) * 0.8 + 0.2
    configs = cfg(*[(t, p, 0, 0) for t, p in lights])
    # Bilinear slopes are below A k = 0.29 < 1 / tan(70 deg): no cast shadow can occur.
    res = render(height, albedo, configs, shadows=True)
    assert not res.shadow.any()
    # A grazing light (80 deg) has attached shadow (n . l < 0) somewhere: rendered without
    # cast shadows, the clamp max(0, n . l) must appear.
    res80 = render(height, albedo, cfg((80, lights[0][1], 0, 0)), shadows=False)
    images = torch.cat((res.images, res80.images)).double()
    all_lights = lights + [(80, lights[0][1])]
    # Tolerance: the renderer's slope is the central difference A sin(k) cos(kx) = sinc(k) times
    # the analytic one; |slope error| <= A k (1 - sin k / k), and n . l moves at most that much
    # (|d n / d slope| = 1 / (1 + s^2) <= 1; albedo <= 1; max(0, .) is 1-Lipschitz).
    tol = A * k * (1 - math.sin(k) / k) + 1e-5
    for i, (t, p) in enumerate(all_lights):
        light = torch.tensor(
            [
                math.sin(math.radians(t)) * math.cos(math.radians(p)),
                math.sin(math.radians(t)) * math.sin(math.radians(p)),
                math.cos(math.radians(t)),
            ],
            dtype=torch.float64,
        )
        exp_true = albedo.double() * _lambert(n_true, light)
        exp_cd = albedo.double() * _lambert(n_cd, light)
        assert (images[i] - exp_true).abs().max() <= tol, (t, p)
        # And exactly the central-difference normal.
        assert (images[i] - exp_cd).abs().max() <= 1e-5, (t, p)
    assert (images[-1] == 0).any() and (images[-1] > 0).any()
    # The wrong sign of the slope would be visibly off: a sanity check that the test bites.
    wrong = albedo.double() * _lambert(
        n_true * torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)[:, None, None],
        torch.tensor(
            [
                math.sin(math.radians(45)) * math.cos(math.radians(lights[0][1])),
                math.sin(math.radians(45)) * math.sin(math.radians(lights[0][1])),
                math.cos(math.radians(45)),
            ],
            dtype=torch.float64,
        ),
    )
    assert (images[0] - wrong).abs().max() > 10 * tol


# ----------------------------------------------------------------------------- 5./7. maxmip vs fixed


AGREE_CONFIGS = (
    [45, 0, 0, 0],
    [75, 30, 75, 200],
    [60, 90, 45, 10],
    [30, 10, 75, 0],
    [75, 135, 60, 300],
    [70, 250, 30, 45],
)


def _agreement(height, configs):
    albedo = torch.ones(1, *height.shape)
    a = render(height, albedo, configs, method="maxmip")
    b = render(height, albedo, configs, method="fixed", step=0.05)
    shadow_agree = (a.shadow == b.shadow).float().mean((1, 2))
    hit_close = ((a.hit - b.hit).abs().amax(1) <= 0.05).float().mean((1, 2))
    return a, shadow_agree, hit_close


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_maxmip_agrees_with_fixed_step(seed):
    # Band-limited periodic noise, Gaussian filter of std 1.5 texels, 4 texels peak to peak.
    height = bumps((64, 64), seed=seed, amplitude=4.0, feature_size=6.0)
    configs = cfg(*AGREE_CONFIGS)
    res, shadow_agree, hit_close = _agreement(height, configs)
    assert res.shadow.float().mean() > 0.05  # the test sees shadows at all
    assert (shadow_agree >= 0.995).all(), shadow_agree.tolist()
    assert (hit_close >= 0.99).all(), hit_close.tolist()
    # Hits lie on the surface.
    rows_h, cols_w = height.shape
    hu, hv, hz = res.hit.unbind(1)
    surf = _bilinear_periodic(height, hu, hv)
    assert (surf - hz).abs().max() < 1e-4
    # View rays of rectified pixels pass through (c, r, 0): the hit is on that line.
    rr, cc = torch.meshgrid(
        torch.arange(rows_h, dtype=torch.float32), torch.arange(cols_w, dtype=torch.float32), indexing="ij"
    )
    for i, (_, _, tv, pv) in enumerate(AGREE_CONFIGS):
        tv, pv = math.radians(tv), math.radians(pv)
        # point = (c, r, 0) - s * (omega_v in grid axes), going back up toward the camera:
        # hit = (c, r, 0) + z (tan tv) (cos pv, -sin pv) in (column, row).
        exp_u = cc + hz[i] * math.tan(tv) * math.cos(pv)
        exp_v = rr - hz[i] * math.tan(tv) * math.sin(pv)
        assert (hu[i] - exp_u).abs().max() < 2e-3
        assert (hv[i] - exp_v).abs().max() < 2e-3


def _bilinear_periodic(height, u, v):
    H, W = height.shape
    cu, cv = torch.floor(u), torch.floor(v)
    a, b = u - cu, v - cv
    c0, r0 = cu.long() % W, cv.long() % H
    c1, r1 = (c0 + 1) % W, (r0 + 1) % H
    top = torch.lerp(height[r0, c0], height[r0, c1], a)
    bot = torch.lerp(height[r1, c0], height[r1, c1], a)
    return torch.lerp(top, bot, b)


def test_non_power_of_two_map():
    height = bumps((48, 80), seed=3, amplitude=4.0, feature_size=6.0)
    configs = cfg(*AGREE_CONFIGS)
    res, shadow_agree, hit_close = _agreement(height, configs)
    assert res.images.shape == (len(AGREE_CONFIGS), 1, 48, 80)
    assert torch.isfinite(res.images).all()
    assert (shadow_agree >= 0.995).all(), shadow_agree.tolist()
    assert (hit_close >= 0.99).all(), hit_close.tolist()
    pyr = build_max_mipmap(height)
    assert pyr.flat[pyr.offsets[-1]] == pytest.approx(float(height.max()))
    assert int(pyr.widths[-1]) == 1 and int(pyr.rows[-1]) == 1
    # Level 0 is the max of each bilinear cell's four corners (periodic).
    lvl0 = pyr.flat[: 48 * 80].reshape(48, 80)
    exp = torch.stack((height, height.roll(-1, 1), height.roll(-1, 0), height.roll((-1, -1), (0, 1)))).amax(0)
    assert torch.equal(lvl0, exp)
    # Every level k bounds the cells it covers (ceil pooling).
    for k in range(1, pyr.offsets.numel()):
        w, r = int(pyr.widths[k]), int(pyr.rows[k])
        assert w == math.ceil(int(pyr.widths[k - 1]) / 2) and r == math.ceil(int(pyr.rows[k - 1]) / 2)


# ----------------------------------------------------------------------------- 6. grazing view


@pytest.mark.parametrize("boundary", ["periodic", "clamp"])
def test_grazing_view_box_occludes_ground_behind_it(boundary):
    H, W, h = 32, 96, 6.0
    r0, r1, c0, c1 = 12, 19, 60, 67
    height = box_map((H, W), (r0, r1), (c0, c1), h)
    albedo = torch.full((1, H, W), 0.5)
    albedo[:, height > 0] = 0.9
    res = render(height, albedo, cfg([0, 0, 75, 0]), boundary=boundary)
    hu, hv, hz = res.hit[0]
    reach = h * math.tan(math.radians(75))  # 22.4 texels
    cols = torch.arange(W)
    for r in range(r0, r1 + 1):
        # The ray through (c, r, 0) came down from the +x side (toward the camera) at slope
        # 1 / tan 75; it passes over the box top edge (column c0) at height (c0 - c) / tan 75.
        occluded = (cols <= c0 - 1) & ((c0 - cols) < reach - 1)
        visible = (cols <= c0 - 1) & ((c0 - cols) > reach + 1)
        assert occluded.sum() >= 20 and visible.sum() >= 30
        assert (hz[r, occluded] > 1e-3).all()
        assert ((hu[r, occluded] >= c0 - 1) & (hu[r, occluded] <= c1 + 1)).all()
        torch.testing.assert_close(hv[r, occluded], torch.full_like(hv[r, occluded], float(r)))
        torch.testing.assert_close(hz[r, visible], torch.zeros_like(hz[r, visible]), atol=1e-4, rtol=0)
        torch.testing.assert_close(hu[r, visible], cols[visible].float(), atol=1e-3, rtol=0)
        # The camera side sees the ground in front of the box.
        front = cols >= c1 + 2
        torch.testing.assert_close(hz[r, front], torch.zeros_like(hz[r, front]), atol=1e-4, rtol=0)
        torch.testing.assert_close(hu[r, front], cols[front].float(), atol=1e-3, rtol=0)
        # Ground pixels whose ray lands on the flat inside of the box top show the box's
        # albedo (lit at theta_l = 0): the ray meets z = h at column c + h tan 75.
        top = occluded & (hz[r] > h - 1e-3) & (hu[r] >= c0 + 1) & (hu[r] <= c1 - 1)
        assert top.sum() >= 4
        torch.testing.assert_close(hu[r, top], cols[top].float() + reach, atol=1e-3, rtol=0)
        if r0 < r < r1:  # (edge rows of the box have a slope across the row)
            torch.testing.assert_close(res.images[0, 0, r, top], torch.full_like(res.images[0, 0, r, top], 0.9))
        # Pixels on the box itself see the box too (its top or its camera-side face).
        assert (hz[r, c0 : c1 + 1] > 1e-3).all()
    # Rows away from the box see themselves.
    away = torch.ones(H, dtype=torch.bool)
    away[r0 - 1 : r1 + 2] = False
    torch.testing.assert_close(hz[away], torch.zeros_like(hz[away]), atol=1e-4, rtol=0)


# ----------------------------------------------------------------------------- 8. boundary


def test_periodic_shadow_wraps_across_border_clamp_does_not():
    H, W, h, theta_l = 32, 64, 6.0, 45.0
    r0, r1 = 10, 17
    height = box_map((H, W), (r0, r1), (0, 5), h)  # touches the left border
    configs = cfg([theta_l, 0, 0, 0])  # light from +x: shadow toward -x, across the border
    per = render(height, torch.ones(1, H, W), configs, boundary="periodic").shadow[0]
    rows, cols = per.nonzero(as_tuple=True)
    assert rows.numel() > 0
    assert rows.min() >= r0 and rows.max() <= r1
    assert cols.min() >= W - 8 and cols.max() == W - 1
    for r in range(r0, r1 + 1):
        length = int(per[r].sum())
        assert abs(length - h * math.tan(math.radians(theta_l))) <= 1.0
    clamp = render(height, torch.ones(1, H, W), configs, boundary="clamp").shadow[0]
    assert not clamp.any()
    # A box on the right border with light from -x: wraps onto the left columns.
    height = box_map((H, W), (r0, r1), (W - 6, W - 1), h)
    configs = cfg([theta_l, 180, 0, 0])
    per = render(height, torch.ones(1, H, W), configs, boundary="periodic").shadow[0]
    rows, cols = per.nonzero(as_tuple=True)
    assert rows.numel() > 0 and cols.min() == 0 and cols.max() <= 7
    assert not render(height, torch.ones(1, H, W), configs, boundary="clamp").shadow.any()


def test_clamp_boundary_view_does_not_wrap():
    """A grazing view near the border sees the wrapped box only with periodic boundaries."""
    H, W, h = 32, 64, 6.0
    height = box_map((H, W), (10, 17), (0, 5), h)
    configs = cfg([0, 0, 75, 0])  # camera toward +x: rays come from +x, cross the right border
    per = render(height, torch.ones(1, H, W), configs, boundary="periodic")
    clamp = render(height, torch.ones(1, H, W), configs, boundary="clamp")
    right = slice(W - 10, W)
    assert (per.hit[0, 2, 10:18, right] > 1e-3).all()  # sees the box across the border
    assert (per.hit[0, 0, 10:18, right] >= W - 1).all()  # unwrapped column
    torch.testing.assert_close(clamp.hit[0, 2, 10:18, right], torch.zeros(8, 10), atol=1e-4, rtol=0)


# ----------------------------------------------------------------------------- 9. template


def test_albedo_scales_the_diffuse_term_and_the_lobe_stays_white():
    # A texel's radiance is albedo x cos_i + specular x lobe: per channel, the white template
    # (albedo 1) minus the bare lobe (albedo 0) is the diffuse shading, and any albedo map
    # multiplies exactly that, texel by texel at the view ray's hit.
    height = bumps((32, 48), seed=4, amplitude=4.0, feature_size=8.0)
    configs = cfg([30, 20, 0, 0], [60, 100, 45, 270], [75, 200, 60, 10])
    b = Brdf(specular=0.3, roughness=0.25)
    white = render(height, torch.ones(1, *height.shape), configs, brdf=b, boundary="clamp")
    lobe = render(height, torch.zeros(1, *height.shape), configs, brdf=b, boundary="clamp")
    assert white.images.shape == (3, 1, 32, 48) and (lobe.images > 0.05).any()
    diffuse = white.images - lobe.images
    assert (diffuse > 0.1).any()
    # An albedo constant along the rays' paths (columns of 0.2 and 0.7 on a map seen from
    # the normal direction) scales the diffuse part pixel for pixel.
    above = cfg([30, 20, 0, 0], [60, 100, 0, 0])
    stripes = torch.where(torch.arange(48) % 2 == 0, 0.2, 0.7).expand(2, 32, 48).clone()
    stripes[1] = 1 - stripes[1]
    painted = render(height, stripes, above, brdf=b, boundary="clamp")
    white = render(height, torch.ones(1, *height.shape), above, brdf=b, boundary="clamp")
    lobe = render(height, torch.zeros(1, *height.shape), above, brdf=b, boundary="clamp")
    torch.testing.assert_close(
        painted.images, lobe.images + stripes * (white.images - lobe.images), atol=1e-5, rtol=1e-5
    )


# ----------------------------------------------------------------------------- 10. glossy


def test_glossy_lobe_peaks_at_mirror_configuration():
    H = W = 32
    height = torch.zeros(H, W)
    albedo = torch.full((3, H, W), 0.5)
    brdf = Brdf(specular=0.5, roughness=0.2)
    configs = cfg(
        [30, 0, 30, 180],
        [50, 120, 50, 300],  # mirror
        [60, 0, 60, 0],
        [60, 90, 70, 80],
        [45, 0, 45, 0],
    )  # far from it
    lam = render(height, albedo, configs).images
    gl = render(height, albedo, configs, brdf=brdf).images
    diff = gl - lam
    assert torch.isfinite(gl).all()
    assert (diff >= -1e-6).all()
    assert (diff[:2] > 1.0).all()  # strong highlight at the mirror configuration
    assert (diff[2:] < 0.05).all()  # small far from it
    # Same on all texels and channels of a flat plane.
    assert (diff[:2].amax((1, 2, 3)) - diff[:2].amin((1, 2, 3))).abs().max() < 1e-5


def test_glossy_lobe_energy_is_bounded():
    """(1 / (pi cos theta_i)) * integral of the specular value * cos theta_o over the view
    hemisphere = the lobe's directional albedo: positive and at most `specular`."""
    height = torch.zeros(2, 2)
    albedo = torch.zeros(1, 2, 2)
    spec = 0.5
    brdf = Brdf(specular=spec, roughness=0.2)
    n_t, n_p = 90, 120
    dt, dp = (math.pi / 2) / n_t, 2 * math.pi / n_p
    tv = (torch.arange(n_t, dtype=torch.float64) + 0.5) * dt
    pv = (torch.arange(n_p, dtype=torch.float64) + 0.5) * dp
    tt, pp = torch.meshgrid(tv, pv, indexing="ij")
    for theta_i in (0.0, 30.0, 60.0):
        ti = math.radians(theta_i)
        configs = torch.stack((torch.full_like(tt, ti), torch.full_like(tt, math.pi), tt, pp), -1).reshape(-1, 4)
        value = render(height, albedo, configs.float(), brdf=brdf).images[:, 0, 0, 0].double()
        assert torch.isfinite(value).all() and (value >= 0).all()
        weight = (torch.cos(tt) * torch.sin(tt)).reshape(-1) * dt * dp
        e = float((value * weight).sum()) / (math.pi * math.cos(ti))
        assert 0.5 * spec < e <= spec * 1.02, (theta_i, e)


# ----------------------------------------------------------------------------- 11. intensity


def test_light_intensity_scales_channels():
    height = bumps((32, 32), seed=5, amplitude=3.0, feature_size=8.0)
    albedo = torch.rand(3, 32, 32, generator=gen(6))
    configs = cfg([30, 0, 0, 0], [60, 100, 45, 270])
    intensity = torch.tensor([[1.0, 0.5, 2.0], [0.25, 3.0, 0.0]])
    a = render(height, albedo, configs)
    b = render(height, albedo, configs, light_intensity=intensity)
    torch.testing.assert_close(b.images, a.images * intensity[:, :, None, None], atol=1e-6, rtol=1e-6)
    assert torch.equal(a.shadow, b.shadow)


# ----------------------------------------------------------------------------- 12. bad arguments


@pytest.mark.parametrize(
    "kwargs, configs, albedo_shape, message",
    [
        ({}, [[math.pi / 2, 0, 0, 0]], (1, 16, 16), "theta_l and theta_v"),
        ({}, [[0, 0, math.pi / 2, 0]], (1, 16, 16), "theta_l and theta_v"),
        ({}, [[0, 0, 1.6, 0]], (1, 16, 16), "theta_l and theta_v"),
        ({}, [[-0.1, 0, 0, 0]], (1, 16, 16), "theta_l and theta_v"),
        ({}, [[0, 0, 0, 0]], (1, 16, 15), "albedo must be"),
        ({}, [[0, 0, 0, 0]], (1, 15, 16), "albedo must be"),
        ({}, [[0, 0, 0]], (1, 16, 16), "configs must be"),
        ({}, [0, 0, 0, 0], (1, 16, 16), "configs must be"),
        ({}, [[[0, 0, 0, 0]]], (1, 16, 16), "configs must be"),
        ({}, [[float("nan"), 0, 0, 0]], (1, 16, 16), "must be finite"),
        ({"boundary": "wrap"}, [[0, 0, 0, 0]], (1, 16, 16), "boundary must be"),
        ({"method": "dda"}, [[0, 0, 0, 0]], (1, 16, 16), "method must be"),
        ({"interpolation": "cubic"}, [[0, 0, 0, 0]], (1, 16, 16), "interpolation must be"),
        ({"light_intensity": torch.ones(2, 1)}, [[0, 0, 0, 0]], (1, 16, 16), "light_intensity must be"),
        ({"light_intensity": torch.ones(1, 3)}, [[0, 0, 0, 0]], (1, 16, 16), "light_intensity must be"),
    ],
)
def test_bad_arguments_raise_input_errors_naming_them(kwargs, configs, albedo_shape, message):
    with pytest.raises(BtfInputError, match=message):
        render(torch.zeros(16, 16), torch.ones(albedo_shape), torch.tensor(configs, dtype=torch.float64), **kwargs)


def test_bad_albedo_rank_and_height_rank():
    with pytest.raises(BtfInputError, match="albedo must be"):
        render(torch.zeros(16, 16), torch.ones(16, 16), cfg([0, 0, 0, 0]))
    with pytest.raises(BtfInputError, match="height must be"):
        render(torch.zeros(1, 16, 16), torch.ones(1, 16, 16), cfg([0, 0, 0, 0]))


# ----------------------------------------------------------------------------- 13. compiled


@pytest.mark.slow
def test_compiled_matches_eager():
    height = bumps((32, 32), seed=7, amplitude=4.0, feature_size=8.0)
    albedo = torch.rand(3, 32, 32, generator=gen(8))
    configs = cfg([45, 30, 0, 0], [70, 200, 60, 10], [30, 100, 75, 250])
    eager = render(height, albedo, configs, method="maxmip")
    comp = render(height, albedo, configs, method="maxmip", compiled=True)
    torch.testing.assert_close(comp.images, eager.images, atol=1e-5, rtol=0)
    assert (comp.shadow != eager.shadow).float().mean() < 1e-3


def test_chunking_does_not_change_the_result():
    height = bumps((32, 32), seed=9, amplitude=4.0, feature_size=6.0)
    albedo = torch.rand(2, 32, 32, generator=gen(10))
    configs = cfg([45, 30, 0, 0], [70, 200, 60, 10], [30, 100, 75, 250], [60, 0, 45, 180])
    a = render(height, albedo, configs)
    b = render(height, albedo, configs, chunk=1)  # one configuration at a time
    c = render(height, albedo, configs, chunk=2 * 32 * 32)  # two at a time
    for other in (b, c):
        torch.testing.assert_close(other.images, a.images, atol=1e-6, rtol=0)
        torch.testing.assert_close(other.hit, a.hit, atol=1e-5, rtol=0)
        assert torch.equal(other.shadow, a.shadow)


# ----------------------------------------------------------------------------- bicubic option


def test_bicubic_refinement_passes_through_texels_and_follows_a_sinusoid():
    W, P, A = 32, 16, 1.5
    x = torch.arange(W, dtype=torch.float64)
    h = (A * torch.sin(2 * math.pi * x / P))[None].expand(8, W).contiguous()
    fine = refine_bicubic(h, 4)
    assert fine.shape == (32, 128)
    torch.testing.assert_close(fine[::4, ::4], h, atol=1e-12, rtol=0)
    xf = torch.arange(4 * W, dtype=torch.float64) / 4
    assert (fine[3] - A * torch.sin(2 * math.pi * xf / P)).abs().max() < 0.01 * A
    # rows refine like columns
    torch.testing.assert_close(refine_bicubic(h.t().contiguous(), 4)[:, 0], fine[0], atol=1e-12, rtol=0)


def test_bicubic_shades_a_sinusoid_closer_to_its_analytic_normal_than_bilinear():
    W, P, A, theta = 32, 16, 1.5, math.radians(40)
    x = torch.arange(W, dtype=torch.float32)
    h = (A * torch.sin(2 * math.pi * x / P))[None].expand(16, W).contiguous()
    slope = A * 2 * math.pi / P * torch.cos(2 * math.pi * x / P)
    exact = ((-slope * math.sin(theta) + math.cos(theta)) / torch.sqrt(1 + slope**2)).clamp_min(0)
    configs = torch.tensor([[theta, 0.0, 0.0, 0.0]])
    err = {
        interp: (render(h, torch.ones(1, 16, W), configs, shadows=False, interpolation=interp).images[0, 0, 5] - exact)
        .abs()
        .max()
        .item()
        for interp in ("bilinear", "bicubic")
    }
    assert err["bicubic"] < 0.5 * err["bilinear"]
    assert err["bicubic"] < 0.006


def test_bicubic_flat_plane_is_exact_and_marchers_agree():
    albedo = torch.rand(3, 16, 20, generator=gen(2))
    configs = cfg([45, 90, 60, 0], [70, 200, 30, 300])
    res = render(torch.zeros(16, 20), albedo, configs, interpolation="bicubic")
    expected = albedo[None] * torch.cos(configs[:, 0].double()).float()[:, None, None, None]
    torch.testing.assert_close(res.images, expected, atol=1e-5, rtol=0)
    h = bumps((32, 32), seed=3, amplitude=4.0, feature_size=6.0)
    configs = cfg([60, 30, 45, 200], [75, 300, 0, 0])
    a = render(h, torch.ones(1, 32, 32), configs, interpolation="bicubic")
    b = render(h, torch.ones(1, 32, 32), configs, interpolation="bicubic", method="fixed", step=0.05)
    assert (a.shadow == b.shadow).float().mean() >= 0.995


def test_unknown_interpolation_is_refused():
    with pytest.raises(ValueError, match="interpolation"):
        render(torch.zeros(8, 8), torch.ones(1, 8, 8), cfg([30, 0, 0, 0]), interpolation="nearest")


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"boundary": "clamp"},
        {"shadows": False},
        {"interpolation": "bicubic"},
        {"chunk": 3 * 18 * 16},
        {"brdf": Brdf(specular=0.15, roughness=0.3), "boundary": "clamp", "chunk": 1},
    ],
)
def test_configurations_sharing_a_view_render_as_they_do_one_by_one(options):
    # Views repeated in mixed order: the render marches each view once and shares its hits.
    g = torch.Generator().manual_seed(3)
    height = bumps((18, 16), seed=2, amplitude=2.0)
    albedo = torch.rand(3, 18, 16, generator=g)
    views = torch.deg2rad(torch.tensor([[35.0, 40.0], [0.0, 0.0], [60.0, 200.0], [50.0, 90.0]]))
    lights = torch.deg2rad(torch.tensor([[20.0, 10.0], [70.0, 300.0], [0.0, 0.0], [55.0, 180.0]]))
    view, light = torch.randint(0, 4, (13,), generator=g), torch.randint(0, 4, (13,), generator=g)
    configs = torch.cat((lights[light], views[view]), 1)
    assert len(set(view.tolist())) == 4 and not torch.equal(view, view.sort().values)
    together = render(height, albedo, configs, **options)
    # Each configuration beside one of a view of its own and the largest angles (boundary
    # "clamp" pads the map by the reach of the steepest ray of a call): no view is shared.
    anchor = torch.deg2rad(torch.tensor([[70.0, 1.0, 60.0, 7.0]]))
    alone = [render(height, albedo, torch.cat((anchor, configs[i : i + 1])), **options) for i in range(len(configs))]
    for field in ("images", "hit", "shadow"):
        assert torch.equal(getattr(together, field), torch.cat([getattr(a, field)[1:] for a in alone]))


def _fresnel(c: float, n: float) -> float:
    """Unpolarised Fresnel reflectance from air into index n at incidence cosine c (textbook)."""
    t = math.sqrt(1 - (1 - c * c) / n**2)
    return 0.5 * (((c - n * t) / (c + n * t)) ** 2 + ((n * c - t) / (n * c + t)) ** 2)


def test_a_clear_coat_keeps_normal_incidence_and_follows_fresnel_at_grazing_angles():
    # Analytic: a flat white plane, albedo 1, under a coat of index 1.5 (F(1) = 0.04).
    from btftorch.brdf import fresnel_dielectric

    assert fresnel_dielectric(torch.tensor(1.0), 1.5).item() == pytest.approx(0.04, abs=1e-6)
    assert fresnel_dielectric(torch.tensor(1e-4), 1.5).item() == pytest.approx(1.0, abs=1e-3)
    brewster = math.cos(math.atan(1.5))  # the p-polarised half vanishes there
    assert fresnel_dielectric(torch.tensor(brewster), 1.5).item() == pytest.approx(_fresnel(brewster, 1.5), rel=1e-5)
    height, albedo = torch.zeros(8, 8), torch.ones(1, 8, 8)
    coat, plain = Brdf(coating=1.5), Brdf()
    assert render(height, albedo, cfg((0.0, 0.0, 0.0, 0.0)), brdf=coat).images == pytest.approx(1.0, abs=1e-6)
    # Light at 60 deg, view at 75 deg: the diffuse term times T(cos 60) T(cos 75) / T(1)^2, T = 1 - F.
    oblique = cfg((60.0, 0.0, 75.0, 180.0))
    cos_v = math.cos(math.radians(75))
    through = (1 - _fresnel(0.5, 1.5)) * (1 - _fresnel(cos_v, 1.5)) / 0.96**2
    assert through < 0.8
    coated, bare = (render(height, albedo, oblique, brdf=b).images for b in (coat, plain))
    assert coated == pytest.approx(through * bare, rel=1e-5)
    # The lobe: times F(l . h) / F(1), above 1 toward grazing.
    light = torch.tensor([math.sin(math.radians(60)), 0.0, 0.5])
    view = torch.tensor([-math.sin(math.radians(75)), 0.0, cos_v])
    cos_lh = float(torch.nn.functional.normalize(light + view, dim=0) @ light)
    reflected = _fresnel(cos_lh, 1.5) / 0.04
    assert reflected > 1
    glossy = [
        render(height, 0 * albedo, oblique, brdf=Brdf(specular=0.3, roughness=0.3, coating=c)).images for c in (1.5, 0)
    ]
    assert glossy[0] == pytest.approx(reflected * glossy[1], rel=1e-4)
