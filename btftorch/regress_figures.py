"""The figures of a regression run against the reference: their rules, the comparison, the verdicts.

What ``btftorch-regress`` (:mod:`btftorch.regress`) compares, apart from how it runs the jobs:
each figure's direction and tolerance (RULES), the per-figure verdicts, the machine-load
scaling of times, and the reference file's making (see :mod:`btftorch.regress` for the rules in
words).
"""

from __future__ import annotations

import datetime as _dt
import fnmatch
import math
import subprocess
from pathlib import Path

#: The folder above the package: the checkout in a development install (git names its commit).
ROOT = Path(__file__).resolve().parents[1]
#: How long git may take to name the commit before the run goes on without it (seconds).
_GIT_TIMEOUT_S = 10

#: (pattern on the dotted figure name, rule); the first match wins. Numbers only: strings,
#: booleans and lists are 'same' unless a rule says otherwise.
RULES: list[tuple[str, dict]] = [
    ("*.warnings", {"direction": "ignore"}),
    ("*.exemplar", {"direction": "ignore"}),
    # what btfsynth.method=auto chose (the scene stage takes the same): a change shows in the PSNR
    ("btfsynth.method", {"direction": "info"}),
    ("btfsynth.shading", {"direction": "info"}),
    ("scene.method", {"direction": "info"}),
    ("scene.shading", {"direction": "info"}),
    ("*warning_count", {"direction": "info"}),
    ("*time_per_image_s", {"direction": "time", "rel": 0.5, "abs": 0.05, "unit": "s"}),
    ("*auto_scores_db.*", {"direction": "info", "abs": 0.5, "unit": "dB"}),
    ("*time*", {"direction": "time", "rel": 0.5, "abs": 2.0, "unit": "s"}),
    ("*psnr_db", {"direction": "higher", "abs": 0.5, "unit": "dB"}),
    ("*ssim", {"direction": "higher", "abs": 0.02}),
    # fewer pixels than the whole image: looser
    ("*psnr_shadow_db", {"direction": "higher", "abs": 1.0, "unit": "dB"}),
    ("*ssim_shadow", {"direction": "higher", "abs": 0.03}),
    # the sampler's self-check; its words carry figures compared on their own below
    ("heightsynth.warning", {"direction": "info"}),
    ("*normal_*_deg", {"direction": "lower", "abs": 0.25, "rel": 0.1, "unit": "deg"}),
    ("*height_rmse", {"direction": "lower", "abs": 0.02, "rel": 0.1, "unit": "texels"}),
    ("heightsynth.statistics.*", {"direction": "lower", "abs": 0.02, "rel": 0.25}),
    ("*.brdf.*", {"direction": "info", "abs": 0.02, "rel": 0.1}),
    ("*outlier_share", {"direction": "info", "abs": 0.02}),
    ("*nearest_distance_max", {"direction": "info", "abs": 1e-6, "rel": 0.01}),
    ("*mean_removed", {"direction": "info", "abs": 1e-3}),
]
DEFAULT_NUMBER = {"direction": "info", "abs": 1e-6, "rel": 0.05}
DEFAULT_OTHER = {"direction": "same"}
#: Verdicts that make the run fail ("slower" joins them with --fail-on-times).
FAILING = ("regressed", "missing", "setting", "failed", "no job")
#: A time past its tolerance: printed, a failure only with --fail-on-times.
SLOWER = "slower"
MACHINE_KEYS = ("cpu", "cpu_count", "torch_threads")


# --------------------------------------------------------------------------- figures


def flatten(tree, prefix: str = "") -> dict:
    """Nested dicts as {dotted.key: leaf}; lists stay leaves.

    >>> flatten({"a": {"b": 1, "c": [2, 3]}, "d": "x"})
    {'a.b': 1, 'a.c': [2, 3], 'd': 'x'}
    """
    out = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict) and v:
                out.update(flatten(v, key))
            else:
                out[key] = v
    else:
        out[prefix] = tree
    return out


def rule_for(name: str, value) -> dict:
    """The comparison rule of a figure (a copy), from RULES."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    for pattern, rule in RULES:
        if fnmatch.fnmatchcase(name, pattern):
            if not number and rule["direction"] not in ("info", "ignore", "same"):
                return dict(DEFAULT_OTHER)  # a string where a number was expected: must match
            return dict(rule)
    return dict(DEFAULT_NUMBER if number and not isinstance(value, int) else DEFAULT_OTHER)


def describe(rule: dict) -> str:
    """The rule in words, stored beside the figure."""
    d, unit = rule["direction"], (" " + rule["unit"]) if rule.get("unit") else ""
    tol = []
    if rule.get("abs"):
        tol.append(f"{rule['abs']:g}{unit}")
    if rule.get("rel"):
        tol.append(f"{100 * rule['rel']:g}% of the reference")
    tol_text = " + ".join(tol) or "0"
    if d == "info" and not tol:
        return "information: listed when it changes, never a failure"
    return {
        "higher": f"higher is better: may not drop by more than {tol_text}",
        "lower": f"lower is better: may not grow by more than {tol_text}",
        "time": f"time: may not grow by more than {tol_text}",
        "same": "must be equal",
        "info": f"information: listed when it moves by more than {tol_text}, never a failure",
        "ignore": "not compared",
    }[d]


def job_figures(metrics: dict) -> dict:
    """The comparable figures of one job: status, total time and every stage figure, flattened."""
    figures: dict = {"status": "failed" if metrics.get("failure") else ("skipped" if metrics.get("skipped") else "ok")}
    if "time_total_s" in metrics:
        figures["time_total_s"] = metrics["time_total_s"]
    for key, value in flatten(metrics.get("stages") or {}).items():
        if key.endswith(".warnings") and isinstance(value, list):
            figures[key[: -len("warnings")] + "warning_count"] = len(value)
            continue
        figures[key] = value
    if metrics.get("failure"):
        figures["failure.stage"] = metrics["failure"].get("stage")
    return figures


def reference_entry(name: str, value, keep: dict | None = None) -> dict | None:
    """A figure as stored: its value, direction, tolerance and the rule in words (None: ignored)."""
    rule = rule_for(name, value)
    if keep and keep.get("direction") not in (None, "ignore"):
        rule = {k: keep[k] for k in ("direction", "abs", "rel", "unit") if k in keep}
    if rule["direction"] == "ignore":
        return None
    entry = {"value": value, **rule}
    entry["rule"] = describe(rule)
    return entry


def allowed(ref: dict) -> float:
    """The tolerance of a stored figure: abs + rel x |reference value|."""
    return float(ref.get("abs", 0.0)) + float(ref.get("rel", 0.0)) * abs(float(ref["value"]))


def compare_figure(name: str, ref: dict, current, *, times: bool = True, load: float = 1.0) -> tuple[str, str]:
    """(verdict, delta text) of one figure against its stored entry.

    verdicts: same, improved, regressed, moved (info), missing (not reported any more), slower
    (a time past its tolerance) and 'not compared' (times on another machine). `load`: a
    time's reference is scaled by it (how much slower the machine runs the calibration now
    than when the reference was made).
    """
    if current is _ABSENT:
        return "missing", "not reported"
    direction = ref.get("direction", "same")
    value = ref.get("value")
    numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (value, current))
    if direction == "ignore":
        return "same", ""
    if not numbers:
        if current == value:
            return "same", ""
        return ("moved" if direction == "info" else "regressed"), f"{value!r} -> {current!r}"
    if any(isinstance(v, float) and math.isnan(v) for v in (value, current)):
        same = all(isinstance(v, float) and math.isnan(v) for v in (value, current))
        return ("same", "") if same else ("regressed" if direction != "info" else "moved", f"{value} -> {current}")
    scaled = direction == "time" and load != 1.0
    if scaled:
        value = float(value) * load
        ref = {**ref, "value": value}
    delta = float(current) - float(value)
    tol = allowed(ref)
    text = f"{delta:+.4g}" + (f" ({100 * delta / abs(value):+.1f}%)" if value else "") + f", allowed {tol:.3g}"
    if scaled:
        text += f", reference x {load:.2f} (machine load)"
    if direction == "same":
        return ("same", "") if abs(delta) <= max(tol, 1e-12) else ("regressed", text)
    if direction == "info":
        return ("same", text) if abs(delta) <= tol else ("moved", text)
    if direction == "time" and not times:
        return "not compared", text
    worse = -delta if direction == "higher" else delta  # lower and time: growth is worse
    if worse > tol:
        return (SLOWER if direction == "time" else "regressed"), text
    if -worse > tol:
        return "improved", text
    return "same", text


class _Absent:
    def __repr__(self) -> str:
        return "(absent)"


_ABSENT = _Absent()


def compare(reference: dict, current: dict, *, strict_times: bool = False, jobs: list[str] | None = None) -> list[dict]:
    """Rows (job, figure, reference, current, verdict, delta, rule) of a run against the reference.

    `current`: {"machine": {...}, "jobs": {name: {"settings": {...}, "figures": {...}}}}, the
    shape of the reference's jobs with plain values. Settings that differ, jobs the reference
    has but the run lacks (or the reverse) and figures that disappeared are rows too.
    """
    rows: list[dict] = []
    times = strict_times or machine_matches(reference.get("machine") or {}, current.get("machine") or {})
    ref_jobs = reference.get("jobs") or {}
    names = jobs if jobs is not None else sorted(set(ref_jobs) | set(current.get("jobs") or {}))
    for job in names:
        ref = ref_jobs.get(job)
        cur = (current.get("jobs") or {}).get(job)
        if ref is None and cur is not None:
            rows.append(_row(job, "(job)", None, "in this run", "new", "not in the reference", ""))
            continue
        if ref is None or cur is None:
            rows.append(_row(job, "(job)", "in the reference" if ref else None, None, "no job", "not run", ""))
            continue
        ref_settings, cur_settings = ref.get("settings") or {}, cur.get("settings") or {}
        for key in sorted(set(ref_settings) | set(cur_settings)):
            a, b = ref_settings.get(key, _ABSENT), cur_settings.get(key, _ABSENT)
            if a != b:
                rows.append(
                    _row(
                        job,
                        f"setting {key}",
                        a,
                        b,
                        "setting",
                        "the job is no longer the same: --update with a reason if intended",
                        "must be equal",
                    )
                )
        figures = cur.get("figures") or {}
        load = load_factor(ref.get("calibration_s"), cur.get("calibration_s")) if times else 1.0
        for name, stored in sorted((ref.get("figures") or {}).items()):
            value = figures.get(name, _ABSENT)
            verdict, delta = compare_figure(name, stored, value, times=times, load=load)
            if name == "status" and verdict == "regressed" and value == "failed":
                verdict = "failed"
                delta = (
                    f"{stored.get('value')!r} -> 'failed' at {figures.get('failure.stage')}: "
                    f"{cur.get('failure_message', '')}"
                )
            rows.append(_row(job, name, stored.get("value"), value, verdict, delta, stored.get("rule", "")))
        for name in sorted(set(figures) - set(ref.get("figures") or {})):
            if rule_for(name, figures[name])["direction"] != "ignore":
                rows.append(_row(job, name, None, figures[name], "new", "not in the reference", ""))
    return rows


def _row(job, figure, ref, cur, verdict, delta, rule) -> dict:
    return {
        "job": job,
        "figure": figure,
        "reference": ref,
        "current": cur,
        "verdict": verdict,
        "delta": delta,
        "rule": rule,
    }


def load_factor(then: float | None, now: float | None, *, lo: float = 1.0, hi: float = 4.0) -> float:
    """now / then of the calibration times (1 when either is unknown), kept within [lo, hi].

    Only ever loosens (lo = 1): the calibration is noisier than a job, and a job on a quieter
    machine than the reference's is not held to a tighter time.

    >>> load_factor(0.2, 0.5), load_factor(None, 0.5), load_factor(0.2, 10.0), load_factor(0.4, 0.2)
    (2.5, 1.0, 4.0, 1.0)
    """
    if not then or not now or then <= 0 or now <= 0:
        return 1.0
    return min(hi, max(lo, now / then))


def machine_matches(a: dict, b: dict) -> bool:
    """Whether two runs' machines are the same for timing (processor, cores, torch threads)."""
    return all(a.get(k) == b.get(k) for k in MACHINE_KEYS)


def failed(rows: list[dict], *, times_fail: bool = False) -> list[dict]:
    """The rows that fail the run; times past their tolerance only when `times_fail`."""
    failing = FAILING + ((SLOWER,) if times_fail else ())
    return [r for r in rows if r["verdict"] in failing]


def make_reference(current: dict, old: dict | None, *, reason: str, jobs: list[str] | None = None) -> dict:
    """The new reference: this run's figures with their rules (tolerances kept from `old` where
    a figure was already there), jobs not in `jobs` kept from `old`, the reason appended."""
    old = old or {}
    now = _dt.datetime.now().astimezone().isoformat(timespec="seconds")
    out_jobs = dict(old.get("jobs") or {}) if jobs is not None else {}
    for name, job in (current.get("jobs") or {}).items():
        if jobs is not None and name not in jobs:
            continue
        kept = ((old.get("jobs") or {}).get(name) or {}).get("figures") or {}
        figures = {}
        for key, value in sorted((job.get("figures") or {}).items()):
            entry = reference_entry(key, value, kept.get(key))
            if entry is not None:
                figures[key] = entry
        out_jobs[name] = {
            "overrides": job.get("overrides", []),
            "calibration_s": job.get("calibration_s"),
            "settings": job.get("settings", {}),
            "figures": figures,
        }
    history = list(old.get("history") or []) + [
        {"date": now, "reason": reason, "git": git_describe(), "jobs": sorted(jobs) if jobs is not None else "all"}
    ]
    return {
        "about": "Reference figures of btftorch-regress (a small subset of the suite at tiny sizes). Each "
        "figure: value, direction (higher | lower | time | same | info), tolerance abs + rel x "
        "|value|, and the rule in words. Rewrite with btftorch-regress --update --reason '...'; "
        "edit a tolerance here by hand and --update keeps it.",
        "updated": now,
        "reason": reason,
        "history": history,
        "machine": current.get("machine", {}),
        "total_time_s": current.get("total_time_s"),
        "jobs": dict(sorted(out_jobs.items())),
    }


def _git(*args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=_GIT_TIMEOUT_S
    ).stdout.strip()


def git_describe() -> str:
    try:
        head = _git("rev-parse", "--short", "HEAD")
        return head + ("+dirty" if _git("status", "--porcelain", "--untracked-files=no") else "")
    except (OSError, subprocess.SubprocessError):
        return ""
