#!/usr/bin/env python
"""btftorch's renderer against Mitsuba 3 on the same work, as whole processes (issue 20, item 2).

The work: the 81 ubo81 rectified views of a height map (procedural --family, seed 0, --size
square) under one directional light (--light theta,phi degrees), one ray per pixel through
the texel centre, one shadow ray per hit, Lambertian albedo 0.5, periodic tile; the images
stay in memory (nothing is written during the timed part). Every contender runs as a fresh
process (this script with --worker), timed from the moment the parent starts it to the
moment its last image exists: interpreter start, imports, reading the height file, building
the scene, compiling where it compiles, rendering.

Contenders:
* btftorch: `btftorch.render.render` with its defaults (what a library user gets);
* btftorch_field: the same with shadow_method="auto" (the one light's shadow field, looked
  up at every view's hits; render()'s default is the exact march);
* btftorch_compiled: render's defaults with compiled=True (torch.compile), cold (an empty
  TORCHINDUCTOR_CACHE_DIR) and warm (the cache the cold run left);
* btftorch_cli: the command a user runs, `btftorch dataset=heightmap dataset.height=H
  configs=VIEWS stages=[dataset]` (it also renders the 24 default samples and writes every
  image as EXR, so it does more than the others);
* mitsuba_llvm: Mitsuba 3's llvm_ad_rgb variant (needs libLLVM >= 19), the height as a
  triangle mesh tiled K x K (as btftorch.oracle builds it, in numpy so the process does not
  import torch), one scene with 81 orthographic sensors, `path` integrator with max_depth 2
  (direct light with shadows), 1 spp on pixel centres; cold (an empty kernel cache: a fresh
  HOME, where drjit keeps ~/.drjit) and warm;
* mitsuba_scalar: the scalar_rgb variant (no JIT, no cache).

Each row: the median of --repeats runs (wall seconds of the whole process, and the
process's own phases: setup = start to scene ready, render; and its CPU time), the ratio of Mitsuba llvm's
time to each contender's (the issue's target: btftorch at least 2x faster, i.e. ratio >= 2),
and PSNR of each contender's images against btftorch's (the same work: triangles against
bilinear cells move shadow edges, so not exact; see BENCHMARKS.md's oracle section).

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_vs_mitsuba.py
Output: --out (default outputs/bench_vs_mitsuba): bench_vs_mitsuba.csv and .png.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import math
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

ALBEDO = 0.5
#: Mitsuba's ray offset from the texel centre, texels (btftorch.oracle.CENTRE_OFFSET): a ray
#: exactly through a mesh vertex is not watertight.
CENTRE_OFFSET = (2e-3, 1e-3)
CONTENDERS = ("btftorch", "btftorch_field", "btftorch_compiled", "btftorch_cli", "mitsuba_llvm", "mitsuba_scalar")


def _views(light: tuple[float, float]) -> list[list[float]]:
    from btftorch.configsets import ubo81_configs

    configs = ubo81_configs().view(81, 81, 4)[:, 0, :].clone()  # view-major: one row per view
    configs[:, 0], configs[:, 1] = light
    return configs.tolist()


def _prepare(work: Path, family: str, size: int, light: tuple[float, float]) -> None:
    from btftorch.io import write_height
    from btftorch.procedural import make_height

    write_height(work / "height.exr", make_height(family, (size, size), seed=0))
    (work / "views.json").write_text(json.dumps(_views(light)))


def _worker_btftorch(work: Path, compiled: bool, shadow_method: str) -> tuple[float, object]:
    import torch

    from btftorch.io import read_height
    from btftorch.render import render

    height = read_height(work / "height.exr")
    configs = torch.tensor(json.loads((work / "views.json").read_text()), dtype=torch.float64).deg2rad()
    albedo = torch.full((1, *height.shape), ALBEDO)
    ready = time.time()
    images = render(height, albedo, configs.float(), compiled=compiled, shadow_method=shadow_method).images
    return ready, images[:, 0].numpy()


def _sensor_matrix(omega_v, shape, scale, z_top):
    """btftorch.oracle.sensor_to_world, in numpy only."""
    import numpy as np

    rows_h, cols_w = shape
    half = 0.5 * cols_w * scale
    middle = np.array(
        [(0.5 * (cols_w - 1) + CENTRE_OFFSET[0]) * scale, -(0.5 * (rows_h - 1) + CENTRE_OFFSET[1]) * scale, 0.0]
    )
    lift = (z_top + 1.0) / max(float(omega_v[2]), 1e-6)
    m = np.eye(4)
    m[:3, 0] = (-half, 0.0, 0.0)
    m[:3, 1] = (0.0, half, 0.0)
    m[:3, 2] = -omega_v
    m[:3, 3] = middle + lift * omega_v
    return m


def _worker_mitsuba(work: Path, variant: str) -> tuple[float, object]:
    import mitsuba as mi
    import numpy as np

    mi.set_variant(variant)
    h = np.array(mi.Bitmap(str(work / "height.exr")), dtype=np.float64)
    h = h[..., 0] if h.ndim == 3 else h
    rows_h, cols_w = h.shape
    cfg = np.deg2rad(np.array(json.loads((work / "views.json").read_text())))
    scale = 1.0 / max(rows_h, cols_w)
    # The K x K tiling of btftorch.oracle.tile_repeats, and one texel more (the footprints).
    k = 2 * math.ceil((h.max() - h.min()) * math.tan(cfg[:, [0, 2]].max()) / min(h.shape)) + 1
    m_r, m_c = (k // 2) * rows_h + 1, (k // 2) * cols_w + 1
    ri, ci = np.arange(-m_r, rows_h + m_r) % rows_h, np.arange(-m_c, cols_w + m_c) % cols_w
    hh = h[ri][:, ci]
    dx, dy = np.zeros_like(hh), np.zeros_like(hh)
    dx[:, 1:-1] = 0.5 * (hh[:, 2:] - hh[:, :-2])
    dy[1:-1, :] = -0.5 * (hh[2:, :] - hh[:-2, :])
    normals = np.stack((-dx, -dy, np.ones_like(hh)), -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    rr, cc = np.meshgrid(np.arange(len(ri)) - m_r, np.arange(len(ci)) - m_c, indexing="ij")
    pos = np.stack((cc, -rr, hh), -1) * scale
    v = np.arange(hh.size).reshape(hh.shape)
    a, b, c, d = v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]
    faces = np.concatenate((np.stack((a, c, d), -1).reshape(-1, 3), np.stack((a, d, b), -1).reshape(-1, 3)))
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": ALBEDO}})
    mesh = mi.Mesh("heightfield", hh.size, faces.shape[0], props=props, has_vertex_normals=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = pos.astype(np.float32).ravel()
    params["vertex_normals"] = normals.astype(np.float32).ravel()
    params["faces"] = faces.astype(np.uint32).ravel()
    params.update()
    tl, pl = cfg[0, 0], cfg[0, 1]
    omega_l = np.array([math.sin(tl) * math.cos(pl), math.sin(tl) * math.sin(pl), math.cos(tl)])
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2},
        "light": {"type": "directional", "direction": (-omega_l).tolist(), "irradiance": math.pi},
        "heightfield": mesh,
    }
    film = {
        "type": "hdrfilm",
        "width": cols_w,
        "height": rows_h,
        "rfilter": {"type": "box"},
        "pixel_format": "luminance",
    }
    sampler = {"type": "stratified", "sample_count": 1, "jitter": False}
    for j, (_, _, tv, pv) in enumerate(cfg):
        omega_v = np.array([math.sin(tv) * math.cos(pv), math.sin(tv) * math.sin(pv), math.cos(tv)])
        to_world = _sensor_matrix(omega_v, h.shape, scale, float(h.max()) * scale)
        scene[f"view{j:02d}"] = {
            "type": "orthographic",
            "to_world": mi.ScalarTransform4f(to_world.tolist()),
            "film": film,
            "sampler": sampler,
        }
    scene = mi.load_dict(scene)
    ready = time.time()
    images = np.stack([np.array(mi.render(scene, sensor=j, spp=1))[..., 0] for j in range(len(cfg))])
    return ready, images


def _worker(args) -> None:
    """One contender in this process: prints its phases (epoch seconds) as JSON and saves its images."""
    import numpy as np

    work = Path(args.dir)
    if args.worker.startswith("btftorch"):
        shadow_method = "auto" if args.worker == "btftorch_field" else "march"
        ready, images = _worker_btftorch(work, compiled=args.worker == "btftorch_compiled", shadow_method=shadow_method)
    else:
        ready, images = _worker_mitsuba(work, "llvm_ad_rgb" if args.worker == "mitsuba_llvm" else "scalar_rgb")
    done = time.time()
    np.save(work / f"{args.worker}.npy", np.asarray(images, dtype=np.float32))
    print(json.dumps({"ready": ready, "done": done}))


def _run_cli(work: Path, run_dir: Path) -> dict:
    """The btftorch command as a user runs it; 'done' is when the process ended."""
    exe = Path(sys.executable).with_name("btftorch")
    cmd = [
        str(exe),
        "dataset=heightmap",
        f"dataset.height={work / 'height.exr'}",
        "dataset.albedo=null",
        f"configs={work / 'views.json'}",
        "stages=[dataset]",
        f"hydra.run.dir={run_dir}",
    ]
    subprocess.run(cmd, check=True, capture_output=True, cwd=work)
    return {"done": time.time(), "ready": math.nan}


def _one(contender: str, work: Path, env: dict, run_dir: Path) -> tuple[float, float, float]:
    """(whole, render, CPU) seconds of one fresh process of `contender`; CPU: user + system
    time of the whole process (saving its images included), steadier than wall on a shared machine."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.time()
    if contender == "btftorch_cli":
        phases = _run_cli(work, run_dir)
    else:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", contender, "--dir", str(work)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
        phases = json.loads(out.stdout.strip().splitlines()[-1])
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    return phases["done"] - start, phases["done"] - phases["ready"], cpu


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worker", choices=CONTENDERS, help=argparse.SUPPRESS)
    p.add_argument("--dir", help=argparse.SUPPRESS)
    p.add_argument("--family", default="stones")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--light", default="45,0", help="theta_l,phi_l in degrees")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--contenders", default=",".join(CONTENDERS))
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench_vs_mitsuba")
    args = p.parse_args()
    if args.worker:
        _worker(args)
        return

    import numpy as np
    from _bench import names, save_png

    from btftorch.io import write_csv
    from btftorch.oracle import llvm_available

    light = tuple(float(x) for x in args.light.split(","))
    contenders = names(args.contenders)
    if "mitsuba_llvm" in contenders and not llvm_available():
        print("mitsuba_llvm: the llvm variant does not run here (needs libLLVM >= 19): left out")
        contenders.remove("mitsuba_llvm")
    scratch = Path(tempfile.mkdtemp(prefix="bench_vs_mitsuba_"))
    work = scratch / "work"
    work.mkdir()
    _prepare(work, args.family, args.size, light)
    rows = []
    for contender in contenders:
        caches = ("cold", "warm") if contender in ("btftorch_compiled", "mitsuba_llvm") else ("-",)
        for cache in caches:
            times = []
            for rep in range(args.repeats):
                env = dict(os.environ)
                cache_dir = scratch / f"cache_{contender}_{rep}"
                if cache == "cold":
                    shutil.rmtree(cache_dir, ignore_errors=True)
                if contender == "btftorch_compiled":
                    env["TORCHINDUCTOR_CACHE_DIR"] = str(cache_dir)
                if contender == "mitsuba_llvm":
                    cache_dir.mkdir(exist_ok=True)
                    env["HOME"] = str(cache_dir)  # drjit keeps its kernel cache in ~/.drjit
                times.append(_one(contender, work, env, scratch / f"cli_{rep}_{cache}"))
                whole, render_s, cpu = times[-1]
                print(f"{contender} {cache} run {rep}: whole {whole:.2f} s, render {render_s:.2f} s, CPU {cpu:.2f} s")
            rows.append(
                {
                    "contender": contender,
                    "cache": cache,
                    "whole_s": statistics.median(t[0] for t in times),
                    "render_s": statistics.median(t[1] for t in times),
                    "cpu_s": statistics.median(t[2] for t in times),
                    "runs": len(times),
                }
            )
    reference = np.load(work / "btftorch.npy") if (work / "btftorch.npy").exists() else None
    llvm = {r["cache"]: r["whole_s"] for r in rows if r["contender"] == "mitsuba_llvm"}
    llvm_cpu = {r["cache"]: r["cpu_s"] for r in rows if r["contender"] == "mitsuba_llvm"}
    for row in rows:
        images = work / f"{row['contender']}.npy"
        row["psnr_vs_btftorch_db"] = math.nan
        if reference is not None and images.exists() and row["contender"] != "btftorch":
            mse = float(np.mean((np.load(images) - reference) ** 2))
            row["psnr_vs_btftorch_db"] = 10 * math.log10(1.0 / max(mse, 1e-20))
        same = llvm.get(row["cache"], llvm.get("cold", math.nan))
        row["llvm_over_this"] = same / row["whole_s"]
        same_cpu = llvm_cpu.get(row["cache"], llvm_cpu.get("cold", math.nan))
        row["llvm_over_this_cpu"] = same_cpu / row["cpu_s"]
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "bench_vs_mitsuba.csv", list(rows[0]), rows)
    print(f"\n{args.size}x{args.size}, 81 views, light {light}, {args.family}; medians of {args.repeats}")
    for row in rows:
        print(
            f"  {row['contender']:18s} {row['cache']:4s} whole {row['whole_s']:6.2f} s  "
            f"render {row['render_s']:6.2f} s  CPU {row['cpu_s']:6.2f} s  "
            f"mitsuba_llvm/this {row['llvm_over_this']:5.2f} (CPU {row['llvm_over_this_cpu']:5.2f})  "
            f"PSNR vs btftorch {row['psnr_vs_btftorch_db']:6.2f} dB"
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.8))
    labels = [f"{r['contender']}\n{r['cache']}" if r["cache"] != "-" else r["contender"] for r in rows]
    ax.bar(labels, [r["whole_s"] for r in rows], color="#9bb")
    ax.bar(labels, [0 if math.isnan(r["render_s"]) else r["render_s"] for r in rows], color="#367", label="render")
    ax.set_ylabel("seconds, whole process (median)")
    ax.set_title(f"81 views of {args.size}x{args.size}, one light, shadows: whole process")
    ax.legend()
    ax.tick_params(axis="x", labelsize=7)
    save_png(fig, args.out / "bench_vs_mitsuba.png")
    shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
