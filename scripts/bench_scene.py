#!/usr/bin/env python
"""Benchmark of scene rendering with a BTF (btftorch/scene.py) against geometric ray casting.

The material: the synthetic stones truth (--table x --table texels, per-feature albedo, GGX
lobe 0.15 / 0.3), --inputs sparse samples, height, albedo and lobe recovered by hfs_solver.solve.
Scenes: a sphere, a cylinder and a plane (perspective camera, distant light) at --size,
--texels-per-unit texels per world unit, relief at true scale. The reference picture is
surfaces.render_geometric of the TRUE relief and albedo; the BTF path traces the reference
surface, gathers the configurations the picture needs at each --tolerances (degrees),
synthesizes them from the samples (btfsynth, --methods) and looks them up. Method "cast" is
the scene stage's direct path: the recovered height, albedo and lobe ray cast (no BTF; one row
per shape, tolerance 0, its time in time_btf_shading_s).

Figures: configurations needed per tolerance (against 81 x 81 = 6561), PSNR and SSIM of the
BTF picture against the geometric one (pixels on the surface), the time of the geometric
render, of the BTF synthesis and of the BTF shading (tracing + look-up).

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_scene.py
Smoke test:  ... scripts/bench_scene.py --quick
Writes bench_scene.csv / .png and scenes.png in --out (atomically).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from _bench import floats, names, save_png, write_csv  # noqa: E402

from btftorch import hfs_solver, scene, surfaces  # noqa: E402
from btftorch.brdf import Brdf  # noqa: E402
from btftorch.configsets import UBO81_CONFIGS, random_configs  # noqa: E402
from btftorch.datasets import synthetic_truth  # noqa: E402
from btftorch.metrics import psnr, ssim  # noqa: E402
from btftorch.render import render  # noqa: E402
from btftorch.runs import cpu_name  # noqa: E402
from btftorch.viz import scene_panels  # noqa: E402

FIELDS = [
    "shape",
    "method",
    "tolerance_deg",
    "configs_needed",
    "configs_full",
    "psnr_db",
    "ssim",
    "time_geometric_s",
    "time_btf_synthesis_s",
    "time_btf_shading_s",
    "size",
    "threads",
    "torch_version",
]
QUADRICS = {"plane": lambda r: surfaces.plane(), "sphere": surfaces.sphere, "cylinder": surfaces.cylinder}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shapes", default="sphere,cylinder,plane")
    p.add_argument("--methods", default="render,blockcopy,cast")
    p.add_argument("--tolerances", default="20,10,5,2.5")
    p.add_argument("--blockcopy-tolerance", type=float, default=10.0, help="blockcopy runs at this one only")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--table", type=int, default=128)
    p.add_argument("--texels-per-unit", type=float, default=64.0)
    p.add_argument("--inputs", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/bench_scene")
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    args = p.parse_args()
    if args.quick:
        args.size, args.table, args.tolerances, args.texels_per_unit = 64, 32, "20,10", 16.0
        args.blockcopy_tolerance = 20.0
    brdf = Brdf(specular=0.15, roughness=0.3)
    truth = synthetic_truth("stones", (args.table, args.table), seed=args.seed, albedo="per_feature")
    cfg_in = torch.deg2rad(random_configs(args.inputs, seed=args.seed + 1, max_theta_l=75, max_theta_v=60).double())
    samples = render(truth.height, truth.albedo, cfg_in.float(), brdf=brdf).images
    rec = hfs_solver.solve(samples, cfg_in.float())
    lod = surfaces.build_lod(truth.height, scale=args.texels_per_unit, amplitude=1 / args.texels_per_unit)
    rec_lod = surfaces.build_lod(rec.height, scale=args.texels_per_unit, amplitude=1 / args.texels_per_unit)
    camera = surfaces.Camera(position=(0.0, 0.0, 5.0), fov=math.radians(30))
    light = (
        math.sin(math.radians(50)) * math.cos(math.radians(30)),
        math.sin(math.radians(50)) * math.sin(math.radians(30)),
        math.cos(math.radians(50)),
    )
    size = (args.size, args.size)
    rows, panels = [], []
    # scenes.png shows the BTF beside the geometric picture: the last BTF method's
    btf_methods = [m for m in names(args.methods) if m != "cast"] or ["cast"]
    for shape in names(args.shapes):
        t0 = time.perf_counter()
        geo = surfaces.render_geometric(
            QUADRICS[shape](1.0), lod, camera, light, albedo=truth.albedo, brdf=brdf, size=size
        )
        t_geo = time.perf_counter() - t0
        for method in names(args.methods):
            tolerances = {"render": floats(args.tolerances), "cast": [0.0]}.get(method, [args.blockcopy_tolerance])
            for tol in tolerances:
                if method == "cast":
                    out = cast(QUADRICS[shape](1.0), rec_lod, camera, light, rec, size)
                else:
                    out = btf_picture(shape, lod, camera, light, samples, cfg_in, size, tol, rec, method)
                m = geo.mask
                a, b = out.images.clamp(0, 1), geo.images.clamp(0, 1)
                row = dict(
                    shape=shape,
                    method=method,
                    tolerance_deg=tol,
                    configs_needed=len(out.configs),
                    configs_full=UBO81_CONFIGS,
                    psnr_db=psnr(a[:, m][None], b[:, m][None]),
                    ssim=ssim(a[None], b[None]),
                    time_geometric_s=t_geo,
                    time_btf_synthesis_s=out.time_synthesis_s,
                    time_btf_shading_s=out.time_shading_s,
                    size=args.size,
                    threads=torch.get_num_threads(),
                    torch_version=torch.__version__,
                )
                rows.append(row)
                print(
                    f"{shape:8s} {method:9s} tol {tol:5.1f} deg: {row['configs_needed']:5d} configurations, "
                    f"PSNR {row['psnr_db']:5.2f} dB, SSIM {row['ssim']:.3f}; geometric {t_geo:.2f} s, BTF "
                    f"synthesis {out.time_synthesis_s:.1f} s + shading {out.time_shading_s:.2f} s",
                    flush=True,
                )
                if method == btf_methods[-1] and tol == tolerances[-1]:
                    panels.append((f"{shape} ({method}, {tol:g} deg)", geo.images, out.images))
    out_dir = Path(args.out)
    write_csv(out_dir / "bench_scene.csv", FIELDS, rows)
    scene_panels(out_dir / "scenes.png", panels, title="geometric (ray cast true relief) | BTF | |difference| x 4")
    chart(
        out_dir,
        rows,
        f"{args.size}^2 pictures, {args.table}^2 stones table; {cpu_name()}, "
        f"{torch.get_num_threads()} threads, torch {torch.__version__}",
    )
    print(f"wrote {out_dir}/bench_scene.csv, bench_scene.png, scenes.png")


def btf_picture(shape, lod, camera, light, samples, cfg_in, size, tol, rec, method) -> scene.BtfRender:
    pictures, _ = scene.render_btf_scenes(
        [shape],
        lod,
        camera,
        light,
        samples=samples,
        sample_configs=cfg_in,
        size=size,
        tolerance=math.radians(tol),
        height=rec.height,
        albedo=rec.albedo,
        brdf=rec.brdf,
        method=method,
        k=3,
    )
    return pictures[0]


def cast(quadric, rec_lod, camera, light, rec, size) -> scene.BtfRender:
    """The recovered material ray cast, in a BtfRender's fields (no configurations, no synthesis)."""
    t0 = time.perf_counter()
    geo = surfaces.render_geometric(quadric, rec_lod, camera, light, albedo=rec.albedo, brdf=rec.brdf, size=size)
    return scene.BtfRender(geo.images, torch.zeros(0, 4), 0.0, time.perf_counter() - t0, [])


def chart(out: Path, rows: list[dict], info: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for i, shape in enumerate(sorted({r["shape"] for r in rows})):
        pts = sorted(
            (r for r in rows if r["shape"] == shape and r["method"] == "render"), key=lambda r: r["tolerance_deg"]
        )
        axes[0].plot(
            [r["tolerance_deg"] for r in pts], [r["configs_needed"] for r in pts], "o-", color=f"C{i}", label=shape
        )
        axes[1].plot([r["tolerance_deg"] for r in pts], [r["psnr_db"] for r in pts], "o-", color=f"C{i}", label=shape)
    axes[0].axhline(UBO81_CONFIGS, color="gray", ls="--", label="ubo81 x ubo81")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("configurations needed")
    axes[1].set_ylabel("PSNR against the geometric picture (dB)")
    for ax in axes:
        ax.set_xlabel("tolerance (degrees)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("scene-driven BTF (method render): " + info, fontsize=8)
    fig.tight_layout()
    save_png(fig, out / "bench_scene.png")


if __name__ == "__main__":
    main()
