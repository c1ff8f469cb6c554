#!/usr/bin/env python
"""Height from shading at real sizes (issue 20): time, peak memory and accuracy against size.

Each case is family:size:count:kind, e.g. stones:512:16:random: the synthetic truth of the
family at size x size (seed 0, BRDF --specular / --roughness), rendered under `count`
configurations of configsets.sample_configs(kind, count, seed=0, max_theta_l=75,
max_theta_v=60) (random: oblique lights and views; rti: a fixed view), then recovered by
hfs_solver.solve under each --schedule:

    new    the default HfsOptions
    fast   HfsOptions(fine_schedule_above_texels=256): the size-aware schedule above 256 a side
    head   HfsOptions(fine_schedule_above_texels=0): every level the full schedule

(--set k=v,... changes further options of both, and names the schedule with them). Figures:
the time of hfs_solver.solve (wall clock, one call), the peak resident memory of the solve
(VmHWM of a fresh worker process, reset just before the solve where Linux allows), its CPU
time (all threads; on a shared machine less load-dependent than the wall clock) and the
1-minute load average at its end, mean and
median angular error of the normals against the truth's (btftorch.metrics.normals_from_height,
degrees), height RMSE (texels, means removed) and the start the solver kept.

Every case runs in a fresh worker process. Rows are merged into --out/bench_hfs_size.csv
(a row of the same case and schedule replaced), so long cases can run one at a time; the
table printed and the chart (bench_hfs_size.png: time and mean error against size) cover
every row of the CSV.

Run:   OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_hfs_size.py \
           --cases stones:512:16:random,bumps:512:16:random,stones:1024:8:rti --schedule fast
Smoke: ... scripts/bench_hfs_size.py --quick (tiny sizes, fast above 32 texels, a scratch --out)
"""

from __future__ import annotations

import os

# torch's OpenMP threads spin while idle unless told otherwise (set before torch is imported).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import csv
import json
import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

FIELDS = [
    "family",
    "size",
    "count",
    "kind",
    "schedule",
    "time_s",
    "cpu_s",
    "load_1min",
    "peak_rss_mib",
    "normal_err_mean_deg",
    "normal_err_median_deg",
    "height_rmse_texels",
    "start_kept",
    "iterations",
]
SCHEDULES = {"new": {}, "fast": {"fine_schedule_above_texels": 256}, "head": {"fine_schedule_above_texels": 0}}


def parse_set(text: str) -> dict:
    """k=v,k=v into HfsOptions overrides (values typed by the option's default)."""
    from btftorch.hfs_options import HfsOptions

    out = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        key, value = item.split("=", 1)
        default = getattr(HfsOptions(), key)
        out[key] = value.lower() in ("1", "true", "yes") if isinstance(default, bool) else type(default)(value)
    return out


def worker(case: str, overrides: dict, specular: float, roughness: float) -> dict:
    """One case under one set of options, in this process: the row's figures."""
    import torch  # noqa: I001 - after --tree joined sys.path

    from _bench import reset_peak_rss, status_kib
    from btftorch import datasets, hfs_solver
    from btftorch.brdf import Brdf
    from btftorch.configsets import sample_configs
    from btftorch.hfs_options import HfsOptions
    from btftorch.metrics import normals_from_height

    family, size, count, kind = case.split(":")
    size, count = int(size), int(count)
    truth = datasets.synthetic_truth(family, (size, size), seed=0, brdf=Brdf(specular=specular, roughness=roughness))
    cfg = sample_configs(kind, count, seed=0, max_theta_l=75, max_theta_v=60)
    samples = datasets.render_samples(truth, cfg)
    kept = []

    class Kept(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if "start kept" in msg or "residual from" in msg:
                kept.append(msg)

    logging.getLogger("btftorch.hfs_solver").addHandler(Kept())
    logging.getLogger("btftorch.hfs_solver").setLevel(logging.INFO)
    reset_peak_rss()
    t0, c0 = time.perf_counter(), time.process_time()
    res = hfs_solver.solve(samples.images, samples.configs, opts=HfsOptions(**overrides))
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = status_kib("VmHWM")
    n_rec, n_true = normals_from_height(res.height), normals_from_height(truth.height)
    err = torch.rad2deg(torch.acos((n_rec * n_true).sum(0).clamp(-1, 1)))
    dz = (res.height - res.height.mean()) - (truth.height - truth.height.mean())
    start = "baseline"
    for msg in kept:
        if "from a flat start" in msg:
            mine, theirs = (float(x) for x in msg.replace(",", "").split() if x[0].isdigit())
            start = "flat" if theirs < mine else "baseline"
    return {
        "family": family,
        "size": size,
        "count": count,
        "kind": kind,
        "time_s": elapsed,
        "cpu_s": cpu,
        "load_1min": os.getloadavg()[0],
        "peak_rss_mib": None if peak is None else peak / 1024,
        "normal_err_mean_deg": err.mean().item(),
        "normal_err_median_deg": err.median().item(),
        "height_rmse_texels": dz.square().mean().sqrt().item(),
        "start_kept": start,
        "iterations": len(res.energy),
    }


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def key(row: dict) -> tuple:
    return (row["family"], str(row["size"]), str(row["count"]), row["kind"], row["schedule"])


def table(rows: list[dict]) -> str:
    head = "| family | size | samples | schedule | time s | CPU s | load | peak MiB "
    head += "| mean deg | median deg | RMSE | start |"
    lines = [head, "|" + "---|" * 12]
    for r in sorted(rows, key=lambda r: (int(r["size"]), r["family"], r["kind"], r["schedule"])):
        lines.append(
            f"| {r['family']} | {r['size']} | {r['count']} {r['kind']} | {r['schedule']} | "
            f"{float(r['time_s']):.1f} | {float(r['cpu_s']):.1f} | {float(r['load_1min']):.1f} | "
            f"{float(r['peak_rss_mib'] or 'nan'):.0f} | "
            f"{float(r['normal_err_mean_deg']):.3f} | {float(r['normal_err_median_deg']):.3f} | "
            f"{float(r['height_rmse_texels']):.3f} | {r['start_kept']} |"
        )
    return "\n".join(lines)


def chart(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from _bench import save_png

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["family"], r["kind"], r["count"], r["schedule"]), []).append(r)
    for (family, kind, count, schedule), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: int(r["size"]))
        sizes = [int(r["size"]) for r in rs]
        label = f"{family} {count} {kind}, {schedule}"
        style = {"new": "-o", "fast": "-^"}.get(schedule.split()[0], "--s")
        axes[0].plot(sizes, [float(r["time_s"]) for r in rs], style, label=label)
        axes[1].plot(sizes, [float(r["normal_err_mean_deg"]) for r in rs], style, label=label)
    axes[0].axhline(60, color="grey", lw=0.8, ls=":")
    # The trade-off: CPU seconds (steadier than the wall clock on a shared machine) against error.
    for r in rows:
        x, y = float(r["cpu_s"]), float(r["normal_err_mean_deg"])
        axes[2].plot(x, y, "o", color=f"C{int(r['size']).bit_length() % 10}")
        axes[2].annotate(f"{r['size']} {r['count']} {r['kind']} {r['schedule']}", (x, y), fontsize=5)
    axes[2].set_xscale("log")
    axes[2].set_xlabel("CPU time of the solve (s)")
    axes[2].set_ylabel("mean normal error (deg)")
    axes[2].grid(alpha=0.3)
    for ax, ylabel in zip(axes, ("time of hfs_solver.solve (s)", "mean normal error (deg)")):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("size (texels a side)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    axes[1].legend(fontsize=7)
    fig.suptitle("Height from shading against size (issue 20)")
    fig.tight_layout()
    save_png(fig, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="stones:128:16:random,stones:256:16:random,stones:512:16:random")
    ap.add_argument("--schedule", help="new, fast, head, a comma list, or both (new,head); default new (--quick: fast)")
    ap.add_argument("--set", default="", help="further HfsOptions overrides k=v,k=v")
    ap.add_argument("--specular", type=float, default=0.15)
    ap.add_argument("--roughness", type=float, default=0.3)
    ap.add_argument("--out", type=Path, default=ROOT / "docs/benchmarks/bench_hfs_size")
    ap.add_argument("--tree", type=Path, default=ROOT, help="the folder holding the btftorch/ to measure (a snapshot)")
    ap.add_argument("--quick", action="store_true", help="tiny cases (the size-aware path above 32 texels)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        sys.path.insert(0, str(args.tree.resolve()))
        spec = json.loads(args.worker)
        print("ROW " + json.dumps(worker(spec["case"], spec["overrides"], args.specular, args.roughness)), flush=True)
        return 0
    extra = parse_set(args.set)
    schedules_known = SCHEDULES
    if args.quick:
        args.cases = "stones:32:8:random,stones:64:8:random"
        extra = {"full_schedule_texels": 32, "max_iter": 3, **extra}
        # The size-aware path above 32 texels, so that the 64 case takes it.
        schedules_known = {**SCHEDULES, "fast": {"fine_schedule_above_texels": 32}}
        if args.out == ROOT / "docs/benchmarks/bench_hfs_size":
            args.out = Path(tempfile.mkdtemp(prefix="bench_hfs_size_"))
    schedule_arg = args.schedule or ("fast" if args.quick else "new")
    schedules = ["new", "head"] if schedule_arg == "both" else schedule_arg.split(",")
    unknown = [name for name in schedules if name not in schedules_known]
    if unknown:
        raise SystemExit(f"--schedule: unknown {', '.join(unknown)} (choose from {', '.join(SCHEDULES)} or both)")
    path = args.out / "bench_hfs_size.csv"
    rows = {key(r): r for r in read_rows(path)}
    for case in (c.strip() for c in args.cases.split(",") if c.strip()):
        for schedule in schedules:
            overrides = {**extra, **schedules_known[schedule]}
            name = schedule + "".join(f" {k}={v}" for k, v in extra.items() if k not in schedules_known[schedule])
            spec = json.dumps({"case": case, "overrides": overrides})
            cmd = [sys.executable, __file__, "--worker", spec, "--tree", str(args.tree)]
            cmd += ["--specular", str(args.specular), "--roughness", str(args.roughness)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=False)
            line = next((x for x in out.stdout.splitlines() if x.startswith("ROW ")), None)
            if line is None:
                print(out.stdout, out.stderr, file=sys.stderr)
                raise SystemExit(f"case {case} ({name}) failed")
            row = {**json.loads(line[4:]), "schedule": name}
            print(f"{case} {name}: {row['time_s']:.1f} s, {row['normal_err_mean_deg']:.3f} deg", flush=True)
            rows[key(row)] = row
            from _bench import write_csv

            write_csv(path, FIELDS, list(rows.values()))
    print(table(list(rows.values())))
    chart(list(rows.values()), args.out / "bench_hfs_size.png")
    print(f"wrote {path} and {args.out / 'bench_hfs_size.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
