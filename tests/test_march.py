"""Termination and agreement of the two ray marchers (issue 14): every ray ends within the
stated bound of steps, on any height map and in any direction, and the max-mipmap traversal
finds the hits the fixed-step reference finds.

The case that hung a default job: a shadow ray whose horizontal length passed 2048 texels
(a diverging height-from-shading estimate with a relief of 650 texels) found its hit, was
stepped once more before the batch was compacted, and came back to t_max + 1e-4, which
float32 rounds to t_max: never done.
"""

from __future__ import annotations

import math

import pytest
import torch

from btftorch import heightfield as H
from btftorch import march as M
from btftorch import maxlod as ML
from btftorch import maxmip as MM
from btftorch import render as R
from btftorch import surfaces as S
from btftorch.errors import BtfInputError
from btftorch.procedural import bumps


def cfg(*rows):
    """Configurations (N, 4) in radians from rows of degrees (theta_l, phi_l, theta_v, phi_v)."""
    return torch.deg2rad(torch.tensor(rows, dtype=torch.float64)).to(torch.float32)


def _pit(relief: float, shape=(16, 16)) -> torch.Tensor:
    """A plateau at +relief with one texel sunk to -relief: rays from the pit's floor toward a
    low light are blocked at once, after a march whose length is about 2 relief tan(theta)."""
    height = torch.full(shape, relief)
    height[2, 4] = -relief
    return height


def test_a_hit_ray_past_2048_texels_stays_done():
    height = _pit(326.0)
    pyr = MM.build_max_mipmap(height)
    # The recorded ray: from the pit floor toward a light at 73.7 deg, 2227 texels long.
    rays = MM.Rays(*(torch.tensor([x]) for x in (4.0, 2.0, -325.6577, -0.8722167, 0.4891196, 0.2928146, 2226.9526)))
    t, steps = R.march_maxmip(pyr, rays)
    assert torch.isfinite(t).all() and t.item() < 1.0  # blocked by the pit's wall
    assert steps <= int(MM.march_steps_bound(rays.t_max, rays.du, rays.dv, pyr.offsets.numel() - 1)) + 4
    # A done ray is left alone by every later step, at any length.
    packed = MM.pack_rays(rays)
    consts = (pyr.flat, pyr.offsets, pyr.widths, pyr.rows, pyr.corners, *pyr.size, pyr.offsets.numel() - 1)
    for t_max in (10.0, 2226.9526, 3e7):
        packed[6] = t_max
        parked = torch.tensor([[2 * t_max + 1], [0.0], [0.5]])
        assert torch.equal(MM.maxmip_step(packed, parked, *consts), parked)
    # The whole render of that map under low lights ends (it hung before).
    result = R.render(height, torch.ones(1, *height.shape), cfg([73.7, 150.7, 0, 0], [85, 10, 0, 0]))
    assert result.shadow[:, 2, 4].all()


def _maps(seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "smooth": bumps((24, 40), seed=seed, amplitude=3.0, feature_size=5.0),
        "steep": 6.0 * (torch.rand(6, 10, generator=g) > 0.5).float().repeat_interleave(4, 0).repeat_interleave(4, 1),
        "spiky": 8.0 * (torch.rand(24, 40, generator=g) > 0.95).float(),
        "constant": torch.full((24, 40), 2.5),
        "tiny": 1e-4 * torch.rand(24, 40, generator=g),
        "huge": bumps((16, 16), seed=seed, amplitude=150.0, feature_size=3.0),
    }


# Light and view directions: axis-aligned and diagonal azimuths, one a hair off an axis.
DIRECTIONS = ([45, 0, 0, 0], [60, 90, 30, 180], [75, 45, 60, 225], [70, 180, 75, 0], [20, 333.3, 70, 90.0001])
#: Grazing ones (89.9 deg), for the max-mipmap marcher alone (the fixed step would crawl).
GRAZING = ([89.9, 270, 45, 90], [30, 135, 89.9, 315], [89.9, 0, 89.9, 180])
MAPS = ["smooth", "steep", "spiky", "constant", "tiny", "huge"]


def _steepest(height: torch.Tensor) -> float:
    return float(max((height - height.roll(1, d)).abs().max() for d in (0, 1)))


@pytest.mark.parametrize("boundary", ["periodic", "clamp"])
@pytest.mark.parametrize("name", MAPS)
def test_every_ray_ends_and_agrees_with_the_fixed_step_reference(name, boundary):
    height = _maps(0)[name]
    # The huge relief is steep too (slopes near 60): a finer reference, fewer directions.
    configs = cfg(*(DIRECTIONS[:3] if name == "huge" else DIRECTIONS))
    albedo = torch.ones(1, *height.shape)
    step = 0.02 if name == "huge" else 0.05
    a = R.render(height, albedo, configs, boundary=boundary)  # raises past the bound
    b = R.render(height, albedo, configs, boundary=boundary, method="fixed", step=step)
    # Hits agree within the reference's step, horizontally (a sliver thinner than a step
    # escapes the reference: rare).
    close = ((a.hit[:, :2] - b.hit[:, :2]).abs().amax(1) <= step + 1e-3).float()
    assert close.mean() >= 0.995, close.mean((1, 2)).tolist()
    # The max-mipmap hit is never behind the reference's: view rays descend, so it is higher
    # (up to the reference's bisection, 10 halvings of a step, times the slope).
    tolerance = 1e-4 + _steepest(height) * step / 2**9
    assert (a.hit[:, 2] >= b.hit[:, 2] - tolerance).float().mean() >= 0.999
    # Whatever the reference sees in shadow, the max-mipmap marcher does too.
    assert ((~a.shadow) & b.shadow).float().mean() <= 1e-3
    assert (a.shadow == b.shadow).float().mean() >= 0.99


@pytest.mark.parametrize("name", [m for m in MAPS if m != "huge"])
def test_grazing_rays_end_on_their_view_ray(name):
    height = _maps(1)[name]
    # At most one texel of relief: a grazing ray still travels 573 texels, crossing the map
    # some twenty times.
    height = height / max(1.0, float(height.max() - height.min()))
    configs = cfg(*GRAZING)
    result = R.render(height, torch.ones(1, *height.shape), configs)  # the old marcher hung on "steep"
    rows, cols = torch.meshgrid(
        torch.arange(height.shape[0], dtype=torch.float32),
        torch.arange(height.shape[1], dtype=torch.float32),
        indexing="ij",
    )
    hu, hv, hz = result.hit.unbind(1)
    for i in range(len(GRAZING)):
        # Rectified pixel (r, c) sees along the line through (c, r, 0) toward the camera:
        # (c, r) + z tan(theta_v) (cos phi_v, -sin phi_v); tan of the float32 angle the renderer
        # was given (it is that sensitive near 90 deg).
        tv, pv = float(configs[i, 2]), float(configs[i, 3])
        along = (hu[i] - cols) * math.cos(pv) - (hv[i] - rows) * math.sin(pv)
        across = (hu[i] - cols) * math.sin(pv) + (hv[i] - rows) * math.cos(pv)
        travel = float((along.abs() + across.abs()).max())
        # float32 positions after `travel` texels, times the slope the hit lies on
        tolerance = 1e-5 + 4e-6 * travel * (1 + _steepest(height))
        assert (along / math.tan(tv) - hz[i]).abs().max() <= tolerance, i
        assert across.abs().max() <= 1e-5 * (1 + travel), i


def test_the_cost_of_a_huge_relief_is_refused_before_marching():
    height = torch.zeros(32, 32)
    height[8:16, 8:16] = 1e6  # heights of 10^6 texels on a 32 x 32 map: a unit mistake
    with pytest.raises(BtfInputError, match=r"relief of 1e\+06 texels.*marching steps"):
        R.render(height, torch.ones(1, 32, 32), cfg([60, 0, 0, 0]))
    steps, travel = R.march_cost(1e6, cfg([60, 0, 0, 0]), levels=5)
    assert steps > R.MAX_STEPS and travel == pytest.approx(1e6 * math.tan(math.radians(60)), rel=1e-5)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_heights_are_refused_at_the_boundary(bad):
    height = torch.zeros(8, 8)
    height[3, 3] = bad
    with pytest.raises(BtfInputError, match="finite"):
        R.render(height, torch.ones(1, 8, 8), cfg([30, 0, 0, 0]))


@pytest.mark.parametrize("method", ["lod", "fixed"])
@pytest.mark.parametrize("shape", ["plane", "sphere", "cylinder"])
def test_the_surface_caster_ends_within_its_bound_at_grazing_light(shape, method):
    table = bumps((16, 16), seed=1, amplitude=4.0, feature_size=3.0)
    lod = S.build_lod(table, scale=8.0, amplitude=0.5 / 8.0)
    camera = S.Camera(position=(0.0, 0.3, 4.0), orthographic=True, width=2.5)
    quadric = {"plane": S.plane(), "sphere": S.sphere(1.0), "cylinder": S.cylinder(1.0)}[shape]
    light = (math.sin(math.radians(89.9)), 0.0, math.cos(math.radians(89.9)))
    result = S.render_geometric(quadric, lod, camera, light, size=(12, 12), method=method, step=0.1)
    assert result.mask.any()
    length = 4 * sum(table.shape) / lod.scale  # the longest ray: an open shell's cap
    assert ML.march_iterations_bound(length, 0.1 / lod.scale, 20) < 10**5


# ----------------------------------------------------------------------------- the shared core


def test_the_samplers_agree_and_pass_through_the_texel_centres():
    g = torch.Generator().manual_seed(3)
    table = torch.rand(6, 10, generator=g)
    col = torch.cat((torch.rand(200, generator=g) * 60 - 30, torch.tensor([0.0, 10.0, -1e-9, 9.9999999])))
    row = torch.cat((torch.rand(200, generator=g) * 36 - 18, torch.tensor([0.0, 6.0, 5.9999999, -1e-9])))
    fast = H.bilinear_corners(H.neighbourhoods(table, 2), tuple(table.shape), col, row)
    torch.testing.assert_close(fast, H.bilinear(table[..., None], col, row)[:, 0], atol=1e-6, rtol=0)
    # A bilinear value lies between its four corners, and a wrapped copy of a point reads alike.
    assert (fast >= 0).all() and (fast <= 1).all()
    torch.testing.assert_close(
        H.bilinear(table[..., None], col + 10, row - 12), H.bilinear(table[..., None], col, row), atol=1e-5, rtol=0
    )
    # Both interpolants are exact at texel centres; the bicubic one between them is the
    # refinement's fine texel.
    cc, rr = torch.meshgrid(torch.arange(10.0), torch.arange(6.0), indexing="xy")
    for sampler in (H.bilinear, H.bicubic):
        torch.testing.assert_close(sampler(table[..., None], cc.reshape(-1), rr.reshape(-1))[:, 0], table.reshape(-1))
    fine = H.refine_bicubic(table, 4)
    torch.testing.assert_close(
        H.bicubic(table[..., None], torch.tensor([2.25, 9.75]), torch.tensor([1.5, 5.0]))[:, 0],
        torch.stack((fine[6, 9], fine[20, 39])),
        atol=1e-6,
        rtol=0,
    )
    # Layers: a stack of fields, each point reading its own.
    stack = torch.stack((table, 2 * table))[..., None]
    layer = torch.arange(col.numel()) % 2
    torch.testing.assert_close(H.bilinear(stack, col, row, layer=layer)[:, 0], fast * (1 + layer), atol=1e-6, rtol=0)


def test_the_driver_returns_every_final_state_and_refuses_to_run_past_its_bound():
    # Rays (1, R) of lengths 0..9 advancing one unit a step; state (2, R): t and the steps taken.
    lengths = torch.arange(10.0)[None]
    step = lambda rays, s: torch.where(s[0] < rays[0], s + 1, s)  # noqa: E731
    finished = lambda rays, s: s[0] >= rays[0]  # noqa: E731
    final, iterations, work = M.drive(step, lengths, torch.zeros(2, 10), finished=finished, max_iterations=9)
    assert torch.equal(final[1], lengths[0]) and iterations == 9
    assert work == int(lengths.sum()) + 1  # one ray finished at the start is counted once
    with pytest.raises(RuntimeError, match="past the marcher's bound 8"):
        M.drive(step, lengths, torch.zeros(2, 10), finished=finished, max_iterations=8)
    # Bisection of t^2 >= 2 on [0, 2]: sqrt(2) within 2 / 2^20.
    root = M.bisect(
        lambda t: t * t >= 2, torch.zeros(1, dtype=torch.float64), torch.full((1,), 2.0, dtype=torch.float64), 20
    )
    assert 0 <= root.item() - math.sqrt(2) <= 2 / 2**20


def test_one_shadow_bias_rule_for_both_marchers():
    assert M.shadow_bias() == M.SHADOW_BIAS_TEXELS  # an exact hit (the max-mipmap marcher)
    assert M.shadow_bias(0.05 / 2**8) == M.SHADOW_BIAS_TEXELS + 0.05 / 2**8  # a bisected one


def test_one_fixed_step_and_one_slope_normal_for_both_marchers():
    # Rays at t = 0, 0.5, 0.9 and a parked one, ends at 1, step 0.25; inside beyond t = 0.7.
    t = torch.tensor([0.0, 0.5, 0.9, 2.0])
    active = torch.tensor([True, True, True, False])
    t1, hit, at_end = M.fixed_step(lambda s: s > 0.7, t, torch.ones(4), 0.25, active)
    assert t1.tolist() == [0.25, 0.75, 1.0, 1.0]
    assert hit.tolist() == [False, True, True, False] and at_end.tolist() == [False, False, True, True]
    # The texture-space normal is the plane case of the framed one (t, b, n = x, y, z).
    g = torch.Generator().manual_seed(4)
    h_u, h_v = torch.randn(50, generator=g), torch.randn(50, generator=g)
    axes = torch.eye(3).unsqueeze(1).expand(3, 50, 3)
    framed = H.slope_normal(h_u, h_v, tuple(axes))
    assert torch.equal(H.slope_normal(h_u, h_v), framed)
    torch.testing.assert_close(framed.norm(dim=-1), torch.ones(50))
