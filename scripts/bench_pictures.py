#!/usr/bin/env python
"""Benchmark of the pictures every job writes (btftorch.viz): seconds per PNG, median of --repeats.

Each picture of a run is drawn with random content of the run's shape: the contact sheet and a map sheet
(classes, weights, residual) of --counts samples of --size x --size, and the height, height-error, normals-error
and energy pictures of one map. --baseline DIR: a copy of an older btftorch (the folder holding its package) is
timed too, in a process of its own.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_pictures.py
      ... --baseline /tmp/before       (e.g. git archive OLD btftorch | tar -x -C /tmp/before)
Writes bench_pictures.csv / .png in --out (atomically).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ["code", "picture", "count", "size", "seconds", "bytes"]


def _time(draw, path: Path, repeats: int) -> tuple[float, int]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        draw(path)
        times.append(time.perf_counter() - start)
    return statistics.median(times), path.stat().st_size


def measure(counts: list[int], size: int, repeats: int) -> list[dict]:
    """Rows of FIELDS (code left blank) for the btftorch.viz this process imports."""
    import torch

    from btftorch import viz

    gen = torch.Generator().manual_seed(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "picture.png"
        for count in counts:
            images = torch.rand(count, 3, size, size, generator=gen)
            configs = torch.rand(count, 4, generator=gen) * 90
            sheets = {
                "contact_sheet": lambda p: viz.contact_sheet(p, images, configs, title="samples"),
                "map_sheet": lambda p: viz.map_sheet(p, images[:, 0], configs, label=viz.WEIGHT_LABEL, vmin=0, vmax=1),
            }
            for name, draw in sheets.items():
                seconds, size_b = _time(draw, out, repeats)
                rows.append(dict(picture=name, count=count, size=size, seconds=seconds, bytes=size_b))
        height = torch.rand(size, size, generator=gen)
        normals = torch.nn.functional.normalize(torch.rand(3, size, size, generator=gen), dim=0)
        energy = [dict(level=i // 40, stage=1, energy=1.0 / (i + 1)) for i in range(120)]
        singles = {
            "height_picture": lambda p: viz.height_picture(p, height),
            "height_error_picture": lambda p: viz.height_error_picture(p, height, 0.9 * height),
            "normals_picture": lambda p: viz.normals_picture(p, normals, normals.flip(1)),
            "energy_plot": lambda p: viz.energy_plot(p, energy),
        }
        for name, draw in singles.items():
            seconds, size_b = _time(draw, out, repeats)
            rows.append(dict(picture=name, count=1, size=size, seconds=seconds, bytes=size_b))
    return rows


def _chart(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from _bench import save_png

    codes = sorted({r["code"] for r in rows}, key=lambda c: c != "before")
    labels = sorted({(r["picture"], r["count"]) for r in rows}, key=lambda k: (k[1] == 1, k[1], k[0]))
    fig, ax = plt.subplots(figsize=(9, 4.5), layout="constrained")
    width = 0.8 / len(codes)
    for j, code in enumerate(codes):
        seconds = {(r["picture"], r["count"]): r["seconds"] for r in rows if r["code"] == code}
        ax.bar([i + j * width for i in range(len(labels))], [seconds.get(k, 0) for k in labels], width, label=code)
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(labels))])
    ax.set_xticklabels([f"{p}\n({c})" if c > 1 else p for p, c in labels], rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("seconds per PNG (median)")
    ax.legend()
    save_png(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--counts", default="4,24,48", help="samples on a sheet")
    parser.add_argument("--size", type=int, default=128, help="texels a side")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--baseline", help="folder holding an older btftorch package, timed as 'before'")
    parser.add_argument("--out", default="outputs/bench_pictures")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT / "scripts"))
    from _bench import ints, write_csv

    if args.worker:
        print(json.dumps(measure(ints(args.counts), args.size, args.repeats)))
        return
    rows = [dict(r, code="now") for r in measure(ints(args.counts), args.size, args.repeats)]
    if args.baseline:
        argv = [sys.executable, __file__, "--worker", "--counts", args.counts, "--size", str(args.size)]
        env = dict(os.environ, PYTHONPATH=str(Path(args.baseline).resolve()))
        done = subprocess.run([*argv, "--repeats", str(args.repeats)], env=env, capture_output=True, text=True)
        if done.returncode:
            sys.exit(done.stderr)
        rows += [dict(r, code="before") for r in json.loads(done.stdout.splitlines()[-1])]
    for r in rows:
        print(
            f"{r['code']:>6}  {r['picture']:<22} {r['count']:>3} x {r['size']}^2  {r['seconds']:.3f} s  {r['bytes']} B"
        )
    out = Path(args.out)
    write_csv(out / "bench_pictures.csv", FIELDS, rows)
    _chart(rows, out / "bench_pictures.png")
    print(f"wrote {out / 'bench_pictures.csv'} and .png")


if __name__ == "__main__":
    main()
