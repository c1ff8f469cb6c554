#!/usr/bin/env python
"""Block copying's candidate selection: the conflict-matrix path from how many undecided pixels.

btftorch.blockcopy picks each pass's candidates by windowed maxima over the image while many
pixels are undecided, then on the n x n matrix of their conflicts. This times one
block_copy (template and reference of the bumps family, blocks 8 and 4, search radius 16,
periodic) per image side and threshold (median of --repeats) and checks that every
threshold gives the same image. Prints a table. --profile instead profiles the regression
check's tiny scene BTF (57 targets of 32 x 32 from 6 samples, k = 3, blocks 8 and 4) and
prints where an image's time goes.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_candidates.py [--profile]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import pstats  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from btftorch import blockcopy, btfsynth_methods, configsets, datasets, render  # noqa: E402

PARTS = (
    "render",
    "block_copy",
    "match",
    "_candidates",
    "warp_reference",
    "feature_priority",
    "align_gray",
    "shade_by_template",
)


def profile() -> None:
    truth = datasets.synthetic_truth("bumps", (32, 32), seed=0)
    samples = datasets.render_samples(
        truth, configsets.sample_configs("random", 6, seed=0, max_theta_l=75, max_theta_v=60)
    )
    targets = torch.deg2rad(configsets.random_configs(57, seed=3)).double()
    options = dict(height=truth.height, albedo=truth.albedo, method="blockcopy", k=3, block_sizes=(8, 4))
    btfsynth_methods.synthesize_btf(targets[:4], samples.images, samples.configs, **options)  # warm-up
    profiler = cProfile.Profile()
    t0 = time.perf_counter()
    profiler.enable()
    btfsynth_methods.synthesize_btf(targets, samples.images, samples.configs, **options)
    profiler.disable()
    total = time.perf_counter() - t0
    stats = pstats.Stats(profiler).stats
    print(f"{1000 * total / len(targets):.1f} ms an image in all")
    for part in PARTS:
        seconds = sum(v[3] for k, v in stats.items() if k[2] == part)
        print(f"{part:18s} {1000 * seconds / len(targets):6.1f} ms an image {100 * seconds / total:5.1f} %")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sides", default="32,64,128,256")
    p.add_argument("--limits", default="1024,256,128,64")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--profile", action="store_true", help="where a tiny block-copied image's time goes")
    args = p.parse_args(argv)
    if args.profile:
        profile()
        return 0
    configs = torch.deg2rad(torch.tensor([[40.0, 30, 20, 100], [60, 200, 10, 0]]))
    default = blockcopy._SPARSE_LIMIT
    print("side  limit  time_ms  same_image")
    for side in map(int, args.sides.split(",")):
        truth = datasets.synthetic_truth("bumps", (side, side), seed=0)
        reference = render.render(truth.height, truth.albedo, configs[1:]).images[0]
        template = render.render(truth.height, torch.ones(1, side, side), configs[:1]).images[0]
        first = None
        for limit in map(int, args.limits.split(",")):
            blockcopy._SPARSE_LIMIT = limit
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                out = blockcopy.block_copy(
                    template, reference, block_sizes=(8, 4), search_radius=16, periodic=True
                ).output
                times.append(time.perf_counter() - t0)
            first = out if first is None else first
            print(f"{side:4d}  {limit:5d}  {1000 * statistics.median(times):7.1f}  {torch.equal(out, first)}")
    blockcopy._SPARSE_LIMIT = default
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
