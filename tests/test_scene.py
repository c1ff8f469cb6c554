"""Scene rendering with a BTF: the configurations a picture needs, and the look-up."""

import math

import pytest
import torch

from btftorch import scene, surfaces
from btftorch.render import render


def _lod(n=16, scale=8.0):
    table = torch.rand(n, n, generator=torch.Generator().manual_seed(0))
    return surfaces.build_lod(table, scale=scale, amplitude=1 / scale)


def test_a_flat_plane_under_a_distant_light_and_orthographic_camera_needs_one_configuration():
    camera = surfaces.Camera(position=(0.3, -2.0, 3.0), look_at=(0.0, 0.0, 0.0), orthographic=True, width=2.0)
    needed = scene.scene_configs("plane", _lod(), camera, (0.4, 0.2, 0.9), size=(20, 20), tolerance=math.radians(2))
    assert len(needed.configs) == 1 and (needed.index == 0).all()


def test_finer_tolerance_needs_more_configurations_of_a_sphere():
    camera = surfaces.Camera(position=(0.0, 0.0, 5.0), fov=math.radians(30))
    counts = [
        len(
            scene.scene_configs(
                "sphere", _lod(), camera, (0.5, 0.5, 0.7), size=(32, 32), tolerance=math.radians(t)
            ).configs
        )
        for t in (20, 10, 5)
    ]
    assert counts[0] < counts[1] < counts[2]


def test_quantized_configurations_lie_within_the_tolerance():
    gen = torch.Generator().manual_seed(1)
    c = torch.stack(
        [
            torch.rand(500, generator=gen) * 1.3,
            torch.rand(500, generator=gen) * 2 * math.pi,
            torch.rand(500, generator=gen) * 1.3,
            torch.rand(500, generator=gen) * 2 * math.pi,
        ],
        1,
    ).double()
    tol = math.radians(6)
    unique, inverse = scene.quantize_configs(c, tol)
    q = unique[inverse]
    for t, p in ((0, 1), (2, 3)):
        a = torch.stack(
            (torch.sin(c[:, t]) * torch.cos(c[:, p]), torch.sin(c[:, t]) * torch.sin(c[:, p]), torch.cos(c[:, t])), 1
        )
        b = torch.stack(
            (torch.sin(q[:, t]) * torch.cos(q[:, p]), torch.sin(q[:, t]) * torch.sin(q[:, p]), torch.cos(q[:, t])), 1
        )
        assert torch.rad2deg(torch.arccos((a * b).sum(1).clamp(-1, 1))).max() < 1.0 * math.degrees(tol)
    with pytest.raises(ValueError, match="tolerance"):
        scene.quantize_configs(c, 0.0)


def test_the_btf_of_a_plane_seen_from_above_is_the_picture():
    n, scale = 16, 8.0
    height = torch.zeros(n, n)
    albedo = torch.rand(3, n, n, generator=torch.Generator().manual_seed(2))
    lod = surfaces.build_lod(height, scale=scale, amplitude=1 / scale)
    # Two world units across 16 pixels: one pixel per texel, pixel centres on texel centres.
    camera = surfaces.Camera(
        position=(1.0 - 1 / 16, -1.0 + 1 / 16, 3.0),
        look_at=(1.0 - 1 / 16, -1.0 + 1 / 16, 0.0),
        orthographic=True,
        width=2.0,
    )
    light = (0.0, 0.0, 1.0)
    needed = scene.scene_configs("plane", lod, camera, light, size=(n, n), tolerance=math.radians(5))
    btf = render(height, albedo, needed.configs.float()).images
    picture = scene.lookup_btf(needed, btf)
    torch.testing.assert_close(picture, albedo, atol=1e-4, rtol=0)
