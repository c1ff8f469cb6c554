#!/usr/bin/env python
"""The compact BTF file (btftorch.dfmf.write_ubo2014_dfmf): size, error and access time.

A BTF made by btftorch's renderer: the default stones material
(btftorch.datasets.synthetic_truth, seed 0) over ubo81 lights x ubo81 views at --size, written
as a float32 EXR folder with manifest.json one view at a time (kept in --work and reused by a
later run of the same size). For each of --components it is written as a Bonn DFMF file
(btf_to_dfmf: the channels decorrelated by their principal colour axes, one SVD per channel,
``--components`` in all shared among them by singular value, float16 factors) and measured:

* size_pct: the file's bytes over the bytes of the float32 folder (every file in it), percent;
* psnr_db: PSNR of the decoded file against the folder over all images (peak 1, a white
  Lambertian texel facing the light; dfmf.dfmf_error);
* write_s: wall time of btf_to_dfmf (reading the folder's EXRs included);
* image_ms, texel_ms: median time of --reads random read_ubo2014_image (one light x view) and
  read_ubo2014_texel (every configuration of one texel) calls, each opening the file.

The issue's target: under 5 % of the float32 folder's size at 40 dB or more.
Outputs in --out: bench_btffile.csv (one row per component count) and bench_btffile.png
(PSNR against size share), written atomically.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_btffile.py
Check:  ... scripts/bench_btffile.py --size 64
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

from _bench import ints, save_png, write_csv  # noqa: E402

from btftorch import dfmf, ubo2014  # noqa: E402
from btftorch.conventions import ubo81_degrees  # noqa: E402
from btftorch.datasets import synthetic_truth  # noqa: E402
from btftorch.geometry import all_pairs  # noqa: E402
from btftorch.io import write_exr  # noqa: E402
from btftorch.render import render  # noqa: E402
from btftorch.samplesets import MANIFEST_NAME, sample_names, write_manifest  # noqa: E402

TARGET_PCT, TARGET_DB = 5.0, 40.0
FIELDS = ["size", "components", "file_bytes", "folder_bytes", "size_pct", "psnr_db", "write_s", "image_ms", "texel_ms"]


def make_btf(folder: Path, size: int) -> None:
    """The stones BTF as a float32 EXR folder, rendered and written one view at a time (a
    256 x 256 BTF is 5 GiB of float32); the manifest goes last, so a folder that has one is
    complete and is reused."""
    if (folder / MANIFEST_NAME).is_file():
        print(f"reusing {folder}")
        return
    truth = synthetic_truth("stones", (size, size), seed=0)
    directions = ubo81_degrees()
    configs = torch.deg2rad(all_pairs(directions, directions))
    names = sample_names(configs, "exr")
    n_l = len(directions)
    t0 = time.perf_counter()
    for v in range(len(directions)):
        rows = slice(v * n_l, (v + 1) * n_l)
        images = render(truth.height, truth.albedo, configs[rows], brdf=truth.brdf, boundary=truth.boundary).images
        for name, image in zip(names[rows], images):
            write_exr(folder / name, image)
        print(f"rendered view {v + 1}/{len(directions)}  {time.perf_counter() - t0:7.1f} s", flush=True)
    meta = {"material": "stones", "seed": 0, "made_by": "scripts/bench_btffile.py"}
    write_manifest(folder, names, configs, size=(3, size, size), meta=meta)


def median_ms(read, path: Path, arguments: list[list[int]]) -> float:
    """Median wall time of ``read(path, *a)`` over the arguments, milliseconds: each call opens
    the file, as a viewer asking for one image or texel would."""
    times = []
    for a in arguments:
        t0 = time.perf_counter()
        read(path, *a)
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def measure(folder: Path, path: Path, size: int, components: int, reads: int) -> dict:
    t0 = time.perf_counter()
    file_bytes = dfmf.btf_to_dfmf(folder, path, components=components)
    write_s = time.perf_counter() - t0
    error = dfmf.dfmf_error(folder, path)
    gen = torch.Generator().manual_seed(components)
    pairs = torch.randint(0, 81, (reads, 2), generator=gen).tolist()
    texels = torch.randint(0, size, (reads, 2), generator=gen).tolist()
    return {
        "size": size,
        "components": components,
        "file_bytes": file_bytes,
        "folder_bytes": round(file_bytes / error["size_ratio"]),
        "size_pct": 100 * error["size_ratio"],
        "psnr_db": error["psnr_db"],
        "write_s": write_s,
        "image_ms": median_ms(ubo2014.read_ubo2014_image, path, pairs),
        "texel_ms": median_ms(ubo2014.read_ubo2014_texel, path, texels),
    }


def chart(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["size_pct"] for r in rows], [r["psnr_db"] for r in rows], "o-")
    for r in rows:
        ax.annotate(str(r["components"]), (r["size_pct"], r["psnr_db"]), textcoords="offset points", xytext=(4, -10))
    ax.axvline(TARGET_PCT, color="grey", linestyle="--")
    ax.axhline(TARGET_DB, color="grey", linestyle="--")
    ax.set_xlabel("DFMF file size, % of the float32 EXR folder")
    ax.set_ylabel("PSNR (dB, peak 1)")
    ax.set_title(f"stones BTF, 81 x 81 at {rows[0]['size']} px: components in all")
    fig.tight_layout()
    save_png(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--components", default="96,192,384,768,1536", help="components in all (the channels share them)")
    p.add_argument("--reads", type=int, default=20, help="random image and texel reads timed per file")
    p.add_argument("--work", default=None, help="where the BTF folder and files go (default: the temp folder)")
    p.add_argument("--out", default="outputs/bench_btffile")
    args = p.parse_args(argv)
    work = Path(args.work or tempfile.gettempdir()) / f"btftorch_bench_btffile_stones{args.size}"
    folder = work / "btf"
    make_btf(folder, args.size)
    rows = []
    print("components  size_pct  psnr_db  write_s  image_ms  texel_ms")
    for k in ints(args.components):
        row = measure(folder, work / f"stones_k{k}.btf", args.size, k, args.reads)
        rows.append(row)
        print(
            f"{k:10d}  {row['size_pct']:8.3f}  {row['psnr_db']:7.2f}  {row['write_s']:7.1f}  "
            f"{row['image_ms']:8.2f}  {row['texel_ms']:8.2f}",
            flush=True,
        )
    out = Path(args.out)
    write_csv(out / "bench_btffile.csv", FIELDS, rows)
    chart(rows, out / "bench_btffile.png")
    met = [r["components"] for r in rows if r["size_pct"] < TARGET_PCT and r["psnr_db"] >= TARGET_DB]
    print(f"target (< {TARGET_PCT:g} % at >= {TARGET_DB:g} dB) met by components: {met or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
