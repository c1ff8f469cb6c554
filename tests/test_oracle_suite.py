"""Suite entries whose truth Mitsuba 3 renders (dataset.renderer=mitsuba): the samples and the
ground truth come from the oracle, and a machine without it records a skip, not a failure."""

from __future__ import annotations

import json

import pytest

from btftorch import app, oracle, pipeline
from btftorch.errors import BtfInputError
from btftorch.io import read_albedo, read_height
from btftorch.metrics import psnr
from btftorch.regress import compose as _compose
from btftorch.render import render
from btftorch.samplesets import read_sampleset

TINY = [
    "dataset.size=[16,16]",
    "dataset.samples.count=4",
    "dataset.spp=4",
    "configs=ubo81:729",
    "solver.max_iter=3",
    "solver.stages=1",
    "stages=[dataset,hfs]",
]


@pytest.fixture(scope="module", autouse=True)
def _registered():
    app.register_configs()


def test_without_mitsuba_an_oracle_entry_is_a_recorded_skip(tmp_path, monkeypatch):
    monkeypatch.setattr(oracle, "available", lambda: False)
    cfg = app.to_config(_compose(["suite=oracle_bumps_diffuse", *TINY]))
    metrics = pipeline.run(cfg, tmp_path / "run")
    assert "mitsuba" in metrics["skipped"]["missing"] and "btftorch[oracle]" in metrics["skipped"]["reason"]
    assert not metrics["stages"]


def test_a_glossy_oracle_truth_needs_a_uniform_albedo(tmp_path):
    cfg = app.to_config(_compose(["suite=oracle_stones_glossy", "dataset.albedo=per_feature", *TINY]))
    with pytest.raises(BtfInputError, match="dataset.albedo=uniform"):
        pipeline.run(cfg, tmp_path / "run")


def test_the_samples_and_the_truth_come_from_mitsuba(tmp_path):
    pytest.importorskip("mitsuba")
    cfg = app.to_config(_compose(["suite=oracle_bumps_diffuse", "dataset.interreflection=false", *TINY]))
    metrics = pipeline.run(cfg, tmp_path / "run")
    assert "skipped" not in metrics and metrics["stages"]["hfs"]["accuracy"]["normal_mean_deg"] < 10
    material = json.loads((tmp_path / "run" / "ground_truth" / "material.json").read_text())
    assert material["renderer"] == {"mitsuba": {"spp": 4, "interreflection": False, "seed": 0, "variant": "scalar_rgb"}}
    samples = read_sampleset(tmp_path / "run" / "samples")
    height = read_height(tmp_path / "run" / "ground_truth" / "height.exr")
    albedo = read_albedo(tmp_path / "run" / "ground_truth" / "albedo.exr")
    ours = render(height, albedo, samples.configs.float()).images
    # Direct light only, smooth bumps: the two renderers agree to the oracle's noise (4 spp),
    # and are not the same renderer (Mitsuba's images are noisy).
    agreement = psnr(samples.images, ours)
    assert 30 < agreement < 60, agreement  # measured 34 dB
