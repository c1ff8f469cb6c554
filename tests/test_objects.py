"""Object captures (one fixed view, absolute lights): recognised, solved with a free boundary
and per-pixel normals, their normals written and scored against measured ones."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from btftorch import app, datasets, hfs, hfs_model, hfs_solver, io, pipeline, samplesets
from btftorch.config import SolverConfig
from btftorch.errors import BtfInputError
from btftorch.heightfield import height_slopes
from btftorch.metrics import angular_error, masked_psnr, normals_from_height
from btftorch.regress import compose as _compose
from btftorch.render import render
from btftorch.samplesets import SampleSet


@pytest.fixture(scope="module", autouse=True)
def _registered():
    app.register_configs()


def _fixed_view(lights_deg) -> torch.Tensor:
    return torch.deg2rad(torch.tensor([[t, p, 0.0, 0.0] for t, p in lights_deg], dtype=torch.float64))


#: Twelve lights over the dome, one fixed view.
TWELVE = [(t, p) for t in (25, 45, 60) for p in (10, 100, 190, 280)]


def _dome(size: int = 40, radius: float = 30.0, inner: float = 16.0):
    """A spherical cap (a non-periodic object) of `radius` texels, masked inside `inner`."""
    rows, cols = torch.meshgrid(
        torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij"
    )
    c = (size - 1) / 2
    x, y = cols - c, -(rows - c)
    height = torch.sqrt((radius**2 - x**2 - y**2).clamp_min(0))
    normals = torch.stack((x, y, height)) / radius
    mask = x**2 + y**2 <= inner**2
    return height, normals, mask


# ----------------------------------------------------------------------------- recognition


def test_one_view_is_an_object_several_views_a_tile_and_the_setting_wins():
    one = _fixed_view([(30, 0), (45, 90), (60, 200)])
    assert datasets.recognise_capture(one)[0] == "object"
    several = one.clone()
    several[1, 2] = math.radians(30)
    kind, reason = datasets.recognise_capture(several)
    assert kind == "tile" and "2 views" in reason
    assert datasets.recognise_capture(one, "tile") == ("tile", "set by dataset.capture")
    assert datasets.recognise_capture(several, "object")[0] == "object"


def test_spread_lights_keeps_a_seeded_spread_and_holds_out_the_rest():
    configs = _fixed_view(TWELVE)
    kept, held = datasets.spread_lights(configs, 4, seed=3)
    assert len(kept) == 4 and len(held) == 8
    assert sorted(kept.tolist() + held.tolist()) == list(range(12))
    assert torch.equal(kept, datasets.spread_lights(configs, 4, seed=3)[0])
    # Farthest-point: no two kept lights are neighbours of the same elevation ring.
    assert len({TWELVE[i][1] for i in kept.tolist()}) >= 3
    with pytest.raises(BtfInputError, match="dataset.lights"):
        datasets.spread_lights(configs, 13, seed=0)


# ----------------------------------------------------------------------------- free boundary


def test_one_sided_slopes_at_a_free_border_are_exact_on_a_plane():
    rows, cols = torch.meshgrid(torch.arange(6.0), torch.arange(7.0), indexing="ij")
    plane = 0.5 * cols - 0.25 * rows
    dx, dy = height_slopes(plane, periodic=False)
    assert torch.allclose(dx, torch.full_like(dx, 0.5)) and torch.allclose(dy, torch.full_like(dy, 0.25))
    n = normals_from_height(plane, periodic=False)
    expected = torch.nn.functional.normalize(torch.tensor([-0.5, -0.25, 1.0]), dim=0)
    assert torch.allclose(n, expected[:, None, None].expand_as(n), atol=1e-6)
    # The periodic differences see the wrap-around as a cliff at the border.
    assert not torch.allclose(height_slopes(plane)[0], dx)


def test_the_smoothness_of_a_free_plane_is_zero_and_of_a_wrapped_one_is_not():
    rows, cols = torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij")
    plane = 0.3 * cols + 0.1 * rows
    assert hfs_model._second_differences(plane, periodic=False).abs().max() < 1e-6
    assert hfs_model._second_differences(plane, periodic=True).abs().max() > 1


def test_height_from_shading_with_a_free_boundary_recovers_a_tilted_plane():
    rows, cols = torch.meshgrid(torch.arange(24.0), torch.arange(24.0), indexing="ij")
    plane = 0.4 * cols - 0.3 * rows
    albedo = torch.full((1, 24, 24), 0.6)
    configs = _fixed_view(TWELVE).float()
    images = render(plane, albedo, configs, boundary="clamp", shadows=False).images
    free = hfs_solver.solve(images, configs, periodic=False)
    wrapped = hfs_solver.solve(images, configs, periodic=True)
    truth = normals_from_height(plane, periodic=False)
    # The render's clamp extends the border flat outward, so its border texels show half the
    # slope: the interior is the plane.
    inner = (slice(1, -1), slice(1, -1))
    free_error = angular_error(free.height_normals(), truth)[inner].mean().item()
    wrapped_error = angular_error(normals_from_height(wrapped.height), truth)[inner].mean().item()
    assert not free.periodic and free_error < 0.5, free_error
    assert wrapped_error > 4 * free_error


# ----------------------------------------------------------------------------- per-pixel normals


def test_photometric_recovers_a_dome_inside_its_mask_and_leaves_the_rest_zero():
    height, normals, mask = _dome()
    configs = _fixed_view(TWELVE)
    images = render(height, torch.full((3, *height.shape), 0.5), configs.float(), boundary="clamp").images
    samples = SampleSet(images=images, configs=configs, mask=mask)
    result = hfs.recover(samples, SolverConfig(method="photometric"), capture="object")
    assert result.method == "photometric" and not result.periodic
    error = angular_error(result.normals, normals, mask).mean().item()
    assert error < 1.0, error
    assert (result.normals[:, ~mask] == 0).all() and (result.height[~mask] == 0).all()
    assert abs(result.height[mask].mean().item()) < 1e-4
    # auto: photometric on an object, hfs on a tile.
    assert hfs.solver_method(SolverConfig(), "object") == "photometric"
    assert hfs.solver_method(SolverConfig(), "tile") == "hfs"


def test_render_shades_with_a_given_normal_map_in_place_of_the_height():
    rows, cols = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    tilted = 0.5 * cols
    albedo = torch.full((1, 16, 16), 0.8)
    configs = _fixed_view([(40, 0), (40, 180), (20, 90)]).float()
    normals = normals_from_height(tilted, periodic=False)
    flat_with_map = render(torch.zeros(16, 16), albedo, configs, normals=normals, shadows=False).images
    tilted_itself = render(tilted, albedo, configs, boundary="clamp", shadows=False).images
    # (The clamp extends the tilted border flat outward: its border columns show half the slope.)
    torch.testing.assert_close(flat_with_map[..., 1:-1], tilted_itself[..., 1:-1], atol=1e-5, rtol=0)
    assert (flat_with_map - render(torch.zeros(16, 16), albedo, configs, shadows=False).images).abs().max() > 0.1
    with pytest.raises(BtfInputError, match="normals must be"):
        render(torch.zeros(16, 16), albedo, configs, normals=normals[:, :8])


# ----------------------------------------------------------------------------- the pipeline


def _diligent_folder(folder: Path) -> torch.Tensor:
    """A DiLiGenT-layout folder of the dome (12 lights, linear 16-bit PNGs, RGB intensities,
    mask, normal_gt.exr); returns the true normals."""
    height, normals, mask = _dome()
    configs = _fixed_view(TWELVE)
    images = render(height, torch.full((3, *height.shape), 0.5), configs.float(), boundary="clamp").images
    gains = torch.linspace(0.8, 1.2, 12)[:, None].expand(12, 3).contiguous()
    folder.mkdir()
    names = [f"{i + 1:03d}.png" for i in range(12)]
    for name, image, gain in zip(names, images, gains):
        io.write_image(folder / name, (image * gain[:, None, None]).clamp(0, 1), bits=16, srgb=False)
    (folder / samplesets.DILIGENT_NAMES).write_text("\n".join(names) + "\n")
    lights = torch.stack(
        [
            torch.sin(configs[:, 0]) * torch.cos(configs[:, 1]),
            torch.sin(configs[:, 0]) * torch.sin(configs[:, 1]),
            torch.cos(configs[:, 0]),
        ],
        1,
    )
    (folder / samplesets.DILIGENT_LIGHTS).write_text(
        "\n".join(" ".join(f"{v:.8f}" for v in r) for r in lights.tolist())
    )
    (folder / samplesets.DILIGENT_INTENSITIES).write_text("\n".join(" ".join(map(str, r)) for r in gains.tolist()))
    io.write_image(folder / "mask.png", mask.float().expand(3, -1, -1), bits=8, srgb=False)
    truth = torch.where(mask, normals, torch.zeros_like(normals))
    io.write_exr(folder / samplesets.DILIGENT_NORMALS, truth)
    return truth


def test_a_diligent_folder_with_no_setting_but_lights_is_an_object_scored_against_its_normals(tmp_path):
    _diligent_folder(tmp_path / "dome")
    cfg = app.to_config(
        _compose(
            [
                "dataset=folder",
                f"dataset.path={tmp_path / 'dome'}",
                "dataset.lights=8",
                "stages=[dataset,hfs]",
            ]
        )
    )
    metrics = pipeline.run(cfg, tmp_path / "run")
    ds, solved = metrics["stages"]["dataset"], metrics["stages"]["hfs"]
    assert ds["capture"] == "object" and ds["samples"] == 8 and ds["heldout_captures"] == 4
    assert solved["method"] == "photometric" and solved["boundary"] == "free" and solved["normals"] == "per pixel"
    assert solved["light_distance"] is None  # rendered under distant lights: nothing locates a nearer one
    accuracy = solved["accuracy"]
    assert accuracy["normal_mean_deg"] < 1.5, accuracy
    assert accuracy["normal_pixels"] == int(_dome()[2].sum())
    assert "height_normal_mean_deg" in accuracy
    run = tmp_path / "run" / "hfs"
    for name in ("normals.exr", "normals.png", "height.png", "normals_error.png", "height.exr", "albedo.exr"):
        assert (run / name).is_file(), name
    written = io.read_exr(run / "normals.exr")
    assert torch.allclose(written.norm(dim=0)[_dome()[2]], torch.ones(1), atol=1e-4)
    recorded = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert recorded["stages"]["hfs"]["accuracy"] == accuracy


def test_an_object_is_not_rotated_and_a_forced_tile_is_solved_periodic(tmp_path):
    _diligent_folder(tmp_path / "dome")
    common = ["dataset=folder", f"dataset.path={tmp_path / 'dome'}", "dataset.lights=6", "configs=ubo81:729"]
    cfg = app.to_config(_compose([*common, "btfsynth.method=render", "btfsynth.holdout=1"]))
    metrics = pipeline.run(cfg, tmp_path / "object")
    assert metrics["stages"]["btfsynth"]["rotate"] == "off: an object capture"
    cfg = app.to_config(_compose([*common, "dataset.capture=tile", "stages=[dataset,hfs]"]))
    metrics = pipeline.run(cfg, tmp_path / "tile")
    assert metrics["stages"]["dataset"]["capture_reason"] == "set by dataset.capture"
    assert metrics["stages"]["hfs"]["method"] == "hfs" and metrics["stages"]["hfs"]["boundary"] == "periodic"


def test_lights_and_holdout_together_are_refused_before_any_stage(tmp_path):
    _diligent_folder(tmp_path / "dome")
    cfg = app.to_config(
        _compose(["dataset=folder", f"dataset.path={tmp_path / 'dome'}", "dataset.lights=8", "dataset.holdout=2"])
    )
    with pytest.raises(BtfInputError, match="choose one"):
        pipeline.run(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "metrics.json").exists()
    cfg = app.to_config(_compose(["dataset=folder", f"dataset.path={tmp_path / 'dome'}", "dataset.lights=20"]))
    with pytest.raises(BtfInputError, match="12 captures"):
        pipeline.run(cfg, tmp_path / "run2")


def test_the_held_out_captures_are_scored_on_the_btf_itself_when_it_holds_them(tmp_path):
    _diligent_folder(tmp_path / "dome")
    configs = _fixed_view(TWELVE)
    kept, held = datasets.spread_lights(configs, 8, seed=0)
    rows = ["theta_l,phi_l,theta_v,phi_v"] + [
        ",".join(f"{v:.12f}" for v in row) for row in torch.rad2deg(configs[held]).tolist()
    ]
    (tmp_path / "held.csv").write_text("\n".join(rows) + "\n")
    cfg = app.to_config(
        _compose(
            [
                "dataset=folder",
                f"dataset.path={tmp_path / 'dome'}",
                "dataset.lights=8",
                f"configs={tmp_path / 'held.csv'}",
                "btfsynth.method=render",
            ]
        )
    )
    metrics = pipeline.run(cfg, tmp_path / "run")
    btf = samplesets.read_sampleset(tmp_path / "run" / "btfsynth" / "btf")
    captured = samplesets.read_sampleset(tmp_path / "dome")
    order = [int((btf.configs - c).abs().amax(1).argmin()) for c in captured.configs[held]]
    predicted = btf.images[order].clamp(0, 1)
    expected = masked_psnr(predicted, captured.images[held].clamp(0, 1), captured.mask)
    assert metrics["stages"]["btfsynth"]["accuracy"]["psnr_db"] == pytest.approx(expected, abs=1e-4)
