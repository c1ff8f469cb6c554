"""Run folders: who owns one, what resumes, what a kill leaves, and how the command ends.

The numbered cases are those of issue 15: 1 another run's folder, 2 changed input data,
3 a kill during a run; 6 and 7 the command's exit statuses and a multirun's failures.
"""

import json
import logging
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from btftorch import app, io, pipeline, runs, samplesets
from btftorch.conventions import MANIFEST_NAME
from btftorch.errors import BtfInputError, BtfOutputError
from btftorch.samplesets import SampleSet, read_sampleset, write_sampleset

# Quick everywhere: the baseline solver, no held-out relighting, no contact sheets.
QUICK = ["solver=baseline", "solver.heldout=0", "btfsynth.method=nearest", "output.contact_sheet=false"]
FAST = ["dataset.size=[32,32]", "dataset.samples.count=8", *QUICK]
ENV = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", HYDRA_FULL_ERROR="")


@pytest.fixture(scope="module", autouse=True)
def _registered():
    app.register_configs()


def _config(*overrides):
    with initialize_config_module(version_base="1.3", config_module="btftorch.conf"):
        return app.to_config(compose(config_name="config", overrides=list(overrides)))


def _cli(*args, **popen):
    return subprocess.Popen([sys.executable, "-m", "btftorch", *args], env=ENV, text=True, **popen)


def _start(log: Path, ready, *args) -> subprocess.Popen:
    """A run of the command, once `ready()` (or once it has ended); its output goes to `log`."""
    with log.open("w") as fh:
        # SIGINT as a terminal gives it: a suite started in the background (`cmd &`) ignores
        # SIGINT, its children inherit that, and Python then installs no Ctrl-C handler.
        proc = _cli(
            *args,
            stdout=fh,
            stderr=subprocess.STDOUT,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
    while not ready() and proc.poll() is None:
        time.sleep(0.005)
    return proc


def _images(folder: Path) -> set[str]:
    """The sample images a glob of a sample-set folder finds."""
    return {
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.suffix in io.IMAGE_EXTS and p.name not in samplesets.RESERVED_NAMES
    }


def _listed(folder: Path) -> set[str]:
    return {s["file"] for s in json.loads((folder / MANIFEST_NAME).read_text())["samples"]}


# ----------------------------------------------------------------------------- 1: owned folders


def test_a_folder_holding_another_run_is_refused_unless_overwrite(tmp_path):
    # Hydra's own files, written for the coming run before it starts: not another run's.
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text("this run's config")
    (tmp_path / "app.log").write_text("a line of the stones run\n")
    keep = (".hydra", "app.log")
    pipeline.run(_config(*FAST, "configs=ubo81:729"), tmp_path, keep=keep)
    assert len(_images(tmp_path / "btfsynth" / "btf")) == 9
    other = _config(*FAST, "dataset.family=bumps", "configs=ubo81:1458")
    with pytest.raises(BtfInputError) as refused:
        pipeline.run(other, tmp_path, keep=keep)
    message = str(refused.value)
    stones, bumps = runs.config_digest(_config(*FAST, "configs=ubo81:729")), runs.config_digest(other)
    assert str(tmp_path) in message and stones[:12] in message and bumps[:12] in message
    assert "dataset.family: 'stones' -> 'bumps'" in message and "overwrite=true" in message
    assert len(_images(tmp_path / "btfsynth" / "btf")) == 9  # refused before touching anything

    other.overwrite = True
    metrics = pipeline.run(other, tmp_path, keep=keep)
    assert metrics["config_sha256"] == bumps
    for folder in (tmp_path / "btfsynth" / "btf", tmp_path / "ground_truth" / "btf"):
        assert _images(folder) == _listed(folder) and len(_listed(folder)) == 5  # no stones image left
    assert (tmp_path / ".hydra" / "config.yaml").read_text() == "this run's config"
    assert "stones" not in (tmp_path / "app.log").read_text()


def test_a_folder_of_other_files_is_refused_a_skipped_run_is_not(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(BtfInputError, match="no btftorch run"):
        pipeline.run(_config(*FAST, "stages=[dataset]"), tmp_path)
    assert (tmp_path / "notes.txt").read_text() == "mine"
    # A skipped suite entry holds nothing to keep: its folder runs the entry once the data is there.
    skipped = _config("suite=item1", f"dataset.path={tmp_path / 'absent'}", f"suite.requires=[{tmp_path / 'absent'}]")
    assert "skipped" in pipeline.run(skipped, tmp_path / "run")
    assert "dataset" in pipeline.run(_config(*FAST, "stages=[dataset]"), tmp_path / "run")["stages"]
    # Nor does a temporary alone: the marker's own, of a run killed while writing it.
    orphan = tmp_path / "killed" / f".{runs.RUN_MARKER}.tmp-1-0123abcd"
    orphan.parent.mkdir()
    orphan.write_text("{")
    pipeline.run(_config(*FAST, "stages=[dataset]"), tmp_path / "killed")
    assert not orphan.exists()


# ----------------------------------------------------------------------------- 2: changed inputs


def test_a_run_on_changed_input_data_is_another_run(tmp_path):
    configs = torch.deg2rad(
        torch.tensor([[30.0, 0, 0, 0], [45, 90, 0, 0], [60, 200, 0, 0], [40, 300, 0, 0]], dtype=torch.float64)
    )
    caps = tmp_path / "caps"
    write_sampleset(
        caps, SampleSet(images=torch.rand(4, 3, 16, 16, generator=torch.Generator().manual_seed(0)), configs=configs)
    )
    job = [*QUICK, "dataset=folder", f"dataset.path={caps}", "configs=ubo81:729"]
    first = pipeline.run(_config(*job), tmp_path / "run")
    assert len(first["inputs_sha256"]) == 64
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["inputs_sha256"] == first["inputs_sha256"]
    # Contents decide, not times: a touched file is the same input.
    for path in caps.iterdir():
        os.utime(path, (1, 1))
    assert pipeline.run(_config(*job), tmp_path / "run") == first
    # New pixels under the same names: the folder's run is of other inputs.
    write_sampleset(
        caps, SampleSet(images=torch.rand(4, 3, 16, 16, generator=torch.Generator().manual_seed(1)), configs=configs)
    )
    with pytest.raises(BtfInputError, match=r"other inputs .*dataset\.path"):
        pipeline.run(_config(*job), tmp_path / "run")
    again = pipeline.run(_config(*job, "overwrite=true"), tmp_path / "run")
    assert again["inputs_sha256"] != first["inputs_sha256"] and again["stages"]["btfsynth"]["resumed"] == 0


# ----------------------------------------------------------------------------- 3: kills


def _check_folder(run: Path) -> None:
    """What a glob of a run folder finds is complete: every file reads, every manifest lists
    exactly the images beside it; a temporary is hidden and has no extension a glob asks for."""
    for path in run.rglob("*"):
        if path.is_dir() or path.parent.name == ".hydra":
            continue
        if path.name.startswith("."):
            assert path.suffix not in (*io.IMAGE_EXTS, ".json"), path
            continue
        if path.suffix == ".exr":
            io.read_exr(path)
        elif path.suffix == ".png":
            io.read_image(path)
        elif path.suffix == ".json":
            json.loads(path.read_text())
        if path.name == MANIFEST_NAME:
            assert _listed(path.parent) == _images(path.parent), path


def test_a_run_killed_at_any_instant_leaves_complete_files_and_resumes_to_the_same_btf(tmp_path):
    job = [*FAST, "configs=ubo81:81"]
    reference = pipeline.run(_config(*job), tmp_path / "reference")
    run, log = tmp_path / "run", tmp_path / "out.txt"
    rng = random.Random(15)
    # First in btfsynth, once it has written an image (the case), then twice at random
    # within the pipeline's time (a resumed run makes the samples and the height again).
    kills = [
        (
            lambda: any((run / "btfsynth" / "btf").glob("*.exr")),
            rng.uniform(0, reference["stages"]["btfsynth"]["time_s"] / 2),
        )
    ]
    kills += [(lambda: "stage dataset" in log.read_text(), rng.uniform(0, reference["time_total_s"])) for _ in range(2)]
    for ready, delay in kills:
        proc = _start(log, ready, *job, f"hydra.run.dir={run}")
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        _check_folder(run)
    proc = _cli(*job, f"hydra.run.dir={run}", stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert proc.wait(timeout=120) == 0, proc.stderr.read()
    _check_folder(run)
    assert not [p for p in run.rglob(".*.tmp-*")]  # the resumed run removed what the kills left
    for folder in ("btfsynth/btf", "ground_truth/btf", "samples"):
        a, b = read_sampleset(run / folder), read_sampleset(tmp_path / "reference" / folder)
        assert a.files == b.files and torch.equal(a.images, b.images), folder


# ----------------------------------------------------------------------------- 6, 7: the command


def test_config_errors_exit_2_with_one_message(tmp_path):
    cases = {"dataset=folder": "dataset.path", "dataset=heightmap": "dataset.height", "dataset.famly=x": "famly"}
    procs = {
        args: _cli(args, f"hydra.run.dir={tmp_path / str(i)}", stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        for i, args in enumerate(cases)
    }
    for args, proc in procs.items():
        out = proc.communicate(timeout=120)[0]
        assert proc.returncode == 2 and cases[args] in out and "Traceback" not in out, (args, out)


def test_developers_still_get_the_traceback_with_hydra_full_error(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "btftorch", "dataset=folder", f"hydra.run.dir={tmp_path}"],
        env=dict(ENV, HYDRA_FULL_ERROR="1"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1 and "Traceback" in proc.stderr and "dataset.path" in proc.stderr


def test_ctrl_c_exits_130_with_one_line(tmp_path):
    log = tmp_path / "out.txt"
    proc = _start(
        log, lambda: "stage dataset" in log.read_text(), *FAST, "configs=ubo81:27", f"hydra.run.dir={tmp_path / 'run'}"
    )
    time.sleep(0.3)  # into the stage (its renders take a second)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    rest = log.read_text()
    assert proc.returncode == 130, rest
    assert rest.strip().splitlines()[-1] == "btftorch: interrupted" and "Traceback" not in rest
    failure = json.loads((tmp_path / "run" / "metrics.json").read_text())["failure"]
    assert failure["type"] == "KeyboardInterrupt"


def test_an_output_that_cannot_be_written_is_one_message(tmp_path, cli_refusal):
    (tmp_path / "file").write_text("")
    out = cli_refusal(f"hydra.run.dir={tmp_path / 'file' / 'run'}", cwd=tmp_path, env=ENV)
    assert "cannot write" in out and str(tmp_path / "file" / "run") in out


class _FullDisk:
    """Stands in for OpenEXR on a full disk: the write fails part way, as OpenEXR reports it."""

    ZIP_COMPRESSION, NO_COMPRESSION = io.OpenEXR.ZIP_COMPRESSION, io.OpenEXR.NO_COMPRESSION
    scanlineimage = io.OpenEXR.scanlineimage

    class File:
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def write(self, path):
            Path(path).write_bytes(b"partial")
            raise RuntimeError(f'Failed to write pixel data to image file "{path}". No space left on device.')


def test_a_full_disk_names_the_file_and_metrics_record_it(tmp_path, monkeypatch):
    monkeypatch.setattr(io, "OpenEXR", _FullDisk)
    with pytest.raises(BtfOutputError, match=r"cannot write '.*samples/.*\.exr'.*No space left") as failed:
        pipeline.run(_config(*FAST, "stages=[dataset]"), tmp_path)
    assert isinstance(failed.value, BtfInputError) and isinstance(failed.value, OSError)
    failure = json.loads((tmp_path / "metrics.json").read_text())["failure"]
    assert failure["stage"] == "dataset" and "No space left" in failure["message"]
    assert not [p for p in tmp_path.rglob("*") if p.name.startswith(".")]  # the partial file is gone


def test_a_bug_keeps_its_traceback_and_says_so(capsys):
    try:
        raise TypeError("an unexpected None")
    except TypeError as err:
        assert app._report(err) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "TypeError: an unexpected None" in err and "bug" in err.splitlines()[-1]


def test_a_multirun_runs_every_job_and_reports_the_failed_ones(tmp_path):
    caps = tmp_path / "caps"
    write_sampleset(
        caps,
        SampleSet(
            images=torch.rand(3, 3, 8, 8),
            configs=torch.deg2rad(
                torch.tensor([[30.0, 0, 0, 0], [45, 90, 0, 0], [60, 200, 0, 0]], dtype=torch.float64)
            ),
        ),
    )
    missing = tmp_path / "missing"
    proc = _cli(
        "--multirun",
        "stages=[dataset]",
        "dataset=folder",
        f"dataset.path={missing},{caps}",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 2, err
    summary = err[err.index("1 job(s) of the sweep failed") :].splitlines()
    assert len(summary) == 2 and summary[1].startswith("  job 0") and str(missing) in summary[1]
    assert "does not exist" in summary[1]
    assert "dataset" in json.loads((tmp_path / "sweep" / "1" / "metrics.json").read_text())["stages"]


def test_progress_logs_a_line_while_it_runs_and_one_at_the_end(caplog):
    from btftorch.progress import Progress

    with caplog.at_level(logging.INFO, logger="btftorch"):
        with Progress(4, desc="work", unit="image", log_every_s=0) as bar:
            for _ in range(4):
                bar.update()
        with Progress(4, desc="quiet", unit="image", enabled=False, log_every_s=0) as bar:
            bar.update(4)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 4
    assert all(lines[n - 1].startswith(f"work: {n} of 4 images ({25 * n}%), ") for n in (1, 2, 3))
    assert lines[3].startswith("work: 4 images in ") and not any("quiet" in line for line in lines)


def test_a_sharded_btf_under_submitit_resumes_a_killed_shard_and_merges_into_the_whole(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    job = [*FAST, "dataset.size=[16,16]", "dataset.samples.count=4", "configs=ubo81:729", "btfsynth.block_sizes=[8,4]"]
    whole = tmp_path / "whole"
    pipeline.run(_config(*job), whole)
    sweep = [
        "--multirun",
        "hydra/launcher=submitit_local",
        "hydra.launcher.timeout_min=10",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        "btfsynth.shard=0,1",
        "btfsynth.num_shards=2",
        *job,
    ]
    assert _cli(*sweep, cwd=tmp_path).wait(timeout=300) == 0
    # shard 1 killed before its end: an image missing, another half written, no metrics.json
    shard = tmp_path / "sweep" / "1"
    folder = shard / "btfsynth" / "btf"
    images = sorted(folder.glob("*.exr"))
    images[0].unlink()
    (folder / f".{images[1].name}.tmp-1-0123abcd").write_bytes(b"partial")
    (shard / "metrics.json").unlink()
    finished = (tmp_path / "sweep" / "0" / "metrics.json").stat().st_mtime_ns
    assert _cli(*sweep, cwd=tmp_path).wait(timeout=300) == 0
    assert json.loads((shard / "metrics.json").read_text())["stages"]["btfsynth"]["resumed"] == len(images) - 1
    assert (tmp_path / "sweep" / "0" / "metrics.json").stat().st_mtime_ns == finished  # not run again
    merged = tmp_path / "merged"
    assert samplesets.merge_samplesets([tmp_path / "sweep" / str(i) / "btfsynth" / "btf" for i in (0, 1)], merged) == 9
    reference, joined = read_sampleset(whole / "btfsynth" / "btf"), read_sampleset(merged)
    order = [joined.files.index(f) for f in reference.files]
    torch.testing.assert_close(joined.images[order], reference.images)


def test_a_long_job_says_how_long_after_its_first_step(caplog, monkeypatch):
    from btftorch import progress

    monkeypatch.setattr(progress, "LONG_S", 0.0)
    with caplog.at_level(logging.INFO, logger="btftorch"):
        with progress.Progress(5, desc="work", unit="image", log_every_s=1e9) as bar:
            bar.update()
            bar.update(4)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and lines[0].startswith("work: 5 images, about ") and "first step's pace" in lines[0]
