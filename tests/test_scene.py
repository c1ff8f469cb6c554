"""Scene rendering with a BTF: the configurations a picture needs, the look-up, and the stage's
cheaper path (a BTF or a direct cast)."""

import math
from dataclasses import replace

import pytest
import torch

from btftorch import btfsynth, checks, scene, surfaces
from btftorch.brdf import Brdf
from btftorch.config import BtfsynthConfig, SceneConfig
from btftorch.configsets import random_configs
from btftorch.datasets import GroundTruth
from btftorch.hfs_solver import HfsResult
from btftorch.render import render
from btftorch.samplesets import SampleSet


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


# ----------------------------------------------------------------------------- the stage's path


def _material(seed=3, n=16):
    """A tiny material: the samples its true relief renders, and a recovery that differs."""
    gen = torch.Generator().manual_seed(seed)
    height = 2 * torch.rand(n, n, generator=gen)
    albedo = 0.3 + 0.5 * torch.rand(3, n, n, generator=gen)
    configs = torch.deg2rad(random_configs(6, seed=seed)).double()
    samples = SampleSet(images=render(height, albedo, configs.float()).images, configs=configs)
    truth = GroundTruth(height=height, albedo=albedo, brdf=Brdf())
    recovered = HfsResult(height=0.8 * height, albedo=0.9 * albedo, brdf=Brdf(specular=0.2, roughness=0.4))
    return samples, truth, recovered


def _stage(path, *, truth=True, seed=3, **btfsynth):
    samples, true, recovered = _material(seed)
    sc = SceneConfig(shapes=["plane", "sphere"], size=[16, 16], tolerance_deg=30.0, texels_per_unit=8.0, path=path)
    bc = BtfsynthConfig(**{"method": "render", **btfsynth})
    outputs = scene.run(sc, bc, samples=samples, isotropic=True, recovered=recovered, truth=true if truth else None)
    return outputs, sc, bc, samples, true, recovered


def test_costs_choose_the_cheaper_path_and_the_break_even_is_build_over_the_saving():
    costs = scene.PathCosts(configs=412, per_image=0.31, btf_build=127.72, btf_frame=0.1, cast=4.2)
    assert costs.btf == pytest.approx(127.82)
    assert scene.choose_path("auto", costs) == "cast"
    assert scene.choose_path("btf", costs) == "btf" and scene.choose_path("cast", costs) == "cast"
    assert costs.break_even_frames() == pytest.approx(127.72 / 4.1)
    cheap = costs._replace(btf_build=1.0)
    assert scene.choose_path("auto", cheap) == "btf"
    assert costs._replace(cast=0.1).break_even_frames() == math.inf


def test_auto_prices_both_paths_from_counts_and_takes_the_cheaper(monkeypatch):
    outputs, *_ = _stage("auto", method="blockcopy")
    f = outputs.figures
    texels = _material(3)[2].height.numel()
    assert f["cost_btf_build_s"] == pytest.approx(f["configs_union"] * scene.SECONDS_PER_TEXEL["blockcopy"] * texels)
    assert f["cost_btf_s"] == pytest.approx(f["cost_btf_build_s"] + f["cost_btf_frame_s"])
    assert f["cost_cast_s"] / f["cost_btf_frame_s"] == pytest.approx(
        scene.CAST_SECONDS_PER_PIXEL / scene.LOOKUP_SECONDS_PER_PIXEL
    )
    assert outputs.path == f["path"] == ("cast" if f["cost_cast_s"] < f["cost_btf_s"] else "btf") == "cast"
    assert f["time_synthesis_s"] == 0
    saving = f["cost_cast_s"] - f["cost_btf_frame_s"]
    assert f["break_even_frames"] == pytest.approx(f["cost_btf_build_s"] / saving)
    assert all({"psnr_db", "ssim", "time_cast_s"} <= set(s) for s in f["shapes"].values())
    # the same config takes the same path and makes the same pictures
    again, *_ = _stage("auto", method="blockcopy")
    assert again.path == outputs.path
    for shape, (_, picture) in outputs.pictures.items():
        torch.testing.assert_close(again.pictures[shape][1], picture, atol=0, rtol=0)
    # a method priced under a look-up's saving builds the BTF
    monkeypatch.setitem(scene.SECONDS_PER_TEXEL, "render", 1e-12)
    cheap, *_ = _stage("auto")
    assert cheap.path == "btf" and cheap.figures["time_synthesis_s"] > 0


def test_path_btf_builds_the_btf_even_when_casting_is_cheaper_as_before():
    outputs, sc, bc, samples, truth, recovered = _stage("btf", method="blockcopy")
    f = outputs.figures
    assert f["cost_cast_s"] < f["cost_btf_s"]
    assert outputs.path == f["path"] == "btf" and f["time_synthesis_s"] > 0
    assert {"cost_btf_s", "cost_cast_s", "break_even_frames"} <= set(f)
    # the pictures are those of the BTF made for the union, as the stage made them before
    lod = surfaces.build_lod(truth.height, scale=8.0, amplitude=1 / 8.0)
    camera = surfaces.Camera(position=(0.0, 0.0, 5.0), fov=math.radians(30.0))
    theta, phi = (math.radians(a) for a in sc.light)
    light = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
    before, union = scene.render_btf_scenes(
        ["plane", "sphere"],
        lod,
        camera,
        light,
        samples=samples.images,
        sample_configs=samples.configs,
        size=(16, 16),
        tolerance=math.radians(30.0),
        height=recovered.height,
        albedo=recovered.albedo,
        brdf=recovered.brdf,
        method="blockcopy",
        shading=bc.shading,
        isotropic=True,
        periodic=True,
        **btfsynth.synthesis_options(bc),
    )
    assert f["configs_union"] == len(union)
    for shape, old in zip(["plane", "sphere"], before):
        torch.testing.assert_close(outputs.pictures[shape][1], old.images, atol=0, rtol=0)


def test_the_cast_path_pictures_the_recovered_material_against_the_true_relief():
    outputs, sc, _, _, truth, recovered = _stage("cast")
    camera = surfaces.Camera(position=(0.0, 0.0, 5.0), fov=math.radians(30.0))
    theta, phi = (math.radians(a) for a in sc.light)
    light = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
    for shape, quadric in (("plane", surfaces.plane()), ("sphere", surfaces.sphere(1.0))):
        reference, picture = outputs.pictures[shape]
        for made, material in ((picture, recovered), (reference, truth)):
            lod = surfaces.build_lod(material.height, scale=8.0, amplitude=1 / 8.0)
            cast = surfaces.render_geometric(
                quadric, lod, camera, light, albedo=material.albedo, brdf=material.brdf, size=(16, 16)
            )
            torch.testing.assert_close(made, cast.images, atol=0, rtol=0)
        assert outputs.figures["shapes"][shape]["psnr_db"] < 60  # the recovery differs from the truth
    # on a capture the reference is the recovered relief: the cast picture is its own reference
    captured, *_ = _stage("cast", truth=False)
    for shape, (reference, picture) in captured.pictures.items():
        assert reference is picture and "psnr_db" not in captured.figures["shapes"][shape]


def test_a_recovery_of_raised_values_is_cast_back_into_the_captures_values_and_the_truth_is_not():
    samples, true, recovered = _material(3)
    sc = SceneConfig(shapes=["plane", "sphere"], size=[16, 16], tolerance_deg=30.0, texels_per_unit=8.0, path="cast")
    bc = BtfsynthConfig(method="render")
    runs = [
        scene.run(sc, bc, samples=samples, isotropic=True, recovered=replace(recovered, response=p), truth=true)
        for p in (1.0, 0.5)
    ]
    for shape, (reference, picture) in runs[0].pictures.items():
        raised_reference, raised_picture = runs[1].pictures[shape]
        torch.testing.assert_close(raised_picture, picture.clamp_min(0) ** 2)
        torch.testing.assert_close(raised_reference, reference, atol=0, rtol=0)


def test_a_wrong_scene_path_is_refused_at_composition_with_exit_2(tmp_path, cli_refusal):
    assert "scene.path" in cli_refusal("scene.path=sometimes", f"hydra.run.dir={tmp_path / 'r'}", cwd=tmp_path)
    assert not (tmp_path / "r").exists()
    # a caller past Hydra meets the start-up check
    assert any("scene.path" in p for p in checks._scene_ranges(SceneConfig(path="sometimes")))
