#!/usr/bin/env python
"""Do the samples count? Every btfsynth method against a truth that does not share our model
(issue 18's figures).

For each suite entry (--entries, default the eight independent-truth entries
oracle_{stones,bumps,weave,cracks}_{diffuse,glossy}: Mitsuba 3 path tracing with
interreflection, 64 spp, needs btftorch[oracle]), one run of the default job's dataset and
hfs stages at --size (24 samples, lights up to 75 deg, views up to 60 deg) whose ground truth
is --heldout configurations drawn from ubo81 x ubo81 (uniformly without replacement, seeded by
--seed: spread over lights and views alike). Then, from that run (`from_run`), one btfsynth
stage per method: the registered transfer, block copying with template and with reference
shading, blend, nearest, the render of the recovery, and auto (the product's default). Per
entry and method: PSNR and SSIM on all held-out images and on the pixels in the truth's cast
shadow (the stage's own scores, btftorch.btfsynth.score), time per image, and auto's choice.
Each entry's last rows: "auto - render" (the issue's target: at least +1 dB on the median
entry, never below -0.2 dB).

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_samples.py
Smoke test:  ... scripts/bench_samples.py --entries oracle_cracks_diffuse --size 32 --heldout 12
Writes samples.csv and samples.png in --out (atomic); run folders under --out/runs.
Two halves run apart (e.g. in two processes):  ... --from-csv A/samples.csv,B/samples.csv --out C
A new recovery on the same samples and truth:  ... --dataset-from EARLIER_OUT --out NEW
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import torch  # noqa: E402
from _bench import names, save_png, write_bytes, write_csv  # noqa: E402

from btftorch.configsets import ubo81_configs  # noqa: E402

ENTRIES = [f"oracle_{f}_{v}" for v in ("diffuse", "glossy") for f in ("stones", "bumps", "weave", "cracks")]
#: (method, shading) as the btfsynth stage is asked for it.
METHODS = [
    ("residual", "template"),
    ("transfer", "template"),
    ("blockcopy", "template"),
    ("blockcopy", "reference"),
    ("blend", "template"),
    ("nearest", "template"),
    ("render", "template"),
    ("auto", "template"),
]
FIELDS = ["entry", "method", "size", "heldout", "psnr_db", "ssim", "psnr_shadow_db", "ssim_shadow", "shadow_share"]
FIELDS += ["time_per_image_s", "time_select_s", "chosen", "auto_scores", "normal_error_deg", "time_truth_s"]


def heldout_configs(count: int, seed: int) -> torch.Tensor:
    """`count` configurations (degrees) of ubo81 x ubo81, drawn uniformly without replacement."""
    grid = ubo81_configs().double()
    order = torch.randperm(len(grid), generator=torch.Generator().manual_seed(seed))
    return grid[order[:count].sort().values]


def run_job(overrides: list[str], run_dir: Path) -> dict:
    """One pipeline run of the packaged config with `overrides`; its metrics.json."""
    from hydra import compose, initialize_config_module

    from btftorch import app, pipeline

    app.register_configs()
    with initialize_config_module(version_base="1.3", config_module="btftorch.conf"):
        cfg = app.to_config(compose(config_name="config", overrides=[*overrides, "overwrite=true", "resume=false"]))
    pipeline.run(cfg, run_dir)
    return json.loads((run_dir / "metrics.json").read_text())


def part_entry(entry: str, args, configs_file: Path) -> list[dict]:
    runs = Path(args.out) / "runs" / entry
    base_dir = runs / "base"
    common = [f"suite={entry}", f"dataset.size=[{args.size},{args.size}]", f"configs={configs_file}"]
    t0 = time.perf_counter()
    earlier = Path(args.dataset_from) / "runs" / entry / "base" if args.dataset_from else None
    if args.reuse_base and (base_dir / "metrics.json").is_file():
        base = json.loads((base_dir / "metrics.json").read_text())
    elif earlier is not None:
        # The same samples and truth (Mitsuba's renders take most of an entry's time), a new
        # recovery: later jobs read them from this run, so they are linked in.
        base = run_job([*common, "stages=[hfs]", f"from_run={earlier}"], base_dir)
        for part in ("samples", "ground_truth"):
            (base_dir / part).symlink_to((earlier / part).resolve(), target_is_directory=True)
    else:
        base = run_job([*common, "stages=[dataset,hfs]"], base_dir)
    skipped = base.get("stages", {}).get("dataset", {}).get("skipped")
    if skipped:
        print(f"{entry}: skipped ({skipped})", flush=True)
        return []
    time_base = time.perf_counter() - t0
    normal_error = base["stages"]["hfs"].get("accuracy", {}).get("normal_error_deg")
    print(f"{entry}: dataset and hfs {time_base:.0f} s, normal error {normal_error}", flush=True)
    rows = []
    for method, shading in [m for m in METHODS if m[0] in args.methods]:
        label = method if method in ("auto", "render", "nearest", "transfer", "residual") else f"{method}/{shading}"
        run_dir = runs / label.replace("/", "_")
        metrics = run_job(
            [
                *common,
                "stages=[btfsynth]",
                f"from_run={base_dir}",
                f"btfsynth.method={method}",
                f"btfsynth.shading={shading}",
            ],
            run_dir,
        )
        b = metrics["stages"]["btfsynth"]
        acc = b.get("accuracy", {})
        row = dict(
            entry=entry,
            method=label,
            size=args.size,
            heldout=args.heldout,
            psnr_db=acc.get("psnr_db"),
            ssim=acc.get("ssim"),
            psnr_shadow_db=acc.get("psnr_shadow_db"),
            ssim_shadow=acc.get("ssim_shadow"),
            shadow_share=acc.get("shadow_share"),
            time_per_image_s=b["time_synthesis_s"] / max(1, b["configs"]),
            time_select_s=b.get("time_select_s"),
            chosen=f"{b['method']}/{b['shading']}",
            auto_scores=" ".join(f"{k}={v:.2f}" for k, v in b.get("auto_scores_db", {}).items()),
            normal_error_deg=normal_error,
            time_truth_s=time_base,
        )
        rows.append(row)
        print(
            f"  {entry:24s} {label:20s} {row['psnr_db']:6.2f} dB  SSIM {row['ssim']:.4f}  "
            f"shadow {row['psnr_shadow_db'] or float('nan'):6.2f} dB  {row['time_per_image_s']:.3f} s/image"
            + (f"  chose {row['chosen']} ({row['auto_scores']})" if method == "auto" else ""),
            flush=True,
        )
    by = {r["method"]: r for r in rows}
    if "auto" not in by or "render" not in by:
        return rows
    gap = by["auto"]["psnr_db"] - by["render"]["psnr_db"]
    rows.append(dict(entry=entry, method="auto - render", size=args.size, heldout=args.heldout, psnr_db=gap))
    print(f"  {entry:24s} auto - render        {gap:+6.2f} dB", flush=True)
    return rows


def chart(out: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = list(dict.fromkeys(r["entry"] for r in rows))
    labels = [m for m in dict.fromkeys(r["method"] for r in rows) if not m.endswith("- render")]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(14, 5))
    width = 0.8 / len(labels)
    for j, label in enumerate(labels):
        values = [next((r["psnr_db"] for r in rows if r["entry"] == e and r["method"] == label), 0) for e in entries]
        ax.bar([i + j * width for i in range(len(entries))], values, width, label=label)
        points = [r for r in rows if r["method"] == label]
        bx.scatter([r["time_per_image_s"] for r in points], [r["psnr_db"] for r in points], label=label, s=18)
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(entries))])
    ax.set_xticklabels([e.replace("oracle_", "") for e in entries], rotation=30, ha="right")
    low = min(r["psnr_db"] for r in rows if r["method"] in labels)
    ax.set_ylim(max(0, low - 2), None)
    ax.set_ylabel("held-out PSNR (dB)")
    ax.set_title("independent truth (Mitsuba 3, interreflection)")
    ax.legend(fontsize=7)
    bx.set_xscale("log")
    bx.set_xlabel("time per image (s)")
    bx.set_ylabel("held-out PSNR (dB)")
    bx.set_title("speed against accuracy, every entry")
    fig.tight_layout()
    save_png(fig, out / "samples.png")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--entries", type=names, default=ENTRIES)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--heldout", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "outputs" / "bench_samples"))
    p.add_argument("--methods", type=names, default=sorted({m for m, _ in METHODS}), help="of METHODS (comma list)")
    p.add_argument("--reuse-base", action="store_true", help="an entry's finished base run in --out is not run again")
    p.add_argument(
        "--dataset-from", default="", help="an earlier --out of these entries and size: its samples and truth, hfs anew"
    )
    p.add_argument("--from-csv", type=names, default=[], help="no runs: join these samples.csv files, chart them")
    args = p.parse_args(argv)
    if args.from_csv:
        return summarise(Path(args.out), [row for path in args.from_csv for row in read_rows(Path(path))])
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    configs_file = out / f"heldout_{args.heldout}_seed{args.seed}.csv"
    table = "theta_l,phi_l,theta_v,phi_v\n" + "".join(
        ",".join(f"{v:.12g}" for v in row) + "\n" for row in heldout_configs(args.heldout, args.seed).tolist()
    )
    write_bytes(configs_file, table.encode())
    rows = []
    for entry in args.entries:
        rows += part_entry(entry, args, configs_file)
        write_csv(out / "samples.csv", FIELDS, rows)
    return summarise(out, rows)


def read_rows(path: Path) -> list[dict]:
    """The rows of a samples.csv, numbers as floats."""
    import csv

    def value(text: str):
        try:
            return float(text)
        except ValueError:
            return text or None

    with path.open() as fh:
        return [{k: value(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def summarise(out: Path, rows: list[dict]) -> int:
    """samples.csv and samples.png of all rows, and the issue's figure: auto - render."""
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "samples.csv", FIELDS, rows)
    gaps = [r["psnr_db"] for r in rows if r["method"] == "auto - render"]
    if gaps:
        print(f"auto - render: median {statistics.median(gaps):+.2f} dB, lowest {min(gaps):+.2f} dB over {len(gaps)}")
        chart(out, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
