"""The Mitsuba 3 oracle (btftorch/oracle.py): radiometry, the rectified mapping, agreement with btftorch."""

import math

import pytest

pytest.importorskip("mitsuba")

import torch  # noqa: E402

from btftorch.errors import BtfInputError  # noqa: E402
from btftorch.metrics import psnr  # noqa: E402
from btftorch.oracle import available, llvm_available, render_mitsuba, sensor_to_world, tile_repeats  # noqa: E402
from btftorch.procedural import make_height  # noqa: E402
from btftorch.render import render  # noqa: E402


def _cfg(*deg):
    return torch.deg2rad(torch.tensor(deg, dtype=torch.float64)).float()


def test_available():
    assert available() is True


def test_flat_plane_is_albedo_cos():
    h = torch.zeros(16, 16)
    rho = torch.full((1, 16, 16), 0.5)
    cfg = _cfg([60, 30, 0, 0], [45, 200, 40, 100])
    img = render_mitsuba(h, rho, cfg, spp=4)
    expect = torch.tensor([0.5 * math.cos(math.pi / 3), 0.5 * math.cos(math.pi / 4)])
    assert torch.allclose(img.flatten(1), expect[:, None], atol=1e-5)


def test_rgb_albedo_per_channel():
    h = torch.zeros(8, 8)
    rho = torch.tensor([0.2, 0.5, 0.8])[:, None, None].expand(3, 8, 8)
    img = render_mitsuba(h, rho, _cfg([0, 0, 0, 0]), spp=1)
    assert torch.allclose(img[0, :, 3, 3], torch.tensor([0.2, 0.5, 0.8]), atol=1e-5)


def _spike_pixels(img):
    return {tuple(x) for x in ((img - 0.5).abs() > 1e-3).nonzero().tolist()}


def test_rectified_mapping_single_bump():
    # A one-texel spike at (5, 12) of height 3 on a flat plane, light from above: only the four
    # cells around it are tilted. At theta_v = 0 the tilted texels are the spike's 4 neighbours
    # (pixel = texel); at theta_v = 45, phi_v = 0 (viewer toward +x) the ray through (5, 10)
    # descends from the left and meets the spike's slope: pixel (5, 10) turns, which a view from
    # above does not show. btftorch's renderer gives the same pixels.
    h = torch.zeros(16, 20)
    h[5, 12] = 3.0
    rho = torch.full((1, 16, 20), 0.5)
    cfg = _cfg([0, 0, 0, 0], [0, 0, 45, 0])
    img = render_mitsuba(h, rho, cfg, pixel="centre")[:, 0]
    ref = render(h, rho, cfg).images[:, 0]
    assert _spike_pixels(img[0]) == {(4, 12), (5, 11), (5, 13), (6, 12)}
    assert (5, 10) in _spike_pixels(img[1]) and (5, 10) not in _spike_pixels(img[0])
    assert _spike_pixels(img[1]) == _spike_pixels(ref[1])


def test_agrees_with_btftorch_on_smooth_height():
    # Same normals at the texel centres; residual: triangles vs bilinear cells (hits, shadows).
    h = make_height("bumps", (32, 32), seed=0).float()
    rho = torch.full((1, 32, 32), 0.5)
    cfg = _cfg([0, 0, 0, 0], [60, 45, 0, 0], [60, 200, 45, 30])
    mine = render_mitsuba(h, rho, cfg, pixel="centre")
    ref = render(h, rho, cfg).images
    assert psnr(mine[:1], ref[:1]) > 80  # normal view: float rounding only
    assert psnr(mine, ref) > 50


def test_the_clear_coat_follows_mitsubas_roughplastic_across_angles():
    # A flat plane, direct light: Mitsuba's roughplastic over ours, per configuration. Its
    # diffuse layer differs from ours by one constant (its 1 / eta^2 and internal reflection),
    # so the coated model's ratio stays nearly constant while the uncoated one's drifts with
    # the angles (Fresnel darkens grazing views). Averaged over the 16 x 16 texels.
    from btftorch.brdf import Brdf, fresnel_dielectric

    h, rho = torch.zeros(16, 16), torch.full((1, 16, 16), 0.5)
    cfg = _cfg([0, 0, 0, 0], [30, 0, 30, 180], [60, 90, 10, 0], [20, 0, 75, 90], [70, 45, 60, 200], [45, 0, 45, 180])
    theirs = render_mitsuba(h, rho, cfg, bsdf="roughplastic", roughness=0.3, spp=64).mean((1, 2, 3))
    f0 = fresnel_dielectric(torch.tensor(1.0), 1.49).item()
    spread = {}
    for coating in (1.49, 0.0):
        ours = render(h, rho, cfg, brdf=Brdf(specular=f0, roughness=0.3, coating=coating)).images.mean((1, 2, 3))
        ratio = theirs / ours
        spread[coating] = (ratio.std() / ratio.mean()).item()
    assert spread[1.49] < 0.06  # measured 0.045 (0.122 uncoated): the smooth coat is not the rough one
    assert spread[1.49] < 0.5 * spread[0.0]


def test_periodic_tiling_counts_and_errors():
    h = torch.zeros(8, 8)
    h[0, 0] = 4.0
    assert tile_repeats(h, _cfg([0, 0, 0, 0])) == 1
    assert tile_repeats(h, _cfg([60, 0, 0, 0])) == 2 * math.ceil(4 * math.tan(math.pi / 3) / 8) + 1
    with pytest.raises(BtfInputError, match="centre"):
        render_mitsuba(h, torch.ones(1, 8, 8), _cfg([0, 0, 0, 0]), pixel="centre", max_depth=-1)
    with pytest.raises(BtfInputError, match="uniform"):
        render_mitsuba(h, torch.rand(1, 8, 8), _cfg([0, 0, 0, 0]), bsdf="roughplastic")


def test_sensor_looks_at_texel_centres():
    # The pixel-centre film point of (r, c) maps to (c, -r, 0) along -omega_v.
    omega_v = torch.tensor([0.5, 0.0, math.sqrt(0.75)]).numpy()
    m = sensor_to_world((4, 6), omega_v, 1.0, 0.0)
    r, c = 3, 1
    local = [1 - 2 * (c + 0.5) / 6, (1 - 2 * (r + 0.5) / 4) * 4 / 6, 0.0, 1.0]
    origin = m @ torch.tensor(local, dtype=torch.float64).numpy()
    t = origin[2] / omega_v[2]
    hit = origin[:3] - t * omega_v
    assert hit == pytest.approx([c, -r, 0.0], abs=1e-6)


def test_absent_mitsuba_is_reported(monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "mitsuba", None)  # import mitsuba now fails
    assert available() is False
    with pytest.raises(BtfInputError, match="mitsuba"):
        render_mitsuba(torch.zeros(4, 4), torch.ones(1, 4, 4), _cfg([0, 0, 0, 0]))


def test_moved_sensor_and_light_equal_a_new_scene():
    # The scene is built once and each configuration moves its sensor and light: the second
    # configuration's image equals that configuration rendered alone (a scene of its own).
    h = make_height("stones", (24, 24), seed=0).float()
    rho = torch.full((1, 24, 24), 0.5)
    cfg = _cfg([60, 45, 30, 0], [50, 200, 45, 30])
    both = render_mitsuba(h, rho, cfg, pixel="centre")
    alone = render_mitsuba(h, rho, cfg[1:], pixel="centre")
    assert torch.allclose(both[1], alone[0], atol=1e-6)
    assert not torch.allclose(both[0], both[1], atol=1e-3)


def test_unknown_variant_is_an_input_error():
    with pytest.raises(BtfInputError, match="variant"):
        render_mitsuba(torch.zeros(4, 4), torch.ones(1, 4, 4), _cfg([0, 0, 0, 0]), variant="cuda_ad_rgb")


@pytest.mark.skipif(
    not llvm_available(), reason="Mitsuba's llvm variant needs libLLVM >= 19 (apt-get install libllvm19)"
)
def test_llvm_variant_agrees_with_scalar():
    # One deterministic ray per texel centre, direct light: the two variants differ by float
    # rounding only.
    h = make_height("bumps", (32, 32), seed=0).float()
    rho = torch.full((1, 32, 32), 0.5)
    cfg = _cfg([0, 0, 0, 0], [60, 45, 0, 0], [60, 200, 45, 30])
    scalar = render_mitsuba(h, rho, cfg, pixel="centre")
    llvm = render_mitsuba(h, rho, cfg, pixel="centre", variant="llvm_ad_rgb")
    assert psnr(scalar, llvm) > 90
