"""Start-up checks of the settings and checks of the input data (btftorch.checks, btftorch.io):
every refusal names its key or file and, where there is one, the figure."""

import dataclasses
import json
import logging
import math
import subprocess
import sys

import pytest
import torch
from hydra.errors import ConfigCompositionException

from btftorch import app, checks, config, hfs_options, io, pipeline, runs, samplesets
from btftorch.configsets import parse_configs
from btftorch.conventions import MANIFEST_FORMAT
from btftorch.errors import BtfInputError
from btftorch.regress import compose as _compose

SOLVER = ["solver.max_iter=5", "configs=ubo81:729"]
TINY = ["dataset.size=[32,32]", "dataset.samples.count=8", *SOLVER]


@pytest.fixture(scope="module", autouse=True)
def _registered():
    app.register_configs()


def _config(*overrides):
    return app.to_config(_compose([*TINY, *overrides]))


def _folder_config(folder, *overrides):
    return app.to_config(_compose(["dataset=folder", f"dataset.path={folder}", *SOLVER, *overrides]))


def _refused_at_start(cfg, tmp_path) -> str:
    """The message of a run refused before any stage: nothing is written."""
    out = tmp_path / "run"
    with pytest.raises(BtfInputError) as err:
        pipeline.run(cfg, out)
    assert not out.exists()
    return str(err.value)


def _captures(folder, images, configs_deg, mask=None):
    configs = torch.deg2rad(torch.tensor(configs_deg, dtype=torch.float64))
    samplesets.write_sampleset(folder, samplesets.SampleSet(images=images, configs=configs, mask=mask))
    return folder


FIVE_LIGHTS = [[30.0, 0, 0, 0], [45, 90, 0, 0], [50, 200, 0, 0], [20, 300, 0, 0], [60, 150, 0, 0]]


# ----------------------------------------------------------------------------- the schema


def test_choices_are_refused_at_composition_naming_the_key():
    for override, key in (
        ("btfsynth.method=bogus", "btfsynth.method"),
        ("render.method=raytrace", "render.method"),
        ("scene.shapes=[torus]", "scene.shapes"),
        ("stages=[dataset,paint]", "stages"),
        ("dataset.family=marble", "dataset.family"),
    ):
        with pytest.raises(ConfigCompositionException) as err:
            _compose([override])
        assert key in str(err.value) and "expected one of" in str(err.value.__cause__), override


def test_choices_reach_the_library_as_their_strings():
    cfg = _config("solver.specular=off", "btfsynth.align=none", "render.compile=true")
    assert isinstance(cfg.btfsynth.method, config.BtfsynthMethod) and cfg.btfsynth.method == "auto"
    assert f"{cfg.render.method}" == "maxmip" and cfg.solver.specular in ("fit", "off") and cfg.btfsynth.align == "none"
    assert "btfsynth" in cfg.stages and pipeline.STAGES[cfg.stages[0]] is pipeline.run_dataset_stage
    # metrics.json and the resume digest hold the values, as they did for plain strings
    plain = {
        f.name: (
            getattr(cfg.render, f.name).value
            if isinstance(getattr(cfg.render, f.name), config.Choice)
            else getattr(cfg.render, f.name)
        )
        for f in dataclasses.fields(cfg.render)
    }
    assert runs.config_digest(cfg) == runs.config_digest(dataclasses.replace(cfg, render=config.RenderConfig(**plain)))
    assert json.loads(json.dumps(dataclasses.asdict(cfg), default=str))["render"]["method"] == "maxmip"
    assert checks.check_config(cfg) == []


def test_the_schema_module_loads_without_torch():
    code = "import sys, btftorch.config; assert 'torch' not in sys.modules, 'torch loaded'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    options = [f.name for f in dataclasses.fields(hfs_options.HfsOptions)]
    assert [f.name for f in dataclasses.fields(config.SolverConfig)][: len(options)] == options


# ----------------------------------------------------------------------------- settings


@pytest.mark.parametrize(
    "overrides, named",
    [
        (["heightsynth.size=[0,0]"], ["heightsynth.size", "[0, 0]"]),
        (["btfsynth.block_sizes=[]"], ["btfsynth.block_sizes", "[]"]),
        (["threads=-1"], ["threads", "-1"]),
        (["dataset.samples.max_theta_l=95"], ["dataset.samples.max_theta_l", "95"]),
        (["dataset.noise=-1"], ["dataset.noise", "-1"]),
        (["dataset.size=[2,2]"], ["dataset.size", "[2, 2]"]),
        (["render.compile=maybe"], ["render.compile", "maybe"]),
        (["btfsynth.select_crop=8"], ["btfsynth.select_crop", "8"]),
        (["btfsynth.shard=3", "btfsynth.num_shards=3"], ["btfsynth.shard", "3"]),
        (["scene.light=[95,0]"], ["scene.light", "95"]),
        (["dataset.samples.count=2"], ["dataset.samples.count", "2 samples"]),
        (["dataset.samples.kind=ubo81", "dataset.samples.count=5000"], ["dataset.samples.count=5000"]),
        (["btfsynth.block_sizes=[64,8]"], ["btfsynth.block_sizes", "block 64", "32 x 32"]),
        (["btfsynth.block_sizes=[32,8]", "btfsynth.select_crop=16"], ["btfsynth.block_sizes", "select_crop (16)"]),
        (["stages=[hfs,dataset]"], ["stages", "'hfs' needs the 'dataset'"]),
        (["btfsynth.mode=synthesize"], ["stages", "'btfsynth' (btfsynth.mode=synthesize) needs the 'heightsynth'"]),
        (
            ["btfsynth.method=nearest", "btfsynth.mode=synthesize", "stages=[dataset,hfs,heightsynth,btfsynth]"],
            ["btfsynth.method=nearest", "synthesize"],
        ),
        (["dataset.isotropic=false", "btfsynth.rotate=true"], ["btfsynth.rotate", "anisotropic"]),
        (["configs=ubo81:0"], ["configs", "stride"]),
        (["solver.fine_stages=0"], ["solver.fine_stages", "0"]),
        (["solver.full_schedule_texels=4"], ["solver.full_schedule_texels", "4"]),
        (["solver.light_distance=near"], ["solver.light_distance", "near"]),
        (["solver.light_distance=-5"], ["solver.light_distance", "-5"]),
        (["solver.response=0"], ["solver.response", "0"]),
        (["solver.response=gamma"], ["solver.response", "gamma"]),
    ],
)
def test_bad_settings_are_refused_before_any_stage_naming_the_key(tmp_path, overrides, named):
    message = _refused_at_start(_config(*overrides), tmp_path)
    for part in named:
        assert part in message, (part, message)


def test_every_wrong_setting_is_in_the_one_message():
    with pytest.raises(BtfInputError) as err:
        checks.check_config(_config("threads=-1", "dataset.noise=-1", "heightsynth.patch=4"))
    assert str(err.value).startswith("3 settings are wrong")
    assert all(k in str(err.value) for k in ("threads", "dataset.noise", "heightsynth.patch"))


def test_plain_dataclass_callers_are_checked_too():
    cfg = config.Config(dataset=config.SyntheticDataset(family="marble", size=[32, 32]))
    with pytest.raises(BtfInputError, match="dataset.family must be one of bumps.*'marble'"):
        checks.check_config(cfg)
    with pytest.raises(BtfInputError, match="dataset.height is required"):
        checks.check_config(config.Config(dataset=config.HeightmapDataset()))


def test_keys_added_with_plus_that_nothing_reads_are_refused_with_the_closest_key(tmp_path):
    message = _refused_at_start(app.to_config(_compose([*TINY, "+solver.max_itr=5"])), tmp_path)
    assert "solver.max_itr" in message and "did you mean solver.max_iter?" in message
    assert "dataset.samples.cont" in _refused_at_start(
        app.to_config(_compose([*TINY, "+dataset.samples.cont=3"])), tmp_path
    )
    # a dictionary setting takes any key
    assert checks.check_config(app.to_config(_compose([*TINY, "+dataset.height_params.scale=2"]))) == []


def test_the_command_refuses_an_unknown_key_with_one_message_and_exit_2(tmp_path, cli_refusal):
    out = cli_refusal(*TINY, "+solver.max_itr=5", f"hydra.run.dir={tmp_path / 'r'}", cwd=tmp_path)
    assert "solver.max_itr" in out


@pytest.mark.parametrize("side", [1, 3])
def test_a_tiny_height_map_is_refused_at_start(tmp_path, side):
    io.write_height(tmp_path / "h.exr", torch.rand(side, side))
    cfg = app.to_config(_compose(["dataset=heightmap", f"dataset.height={tmp_path / 'h.exr'}", *SOLVER]))
    message = _refused_at_start(cfg, tmp_path)
    assert "dataset.height" in message and f"{side} x {side} texels" in message


def test_tiny_captures_and_blocks_larger_than_them_are_refused_at_start(tmp_path):
    folder = _captures(tmp_path / "tiny", torch.rand(5, 3, 2, 2), FIVE_LIGHTS)
    message = _refused_at_start(_folder_config(folder), tmp_path)
    assert "dataset.path" in message and "2 x 2" in message
    folder = _captures(tmp_path / "small", torch.rand(5, 3, 12, 12), FIVE_LIGHTS)
    message = _refused_at_start(_folder_config(folder, "btfsynth.method=blockcopy"), tmp_path)
    assert "btfsynth.block_sizes" in message and "block 16" in message and "12 x 12" in message


# ----------------------------------------------------------------------------- data


def test_negative_black_and_saturated_captures(tmp_path, caplog):
    images = torch.rand(5, 3, 16, 16) * 0.5 + 0.1
    negative = images.clone()
    negative[2, :, :4] = -0.3
    with pytest.raises(BtfInputError) as err:
        checks.check_captures(
            samplesets.SampleSet(images=negative, configs=torch.zeros(5, 4), files=list("abcde")), "caps"
        )
    assert "caps" in str(err.value) and "192 pixel values (5.00%)" in str(err.value) and "-0.3" in str(err.value)
    assert "'c'" in str(err.value)
    slightly = images.clone()
    slightly[0, 0, 0, 0] = -0.001  # noise about black
    assert checks.check_captures(samplesets.SampleSet(images=slightly, configs=torch.zeros(5, 4)), "caps") == []
    dark = images.clone()
    dark[3] = 0
    with pytest.raises(BtfInputError, match=r"caps: 1 of 5 images are black .*'d'"):
        checks.check_captures(samplesets.SampleSet(images=dark, configs=torch.zeros(5, 4), files=list("abcde")), "caps")
    clipped = images.clone()
    clipped[1, :, :8] = 1.0
    with caplog.at_level(logging.WARNING):
        warnings = checks.check_captures(
            samplesets.SampleSet(images=clipped, configs=torch.zeros(5, 4), files=list("abcde")), "caps"
        )
    assert len(warnings) == 1 and "50.0%" in warnings[0] and "'b'" in warnings[0] and "saturated" in caplog.text


def test_a_black_capture_stops_the_dataset_stage_and_warnings_reach_the_metrics(tmp_path):
    images = torch.rand(5, 3, 16, 16) * 0.5 + 0.1
    images[4] = 0
    folder = _captures(tmp_path / "caps", images, FIVE_LIGHTS)
    with pytest.raises(BtfInputError, match="tl060_pl150_tv000_pv000.exr"):
        pipeline.run(_folder_config(folder, "stages=[dataset]"), tmp_path / "run")
    images[4] = 0.5
    images[0, :, :8] = 1.0
    _captures(folder, images, FIVE_LIGHTS)
    figures = pipeline.run(_folder_config(folder, "stages=[dataset]", "output.contact_sheet=false"), tmp_path / "run2")[
        "stages"
    ]["dataset"]
    assert len(figures["warnings"]) == 1 and "saturated" in figures["warnings"][0]


def test_an_all_zero_mask_is_refused(tmp_path):
    folder = _captures(tmp_path / "caps", torch.rand(2, 3, 8, 8), FIVE_LIGHTS[:2])
    io.write_image(folder / "mask.png", torch.zeros(1, 8, 8), srgb=False)
    with pytest.raises(BtfInputError, match=r"mask\.png.*no pixel valid"):
        samplesets.read_sampleset(folder)


def test_files_of_one_configuration_are_refused_naming_both(tmp_path):
    # theta 0: every phi names the same direction
    io.write_exr(tmp_path / "tl000_pl000_tv000_pv000.exr", torch.rand(3, 4, 5))
    io.write_exr(tmp_path / "tl000_pl090_tv000_pv000.exr", torch.rand(3, 4, 5))
    with pytest.raises(BtfInputError) as err:
        samplesets.read_sampleset(tmp_path)
    assert "tl000_pl000_tv000_pv000.exr' and 'tl000_pl090_tv000_pv000.exr" in str(err.value)
    (tmp_path / "tl000_pl090_tv000_pv000.exr").unlink()
    io.write_exr(tmp_path / "b.exr", torch.rand(3, 4, 5))
    samples = [
        {"file": "tl000_pl000_tv000_pv000.exr", "theta_l": 30, "phi_l": 10, "theta_v": 0, "phi_v": 0},
        {"file": "b.exr", "theta_l": 30, "phi_l": 370, "theta_v": 0, "phi_v": 0},
    ]
    (tmp_path / "manifest.json").write_text(
        json.dumps({"format": MANIFEST_FORMAT, "color_space": "linear", "space": "rectified", "samples": samples})
    )
    with pytest.raises(BtfInputError, match="tl000_pl000_tv000_pv000.exr' and 'b.exr' are the same configuration"):
        samplesets.read_sampleset(tmp_path)


def test_a_manifest_listing_a_file_twice_is_refused(tmp_path):
    io.write_exr(tmp_path / "a.exr", torch.rand(3, 4, 5))
    samples = [
        {"file": "a.exr", "theta_l": 10, "phi_l": 0, "theta_v": 0, "phi_v": 0},
        {"file": "./a.exr", "theta_l": 20, "phi_l": 0, "theta_v": 0, "phi_v": 0},
    ]
    (tmp_path / "manifest.json").write_text(
        json.dumps({"format": MANIFEST_FORMAT, "color_space": "linear", "space": "rectified", "samples": samples})
    )
    with pytest.raises(BtfInputError, match=r"manifest\.json: samples\[1\] lists './a.exr' again \(samples\[0\]"):
        samplesets.read_sampleset(tmp_path)


def _rti(folder, below_horizon_deg):
    lights = [
        (0.5, 0.1, 0.8),
        (0.0, 0.6, 0.7),
        (math.cos(math.radians(below_horizon_deg)), 0.0, -math.sin(math.radians(below_horizon_deg))),
    ]
    for i in range(3):
        io.write_image(folder / f"image{i}.png", torch.full((3, 8, 8), 0.2 * (i + 1)))
    (folder / "dirs.lp").write_text(
        "3\n" + "".join(f"image{i}.png {x} {y} {z}\n" for i, (x, y, z) in enumerate(lights))
    )


def test_a_light_just_below_the_horizon_is_clamped_and_further_below_refused(tmp_path, caplog):
    _rti(tmp_path, 0.07)  # as in one light of the development capture item7
    with caplog.at_level(logging.WARNING):
        samples = samplesets.read_sampleset(tmp_path)
    assert samples.configs_degrees()[2, 0].item() == pytest.approx(samplesets.HORIZON_THETA_DEG)
    assert "image2.png" in caplog.text and "0.07 deg below the horizon" in caplog.text
    assert "clamped" in samples.meta["read_warnings"][0]
    _rti(tmp_path, 0.8)
    with pytest.raises(BtfInputError, match=r"image2\.png.*theta must be in \[0, 90\) degrees, got 90.8"):
        samplesets.read_sampleset(tmp_path)


def test_a_truncated_exr_and_absurd_pixels_are_refused_naming_the_file(tmp_path):
    good = tmp_path / "tl010_pl000_tv000_pv000.exr"
    io.write_exr(good, torch.rand(3, 8, 8))
    (tmp_path / "tl020_pl000_tv000_pv000.exr").write_bytes(good.read_bytes()[:-40])
    with pytest.raises(BtfInputError, match=r"tl020_pl000_tv000_pv000\.exr.*truncated"):
        samplesets.read_sampleset(tmp_path)
    image = torch.rand(3, 8, 8)
    image[0, 1, 1] = 1e30
    io.write_exr(tmp_path / "tl020_pl000_tv000_pv000.exr", image)
    with pytest.raises(BtfInputError, match=r"tl020_pl000_tv000_pv000\.exr.* 1e\+30, beyond 65504"):
        samplesets.read_sampleset(tmp_path)


def test_a_csv_row_of_three_columns_is_named_by_its_line(tmp_path):
    (tmp_path / "c.csv").write_text("theta_l,phi_l,theta_v,phi_v\n10,0,0,0\n20,0,0\n")
    with pytest.raises(BtfInputError, match=r"btfsynth.configs: .*c\.csv', line 3: \['20', '0', '0'\] has 3"):
        parse_configs(str(tmp_path / "c.csv"), key="btfsynth.configs")
    (tmp_path / "d.csv").write_text("10,0,0,0\n# a comment\n20,0,0\n")
    with pytest.raises(BtfInputError, match=r"d\.csv', line 3: .* has 3 values, not 4"):
        parse_configs(str(tmp_path / "d.csv"))
