#!/usr/bin/env python
"""Benchmark of the heightfield renderer (btftorch/render.py): max-mipmap vs fixed-step marcher.

The issue's figure: the renderer at 256 x 256, the 81 ubo81 views under one light, with
shadows; shaded pixels per second of the max-mipmap and of the fixed-step marcher at equal
accuracy, their ratio, and peak memory. Target: at least 2 million shaded and shadow-tested
pixels per second on the 2-core machine, and at least 4 times the fixed-step marcher.

What is measured, per height family (procedural, default amplitude, fixed seed):

* speed: views * H * W / median wall time of one full render (all views, shadows on), for
  the max-mipmap and for every fixed step of --steps. Each configuration runs in a fresh
  worker process (this script with a hidden flag) so that compile caches and memory peaks do
  not mix; in the worker an untimed warm-up render comes first, by default the timed render
  itself (same H x W, views, method and step), which is where torch.compile compiles. (A
  warm-up with fewer views is cheaper but can leave recompiles to the timed renders: e.g. a
  batch of 3 views is specialised to 3 = the channel count by dynamo's duck sizing.)
* accuracy, against a very fine fixed-step render (--reference-step) of --reference-views
  views spread evenly over the benchmark views, evaluated on those views only (taken from the
  last timed render): shadow-mask agreement (fraction of pixels), fraction of pixels whose hit
  point (column, row, height) lies within 0.05 texel of the reference's, and image PSNR in dB
  (peak 1.0 = a white Lambertian texel facing the light).
* equal accuracy: the cheapest fixed step whose shadow agreement and hit accuracy are both
  at least the max-mipmap's minus 0.05 percentage point; if none in the sweep reaches it, the finest step
  (and the summary says so). ratio = max-mipmap speed / that fixed step's speed.
* memory: peak resident set of the worker during the timed renders (VmHWM of
  /proc/self/status, reset after the warm-up through /proc/self/clear_refs; where that is not
  possible, the whole worker's peak). Also in the CSV: ru_maxrss of the worker
  (resource.getrusage, whole lifetime: warm-up and compile included), the resident set just
  before the timed renders and the difference (the renderer's own working set as the OS
  sees it; tracemalloc does not see torch). Most of the peak is the baseline of a process
  that has imported torch.

Outputs in --out: bench_render.csv (one row per family x method x step), bench_render.png
(speed against shadow agreement), both written atomically.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_render.py
Smoke test:  ... scripts/bench_render.py --quick [--no-compiled]
"""

from __future__ import annotations

import os

# torch's OpenMP threads spin while idle unless told otherwise, which on a 2-core machine
# slows everything down many times over (set before torch is imported; children inherit it).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import math
import resource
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
from _bench import floats, names, reset_peak_rss, save_png, status_kib, write_csv  # noqa: E402

from btftorch.brdf import Brdf  # noqa: E402
from btftorch.geometry import ubo81  # noqa: E402
from btftorch.procedural import make_albedo, make_height  # noqa: E402
from btftorch.render import DEFAULT_CHUNK, render  # noqa: E402
from btftorch.runs import cpu_name  # noqa: E402

HIT_TOL = 0.05  # texels
AGREE_SLACK = 0.0005  # 0.05 percentage point
CSV_FIELDS = [
    "family",
    "method",
    "step",
    "views",
    "size",
    "time_median_s",
    "time_all_s",
    "mpix_per_s",
    "shadow_agree",
    "hit_within_0.05",
    "psnr_db",
    "peak_rss_mib",
    "compiled",
    "threads",
    "torch_version",
    # extras
    "equal_accuracy",
    "march_steps",
    "ru_maxrss_mib",
    "rss_before_mib",
    "render_ws_mib",
    "warmup_s",
    "reference_step",
    "reference_views",
    "light_deg",
    "seed",
]


# ----------------------------------------------------------------------------- helpers


def spread(n_total: int, n: int) -> list[int]:
    """n indices spread evenly over range(n_total), first and last included, no repeats."""
    n = max(1, min(n, n_total))
    if n == 1:
        return [0]
    return sorted({round(i * (n_total - 1) / (n - 1)) for i in range(n)})


def make_inputs(family: str, size: int, seed: int, albedo_kind: str):
    height = make_height(family, (size, size), seed=seed)
    albedo = make_albedo(albedo_kind, height, seed=seed)
    return height, albedo


def make_configs(view_idx: list[int], light_deg: tuple[float, float]) -> torch.Tensor:
    views = ubo81(torch.float64)[view_idx]
    light = torch.deg2rad(torch.tensor(light_deg, dtype=torch.float64))
    return torch.cat((light.expand(views.shape[0], 2), views), dim=1).to(torch.float32)


# ----------------------------------------------------------------------------- worker


def worker(spec: dict) -> None:
    """One configuration in a fresh process: warm-up, timed renders, results to spec['out']."""
    if spec["threads"] > 0:
        torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    height, albedo = make_inputs(spec["family"], spec["size"], spec["seed"], spec["albedo"])
    configs = make_configs(spec["views"], tuple(spec["light"]))
    kwargs = dict(
        brdf=Brdf(specular=spec["specular"]),
        shadows=True,
        method=spec["method"],
        step=spec["step"],
        compiled=spec["compiled"],
        chunk=spec["chunk"],
    )
    warmup_s = 0.0
    if spec["warmup_pos"]:
        t0 = time.perf_counter()
        render(height, albedo, configs[spec["warmup_pos"]], **kwargs)
        warmup_s = time.perf_counter() - t0

    ru_warm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB; before the reset
    reset = reset_peak_rss()
    rss_before = status_kib("VmRSS")
    times, keep, steps = [], None, 0
    for _ in range(spec["repeats"]):
        t0 = time.perf_counter()
        res = render(height, albedo, configs, **kwargs)
        times.append(time.perf_counter() - t0)
        pos = spec["eval_pos"]
        keep = (res.images[pos].clone(), res.hit[pos].clone(), res.shadow[pos].clone())
        steps = res.steps
        del res  # do not hold one render's output through the next
    peak = status_kib("VmHWM")
    # Linux derives ru_maxrss from the same high-water mark, so after the reset it only sees
    # the timed renders; the max with the value before the reset is the whole worker's peak.
    ru = max(ru_warm, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    torch.save(
        {
            "times": times,
            "warmup_s": warmup_s,
            "steps": steps,
            "images": keep[0],
            "hit": keep[1],
            "shadow": keep[2],
            "peak_kib": peak if peak is not None else ru,
            "peak_reset": reset and peak is not None,
            "ru_maxrss_kib": ru,
            "rss_before_kib": rss_before,
            "threads": torch.get_num_threads(),
        },
        spec["out"],
    )


def run_worker(spec: dict, env: dict) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", json.dumps(spec)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-8000:])
        raise SystemExit(f"worker failed ({spec['family']} {spec['method']} step {spec['step']}), rc {proc.returncode}")
    out = torch.load(spec["out"])
    os.unlink(spec["out"])
    return out


# ----------------------------------------------------------------------------- metrics


def accuracy(res: dict, ref: dict) -> tuple[float, float, float]:
    agree = (res["shadow"] == ref["shadow"]).double().mean().item()
    dist = (res["hit"].double() - ref["hit"].double()).norm(dim=1)
    within = (dist <= HIT_TOL).double().mean().item()
    mse = (res["images"].double() - ref["images"].double()).square().mean().item()
    psnr = math.inf if mse == 0 else 10 * math.log10(1.0 / mse)
    return agree, within, psnr


def equal_accuracy(mm: dict, fixed: list[dict]) -> tuple[dict, bool]:
    """The cheapest fixed row as accurate as the max-mipmap (minus 0.05 pp) on shadows and hits."""
    ok = [
        r
        for r in fixed
        if r["shadow_agree"] >= mm["shadow_agree"] - AGREE_SLACK
        and r["hit_within_0.05"] >= mm["hit_within_0.05"] - AGREE_SLACK
    ]
    if ok:
        return min(ok, key=lambda r: r["time_median_s"]), True
    return min(fixed, key=lambda r: r["step"]), False


# ----------------------------------------------------------------------------- outputs


def write_chart(path: Path, rows: list[dict], args, title_info: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]

    def xval(agree):
        # on the log axis a perfect agreement sits at 1e-4 % (below one pixel in a million)
        return max(100 * (1 - agree), 1e-4) if args.logx else 100 * agree

    for i, fam in enumerate(args.families):
        c = colors[i % len(colors)]
        fixed = sorted((r for r in rows if r["family"] == fam and r["method"] == "fixed"), key=lambda r: -r["step"])
        mm = [r for r in rows if r["family"] == fam and r["method"] == "maxmip"]
        if fixed:
            xs = [xval(r["shadow_agree"]) for r in fixed]
            ys = [r["mpix_per_s"] for r in fixed]
            ax.plot(xs, ys, "o-", color=c, label=f"{fam}: fixed step")
            for r, x, y in zip(fixed, xs, ys):
                ax.annotate(f"{r['step']:g}", (x, y), textcoords="offset points", xytext=(5, 4), fontsize=8, color=c)
        for r in mm:
            ax.plot(
                [xval(r["shadow_agree"])],
                [r["mpix_per_s"]],
                "*",
                color=c,
                markersize=16,
                markeredgecolor="k",
                label=f"{fam}: max-mipmap",
            )
    ax.axhline(args.target_mpix, color="gray", ls="--", lw=1, label=f"target {args.target_mpix:g} Mpix/s")
    if args.logx:
        ax.set_xscale("log")
        ax.invert_xaxis()
        ax.set_xlabel("shadow disagreement with the reference (%, log; better to the right)")
    else:
        ax.set_xlabel("shadow agreement with the reference (%)")
        ax.ticklabel_format(axis="x", useOffset=False, style="plain")
    ax.set_yscale("log")
    from matplotlib.ticker import FormatStrFormatter

    ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
    ax.tick_params(axis="y", which="minor", labelsize=7)
    ax.set_ylabel("shaded + shadow-tested pixels per second (Mpix/s, log)")
    ax.set_title(title_info, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path, dpi=120)


# ----------------------------------------------------------------------------- main


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--size", type=int, default=256, help="height map H = W (texels)")
    p.add_argument("--views", type=int, default=81, help="ubo81 views, spread evenly over the 81")
    p.add_argument("--light", default="45,0", help="theta_l,phi_l in degrees")
    p.add_argument("--families", default="stones,bumps", help="procedural height families")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--albedo", default="per_feature", help="make_albedo kind")
    p.add_argument("--specular", type=float, default=0.0, help="Brdf specular (0: Lambert)")
    p.add_argument("--repeats", type=int, default=3, help="timed renders (median reported)")
    p.add_argument(
        "--compiled",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="torch.compile the marchers (compiled in the untimed warm-up)",
    )
    p.add_argument("--steps", default="0.4,0.2,0.1,0.05", help="fixed-step sizes (texels)")
    p.add_argument("--reference-step", type=float, default=0.005, help="fixed step of the reference")
    p.add_argument(
        "--reference-views",
        type=int,
        default=9,
        help="views (spread evenly over the benchmark views) that accuracy uses",
    )
    p.add_argument(
        "--warmup-views",
        type=int,
        default=0,
        help="views of the warm-up render (0: all, the timed render itself; fewer "
        "can leave recompiles to the timed renders)",
    )
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help="render chunk (pixels)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--target-mpix", type=float, default=2.0)
    p.add_argument("--target-ratio", type=float, default=4.0)
    p.add_argument("--logx", action="store_true", help="chart: shadow disagreement on a log axis")
    p.add_argument("--out", default="outputs/bench_render", help="folder for CSV and PNG")
    p.add_argument(
        "--quick", action="store_true", help="smoke test: size 64, 9 views, 1 repeat, steps 0.2,0.1, reference-views 3"
    )
    p.add_argument("--_worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.size, args.views, args.repeats, args.steps, args.reference_views = 64, 9, 1, "0.2,0.1", 3
    args.steps = sorted(floats(args.steps), reverse=True)
    args.light = tuple(floats(args.light))
    args.families = names(args.families)
    if len(args.light) != 2:
        p.error("--light takes theta_l,phi_l")
    if not args.steps or min(args.steps) <= 0 or args.reference_step <= 0:
        p.error("steps must be positive")
    if not 1 <= args.views <= 81:
        p.error("--views must lie in 1..81")
    if args.repeats < 1 or args.size < 1:
        p.error("--repeats and --size must be positive")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args._worker:
        worker(json.loads(args._worker))
        return

    out_dir = Path(args.out)
    if not out_dir.is_absolute():
        out_dir = Path.cwd() / out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=".bench_tmp_", dir=out_dir))
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    view_idx = spread(81, args.views)
    n_views = len(view_idx)
    eval_pos = spread(n_views, args.reference_views)
    ref_idx = [view_idx[i] for i in eval_pos]
    n_warm = args.warmup_views or n_views
    warm_pos = spread(n_views, n_warm)
    pix = n_views * args.size * args.size
    ver = torch.__version__
    print(
        f"btftorch renderer benchmark: {args.size}x{args.size}, {n_views} ubo81 views, light "
        f"{args.light[0]:g},{args.light[1]:g} deg, shadows on, families {','.join(args.families)}, "
        f"compiled={args.compiled}, repeats={args.repeats}, torch {ver}, "
        f"{os.cpu_count()} cores, {torch.get_num_threads() if args.threads <= 0 else args.threads} threads"
    )
    print(
        f"accuracy on {len(ref_idx)} views (ubo81 {ref_idx}) vs fixed step {args.reference_step:g}; "
        f"warm-up render of {len(warm_pos)} views",
        flush=True,
    )

    base = dict(
        size=args.size,
        seed=args.seed,
        albedo=args.albedo,
        light=list(args.light),
        specular=args.specular,
        compiled=args.compiled,
        chunk=args.chunk,
        threads=args.threads,
    )
    rows: list[dict] = []
    summaries: list[str] = []
    threads_seen = None
    try:
        for fam in args.families:
            t0 = time.perf_counter()
            ref_spec = dict(
                base,
                family=fam,
                method="fixed",
                step=args.reference_step,
                views=ref_idx,
                warmup_pos=[],
                eval_pos=list(range(len(ref_idx))),
                repeats=1,
                out=str(tmp_dir / f"{fam}_ref.pt"),
            )
            ref = run_worker(ref_spec, env)
            print(
                f"[{fam}] reference (fixed {args.reference_step:g}, {len(ref_idx)} views): "
                f"{ref['times'][0]:.1f} s (+{ref['warmup_s']:.1f} s warm-up)",
                flush=True,
            )
            fam_rows = []
            for method, step in [("maxmip", None)] + [("fixed", s) for s in args.steps]:
                spec = dict(
                    base,
                    family=fam,
                    method=method,
                    step=step if step is not None else 0.1,
                    views=view_idx,
                    warmup_pos=warm_pos,
                    eval_pos=eval_pos,
                    repeats=args.repeats,
                    out=str(tmp_dir / f"{fam}_{method}_{step}.pt"),
                )
                res = run_worker(spec, env)
                threads_seen = res["threads"]
                agree, within, psnr = accuracy(res, ref)
                med = statistics.median(res["times"])
                row = dict(
                    family=fam,
                    method=method,
                    step=step if step is not None else "",
                    views=n_views,
                    size=args.size,
                    time_median_s=med,
                    time_all_s=" ".join(f"{t:.4f}" for t in res["times"]),
                    mpix_per_s=pix / med / 1e6,
                    shadow_agree=agree,
                    **{"hit_within_0.05": within},
                    psnr_db=psnr,
                    peak_rss_mib=res["peak_kib"] / 1024,
                    compiled=args.compiled,
                    threads=res["threads"],
                    torch_version=ver,
                    equal_accuracy="",
                    march_steps=res["steps"],
                    ru_maxrss_mib=res["ru_maxrss_kib"] / 1024,
                    rss_before_mib=(res["rss_before_kib"] or 0) / 1024,
                    render_ws_mib=(res["peak_kib"] - (res["rss_before_kib"] or 0)) / 1024 if res["peak_reset"] else "",
                    warmup_s=res["warmup_s"],
                    reference_step=args.reference_step,
                    reference_views=len(ref_idx),
                    light_deg=f"{args.light[0]:g},{args.light[1]:g}",
                    seed=args.seed,
                )
                fam_rows.append(row)
                label = "maxmip" if step is None else f"fixed {step:g}"
                print(
                    f"[{fam}] {label:<12} {med:8.3f} s  {row['mpix_per_s']:7.3f} Mpix/s  "
                    f"shadow {100 * agree:6.2f}%  hit {100 * within:6.2f}%  PSNR {psnr:6.2f} dB  "
                    f"peak {row['peak_rss_mib']:6.0f} MiB  (warm-up {res['warmup_s']:.1f} s)",
                    flush=True,
                )
            mm = fam_rows[0]
            fixed_rows = fam_rows[1:]
            eq, reached = equal_accuracy(mm, fixed_rows)
            for r in fam_rows[1:]:
                r["equal_accuracy"] = r is eq
            mm["equal_accuracy"] = True
            ratio = mm["mpix_per_s"] / eq["mpix_per_s"]
            note = (
                ""
                if reached
                else (" (no step in the sweep reaches the max-mipmap's shadow agreement; finest step used)")
            )
            summaries.append(
                f"{fam}: maxmip {mm['mpix_per_s']:.2f} Mpix/s, fixed@{eq['step']:g} "
                f"{eq['mpix_per_s']:.2f} Mpix/s at equal accuracy, ratio {ratio:.1f}, peak RSS "
                f"maxmip {mm['peak_rss_mib']:.0f} MiB / fixed {eq['peak_rss_mib']:.0f} MiB{note}"
                f"\n  target ({args.target_mpix:g} Mpix/s, {args.target_ratio:g}x): speed "
                f"{'PASS' if mm['mpix_per_s'] >= args.target_mpix else 'FAIL'}, ratio "
                f"{'PASS' if ratio >= args.target_ratio else 'FAIL'}"
                f"  [{time.perf_counter() - t0:.0f} s for this family]"
            )
            rows.extend(fam_rows)
    finally:
        for f in tmp_dir.glob("*"):
            f.unlink()
        tmp_dir.rmdir()

    # table
    hdr = (
        f"{'family':<8} {'method':<7} {'step':>6} {'time s':>9} {'Mpix/s':>8} {'shadow%':>8} "
        f"{'hit%':>7} {'PSNR dB':>8} {'peakMiB':>8} {'wsMiB':>7} {'steps':>6}  eq"
    )
    print()
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        step = f"{r['step']:g}" if r["step"] != "" else "-"
        ws = f"{r['render_ws_mib']:.0f}" if r["render_ws_mib"] != "" else "-"
        print(
            f"{r['family']:<8} {r['method']:<7} {step:>6} {r['time_median_s']:9.3f} "
            f"{r['mpix_per_s']:8.3f} {100 * r['shadow_agree']:8.3f} {100 * r['hit_within_0.05']:7.2f} "
            f"{r['psnr_db']:8.2f} {r['peak_rss_mib']:8.0f} {ws:>7} {r['march_steps']:>6}  "
            f"{'*' if r['equal_accuracy'] is True and r['method'] == 'fixed' else ''}"
        )

    csv_path = out_dir / "bench_render.csv"
    png_path = out_dir / "bench_render.png"
    write_csv(csv_path, CSV_FIELDS, rows)
    info = (
        f"renderer {args.size}x{args.size}, {n_views} views, shadows, light "
        f"{args.light[0]:g},{args.light[1]:g} deg, compiled={args.compiled}\n"
        f"{cpu_name()}, {os.cpu_count()} cores, {threads_seen} torch threads, torch {ver}; "
        f"accuracy vs fixed {args.reference_step:g} on {len(ref_idx)} views"
    )
    write_chart(png_path, rows, args, info)
    print()
    for s in summaries:
        print(s)
    print(f"wrote {csv_path} and {png_path}")


if __name__ == "__main__":
    main()
