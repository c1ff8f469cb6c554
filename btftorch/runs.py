"""Run folders: which run a folder holds, who may write into it, and the machine a run ran on.

A run folder belongs to one run, named by the digest of its config and of the content of
its input files (:class:`RunDigest`, written first as RUN_MARKER); :func:`claim_folder`
takes a folder for a run or refuses it, and :func:`finished_metrics` finds a finished run
to return instead of running it again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import shutil
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from . import __version__
from .config import Config
from .errors import BtfInputError, BtfOutputError
from .io import atomic_write, is_temporary
from .samplesets import sampleset_files

log = logging.getLogger(__name__)


def cpu_name() -> str:
    """The processor's model name (Linux /proc/cpuinfo), else what platform reports."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """What the figures of a run depend on: processor, cores, threads, versions."""
    return {
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "btftorch": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def peak_rss_mib() -> float | None:
    """The process's peak resident memory so far (MiB; None where the platform cannot say).
    A sweep worker that ran earlier jobs reports the largest of them too."""
    try:
        import resource  # noqa: PLC0415 - POSIX only
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024 if sys.platform == "darwin" else 1024)  # bytes on macOS, KiB on Linux


def from_run_files(run_dir: Path, stages: list[str]) -> list[Path]:
    """The files the pipeline's load_run may read from the run `run_dir` for a job of `stages`."""
    files = []
    if "dataset" not in stages:
        files += sampleset_files(run_dir / "samples")
        if "btfsynth" in stages:
            files += sampleset_files(run_dir / "ground_truth" / "btf")
    if "hfs" not in stages:
        files += [run_dir / "hfs" / "height.exr", run_dir / "hfs" / "albedo.exr", run_dir / "metrics.json"]
    if "heightsynth" not in stages:
        files += [run_dir / "heightsynth" / "height_synth.exr", run_dir / "heightsynth" / "albedo_synth.exr"]
    return files


#: A run folder's owner, written before any output (metrics.json comes only at the end).
RUN_MARKER = "run_digest.json"


@dataclass
class RunDigest:
    """Which run a folder holds: its config and the content of its input files.

    settings: what config_sha256 hashes; inputs: the SHA-256 of the files each config key
    names (input_files). Both are kept to say what differs when a folder is refused.
    """

    config_sha256: str
    inputs_sha256: str
    settings: dict
    inputs: dict

    def same_run(self, other: RunDigest | None) -> bool:
        return other is not None and (other.config_sha256, other.inputs_sha256) == (
            self.config_sha256,
            self.inputs_sha256,
        )

    def differences(self, old: RunDigest) -> str:
        """What differs from the run `old`, for a message."""
        if old.config_sha256 != self.config_sha256:
            was, now = dict(_flat(old.settings)), dict(_flat(self.settings))
            keys = [k for k in sorted(was.keys() | now.keys()) if was.get(k) != now.get(k)]
            shown = ", ".join(f"{k}: {was.get(k, 'absent')!r} -> {now.get(k, 'absent')!r}" for k in keys[:6])
            return (
                f"another config (its config_sha256 {old.config_sha256[:12]}, this run's "
                f"{self.config_sha256[:12]}: {shown}{', ...' if len(keys) > 6 else ''})"
            )
        keys = [k for k in sorted(old.inputs.keys() | self.inputs.keys()) if old.inputs.get(k) != self.inputs.get(k)]
        return (
            f"other inputs (its inputs_sha256 {old.inputs_sha256[:12]}, this run's "
            f"{self.inputs_sha256[:12]}: the files of {', '.join(keys)} changed)"
        )


def _flat(settings: dict, prefix: str = "") -> Iterator[tuple[str, object]]:
    for key, value in settings.items():
        if isinstance(value, dict):
            yield from _flat(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _settings(cfg: Config) -> dict:
    """The settings that decide a run's results (not threads, resume or overwrite), as JSON values."""
    settings = {k: v for k, v in asdict(cfg).items() if k not in ("threads", "resume", "overwrite")}
    return json.loads(json.dumps(settings, default=str))


def config_digest(cfg: Config) -> str:
    """SHA-256 of the settings that decide a run's results."""
    return hashlib.sha256(json.dumps(_settings(cfg), sort_keys=True).encode()).hexdigest()


def input_files(cfg: Config) -> dict[str, list[Path]]:
    """The files a run reads, by the config key that names them."""
    ds, files = cfg.dataset, {}
    if "dataset" in cfg.stages and ds.kind == "folder":
        files["dataset.path"] = sampleset_files(ds.path)
        if ds.mask:
            files["dataset.mask"] = [Path(ds.mask)]
    elif "dataset" in cfg.stages and ds.kind == "heightmap":
        files["dataset.height"] = [Path(ds.height)]
        if ds.albedo:
            files["dataset.albedo"] = [Path(ds.albedo)]
    for key, spec in (("configs", cfg.configs), ("btfsynth.configs", cfg.btfsynth.configs)):
        if spec and str(spec).strip().partition(":")[0] != "ubo81":
            files[key] = [Path(spec)]
    if "heightsynth" in cfg.stages and cfg.heightsynth.exemplar:
        files["heightsynth.exemplar"] = [Path(cfg.heightsynth.exemplar)]
    if cfg.from_run:
        files["from_run"] = from_run_files(Path(cfg.from_run), cfg.stages)
    return files


def run_digest(cfg: Config) -> RunDigest:
    """The config's digest and the SHA-256 of the content of every input file.

    Every file is hashed in full: on item1 (60 JPEGs, 4.4 MB) that takes 8 ms (50 ms from a
    cold cache) where decoding them takes 4 s, and SHA-256 runs at about 1.2 GB/s, so even a
    dense BTF loaded with from_run costs seconds beside minutes of reading it. Sizes and
    modification times would be cheaper still, but miss a file replaced by one of the same
    size with its time kept (cp -p, rsync -t, a restored backup).
    """
    inputs = {}
    for key, paths in input_files(cfg).items():
        h = hashlib.sha256()
        for path in paths:
            h.update(f"{path}\0{_file_sha256(path)}\n".encode())
        inputs[key] = h.hexdigest()
    return RunDigest(
        config_sha256=config_digest(cfg),
        inputs_sha256=hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest(),
        settings=_settings(cfg),
        inputs=inputs,
    )


def _file_sha256(path: Path) -> str:
    """SHA-256 of a file's content; 'absent' for no file (the stage that reads it says so)."""
    if not path.is_file():
        return "absent"
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def claim_folder(out: Path, digest: RunDigest, *, overwrite: bool, keep: tuple[str, ...] = ()) -> bool:
    """Make `out` the folder of the run `digest`; True when it holds (part of) this same run.

    Absent, empty (but for `keep`) or holding a skipped run, it is taken. Holding another run
    (another config or other inputs) or files of none, it is refused with a BtfInputError
    naming both, unless `overwrite`: then it is emptied first, the marker first, so that a
    folder half emptied claims no run. A file in `keep` is emptied, not removed: the caller
    has it open (Hydra's log), and its lines so far are the old run's.
    """
    recorded = _recorded_digest(out)
    if digest.same_run(recorded):
        return True
    # A temporary alone (the marker's own, killed while written) makes no run.
    held = [p for p in out.iterdir() if p.name not in keep and not is_temporary(p.name)] if out.is_dir() else []
    if not held:
        return False
    if not overwrite and not _skipped(out):
        what = (
            digest.differences(recorded)
            if recorded is not None
            else f"files of no btftorch run (no {RUN_MARKER}; a run of an earlier version has none)"
        )
        raise BtfInputError(
            f"run folder '{out}' holds {what}: choose another folder (hydra.run.dir=...) "
            "or add overwrite=true to replace what it holds"
        )
    try:
        (out / RUN_MARKER).unlink(missing_ok=True)
        for entry in held:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink(missing_ok=True)
        for name in keep:
            if (out / name).is_file():
                os.truncate(out / name, 0)
    except OSError as err:
        raise BtfOutputError(f"cannot empty run folder '{out}': {err}") from err
    if recorded is not None and overwrite:
        log.warning("overwrite=true: removed the run of config_sha256 %s from %s", recorded.config_sha256[:12], out)
    return False


def _recorded_digest(out: Path) -> RunDigest | None:
    try:
        return RunDigest(**json.loads((out / RUN_MARKER).read_text()))
    except (OSError, ValueError, TypeError):
        return None


def _skipped(out: Path) -> bool:
    """Whether `out` holds a skipped run (a suite entry's absent data): nothing to keep."""
    try:
        return "skipped" in json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return False


def finished_metrics(out: Path, digest: RunDigest) -> dict | None:
    """The metrics of a finished run of `digest` (config and inputs) in `out`, or None: absent,
    unreadable, another run, failed, or skipped (its data may be present now)."""
    try:
        metrics = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    finished = (
        metrics.get("config_sha256") == digest.config_sha256
        and metrics.get("inputs_sha256") == digest.inputs_sha256
        and "time_total_s" in metrics
        and "failure" not in metrics
        and "skipped" not in metrics
    )
    return metrics if finished else None


def write_metrics(out: Path, metrics: dict) -> None:
    """The run's record: metrics.json and, for a person, summary.md (:func:`summary_markdown`)."""
    with atomic_write(out / "metrics.json") as tmp:
        Path(tmp).write_text(json.dumps(metrics, indent=2))
    with atomic_write(out / SUMMARY_NAME) as tmp:
        Path(tmp).write_text(summary_markdown(metrics, out))


def write_marker(out: Path, digest: RunDigest) -> None:
    """Mark `out` as the folder of the run `digest`, before any of its outputs."""
    with atomic_write(out / RUN_MARKER) as tmp:
        Path(tmp).write_text(json.dumps(asdict(digest), indent=1))


#: The run's summary for a person, beside metrics.json.
SUMMARY_NAME = "summary.md"


def _dataset_line(ds: dict) -> str:
    held = f", {ds['heldout_captures']} held out" if ds.get("heldout_captures") else ""
    return (
        f"dataset: {ds['samples']} samples of {ds['image_size'][1]} x {ds['image_size'][0]}{held}; "
        f"{ds.get('capture', 'tile')} ({ds.get('capture_reason', '')})"
    )


def _hfs_line(solved: dict) -> str:
    acc = solved.get("accuracy", {})
    boundary, normals = solved.get("boundary", "periodic"), solved.get("normals", "from the height")
    parts = [f"{solved['method']}, {boundary} boundary, normals {normals}"]
    if solved.get("light_distance") is not None:
        parts[0] += f", lights {solved['light_distance']:.0f} texels away"
    if solved.get("response", 1.0) != 1:
        parts[0] += f", values raised to {solved['response']:g}"
    if "normal_mean_deg" in acc:
        parts.append(f"normal error mean {acc['normal_mean_deg']:.2f} deg, median {acc['normal_median_deg']:.2f} deg")
    if "height_normal_mean_deg" in acc:
        parts.append(f"the height's own normals {acc['height_normal_mean_deg']:.2f} deg")
    if "height_rmse" in acc:
        parts.append(f"height RMSE {acc['height_rmse']:.2f} texels")
    return f"hfs: {'; '.join(parts)}; {solved.get('time_s', 0):.1f} s"


def _btfsynth_line(synth: dict) -> str:
    acc = synth.get("accuracy", {})
    score = ""
    if "psnr_db" in acc:
        held = f" on {acc['heldout_captures']} held-out captures" if "heldout_captures" in acc else ""
        score = f"; PSNR {acc['psnr_db']:.2f} dB, SSIM {acc.get('ssim', float('nan')):.3f}{held}"
        if "psnr_shadow_db" in acc:
            score += f", in cast shadow {acc['psnr_shadow_db']:.2f} dB"
    chosen = ""
    if synth.get("auto_scores_db"):
        scores = ", ".join(f"{k} {v:.2f}" for k, v in synth["auto_scores_db"].items())
        kept = f"; {synth['auto_kept']}" if synth.get("auto_kept") else ""
        chosen = f" (auto's choice by held-out samples, PSNR dB: {scores}{kept})"
    elif synth.get("auto_rule") or synth.get("auto_skipped"):
        chosen = f" (auto: {synth.get('auto_rule') or synth.get('auto_skipped')})"
    took = f"{synth.get('time_s', 0):.1f} s"
    return f"btfsynth: {synth['method']}/{synth['shading']}{chosen}, {synth['configs']} images{score}; {took}"


#: What the summary says each stage wrote: (stage, its folder in the run, what the folder
#: holds; {configs} is the count of the btfsynth stage's images), in the order listed.
_STAGE_FILES = (
    ("dataset", ("samples",), "the samples; contact_sheet.png"),
    ("hfs", ("hfs",), "height.exr, albedo.exr, normals.exr, normals.png, height.png"),
    ("heightsynth", ("heightsynth",), "the grown height"),
    ("btfsynth", ("btfsynth", "btf"), "{configs} EXR images, manifest.json"),
    ("scene", ("scene",), "the scene's pictures"),
)


def _files(stages: dict, out: Path) -> list[str]:
    files = [
        f"{out.joinpath(*folder)} ({holds.format_map(stages[stage])})"
        for stage, folder, holds in _STAGE_FILES
        if stage in stages
    ]
    return [*files, str(out / "metrics.json")]


def summary(metrics: dict, out: str | os.PathLike) -> list[str]:
    """The lines that close a run's log: per stage what was done and its key figures (the
    method auto chose and every candidate's score), the warnings, then where the files are
    and the time. From metrics.json as :func:`btftorch.pipeline.run` returns it.

    >>> summary({"stages": {"hfs": {"method": "photometric", "boundary": "free", "normals": "per pixel",
    ...     "time_s": 1.0, "accuracy": {"normal_mean_deg": 15.2, "normal_median_deg": 12.5}}},
    ...     "time_total_s": 2.0}, "run")[0]
    'hfs: photometric, free boundary, normals per pixel; normal error mean 15.20 deg, median 12.50 deg; 1.0 s'
    >>> summary({"stages": {"hfs": {"method": "photometric", "boundary": "free", "normals": "per pixel",
    ...     "light_distance": 2776.0, "response": 0.5, "time_s": 0.9}}, "time_total_s": 2.0}, "run")[0]
    'hfs: photometric, free boundary, normals per pixel, lights 2776 texels away, values raised to 0.5; 0.9 s'
    """
    out = Path(out)
    if "skipped" in metrics:
        return [f"skipped: {metrics['skipped'].get('reason', '')}"]
    stages = metrics.get("stages", {})
    lines = []
    describe = {"dataset": _dataset_line, "hfs": _hfs_line, "btfsynth": _btfsynth_line}
    for name, figures in stages.items():
        lines.append(
            describe[name](figures) if name in describe else f"{name}: done in {figures.get('time_s', 0):.1f} s"
        )
    lines += [f"warning ({name}): {w}" for name, figures in stages.items() for w in figures.get("warnings", [])]
    lines.append("files: " + "; ".join(_files(stages, out)))
    peak = metrics.get("peak_rss_mib")
    lines.append(f"total {metrics.get('time_total_s', 0):.1f} s" + (f", peak memory {peak:.0f} MiB" if peak else ""))
    return lines


def summary_markdown(metrics: dict, out: str | os.PathLike) -> str:
    """summary.md: the lines of :func:`summary` as a page, and where a run stopped on a fault.

    >>> print(summary_markdown({"skipped": {"reason": "mitsuba absent"}}, "run"))
    # btftorch run: run
    <BLANKLINE>
    - skipped: mitsuba absent
    <BLANKLINE>
    """
    head = [f"# btftorch run: {out}", ""]
    failure = metrics.get("failure")
    if failure:
        head += [f"**Stopped in stage {failure['stage']}**: {failure['type']}: {failure['message']}", ""]
    return "\n".join([*head, *(f"- {line}" for line in summary(metrics, out)), ""])
