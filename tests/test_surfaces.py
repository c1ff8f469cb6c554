"""Known-answer tests of functionally defined surfaces (btftorch.surfaces).

World frame right-handed; the parametric base surfaces' tangent frames are the surface frame
of CONVENTIONS.md (tangent = x, bitangent = y, normal = z); table texel (column, row) =
(u * scale, -v * scale), periodic.
"""

from __future__ import annotations

import math

import pytest
import torch

from btftorch import render as heightfield
from btftorch import surfaces as S
from btftorch.conventions import direction
from btftorch.errors import BtfInputError
from btftorch.metrics import psnr
from btftorch.procedural import make_height


def gen(seed):
    return torch.Generator().manual_seed(seed)


def unit(x):
    return x / x.norm(dim=-1, keepdim=True)


# ----------------------------------------------------------------------------- quadrics


def _rays_at(target, n, seed, spread=0.0):
    """n rays (float64) from random points 10 units away toward target + noise of `spread`."""
    g = gen(seed)
    origin = unit(torch.randn(n, 3, generator=g, dtype=torch.float64)) * 10
    aim = target + spread * torch.randn(n, 3, generator=g, dtype=torch.float64)
    return origin, unit(aim - origin)


def _sphere_t(origin, d, r):
    """Nearest positive root of |o + t d| = r (unit d), inf on a miss."""
    b = (origin * d).sum(-1)
    disc = b * b - (origin * origin).sum(-1) + r * r
    t0 = -b - disc.clamp_min(0).sqrt()
    t1 = -b + disc.clamp_min(0).sqrt()
    t = torch.where(t0 > 0, t0, t1)
    return torch.where((disc >= 0) & (t > 0), t, math.inf)


def test_sphere_intersections_and_normals_match_closed_form():
    o, d = _rays_at(torch.zeros(3, dtype=torch.float64), 500, 0, spread=2.0)
    t = S.intersect(S.sphere(1.5), o, d)
    expected = _sphere_t(o, d, 1.5)
    assert torch.equal(torch.isinf(t), torch.isinf(expected))
    hit = torch.isfinite(t)
    assert 50 < int(hit.sum()) < 450  # both hits and misses are exercised
    torch.testing.assert_close(t[hit], expected[hit], rtol=0, atol=1e-10)
    p = o[hit] + t[hit, None] * d[hit]
    torch.testing.assert_close(p.norm(dim=1), torch.full((int(hit.sum()),), 1.5, dtype=torch.float64))
    torch.testing.assert_close(S.normal(S.sphere(1.5), p), p / 1.5)
    # From the centre every ray leaves through the surface at t = r.
    centre = torch.zeros(4, 3, dtype=torch.float64)
    torch.testing.assert_close(
        S.intersect(S.sphere(1.5), centre, unit(torch.randn(4, 3, generator=gen(1), dtype=torch.float64))),
        torch.full((4,), 1.5, dtype=torch.float64),
    )


def test_cylinder_intersections_and_normals_match_closed_form():
    o, d = _rays_at(torch.zeros(3, dtype=torch.float64), 500, 2, spread=1.5)
    t = S.intersect(S.cylinder(0.8), o, d)
    # Closed form in the xz plane: |(o + t d)_xz| = r.
    oxz, dxz = o[:, [0, 2]], d[:, [0, 2]]
    a, b, c = (dxz * dxz).sum(1), (oxz * dxz).sum(1), (oxz * oxz).sum(1) - 0.64
    disc = b * b - a * c
    t0, t1 = (-b - disc.clamp_min(0).sqrt()) / a, (-b + disc.clamp_min(0).sqrt()) / a
    nearest = torch.where(t0 > 0, t0, t1)  # an origin near the y axis starts inside
    expected = torch.where((disc >= 0) & (nearest > 0), nearest, math.inf)
    assert torch.equal(torch.isinf(t), torch.isinf(expected))
    hit = torch.isfinite(t)
    assert 50 < int(hit.sum()) < 450
    torch.testing.assert_close(t[hit], expected[hit], rtol=0, atol=1e-10)
    p = o[hit] + t[hit, None] * d[hit]
    n_expected = torch.stack((p[:, 0], torch.zeros_like(p[:, 0]), p[:, 2]), 1) / 0.8
    torch.testing.assert_close(S.normal(S.cylinder(0.8), p), n_expected)
    # A ray along the axis never meets the wall.
    along = S.intersect(S.cylinder(0.8), torch.tensor([[0.1, -5.0, 0.2]]), torch.tensor([[0.0, 1.0, 0.0]]))
    assert torch.isinf(along).all()


def test_plane_intersections_and_normals():
    o = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 2.0], [5.0, 1.0, 1.0], [0.0, 0.0, -1.0]], dtype=torch.float64)
    d = unit(torch.tensor([[0.0, 0.0, -1.0], [1.0, 0.0, -1.0], [1.0, 1.0, 0.0], [0.0, 1.0, 1.0]], dtype=torch.float64))
    t = S.intersect(S.plane(), o, d)
    torch.testing.assert_close(t[:2], torch.tensor([3.0, 2.0 * math.sqrt(2.0)], dtype=torch.float64))
    assert torch.isinf(t[2])  # parallel
    torch.testing.assert_close(t[3], torch.tensor(math.sqrt(2.0), dtype=torch.float64))  # from below
    torch.testing.assert_close(
        S.normal(S.plane(), torch.randn(5, 3, generator=gen(3))), torch.tensor([[0.0, 0.0, 1.0]] * 5)
    )
    assert torch.isinf(S.intersect(S.plane(), torch.tensor([[0.0, 0.0, 1.0]]), torch.tensor([[0.0, 0.0, 1.0]])))


def test_a_general_quadric_ellipsoid_is_a_scaled_sphere():
    axes = torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64)
    q = S.Quadric(((0.25, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 4.0)), (0.0, 0.0, 0.0), -1.0)
    o, d = _rays_at(torch.zeros(3, dtype=torch.float64), 400, 4, spread=1.0)
    t = S.intersect(q, o, d)
    # (o + t d) / axes on the unit sphere: the same t for the scaled ray (not unit length).
    so, sd = o / axes, d / axes
    b, a, c = (so * sd).sum(1), (sd * sd).sum(1), (so * so).sum(1) - 1
    disc = b * b - a * c
    t0 = (-b - disc.clamp_min(0).sqrt()) / a
    expected = torch.where((disc >= 0) & (t0 > 0), t0, math.inf)
    assert torch.equal(torch.isinf(t), torch.isinf(expected))
    hit = torch.isfinite(t)
    assert 50 < int(hit.sum()) < 350
    torch.testing.assert_close(t[hit], expected[hit], rtol=0, atol=1e-10)
    p = o[hit] + t[hit, None] * d[hit]
    torch.testing.assert_close(S.normal(q, p), unit(p / axes**2))


def test_a_general_quadric_paraboloid_dome():
    q = S.Quadric(((0.25, 0.0, 0.0), (0.0, 0.25, 0.0), (0.0, 0.0, 0.0)), (0.0, 0.0, 1.0), 0.0)
    o = torch.tensor([[0.0, 0.0, 5.0], [2.0, 0.0, 5.0]], dtype=torch.float64)
    t = S.intersect(q, o, torch.tensor([[0.0, 0.0, -1.0]] * 2, dtype=torch.float64))
    # z = -0.5 (x^2 + y^2) / 2: apex at 0, -1 at x = 2.
    torch.testing.assert_close(t, torch.tensor([5.0, 6.0], dtype=torch.float64))
    n = S.normal(q, torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, -1.0]], dtype=torch.float64))
    torch.testing.assert_close(
        n,
        torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], dtype=torch.float64)
        / torch.tensor([[1.0], [math.sqrt(2.0)]], dtype=torch.float64),
    )


@pytest.mark.parametrize("kind", ["sphere", "cylinder", "plane"])
def test_parameterization_frames(kind):
    r = 2.0
    q = {"sphere": S.sphere(r), "cylinder": S.cylinder(r), "plane": S.plane()}[kind]
    g = gen(5)
    lon = (torch.rand(200, generator=g, dtype=torch.float64) * 2 - 1) * 3.0
    lat = (torch.rand(200, generator=g, dtype=torch.float64) * 2 - 1) * 1.4
    if kind == "sphere":
        p = r * torch.stack((lat.cos() * lon.sin(), lat.sin(), lat.cos() * lon.cos()), 1)
        u_exp, v_exp = r * lon, r * lat
    elif kind == "cylinder":
        p = torch.stack((r * lon.sin(), lat * 3, r * lon.cos()), 1)
        u_exp, v_exp = r * lon, lat * 3
    else:
        p = torch.stack((lon * 5, lat * 5, torch.zeros_like(lon)), 1)
        u_exp, v_exp = lon * 5, lat * 5
    f = S.parameterize(q, p)
    torch.testing.assert_close(f.u, u_exp)
    torch.testing.assert_close(f.v, v_exp)
    torch.testing.assert_close(f.normal, S.normal(q, p))
    torch.testing.assert_close(torch.linalg.cross(f.tangent, f.bitangent), f.normal)
    eye = torch.eye(3, dtype=torch.float64).expand(200, 3, 3)
    basis = torch.stack((f.tangent, f.bitangent, f.normal), 1)
    torch.testing.assert_close(basis @ basis.transpose(1, 2), eye)
    # tangent and bitangent are the directions of dp/du and dp/dv.
    if kind != "plane":
        ahead = lon + 1e-6 / r  # u a little larger
        if kind == "sphere":
            moved = r * torch.stack((lat.cos() * ahead.sin(), lat.sin(), lat.cos() * ahead.cos()), 1)
        else:
            moved = torch.stack((r * ahead.sin(), lat * 3, r * ahead.cos()), 1)
        torch.testing.assert_close(unit(moved - p), f.tangent, atol=1e-5, rtol=0)
    # Off-surface points map to their foot along the normal.
    torch.testing.assert_close(S.parameterize(q, p + 0.3 * f.normal).u, f.u)


# ----------------------------------------------------------------------------- LOD maps


@pytest.mark.parametrize("shape", [(16, 16), (12, 20), (8, 32)])
def test_lod_levels_are_maxima_of_the_level_below(shape):
    table = torch.randn(*shape, generator=gen(6)) + 3.0
    lod = S.build_lod(table, scale=1.0, amplitude=1.0)
    assert lod.offset == pytest.approx(float(table.min()))
    assert float(lod.table.min()) == 0.0
    n = len(lod.levels) - 1
    assert [tuple(lv.shape) for lv in lod.levels] == [(1 << k, 1 << k) for k in range(n + 1)]
    side = 1 << n
    for s in shape:  # a power-of-two side divides 2^n; any other is at most half of it
        assert side % s == 0 if s & (s - 1) == 0 else side >= 2 * s
    rr, cc = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    assert torch.equal(lod.levels[n], lod.table[rr % shape[0], cc % shape[1]])
    for k in range(n, 0, -1):
        fine = lod.levels[k]
        four = torch.stack((fine[0::2, 0::2], fine[0::2, 1::2], fine[1::2, 0::2], fine[1::2, 1::2]))
        assert torch.equal(lod.levels[k - 1], four.amax(0))
    assert lod.levels[0].item() == float(lod.table.max())


@pytest.mark.parametrize("interpolation", ["bilinear", "bicubic"])
@pytest.mark.parametrize("shape", [(16, 16), (12, 20)])
def test_lod_bound_never_below_the_true_max(shape, interpolation):
    scale = 1.7
    lod = S.build_lod(torch.rand(*shape, generator=gen(7)) * 4, scale=scale, amplitude=1.0)
    g = gen(8)
    n = 300
    # Rectangles from a fraction of a texel to more than a period, anywhere (negative too).
    size = (
        torch.exp(torch.empty(n, 2, dtype=torch.float64).uniform_(math.log(0.05), math.log(30.0), generator=g)) / scale
    )
    lo = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 60 - 30) / scale
    hi = lo + size
    bound = S.lod_bound(lod, lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1], interpolation=interpolation)
    m = 41
    f = torch.linspace(0, 1, m, dtype=torch.float64)
    us = lo[:, 0, None] + f * size[:, 0, None]
    vs = lo[:, 1, None] + f * size[:, 1, None]
    dense = S.sample(
        lod, us[:, :, None].expand(n, m, m).float(), vs[:, None, :].expand(n, m, m).float(), interpolation=interpolation
    ).amax((1, 2))
    assert (bound >= dense - 1e-5).all()
    assert (bound <= float(lod.levels[0]) * (1 + 9 / 32) + 1e-6).all()
    if interpolation == "bilinear":
        assert (bound <= float(lod.levels[0]) + 1e-6).all()
        # Below the finest level the bound is the interpolant's exact max (the dense grid
        # holds the rectangle's corners, where a one-cell rectangle's max lies).
        one_cell = ((torch.floor(hi * scale) - torch.floor(lo * scale)) == 0).all(1) & (size < 0.9 / scale).all(1)
        assert one_cell.sum() > 5
        torch.testing.assert_close(bound[one_cell], dense[one_cell], atol=1e-5, rtol=0)
        # Small rectangles get local bounds, not the global max.
        small = (size * scale < 1.5).all(1)
        assert (bound[small] < float(lod.levels[0]) - 0.1).float().mean() > 0.3


def test_sample_interpolates_between_texel_centres():
    table = torch.tensor([[0.0, 1.0, 2.0, 3.0], [4.0, 5.0, 6.0, 7.0]])
    lod = S.build_lod(table, scale=2.0, amplitude=1.0)
    # texel (column, row) = (2u, -2v): texel (1, 0) at u = 0.5; halfway to row 1 at v = -0.25.
    got = S.sample(lod, torch.tensor([0.5, 0.25, 0.5, 2.0]), torch.tensor([0.0, 0.0, -0.25, 0.0]))
    torch.testing.assert_close(got, torch.tensor([1.0, 0.5, 3.0, 0.0]))
    # Catmull-Rom goes through the texel centres.
    torch.testing.assert_close(
        S.sample(lod, torch.tensor([0.5, 1.0]), torch.tensor([-0.5, 0.0]), interpolation="bicubic"),
        torch.tensor([5.0, 2.0]),
    )


# ----------------------------------------------------------------------------- rendering


def _scene(kind):
    if kind == "sphere":
        return S.sphere(40.0), S.Camera(position=(0.0, 10.0, 130.0), look_at=(0.0, 0.0, 0.0), fov=math.radians(40))
    if kind == "cylinder":
        return S.cylinder(30.0), S.Camera(position=(0.0, 25.0, 110.0), look_at=(0.0, 0.0, 0.0), fov=math.radians(45))
    return S.plane(), S.Camera(
        position=(0.0, -50.0, 40.0), look_at=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov=math.radians(60)
    )


@pytest.mark.parametrize("kind", ["sphere", "cylinder", "plane"])
def test_lod_ray_caster_agrees_with_fixed_steps(kind):
    q, cam = _scene(kind)
    lod = S.build_lod(make_height("bumps", (32, 32), seed=0, amplitude=4.0), scale=1.0, amplitude=1.0)
    light = (-0.6, 0.7, 0.35)
    albedo = torch.tensor([0.7, 0.5, 0.3])
    a = S.render_geometric(q, lod, cam, light, albedo=albedo, method="lod", step=0.05, size=(40, 40))
    b = S.render_geometric(q, lod, cam, light, albedo=albedo, method="fixed", step=0.05, size=(40, 40))
    assert a.images.shape == (3, 40, 40) and a.mask.shape == (40, 40)
    assert (a.mask == b.mask).float().mean() >= 0.995
    both = a.mask & b.mask
    assert both.float().mean() > 0.3
    near = (a.point - b.point).norm(dim=0)[both] < 0.05
    assert near.float().mean() >= 0.99
    assert psnr(a.images[None], b.images[None]) > 35
    assert (a.shadow ^ b.shadow)[both].float().mean() < 0.01
    assert a.shadow[both].any()  # the scene casts shadows
    # The LOD marcher does less work than the fixed steps.
    assert a.view_steps + a.shadow_steps < (b.view_steps + b.shadow_steps) / 3


@pytest.mark.parametrize("kind", ["sphere", "cylinder", "plane"])
def test_flat_perturbation_renders_the_plain_base_surface(kind):
    q, cam = _scene(kind)
    cam = S.Camera(position=cam.position, look_at=cam.look_at, up=cam.up, orthographic=True, width=100.0)
    lod = S.build_lod(torch.full((8, 8), 2.5), scale=1.0, amplitude=1.0)
    light = torch.tensor([-0.3, 0.5, 0.8], dtype=torch.float64)
    r = S.render_geometric(q, lod, cam, light, albedo=0.6, size=(24, 24))
    o, d = S.camera_rays(cam, size=(24, 24))
    t = S.intersect(q, o, d)
    hit = torch.isfinite(t)
    assert torch.equal(r.mask.reshape(-1), hit)
    p = o[hit] + t[hit, None] * d[hit]
    n = S.normal(q, p)
    expected = torch.zeros(24 * 24)
    expected[hit] = (0.6 * (n @ (light / light.norm())).clamp_min(0)).float()
    torch.testing.assert_close(r.images[0].reshape(-1), expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(r.point.reshape(3, -1).T[hit], p.float(), atol=1e-3, rtol=0)
    assert not r.shadow.any()


def test_plane_matches_the_heightfield_renderer():
    """Top view of a displaced plane = btftorch.render's rectified image at theta_v = 0."""
    height = make_height("stones", (32, 32), seed=1)
    albedo = torch.rand(3, 32, 32, generator=gen(9)) * 0.8 + 0.1
    theta_l, phi_l = math.radians(50), math.radians(30)
    ref = heightfield.render(height, albedo, torch.tensor([[theta_l, phi_l, 0.0, 0.0]]))
    # Pixel (r, c) looks straight down at texel (c, r): x = c, y = -r.
    cam = S.Camera(position=(15.5, -15.5, 50.0), look_at=(15.5, -15.5, 0.0), orthographic=True, width=32.0)
    light = direction(torch.tensor(theta_l), torch.tensor(phi_l))
    lod = S.build_lod(height, scale=1.0, amplitude=1.0)
    r = S.render_geometric(S.plane(), lod, cam, light, albedo=albedo, step=0.02, size=(32, 32))
    assert r.mask.all()
    torch.testing.assert_close(r.point[2], height - height.min(), atol=1e-3, rtol=0)
    # render lists cast shadows on points facing away from the light too; here they are shading.
    lit = (r.normal * light[:, None, None]).sum(0) > 0
    assert (r.shadow == ref.shadow[0])[lit].float().mean() > 0.99
    assert psnr(r.images[None], ref.images) > 40


def test_trace_base_plane_orthographic_is_one_configuration():
    theta_v, phi_v = math.radians(40), math.radians(120)
    view = direction(torch.tensor(theta_v), torch.tensor(phi_v)).tolist()
    cam = S.Camera(
        position=tuple(10 * x for x in view), look_at=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), orthographic=True, width=6.0
    )
    theta_l, phi_l = math.radians(60), math.radians(300)
    light = direction(torch.tensor(theta_l), torch.tensor(phi_l))
    tr = S.trace_base(S.plane(), cam, light, size=(9, 11))
    assert tr.mask.all()
    expected = torch.tensor([theta_l, phi_l, theta_v, phi_v])
    torch.testing.assert_close(tr.configs, expected.expand(9, 11, 4), atol=1e-5, rtol=0)
    # uv are the plane's x, y; the image centre looks at the look-at point.
    torch.testing.assert_close(tr.uv, tr.point[:2])
    assert tr.point[2].abs().max() < 1e-5
    assert tr.point[:, 4, 5].abs().max() < 1e-5


def test_trace_base_sphere_view_angle_is_the_incidence_angle():
    cam = S.Camera(position=(0.0, 0.0, 10.0), orthographic=True, width=3.0)
    tr = S.trace_base(S.sphere(1.0), cam, (0.0, 0.0, 1.0), size=(15, 15))
    assert tr.mask[7, 7] and not tr.mask[0, 0]
    n_z = tr.point[2][tr.mask]  # unit sphere: the normal is the point
    torch.testing.assert_close(tr.configs[..., 2][tr.mask], torch.arccos(n_z.clamp(-1, 1)), atol=1e-4, rtol=0)
    # Light and view come from the same direction here.
    torch.testing.assert_close(tr.configs[..., 0], tr.configs[..., 2], atol=1e-5, rtol=0)
    assert (tr.configs[~tr.mask] == 0).all()


# ----------------------------------------------------------------------------- bad input


def test_bad_input_gets_clear_value_errors():
    lod = S.build_lod(torch.zeros(4, 4), scale=1.0, amplitude=1.0)
    cam = S.Camera()
    cases = [
        (lambda: S.Quadric(((1.0, 2.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))), "symmetric"),
        (lambda: S.Quadric(kind="sphere", radius=1.0), "preset"),
        (lambda: S.sphere(-1.0), "sphere radius must be a positive"),
        (lambda: S.cylinder(0.0), "cylinder radius must be a positive"),
        (lambda: S.intersect(S.sphere(1.0), torch.zeros(3, 2), torch.ones(3, 2)), r"origin must be \(\.\.\., 3\)"),
        (lambda: S.intersect(S.sphere(1.0), torch.zeros(1, 3), torch.zeros(1, 3)), "direction must be nonzero"),
        (lambda: S.parameterize(S.Quadric(kind="general"), torch.zeros(1, 3)), "plane, sphere, cylinder"),
        (lambda: S.build_lod(torch.zeros(4), scale=1.0, amplitude=1.0), r"\(H, W\)"),
        (lambda: S.build_lod(torch.full((2, 2), math.nan), scale=1.0, amplitude=1.0), "NaN"),
        (lambda: S.build_lod(torch.zeros(2, 2), scale=0.0, amplitude=1.0), "scale must be a positive"),
        (lambda: S.build_lod(torch.zeros(2, 2), scale=1.0, amplitude=-1.0), "amplitude must be"),
        (lambda: S.build_lod(torch.zeros(3000, 4), scale=1.0, amplitude=1.0), "too large"),
        (lambda: S.lod_bound(lod, torch.ones(1), torch.zeros(1), torch.zeros(1), torch.zeros(1)), "u0 <= u1"),
        (lambda: S.sample(lod, torch.zeros(1), torch.zeros(1), interpolation="nearest"), "interpolation"),
        (lambda: S.Camera(position=(0.0, 0.0, 0.0)), "look_at must differ"),
        (lambda: S.Camera(up=(0.0, 0.0, 1.0)), "parallel"),
        (lambda: S.Camera(fov=0.0), "fov"),
        (lambda: S.Camera(orthographic=True, width=0.0), "width"),
        (lambda: S.render_geometric(S.Quadric(kind="general"), lod, cam, (0, 0, 1)), "plane, sphere, cylinder"),
        (lambda: S.render_geometric(S.plane(), lod, cam, (0, 0, 1), method="exact"), "method"),
        (lambda: S.render_geometric(S.plane(), lod, cam, (0, 0, 1), step=0.0), "step"),
        (lambda: S.render_geometric(S.plane(), lod, cam, (0, 0, 1), size=(0, 4)), "size"),
        (lambda: S.render_geometric(S.plane(), lod, cam, (0, 0, 0)), "light_dir"),
        (lambda: S.render_geometric(S.plane(), lod, cam, (0, 0, 1), albedo=torch.ones(3, 4)), "albedo"),
        (lambda: S.trace_base(S.Quadric(kind="general"), cam, (0, 0, 1), size=(2, 2)), "plane, sphere, cylinder"),
    ]
    for call, message in cases:
        with pytest.raises(BtfInputError, match=message):
            call()
