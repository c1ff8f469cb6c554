#!/usr/bin/env python
"""Benchmark of height-map synthesis (btftorch/heightsynth_sampler.py): speed, memory and quality.

The issue's figures, from 128 x 128 procedural exemplars (default amplitude, seed 0):

* quality table: 256 x 256 outputs of the fast sampler and of the exhaustive reference per
  family: time (median of --repeats runs with seeds 0, 1, ...; the reference --ref-repeats),
  peak memory, and the texture figures of btftorch.metrics (mean over the runs): histogram
  W1 (texels), radial log-spectrum distance (decades), autocorrelation distance, patch
  coherence and completeness (7 x 7 patches, exemplar std units), and the largest verbatim
  copy as a fraction of the exemplar's area, from the nearest-patch offsets ("nn") and from
  the synthesis' own source map ("src", offsets modulo the exemplar). Control rows, not
  timed: another procedural sample of the family (seed 1: what a perfect synthesis would
  score), the exemplar tiled 2 x 2 (a verbatim copy) and its texels shuffled and tiled (no
  structure). check_synthesis' verdict is in the "warning" column.
* large: 1024 x 1024 outputs of the fast sampler: time, peak memory, the cheap figures and
  the source-map copy figures (the patch figures would take minutes: not computed).
* sweep: speed against quality over patch size, levels and candidate-set size, one at a
  time around the defaults, on --sweep-families (in this process: no memory figures).

Targets: fast under 2 s for 256 x 256 on the 2-core machine, within 10% of the reference's
coherence and completeness, largest copy under 10% of the exemplar; 1024 x 1024 under 4 GB.

Memory: each timed configuration runs in a fresh worker process (this script with a hidden
flag). Its peak resident set during the timed runs is VmHWM of /proc/self/status after a
reset through /proc/self/clear_refs (Linux; where that is not possible, the worker's whole
peak); "ws" is that peak minus the resident set just before the runs: the synthesis' own
working set as the OS sees it (tracemalloc does not see torch's allocations).

Outputs in --out (atomically written): heightsynth_quality.csv/.png,
heightsynth_large.csv, heightsynth_sweep.csv/.png.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_heightsynth.py
Smoke test:  ... scripts/bench_heightsynth.py --quick --out /tmp/hs_quick
"""

from __future__ import annotations

import os

# torch's OpenMP threads spin while idle unless told otherwise, which on a 2-core machine
# slows everything down many times over (set before torch is imported; children inherit it).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import inspect
import json
import logging
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from _bench import ints, names, reset_peak_rss, save_png, status_kib, write_csv  # noqa: E402

from btftorch.heightsynth import check_synthesis  # noqa: E402
from btftorch.heightsynth_sampler import default_levels, synthesize_height  # noqa: E402
from btftorch.metrics import (  # noqa: E402
    autocorrelation_distance,
    copy_offsets,
    copy_regions,
    histogram_wasserstein,
    spectrum_distance,
    texture_metrics,
)
from btftorch.procedural import make_height  # noqa: E402

FIGURES = ["hist_w1", "spectrum_dist", "autocorr_dist", "coherence", "completeness", "largest_copy", "large_copy_share"]
QUALITY_FIELDS = (
    ["family", "method", "exemplar", "size", "runs", "time_median_s", "time_all_s", "peak_rss_mib", "ws_mib"]
    + FIGURES
    + ["src_largest_copy", "src_large_copy_share", "warning", "load_avg"]
)
LARGE_FIELDS = [
    "family",
    "size",
    "runs",
    "time_median_s",
    "time_all_s",
    "peak_rss_mib",
    "ws_mib",
    "hist_w1",
    "spectrum_dist",
    "autocorr_dist",
    "src_largest_copy",
    "src_large_copy_share",
    "load_avg",
]
SWEEP_FIELDS = (
    ["family", "swept", "patch", "levels", "candidates", "runs", "time_median_s"]
    + FIGURES
    + ["src_largest_copy", "load_avg"]
)


# ----------------------------------------------------------------------------- helpers


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads, "
        f"torch {torch.__version__}, Python {platform.python_version()}"
    )


def load() -> str:
    """The 1-minute load average: the machine is shared, and other jobs slow the timings."""
    try:
        return f"{os.getloadavg()[0]:.2f}"
    except OSError:
        return "n/a"


def defaults() -> dict:
    """synthesize_height's defaults of the swept parameters."""
    params = inspect.signature(synthesize_height).parameters
    return {k: params[k].default for k in ("patch", "levels", "candidates")}


def exemplar_of(family: str, size: int) -> torch.Tensor:
    return make_height(family, (size, size), seed=0)


def source_copy(result_source: torch.Tensor, ex: torch.Tensor, large: float) -> dict:
    fig = copy_regions(copy_offsets(result_source, period=tuple(ex.shape)), exemplar_area=ex.numel(), large=large)
    return {"src_largest_copy": fig["largest_copy"], "src_large_copy_share": fig["large_copy_share"]}


# ----------------------------------------------------------------------------- worker


def worker(spec: dict) -> None:
    """One configuration in a fresh process: warm-up, timed runs, results to spec['out']."""
    ex = exemplar_of(spec["family"], spec["exemplar"])
    kwargs = spec["kwargs"]
    synthesize_height(ex, 32, **kwargs)  # warm-up: first-call costs (allocator, thread pool)
    ru_warm = _max_rss_kib()
    reset = reset_peak_rss()
    before = status_kib("VmRSS")
    times, results = [], []
    for run in range(spec["runs"]):
        t0 = time.perf_counter()
        res = synthesize_height(ex, spec["size"], seed=run, **kwargs)
        times.append(time.perf_counter() - t0)
        results.append((res.height.clone(), res.source.clone()))
        del res
    peak = status_kib("VmHWM")
    torch.save(
        {
            "times": times,
            "results": results,
            "peak_kib": peak if (reset and peak is not None) else max(ru_warm, _max_rss_kib()),
            "before_kib": before if reset else None,
        },
        spec["out"],
    )


def _max_rss_kib() -> int:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def run_worker(spec: dict) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", json.dumps(spec)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-8000:])
        raise SystemExit(f"worker failed: {spec['family']} {spec['kwargs']} size {spec['size']}")
    out = torch.load(spec["out"])
    os.unlink(spec["out"])
    out["peak_mib"] = out["peak_kib"] / 1024
    out["ws_mib"] = "" if out["before_kib"] is None else (out["peak_kib"] - out["before_kib"]) / 1024
    return out


# ----------------------------------------------------------------------------- parts


def quality_rows(args, tmp: Path) -> list[dict]:
    rows = []
    for fam in args.families:
        ex = exemplar_of(fam, args.exemplar)
        for method, runs in (("fast", args.repeats), ("exhaustive", args.ref_repeats)):
            spec = dict(
                family=fam,
                exemplar=args.exemplar,
                size=args.size,
                runs=runs,
                kwargs={"method": method},
                out=str(tmp / f"{fam}_{method}.pt"),
            )
            res = run_worker(spec)
            figs = [texture_metrics(h, ex, large=args.large) for h, _ in res["results"]]
            srcs = [source_copy(s, ex, args.large) for _, s in res["results"]]
            row = dict(
                family=fam,
                method=method,
                exemplar=args.exemplar,
                size=args.size,
                runs=runs,
                time_median_s=statistics.median(res["times"]),
                time_all_s=" ".join(f"{t:.3f}" for t in res["times"]),
                peak_rss_mib=res["peak_mib"],
                ws_mib=res["ws_mib"],
                load_avg=load(),
                warning="yes" if check_synthesis(res["results"][-1][0], ex) else "no",
            )
            for key in FIGURES:
                row[key] = statistics.fmean(f[key] for f in figs)
            for key in ("src_largest_copy", "src_large_copy_share"):
                row[key] = max(s[key] for s in srcs)
            rows.append(row)
            print(
                f"[{fam}] {method:<10} {row['time_median_s']:7.2f} s  coherence "
                f"{row['coherence']:.3f}  completeness {row['completeness']:.3f}  copy nn "
                f"{row['largest_copy']:.3f} src {row['src_largest_copy']:.3f}  peak "
                f"{row['peak_rss_mib']:.0f} MiB",
                flush=True,
            )
        gen = torch.Generator().manual_seed(0)
        shuffled = ex.flatten()[torch.randperm(ex.numel(), generator=gen)].reshape(ex.shape)
        controls = {
            "control: new sample": make_height(fam, (args.size, args.size), seed=1),
            "control: tiled 2x2": ex.repeat(2, 2),
            "control: shuffled": shuffled.repeat(2, 2),
        }
        for name, tex in controls.items():
            row = dict(
                family=fam,
                method=name,
                exemplar=args.exemplar,
                size=tex.shape[0],
                runs=0,
                time_median_s="",
                time_all_s="",
                peak_rss_mib="",
                ws_mib="",
                src_largest_copy="",
                src_large_copy_share="",
                warning="yes" if check_synthesis(tex, ex) else "no",
            )
            row.update(texture_metrics(tex, ex, large=args.large))
            rows.append(row)
    return rows


def large_rows(args, tmp: Path) -> list[dict]:
    rows = []
    for fam in args.large_families:
        ex = exemplar_of(fam, args.exemplar)
        spec = dict(
            family=fam,
            exemplar=args.exemplar,
            size=args.large_size,
            runs=args.large_repeats,
            kwargs={"method": "fast"},
            out=str(tmp / f"{fam}_large.pt"),
        )
        res = run_worker(spec)
        h, s = res["results"][-1]
        row = dict(
            family=fam,
            size=args.large_size,
            runs=args.large_repeats,
            time_median_s=statistics.median(res["times"]),
            time_all_s=" ".join(f"{t:.3f}" for t in res["times"]),
            peak_rss_mib=res["peak_mib"],
            ws_mib=res["ws_mib"],
            load_avg=load(),
            hist_w1=histogram_wasserstein(h, ex),
            spectrum_dist=spectrum_distance(h, ex),
            autocorr_dist=autocorrelation_distance(h, ex),
            **source_copy(s, ex, args.large),
        )
        rows.append(row)
        print(
            f"[{fam}] fast {args.large_size}x{args.large_size} {row['time_median_s']:7.2f} s  peak "
            f"{row['peak_rss_mib']:.0f} MiB (ws {row['ws_mib']:.0f})  copy src "
            f"{row['src_largest_copy']:.3f}",
            flush=True,
        )
    return rows


def sweep_rows(args) -> list[dict]:
    rows = []
    base = defaults()
    grid = (
        [("default", {})]
        + [("patch", {"patch": p}) for p in args.sweep_patch]
        + [("levels", {"levels": lv}) for lv in args.sweep_levels]
        + [("candidates", {"candidates": k}) for k in args.sweep_candidates]
    )
    for fam in args.sweep_families:
        ex = exemplar_of(fam, args.exemplar)
        synthesize_height(ex, 32)  # warm-up
        for swept, change in grid:
            kw = dict(base, **change)
            times, figs = [], []
            for run in range(args.sweep_repeats):
                t0 = time.perf_counter()
                res = synthesize_height(ex, args.size, seed=run, **kw)
                times.append(time.perf_counter() - t0)
                f = texture_metrics(res.height, ex, large=args.large)
                f.update(source_copy(res.source, ex, args.large))
                figs.append(f)
            row = dict(
                family=fam,
                swept=swept,
                patch=kw["patch"],
                levels=kw["levels"] or default_levels(tuple(ex.shape), kw["patch"]),
                candidates=kw["candidates"],
                runs=args.sweep_repeats,
                time_median_s=statistics.median(times),
                load_avg=load(),
            )
            for key in FIGURES + ["src_largest_copy"]:
                row[key] = statistics.fmean(f[key] for f in figs)
            rows.append(row)
            print(
                f"[sweep {fam}] {swept:<10} patch {row['patch']} levels {row['levels']} k "
                f"{row['candidates']}: {row['time_median_s']:.2f} s  coherence {row['coherence']:.3f}"
                f"  completeness {row['completeness']:.3f}  copy {row['largest_copy']:.3f}",
                flush=True,
            )
    return rows


# ----------------------------------------------------------------------------- charts


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def quality_chart(path: Path, rows: list[dict], info: str) -> None:
    plt = _plt()
    fams = list(dict.fromkeys(r["family"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows if r["method"] != "control: shuffled"))
    panels = [
        ("coherence", "coherence (exemplar std)"),
        ("completeness", "completeness (exemplar std)"),
        ("largest_copy", "largest copy / exemplar area (nn)"),
        ("time_median_s", "time (s, log)"),
    ]
    fig, axs = plt.subplots(1, len(panels), figsize=(16, 4.6))
    width = 0.8 / len(methods)
    for ax, (key, label) in zip(axs, panels):
        for j, m in enumerate(methods):
            vals = []
            for fam in fams:
                r = next((r for r in rows if r["family"] == fam and r["method"] == m), None)
                vals.append(r[key] if r is not None and r[key] != "" else float("nan"))
            ax.bar([i + j * width for i in range(len(fams))], vals, width, label=m)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(fams))], fams)
        ax.set_title(label, fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
        if key == "largest_copy":
            ax.axhline(0.1, color="k", ls="--", lw=1, label="target 0.1")
            ax.set_yscale("log")
        if key == "time_median_s":
            ax.axhline(2.0, color="k", ls="--", lw=1, label="target 2 s")
            ax.set_yscale("log")
    axs[0].legend(fontsize=7)
    axs[-1].legend(fontsize=7)
    fig.suptitle(info, fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def sweep_chart(path: Path, rows: list[dict], info: str) -> None:
    plt = _plt()
    panels = (
        ("coherence", "coherence (exemplar std; lower is better)"),
        ("completeness", "completeness (exemplar std; lower is better)"),
        ("src_largest_copy", "largest copy / exemplar area (source map)"),
    )
    fig, axs = plt.subplots(1, len(panels), figsize=(18, 5.5))
    markers = {"patch": "o", "levels": "s", "candidates": "^"}
    for ax, (key, label) in zip(axs, panels):
        for fam in dict.fromkeys(r["family"] for r in rows):
            default = next(r for r in rows if r["family"] == fam and r["swept"] == "default")
            ax.plot(
                [default["time_median_s"]], [default[key]], "*", ms=14, markeredgecolor="k", label=f"{fam}: default"
            )
            for swept, mk in markers.items():
                # each series passes through the default, ordered by the swept value
                pts = [r for r in rows if r["family"] == fam and r["swept"] == swept] + [default]
                pts.sort(key=lambda r: r[swept])
                ax.plot(
                    [r["time_median_s"] for r in pts], [r[key] for r in pts], mk + "-", ms=6, label=f"{fam}: {swept}"
                )
                for r in pts:
                    if r is not default:
                        ax.annotate(
                            f"{swept[0]}={r[swept]}",
                            (r["time_median_s"], r[key]),
                            textcoords="offset points",
                            xytext=(4, 3),
                            fontsize=7,
                        )
        ax.set_xscale("log")
        ax.set_xlabel("time (s, median, log)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axs[2].axhline(0.1, color="k", ls="--", lw=1, label="target 0.1")
    axs[0].legend(fontsize=7)
    fig.suptitle(info, fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


# ----------------------------------------------------------------------------- main


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--families", default="stones,bumps,cracks,weave")
    p.add_argument("--exemplar", type=int, default=128, help="exemplar side (texels)")
    p.add_argument("--size", type=int, default=256, help="output side of the quality table and sweep")
    p.add_argument("--repeats", type=int, default=3, help="timed runs of the fast sampler")
    p.add_argument("--ref-repeats", type=int, default=1, help="timed runs of the exhaustive reference")
    p.add_argument("--large-size", type=int, default=1024)
    p.add_argument("--large-families", default="stones,bumps,cracks")
    p.add_argument("--large-repeats", type=int, default=3)
    p.add_argument("--sweep-families", default="stones,bumps")
    p.add_argument("--sweep-patch", default="3,7,9")
    p.add_argument("--sweep-levels", default="2,3,5")
    p.add_argument("--sweep-candidates", default="1,4,8")
    p.add_argument("--sweep-repeats", type=int, default=3)
    p.add_argument(
        "--large",
        type=float,
        default=0.05,
        help="copy regions of at least this fraction of the exemplar count as large",
    )
    p.add_argument("--out", default="docs/benchmarks", help="folder for the CSV and PNG files")
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: 64 exemplar, 128 output, 2 families, 1 run, 256 large, small sweep",
    )
    p.add_argument("--_worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.families, args.exemplar, args.size = "stones,bumps", 64, 128
        args.repeats = args.ref_repeats = args.large_repeats = args.sweep_repeats = 1
        args.large_size, args.large_families = 256, "stones"
        args.sweep_families, args.sweep_patch, args.sweep_levels, args.sweep_candidates = "stones", "3", "2", "4"
    for name in ("families", "large_families", "sweep_families"):
        setattr(args, name, names(getattr(args, name)))
    for name in ("sweep_patch", "sweep_levels", "sweep_candidates"):
        setattr(args, name, ints(getattr(args, name)))
    if min(args.repeats, args.ref_repeats, args.large_repeats, args.sweep_repeats) < 1:
        p.error("repeats must be positive")
    return args


def _cell(v, fmt: str) -> str:
    return "" if v == "" else format(v, fmt)


def main(argv=None) -> None:
    args = parse_args(argv)
    if args._worker:
        worker(json.loads(args._worker))
        return
    # check_synthesis logs its warnings; the tables carry them in their "warning" column
    logging.getLogger("btftorch.heightsynth").setLevel(logging.ERROR)
    out_dir = Path(args.out)
    if not out_dir.is_absolute():
        out_dir = Path.cwd() / out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    info = machine()
    print(
        f"btftorch height-synthesis benchmark: {args.exemplar}x{args.exemplar} exemplars -> "
        f"{args.size}x{args.size}; {info}; load average {load()}",
        flush=True,
    )
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=".bench_hs_", dir=out_dir) as tmp:
        quality = quality_rows(args, Path(tmp))
        large = large_rows(args, Path(tmp))
    sweep = sweep_rows(args)

    write_csv(out_dir / "heightsynth_quality.csv", QUALITY_FIELDS, quality)
    write_csv(out_dir / "heightsynth_large.csv", LARGE_FIELDS, large)
    write_csv(out_dir / "heightsynth_sweep.csv", SWEEP_FIELDS, sweep)
    title = f"height synthesis {args.exemplar}^2 -> {args.size}^2 (controls untimed)\n{info}"
    quality_chart(out_dir / "heightsynth_quality.png", quality, title)
    d = defaults()
    sweep_chart(
        out_dir / "heightsynth_sweep.png",
        sweep,
        f"speed vs quality, {args.exemplar}^2 -> {args.size}^2, one parameter at a time "
        f"around patch {d['patch']}, levels {d['levels'] or 'auto'}, k {d['candidates']}"
        f"\n{info}",
    )

    print(
        "\n| family | method | time s | peak MiB | ws MiB | hist W1 | spectrum | autocorr | "
        "coherence | completeness | copy nn | copy src | warning |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in quality:
        print(
            f"| {r['family']} | {r['method']} | {_cell(r['time_median_s'], '.2f')} | "
            f"{_cell(r['peak_rss_mib'], '.0f')} | {_cell(r['ws_mib'], '.0f')} | {r['hist_w1']:.3f} | "
            f"{r['spectrum_dist']:.3f} | {r['autocorr_dist']:.3f} | {r['coherence']:.3f} | "
            f"{r['completeness']:.3f} | {r['largest_copy']:.3f} | "
            f"{_cell(r['src_largest_copy'], '.3f')} | {r['warning']} |"
        )
    print("\n| family | size | time s | peak MiB | ws MiB | hist W1 | spectrum | autocorr | copy src |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in large:
        print(
            f"| {r['family']} | {r['size']} | {r['time_median_s']:.2f} | {r['peak_rss_mib']:.0f} | "
            f"{_cell(r['ws_mib'], '.0f')} | {r['hist_w1']:.3f} | {r['spectrum_dist']:.3f} | "
            f"{r['autocorr_dist']:.3f} | {r['src_largest_copy']:.3f} |"
        )
    print(
        "\n| family | swept | patch | levels | k | time s | coherence | completeness | copy nn | copy src | autocorr |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in sweep:
        print(
            f"| {r['family']} | {r['swept']} | {r['patch']} | {r['levels']} | {r['candidates']} | "
            f"{r['time_median_s']:.2f} | {r['coherence']:.3f} | {r['completeness']:.3f} | "
            f"{r['largest_copy']:.3f} | {r['src_largest_copy']:.3f} | {r['autocorr_dist']:.3f} |"
        )

    print("\ntargets (fast vs exhaustive, 256 x 256):")
    for fam in args.families:
        fast = next(r for r in quality if r["family"] == fam and r["method"] == "fast")
        ref = next(r for r in quality if r["family"] == fam and r["method"] == "exhaustive")
        checks = {
            "time < 2 s": fast["time_median_s"] < 2.0,
            "coherence within 10%": fast["coherence"] <= 1.1 * ref["coherence"],
            "completeness within 10%": fast["completeness"] <= 1.1 * ref["completeness"],
            "largest copy < 0.1": max(fast["largest_copy"], fast["src_largest_copy"]) < 0.1,
        }
        print(
            f"  {fam}: "
            + ", ".join(f"{k} {'PASS' if ok else 'FAIL'}" for k, ok in checks.items())
            + f"; warning {fast['warning']}"
        )
    for r in large:
        print(
            f"  {r['family']} {r['size']}: peak {r['peak_rss_mib']:.0f} MiB < 4096 MiB "
            f"{'PASS' if r['peak_rss_mib'] < 4096 else 'FAIL'}"
        )
    print(f"load average at the end {load()} (2 cores: above 2 other jobs were competing)")
    print(
        f"wrote heightsynth_quality.csv/.png, heightsynth_large.csv, heightsynth_sweep.csv/.png "
        f"to {out_dir} in {time.perf_counter() - t_all:.0f} s"
    )


if __name__ == "__main__":
    main()
