#!/usr/bin/env python
"""Benchmark of BTF synthesis (btftorch/btfsynth.py) in reconstruct mode, against its baselines.

For each synthetic family: the ground truth (procedural height, per-feature albedo, the
family's BRDF below), --inputs sparse samples (random lights up to 75 deg and views up to
60 deg, rectified), the height, albedo and lobe recovered from them by hfs.solve (default
options), and --heldout configurations drawn from ubo81 x ubo81 (seeded). Every method of
btfsynth.synthesize predicts the held-out images; figures against the truth's renders:
PSNR and SSIM (kornia) over all pixels, and PSNR over the pixels in cast shadow in the
truth (the shadowed figure). Time per image of each method (wall clock, this process).

Families: stones (glossy, isotropic), cracks (glossy), grooves (anisotropic: no rotation).

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_btfsynth.py
Smoke test:  ... scripts/bench_btfsynth.py --quick
Writes bench_btfsynth.csv / .png in --out (atomically).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from _bench import save_png, write_csv  # noqa: E402

from btftorch import btfsynth, hfs  # noqa: E402
from btftorch.datasets import random_configs, synthetic_truth, ubo81_configs  # noqa: E402
from btftorch.metrics import psnr, ssim  # noqa: E402
from btftorch.pipeline import cpu_name  # noqa: E402
from btftorch.render import Brdf, render  # noqa: E402

FAMILIES = {
    "stones": dict(brdf=Brdf(specular=0.15, roughness=0.3), isotropic=True),
    "cracks": dict(brdf=Brdf(specular=0.15, roughness=0.3), isotropic=True),
    "grooves": dict(brdf=Brdf(specular=0.15, roughness=0.3), isotropic=False),
}
FIELDS = ["family", "method", "size", "inputs", "heldout", "k", "psnr_db", "ssim", "psnr_shadow_db",
          "shadow_share", "time_per_image_s", "hfs_time_s", "warnings", "threads", "torch_version"]


def masked_psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    """PSNR (dB, peak 1) over the pixels of mask (M, H, W), all channels."""
    m = mask[:, None].expand_as(a)
    mse = (a.clamp(0, 1) - b.clamp(0, 1))[m].square().mean().clamp_min(1e-12)
    return float(10 * torch.log10(1 / mse))


def heldout_configs(count: int, seed: int) -> torch.Tensor:
    """count configurations of ubo81 x ubo81 (radians), drawn without replacement (seeded)."""
    full = ubo81_configs()
    pick = torch.randperm(len(full), generator=torch.Generator().manual_seed(seed))[:count]
    return torch.deg2rad(full[pick].double())


def run(args) -> list[dict]:
    rows = []
    for fam in args.families:
        spec = FAMILIES[fam]
        truth = synthetic_truth(fam, (args.size, args.size), seed=args.seed, albedo="per_feature")
        truth_brdf = spec["brdf"]
        cfg_in = torch.deg2rad(random_configs(args.inputs, seed=args.seed + 1, max_theta_l=75,
                                              max_theta_v=60).double())
        samples = render(truth.height, truth.albedo, cfg_in.float(), brdf=truth_brdf).images
        t0 = time.perf_counter()
        rec = hfs.solve(samples, cfg_in.float())
        hfs_time = time.perf_counter() - t0
        targets = heldout_configs(args.heldout, args.seed + 2)
        ref = render(truth.height, truth.albedo, targets.float(), brdf=truth_brdf)
        shadow = ref.shadow
        print(f"[{fam}] hfs {hfs_time:.1f} s, lobe {rec.brdf.specular:.3f}/{rec.brdf.roughness:.2f}; "
              f"{100 * shadow.float().mean():.1f}% of held-out pixels in cast shadow", flush=True)
        for method in args.methods:
            t0 = time.perf_counter()
            out, _, warnings = btfsynth.synthesize(targets, samples, cfg_in, height=rec.height, albedo=rec.albedo,
                                                   brdf=rec.brdf, method=method, k=args.k,
                                                   isotropic=spec["isotropic"])
            per_image = (time.perf_counter() - t0) / len(targets)
            row = dict(family=fam, method=method, size=args.size, inputs=args.inputs, heldout=args.heldout,
                       k=args.k, psnr_db=psnr(out.clamp(0, 1), ref.images.clamp(0, 1)),
                       ssim=ssim(out.clamp(0, 1), ref.images.clamp(0, 1)),
                       psnr_shadow_db=masked_psnr(out, ref.images, shadow) if shadow.any() else float("nan"),
                       shadow_share=shadow.float().mean().item(), time_per_image_s=per_image, hfs_time_s=hfs_time,
                       warnings=" | ".join(warnings), threads=torch.get_num_threads(),
                       torch_version=torch.__version__)
            rows.append(row)
            print(f"  {method:<10} PSNR {row['psnr_db']:6.2f} dB  SSIM {row['ssim']:.3f}  shadow PSNR "
                  f"{row['psnr_shadow_db']:6.2f} dB  {per_image:.3f} s/image", flush=True)
    return rows


def write_outputs(out: Path, rows: list[dict], info: str) -> None:
    write_csv(out / "bench_btfsynth.csv", FIELDS, rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    methods = sorted({r["method"] for r in rows})
    for ax, key, label in ((axes[0], "psnr_db", "held-out PSNR (dB)"), (axes[1], "psnr_shadow_db", "PSNR in cast shadow (dB)")):
        for i, m in enumerate(methods):
            pts = [r for r in rows if r["method"] == m]
            ax.scatter([r["time_per_image_s"] for r in pts], [r[key] for r in pts], label=m, color=f"C{i}")
            for r in pts:
                ax.annotate(r["family"], (r["time_per_image_s"], r[key]), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
        ax.set_xscale("log")
        ax.set_xlabel("time per image (s, log)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(info, fontsize=8)
    fig.tight_layout()
    save_png(fig, out / "bench_btfsynth.png")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--families", default="stones,cracks,grooves")
    p.add_argument("--methods", default=",".join(btfsynth.METHODS))
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--inputs", type=int, default=16)
    p.add_argument("--heldout", type=int, default=200)
    p.add_argument("--k", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/bench_btfsynth")
    p.add_argument("--quick", action="store_true", help="size 48, 20 held out, stones only")
    args = p.parse_args()
    if args.quick:
        args.size, args.heldout, args.families = 48, 20, "stones"
    args.families = [f for f in args.families.split(",") if f]
    args.methods = [m for m in args.methods.split(",") if m]
    out = Path(args.out)
    t0 = time.perf_counter()
    rows = run(args)
    info = (f"BTF synthesis, reconstruct mode: {args.size}x{args.size}, {args.inputs} inputs, {args.heldout} "
            f"held-out ubo81 configurations, k {args.k}\n{cpu_name()}, {os.cpu_count()} cores, "
            f"{torch.get_num_threads()} threads, torch {torch.__version__}")
    write_outputs(out, rows, info)
    print(f"total {time.perf_counter() - t0:.0f} s; wrote {out / 'bench_btfsynth.csv'}, {out / 'bench_btfsynth.png'}")


if __name__ == "__main__":
    main()
