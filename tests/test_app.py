"""The Hydra application: config composition, schemas, the CLI's errors and run folders."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

import btftorch
from btftorch import app, btfsynth, config, datasets, hfs, pipeline
from btftorch.brdf import Brdf
from btftorch.geometry import config_directions
from btftorch.io import read_albedo, read_exr, read_height, write_height
from btftorch.regress import compose as _compose
from btftorch.render import render
from btftorch.samplesets import SampleSet, merge_samplesets, read_sampleset, write_sampleset

TINY = ["dataset.size=[32,32]", "dataset.samples.count=5", "configs=ubo81:729"]


@pytest.fixture(scope="module", autouse=True)
def _registered():
    app.register_configs()


def test_default_config_is_the_embedded_synthetic_material():
    cfg = app.to_config(_compose())
    assert isinstance(cfg, config.Config)
    assert isinstance(cfg.dataset, config.SyntheticDataset)
    assert cfg.stages == ["dataset", "hfs", "btfsynth"] and cfg.dataset.family == "stones"
    assert isinstance(cfg.solver, config.SolverConfig) and cfg.solver.method == "auto"


@pytest.mark.parametrize("group", ["synthetic", "heightmap", "folder"])
def test_every_dataset_config_composes_with_its_schema(group):
    cfg = _compose([f"dataset={group}"])
    schema = {
        "synthetic": config.SyntheticDataset,
        "heightmap": config.HeightmapDataset,
        "folder": config.FolderDataset,
    }[group]
    assert OmegaConf.get_type(cfg.dataset) is schema


def test_mistyped_key_and_wrong_type_fail_at_composition():
    with pytest.raises(ConfigCompositionException, match="famly"):
        _compose(["dataset.famly=stones"])
    with pytest.raises(ConfigCompositionException, match="count"):
        _compose(["dataset.samples.count=many"])


def test_pipeline_without_hydra_writes_samples_ground_truth_and_sheet(tmp_path):
    cfg = app.to_config(_compose([*TINY, "stages=[dataset,hfs]"]))  # the stages it looks at
    metrics = pipeline.run(cfg, tmp_path)
    samples = read_sampleset(tmp_path / "samples")
    assert len(samples) == 5 and samples.images.shape[-2:] == (32, 32)
    btf = read_sampleset(tmp_path / "ground_truth" / "btf")
    assert len(btf) == 9
    assert (tmp_path / "ground_truth" / "height.exr").is_file()
    assert (tmp_path / "contact_sheet.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["stages"]["dataset"]["samples"] == metrics["stages"]["dataset"]["samples"] == 5
    assert saved["machine"]["cpu_count"] == os.cpu_count()
    for name in ("height.exr", "albedo.exr", "residual.exr", "classes.png", "weights.png", "energy.csv", "energy.png"):
        assert (tmp_path / "hfs" / name).is_file(), name
    accuracy = saved["stages"]["hfs"]["accuracy"]
    assert {"normal_mean_deg", "normal_median_deg", "height_rmse", "relight_psnr_db"} <= set(accuracy)


def test_hfs_beats_the_baseline_on_the_default_material_and_needs_the_dataset(tmp_path):
    figures = {}
    for method in ("hfs", "baseline"):
        cfg = app.to_config(
            _compose(
                [
                    "stages=[dataset,hfs]",
                    "dataset.size=[64,64]",
                    "dataset.samples.count=8",
                    "dataset.samples.max_theta_v=0",
                    "output.ground_truth=false",
                    "output.contact_sheet=false",
                    "solver.heldout=0",
                    f"solver={method}",
                ]
            )
        )
        figures[method] = pipeline.run(cfg, tmp_path / method)["stages"]["hfs"]["accuracy"]
    assert figures["hfs"]["normal_mean_deg"] < 0.7 * figures["baseline"]["normal_mean_deg"]
    cfg = app.to_config(_compose(["stages=[hfs]"]))
    with pytest.raises(pipeline.BtfInputError, match="dataset"):
        pipeline.run(cfg, tmp_path / "alone")


def test_same_config_gives_the_same_samples(tmp_path):
    cfg = app.to_config(
        _compose(TINY + ["stages=[dataset]", "output.ground_truth=false", "output.contact_sheet=false"])
    )
    pipeline.run(cfg, tmp_path / "a")
    pipeline.run(cfg, tmp_path / "b")
    a, b = read_sampleset(tmp_path / "a" / "samples"), read_sampleset(tmp_path / "b" / "samples")
    assert torch.equal(a.images, b.images) and torch.equal(a.configs, b.configs)


def test_heightmap_dataset_renders_a_users_surface(tmp_path):
    h = torch.zeros(24, 40)
    h[8:16, 10:20] = 3.0
    write_height(tmp_path / "height.exr", h)
    cfg = app.to_config(
        _compose(
            [
                "dataset=heightmap",
                f"dataset.height={tmp_path / 'height.exr'}",
                "dataset.samples.count=4",
                "configs=ubo81:729",
                "stages=[dataset]",  # its samples and truth are the dataset stage's
            ]
        )
    )
    pipeline.run(cfg, tmp_path / "run")
    samples = read_sampleset(tmp_path / "run" / "samples")
    assert samples.images.shape[-2:] == (24, 40)
    assert read_sampleset(tmp_path / "run" / "ground_truth" / "btf").images.shape[0] == 9


def test_folder_dataset_reads_captures(tmp_path):
    images = torch.rand(3, 3, 16, 16)
    configs = torch.deg2rad(torch.tensor([[30.0, 0, 0, 0], [45, 90, 0, 0], [60, 200, 0, 0]], dtype=torch.float64))
    write_sampleset(tmp_path / "caps", SampleSet(images=images, configs=configs))
    cfg = app.to_config(_compose(["dataset=folder", f"dataset.path={tmp_path / 'caps'}", "stages=[dataset]"]))
    metrics = pipeline.run(cfg, tmp_path / "run")
    assert metrics["stages"]["dataset"]["samples"] == 3
    assert (tmp_path / "run" / "contact_sheet.png").is_file()


def test_a_calibration_error_moves_the_recorded_lights_not_the_images(tmp_path):
    runs = {}
    for angle in (0, 2):
        cfg = app.to_config(
            _compose(
                [
                    "stages=[dataset]",
                    "dataset.size=[16,16]",
                    "dataset.samples.count=6",
                    "output.ground_truth=false",
                    f"dataset.samples.calibration_deg={angle}",
                ]
            )
        )
        pipeline.run(cfg, tmp_path / str(angle))
        runs[angle] = read_sampleset(tmp_path / str(angle) / "samples")
    torch.testing.assert_close(runs[2].images, runs[0].images)
    true_l = config_directions(runs[0].configs)[0]
    given_l = config_directions(runs[2].configs)[0]
    error = torch.rad2deg(torch.arccos((true_l * given_l).sum(1).clamp(-1, 1)))
    torch.testing.assert_close(error, torch.full((6,), 2.0, dtype=error.dtype), atol=1e-3, rtol=0)
    torch.testing.assert_close(runs[2].configs[:, 2:], runs[0].configs[:, 2:])  # views as they were


def test_folder_captures_held_out_of_every_stage_score_the_btf(tmp_path):
    # A flat Lambertian surface: the recovered height, albedo and render predict any light.
    lights = torch.tensor([[t, p, 0, 0] for t in (20.0, 40, 60) for p in (0, 120, 240)], dtype=torch.float64)
    flat = render(torch.zeros(24, 24), torch.full((3, 24, 24), 0.5), torch.deg2rad(lights).float(), brdf=Brdf(0.0))
    # texels outside the mask hold junk, which must not count
    mask = torch.ones(24, 24, dtype=torch.bool)
    mask[:, :4] = False
    images = flat.images.clone()
    images[..., ~mask] = torch.rand(9, 3, 24, 4).flatten(2)
    write_sampleset(tmp_path / "caps", SampleSet(images=images, configs=torch.deg2rad(lights), mask=mask))
    cfg = app.to_config(
        _compose(
            [
                "dataset=folder",
                f"dataset.path={tmp_path / 'caps'}",
                "dataset.holdout=3",
                "btfsynth.method=render",
                "solver.max_iter=10",
                "solver.stages=1",
                "configs=ubo81:729",
                "output.contact_sheet=false",
            ]
        )
    )
    stages = pipeline.run(cfg, tmp_path / "run")["stages"]
    assert stages["dataset"]["samples"] == 6 and stages["dataset"]["heldout_captures"] == 3
    assert stages["hfs"]["images"] == 6
    accuracy = stages["btfsynth"]["accuracy"]
    assert accuracy["heldout_captures"] == 3 and accuracy["psnr_db"] > 35 and accuracy["ssim"] > 0.99
    with pytest.raises(pipeline.BtfInputError, match="dataset.holdout"):
        pipeline.run(
            app.to_config(_compose(["dataset=folder", f"dataset.path={tmp_path / 'caps'}", "dataset.holdout=7"])),
            tmp_path / "bad",
        )


def test_folder_dataset_downsamples_by_block_averages(tmp_path):
    images = torch.rand(2, 3, 17, 18)
    mask = torch.ones(17, 18, dtype=torch.bool)
    mask[3, 5] = False
    configs = torch.deg2rad(torch.tensor([[30.0, 0, 0, 0], [45, 90, 0, 0]], dtype=torch.float64))
    write_sampleset(tmp_path / "caps", SampleSet(images=images, configs=configs, mask=mask))
    data = datasets.folder_dataset(str(tmp_path / "caps"), downsample=2)
    assert data.samples.images.shape == (2, 3, 8, 9)
    torch.testing.assert_close(data.samples.images[:, :, 1, 2], images[:, :, 2:4, 4:6].mean((-2, -1)))
    assert not data.samples.mask[1, 2] and data.samples.mask.sum() == 8 * 9 - 1
    for bad in (0, 1.5, 3 * 3):
        with pytest.raises(pipeline.BtfInputError, match="downsample"):
            datasets.folder_dataset(str(tmp_path / "caps"), downsample=bad)


def test_auto_refits_on_the_central_crop(tmp_path, monkeypatch):
    fitted = []
    recover = hfs.recover
    monkeypatch.setattr(
        hfs, "recover", lambda s, sc, **kw: fitted.append((s.images.shape[-2:], "like" in kw)) or recover(s, sc, **kw)
    )
    job = _btf_job("dataset.size=[40,48]", "btfsynth.method=auto", "btfsynth.holdout=3", "btfsynth.select_crop=24")
    chosen = pipeline.run(job, tmp_path)["stages"]["btfsynth"]
    # the hfs stage's whole fit, then auto's refit on the crop, which takes the whole fit's model
    assert fitted == [((40, 48), False), ((24, 24), True)]
    best, choice = (
        max(chosen["auto_scores_db"], key=chosen["auto_scores_db"].get),
        f"{chosen['method']}/{chosen['shading']}",
    )
    # the best held-out score, or the registered samples kept within the noise (and said so)
    assert choice == best or (choice == "/".join(btfsynth.AUTO_DEFAULT["tile"]) and best in chosen["auto_kept"])
    with pytest.raises(pipeline.BtfInputError, match="select_crop"):
        pipeline.run(_btf_job("btfsynth.method=auto", "btfsynth.select_crop=8"), tmp_path / "bad")


def test_cli_bad_input_is_one_message_exit_2_no_traceback(tmp_path, cli_refusal):
    missing = [f"dataset.path={tmp_path / 'missing'}", f"hydra.run.dir={tmp_path / 'r'}"]
    out = cli_refusal("dataset=folder", *missing, cwd=tmp_path)
    assert str(tmp_path / "missing") in out and "does not exist" in out


def test_help_and_version_are_btftorchs(tmp_path, run_cli):
    res = run_cli("--help", cwd=tmp_path)
    assert res.returncode == 0 and "Bidirectional Texture Function" in res.stdout
    groups = app.config_groups(Path(app._conf_path()))
    assert {"dataset", "solver", "suite", "preset", "experiment"} <= set(groups)
    assert all(f"  {group} " in res.stdout for group in groups) and "schema" not in res.stdout
    assert all(choice in res.stdout for choice in groups["solver"] + groups["dataset"] + groups["experiment"])
    assert res.stdout.count("\n  btftorch ") >= 5  # the examples
    version = run_cli("--version", cwd=tmp_path)
    assert version.returncode == 0 and version.stdout.strip() == f"btftorch {btftorch.__version__}"
    # Hydra's own flags, used wrongly, are a usage error too
    clash = run_cli("--multirun", "--cfg", "job", cwd=tmp_path)
    assert clash.returncode == 2 and "Traceback" not in clash.stderr and "--help" in clash.stderr


def test_packaged_experiments_are_found_from_any_folder_and_an_unknown_one_is_an_error(tmp_path, run_cli, cli_refusal):
    # tmp_path has no conf/: the experiments come with the package
    suite = run_cli("+experiment=suite", "--cfg", "hydra", cwd=tmp_path)
    assert suite.returncode == 0 and "suite: glob(*)" in suite.stdout
    assert "experiment/nosuch" in cli_refusal("+experiment=nosuch", f"hydra.run.dir={tmp_path / 'r'}", cwd=tmp_path)
    assert not (tmp_path / "r").exists()
    assert "nosuch" in cli_refusal("+nosuch=1", f"hydra.run.dir={tmp_path / 'k'}", cwd=tmp_path)


# (values outside a choice, e.g. render.method=raytrace, fail at composition: tests/test_checks.py)
@pytest.mark.parametrize(
    "override, key",
    [
        ("render.step=0", "render.step"),
        ("render.compile=maybe", "render.compile"),
        ("stages=[hfs]", "stages"),
        ("configs=ubo81:0", "configs"),
    ],
)
def test_bad_values_name_their_key(tmp_path, override, key):
    cfg = app.to_config(_compose(TINY + [override]))
    with pytest.raises(pipeline.BtfInputError, match=key.replace(".", r"\.")):
        pipeline.run(cfg, tmp_path)


def test_bicubic_interpolation_reaches_the_renderer(tmp_path):
    cfg = app.to_config(
        _compose(TINY + ["render.interpolation=bicubic", "output.contact_sheet=false", "stages=[dataset]"])
    )
    pipeline.run(cfg, tmp_path)
    samples = read_sampleset(tmp_path / "samples")
    height, albedo = (
        read_height(tmp_path / "ground_truth" / "height.exr"),
        read_albedo(tmp_path / "ground_truth" / "albedo.exr"),
    )
    brdf = Brdf(**json.loads((tmp_path / "ground_truth" / "material.json").read_text())["brdf"])
    # The samples are the bicubic surface's renders, not the bilinear one's.
    for interpolation, same in (("bicubic", True), ("bilinear", False)):
        images = render(height, albedo, samples.configs.float(), brdf=brdf, interpolation=interpolation).images
        assert torch.allclose(samples.images, images, atol=1e-5) is same


def test_cli_mistyped_key_fails_without_traceback(tmp_path, run_cli):
    res = run_cli("dataset.famly=x", cwd=tmp_path)
    assert res.returncode != 0
    out = res.stdout + res.stderr
    assert "famly" in out and "Traceback" not in out


def test_runs_started_together_get_their_own_folders(tmp_path):
    args = TINY + ["stages=[dataset]", "output.ground_truth=false", "output.contact_sheet=false"]
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "btftorch", *args],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for _ in range(2)
    ]
    assert all(p.wait(timeout=120) == 0 for p in procs)
    runs = list((tmp_path / "outputs").glob("*/*"))
    assert len(runs) == 2
    assert all((r / "samples" / "manifest.json").is_file() for r in runs)


def test_user_conf_folder_joins_the_search_path(tmp_path, run_cli):
    exp = tmp_path / "conf" / "experiment"
    exp.mkdir(parents=True)
    (exp / "tiny.yaml").write_text(
        "# @package _global_\ndataset:\n  size: [16, 16]\n  samples:\n"
        "    count: 3\nstages: [dataset]\noutput:\n  ground_truth: false\n  contact_sheet: false\n"
    )
    res = run_cli("+experiment=tiny", f"hydra.run.dir={tmp_path / 'r'}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert read_sampleset(tmp_path / "r" / "samples").images.shape == (3, 3, 16, 16)


def test_log_lines_appear_once(tmp_path, run_cli):
    res = run_cli(
        *TINY, "stages=[dataset]", "output.ground_truth=false", f"hydra.run.dir={tmp_path / 'r'}", cwd=tmp_path
    )
    assert res.returncode == 0
    out = res.stdout + res.stderr
    assert out.count("stage dataset done") == 1
    assert Path(tmp_path / "r" / "app.log").read_text().count("stage dataset done") == 1


def test_heightsynth_stage_grows_a_height_file_to_the_asked_size(tmp_path):
    from btftorch.io import read_height
    from btftorch.procedural import make_height

    exemplar = tmp_path / "exemplar.exr"
    write_height(exemplar, make_height("stones", (48, 48), seed=1))
    cfg = app.to_config(
        _compose(["stages=[heightsynth]", f"heightsynth.exemplar={exemplar}", "heightsynth.size=[40,56]"])
    )
    metrics = pipeline.run(cfg, tmp_path / "run")
    out = read_height(tmp_path / "run" / "heightsynth" / "height_synth.exr")
    assert out.shape == (40, 56)
    assert abs(out.mean().item()) < 1e-5  # zero-mean, as CONVENTIONS asks
    copied = out + metrics["stages"]["heightsynth"]["mean_removed"]
    gap = torch.cdist(
        copied.reshape(-1, 1), read_height(exemplar).reshape(-1, 1), compute_mode="donot_use_mm_for_euclid_dist"
    ).amin(1)
    assert gap.max() < 1e-5  # every texel is an exemplar value, shifted by the mean
    stats = metrics["stages"]["heightsynth"]["statistics"]
    assert 0 <= stats["largest_copy"] <= 1 and stats["coherence"] >= 0
    assert (tmp_path / "run" / "heightsynth" / "exemplar_vs_synth.png").stat().st_size > 0


def test_heightsynth_stage_refuses_nan_heights_and_a_missing_exemplar(tmp_path, cli_refusal):
    bad = tmp_path / "bad.exr"
    height = torch.zeros(32, 32)
    height[3, 4] = float("nan")
    write_height(bad, height)
    run = f"hydra.run.dir={tmp_path / 'a'}"
    out = cli_refusal("stages=[heightsynth]", f"heightsynth.exemplar={bad}", run, cwd=tmp_path)
    assert "heightsynth.exemplar" in out and "NaN" in out
    cfg = app.to_config(_compose(["stages=[heightsynth]"]))
    with pytest.raises(pipeline.BtfInputError, match="heightsynth.exemplar"):
        pipeline.run(cfg, tmp_path / "b")


def test_heightsynth_config_is_checked_against_its_schema():
    cfg = app.to_config(_compose(["heightsynth.size=[64,32]"]))
    assert isinstance(cfg.heightsynth, config.HeightsynthConfig) and cfg.heightsynth.size == [64, 32]
    with pytest.raises(ConfigCompositionException, match="patch"):
        _compose(["heightsynth.patch=big"])


def test_btfsynth_stage_writes_a_btf_that_reads_back_and_is_scored(tmp_path):
    # grazing lights among the wanted configurations, so that some texels are in cast shadow
    (tmp_path / "configs.csv").write_text(
        "".join(f"{t},{p},{v},0\n" for t in (0, 45, 80) for p, v in ((0, 0), (120, 30), (250, 60)))
    )
    cfg = app.to_config(
        _compose(
            TINY
            + [
                "stages=[dataset,hfs,btfsynth]",
                "solver.max_iter=5",
                "solver.stages=1",
                "btfsynth.method=nearest",
                "dataset.family=cracks",
                f"configs={tmp_path / 'configs.csv'}",
            ]
        )
    )
    metrics = pipeline.run(cfg, tmp_path / "run")  # not beside its input: a run's folder is its own
    btf = read_sampleset(tmp_path / "run" / "btfsynth" / "btf")
    truth = read_sampleset(tmp_path / "run" / "ground_truth" / "btf")
    assert len(btf) == len(truth) == 9 and btf.images.shape == truth.images.shape
    torch.testing.assert_close(btf.configs, truth.configs)
    figures = metrics["stages"]["btfsynth"]
    assert figures["configs"] == 9 and 0 < figures["accuracy"]["ssim"] <= 1
    # the shadow figures, recomputed from the files: the truth's cast shadows rendered again
    gt = tmp_path / "run" / "ground_truth"
    material = json.loads((gt / "material.json").read_text())
    shadow = render(
        read_height(gt / "height.exr"),
        read_albedo(gt / "albedo.exr"),
        truth.configs.float(),
        brdf=Brdf(**material["brdf"]),
        boundary=material["boundary"],
    ).shadow
    dark = shadow[:, None].expand_as(btf.images)
    mse = (btf.images.clamp(0, 1) - truth.images.clamp(0, 1))[dark].double().square().mean()
    accuracy = figures["accuracy"]
    assert 0 < accuracy["shadow_share"] == pytest.approx(shadow.float().mean().item())
    assert accuracy["psnr_shadow_db"] == pytest.approx(float(10 * torch.log10(1 / mse)), abs=1e-3)
    assert -1 <= accuracy["ssim_shadow"] <= 1
    assert (tmp_path / "run" / "btfsynth" / "contact_sheet.png").stat().st_size > 0
    # a btfsynth job from that run scores the same, shadows included
    again = pipeline.run(
        app.to_config(
            _compose(
                TINY
                + [
                    "stages=[btfsynth]",
                    f"from_run={tmp_path / 'run'}",
                    "btfsynth.method=nearest",
                    "dataset.family=cracks",
                    f"configs={tmp_path / 'configs.csv'}",
                ]
            )
        ),
        tmp_path / "again",
    )
    assert again["stages"]["btfsynth"]["accuracy"] == pytest.approx(accuracy)


def test_a_later_job_loads_the_recovery_as_the_run_had_it(tmp_path):
    run = tmp_path / "run"
    cfg = app.to_config(_compose(TINY + ["stages=[dataset,hfs]", "solver.method=photometric"]))
    figures = pipeline.run(cfg, run)["stages"]["hfs"]
    assert figures["normals"] == "per pixel"
    loaded = hfs.load_outputs(run)
    assert loaded.method == figures["method"] and loaded.periodic == (figures["boundary"] == "periodic")
    torch.testing.assert_close(loaded.normals, read_exr(run / "hfs" / "normals.exr"))
    assert loaded.normals.norm(dim=0).sub(1).abs().max() < 1e-4
    plain = tmp_path / "plain"
    pipeline.run(app.to_config(_compose(TINY + ["stages=[dataset,hfs]", "solver.method=hfs"])), plain)
    assert hfs.load_outputs(plain).normals is None  # the height's own: nothing per pixel to carry


def test_btfsynth_stage_needs_the_recovered_height(tmp_path):
    cfg = app.to_config(_compose(TINY + ["stages=[dataset,btfsynth]"]))
    with pytest.raises(pipeline.BtfInputError, match="btfsynth"):
        pipeline.run(cfg, tmp_path)


def _btf_job(*extra):
    return app.to_config(
        _compose(
            TINY
            + [
                "solver.max_iter=5",
                "solver.stages=1",
                "output.contact_sheet=false",
                "btfsynth.method=blockcopy",
                "btfsynth.block_sizes=[8,4]",
                *extra,
            ]
        )
    )


def test_btfsynth_resumes_and_its_shards_merge_into_the_whole_btf(tmp_path):
    whole = pipeline.run(_btf_job(), tmp_path / "whole")["stages"]["btfsynth"]
    assert whole["resumed"] == 0
    reference = read_sampleset(tmp_path / "whole" / "btfsynth" / "btf")
    # A killed run: one image is missing and another is half-written under a temporary name.
    folder = tmp_path / "whole" / "btfsynth" / "btf"
    (folder / reference.files[4]).unlink()
    (folder / "manifest.json").unlink()
    partial = folder / ".tl045_pl000_tv000_pv000.exr.tmp-1-0123abcd"
    partial.write_bytes(b"partial")
    (tmp_path / "whole" / "metrics.json").unlink()  # written only when a run ends
    again = pipeline.run(_btf_job(), tmp_path / "whole")["stages"]["btfsynth"]
    assert again["resumed"] == 8 and again["accuracy"] == pytest.approx(whole["accuracy"])
    torch.testing.assert_close(read_sampleset(folder).images, reference.images)
    assert not partial.exists()
    shards = []
    for i in range(3):
        run = tmp_path / f"shard{i}"
        figures = pipeline.run(_btf_job(f"btfsynth.shard={i}", "btfsynth.num_shards=3"), run)["stages"]
        assert figures["btfsynth"]["configs"] == 3 and figures["dataset"]["ground_truth_configs"] == 3
        shards.append(run / "btfsynth" / "btf")
    assert merge_samplesets(shards, tmp_path / "merged") == 9
    merged = read_sampleset(tmp_path / "merged")
    order = [merged.files.index(f) for f in reference.files]
    torch.testing.assert_close(merged.images[order], reference.images)
    with pytest.raises(pipeline.BtfInputError, match="shard"):
        pipeline.run(_btf_job("btfsynth.shard=3", "btfsynth.num_shards=3"), tmp_path / "bad")


def test_btfsynth_half_writes_half_float_exr_images_of_the_same_btf(tmp_path):
    pipeline.run(_btf_job(), tmp_path / "full")
    pipeline.run(
        _btf_job("stages=[btfsynth]", f"from_run={tmp_path / 'full'}", "btfsynth.half=true"), tmp_path / "half"
    )
    full, half = (read_sampleset(tmp_path / run / "btfsynth" / "btf") for run in ("full", "half"))
    torch.testing.assert_close(half.images, full.images, rtol=1e-3, atol=1e-4)
    sizes = [
        sum(f.stat().st_size for f in (tmp_path / run / "btfsynth" / "btf").glob("*.exr")) for run in ("full", "half")
    ]
    assert sizes[1] < 0.75 * sizes[0]


def test_a_finished_run_of_the_same_config_is_not_run_again(tmp_path):
    first = pipeline.run(_btf_job(), tmp_path)
    assert len(first["config_sha256"]) == 64 and first["peak_rss_mib"] > 100  # torch alone takes more
    assert pipeline.run(_btf_job(), tmp_path) == first  # returned as recorded, nothing recomputed
    # threads do not change results, so they do not change the config's identity
    assert pipeline.run(_btf_job("threads=1"), tmp_path) == first
    image = tmp_path / "btfsynth" / "btf" / read_sampleset(tmp_path / "btfsynth" / "btf").files[0]
    stamp = image.stat().st_mtime_ns
    with pytest.raises(pipeline.BtfInputError, match="btfsynth.k: 3 -> 1"):  # another run's folder
        pipeline.run(_btf_job("btfsynth.k=1"), tmp_path)
    other = pipeline.run(_btf_job("btfsynth.k=1", "overwrite=true"), tmp_path)
    assert other["config_sha256"] != first["config_sha256"] and other["time_total_s"] != first["time_total_s"]
    assert other["stages"]["btfsynth"]["resumed"] == 0  # another config's images are not reused
    # resume=false runs again from scratch: every image is made anew
    fresh = pipeline.run(_btf_job("btfsynth.k=1", "resume=false"), tmp_path)
    assert fresh["stages"]["btfsynth"]["resumed"] == 0 and image.stat().st_mtime_ns != stamp


def test_btfsynth_starts_from_an_earlier_run_and_synthesizes_a_new_surface(tmp_path):
    pipeline.run(_btf_job("stages=[dataset,hfs]"), tmp_path / "first")
    later = pipeline.run(
        _btf_job(
            "stages=[heightsynth,btfsynth]",
            f"from_run={tmp_path / 'first'}",
            "btfsynth.mode=synthesize",
            "btfsynth.method=auto",
            "heightsynth.size=[48,40]",
        ),
        tmp_path / "later",
    )
    assert later["from_run"]["loaded"] == ["dataset", "hfs"]
    assert (later["stages"]["btfsynth"]["method"], later["stages"]["btfsynth"]["shading"]) == ("blockcopy", "reference")
    btf = read_sampleset(tmp_path / "later" / "btfsynth" / "btf")
    assert btf.images.shape == (9, 3, 48, 40) and torch.isfinite(btf.images).all()
    assert "accuracy" not in later["stages"]["btfsynth"]  # a new surface has no truth
    cfg = _btf_job("stages=[btfsynth]", f"from_run={tmp_path / 'first'}", "btfsynth.mode=synthesize")
    with pytest.raises(pipeline.BtfInputError, match="heightsynth"):
        pipeline.run(cfg, tmp_path / "no_height")


def test_btfsynth_auto_picks_a_method_and_rotation_of_anisotropic_data_is_an_error(tmp_path):
    figures = pipeline.run(_btf_job("btfsynth.method=auto", "btfsynth.holdout=3"), tmp_path / "auto")
    chosen = figures["stages"]["btfsynth"]
    assert set(chosen["auto_scores_db"]) == {f"{m}/{s}" for m, s in btfsynth.AUTO_CANDIDATES}
    # the run's summary.md says what auto chose and why, with every candidate's score
    page = (tmp_path / "auto" / "summary.md").read_text()
    assert f"- btfsynth: {chosen['method']}/{chosen['shading']} (auto's choice by held-out samples" in page
    assert all(f"{k} {v:.2f}" in page for k, v in chosen["auto_scores_db"].items())
    assert chosen.get("auto_kept", "") in page
    assert f"PSNR {chosen['accuracy']['psnr_db']:.2f} dB" in page
    # The BTF auto wrote is the chosen method's, image for image.
    fixed = _btf_job(f"btfsynth.method={chosen['method']}", f"btfsynth.shading={chosen['shading']}")
    pipeline.run(fixed, tmp_path / "fixed")
    made, direct = (read_sampleset(tmp_path / run / "btfsynth" / "btf") for run in ("auto", "fixed"))
    assert torch.equal(made.configs, direct.configs) and torch.equal(made.images, direct.images)
    cfg = _btf_job("dataset.family=grooves", "dataset.isotropic=false", "btfsynth.rotate=true")
    with pytest.raises(pipeline.BtfInputError, match="anisotropic"):
        pipeline.run(cfg, tmp_path / "aniso")


def test_merge_command_joins_folders_and_refuses_an_unfinished_one(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    configs = torch.deg2rad(torch.tensor([[30.0, 0, 0, 0], [45, 90, 0, 0]], dtype=torch.float64))
    write_sampleset(a, SampleSet(images=torch.rand(2, 3, 8, 8), configs=configs))
    write_sampleset(b, SampleSet(images=torch.rand(1, 3, 8, 8), configs=configs[:1] + 0.1))
    assert app.merge_main([str(tmp_path / "m"), str(a), str(b)]) == 0
    assert len(read_sampleset(tmp_path / "m")) == 3
    assert app.merge_main([str(tmp_path / "again"), str(a), str(a)]) == 2
    assert "is in both" in capsys.readouterr().err
    (b / "manifest.json").unlink()
    assert app.merge_main([str(tmp_path / "n"), str(a), str(b)]) == 2
    assert "not a finished" in capsys.readouterr().err and not (tmp_path / "n").exists()


def test_scene_stage_pictures_each_shape_both_ways(tmp_path):
    cfg = _btf_job(
        "stages=[dataset,hfs,scene]",
        "dataset.size=[32,32]",
        "scene.size=[24,24]",
        "scene.shapes=[plane,sphere]",
        "scene.tolerance_deg=20",
        "scene.texels_per_unit=16",
    )
    figures = pipeline.run(cfg, tmp_path)["stages"]["scene"]
    assert set(figures["shapes"]) == {"plane", "sphere"}
    # A distant light and a perspective camera: the plane needs a few configurations, the sphere more.
    assert figures["shapes"]["plane"]["configs_needed"] < figures["shapes"]["sphere"]["configs_needed"]
    assert figures["configs_union"] <= sum(s["configs_needed"] for s in figures["shapes"].values())
    assert all(s["psnr_db"] > 10 for s in figures["shapes"].values())
    assert (tmp_path / "scene" / "scenes.png").stat().st_size > 1000
    with pytest.raises(pipeline.BtfInputError, match="scene"):
        pipeline.run(_btf_job("stages=[dataset,hfs,scene]", "scene.shapes=[]"), tmp_path / "bad")


def test_a_failing_stage_is_recorded_in_the_metrics(tmp_path, monkeypatch):
    # past the start-up checks, the library's own check of k stops the stage
    monkeypatch.setattr(pipeline, "check_config", lambda cfg: [])
    cfg = _btf_job("stages=[dataset,hfs,btfsynth]", "btfsynth.k=0")
    with pytest.raises(pipeline.BtfInputError, match="btfsynth.k"):
        pipeline.run(cfg, tmp_path)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["failure"]["stage"] == "btfsynth" and "btfsynth.k" in saved["failure"]["message"]
    assert "hfs" in saved["stages"] and "btfsynth" not in saved["stages"]


def test_a_suite_entry_on_absent_data_is_a_recorded_skip(tmp_path):
    cfg = app.to_config(
        _compose(["suite=item1", f"dataset.path={tmp_path / 'absent'}", f"suite.requires=[{tmp_path / 'absent'}]"])
    )
    metrics = pipeline.run(cfg, tmp_path / "run")
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["skipped"]["missing"] == [str(tmp_path / "absent")] and metrics["stages"] == {}
