"""The suite, the presets, the sweep report (btftorch-report) and the regression check
(btftorch-regress): comparison rules on made-up figures, the report on a made-up multirun
folder, and the composition of every preset and suite entry. No pipeline runs."""

import json
import re
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from btftorch import app, config, pipeline, regress, regress_figures, report, report_jobs
from btftorch.io import write_height

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "btftorch" / "conf"
SUITE = sorted(p.stem for p in (CONF / "suite").glob("*.yaml"))
PRESETS = ["fast", "balanced", "best"]


@pytest.fixture(scope="module", autouse=True)
def _registered():
    app.register_configs()


def _compose_all(override_sets):
    with initialize_config_module(version_base="1.3", config_module="btftorch.conf"):
        return [compose(config_name="config", overrides=list(o)) for o in override_sets]


# --------------------------------------------------------------------------- regression rules


def _current(**changes):
    figures = {
        "status": "ok",
        "time_total_s": 10.0,
        "hfs.time_s": 4.0,
        "hfs.accuracy.normal_mean_deg": 3.0,
        "btfsynth.accuracy.psnr_db": 20.0,
        "btfsynth.accuracy.ssim": 0.6,
        "btfsynth.configs": 9,
        "btfsynth.method": "blockcopy",
        "dataset.image_size": [32, 32],
        "hfs.warnings": ["x"],
    }
    figures.update(changes.pop("figures", {}))
    settings = {"dataset.size": [32, 32], "solver.max_iter": 5}
    settings.update(changes.pop("settings", {}))
    machine = {"cpu": "cpu A", "cpu_count": 2, "torch_threads": 2}
    machine.update(changes.pop("machine", {}))
    return {
        "machine": machine,
        "jobs": {
            "job": {
                "overrides": ["suite=stones_glossy"],
                "settings": settings,
                "figures": figures,
                "calibration_s": changes.pop("calibration", 0.2),
            }
        },
    }


def _verdicts(reference, current, **kw):
    return {r["figure"]: r["verdict"] for r in regress_figures.compare(reference, current, **kw)}


def test_identical_figures_pass_and_each_figure_carries_its_rule():
    ref = regress_figures.make_reference(_current(), None, reason="test")
    stored = ref["jobs"]["job"]["figures"]
    assert "hfs.warnings" not in stored  # ignored
    assert (
        stored["btfsynth.accuracy.psnr_db"]["direction"] == "higher"
        and "0.5 dB" in stored["btfsynth.accuracy.psnr_db"]["rule"]
    )
    assert stored["time_total_s"]["direction"] == "time" and stored["time_total_s"]["rel"] == 0.5
    assert stored["hfs.accuracy.normal_mean_deg"]["direction"] == "lower"
    assert stored["btfsynth.configs"]["direction"] == "same"
    assert ref["history"][-1]["reason"] == "test" and ref["updated"]
    assert not regress_figures.failed(regress_figures.compare(ref, _current()))


def test_direction_matters_and_tolerances_hold():
    ref = regress_figures.make_reference(_current(), None, reason="test")
    psnr, err, t = "btfsynth.accuracy.psnr_db", "hfs.accuracy.normal_mean_deg", "time_total_s"
    # within tolerance: 0.4 dB lower, 0.5 deg worse (allowed 0.25 + 10% of 3), 60% slower (50% + 2 s)
    v = _verdicts(ref, _current(figures={psnr: 19.6, err: 3.5, t: 16.0}))
    assert v[psnr] == v[err] == v[t] == "same"
    # beyond it, the bad way: regressions
    v = _verdicts(ref, _current(figures={psnr: 19.4, err: 3.6, t: 17.5}))
    assert v[psnr] == v[err] == "regressed" and v[t] == "slower"
    # beyond it, the good way: improvements, not failures
    rows = regress_figures.compare(ref, _current(figures={psnr: 21.0, err: 2.0, t: 4.0}))
    assert {r["figure"]: r["verdict"] for r in rows}[psnr] == "improved"
    assert {r["figure"]: r["verdict"] for r in rows}[err] == "improved"
    assert not regress_figures.failed(rows)


def test_a_perturbed_stored_figure_or_setting_fails():
    ref = regress_figures.make_reference(_current(), None, reason="test")
    perturbed = json.loads(json.dumps(ref))
    perturbed["jobs"]["job"]["figures"]["btfsynth.accuracy.psnr_db"]["value"] = 21.0  # stored 1 dB higher
    assert _verdicts(perturbed, _current())["btfsynth.accuracy.psnr_db"] == "regressed"
    changed = regress_figures.compare(ref, _current(settings={"solver.max_iter": 6}))
    assert [r["verdict"] for r in regress_figures.failed(changed)] == ["setting"]
    assert _verdicts(ref, _current(figures={"btfsynth.configs": 10}))["btfsynth.configs"] == "regressed"
    assert _verdicts(ref, _current(figures={"status": "failed"}))["status"] == "failed"
    gone = _current()
    del gone["jobs"]["job"]["figures"]["btfsynth.accuracy.ssim"]
    assert _verdicts(ref, gone)["btfsynth.accuracy.ssim"] == "missing"
    # information only: the method auto chose may change without failing
    rows = regress_figures.compare(ref, _current(figures={"btfsynth.method": "render"}))
    assert {r["figure"]: r["verdict"] for r in rows}["btfsynth.method"] == "moved" and not regress_figures.failed(rows)


def test_times_from_another_machine_are_not_held_against_it():
    ref = regress_figures.make_reference(_current(), None, reason="test")
    other = _current(machine={"cpu_count": 16}, figures={"time_total_s": 100.0})
    assert _verdicts(ref, other)["time_total_s"] == "not compared"
    assert _verdicts(ref, other, strict_times=True)["time_total_s"] == "slower"
    # a busy machine: the calibration workload ran 2x slower, so 2x the time is no regression
    slow = _current(figures={"time_total_s": 21.0}, calibration=0.4)
    assert _verdicts(ref, slow)["time_total_s"] == "same"
    assert _verdicts(ref, _current(figures={"time_total_s": 21.0}))["time_total_s"] == "slower"
    assert _verdicts(ref, _current(figures={"time_total_s": 35.0}, calibration=0.4))["time_total_s"] == "slower"
    # slower is reported, and fails only when asked (--fail-on-times)
    rows = regress_figures.compare(ref, _current(figures={"time_total_s": 35.0}))
    assert not regress_figures.failed(rows)
    assert [r["figure"] for r in regress_figures.failed(rows, times_fail=True)] == ["time_total_s"]


def _as_current(reference: dict) -> dict:
    """A run that reproduces every figure of a stored reference exactly (the `current` shape)."""
    return {
        "machine": reference["machine"],
        "jobs": {
            name: {
                "overrides": job["overrides"],
                "settings": job["settings"],
                "calibration_s": job["calibration_s"],
                "figures": {k: v["value"] for k, v in job["figures"].items()},
            }
            for name, job in reference["jobs"].items()
        },
    }


def test_the_gate_fails_on_an_accuracy_figure_and_only_reports_times(tmp_path, capsys):
    stored = json.loads(regress.REFERENCE.read_text())
    run = tmp_path / "run"
    run.mkdir()
    (run / "current.json").write_text(json.dumps(_as_current(stored)))

    def gate(reference: dict, *flags: str) -> tuple[int, str]:
        path = tmp_path / "reference.json"
        path.write_text(json.dumps(reference))
        code = regress.main(["--from", str(run), "--reference", str(path), *flags])
        return code, capsys.readouterr().out

    assert gate(stored)[0] == 0
    job, figure = "stones_glossy_fast", "btfsynth.accuracy.psnr_db"
    perturbed = json.loads(json.dumps(stored))
    entry = perturbed["jobs"][job]["figures"][figure]
    entry["value"] += regress_figures.allowed(entry) + 0.1  # the run now reads as a drop past the tolerance
    code, out = gate(perturbed)
    assert code == 1 and f"{job} {figure}" in out.split("REGRESSION")[1]
    # a time ten times over its reference: printed as slower, a failure only with --fail-on-times
    timed = json.loads(json.dumps(stored))
    clock = timed["jobs"][job]["figures"]["time_total_s"]
    clock["value"] /= 10
    code, out = gate(timed)
    assert code == 0 and "slower" in out and "time_total_s" in out
    assert gate(timed, "--fail-on-times")[0] == 1


def test_update_keeps_hand_edited_tolerances_and_records_the_reason(tmp_path, capsys):
    ref = regress_figures.make_reference(_current(), None, reason="first")
    ref["jobs"]["job"]["figures"]["btfsynth.accuracy.psnr_db"]["abs"] = 2.0  # edited by hand
    new = regress_figures.make_reference(_current(figures={"btfsynth.accuracy.psnr_db": 18.5}), ref, reason="second")
    stored = new["jobs"]["job"]["figures"]["btfsynth.accuracy.psnr_db"]
    assert stored["value"] == 18.5 and stored["abs"] == 2.0 and "2 dB" in stored["rule"]
    assert [h["reason"] for h in new["history"]] == ["first", "second"]
    # the command: --update needs a reason; --from compares a finished run folder without running
    with pytest.raises(SystemExit):
        regress.main(["--update", "--from", str(tmp_path)])
    run = tmp_path / "run"
    run.mkdir()
    (run / "current.json").write_text(json.dumps(_current(figures={"btfsynth.accuracy.psnr_db": 17.0})))
    path = tmp_path / "ref.json"
    path.write_text(json.dumps(regress_figures.make_reference(_current(), None, reason="r")))
    same = tmp_path / "same"
    same.mkdir()
    (same / "current.json").write_text(json.dumps(_current(figures={"btfsynth.accuracy.psnr_db": 19.8})))
    assert regress.main(["--from", str(same), "--reference", str(path)]) == 0
    assert regress.main(["--from", str(run), "--reference", str(path)]) == 1  # psnr dropped 3 dB
    out = capsys.readouterr().out
    assert "REGRESSION" in out and "btfsynth.accuracy.psnr_db" in out
    assert (run / "regress.csv").is_file()


def test_the_stored_reference_matches_the_jobs_and_states_every_rule():
    ref = json.loads(regress.REFERENCE.read_text())
    assert set(ref["jobs"]) == set(regress.JOBS), "JOBS changed: run btftorch-regress --update --reason ..."
    for name, job in ref["jobs"].items():
        assert job["overrides"] == regress.JOBS[name] and job["calibration_s"] > 0
        assert job["figures"]["status"]["value"] == "ok"
        for figure, stored in job["figures"].items():
            assert {"value", "direction", "rule"} <= set(stored), (name, figure)
    assert ref["history"] and all(h["reason"] and h["date"] for h in ref["history"])


def test_a_job_whose_data_is_absent_is_a_recorded_skip(tmp_path, monkeypatch):
    monkeypatch.setitem(regress.JOBS, "absent", ["suite=item6", "dataset.path=/nonexistent/rti/item6"])
    current = regress.run_jobs(["absent"], tmp_path)
    figures = current["jobs"]["absent"]["figures"]
    assert figures["status"] == "skipped"
    saved = json.loads((tmp_path / "absent" / "metrics.json").read_text())
    assert saved["skipped"]["missing"] == ["/nonexistent/rti/item6"] and "item6" in saved["skipped"]["reason"]
    assert (tmp_path / "absent" / ".hydra" / "overrides.yaml").is_file()


# --------------------------------------------------------------------------- report


def _png(path, color):
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (300, 120), color).save(path)


def _job(folder, overrides, config_extra, metrics, pictures=()):
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    (folder / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config_extra))
    if metrics is not None:
        (folder / "metrics.json").write_text(json.dumps(metrics))
    for i, rel in enumerate(pictures):
        _png(folder / rel, (40 * i, 100, 200))


def _metrics(total, psnr, **stages):
    figures = {
        "dataset": {"time_s": 0.2 * total},
        "hfs": {
            "time_s": 0.5 * total,
            "accuracy": {"normal_mean_deg": 2.0, "normal_median_deg": 1.0, "height_rmse": 0.1, "relight_psnr_db": 30.0},
        },
        "btfsynth": {
            "time_s": 0.3 * total,
            "method": "render",
            "shading": "template",
            "accuracy": {"psnr_db": psnr, "ssim": 0.8},
        },
    }
    figures.update(stages)
    return {
        "machine": {"cpu": "cpu A", "cpu_count": 2, "torch_threads": 2, "torch": "2"},
        "stages": figures,
        "time_total_s": total,
    }


def _fake_multirun(tmp_path):
    mr = tmp_path / "multirun"
    suite = lambda entry, family, **kw: {  # noqa: E731
        "suite": {
            "entry": entry,
            "family": family,
            "variant": "glossy",
            "note": f"{entry} note",
            "requires": [],
            **kw,
        },
        "dataset": {"kind": "synthetic", "family": family},
    }
    pics = ["contact_sheet.png", "hfs/classes.png", "btfsynth/contact_sheet.png"]
    _job(
        mr / "0",
        ["suite=stones_glossy", "preset=fast"],
        suite("stones_glossy", "stones", preset="fast"),
        _metrics(10.0, 20.0),
        pics,
    )
    write_height(mr / "0" / "hfs" / "height.exr", torch.linspace(0, 1, 64).reshape(8, 8))
    _job(
        mr / "1",
        ["suite=stones_glossy", "preset=best"],
        suite("stones_glossy", "stones", preset="best"),
        _metrics(40.0, 25.0),
        pics,
    )
    _job(
        mr / "2",
        ["suite=stones_glossy", "preset=balanced", "btfsynth.k=5"],
        suite("stones_glossy", "stones", preset="balanced"),
        _metrics(50.0, 22.0),
        pics,
    )  # dominated by job 1
    failed = _metrics(5.0, 0.0)
    del failed["stages"]["btfsynth"]
    failed["failure"] = {"stage": "btfsynth", "type": "RuntimeError", "message": "boom: see https://example.invalid/x"}
    _job(mr / "3", ["suite=grooves_diffuse", "btfsynth.k=0"], suite("grooves_diffuse", "grooves"), failed)
    absent = {
        "machine": {"cpu": "cpu A"},
        "stages": {},
        "time_total_s": 0.0,
        "failure": {
            "stage": "dataset",
            "type": "BtfInputError",
            "message": "sample-set folder '/nonexistent/rti/item6' does not exist or is not a folder",
        },
    }
    _job(mr / "4", ["suite=item6"], suite("item6", "item6", requires=["/nonexistent/rti/item6"]), absent)
    _job(mr / "5", ["suite=weave_glossy"], suite("weave_glossy", "weave"), None)  # killed: no metrics.json
    return mr


def test_report_is_one_self_contained_page_with_figures_failures_and_skips(tmp_path):
    mr = _fake_multirun(tmp_path)
    (mr / "bench").mkdir()
    (mr / "bench" / "bench_hfs_stability.csv").write_text(
        "factor,value,method,normal_mean_deg,psnr_heldout_db,time_s,finite,error\nnoise,0,hfs,0.1,50,1.5,True,\n"
    )
    _png(mr / "bench" / "bench_hfs_stability.png", (0, 0, 0))
    out = tmp_path / "rep"
    assert report.main([str(mr), "--out", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert not re.search(r"https?://", page), "the page must not reference the network"
    assert "<script" not in page and "<link" not in page
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    # the two charts, the stability chart and the thumbnails of three jobs (3 PNG + the height map)
    assert len(images) >= 3 + 3 * 3 + 1
    assert all(img.startswith("iVBORw0KGgo") for img in images)  # PNG signature
    assert "boom: see" in page and "RuntimeError" in page and "btfsynth" in page
    assert "item6 note" in page and "/nonexistent/rti/item6" in page
    assert "bench_hfs_stability.csv" in page and (out / "bench_hfs_stability.csv").is_file()
    for name in ("pareto.png", "stage_times.png", "jobs.csv"):
        assert (out / name).stat().st_size > 100, name
    rows = {r["job"]: r for r in __import__("csv").DictReader(open(out / "jobs.csv"))}
    assert [rows[j]["status"] for j in "012345"] == ["ok", "ok", "ok", "failed", "skipped", "no metrics"]
    assert [rows[j]["pareto"] for j in "012"] == ["True", "True", "False"]
    assert rows["2"]["settings"] == "btfsynth.k=5" and rows["1"]["preset"] == "best"


def test_report_places_each_preset_and_charts_the_stability_sweeps(tmp_path):
    mr = tmp_path / "multirun"
    suite = lambda entry, preset: {  # noqa: E731
        "suite": {"entry": entry, "family": entry, "preset": preset},
        "dataset": {"kind": "synthetic", "family": entry},
    }
    # (entry, preset) -> (total s, PSNR dB); entry c lacks 'best', so it is left out of the comparison
    runs = {
        ("a", "fast"): (10, 20),
        ("a", "balanced"): (40, 26),
        ("a", "best"): (90, 27),
        ("b", "fast"): (12, 24),
        ("b", "balanced"): (60, 30),
        ("b", "best"): (70, 29),
        ("c", "fast"): (11, 40),
        ("c", "balanced"): (50, 41),
    }
    for i, ((entry, preset), (total, db)) in enumerate(runs.items()):
        _job(
            mr / str(i), [f"suite={entry}", f"preset={preset}", "threads=1"], suite(entry, preset), _metrics(total, db)
        )
    for i, noise in enumerate((0.0, 0.02, 0.05)):
        metrics = _metrics(20.0, 30.0 - 100 * noise)
        metrics["stages"]["btfsynth"]["accuracy"]["psnr_shadow_db"] = 25.0 - 100 * noise
        _job(
            mr / f"s{i}", ["suite=a", "preset=fast", f"dataset.noise={noise}", "threads=1"], suite("a", "fast"), metrics
        )
    out = tmp_path / "rep"
    assert report.main([str(mr), "--out", str(out), "--stability", "none", "--no-thumbnails"]) == 0
    rows = {r["preset"]: r for r in __import__("csv").DictReader(open(out / "presets.csv"))}
    assert [rows[p]["entries"] for p in ("fast", "balanced", "best")] == ["2", "2", "2"]
    assert float(rows["fast"]["median_time_total_s"]) == 11 and float(rows["balanced"]["median_btf_psnr_db"]) == 28
    assert float(rows["best"]["mean_btf_psnr_db"]) == 28
    # per entry against balanced: a +1, b -1 dB; a 90/40, b 70/60 of the time
    assert rows["best"]["reference"] == "balanced" and float(rows["best"]["mean_gain_db"]) == 0
    assert (float(rows["best"]["min_gain_db"]), float(rows["best"]["max_gain_db"])) == (-1, 1)
    assert float(rows["fast"]["median_gain_db"]) == -6 and float(rows["balanced"]["median_gain_db"]) == 0
    assert float(rows["best"]["median_time_ratio"]) == pytest.approx((90 / 40 + 70 / 60) / 2, abs=1e-5)
    assert [rows[p]["most_accurate"] for p in ("fast", "balanced", "best")] == ["0", "1", "1"]
    assert rows["fast"]["fastest"] == "2"
    swept = list(__import__("csv").DictReader(open(out / "stability_sweeps.csv")))
    assert [(r["factor"], float(r["value"]), float(r["btf_psnr_shadow_db"])) for r in swept] == [
        ("dataset.noise", 0.0, 25.0),
        ("dataset.noise", 0.02, 23.0),
        ("dataset.noise", 0.05, 20.0),
    ]
    for name in ("presets.png", "stability_sweeps.png"):
        assert (out / name).stat().st_size > 100
    page = (out / "report.html").read_text()
    assert "Stability of each stage (sweeps)" in page and "most accurate" in page


def test_report_says_when_there_is_no_stability_csv(tmp_path):
    mr = _fake_multirun(tmp_path)
    out = tmp_path / "rep"
    assert report.main([str(mr), "--out", str(out), "--stability", "none", "--no-thumbnails"]) == 0
    page = (out / "report.html").read_text()
    assert "No stability CSV found" in page and not re.search(r"https?://", page)


def test_pareto_front_keeps_only_undominated_points():
    assert report_jobs.pareto_front([(1, 10), (2, 12), (3, 11), (4, 15), (2, 9)]) == [0, 1, 3]
    assert report_jobs.pareto_front([]) == []


# --------------------------------------------------------------------------- presets and suite


def _preset_claims(name):
    """The keys a preset file sets, flattened (its defaults list aside)."""
    data = yaml.safe_load((CONF / "preset" / f"{name}.yaml").read_text()) or {}
    data.pop("defaults", None)
    claims = regress_figures.flatten(data)
    size = yaml.safe_load((CONF / "preset_dataset" / f"{name}_synthetic.yaml").read_text())["size"]
    return claims, size


def test_each_preset_composes_and_sets_the_keys_it_claims():
    cfgs = _compose_all(
        [[f"preset={p}"] for p in PRESETS]
        + [["preset=fast", "dataset=heightmap", "dataset.height=x"], ["preset=fast", "dataset.size=[40,40]"], []]
    )
    sizes = []
    for name, cfg in zip(PRESETS, cfgs):
        claims, size = _preset_claims(name)
        assert {
            "solver.levels",
            "solver.stages",
            "solver.max_iter",
            "btfsynth.block_sizes",
            "btfsynth.k",
            "btfsynth.method",
        } <= set(claims)
        for key, value in claims.items():
            assert OmegaConf.select(cfg, key) == value, (name, key)
        assert list(cfg.dataset.size) == size
        sizes.append(size[0])
        plain = app.to_config(cfg)
        assert isinstance(plain.solver, config.SolverConfig) and plain.suite.preset == name
    assert sizes == sorted(sizes) and sizes[0] < sizes[1]  # fast < balanced <= best
    heightmap, wins, default = cfgs[3:]
    folders = _compose_all([[f"preset={p}", "dataset=folder", "dataset.path=x"] for p in PRESETS])
    factors = [app.to_config(c).dataset.downsample for c in folders]
    assert factors == [
        yaml.safe_load((CONF / "preset_dataset" / f"{p}_folder.yaml").read_text())["downsample"] for p in PRESETS
    ]
    assert factors == sorted(factors, reverse=True) and factors[0] > factors[1]  # captures: coarser is faster
    assert isinstance(app.to_config(heightmap).dataset, config.HeightmapDataset)  # no size: none set
    assert list(wins.dataset.size) == [40, 40]  # the command line wins over the preset
    assert default.suite.preset is None and list(default.dataset.size) == [128, 128]  # no preset: the defaults


def test_every_suite_entry_composes_with_the_schema():
    assert len(SUITE) >= 20
    cfgs = _compose_all([[f"suite={s}"] for s in SUITE] + [[f"suite={s}", "preset=best"] for s in SUITE])
    kinds = {"synthetic": config.SyntheticDataset, "heightmap": config.HeightmapDataset, "folder": config.FolderDataset}
    plains = [app.to_config(cfg) for cfg in cfgs]
    for name, plain in zip(SUITE + SUITE, plains):
        assert plain.suite.entry == name and plain.suite.family and plain.suite.note
        assert isinstance(plain.dataset, kinds[plain.dataset.kind])
        assert plain.stages and set(plain.stages) <= set(pipeline.STAGES) and plain.stages[0] == "dataset"
        ds = plain.dataset
        if plain.dataset.kind == "synthetic":
            assert ds.family in name and ds.isotropic == (ds.family != "grooves")
            assert (ds.brdf.specular == 0) == ("diffuse" in name)
            assert (ds.noise > 0) == name.endswith("_noisy")
        elif plain.dataset.kind == "heightmap":
            assert Path(ds.height).is_file()
        else:
            assert plain.suite.requires == [ds.path] and ds.path.endswith(name)
            assert plain.solver.method == "auto" and plain.dataset.capture == "auto"  # recognised as objects
    families = {p.dataset.family for p in plains if p.dataset.kind == "synthetic"}
    assert families == {"stones", "bumps", "cracks", "weave", "grooves"}
    assert {p.dataset.kind for p in plains} == {"synthetic", "heightmap", "folder"}


def test_each_stability_sweep_varies_one_charted_factor_that_composes():
    sweeps = sorted((CONF / "experiment").glob("stability_*.yaml"))
    assert len(sweeps) == 5
    factors = set()
    for path in sweeps:
        params = dict(yaml.safe_load(path.read_text())["hydra"]["sweeper"]["params"])
        assert params.pop("suite") in SUITE and params.pop("preset") in PRESETS
        ((key, values),) = params.items()
        assert key in report_jobs.STABILITY_KEYS, path.name
        factors.add(key)
        values = str(values).split(",")
        assert len(values) >= 4
        (cfg,) = _compose_all([[f"{key}={values[-1]}"]])
        assert float(OmegaConf.select(cfg, key)) == float(values[-1])
    assert factors == set(report_jobs.STABILITY_KEYS)  # every factor the report charts has its sweep
