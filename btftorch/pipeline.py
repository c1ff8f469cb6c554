"""The pipeline: runs the stages a job asks for, in order, into a run folder.

It takes the plain dataclass configs of :mod:`btftorch.config` (Hydra builds them, but any
caller can), checks them once, claims the run folder (:mod:`btftorch.runs`), loads what an
earlier run made (from_run), and hands each stage module (datasets, hfs, heightsynth,
btfsynth, scene) its part of the config and the outputs of the stages before it. Nothing
here computes, writes or scores a stage's results, and nothing depends on Hydra.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from . import btfsynth, datasets, heightsynth, hfs, scene
from .checks import check_config
from .config import Config
from .configsets import parse_configs
from .conventions import resolve_device, to_device
from .datasets import DatasetOutputs
from .errors import BtfInputError
from .heightsynth import Surface
from .hfs_solver import HfsResult
from .io import remove_temporaries
from .metrics import normals_from_height
from .runs import (
    claim_folder,
    finished_metrics,
    machine_info,
    peak_rss_mib,
    run_digest,
    write_marker,
    write_metrics,
)

log = logging.getLogger(__name__)


@dataclass
class RunState:
    """What the stages of one run hand on to those after them: made by this run or loaded
    from an earlier one (from_run); None where neither. resume: images an interrupted run of
    this same config and inputs left are kept; btfsynth_choice: the (method, shading) the
    btfsynth stage used, which the scene stage follows; device: where every stage works
    (the `device` setting, resolved once)."""

    resume: bool = False
    device: torch.device = torch.device("cpu")
    dataset: DatasetOutputs | None = None
    recovered: HfsResult | None = None
    synthesized: Surface | None = None
    btfsynth_choice: tuple[str, str] | None = None


def _need(value, stage: str, before: str):
    """`value`, made by the stage `before`; a user error naming both when it is absent."""
    if value is None:
        raise BtfInputError(f"stages: '{stage}' needs the '{before}' stage before it (or from_run=...)")
    return value


def run_dataset_stage(cfg: Config, out: Path, state: RunState) -> dict:
    truth_configs = None
    if cfg.dataset.kind != "folder" and cfg.output.ground_truth:
        # A btfsynth job is scored on its own shard: the truth renders only those configurations.
        truth_configs = (
            btfsynth.targets(cfg.btfsynth, cfg.configs)[0] if "btfsynth" in cfg.stages else parse_configs(cfg.configs)
        )
    state.dataset = datasets.run(cfg.dataset, cfg.render, truth_configs_deg=truth_configs, device=state.device)
    datasets.write_outputs(out, cfg.dataset, state.dataset, cfg.output, resume=state.resume)
    return state.dataset.figures


def run_hfs_stage(cfg: Config, out: Path, state: RunState) -> dict:
    data = _need(state.dataset, "hfs", "dataset").data
    outputs = hfs.run(data.samples, cfg.solver, capture=data.capture, device=state.device)
    state.recovered = outputs.result
    truth_normals = data.normals_truth
    if truth_normals is None and data.truth is not None:
        truth_normals = normals_from_height(data.truth.height, periodic=data.truth.boundary == "periodic")
    hfs.write_outputs(
        out / "hfs",
        outputs.result,
        data.samples.configs_degrees(),
        contact_max=cfg.output.contact_max,
        mask=data.samples.mask,
        truth_normals=truth_normals,
        truth_height=None if data.truth is None else data.truth.height,
    )
    if data.truth is not None:
        outputs.figures["accuracy"] = hfs.score(
            outputs.result, data.truth, heldout=cfg.solver.heldout, seed=cfg.dataset.seed, render_cfg=cfg.render
        )
    elif data.normals_truth is not None:
        outputs.figures["accuracy"] = hfs.score_normals(outputs.result, data.normals_truth, data.samples.mask)
    return outputs.figures


def run_heightsynth_stage(cfg: Config, out: Path, state: RunState) -> dict:
    outputs = heightsynth.run(cfg.heightsynth, state.recovered, device=state.device)
    state.synthesized = outputs.surface
    heightsynth.write_outputs(out / "heightsynth", outputs, cfg.heightsynth)
    return {**outputs.figures, **heightsynth.score(outputs)}


def run_btfsynth_stage(cfg: Config, out: Path, state: RunState) -> dict:
    dataset = _need(state.dataset, "btfsynth", "dataset")
    targets_deg, spec = btfsynth.targets(cfg.btfsynth, cfg.configs)
    inputs = btfsynth.BtfsynthInputs(
        samples=dataset.data.samples,
        isotropic=dataset.data.isotropic,
        recovered=_need(state.recovered, "btfsynth", "hfs"),
        targets_deg=targets_deg,
        spec=spec,
        synthesized=state.synthesized,
        periodic=dataset.periodic,
        capture=dataset.data.capture,
    )
    folder = out / "btfsynth" / "btf"
    outputs = btfsynth.run(inputs, cfg.btfsynth, cfg.solver, folder=folder, resume=state.resume, device=state.device)
    state.btfsynth_choice = (outputs.method, outputs.shading)
    btfsynth.write_outputs(
        folder, outputs, cfg.btfsynth, spec, contact_max=cfg.output.contact_max if cfg.output.contact_sheet else None
    )
    accuracy = btfsynth.score(folder, outputs, dataset.truth_btf, dataset.truth_shadow)
    if accuracy is None and dataset.heldout is not None:
        accuracy = btfsynth.score_heldout(outputs, dataset.data.samples, dataset.heldout, folder=folder)
    if accuracy is not None:
        outputs.figures["accuracy"] = accuracy
    return outputs.figures


def run_scene_stage(cfg: Config, out: Path, state: RunState) -> dict:
    data = _need(state.dataset, "scene", "dataset").data
    outputs = scene.run(
        cfg.scene,
        cfg.btfsynth,
        samples=data.samples,
        isotropic=data.isotropic,
        recovered=_need(state.recovered, "scene", "hfs"),
        truth=data.truth,
        choice=state.btfsynth_choice,
        device=state.device,
    )
    scene.write_outputs(out / "scene", outputs, cfg.scene)
    return outputs.figures


STAGES = {
    "dataset": run_dataset_stage,
    "hfs": run_hfs_stage,
    "heightsynth": run_heightsynth_stage,
    "btfsynth": run_btfsynth_stage,
    "scene": run_scene_stage,
}


def load_run(run_dir: str | os.PathLike, cfg: Config, state: RunState) -> list[str]:
    """Fill `state` with the outputs of an earlier run for the stages this job does not run.

    samples/ (and ground_truth/btf when btfsynth runs) for 'dataset', hfs/ for 'hfs',
    heightsynth/ for 'heightsynth'; returns what was loaded.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise BtfInputError(f"from_run: '{run_dir}' is not a folder")
    loaded = []
    if "dataset" not in cfg.stages:
        state.dataset = datasets.load_outputs(run_dir, truth_btf="btfsynth" in cfg.stages)
        loaded.append("dataset")
    if "hfs" not in cfg.stages:
        state.recovered = hfs.load_outputs(run_dir)
        loaded += ["hfs"] if state.recovered is not None else []
    if "heightsynth" not in cfg.stages:
        state.synthesized = heightsynth.load_outputs(run_dir)
        loaded += ["heightsynth"] if state.synthesized is not None else []
    # Files are read on the CPU; the stages after work on the run's device.
    if state.dataset is not None:
        state.dataset.data.samples = to_device(state.dataset.data.samples, state.device)
        state.dataset.truth_shadow = to_device(state.dataset.truth_shadow, state.device)
    state.recovered = to_device(state.recovered, state.device)
    state.synthesized = to_device(state.synthesized, state.device)
    return loaded


def run(cfg: Config, out_dir: str | os.PathLike, *, keep: tuple[str, ...] = ()) -> dict:
    """Run the stages `cfg.stages` in order into `out_dir`; returns and writes metrics.json.

    The folder must be this run's (see :func:`btftorch.runs.claim_folder`): empty, or holding
    a run of this same config and inputs, which is resumed, or `overwrite` set. `keep` names
    what the caller wrote there for this run before it (Hydra's .hydra/ and log file): no
    run's outputs.
    """
    check_config(cfg)
    out = Path(out_dir)
    if cfg.from_run and Path(cfg.from_run).resolve() == out.resolve():
        raise BtfInputError(f"from_run: '{cfg.from_run}' is this run's own folder; write the run elsewhere")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    digest = run_digest(cfg)
    same = claim_folder(out, digest, overwrite=cfg.overwrite, keep=keep)
    if remove_temporaries(out):
        log.info("%s: removed the temporary files of an interrupted run", out)
    done = finished_metrics(out, digest) if cfg.resume and same else None
    if done is not None:
        log.info("%s already holds a finished run of this config and inputs (resume=false runs it again)", out)
        return done
    metrics: dict = {
        "machine": machine_info(),
        "config_sha256": digest.config_sha256,
        "inputs_sha256": digest.inputs_sha256,
        "device": str(device),
        "stages": {},
    }
    start = time.perf_counter()
    # Images an interrupted run left are kept only if that run had this same config and inputs.
    state = RunState(resume=cfg.resume and same, device=device)
    write_marker(out, digest)
    # A suite entry on data this machine lacks (real captures) is a skip, not a failure.
    missing = [str(path) for path in (cfg.suite.requires or []) if not Path(path).exists()]
    renderer = datasets.missing_renderer(cfg.dataset)
    if renderer:
        missing.append("mitsuba")
    if missing:
        reason = renderer or cfg.suite.note or "required data absent"
        metrics["skipped"] = {"reason": reason, "missing": missing}
        metrics["time_total_s"] = time.perf_counter() - start
        write_metrics(out, metrics)
        log.warning("skipped: %s absent (%s)", ", ".join(missing), cfg.suite.note)
        return metrics
    if cfg.from_run:
        metrics["from_run"] = {"folder": str(cfg.from_run), "loaded": load_run(cfg.from_run, cfg, state)}
    for stage in cfg.stages:
        t0 = time.perf_counter()
        log.info("stage %s", stage)
        try:
            figures = STAGES[stage](cfg, out, state)
        except (Exception, KeyboardInterrupt) as err:
            # The run's record says where and why it stopped (a sweep's report lists it), where
            # the disk takes it: a full one may, the failed write's temporary being gone.
            metrics["failure"] = {"stage": stage, "type": type(err).__name__, "message": str(err) or "interrupted"}
            metrics["time_total_s"] = time.perf_counter() - start
            with contextlib.suppress(OSError):
                write_metrics(out, metrics)
            raise
        figures["time_s"] = time.perf_counter() - t0
        metrics["stages"][stage] = figures
        log.info("stage %s done in %.2f s", stage, figures["time_s"])
    metrics["time_total_s"] = time.perf_counter() - start
    metrics["peak_rss_mib"] = peak_rss_mib()
    write_metrics(out, metrics)
    return metrics
