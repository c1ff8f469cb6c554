#!/usr/bin/env python
"""Benchmark of the whole ubo81 x ubo81 BTF (6561 images) in reconstruct mode (issue 20).

The material: the default stones (btftorch.datasets.synthetic_truth, seed 0, the default
dataset's lobe: specular 0.15, roughness 0.3) at --size texels, 24 random samples (lights up
to 75 deg, views up to 60 deg, seed 0). The recovery is the TRUE height and albedo: the hfs
stage is timed apart (BENCHMARKS.md), this times the btfsynth stage alone, by
btftorch.btfsynth.run, which streams each batch of images to EXR files (--half: half floats)
in --work and resumes from the images present.

Per method (--methods): the time per image on a short run (--short targets: blocks of 8
consecutive ubo81 configurations, at batch boundaries, spread over the set, so that a batch
shares one view as in the whole run; a slow method only for --short-budget seconds) and the
whole BTF projected from it; with --full, the
whole 6561 for each method projected under --limit minutes, in a worker process (wall time,
peak RSS from /proc VmHWM); with --kill-resume, the fastest of those again, killed after
--kill-after images and resumed to the end (the images counted). --truth N: the streamed
ground truth (btftorch.datasets.write_truth_btf) of the first N ubo81 configurations (0:
none; 6561: whole), its time and peak RSS.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_fullbtf.py --full --kill-resume
Smoke test:  ... scripts/bench_fullbtf.py --size 32 --short 16 --truth 16
Writes bench_fullbtf.csv / .png in --out (atomically).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from _bench import names, save_png, status_kib, write_csv  # noqa: E402

from btftorch import btfsynth  # noqa: E402
from btftorch.brdf import Brdf  # noqa: E402
from btftorch.config import BtfsynthConfig, SolverConfig  # noqa: E402
from btftorch.configsets import parse_configs, sample_configs  # noqa: E402
from btftorch.datasets import render_samples, synthetic_truth, write_truth_btf  # noqa: E402
from btftorch.hfs_solver import HfsResult  # noqa: E402
from btftorch.io import is_temporary, remove_temporaries  # noqa: E402
from btftorch.runs import cpu_name  # noqa: E402

METHODS = "render,transfer,residual,blend,nearest,blockcopy"
BRDF = Brdf(specular=0.15, roughness=0.3)
#: What the issue asks of the whole BTF: minutes of wall time.
LIMIT_MIN = 10.0
FIELDS = [
    "method",
    "size",
    "short_images",
    "short_s",
    "s_per_image",
    "projected_min",
    "full_images",
    "full_wall_min",
    "full_s_per_image",
    "full_peak_rss_mb",
    "resumed_images",
    "note",
]


def inputs(size: int, targets_deg: torch.Tensor) -> btfsynth.BtfsynthInputs:
    """The stage's inputs: 24 rendered samples of the stones and the true surface as the recovery."""
    truth = synthetic_truth("stones", (size, size), seed=0, brdf=BRDF)
    samples = render_samples(truth, sample_configs("random", 24, seed=0, max_theta_l=75, max_theta_v=60))
    return btfsynth.BtfsynthInputs(
        samples=samples,
        isotropic=True,
        recovered=HfsResult(height=truth.height, albedo=truth.albedo, brdf=truth.brdf, method="truth"),
        targets_deg=targets_deg,
        spec="ubo81",
        periodic=True,
    )


def run_stage(method: str, stage_inputs: btfsynth.BtfsynthInputs, folder: Path, *, half: bool) -> dict:
    """The btfsynth stage for `method` into `folder` (resumed from what is there): its figures."""
    removed = remove_temporaries(folder) if folder.is_dir() else 0
    bc = BtfsynthConfig(method=method, half=half)
    t0 = time.perf_counter()
    outputs = btfsynth.run(stage_inputs, bc, SolverConfig(), folder=folder, resume=True)
    btfsynth.write_outputs(folder, outputs, bc, "ubo81", contact_max=None)
    return {
        "wall_s": time.perf_counter() - t0,
        "made": len(outputs.names) - outputs.figures["resumed"],
        "resumed": outputs.figures["resumed"],
        "temporaries_removed": removed,
        "peak_rss_mb": (status_kib("VmHWM") or 0) / 1024,
    }


def images_in(folder: Path) -> int:
    return sum(1 for p in folder.glob("*.exr") if not is_temporary(p.name)) if folder.is_dir() else 0


def short_targets(count: int) -> torch.Tensor:
    """`count` ubo81 configurations (degrees): blocks of 8 at batch boundaries spread over the set."""
    full = parse_configs("ubo81")
    blocks = max(1, count // 8)
    starts = (torch.linspace(0, (len(full) - 8) // 8, blocks).round().long() * 8).tolist()
    index = torch.cat([torch.arange(s, s + 8) for s in starts])[:count]
    return full[index]


def worker(args) -> None:
    """One whole-BTF stage run in this process, its figures as one JSON line on stdout."""
    torch.set_num_threads(args.threads)
    stage_inputs = inputs(args.size, parse_configs("ubo81"))
    figures = run_stage(args.worker, stage_inputs, Path(args.folder), half=args.half)
    print(json.dumps(figures), flush=True)


def spawn(args, method: str, folder: Path) -> subprocess.Popen:
    """A worker process making the whole BTF of `method` into `folder`."""
    command = [sys.executable, __file__, "--worker", method, "--folder", str(folder), "--size", str(args.size)]
    command += ["--threads", str(args.threads)] + ([] if args.half else ["--no-half"])
    return subprocess.Popen(command, stdout=subprocess.PIPE, text=True)


def finish(process: subprocess.Popen) -> dict:
    out, _ = process.communicate()
    if process.returncode:
        raise RuntimeError(f"worker failed ({process.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def kill_and_resume(args, method: str, folder: Path) -> dict:
    """The whole BTF of `method` killed (SIGKILL) after --kill-after images, then resumed."""
    shutil.rmtree(folder, ignore_errors=True)
    process = spawn(args, method, folder)
    while images_in(folder) < args.kill_after and process.poll() is None:
        time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait()
    at_kill = {
        "images_at_kill": images_in(folder),
        "manifest_at_kill": (folder / "manifest.json").is_file(),
        "temporaries_at_kill": sum(1 for p in folder.iterdir() if is_temporary(p.name)),
    }
    resumed = finish(spawn(args, method, folder))
    listed = json.loads((folder / "manifest.json").read_text())["samples"]
    return {**at_kill, **resumed, "images_after": images_in(folder), "listed_after": len(listed)}


def short_run(args, method: str, stage_inputs: btfsynth.BtfsynthInputs, work: Path) -> dict:
    """The stage on the short targets, a block of 8 at a time until all are made or
    --short-budget seconds are spent (a slow method is timed on fewer)."""
    folder = work / f"short_{method}"
    shutil.rmtree(folder, ignore_errors=True)
    targets_deg, made, spent = stage_inputs.targets_deg, 0, 0.0
    for start in range(0, len(targets_deg), 8):
        block = dataclasses.replace(stage_inputs, targets_deg=targets_deg[start : start + 8])
        figures = run_stage(method, block, folder / f"block{start}", half=args.half)
        made, spent = made + figures["made"], spent + figures["wall_s"]
        if spent > args.short_budget:
            break
    return {"short_images": made, "short_s": spent, "s_per_image": spent / made}


def truth_run(args, work: Path) -> dict:
    """The streamed ground truth of the first --truth ubo81 configurations: time and peak RSS."""
    folder = work / "truth"
    shutil.rmtree(folder, ignore_errors=True)
    truth = synthetic_truth("stones", (args.size, args.size), seed=0, brdf=BRDF)
    radians = torch.deg2rad(parse_configs("ubo81")[: args.truth])
    t0 = time.perf_counter()
    btf, shadow = write_truth_btf(folder, truth, radians)
    wall = time.perf_counter() - t0
    return {
        "method": "ground truth (streamed)",
        "size": args.size,
        "short_images": len(btf),
        "short_s": wall,
        "s_per_image": wall / len(btf),
        "projected_min": wall / len(btf) * 6561 / 60,
        "full_peak_rss_mb": (status_kib("VmHWM") or 0) / 1024,
        "note": f"images on disk {images_in(folder)}; shadow masks held {shadow.numel() / 2**20:.0f} MB",
    }


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    labels = [r["method"] for r in rows]
    left.bar(labels, [r["s_per_image"] for r in rows], color="tab:blue")
    left.set_ylabel("s per image (short run)")
    left.set_yscale("log")
    minutes = [r["full_wall_min"] if r.get("full_wall_min") else r["projected_min"] for r in rows]
    colors = ["tab:green" if r.get("full_wall_min") else "tab:gray" for r in rows]
    right.bar(labels, minutes, color=colors)
    right.axhline(LIMIT_MIN, color="tab:red", linestyle="--", label=f"{LIMIT_MIN:g} min target")
    right.set_ylabel("whole 6561-image BTF, minutes")
    right.set_yscale("log")
    right.legend(title="green: measured whole; gray: projected", fontsize=8)
    for ax in (left, right):
        ax.tick_params(axis="x", rotation=30)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_png(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--methods", default=METHODS)
    parser.add_argument("--short", type=int, default=64, help="targets of the short run")
    parser.add_argument("--short-budget", type=float, default=60.0, help="seconds a method's short run may take")
    parser.add_argument("--full", action="store_true", help="the whole BTF of each method projected under --limit")
    parser.add_argument("--limit", type=float, default=LIMIT_MIN, help="minutes")
    parser.add_argument("--kill-resume", action="store_true", help="kill the fastest whole run, resume it")
    parser.add_argument("--kill-after", type=int, default=2000, help="images")
    parser.add_argument("--truth", type=int, default=243, help="ubo81 configurations of the streamed truth")
    parser.add_argument("--half", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--work", default="/work/scratch/bench_fullbtf")
    parser.add_argument("--out", default=str(ROOT / "docs" / "benchmarks" / "bench_fullbtf"))
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--folder", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    torch.set_num_threads(args.threads)
    work, out = Path(args.work), Path(args.out)
    load = os.getloadavg()[0]
    rows = []
    stage_inputs = inputs(args.size, short_targets(args.short))
    for method in names(args.methods):
        row = {"method": method, "size": args.size, **short_run(args, method, stage_inputs, work)}
        row["projected_min"] = row["s_per_image"] * 6561 / 60
        print(f"{method}: {row['s_per_image']:.4f} s/image, whole BTF ~{row['projected_min']:.1f} min", flush=True)
        rows.append(row)
    fastest = min(rows, key=lambda r: r["s_per_image"])
    if args.full:
        for row in rows:
            if row["projected_min"] >= args.limit:
                row["note"] = f"projected over {args.limit:g} min: not run whole"
                continue
            folder = work / row["method"]
            shutil.rmtree(folder, ignore_errors=True)
            figures = finish(spawn(args, row["method"], folder))
            row.update(
                full_images=images_in(folder),
                full_wall_min=figures["wall_s"] / 60,
                full_s_per_image=figures["wall_s"] / figures["made"],
                full_peak_rss_mb=figures["peak_rss_mb"],
            )
            print(
                f"{row['method']} whole: {row['full_wall_min']:.2f} min, {row['full_peak_rss_mb']:.0f} MB", flush=True
            )
    if args.kill_resume:
        check = kill_and_resume(args, fastest["method"], work / f"{fastest['method']}_killed")
        fastest["resumed_images"] = check["resumed"]
        fastest["note"] = (
            f"killed at {check['images_at_kill']} images (manifest {check['manifest_at_kill']}, "
            f"{check['temporaries_at_kill']} temporaries), resumed {check['made']} more in "
            f"{check['wall_s'] / 60:.2f} min: {check['images_after']} images, {check['listed_after']} listed"
        )
        print(fastest["note"], flush=True)
    if args.truth:
        rows.append(truth_run(args, work))
        print(f"truth: {rows[-1]['s_per_image']:.4f} s/image, {rows[-1]['full_peak_rss_mb']:.0f} MB", flush=True)
    suffix = "" if args.size == 256 else f"_{args.size}"
    write_csv(out / f"bench_fullbtf{suffix}.csv", FIELDS, rows)
    title = (
        f"ubo81 x ubo81 at {args.size}x{args.size}, reconstruct, 24 samples, true surface; {cpu_name()}, "
        f"{args.threads} threads, shared machine (load {load:.1f} at start)"
    )
    plot(rows, out / f"bench_fullbtf{suffix}.png", title)


if __name__ == "__main__":
    main()
