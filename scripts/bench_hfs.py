#!/usr/bin/env python
"""Benchmark of height from shading (btftorch/hfs.py): accuracy and speed against the baseline.

The issue's figures, on synthetic ground truth (procedural height, per-feature RGB albedo,
fixed view theta_v = 0, lights uniform on a cap of the hemisphere, deterministic seeds):

* accuracy (--part accuracy): for every family x case, the baseline (least-squares
  photometric stereo + Frankot-Chellappa, photometric.baseline) and hfs_solver.solve with the default
  HfsOptions, each timed, at --size from --images input images. Figures: mean and median
  angular error of the normals (degrees; normals of both heights by the renderer's central
  differences, every pixel), height RMSE (texels, each map's mean removed), and the
  relighting error: the recovered height + albedo rendered with the recovered BRDF (Lambert
  for the baseline, the fitted lobe for hfs; cast shadows on) under --heldout other random
  lights from the case's cap, against the ground truth rendered with the *true* BRDF under
  those lights (noise-free), as PSNR in dB (peak 1 = a white Lambertian texel facing the light).
  For the glossy case the CSV also holds the PSNR against the truth's diffuse part alone
  (psnr_heldout_diffuse_db). Cases:
    gentle   Lambert, theta_l <= 45
    grazing  Lambert, theta_l <= 75 (deep cast shadows)
    glossy   theta_l <= 60, Brdf(specular=0.4, roughness=0.25)
    noise    gentle + Gaussian noise sigma 0.02 on the inputs
  Targets: HFS mean normal error at most 0.70 x the baseline's (30% lower) on grazing and
  glossy, at most 1.05 x on gentle (no worse by more than 5%); none on noise. A case passes
  when every family passes.
* speed (--part speed): on one family and case (default stones, grazing), one factor varied
  at a time around the default (HfsOptions(), --images inputs): the L-BFGS iteration budget
  max_iter, the pyramid depth levels, and the number of input images (each count draws its
  own lights with the same seed, so the default count is the accuracy part's light set).
  Time of hfs_solver.solve against mean normal error; the baseline at every image count too.
  Target: --size 256 from 8 images in under 10 s.

Times are wall-clock seconds of one call (median of --repeats) in this process, after an
untimed warm-up solve on a small map; the baseline time is photometric.baseline alone (hfs_solver.solve
runs its own baseline as a start, inside its time).

* stability (--part stability): on --stability-family at --stability-size, one factor varied
  at a time around the gentle case (8 images, theta_l <= 45, Lambert, no noise): input noise
  sigma, specular strength (roughness 0.25, theta_l <= 60), the light cap theta_l max, the
  number of images (2 to 16; 2 must be refused with a clear error), light-direction
  calibration error (each light given to the solvers rotated by that angle about a random
  axis perpendicular to it; the images are rendered with the true lights), and albedo
  contrast (per-feature albedo scaled about its mean). Mean normal error and held-out PSNR of
  hfs and the baseline per value; a point that raises anything but the documented refusal,
  or returns NaN/Inf, counts as a failure of the sweep.

Outputs in --out: bench_hfs_accuracy.csv / .png (mean normal error per family and case),
bench_hfs_speed.csv / .png (time against mean normal error) and bench_hfs_stability.csv /
.png (one panel per factor), written atomically.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_hfs.py
Smoke test:  ... scripts/bench_hfs.py --quick [--part accuracy|speed|all]
"""

from __future__ import annotations

import os

# torch's OpenMP threads spin while idle unless told otherwise, which on a 2-core machine
# slows everything down many times over (set before torch is imported).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import logging
import math
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from _bench import ints, names, save_png, write_csv  # noqa: E402

from btftorch import hfs, hfs_model, hfs_solver, photometric  # noqa: E402
from btftorch.brdf import Brdf  # noqa: E402
from btftorch.configsets import perturb_lights, random_configs  # noqa: E402
from btftorch.datasets import synthetic_truth  # noqa: E402
from btftorch.errors import BtfInputError  # noqa: E402
from btftorch.metrics import height_rmse, normal_error_stats, normals_from_height, psnr  # noqa: E402
from btftorch.procedural import FAMILIES, add_noise  # noqa: E402
from btftorch.render import render  # noqa: E402
from btftorch.runs import cpu_name  # noqa: E402

#: The synthetic cases: light cap (degrees), BRDF of the truth, input noise.
CASES = {
    "gentle": dict(max_theta_l=45.0, specular=0.0, roughness=0.3, noise=0.0),
    "grazing": dict(max_theta_l=75.0, specular=0.0, roughness=0.3, noise=0.0),
    "glossy": dict(max_theta_l=60.0, specular=0.4, roughness=0.25, noise=0.0),
    "noise": dict(max_theta_l=45.0, specular=0.0, roughness=0.3, noise=0.02),
}
LIGHT_SEED, HELDOUT_SEED, NOISE_SEED = 1, 2, 3  # offsets added to --seed

ACC_FIELDS = [
    "family",
    "case",
    "method",
    "size",
    "images",
    "heldout",
    "max_theta_l",
    "specular",
    "roughness",
    "noise",
    "time_s",
    "normal_mean_deg",
    "normal_median_deg",
    "height_rmse",
    "psnr_heldout_db",
    "psnr_heldout_diffuse_db",
    "ratio_mean_vs_baseline",
    "target_ratio",
    "target_met",
    "baseline_at_floor",
    "iterations",
    "outlier_fraction",
    "fitted_specular",
    "fitted_roughness",
    "warnings",
    "seed",
    "threads",
    "torch_version",
]
SPEED_FIELDS = [
    "factor",
    "value",
    "is_default",
    "method",
    "family",
    "case",
    "size",
    "images",
    "max_iter",
    "levels",
    "time_s",
    "time_all_s",
    "normal_mean_deg",
    "normal_median_deg",
    "height_rmse",
    "iterations",
    "error",
    "warnings",
    "seed",
    "threads",
    "torch_version",
]


# ----------------------------------------------------------------------------- helpers


def timed(fn, repeats: int):
    """(last result, median seconds, all seconds) of `repeats` calls of fn()."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times), times


# ----------------------------------------------------------------------------- data


class Scene:
    """Ground truth of one family at one size; input and held-out images per case, cached."""

    def __init__(self, family: str, size: int, seed: int, albedo: str):
        self.family, self.size, self.seed = family, size, seed
        self.truth = synthetic_truth(family, (size, size), seed=seed, albedo=albedo)
        self.normals = normals_from_height(self.truth.height)
        self._cache: dict = {}

    def brdf(self, case: str) -> Brdf:
        c = CASES[case]
        return Brdf(specular=c["specular"], roughness=c["roughness"])

    def configs(self, case: str, count: int, seed: int) -> torch.Tensor:
        """(count, 4) radians float32, fixed view, lights uniform on the case's cap."""
        deg = random_configs(count, seed=seed, max_theta_l=CASES[case]["max_theta_l"], fixed_view=True)
        return torch.deg2rad(deg).to(torch.float32)

    def inputs(self, case: str, count: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Input images (count, 3, H, W) and configs (count, 4) of a case."""
        key = ("in", case, count)
        if key not in self._cache:
            cfg = self.configs(case, count, self.seed + LIGHT_SEED)
            images = render(self.truth.height, self.truth.albedo, cfg, brdf=self.brdf(case)).images
            if CASES[case]["noise"] > 0:
                images = add_noise(images, sigma=CASES[case]["noise"], seed=self.seed + NOISE_SEED)
            self._cache[key] = (images, cfg)
        return self._cache[key]

    def heldout(self, case: str, count: int):
        """Held-out configs and the truth's noise-free images: true BRDF, and diffuse part alone."""
        key = ("held", case, count)
        if key not in self._cache:
            cfg = self.configs(case, count, self.seed + HELDOUT_SEED)
            ref = render(self.truth.height, self.truth.albedo, cfg, brdf=self.brdf(case)).images
            diffuse = ref if CASES[case]["specular"] == 0 else render(self.truth.height, self.truth.albedo, cfg).images
            self._cache[key] = (cfg, ref, diffuse)
        return self._cache[key]


def shape_metrics(scene: Scene, height: torch.Tensor) -> dict:
    st = normal_error_stats(normals_from_height(height), scene.normals)
    return {**st, "height_rmse": height_rmse(height, scene.truth.height)}


def relight_metrics(scene: Scene, case: str, n_held: int, height, albedo, brdf: Brdf = Brdf()) -> dict:
    cfg, ref, diffuse = scene.heldout(case, n_held)
    albedo = torch.nan_to_num(albedo).clamp_min(0)
    pred = render(torch.nan_to_num(height), albedo, cfg, brdf=brdf).images  # cast shadows on
    out = {"psnr_heldout_db": psnr(pred.clamp(0, 1), ref.clamp(0, 1))}
    out["psnr_heldout_diffuse_db"] = (
        out["psnr_heldout_db"] if diffuse is ref else psnr(pred.clamp(0, 1), diffuse.clamp(0, 1))
    )
    return out


def warm_up() -> None:
    """An untimed small solve: lazy initialisation of torch ops is not billed to the first row."""
    s = Scene("bumps", 32, 0, "uniform")
    images, cfg = s.inputs("gentle", 4)
    photometric.baseline(images, cfg)
    hfs_solver.solve(images, cfg, opts=hfs.HfsOptions(max_iter=3, stages=1))


# ----------------------------------------------------------------------------- accuracy


def case_target(case: str, args) -> float | None:
    """Largest allowed HFS / baseline ratio of mean normal error, or None (no target)."""
    if case in ("grazing", "glossy"):
        return 1.0 - args.target_reduction
    if case == "gentle":
        return 1.0 + args.easy_slack
    return None


def run_accuracy(args, common: dict) -> tuple[list[dict], list[str]]:
    rows: list[dict] = []
    print(
        f"\n== accuracy: {args.size}x{args.size}, {args.images} input images (fixed view), "
        f"{args.heldout} held-out lights; families {','.join(args.families)}; cases {','.join(args.cases)}"
    )
    print(
        "   relighting PSNR: recovered height + albedo rendered with the recovered BRDF (the baseline: "
        "Lambert; hfs: its fitted lobe), cast shadows on, vs the ground truth rendered with the true BRDF "
        "(noise-free) under the held-out lights",
        flush=True,
    )
    for fam in args.families:
        scene = Scene(fam, args.size, args.seed, args.albedo)
        for case in args.cases:
            t0 = time.perf_counter()
            images, cfg = scene.inputs(case, args.images)
            c = CASES[case]
            meta = dict(
                common,
                family=fam,
                case=case,
                size=args.size,
                images=args.images,
                heldout=args.heldout,
                max_theta_l=c["max_theta_l"],
                specular=c["specular"],
                roughness=c["roughness"],
                noise=c["noise"],
            )
            (zb, rhob), tb, _ = timed(lambda: photometric.baseline(images, cfg), args.repeats)
            res, ts, _ = timed(lambda: hfs_solver.solve(images, cfg, opts=args.opts), args.repeats)
            base = dict(
                meta,
                method="baseline",
                time_s=tb,
                **shape_metrics(scene, zb),
                **relight_metrics(scene, case, args.heldout, zb, rhob),
                iterations="",
                outlier_fraction="",
                warnings="",
            )
            ratio = shape_metrics(scene, res.height)["normal_mean_deg"] / base["normal_mean_deg"]
            target = case_target(case, args)
            ours = dict(
                meta,
                method="hfs",
                time_s=ts,
                **shape_metrics(scene, res.height),
                **relight_metrics(scene, case, args.heldout, res.height, res.albedo, res.brdf),
                fitted_specular=res.brdf.specular,
                fitted_roughness=res.brdf.roughness,
                ratio_mean_vs_baseline=ratio,
                target_ratio=target if target is not None else "",
                target_met="" if target is None else ratio <= target,
                baseline_at_floor=base["normal_mean_deg"] < args.error_floor,
                iterations=len(res.energy),
                outlier_fraction=(res.classes != hfs_model.NORMAL).float().mean().item(),
                warnings=" | ".join(res.warnings),
            )
            rows += [base, ours]
            verdict = "-" if target is None else ("PASS" if ratio <= target else "FAIL")
            if ours["baseline_at_floor"]:
                verdict += "*"
            print(
                f"[{fam}/{case}] baseline {base['normal_mean_deg']:6.2f} deg {tb:6.2f} s | hfs "
                f"{ours['normal_mean_deg']:6.2f} deg {ts:6.2f} s ({ours['iterations']} it) | ratio "
                f"{ratio:5.3f} {verdict}{'  [' + str(len(res.warnings)) + ' warning(s)]' if res.warnings else ''}"
                f"  ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )

    hdr = (
        f"{'family':<8} {'case':<8} {'method':<8} {'mean°':>7} {'median°':>8} {'h RMSE':>7} "
        f"{'PSNR dB':>8} {'time s':>8} {'iter':>5} {'outl%':>6} {'ratio':>6} {'target':>7}"
    )
    print()
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        hf = r["method"] == "hfs"
        ratio = f"{r['ratio_mean_vs_baseline']:.3f}" if hf else ""
        tgt = ("-" if r["target_met"] == "" else ("PASS" if r["target_met"] else "FAIL")) if hf else ""
        tgt += "*" if hf and r["baseline_at_floor"] else ""
        outl = f"{100 * r['outlier_fraction']:.1f}" if hf else ""
        print(
            f"{r['family']:<8} {r['case']:<8} {r['method']:<8} {r['normal_mean_deg']:7.3f} "
            f"{r['normal_median_deg']:8.3f} {r['height_rmse']:7.3f} {r['psnr_heldout_db']:8.2f} "
            f"{r['time_s']:8.3f} {str(r['iterations']):>5} {outl:>6} {ratio:>6} {tgt:>7}"
        )
    if any(r.get("baseline_at_floor") for r in rows):
        print(
            f"* the baseline's mean normal error is below {args.error_floor:g} deg: both are at the floor "
            "and the ratio says little (the verdict is kept as measured)"
        )

    summaries = []
    for case in args.cases:
        hf = [r for r in rows if r["case"] == case and r["method"] == "hfs"]
        bl = [r for r in rows if r["case"] == case and r["method"] == "baseline"]
        ratios = [r["ratio_mean_vs_baseline"] for r in hf]
        pooled = statistics.fmean(r["normal_mean_deg"] for r in hf) / statistics.fmean(r["normal_mean_deg"] for r in bl)
        target = case_target(case, args)
        worst = max(hf, key=lambda r: r["ratio_mean_vs_baseline"])
        line = (
            f"accuracy {case}: HFS/baseline mean normal error {min(ratios):.3f}..{max(ratios):.3f} over "
            f"{len(hf)} families (pooled {pooled:.3f}; worst {worst['family']})"
        )
        if target is None:
            line += "; no target"
        else:
            n_ok = sum(r["target_met"] for r in hf)
            line += f"; target <= {target:.2f}: {'PASS' if n_ok == len(hf) else 'FAIL'} ({n_ok}/{len(hf)} families)"
            floor = [r["family"] for r in hf if r["baseline_at_floor"] and not r["target_met"]]
            if floor:
                line += f" [missed where the baseline is below {args.error_floor:g} deg: {','.join(floor)}]"
        summaries.append(line)
    ts = [r["time_s"] for r in rows if r["method"] == "hfs"]
    summaries.append(_time_line("accuracy", args, statistics.median(ts), max(ts)))
    return rows, summaries


def _time_line(part: str, args, median_s: float, max_s: float, images: int | None = None) -> str:
    images = args.images if images is None else images
    line = (
        f"{part} time of hfs_solver.solve ({args.size}x{args.size}, {images} images): median {median_s:.2f} s, "
        f"max {max_s:.2f} s"
    )
    if args.size == 256 and images == 8:
        return line + f"; target < {args.target_time:g} s: {'PASS' if max_s < args.target_time else 'FAIL'}"
    return line + f" (the {args.target_time:g} s target is for 256x256 from 8 images: not evaluated)"


def write_accuracy_chart(path: Path, rows: list[dict], args, info: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = args.cases
    fams = args.families
    fig, axes = plt.subplots(1, len(cases), figsize=(3.2 + 2.6 * len(cases), 4.6), squeeze=False)
    for ax, case in zip(axes[0], cases):
        xs = range(len(fams))
        get = {(r["family"], r["method"]): r for r in rows if r["case"] == case}
        bl = [get[(f, "baseline")]["normal_mean_deg"] for f in fams]
        hf = [get[(f, "hfs")]["normal_mean_deg"] for f in fams]
        ax.bar([x - 0.2 for x in xs], bl, 0.4, color="0.6", label="baseline (LS PS + Frankot-Chellappa)")
        bars = ax.bar([x + 0.2 for x in xs], hf, 0.4, color="C0", label="hfs_solver.solve (default options)")
        target = case_target(case, args)
        for f, b in zip(fams, bars):
            r = get[(f, "hfs")]
            ok = target is None or r["target_met"]
            mark = "*" if r["baseline_at_floor"] else ""
            ax.annotate(
                f"{r['ratio_mean_vs_baseline']:.2f}{mark}",
                (b.get_x() + b.get_width() / 2, b.get_height()),
                textcoords="offset points",
                xytext=(0, 2),
                ha="center",
                fontsize=8,
                color="k" if ok else "C3",
            )
        ax.set_xticks(list(xs))
        ax.set_xticklabels(fams, rotation=30, fontsize=8)
        c = CASES[case]
        sub = f"theta_l <= {c['max_theta_l']:g}"
        if c["specular"]:
            sub += f", spec {c['specular']:g} rough {c['roughness']:g}"
        if c["noise"]:
            sub += f", noise {c['noise']:g}"
        ax.set_title(f"{case} ({sub})\ntarget ratio {'none' if target is None else f'<= {target:.2f}'}", fontsize=9)
        ax.set_ylabel("mean normal error (deg)")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="upper left")
    fig.suptitle(
        info + f"\nnumbers: HFS / baseline mean normal error (red: target missed; *: baseline "
        f"below {args.error_floor:g} deg)",
        fontsize=8,
    )
    fig.tight_layout()
    save_png(fig, path, dpi=120)


# ----------------------------------------------------------------------------- speed


def run_speed(args, common: dict) -> tuple[list[dict], list[str]]:
    fam, case = args.speed_family, args.speed_case
    d = args.opts
    print(
        f"\n== speed: {fam}/{case}, {args.size}x{args.size}; default max_iter {d.max_iter}, levels "
        f"{d.levels}, {args.images} images; max_iter {args.max_iters}, levels {args.levels}, "
        f"images {args.image_counts}",
        flush=True,
    )
    scene = Scene(fam, args.size, args.seed, args.albedo)
    meta = dict(common, family=fam, case=case, size=args.size)
    points = [("default", "", d, args.images)]
    points += [("max_iter", v, replace(d, max_iter=v), args.images) for v in args.max_iters if v != d.max_iter]
    points += [("levels", v, replace(d, levels=v), args.images) for v in args.levels if v != d.levels]
    points += [("images", v, d, v) for v in args.image_counts if v != args.images]
    rows: list[dict] = []
    for factor, value, opts, count in points:
        images, cfg = scene.inputs(case, count)
        row = dict(
            meta,
            factor=factor,
            value=value,
            is_default=factor == "default",
            method="hfs",
            images=count,
            max_iter=opts.max_iter,
            levels=opts.levels,
            error="",
            warnings="",
        )
        try:
            res, t, ts = timed(lambda: hfs_solver.solve(images, cfg, opts=opts), args.repeats)
            row.update(
                time_s=t,
                time_all_s=" ".join(f"{x:.3f}" for x in ts),
                iterations=len(res.energy),
                warnings=" | ".join(res.warnings),
                **shape_metrics(scene, res.height),
            )
        except BtfInputError as err:
            row.update(
                time_s=math.nan,
                normal_mean_deg=math.nan,
                normal_median_deg=math.nan,
                height_rmse=math.nan,
                error=str(err),
            )
        rows.append(row)
        label = "default" if factor == "default" else f"{factor}={value}"
        print(
            f"[speed] hfs {label:<12} {row['time_s']:7.2f} s  mean {row['normal_mean_deg']:6.3f} deg  "
            f"median {row['normal_median_deg']:6.3f} deg  {row.get('iterations', '')} it"
            f"{'  ERROR ' + row['error'] if row['error'] else ''}",
            flush=True,
        )
    for count in sorted(set(args.image_counts) | {args.images}):
        images, cfg = scene.inputs(case, count)
        row = dict(
            meta,
            factor="baseline",
            value=count,
            is_default=count == args.images,
            method="baseline",
            images=count,
            max_iter="",
            levels="",
            error="",
            warnings="",
            iterations="",
        )
        try:
            (z, _), t, ts = timed(lambda: photometric.baseline(images, cfg), args.repeats)
            row.update(time_s=t, time_all_s=" ".join(f"{x:.4f}" for x in ts), **shape_metrics(scene, z))
        except BtfInputError as err:
            row.update(
                time_s=math.nan,
                normal_mean_deg=math.nan,
                normal_median_deg=math.nan,
                height_rmse=math.nan,
                error=str(err),
            )
        rows.append(row)
        print(
            f"[speed] baseline images={count:<3} {row['time_s']:7.3f} s  mean {row['normal_mean_deg']:6.3f} deg"
            f"{'  ERROR ' + row['error'] if row['error'] else ''}",
            flush=True,
        )

    hdr = (
        f"{'method':<8} {'factor':<9} {'value':>5} {'images':>6} {'max_iter':>8} {'levels':>6} "
        f"{'time s':>8} {'mean°':>7} {'median°':>8} {'h RMSE':>7} {'iter':>5}"
    )
    print()
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(
            f"{r['method']:<8} {r['factor']:<9} {str(r['value']):>5} {r['images']:>6} {str(r['max_iter']):>8} "
            f"{str(r['levels']):>6} {r['time_s']:8.3f} {r['normal_mean_deg']:7.3f} "
            f"{r['normal_median_deg']:8.3f} {r['height_rmse']:7.3f} {str(r['iterations']):>5}"
        )

    default = rows[0]
    base = next(r for r in rows if r["method"] == "baseline" and r["is_default"])
    ok = [r for r in rows if r["method"] == "hfs" and not r["error"]]
    best = min(ok, key=lambda r: r["normal_mean_deg"]) if ok else default
    fastest_better = sorted(
        (r for r in ok if r["normal_mean_deg"] < base["normal_mean_deg"]), key=lambda r: r["time_s"]
    )
    summaries = [
        f"speed {fam}/{case}: default hfs {default['time_s']:.2f} s, {default['normal_mean_deg']:.3f} deg; "
        f"baseline {base['time_s']:.3f} s, {base['normal_mean_deg']:.3f} deg; most accurate hfs point "
        f"{_point(best)} "
        f"{best['normal_mean_deg']:.3f} deg in {best['time_s']:.2f} s; "
        + (
            f"fastest hfs point below the baseline's error: {_point(fastest_better[0])} "
            f"{fastest_better[0]['time_s']:.2f} s"
            if fastest_better
            else "no hfs point beats the baseline's error"
        ),
        _time_line("speed", args, default["time_s"], default["time_s"]),
    ]
    return rows, summaries


def _point(row: dict) -> str:
    return "default" if row["factor"] == "default" else f"{row['factor']}={row['value']}"


def write_speed_chart(path: Path, rows: list[dict], args, info: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    default = rows[0]
    styles = {
        "max_iter": ("o-", "C0", "L-BFGS max_iter"),
        "levels": ("s-", "C1", "pyramid levels"),
        "images": ("^-", "C2", "input images"),
    }
    key = {"max_iter": "max_iter", "levels": "levels", "images": "images"}
    for factor, (fmt, color, label) in styles.items():
        pts = [
            r
            for r in rows
            if r["method"] == "hfs" and (r["factor"] == factor or r["factor"] == "default") and not r["error"]
        ]
        pts.sort(key=lambda r: r[key[factor]])
        if len(pts) < 2:
            continue
        xs = [r["time_s"] for r in pts]
        ys = [r["normal_mean_deg"] for r in pts]
        ax.plot(xs, ys, fmt, color=color, label=f"hfs: {label}")
        for r, x, y in zip(pts, xs, ys):
            ax.annotate(f"{r[key[factor]]}", (x, y), textcoords="offset points", xytext=(5, 4), fontsize=8, color=color)
    ax.plot(
        [default["time_s"]],
        [default["normal_mean_deg"]],
        "*",
        color="k",
        markersize=15,
        label=f"hfs default (max_iter {default['max_iter']}, levels {default['levels']}, {default['images']} images)",
        zorder=5,
    )
    bl = [r for r in rows if r["method"] == "baseline" and not r["error"]]
    if bl:
        ax.plot(
            [r["time_s"] for r in bl],
            [r["normal_mean_deg"] for r in bl],
            "x",
            color="C3",
            markersize=8,
            label="baseline (images annotated)",
        )
        for r in bl:
            ax.annotate(
                f"{r['images']}",
                (r["time_s"], r["normal_mean_deg"]),
                textcoords="offset points",
                xytext=(5, -10),
                fontsize=8,
                color="C3",
            )
        bd = [r for r in bl if r["is_default"]]
        if bd:
            ax.plot(
                [bd[0]["time_s"]],
                [bd[0]["normal_mean_deg"]],
                "X",
                color="C3",
                markersize=13,
                markeredgecolor="k",
                label=f"baseline, {bd[0]['images']} images",
            )
    ax.axvline(
        args.target_time, color="gray", ls="--", lw=1, label=f"target {args.target_time:g} s (256x256, 8 images)"
    )
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import FormatStrFormatter

    ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.set_xlabel("wall time of one call (s, log)")
    ax.set_ylabel("mean normal error (deg, log)")
    ax.set_title(info, fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_png(fig, path, dpi=120)


# ----------------------------------------------------------------------------- stability

STABILITY = {
    "noise": [0.0, 0.01, 0.02, 0.05, 0.1],
    "specular": [0.0, 0.1, 0.2, 0.4, 0.8],
    "max_theta_l": [30.0, 45.0, 60.0, 75.0, 85.0],
    "images": [2, 3, 4, 6, 8, 12, 16],
    "calibration_deg": [0.0, 1.0, 2.0, 3.0, 5.0],
    "albedo_contrast": [0.0, 0.5, 1.0, 1.5],
}
STAB_FIELDS = [
    "factor",
    "value",
    "method",
    "family",
    "size",
    "images",
    "normal_mean_deg",
    "normal_median_deg",
    "height_rmse",
    "psnr_heldout_db",
    "time_s",
    "finite",
    "error",
    "warnings",
    "seed",
    "threads",
    "torch_version",
]


def _stability_case(factor: str, value: float, images: int) -> tuple[dict, int, float, float]:
    """(case parameters, image count, calibration error deg, albedo contrast) of one sweep point."""
    case, count, calib, contrast = dict(CASES["gentle"]), images, 0.0, 1.0
    if factor == "noise":
        case["noise"] = value
    elif factor == "specular":
        case.update(specular=value, roughness=0.25, max_theta_l=60.0)
    elif factor == "max_theta_l":
        case["max_theta_l"] = value
    elif factor == "images":
        count = int(value)
    elif factor == "calibration_deg":
        calib = value
    else:
        contrast = value
    return case, count, calib, contrast


def run_stability(args, common: dict) -> tuple[list[dict], list[str]]:
    fam, size = args.stability_family, args.stability_size
    scene = Scene(fam, size, args.seed, args.albedo)
    truth = scene.truth
    mean_albedo = truth.albedo.mean((1, 2), keepdim=True)
    print(f"\n== stability: {fam} {size}x{size}, one factor at a time around gentle/{args.images} images", flush=True)
    rows: list[dict] = []
    for factor, values in STABILITY.items():
        for value in values:
            case, count, calib, contrast = _stability_case(factor, value, args.images)
            albedo = (mean_albedo + contrast * (truth.albedo - mean_albedo)).clamp(0.02, 1.0)
            brdf = Brdf(specular=case["specular"], roughness=case["roughness"])
            cfg = torch.deg2rad(
                random_configs(count, seed=args.seed + LIGHT_SEED, max_theta_l=case["max_theta_l"], fixed_view=True)
            ).float()
            images = render(truth.height, albedo, cfg, brdf=brdf).images
            if case["noise"] > 0:
                images = add_noise(images, sigma=case["noise"], seed=args.seed + NOISE_SEED)
            held = torch.deg2rad(
                random_configs(
                    args.heldout, seed=args.seed + HELDOUT_SEED, max_theta_l=case["max_theta_l"], fixed_view=True
                )
            ).float()
            ref = render(truth.height, albedo, held, brdf=brdf).images
            given = perturb_lights(cfg, calib, seed=args.seed + 4)
            for method in ("baseline", "hfs"):
                row = dict(
                    common,
                    factor=factor,
                    value=value,
                    method=method,
                    family=fam,
                    size=size,
                    images=count,
                    error="",
                    warnings="",
                    finite=True,
                )
                t0 = time.perf_counter()
                try:
                    if method == "baseline":
                        (z, rho), fitted = photometric.baseline(images, given), Brdf()
                    else:
                        res = hfs_solver.solve(images, given, opts=args.opts)
                        z, rho, fitted = res.height, res.albedo, res.brdf
                        row["warnings"] = " | ".join(res.warnings)
                except BtfInputError as exc:
                    row.update(error=str(exc), time_s=time.perf_counter() - t0)
                    rows.append(row)
                    print(f"[{factor}={value:g}] {method}: refused: {exc}", flush=True)
                    continue
                row["time_s"] = time.perf_counter() - t0
                row["finite"] = bool(torch.isfinite(z).all() and torch.isfinite(rho).all())
                row.update(shape_metrics(scene, torch.nan_to_num(z)))
                pred = render(torch.nan_to_num(z), torch.nan_to_num(rho).clamp_min(0), held, brdf=fitted).images
                row["psnr_heldout_db"] = psnr(pred.clamp(0, 1), ref.clamp(0, 1))
                rows.append(row)
                print(
                    f"[{factor}={value:g}] {method}: {row['normal_mean_deg']:.3f} deg, "
                    f"{row['psnr_heldout_db']:.2f} dB, {row['time_s']:.2f} s",
                    flush=True,
                )
    # Anything but BtfInputError (a clear refusal) propagates and stops the sweep: a crash.
    refused = [f"{r['factor']}={r['value']:g} {r['method']}" for r in rows if r["error"]]
    bad = [r for r in rows if not r["finite"]]
    summary = [
        f"stability: {len(rows)} solves over {len(STABILITY)} factors; crashes 0; non-finite results "
        f"{len(bad)}; clear refusals {len(refused)} ({', '.join(refused) or 'none'})"
    ]
    for factor in STABILITY:
        for method in ("baseline", "hfs"):
            pts = [r for r in rows if r["factor"] == factor and r["method"] == method and not r["error"]]
            summary.append(
                f"  {factor:<16} {method:<8} mean normal error (deg): "
                + ", ".join(f"{r['value']:g}: {r['normal_mean_deg']:.2f}" for r in pts)
            )
    return rows, summary


def write_stability_chart(path: Path, rows: list[dict], info: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5))
    for ax, factor in zip(axes.flat, STABILITY):
        for method, color in (("baseline", "C3"), ("hfs", "C0")):
            pts = [r for r in rows if r["factor"] == factor and r["method"] == method and not r["error"]]
            ax.plot([r["value"] for r in pts], [r["normal_mean_deg"] for r in pts], "o-", color=color, label=method)
        for v in sorted({r["value"] for r in rows if r["factor"] == factor and r["error"]}):
            ax.axvline(v, color="gray", ls=":", lw=1)
            ax.annotate("refused", (v, 0.5), xycoords=("data", "axes fraction"), rotation=90, fontsize=7, color="gray")
        ax.set_xlabel(factor)
        ax.set_ylabel("mean normal error (deg)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(info, fontsize=8)
    fig.tight_layout()
    save_png(fig, path, dpi=120)


# ----------------------------------------------------------------------------- main


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--part", choices=("accuracy", "speed", "stability", "all"), default="all")
    p.add_argument("--size", type=int, default=256, help="height map H = W (texels)")
    p.add_argument("--images", type=int, default=8, help="input images (the default count)")
    p.add_argument("--heldout", type=int, default=16, help="held-out lights for the relighting PSNR")
    p.add_argument("--families", default="bumps,stones,weave,grooves,cracks", help="procedural height families")
    p.add_argument("--cases", default="gentle,grazing,glossy,noise", help=f"cases: {','.join(CASES)}")
    p.add_argument("--albedo", default="per_feature", help="make_albedo kind")
    p.add_argument(
        "--seed", type=int, default=0, help="height/albedo seed; lights seed+1, held-out seed+2, noise seed+3"
    )
    p.add_argument("--speed-family", default="stones")
    p.add_argument("--stability-family", default="stones")
    p.add_argument("--stability-size", type=int, default=128, help="stability: height map H = W (texels)")
    p.add_argument("--speed-case", default="grazing")
    p.add_argument("--max-iters", default="5,10,20,40,80", help="speed: L-BFGS max_iter values")
    p.add_argument("--levels", default="1,2,3", help="speed: pyramid depths")
    p.add_argument("--image-counts", default="3,4,8,16", help="speed: input image counts")
    p.add_argument("--repeats", type=int, default=1, help="timed calls per point (median reported)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument(
        "--target-reduction",
        type=float,
        default=0.30,
        help="grazing/glossy: required relative reduction of the mean normal error",
    )
    p.add_argument("--easy-slack", type=float, default=0.05, help="gentle: allowed relative increase")
    p.add_argument(
        "--error-floor",
        type=float,
        default=0.1,
        help="deg: a baseline mean normal error below this is flagged (ratio not meaningful)",
    )
    p.add_argument("--target-time", type=float, default=10.0, help="seconds, 256x256 from 8 images")
    p.add_argument("--out", default="outputs/bench_hfs", help="folder for CSV and PNG")
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: size 64, families bumps,stones, cases gentle,grazing, max_iters "
        "10,40, levels 1,2, image counts 3,8",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.size, args.families, args.cases = 64, "bumps,stones", "gentle,grazing"
        args.max_iters, args.levels, args.image_counts = "10,40", "1,2", "3,8"
        args.stability_size = 32
    args.families = names(args.families)
    args.cases = names(args.cases)
    args.max_iters, args.levels, args.image_counts = ints(args.max_iters), ints(args.levels), ints(args.image_counts)
    for f in args.families + [args.speed_family]:
        if f not in FAMILIES:
            p.error(f"unknown family {f!r}; known: {', '.join(FAMILIES)}")
    for c in args.cases + [args.speed_case]:
        if c not in CASES:
            p.error(f"unknown case {c!r}; known: {', '.join(CASES)}")
    if args.size < 16 or args.images < 3 or args.heldout < 1 or args.repeats < 1:
        p.error("--size >= 16, --images >= 3, --heldout >= 1, --repeats >= 1")
    if min(args.max_iters + args.levels) < 1 or min(args.image_counts) < 3:
        p.error("max_iter and levels must be >= 1, image counts >= 3")
    args.opts = hfs.HfsOptions()
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    logging.getLogger("btftorch.hfs").setLevel(logging.ERROR)  # warnings go to the CSV instead
    out_dir = Path(args.out)
    if not out_dir.is_absolute():
        out_dir = Path.cwd() / out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    ver = torch.__version__
    threads = torch.get_num_threads()
    common = dict(seed=args.seed, threads=threads, torch_version=ver)
    print(
        f"btftorch height-from-shading benchmark: part {args.part}, {args.size}x{args.size}, "
        f"{args.albedo} albedo, seed {args.seed}, repeats {args.repeats}, torch {ver}, "
        f"{os.cpu_count()} cores, {threads} threads, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}"
    )
    d = args.opts
    print(
        f"hfs defaults: levels {d.levels}, stages {d.stages}, max_iter {d.max_iter}, smoothness "
        f"{d.smoothness:g} (x{d.smoothness_decay:g}/stage), init {d.init}, cast_shadows {d.cast_shadows}",
        flush=True,
    )
    t_start = time.perf_counter()
    warm_up()
    machine = f"{cpu_name()}, {os.cpu_count()} cores, {threads} torch threads, torch {ver}"
    summaries: list[str] = []
    written: list[Path] = []
    # part: (run, CSV columns, chart, the chart's title line)
    parts = {
        "accuracy": (
            run_accuracy,
            ACC_FIELDS,
            lambda path, rows, info: write_accuracy_chart(path, rows, args, info),
            f"height from shading vs baseline, {args.size}x{args.size}, {args.images} images (theta_v 0), "
            f"{args.albedo} albedo, seed {args.seed}",
        ),
        "speed": (
            run_speed,
            SPEED_FIELDS,
            lambda path, rows, info: write_speed_chart(path, rows, args, info),
            f"hfs_solver.solve speed vs accuracy: {args.speed_family}/{args.speed_case}, {args.size}x{args.size}, "
            "one factor varied around the default",
        ),
        "stability": (
            run_stability,
            STAB_FIELDS,
            write_stability_chart,
            f"stability of hfs_solver.solve and the baseline: {args.stability_family} {args.stability_size}x"
            f"{args.stability_size}, one factor varied around gentle / {args.images} images",
        ),
    }
    for part, (run, fields, chart, title) in parts.items():
        if args.part not in (part, "all"):
            continue
        rows, s = run(args, common)
        summaries += s
        csv_path, png_path = out_dir / f"bench_hfs_{part}.csv", out_dir / f"bench_hfs_{part}.png"
        write_csv(csv_path, fields, rows)
        chart(png_path, rows, f"{title}\n{machine}")
        written += [csv_path, png_path]
    print()
    for s in summaries:
        print(s)
    print(f"total {time.perf_counter() - t_start:.0f} s; wrote {', '.join(str(p) for p in written)}")


if __name__ == "__main__":
    main()
