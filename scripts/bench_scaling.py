#!/usr/bin/env python
"""How each stage's time and peak memory grow with resolution and with configurations.

Every case runs in a fresh worker process (this script with --case), so its peak RSS
(VmHWM of /proc/self/status, less the process's footprint after imports) is its own:

* dataset: the renderer (btftorch.render.render, eager, maximum mipmap, shadows) making 16
  random configurations of the default stones (btftorch.datasets.synthetic_truth, seed 0) at
  side x side;
* hfs: btftorch.hfs_solver.solve on 8 fixed-view samples (an RTI-like capture) of it, with
  one continuation stage of at most --hfs-iter L-BFGS iterations (the default schedule is
  3 x 40: its time is about that multiple; scripts/bench_hfs_size.py times it whole);
* heightsynth: btftorch.heightsynth_sampler.synthesize_height (fast) from the 64 x 64 stones
  exemplar to side x side;
* btfsynth: btftorch.btfsynth_methods.synthesize_btf of 8 ubo81 targets from 24 random
  samples, per method in --methods (time per image);
* scene: btftorch.surfaces.render_geometric of the relief on a sphere at side x side pixels.

The growth exponent a of time ~ pixels^a (and of memory) is the least-squares slope of the
log-log points per stage (a = 1: linear in pixels). --configs times the renderer at 128 x 128
against the number of configurations (time ~ configs^a). --profile runs cProfile on each
stage at two sizes and groups its time: marching (march.drive), block matching
(blockcopy.block_copy), the L-BFGS line search (torch.optim.lbfgs._strong_wolfe less the
closures' forward/backward), forward/backward passes (autograd), shading (brdf.radiance),
file writing (io.write_exr), the rest ("other": Python and torch overhead).

Outputs in --out: scaling.csv, scaling.png (time and memory against side, log-log, exponent
in the legend), configs.csv, configs.png, profile.csv; written atomically.

Run:   cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_scaling.py
Check: ... scripts/bench_scaling.py --sizes 32,64 --stages dataset,scene --configs 4,8 --no-profile
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import pstats  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from _bench import names, save_png, status_kib, write_csv  # noqa: E402

STAGES = ("dataset", "hfs", "heightsynth", "btfsynth", "scene")
#: A stage's largest side by default: beyond it a case takes minutes on a 2-core machine.
MAX_SIDE = {"dataset": 1024, "hfs": 512, "heightsynth": 512, "btfsynth": 512, "scene": 1024}
SAMPLES = 16  # the dataset stage's configurations
HFS_SAMPLES = 8
BTF_SAMPLES = 24
BTF_TARGETS = 8
EXEMPLAR = 64  # heightsynth's exemplar side (texels)
CONFIG_SIDE = 128
#: cProfile functions whose cumulative time makes a group (file suffix, function name).
GROUPS = (
    ("marching", "march.py", "drive"),
    ("block matching", "blockcopy.py", "block_copy"),
    ("forward/backward", "hfs_solver.py", "closure"),
    ("line search", "lbfgs.py", "_strong_wolfe"),
    ("shading", "brdf.py", "radiance"),
    ("file writing", "io.py", "write_exr"),
)


# ----------------------------------------------------------------------------- one case


def _truth(side: int):
    from btftorch import datasets
    from btftorch.brdf import Brdf

    return datasets.synthetic_truth("stones", (side, side), seed=0, brdf=Brdf(specular=0.15, roughness=0.3))


def _samples(truth, kind: str, count: int):
    from btftorch import configsets, datasets

    cfg = configsets.sample_configs(kind, count, seed=0, max_theta_l=75, max_theta_v=60)
    return datasets.render_samples(truth, cfg)


def _prepare(stage: str, side: int, args) -> tuple:
    """What the timed call needs, made before the clock starts; returns (call, per)."""
    import torch

    from btftorch import configsets

    truth = _truth(EXEMPLAR if stage == "heightsynth" else side)
    if stage == "dataset":
        from btftorch.render import render

        configs = torch.deg2rad(configsets.random_configs(SAMPLES, seed=0)).float()
        return (lambda: render(truth.height, truth.albedo, configs, brdf=truth.brdf)), SAMPLES
    if stage == "hfs":
        from btftorch.hfs_options import HfsOptions
        from btftorch.hfs_solver import solve

        s = _samples(truth, "rti", HFS_SAMPLES)
        opts = HfsOptions(stages=1, max_iter=args.hfs_iter)
        return (lambda: solve(s.images, s.configs.float(), opts=opts)), 1
    if stage == "heightsynth":
        from btftorch.heightsynth_sampler import synthesize_height

        return (lambda: synthesize_height(truth.height, (side, side), seed=0)), 1
    if stage == "btfsynth":
        from btftorch.btfsynth_methods import synthesize_btf

        s = _samples(truth, "random", BTF_SAMPLES)
        full = configsets.ubo81_configs()
        targets = torch.deg2rad(full[torch.linspace(0, len(full) - 1, BTF_TARGETS).long()])
        return (
            lambda: synthesize_btf(
                targets,
                s.images,
                s.configs,
                height=truth.height,
                albedo=truth.albedo,
                brdf=truth.brdf,
                method=args.method,
            )
        ), BTF_TARGETS
    if stage == "scene":
        from btftorch.camera import Camera
        from btftorch.lod import build_lod
        from btftorch.quadrics import sphere
        from btftorch.surfaces import render_geometric

        lod = build_lod(truth.height, scale=64.0, amplitude=1 / 64)
        camera = Camera(position=(0.0, 0.0, 5.0), fov=math.radians(30))
        light = (0.5, 0.3, 0.81)
        return (
            lambda: render_geometric(
                sphere(1.0), lod, camera, light, albedo=truth.albedo, brdf=truth.brdf, size=(side, side)
            )
        ), 1
    if stage == "configs":
        from btftorch.render import render

        configs = torch.deg2rad(configsets.random_configs(side, seed=0)).float()
        truth = _truth(CONFIG_SIDE)
        return (lambda: render(truth.height, truth.albedo, configs, brdf=truth.brdf)), side
    raise SystemExit(f"unknown stage {stage}")


def _grouped(prof: cProfile.Profile, total: float) -> dict:
    """Seconds per GROUPS entry (cumulative, nested groups subtracted where they nest)."""
    stats = pstats.Stats(prof).stats
    seconds = {}
    for group, suffix, func in GROUPS:
        seconds[group] = sum(v[3] for (file, _, name), v in stats.items() if file.endswith(suffix) and name == func)
    # The line search's cumulative time holds the closures it calls.
    seconds["line search"] = max(0.0, seconds["line search"] - seconds["forward/backward"])
    seconds["other"] = max(0.0, total - sum(seconds.values()))
    return seconds


def run_case(stage: str, side: int, args) -> dict:
    """Time (s) and peak memory above the imports (MiB) of one stage at one size."""
    import torch

    torch.manual_seed(0)
    call, per = _prepare(stage, side, args)
    base = status_kib("VmRSS") or 0
    _reset_peak()
    prof = cProfile.Profile() if args.profile_case else None
    t0 = time.perf_counter()
    if prof:
        prof.enable()
    call()
    if prof:
        prof.disable()
    elapsed = time.perf_counter() - t0
    peak = status_kib("VmHWM") or 0
    row = {
        "stage": stage if stage != "btfsynth" else f"btfsynth/{args.method}",
        "side": side,
        "time_s": elapsed,
        "time_per_item_s": elapsed / per,
        "peak_mib": max(0, peak - base) / 1024,
    }
    if prof:
        row["groups"] = _grouped(prof, elapsed)
    return row


def _reset_peak() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


# ----------------------------------------------------------------------------- driver


def _worker(stage: str, side: int, args, *, method: str = "render", profile: bool = False) -> dict:
    cmd = [sys.executable, __file__, "--case", f"{stage}:{side}", "--method", method, "--hfs-iter", str(args.hfs_iter)]
    if profile:
        cmd.append("--profile-case")
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def exponent(xs: list[float], ys: list[float]) -> float:
    """Least-squares slope of log y against log x (nan with fewer than 2 positive points).

    >>> round(exponent([1, 2, 4], [3, 12, 48]), 6)
    2.0
    """
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x > 0 and y > 0]
    if len(pts) < 2:
        return math.nan
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx if sxx else math.nan


def _chart(rows: list[dict], path: Path, x_key: str, x_label: str, exponents: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for stage in dict.fromkeys(r["stage"] for r in rows):
        mine = [r for r in rows if r["stage"] == stage]
        xs = [r[x_key] for r in mine]
        a_t, a_m = exponents[stage]
        axes[0].loglog(xs, [r["time_s"] for r in mine], "o-", label=f"{stage} (a = {a_t:.2f})")
        axes[1].loglog(xs, [max(r["peak_mib"], 1e-3) for r in mine], "o-", label=f"{stage} (a = {a_m:.2f})")
    for ax, title in zip(axes, ("time (s)", "peak memory above imports (MiB)")):
        ax.set_xlabel(x_label)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("growth: time ~ pixels^a (pixels = side^2; configurations in configs.png), fitted per stage")
    fig.tight_layout()
    save_png(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="64,128,256,512,1024", help="sides (texels or pixels)")
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--methods", default="render,blockcopy,residual", help="btfsynth methods")
    p.add_argument("--configs", default="8,32,128,512", help="configuration counts (renderer at 128 x 128)")
    p.add_argument("--hfs-iter", type=int, default=10, help="L-BFGS iterations of the timed hfs stage")
    p.add_argument("--max-side", type=int, default=0, help="override every stage's largest side (0: MAX_SIDE)")
    p.add_argument("--no-profile", action="store_true")
    p.add_argument("--profile-sizes", default="128,256")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks" / "bench_scaling")
    p.add_argument("--case", help=argparse.SUPPRESS)
    p.add_argument("--method", default="render", help=argparse.SUPPRESS)
    p.add_argument("--profile-case", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.case:
        stage, side = args.case.split(":")
        print(json.dumps(run_case(stage, int(side), args)))
        return 0

    sizes = [int(s) for s in names(args.sizes)]
    cases = []
    for stage in names(args.stages):
        limit = args.max_side or MAX_SIDE[stage]
        for method in names(args.methods) if stage == "btfsynth" else ["render"]:
            cases += [(stage, side, method) for side in sizes if side <= limit]
    rows = []
    for stage, side, method in cases:
        row = _worker(stage, side, args, method=method)
        rows.append(row)
        print(
            f"{row['stage']:20s} {side:5d}  {row['time_s']:8.2f} s  {row['time_per_item_s']:8.3f} s/item"
            f"  {row['peak_mib']:8.0f} MiB",
            flush=True,
        )
    exponents = {}
    for stage in dict.fromkeys(r["stage"] for r in rows):
        mine = [r for r in rows if r["stage"] == stage]
        pixels = [r["side"] ** 2 for r in mine]
        exponents[stage] = (
            exponent(pixels, [r["time_s"] for r in mine]),
            exponent(pixels, [r["peak_mib"] for r in mine]),
        )
        print(f"{stage:20s} time ~ pixels^{exponents[stage][0]:.2f}, memory ~ pixels^{exponents[stage][1]:.2f}")
    fields = ["stage", "side", "time_s", "time_per_item_s", "peak_mib", "time_exponent", "memory_exponent"]
    for r in rows:
        r["time_exponent"], r["memory_exponent"] = exponents[r["stage"]]
    write_csv(args.out / "scaling.csv", fields, rows)
    if rows:
        _chart(rows, args.out / "scaling.png", "side", "side (texels or pixels)", exponents)

    counts = [int(c) for c in names(args.configs)]
    config_rows = [_worker("configs", n, args) | {"configs": n} for n in counts]
    for r in config_rows:
        r["stage"] = f"render {CONFIG_SIDE}"
    if config_rows:
        a = exponent(counts, [r["time_s"] for r in config_rows]), exponent(counts, [r["peak_mib"] for r in config_rows])
        for r in config_rows:
            print(f"render {CONFIG_SIDE} x {CONFIG_SIDE}, {r['configs']:5d} configurations  {r['time_s']:8.2f} s")
        print(f"render: time ~ configs^{a[0]:.2f}, memory ~ configs^{a[1]:.2f}")
        write_csv(args.out / "configs.csv", ["configs", "time_s", "peak_mib"], config_rows)
        _chart(config_rows, args.out / "configs.png", "configs", "configurations", {config_rows[0]["stage"]: a})

    if not args.no_profile:
        profile_rows = []
        for stage in names(args.stages):
            for side in [int(s) for s in names(args.profile_sizes)]:
                for method in names(args.methods) if stage == "btfsynth" else ["render"]:
                    r = _worker(stage, side, args, method=method, profile=True)
                    shares = {g: s / max(r["time_s"], 1e-9) for g, s in r["groups"].items()}
                    profile_rows.append({"stage": r["stage"], "side": side, "time_s": r["time_s"], **shares})
                    print(
                        f"profile {r['stage']:20s} {side:5d}: "
                        + ", ".join(f"{g} {100 * v:.0f}%" for g, v in shares.items() if v >= 0.005)
                    )
        groups = [g for g, _, _ in GROUPS] + ["other"]
        write_csv(args.out / "profile.csv", ["stage", "side", "time_s", *groups], profile_rows)
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
