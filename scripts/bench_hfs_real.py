#!/usr/bin/env python
"""Height from shading on real captures: recover from a few lights, relight the others.

For each RTI capture under $BTFTORCH_DATA/rti (fixed camera, 48-60 calibrated lights), pick
--inputs lights spread over the set (farthest-point order in direction, seeded), recover
height and albedo with the baseline (least-squares photometric stereo + Frankot-Chellappa)
and with solver=hfs, render both Lambertian with cast shadows under every other light, and
report the PSNR against the photos (all pixels, linear values). There is no ground truth.
Images are downsampled by --downsample (area) to keep the run short.

Run:  OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_hfs_real.py
Writes outputs/bench_hfs_real/bench_hfs_real.csv (atomically).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from _bench import DATA, write_csv  # noqa: E402

from btftorch import hfs, hfs_solver, photometric  # noqa: E402
from btftorch.brdf import Brdf  # noqa: E402
from btftorch.errors import BtfInputError  # noqa: E402
from btftorch.metrics import psnr  # noqa: E402
from btftorch.render import render  # noqa: E402
from btftorch.samplesets import read_sampleset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def spread_lights(lights: torch.Tensor, count: int, seed: int) -> torch.Tensor:
    """Indices of `count` lights (K, 3) in farthest-point order from a seeded first pick."""
    gen = torch.Generator().manual_seed(seed)
    chosen = [int(torch.randint(len(lights), (1,), generator=gen))]
    dist = (lights - lights[chosen[0]]).norm(dim=1)
    while len(chosen) < count:
        nxt = int(dist.argmax())
        chosen.append(nxt)
        dist = torch.minimum(dist, (lights - lights[nxt]).norm(dim=1))
    return torch.tensor(sorted(chosen))


def photo_options() -> hfs.HfsOptions:
    """The former solver=hfs_photo preset (looser classes, milder outlier weights), removed in
    issue 17 when the default became right on real captures; kept here so the figures it made
    in BENCHMARKS.md can be reproduced."""
    return hfs.HfsOptions(shadow_ratio=0.2, highlight_margin=0.3, shadow_weight=0.5, highlight_weight=0.5)


def relight_psnr(height, albedo, configs, photos, brdf: Brdf = Brdf()) -> float:
    images = render(height, albedo, configs.to(torch.float32), brdf=brdf).images
    return psnr(images.clamp(0, 1), photos.clamp(0, 1))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(DATA / "rti"))
    p.add_argument("--items", default="item1,item6,item7")
    p.add_argument("--inputs", type=int, default=8)
    p.add_argument("--downsample", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "outputs" / "bench_hfs_real"))
    args = p.parse_args()
    data = Path(args.data)
    if not data.is_dir():
        print(f"{data} not present: nothing to measure")
        return
    rows = []
    for item in args.items.split(","):
        try:
            samples = read_sampleset(data / item)
        except BtfInputError as err:
            print(f"{item:6s} skipped: {err}")
            continue
        images = samples.images
        if args.downsample > 1:
            images = F.avg_pool2d(images, args.downsample)
        configs = samples.configs.to(torch.float32)
        lights = photometric.light_matrix(configs)
        pick = spread_lights(lights, args.inputs, args.seed)
        rest = torch.tensor([i for i in range(len(lights)) if i not in set(pick.tolist())])
        row = {
            "item": item,
            "size": f"{images.shape[-1]}x{images.shape[-2]}",
            "inputs": len(pick),
            "heldout": len(rest),
        }
        t0 = time.perf_counter()
        z_b, rho_b = photometric.baseline(images[pick], configs[pick])
        row["baseline_time_s"] = time.perf_counter() - t0
        row["baseline_psnr_db"] = relight_psnr(z_b, rho_b, configs[rest], images[rest])
        line = (
            f"{item:6s} {row['size']:>8s} in {len(pick)} / held out {len(rest)}: baseline "
            f"{row['baseline_psnr_db']:.2f} dB ({row['baseline_time_s']:.2f} s)"
        )
        for name, opts in (("hfs", hfs.HfsOptions()), ("hfs_photo", photo_options())):
            t0 = time.perf_counter()
            res = hfs_solver.solve(images[pick], configs[pick], opts=opts)
            row[f"{name}_time_s"] = time.perf_counter() - t0
            row[f"{name}_psnr_db"] = relight_psnr(res.height, res.albedo, configs[rest], images[rest], res.brdf)
            row[f"{name}_outlier_share"] = (res.classes != 0).float().mean().item()
            row[f"{name}_specular"], row[f"{name}_roughness"] = res.brdf.specular, res.brdf.roughness
            line += (
                f" | {name} {row[f'{name}_psnr_db']:.2f} dB ({row[f'{name}_time_s']:.1f} s, outliers "
                f"{100 * row[f'{name}_outlier_share']:.0f}%, lobe {res.brdf.specular:.3f} / "
                f"{res.brdf.roughness:.2f})"
            )
        rows.append(row)
        print(line, flush=True)
    out = Path(args.out)
    write_csv(out / "bench_hfs_real.csv", list(rows[0]), rows)
    print(f"wrote {out / 'bench_hfs_real.csv'}")


if __name__ == "__main__":
    main()
