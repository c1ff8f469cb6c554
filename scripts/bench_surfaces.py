#!/usr/bin/env python
"""Benchmark of the geometric renderer of btftorch/surfaces.py: LOD ray caster vs fixed steps.

The issue's figure: 512 x 512 pictures, shadows on, of a sphere, a cylinder and a plane
carrying the procedural stones table (datasets.synthetic_truth("stones", (256, 256), seed=0):
height and albedo texture), rendered with method "lod" and with the fixed-step reference at
the same step; time (median of --repeats runs each), the ratio, and whether the two give the
same picture: PSNR between them (peak 1.0 = a white Lambertian texel facing the light), the
share of differing cast-shadow pixels and of hit points more than 0.05 texel apart (among
pixels both hit), and the share of pixels where only one hits. Target: lod at least 5 times
faster than fixed.

Both marchers test the relief every `step` texels along the ray where they test it at all
(lod: only near a crossing, after skipping what the LOD bounds clear; fixed: everywhere), so
at one step they are equally accurate. The step of the target (--target-step, default
0.0125 texel) is one that gives a converged picture; the sweep over --steps shows how the
picture converges (each row also against the finest fixed picture of its scene, "ref") and
how the ratio grows as the step shrinks (fixed ~ 1 / step, lod ~ log(1 / step)).

Geometry (world unit = one texel, scale 1): sphere radius 128 (the table wraps ~3.1 times
around), cylinder radius 100 (axis y), plane viewed 30 degrees above the horizon; relief
amplitude 2 (twice true scale: 0..8 texels above the base), distant light (-0.5, 0.6, 0.6).
Work: march iterations summed over all rays (view + shadow), independent of timing.
Memory: peak resident set of this process during a configuration's timed runs (VmHWM after
a reset through /proc/self/clear_refs, Linux) and that minus the resident set before.

Outputs in --out (atomically written): bench_surfaces.csv (one row per scene x step x
method), bench_surfaces.png (time and ratio against the step), bench_surfaces_<scene>.png
(lod | fixed | 10 x difference at the target step).

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_surfaces.py
Smoke test:  ... scripts/bench_surfaces.py --quick --out /tmp/bench_surfaces
"""

from __future__ import annotations

import os

# torch's OpenMP threads spin while idle unless told otherwise, which on a 2-core machine
# slows everything down many times over (set before torch is imported).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import math
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from _bench import floats, names, reset_peak_rss, save_png, status_kib, write_csv  # noqa: E402

from btftorch import surfaces as S  # noqa: E402
from btftorch.datasets import synthetic_truth  # noqa: E402
from btftorch.metrics import psnr  # noqa: E402
from btftorch.viz import display  # noqa: E402

FIELDS = [
    "scene",
    "size",
    "step",
    "method",
    "runs",
    "time_median_s",
    "time_all_s",
    "ratio",
    "view_steps",
    "shadow_steps",
    "hit_share",
    "shadow_share",
    "psnr_vs_other_db",
    "shadow_diff_share",
    "hit_diff_share",
    "mask_diff_share",
    "psnr_vs_ref_db",
    "shadow_diff_vs_ref",
    "peak_rss_mib",
    "ws_mib",
    "load_avg",
]
LIGHT = (-0.5, 0.6, 0.6)


def scenes() -> dict:
    return {
        "sphere": (S.sphere(128.0), S.Camera(position=(0.0, 0.0, 420.0), fov=math.radians(40))),
        "cylinder": (S.cylinder(100.0), S.Camera(position=(0.0, 60.0, 400.0), fov=math.radians(40))),
        "plane": (S.plane(), S.Camera(position=(0.0, -260.0, 150.0), up=(0.0, 0.0, 1.0), fov=math.radians(50))),
    }


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads, torch {torch.__version__}"


def load() -> str:
    try:
        return f"{os.getloadavg()[0]:.2f}"
    except OSError:
        return "n/a"


def timed(render, repeats: int) -> tuple[list[float], S.GeometricRender, float, float | str]:
    """Run render() `repeats` times: times, last result, peak RSS and working set (MiB)."""
    reset = reset_peak_rss()
    before = status_kib("VmRSS")
    times, result = [], None
    for _ in range(repeats):
        del result
        t0 = time.perf_counter()
        result = render()
        times.append(time.perf_counter() - t0)
    peak = status_kib("VmHWM") or 0
    return times, result, peak / 1024, (peak - before) / 1024 if reset and before else ""


def compare(a: S.GeometricRender, b: S.GeometricRender) -> dict:
    both = a.mask & b.mask
    far = (a.point - b.point).norm(dim=0) > 0.05
    return {
        "psnr": psnr(a.images[None], b.images[None]),
        "shadow": float((a.shadow ^ b.shadow)[both].float().mean()),
        "hit": float(far[both].float().mean()),
        "mask": float((a.mask ^ b.mask).float().mean()),
    }


def pictures(path: Path, name: str, lod: S.GeometricRender, fixed: S.GeometricRender, step: float, info: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    diff = ((lod.images - fixed.images).abs() * 10).clamp(0, 1)
    fig, axs = plt.subplots(1, 3, figsize=(15, 5.4))
    for ax, img, title in zip(
        axs,
        (display(lod.images), display(fixed.images), diff.permute(1, 2, 0)),
        ("lod", "fixed", "10 x |lod - fixed| (linear)"),
    ):
        ax.imshow(img.numpy(), interpolation="nearest")
        ax.set_title(f"{name}, {title}, step {step:g} texel", fontsize=10)
        ax.axis("off")
    fig.suptitle(info, fontsize=9)
    fig.tight_layout()
    save_png(fig, path)


def chart(path: Path, rows: list[dict], info: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(13, 4.8))
    for name in dict.fromkeys(r["scene"] for r in rows):
        for method, style in (("lod", "o-"), ("fixed", "s--")):
            pts = sorted((r["step"], r["time_median_s"]) for r in rows if r["scene"] == name and r["method"] == method)
            ax_t.plot(*zip(*pts), style, label=f"{name} {method}")
        pts = sorted((r["step"], r["ratio"]) for r in rows if r["scene"] == name and r["method"] == "lod")
        ax_r.plot(*zip(*pts), "o-", label=name)
    for ax in (ax_t, ax_r):
        ax.set_xscale("log")
        ax.set_xlabel("step (texel)")
        ax.grid(True, which="both", alpha=0.3)
    ax_t.set_yscale("log")
    ax_t.set_ylabel("time (s, median)")
    ax_r.set_ylabel("fixed time / lod time")
    ax_r.axhline(5.0, color="k", ls="--", lw=1, label="target 5x")
    ax_t.legend(fontsize=7, ncol=2)
    ax_r.legend(fontsize=8)
    fig.suptitle(info, fontsize=9)
    fig.tight_layout()
    save_png(fig, path)


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--scenes", default="sphere,cylinder,plane")
    p.add_argument("--size", type=int, default=512, help="image side (pixels)")
    p.add_argument("--steps", default="0.05,0.025,0.0125", help="steps (texels) of the sweep")
    p.add_argument("--target-step", type=float, default=0.0125, help="the step of the 5x target")
    p.add_argument("--amplitude", type=float, default=2.0, help="relief amplitude (world units per texel)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per configuration")
    p.add_argument("--out", default="outputs/bench_surfaces", help="folder for the CSV and PNG files")
    p.add_argument("--quick", action="store_true", help="smoke test: 96 x 96, steps 0.1,0.05, 1 run")
    args = p.parse_args(argv)
    if args.quick:
        args.size, args.steps, args.target_step, args.repeats = 96, "0.1,0.05", 0.05, 1
    args.scenes, args.steps = names(args.scenes), sorted(floats(args.steps), reverse=True)
    if args.target_step not in args.steps:
        p.error(f"--target-step {args.target_step} must be one of --steps {args.steps}")
    if args.repeats < 1:
        p.error("--repeats must be positive")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    out = Path(args.out)
    if not out.is_absolute():
        out = Path.cwd() / out
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    truth = synthetic_truth("stones", (256, 256), seed=0)
    lod = S.build_lod(truth.height, scale=1.0, amplitude=args.amplitude)
    size = (args.size, args.size)
    print(
        f"btftorch surfaces benchmark: {args.size}x{args.size}, stones 256^2 table, amplitude "
        f"{args.amplitude:g} (relief 0..{args.amplitude * float(lod.levels[0]):.1f}), shadows on; steps "
        f"{args.steps}; {info}; load average {load()}",
        flush=True,
    )
    # Warm-up: thread pool and allocator, outside the timings.
    S.render_geometric(S.sphere(128.0), lod, scenes()["sphere"][1], LIGHT, albedo=truth.albedo, size=(32, 32))
    rows, t_all = [], time.perf_counter()
    for name in args.scenes:
        quadric, camera = scenes()[name]
        results = {}
        for step in args.steps:
            for method in ("lod", "fixed"):
                render = lambda: S.render_geometric(  # noqa: E731
                    quadric,
                    lod,
                    camera,
                    LIGHT,
                    albedo=truth.albedo,
                    method=method,
                    step=step,
                    size=size,
                )
                times, res, peak, ws = timed(render, args.repeats)
                results[step, method] = res
                rows.append(
                    dict(
                        scene=name,
                        size=args.size,
                        step=step,
                        method=method,
                        runs=args.repeats,
                        time_median_s=statistics.median(times),
                        time_all_s=" ".join(f"{t:.3f}" for t in times),
                        view_steps=res.view_steps,
                        shadow_steps=res.shadow_steps,
                        hit_share=float(res.mask.float().mean()),
                        shadow_share=float(res.shadow.float().mean()),
                        peak_rss_mib=peak,
                        ws_mib=ws,
                        load_avg=load(),
                    )
                )
                print(
                    f"[{name}] step {step:g} {method:5s} {rows[-1]['time_median_s']:7.2f} s  work "
                    f"{res.view_steps + res.shadow_steps:>10d}  peak {peak:.0f} MiB",
                    flush=True,
                )
            lod_row, fixed_row = rows[-2], rows[-1]
            fig = compare(results[step, "lod"], results[step, "fixed"])
            lod_row["ratio"] = fixed_row["time_median_s"] / lod_row["time_median_s"]
            for r in (lod_row, fixed_row):
                r.update(
                    psnr_vs_other_db=fig["psnr"],
                    shadow_diff_share=fig["shadow"],
                    hit_diff_share=fig["hit"],
                    mask_diff_share=fig["mask"],
                )
        ref = results[args.steps[-1], "fixed"]
        for r in rows:
            if r["scene"] == name:
                fig = compare(results[r["step"], r["method"]], ref)
                r.update(psnr_vs_ref_db=fig["psnr"], shadow_diff_vs_ref=fig["shadow"])
        pictures(
            out / f"bench_surfaces_{name}.png",
            name,
            results[args.target_step, "lod"],
            results[args.target_step, "fixed"],
            args.target_step,
            info,
        )

    write_csv(out / "bench_surfaces.csv", FIELDS, rows)
    chart(out / "bench_surfaces.png", rows, f"surfaces: {args.size}^2, stones, shadows on; {info}")
    print(f"\nref = the finest fixed picture of the scene (step {args.steps[-1]:g}); diffs among pixels both hit")
    print(
        "| scene | step | method | time s | ratio | work | PSNR lod/fixed dB | shadow diff | hit diff | "
        "mask diff | PSNR vs ref dB | shadow diff vs ref | peak MiB |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        ratio = f"{r['ratio']:.2f}" if "ratio" in r else ""
        print(
            f"| {r['scene']} | {r['step']:g} | {r['method']} | {r['time_median_s']:.2f} | {ratio} | "
            f"{r['view_steps'] + r['shadow_steps']} | {r['psnr_vs_other_db']:.1f} | "
            f"{100 * r['shadow_diff_share']:.3f}% | {100 * r['hit_diff_share']:.3f}% | "
            f"{100 * r['mask_diff_share']:.3f}% | {r['psnr_vs_ref_db']:.1f} | "
            f"{100 * r['shadow_diff_vs_ref']:.3f}% | {r['peak_rss_mib']:.0f} |"
        )
    print(f"\ntarget (lod >= 5 x faster than fixed at step {args.target_step:g}):")
    for r in rows:
        if r["method"] == "lod" and r["step"] == args.target_step:
            print(f"  {r['scene']}: {r['ratio']:.2f} x  {'PASS' if r['ratio'] >= 5 else 'FAIL'}")
    print(f"load average at the end {load()} (2 cores: above 2 other jobs were competing)")
    print(
        f"wrote bench_surfaces.csv/.png and bench_surfaces_<scene>.png to {out} in {time.perf_counter() - t_all:.0f} s"
    )


if __name__ == "__main__":
    main()
