#!/usr/bin/env python
"""The per-pixel relighting baselines on real fixed-view captures (btftorch.relight).

For each RTI capture under $BTFTORCH_DATA/rti (item1, item6, item7 at full resolution):
--lights of its lights picked by farthest-point spread (btftorch.geometry.spread_subset,
--seed), least-squares Lambertian relighting and a polynomial texture map fitted per pixel on
them, every other light predicted; PSNR (dB, linear values, peak 1) and SSIM of each
prediction after one least-squares gain per image (a dome's lights differ in strength),
over all held-out images. These are the baselines a height-from-shading recovery must beat.
Prints a table and writes --out/bench_relight.csv.

Run:  cd /work/main && BTFTORCH_DATA=/path/to/data OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_relight.py
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

from _bench import DATA, names, write_csv  # noqa: E402

from btftorch import relight  # noqa: E402
from btftorch.geometry import config_directions, spread_subset  # noqa: E402
from btftorch.metrics import psnr, ssim  # noqa: E402
from btftorch.samplesets import read_sampleset  # noqa: E402


def gained(predicted: torch.Tensor, captured: torch.Tensor) -> torch.Tensor:
    """Each predicted image (N, C, H, W) times its least-squares gain onto the capture."""
    gain = (predicted * captured).sum((1, 2, 3)) / predicted.square().sum((1, 2, 3)).clamp_min(1e-12)
    return predicted * gain[:, None, None, None]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(DATA))
    p.add_argument("--items", default="item1,item6,item7")
    p.add_argument("--lights", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/bench_relight")
    args = p.parse_args(argv)
    rows = []
    print("item   method  lights  heldout  psnr_db  ssim    time_s")
    for item in names(args.items):
        folder = Path(args.data) / "rti" / item
        if not folder.is_dir():
            print(f"{item}: {folder} absent, skipped")
            continue
        samples = read_sampleset(folder)
        lights = config_directions(samples.configs)[0].float()
        chosen = spread_subset(lights, args.lights, seed=args.seed)
        held = torch.tensor([i for i in range(len(samples)) if i not in set(chosen.tolist())])
        captured = samples.images[held].clamp(0, 1)
        for method in ("lambert", "ptm"):
            t0 = time.perf_counter()
            if method == "lambert":
                predicted = relight.relight_lambert(
                    relight.fit_lambert(samples.images[chosen], lights[chosen]), lights[held]
                )
            else:
                predicted = relight.relight_ptm(relight.fit_ptm(samples.images[chosen], lights[chosen]), lights[held])
            elapsed = time.perf_counter() - t0
            predicted = gained(predicted, captured).clamp(0, 1)
            row = {
                "item": item,
                "method": method,
                "lights": args.lights,
                "seed": args.seed,
                "heldout": len(held),
                "psnr_db": psnr(predicted, captured),
                "ssim": ssim(predicted, captured),
                "time_s": elapsed,
            }
            rows.append(row)
            print(
                f"{item:6s} {method:7s} {args.lights:6d}  {len(held):7d}  {row['psnr_db']:7.2f}  {row['ssim']:.4f}  "
                f"{elapsed:6.2f}"
            )
    write_csv(Path(args.out) / "bench_relight.csv", list(rows[0]) if rows else ["item"], rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
