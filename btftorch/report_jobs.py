"""The jobs of a sweep as btftorch-report reads them: finding job folders, what each says
(entry, preset, settings, status, figures), the Pareto fronts, the preset comparison, the
stability-sweep rows and the stability CSVs of scripts/bench_hfs.py."""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

#: The folder above the package: the checkout in a development install.
ROOT = Path(__file__).resolve().parents[1]

#: Where scripts/bench_hfs.py --part stability writes its CSV (searched when --stability is not given).
STABILITY_PLACES = ["outputs/bench_hfs/bench_hfs_stability.csv", "docs/benchmarks/bench_hfs_stability.csv"]
STAGE_ORDER = ["dataset", "hfs", "heightsynth", "btfsynth", "scene"]
PRESET_ORDER = ["fast", "balanced", "best"]
#: Settings a stability sweep varies one at a time (btftorch --multirun +experiment=stability_*):
#: override key -> axis label.
STABILITY_KEYS = {
    "dataset.noise": "sample noise (sigma)",
    "dataset.samples.max_theta_l": "highest light (deg from normal)",
    "dataset.samples.count": "samples (images)",
    "dataset.samples.calibration_deg": "light calibration error (deg)",
    "dataset.brdf.specular": "specular strength",
}
#: The figure of each stage a stability sweep charts: (figure key, label).
STABILITY_FIGURES = [
    ("normal_mean_deg", "hfs: normal error, mean (deg)"),
    ("synth_coherence", "heightsynth: coherence"),
    ("btf_psnr_db", "btfsynth: held-out PSNR (dB)"),
    ("btf_psnr_shadow_db", "btfsynth: PSNR in cast shadow (dB)"),
]
# (an experiment names the sweep; threads and resume change how a job runs, not its results)
HIDDEN_OVERRIDE_PREFIXES = ("suite=", "preset=", "hydra.", "hydra/", "+hydra", "+experiment=", "threads=", "resume=")


def _load_yaml(path: Path):
    """A YAML file as plain Python (None when absent or unreadable)."""
    if not path.is_file():
        return None
    try:
        from omegaconf import OmegaConf  # noqa: PLC0415

        return OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    except Exception:  # noqa: BLE001 - a broken file is reported as missing, not a crash
        return None


def _resolve_paths(config: dict | None, paths: list) -> list[str]:
    """suite.requires of a saved config, with its interpolations (${dataset.path}, ${oc.env:...}) resolved."""
    if not paths:
        return []
    try:
        from omegaconf import OmegaConf  # noqa: PLC0415

        try:
            from btftorch import app  # noqa: PLC0415

            app.register_configs()  # the btf_conf resolver
        except Exception:  # noqa: BLE001
            pass
        node = OmegaConf.create(config)
        return [str(p) for p in OmegaConf.to_container(node.suite.requires, resolve=True)]
    except Exception:  # noqa: BLE001 - fall back to the text as saved
        return [str(p) for p in paths]


def find_jobs(folders: list[Path], skip: Path | None = None) -> list[Path]:
    """Job folders below `folders` (holding metrics.json or .hydra/), not descending into a job."""
    jobs: list[Path] = []
    for top in folders:
        for here, dirs, files in os.walk(top):
            path = Path(here)
            if skip is not None and path.resolve() == skip.resolve():
                dirs[:] = []
                continue
            if "metrics.json" in files or ".hydra" in dirs:
                jobs.append(path)
                dirs[:] = []
            else:
                dirs[:] = sorted(d for d in dirs if not d.startswith("."))
    return sorted(set(jobs), key=lambda p: (str(p.parent), _natural(p.name)))


def _natural(name: str):
    return (0, int(name), "") if name.isdigit() else (1, 0, name)


def _get(d, *keys, default=None):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def read_job(path: Path, base: Path | None = None) -> dict:
    """Everything the report shows about one job folder."""
    metrics = None
    if (path / "metrics.json").is_file():
        try:
            metrics = json.loads((path / "metrics.json").read_text())
        except (OSError, ValueError):
            metrics = None
    overrides = _load_yaml(path / ".hydra" / "overrides.yaml") or []
    config = _load_yaml(path / ".hydra" / "config.yaml") or {}
    choices = _get(_load_yaml(path / ".hydra" / "hydra.yaml") or {}, "hydra", "runtime", "choices", default={}) or {}
    suite = config.get("suite") or {}
    dataset = config.get("dataset") or {}
    entry = suite.get("entry") or choices.get("suite") or _override_value(overrides, "suite")
    preset = suite.get("preset") or choices.get("preset") or _override_value(overrides, "preset") or "none"
    family = (
        suite.get("family")
        or dataset.get("family")
        or (Path(str(dataset.get("path") or dataset.get("height") or "")).name or dataset.get("kind"))
        or "?"
    )
    overrides = [_unescape(str(o)) for o in overrides]
    settings = [o for o in overrides if not o.startswith(HIDDEN_OVERRIDE_PREFIXES)]
    try:
        name = str(path.relative_to(base)) if base is not None else path.name
    except ValueError:
        name = str(path)
    job = {
        "path": path,
        "name": name if name != "." else path.name,
        "overrides": [str(o) for o in overrides],
        "settings": " ".join(str(s) for s in settings),
        "entry": entry or "-",
        "family": str(family),
        "variant": suite.get("variant") or "",
        "preset": str(preset),
        "note": suite.get("note") or "",
        "metrics": metrics,
        "status": "ok",
        "failure": None,
        "skip": None,
    }
    requires = _resolve_paths(config, suite.get("requires") or [])
    missing = [p for p in requires if not Path(p).exists()]
    if metrics is None:
        job["status"] = "no metrics"
        job["log_tail"] = _log_tail(path)
        if missing:
            job["status"], job["skip"] = "skipped", {"note": job["note"], "missing": missing}
    elif metrics.get("skipped"):
        # (a pipeline that checks suite.requires itself writes "skipped": {"reason", "missing"})
        skipped = metrics["skipped"] if isinstance(metrics["skipped"], dict) else {"reason": str(metrics["skipped"])}
        job["status"] = "skipped"
        job["skip"] = {"note": skipped.get("reason") or job["note"], "missing": skipped.get("missing") or missing}
    elif metrics.get("failure"):
        failure = metrics["failure"]
        # Absent data of a suite entry (real captures): a skip with the entry's note, not a failure.
        message = str(failure.get("message", ""))
        # (the paths are resolved here and now; the job may have run elsewhere or with another
        # $BTFTORCH_DATA, so a dataset stage that says its folder does not exist counts too)
        absent = missing or (requires if "not exist" in message else [])
        if absent and failure.get("stage") == "dataset":
            job["status"], job["skip"] = "skipped", {"note": job["note"], "missing": absent, "message": message}
        else:
            job["status"], job["failure"] = "failed", failure
    job["figures"] = figures_of(metrics or {})
    return job


def _unescape(override: str) -> str:
    """An override as typed: Hydra saves configs=ubo81:729 as configs=ubo81\\:729."""
    return re.sub(r"\\([:=,()\[\]{} \\'\"])", r"\1", override)


def _override_value(overrides: list, key: str) -> str | None:
    for o in overrides:
        if str(o).startswith(key + "="):
            return str(o).split("=", 1)[1]
    return None


def _log_tail(path: Path, lines: int = 4) -> str:
    logs = sorted(path.glob("*.log"))
    if not logs:
        return ""
    try:
        return "\n".join(logs[0].read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def figures_of(metrics: dict) -> dict:
    """The figures the tables, charts and CSV use, from one metrics.json (absent ones missing)."""
    stages = metrics.get("stages") or {}
    f: dict = {}
    if "time_total_s" in metrics:
        f["time_total_s"] = metrics["time_total_s"]
    if isinstance(metrics.get("peak_rss_mib"), (int, float)):
        f["peak_rss_mib"] = metrics["peak_rss_mib"]
    for stage, figures in stages.items():
        if isinstance(figures, dict) and isinstance(figures.get("time_s"), (int, float)):
            f[f"time_{stage}_s"] = figures["time_s"]
    hfs = stages.get("hfs") or {}
    for key in ("normal_mean_deg", "normal_median_deg", "height_rmse", "relight_psnr_db"):
        if key in (hfs.get("accuracy") or {}):
            f[key] = hfs["accuracy"][key]
    btf = stages.get("btfsynth") or {}
    for key, name in (
        ("psnr_db", "btf_psnr_db"),
        ("ssim", "btf_ssim"),
        ("psnr_shadow_db", "btf_psnr_shadow_db"),
        ("ssim_shadow", "btf_ssim_shadow"),
        ("shadow_share", "btf_shadow_share"),
        ("heldout_captures", "btf_heldout_captures"),
    ):
        if key in (btf.get("accuracy") or {}):
            f[name] = btf["accuracy"][key]
    if "method" in btf:
        f["btf_method"] = f"{btf['method']}/{btf.get('shading', '')}".rstrip("/")
    scores = btf.get("auto_scores_db") or {}
    if scores:
        f["auto_best_db"] = max(scores.values())
    if "time_per_image_s" in btf:
        f["btf_time_per_image_s"] = btf["time_per_image_s"]
    stats = (stages.get("heightsynth") or {}).get("statistics") or {}
    for key in ("hist_w1", "spectrum_dist", "autocorr_dist", "coherence", "completeness", "largest_copy"):
        if key in stats:
            f[f"synth_{key}"] = stats[key]
    if (stages.get("heightsynth") or {}).get("warning"):
        f["synth_warning"] = stages["heightsynth"]["warning"]
    shapes = (stages.get("scene") or {}).get("shapes") or {}
    values = [s["psnr_db"] for s in shapes.values() if isinstance(s, dict) and "psnr_db" in s]
    if values:
        f["scene_psnr_db"] = sum(values) / len(values)
        f["scene_configs"] = stages["scene"].get("configs_union")
    return f


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points (time, psnr) no other point beats in both (less time, more PSNR).

    >>> pareto_front([(1, 10), (2, 12), (3, 11), (4, 15), (2, 9)])
    [0, 1, 3]
    """
    order = sorted(range(len(points)), key=lambda i: (points[i][0], -points[i][1]))
    front, best = [], -math.inf
    for i in order:
        if points[i][1] > best:
            front.append(i)
            best = points[i][1]
    return sorted(front)


def _median(values: list[float]) -> float:
    """
    >>> _median([3.0, 1.0, 2.0]), _median([4.0, 1.0, 2.0, 3.0])
    (2.0, 2.5)
    """
    v = sorted(values)
    mid = len(v) // 2
    return v[mid] if len(v) % 2 else 0.5 * (v[mid - 1] + v[mid])


def preset_jobs(jobs: list[dict]) -> tuple[list[str], dict]:
    """The presets present, and {entry: {preset: job}} for the entries scored at all of them
    (jobs with no setting beyond suite and preset)."""
    scored = [
        j
        for j in jobs
        if j["status"] == "ok"
        and not j["settings"]
        and j["preset"] in PRESET_ORDER
        and "btf_psnr_db" in j["figures"]
        and "time_total_s" in j["figures"]
    ]
    presets = [p for p in PRESET_ORDER if any(j["preset"] == p for j in scored)]
    by_entry: dict = {}
    for j in scored:
        by_entry.setdefault(j["entry"], {})[j["preset"]] = j
    return presets, {e: got for e, got in by_entry.items() if all(p in got for p in presets)}


def preset_summary(jobs: list[dict]) -> list[dict]:
    """Per preset, over the entries that every preset present has scored (so the rows compare
    the same suite): medians and means of time and accuracy, the PSNR gain and time ratio
    against the same entry at the reference preset (balanced when present), and how often it
    is the most accurate and the fastest."""
    presets, by_entry = preset_jobs(jobs)
    entries = sorted(by_entry)
    reference = "balanced" if "balanced" in presets else (presets[0] if presets else None)
    rows = []
    for p in presets:
        members = [by_entry[e][p]["figures"] for e in entries]
        if not members:
            continue
        row = {"preset": p, "entries": len(members)}
        for key in ("time_total_s", "btf_psnr_db", "btf_psnr_shadow_db", "btf_ssim", "normal_mean_deg"):
            values = [f[key] for f in members if isinstance(f.get(key), (int, float)) and math.isfinite(f[key])]
            if values:
                row[f"median_{key}"] = _median(values)
                row[f"mean_{key}"] = sum(values) / len(values)
        # Entries differ by many dB among themselves: the steps between presets are read per entry.
        gains = [
            by_entry[e][p]["figures"]["btf_psnr_db"] - by_entry[e][reference]["figures"]["btf_psnr_db"] for e in entries
        ]
        ratios = [
            by_entry[e][p]["figures"]["time_total_s"] / by_entry[e][reference]["figures"]["time_total_s"]
            for e in entries
        ]
        row.update(
            reference=reference,
            median_gain_db=_median(gains),
            mean_gain_db=sum(gains) / len(gains),
            min_gain_db=min(gains),
            max_gain_db=max(gains),
            median_time_ratio=_median(ratios),
        )
        row["most_accurate"] = sum(
            max(presets, key=lambda q: by_entry[e][q]["figures"]["btf_psnr_db"]) == p for e in entries
        )
        row["fastest"] = sum(
            min(presets, key=lambda q: by_entry[e][q]["figures"]["time_total_s"]) == p for e in entries
        )
        rows.append(row)
    return rows


def _swept(job: dict) -> tuple[str, float] | None:
    """(key, value) when the job's only setting beyond suite and preset is a stability factor."""
    settings = job["settings"].split()
    if len(settings) != 1 or "=" not in settings[0]:
        return None
    key, value = settings[0].split("=", 1)
    try:
        return (key, float(value)) if key in STABILITY_KEYS else None
    except ValueError:
        return None


def stability_rows(jobs: list[dict]) -> list[dict]:
    """One row per stability-sweep job: factor, value, entry, preset and the charted figures."""
    rows = []
    for j in jobs:
        swept = _swept(j)
        if swept is None or j["status"] != "ok":
            continue
        rows.append(
            {
                "factor": swept[0],
                "value": swept[1],
                "entry": j["entry"],
                "preset": j["preset"],
                "job": j["name"],
                **{k: j["figures"].get(k) for k, _ in STABILITY_FIGURES},
                "time_total_s": j["figures"].get("time_total_s"),
                "btf_method": j["figures"].get("btf_method"),
            }
        )
    return sorted(rows, key=lambda r: (r["factor"], r["entry"], r["preset"], r["value"]))


def find_stability(folders: list[Path], given: list[str] | None, skip: Path | None = None) -> list[Path]:
    """Stability CSVs: those given ('none': no search), else any in the folders (not in `skip`,
    the report's own folder), else the first of the usual places that exists."""
    if given:
        if any(g.lower() == "none" for g in given):
            return []
        return [Path(g) for g in given if Path(g).is_file()]
    found: list[Path] = []
    for top in folders:
        found += sorted(
            p for p in top.rglob("*stability*.csv") if skip is None or skip.resolve() not in p.resolve().parents
        )
    if not found:
        for place in STABILITY_PLACES:
            for base in (Path.cwd(), ROOT):
                if (base / place).is_file():
                    found.append(base / place)
                    break
            if found:
                break
    out, seen = [], set()
    for p in found:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            out.append(p)
    return out


FAMILY_COLUMNS = (
    [
        ("normal mean (deg)", "normal_mean_deg"),
        ("normal median (deg)", "normal_median_deg"),
        ("height RMSE", "height_rmse"),
        ("relight PSNR (dB)", "relight_psnr_db"),
        ("BTF PSNR (dB)", "btf_psnr_db"),
        ("BTF SSIM", "btf_ssim"),
        ("shadow PSNR (dB)", "btf_psnr_shadow_db"),
        ("shadow SSIM", "btf_ssim_shadow"),
        ("shadow share", "btf_shadow_share"),
        ("held-out captures", "btf_heldout_captures"),
        ("btfsynth method", "btf_method"),
        ("auto best held-out (dB)", "auto_best_db"),
        ("synth hist W1", "synth_hist_w1"),
        ("synth spectrum", "synth_spectrum_dist"),
        ("synth coherence", "synth_coherence"),
        ("synth completeness", "synth_completeness"),
        ("synth largest copy", "synth_largest_copy"),
        ("scene PSNR (dB)", "scene_psnr_db"),
        ("total (s)", "time_total_s"),
        ("peak RSS (MiB)", "peak_rss_mib"),
    ]
    + [(f"{s} (s)", f"time_{s}_s") for s in STAGE_ORDER]
    + [("s / BTF image", "btf_time_per_image_s")]
)

CSV_FIELDS = (
    [
        "job",
        "entry",
        "family",
        "variant",
        "preset",
        "settings",
        "status",
        "failure_stage",
        "failure_type",
        "failure_message",
        "skip_note",
        "pareto",
    ]
    + [k for _, k in FAMILY_COLUMNS]
    + ["scene_configs", "synth_warning", "folder"]
)

PRESET_FIELDS = (
    ["preset", "entries"]
    + [
        f"{stat}_{key}"
        for key in ("time_total_s", "btf_psnr_db", "btf_psnr_shadow_db", "btf_ssim", "normal_mean_deg")
        for stat in ("median", "mean")
    ]
    + [
        "reference",
        "median_gain_db",
        "mean_gain_db",
        "min_gain_db",
        "max_gain_db",
        "median_time_ratio",
        "most_accurate",
        "fastest",
    ]
)


def collect_jobs(folders: list[Path], skip: Path) -> list[dict]:
    """Every job below the folders (not in ``skip``, the report's own folder), read, each marked
    ``pareto`` when on its entry's Pareto front: PSNR compares jobs on the same data only. A job
    is named relative to the one folder given, else to its parent."""
    base = folders[0] if len(folders) == 1 else None
    jobs = [read_job(p, base if base is not None else p.parent) for p in find_jobs(folders, skip=skip)]
    scored = [j for j in jobs if "btf_psnr_db" in j["figures"] and "time_total_s" in j["figures"]]
    on_front = set()
    for entry in {j["entry"] for j in scored}:
        mine = [j for j in scored if j["entry"] == entry]
        on_front |= {
            id(mine[i])
            for i in pareto_front([(j["figures"]["time_total_s"], j["figures"]["btf_psnr_db"]) for j in mine])
        }
    for j in jobs:
        j["pareto"] = id(j) in on_front
    return jobs


def machine_text(jobs: list[dict]) -> str:
    """The machines the jobs ran on, as one line."""
    machines = sorted(
        {
            (
                _get(j["metrics"], "machine", "cpu", default="?"),
                _get(j["metrics"], "machine", "cpu_count"),
                _get(j["metrics"], "machine", "torch_threads"),
                _get(j["metrics"], "machine", "torch"),
            )
            for j in jobs
            if j["metrics"]
        },
        key=str,
    )
    return "; ".join(f"{c}, {n} cores, {t} torch threads, torch {v}" for c, n, t, v in machines) or "unknown"


def job_rows(jobs: list[dict]) -> list[dict]:
    """The rows of jobs.csv (:data:`CSV_FIELDS`)."""
    return [
        {
            "job": j["name"],
            "entry": j["entry"],
            "family": j["family"],
            "variant": j["variant"],
            "preset": j["preset"],
            "settings": j["settings"],
            "status": j["status"],
            "failure_stage": _get(j["failure"], "stage", default=""),
            "failure_type": _get(j["failure"], "type", default=""),
            "failure_message": _get(j["failure"], "message", default=""),
            "skip_note": _get(j["skip"], "note", default=""),
            "pareto": j["pareto"],
            "folder": str(j["path"]),
            **j["figures"],
        }
        for j in jobs
    ]
