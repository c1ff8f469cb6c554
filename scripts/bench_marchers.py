#!/usr/bin/env python
"""Quick timings of the two marchers as a job runs them (eager), for before/after checks.

* render: btftorch.render.render of the procedural stones map 256 x 256 under 27
  configurations (light theta 45, phi 0; every third of the 81 ubo81 views), shadows on;
* sphere: btftorch.surfaces.render_geometric of a unit sphere carrying that height map
  (64 texels a unit, amplitude 2 / 64), 192 x 192, perspective camera at z = 5.

One warm-up, then --repeats timed runs; prints one JSON line {label, render_s, sphere_s}
(medians). To compare two versions in one sitting, alternate them (the machine drifts):

    git archive <commit> btftorch | tar -x -C /tmp/before
    for i in 1 2 3 4 5; do
      PYTHONPATH=/tmp/before .venv/bin/python scripts/bench_marchers.py --label before
      .venv/bin/python scripts/bench_marchers.py --label after
    done

and take the median of the paired ratios.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from btftorch import conventions, datasets, render, surfaces  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--label", default="")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    truth = datasets.synthetic_truth("stones", (256, 256), seed=0)
    configs = torch.zeros(81, 4, dtype=torch.float64)
    configs[:, 0] = 45.0
    configs[:, 2:] = conventions.ubo81_degrees()
    configs = torch.deg2rad(configs).float()[::3]
    lod = surfaces.build_lod(truth.height, scale=64.0, amplitude=2.0 / 64)
    camera = surfaces.Camera(position=(0.0, 0.0, 5.0), fov=math.radians(30))
    jobs = {
        "render_s": lambda: render.render(truth.height, truth.albedo, configs),
        "sphere_s": lambda: surfaces.render_geometric(
            surfaces.sphere(1.0), lod, camera, (0.3, 0.5, 0.8), size=(192, 192), albedo=truth.albedo
        ),
    }
    out = {"label": args.label}
    for name, job in jobs.items():
        job()
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            job()
            times.append(time.perf_counter() - t0)
        out[name] = statistics.median(times)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
