#!/usr/bin/env python
"""Benchmark of the shadow fields (render(shadow_method=...)) and the BTF stage's reuse (issues 18, 20).

Three parts, each in worker processes (peak RSS from /proc VmHWM):

- agreement: the field against the exact march on stones, bumps and cracks at --sizes, under
  lights up to 75 deg and every --view-step-th ubo81 view up to 60 deg: shadow-mask agreement,
  image PSNR (per configuration: median and worst), and the share of pixels still marched
  (cells a shadow edge crosses).
- one light: the 81 ubo81 views under one light at --size, march against field (the field
  made in the call): wall and CPU seconds, median of --repeats.
- stage: synthesize_btf at --size (stones, 24 random samples as bench_fullbtf.py, k = 3,
  batches of 8 of one view) over the whole ubo81 x ubo81 plan begun at --start-view, stopped
  after --stage-targets images: the one-off per job (the model at the samples), the first view (the lights' fields
  made there under "auto") and the steady per image after it, and the whole BTF projected.
  --baseline DIR: a copy of an older btftorch (the folder holding its package) is timed too.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_fields.py
Smoke test:  ... scripts/bench_fields.py --sizes 32 --size 32 --repeats 1 --stage-targets 90
Writes bench_fields.csv / .png in --out (atomically).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

FIELDS = [
    "part",
    "case",
    "size",
    "variant",
    "agreement_pct",
    "worst_agreement_pct",
    "psnr_median_db",
    "psnr_worst_db",
    "marched_pct",
    "wall_s",
    "cpu_s",
    "one_off_s",
    "first_view_s_per_image",
    "steady_s_per_image",
    "steady_cpu_s_per_image",
    "projected_min",
    "peak_rss_mb",
    "note",
]
LIGHTS = [(30.0, 40.0), (45.0, 130.0), (60.0, 220.0), (75.0, 310.0)]


def _setup(path: str | None):
    """Import btftorch (from `path` when given, else this checkout) and the bench helpers."""
    sys.path.insert(0, path or str(ROOT))
    sys.path.insert(1, str(ROOT / "scripts"))


def _peak_mb() -> float:
    from _bench import status_kib

    return (status_kib("VmHWM") or 0) / 1024


def agreement(args) -> list[dict]:
    """Field against march per family and size (one worker)."""
    import torch

    from btftorch import render as R
    from btftorch.datasets import synthetic_truth
    from btftorch.geometry import config_directions, ubo81

    views = ubo81(torch.float32)
    views = views[views[:, 0] <= math.radians(60) + 1e-6][:: args.view_step]
    rows = []
    for family in ("stones", "bumps", "cracks"):
        truth = synthetic_truth(family, (args.size, args.size), seed=0)
        agree, psnrs, marched, shadowed = [], [], [], []
        for theta, phi in LIGHTS:
            lights = torch.deg2rad(torch.tensor([[theta, phi]])).expand(len(views), 2)
            configs = torch.cat((lights, views), 1)
            exact = R.render(truth.height, truth.albedo, configs)
            field = R.render(truth.height, truth.albedo, configs, shadow_method="field")
            agree += (exact.shadow == field.shadow).float().mean((1, 2)).tolist()
            mse = (exact.images - field.images).square().mean((1, 2, 3))
            peak = exact.images.amax((1, 2, 3))
            psnrs += [math.inf if m == 0 else float(10 * torch.log10(p**2 / m)) for m, p in zip(mse, peak)]
            omega_l = config_directions(configs.double())[0].float()
            p = args.size * args.size
            hit = exact.hit.reshape(len(configs), 3, p)
            _, undecided = R._field_shadow(
                R.ShadowFields(truth.height), R.light_keys(configs), omega_l, hit[:, 0], hit[:, 1],
                scale=1, margin=0, bias=R.shadow_bias(), chunk=R.DEFAULT_CHUNK, compiled=False,
            )  # fmt: skip
            marched.append(float(undecided.float().mean()))
            shadowed.append(float(exact.shadow.float().mean()))
        rows.append(
            {
                "part": "agreement",
                "case": family,
                "size": args.size,
                "variant": f"field s={R.FIELD_SUPERSAMPLE}",
                "agreement_pct": 100 * statistics.fmean(agree),
                "worst_agreement_pct": 100 * min(agree),
                "psnr_median_db": statistics.median(psnrs),
                "psnr_worst_db": min(psnrs),
                "marched_pct": 100 * statistics.fmean(marched),
                "note": f"{len(agree)} configurations, {100 * statistics.fmean(shadowed):.1f}% of pixels shadowed",
            }
        )
    return rows


def one_light(args) -> list[dict]:
    """The 81 ubo81 views under one light (60 deg): march and field (one worker per variant)."""
    import torch

    from btftorch import render as R
    from btftorch.datasets import synthetic_truth
    from btftorch.geometry import ubo81

    truth = synthetic_truth("stones", (args.size, args.size), seed=0)
    configs = torch.cat((torch.deg2rad(torch.tensor([[60.0, 220.0]])).expand(81, 2), ubo81(torch.float32)), 1)
    walls, cpus = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        R.render(truth.height, truth.albedo, configs, shadow_method=args.variant)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return [
        {
            "part": "one light",
            "case": "stones, 81 ubo81 views, light (60, 220)",
            "size": args.size,
            "variant": args.variant,
            "wall_s": statistics.median(walls),
            "cpu_s": statistics.median(cpus),
            "peak_rss_mb": _peak_mb(),
            "note": f"median of {args.repeats}; walls {', '.join(f'{w:.2f}' for w in walls)}",
        }
    ]


class _Enough(Exception):
    pass


def stage(args) -> list[dict]:
    """synthesize_btf over the whole ubo81 plan, stopped after --stage-targets images (one worker)."""
    import inspect

    import torch

    from btftorch import btfsynth_methods
    from btftorch.brdf import Brdf
    from btftorch.configsets import parse_configs, sample_configs
    from btftorch.datasets import render_samples, synthetic_truth

    brdf = Brdf(specular=0.15, roughness=0.3)
    truth = synthetic_truth("stones", (args.size, args.size), seed=0, brdf=brdf)
    samples = render_samples(truth, sample_configs("random", 24, seed=0, max_theta_l=75, max_theta_v=60))
    # The whole plan (each light 81 times), begun at --start-view so that the views timed are
    # not only the cheap near-normal ones that open ubo81.
    targets = torch.deg2rad(parse_configs("ubo81")).roll(-81 * args.start_view, 0)
    stamps = []

    def write(index, images):
        stamps.append((int(index[-1]) + 1, time.perf_counter(), time.process_time()))
        if stamps[-1][0] >= args.stage_targets:
            raise _Enough

    options = {}
    if "shadow_method" in inspect.signature(btfsynth_methods.synthesize_btf).parameters:
        options["shadow_method"] = args.variant
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        btfsynth_methods.synthesize_btf(
            targets, samples.images, samples.configs, height=truth.height, albedo=truth.albedo, brdf=brdf,
            method=args.method, rotate=False, k=3, batch=8, write=write, **options,
        )  # fmt: skip
    except _Enough:
        pass
    cpu = time.process_time() - c0
    # The first batch also pays the job's one-off work: its time less a steady batch's.
    made = [n for n, _, _ in stamps]

    def per_image(clock: list[float]) -> tuple[float, float, float]:
        """(one-off, first view, steady): medians over the batches, s per image."""
        each = [(clock[i + 1] - clock[i]) / (made[i] - (made[i - 1] if i else 0)) for i in range(len(made))]
        first_view = [p for n, p in zip(made, each) if 8 < n <= 81]
        steady = [p for n, p in zip(made, each) if n > 88]
        first_s = statistics.median(first_view) if first_view else math.nan
        return (clock[1] - clock[0]) - 8 * first_s, first_s, statistics.median(steady) if steady else math.nan

    times = [t0] + [t for _, t, _ in stamps]
    one_off, first_s, steady_s = per_image(times)
    _, first_cpu, steady_cpu = per_image([c0] + [c for _, _, c in stamps])
    return [
        {
            "part": "stage",
            "case": args.method,
            "size": args.size,
            "variant": args.variant if options else "before",
            "wall_s": times[-1] - t0,
            "cpu_s": cpu,
            "one_off_s": one_off,
            "first_view_s_per_image": first_s,
            "steady_s_per_image": steady_s,
            "projected_min": (one_off + 81 * first_s + (6561 - 81) * steady_s) / 60,
            "peak_rss_mb": _peak_mb(),
            "steady_cpu_s_per_image": steady_cpu,
            "note": f"{made[-1]} images, batch medians; CPU first view {first_cpu:.3f}, over the run "
            f"{cpu / made[-1]:.3f} s per image",
        }
    ]


def _worker_call(args, part: str, **extra) -> list[dict]:
    command = [sys.executable, __file__, "--worker", part, "--size", str(args.size), "--repeats", str(args.repeats)]
    command += ["--view-step", str(args.view_step), "--stage-targets", str(args.stage_targets)]
    command += ["--start-view", str(args.start_view)]
    for key, value in extra.items():
        command += [f"--{key.replace('_', '-')}", str(value)]
    out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    rows = json.loads(out.strip().splitlines()[-1])
    for row in rows:
        print(json.dumps(row), flush=True)
    return rows


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from _bench import save_png

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.4))
    agree = [r for r in rows if r["part"] == "agreement"]
    labels = [f"{r['case']} {r['size']}" for r in agree]
    left.bar(labels, [100 - r["agreement_pct"] for r in agree], color="tab:blue")
    left.set_yscale("log")
    left.set_ylabel("shadow pixels unlike the march, %")
    for i, r in enumerate(agree):
        label = f"{r['psnr_median_db']:.0f} / {r['psnr_worst_db']:.0f} dB"
        left.text(i, 100 - r["agreement_pct"], label, ha="center", va="bottom", fontsize=7)
    left.tick_params(axis="x", rotation=30)
    left.set_title("field vs exact march (labels: image PSNR, median / worst)", fontsize=9)
    timed = [r for r in rows if r["part"] == "stage"]
    names = [f"{r['case']}\n{r['variant']}" for r in timed]
    x = range(len(timed))
    right.bar([i - 0.2 for i in x], [r["steady_s_per_image"] for r in timed], 0.4, color="tab:green", label="wall")
    right.bar([i + 0.2 for i in x], [r["steady_cpu_s_per_image"] for r in timed], 0.4, color="tab:olive", label="CPU")
    right.set_xticks(list(x), names)
    right.set_title("BTF stage, steady s per image (medians of batches)", fontsize=9)
    right.axhline(0.3, color="tab:red", linestyle="--", label="0.3 s target (transfer)")
    right.set_ylabel("s per 256 x 256 image")
    right.legend(fontsize=8)
    right.tick_params(axis="x", labelsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_png(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="128,256", help="agreement sizes")
    parser.add_argument("--size", type=int, default=256, help="one light and stage size")
    parser.add_argument("--view-step", type=int, default=4, help="every n-th ubo81 view up to 60 deg")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stage-targets", type=int, default=176)
    parser.add_argument("--start-view", type=int, default=40, help="the ubo81 view the stage's plan begins at")
    parser.add_argument("--methods", default="render,transfer,residual")
    parser.add_argument("--baseline", help="folder holding an older btftorch package, timed as 'before'")
    parser.add_argument("--parts", default="agreement,one_light,stage")
    parser.add_argument("--out", default=str(ROOT / "docs" / "benchmarks" / "bench_fields"))
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--variant", default="auto", help=argparse.SUPPRESS)
    parser.add_argument("--method", default="transfer", help=argparse.SUPPRESS)
    parser.add_argument("--path", help=argparse.SUPPRESS)
    args = parser.parse_args()
    _setup(args.path)
    if args.worker:
        print(json.dumps({"agreement": agreement, "one_light": one_light, "stage": stage}[args.worker](args)))
        return
    from _bench import names, write_csv

    from btftorch.runs import cpu_name

    parts, rows, load = names(args.parts), [], os.getloadavg()[0]
    if "agreement" in parts:
        for size in names(args.sizes):
            rows += _worker_call(argparse.Namespace(**{**vars(args), "size": int(size)}), "agreement")
    if "one_light" in parts:
        for variant in ("march", "field"):
            rows += _worker_call(args, "one_light", variant=variant)
    if "stage" in parts:
        for method in names(args.methods):
            if args.baseline:
                rows += _worker_call(args, "stage", method=method, path=args.baseline)
            for variant in ("march", "auto"):
                rows += _worker_call(args, "stage", method=method, variant=variant)
    out = Path(args.out)
    write_csv(out / "bench_fields.csv", FIELDS, rows)
    title = f"shadow fields and the BTF stage's reuse; {cpu_name()}, shared machine (load {load:.1f} at start)"
    plot(rows, out / "bench_fields.png", title)


if __name__ == "__main__":
    main()
