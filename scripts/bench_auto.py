#!/usr/bin/env python
"""How well btfsynth.method=auto chooses on real object captures: its choice from one split of
the samples against what each candidate scores on the lights held out of every stage.

For each RTI capture (--items, default item1, item6, item7) and each --lights K (8, 16): K lights
by farthest-point spread (--seed), the others held out. First the truth: every candidate of
btfsynth.OBJECT_CANDIDATES made from all K samples and the default recovery, at every held-out
light, PSNR after one least-squares gain per image (as bench_real.py). Then the splits auto may
choose by: the product's own (configsets.holdout_split) and every interleaved fold of the same
size (each sample held out once), the height recovered from the kept samples each time. On
each split, the candidate with the best held-out PSNR ("plain") and auto's choice
(btfsynth.select_method with the capture's default, btfsynth.AUTO_DEFAULT), each with its loss
against the best candidate on the truth.

Writes truth.csv (item, lights, candidate, PSNR), splits.csv (one row per split: the held-out
samples, both choices and losses, every candidate's held-out score) and splits.png (the loss
of each split's choice, plain and auto, per capture).

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_auto.py --data DATA
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

from _bench import DATA, ints, names, save_png, write_csv  # noqa: E402
from bench_real import gained, spread  # noqa: E402

from btftorch import btfsynth, hfs  # noqa: E402
from btftorch.btfsynth_methods import synthesize_btf  # noqa: E402
from btftorch.config import BtfsynthConfig, SolverConfig  # noqa: E402
from btftorch.configsets import auto_holdout, holdout_split  # noqa: E402
from btftorch.samplesets import read_sampleset  # noqa: E402

TRUTH_FIELDS = ["item", "lights", "candidate", "psnr_db", "time_s"]
SPLIT_FIELDS = ["item", "lights", "split", "held", "plain", "plain_loss_db", "auto", "auto_loss_db", "scores"]
#: Held-out lights predicted at once (bounds the memory of block copying at full size).
BATCH = 8


def truth_scores(samples, held, fit) -> dict[str, float]:
    """Every candidate's PSNR (dB, after one gain per image) on the held-out captures."""
    scores = {}
    for method, shading in btfsynth.OBJECT_CANDIDATES:
        t0, errors, count = time.perf_counter(), 0.0, 0
        for start in range(0, len(held), BATCH):
            part = held.subset(torch.arange(start, min(start + BATCH, len(held))))
            predicted = synthesize_btf(
                part.configs,
                samples.images,
                samples.configs,
                method=method,
                shading=shading,
                **_surface(fit),
            )[0]
            captured = part.images.clamp(0, 1)
            errors += (gained(predicted.float().clamp(0, 1), captured).clamp(0, 1) - captured).square().sum().item()
            count += captured.numel()
        scores[f"{method}/{shading}"] = (
            (10 * torch.log10(torch.tensor(count / errors))).item(),
            time.perf_counter() - t0,
        )
    return scores


def _surface(fit) -> dict:
    return dict(
        height=fit.height,
        albedo=fit.albedo,
        brdf=fit.brdf,
        normals=fit.normals,
        interreflection=fit.interreflection,
        light_distance=fit.light_distance,
        periodic=False,
        rotate=False,
        progress=False,
    )


def splits(count: int) -> list[tuple[str, torch.Tensor]]:
    """The product's split of `count` samples and every interleaved fold of its size."""
    held = holdout_split(torch.zeros(count, 4), auto_holdout(BtfsynthConfig().holdout, count, capture="object"))[1]
    folds = count // len(held)
    return [("product", held)] + [(f"fold {f}", torch.arange(f, count, folds)) for f in range(folds)]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=str(DATA))
    parser.add_argument("--items", type=names, default=["item1", "item6", "item7"])
    parser.add_argument("--lights", type=ints, default=[8, 16])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="outputs/bench_auto")
    args = parser.parse_args(argv)
    out = Path(args.out)
    truth_rows, split_rows = [], []
    for item in args.items:
        folder = Path(args.data) / "rti" / item
        if not folder.is_dir():
            print(f"{item}: {folder} absent, skipped")
            continue
        captures = read_sampleset(folder)
        for lights in args.lights:
            chosen = spread(captures.configs, lights, args.seed)
            samples = captures.subset(chosen)
            held = captures.subset(torch.tensor([i for i in range(len(captures)) if i not in set(chosen.tolist())]))
            recovered = hfs.recover(samples, SolverConfig(), capture="object")
            truth = truth_scores(samples, held, recovered)
            best = max(v[0] for v in truth.values())
            for candidate, (value, seconds) in truth.items():
                truth_rows.append(dict(item=item, lights=lights, candidate=candidate, psnr_db=value, time_s=seconds))
                print(
                    f"{item} {lights:2d} lights, held out of every stage: {candidate:20s} {value:6.2f} dB", flush=True
                )
            for name, out_of in splits(lights):
                keep = torch.tensor([i for i in range(lights) if i not in set(out_of.tolist())])
                kept = samples.subset(keep)
                # as btfsynth.choose_method refits: with the whole recovery's model (its lights' distance)
                fit = hfs.recover(kept, SolverConfig(), capture="object", like=recovered)
                choice, scores = btfsynth.select_method(
                    kept.images,
                    kept.configs,
                    samples.images[out_of],
                    samples.configs[out_of],
                    candidates=btfsynth.OBJECT_CANDIDATES,
                    default=btfsynth.AUTO_DEFAULT["object"],
                    **_surface(fit),
                )
                plain, auto = max(scores, key=scores.get), "/".join(choice)
                row = dict(item=item, lights=lights, split=name, held=" ".join(map(str, out_of.tolist())))
                row.update(
                    plain=plain, plain_loss_db=truth[plain][0] - best, auto=auto, auto_loss_db=truth[auto][0] - best
                )
                row["scores"] = " ".join(f"{k}={v:.2f}" for k, v in scores.items())
                split_rows.append(row)
                print(
                    f"{item} {lights:2d} lights, {name:8s} held {row['held']:12s}: plain {plain} "
                    f"({row['plain_loss_db']:+.2f} dB), auto {auto} ({row['auto_loss_db']:+.2f} dB)",
                    flush=True,
                )
    write_csv(out / "truth.csv", TRUTH_FIELDS, truth_rows)
    write_csv(out / "splits.csv", SPLIT_FIELDS, split_rows)
    chart(split_rows, out / "splits.png")
    for kind in ("plain", "auto"):
        losses = [r[f"{kind}_loss_db"] for r in split_rows]
        if losses:
            print(
                f"{kind}: mean loss {sum(losses) / len(losses):+.2f} dB over {len(losses)} splits, "
                f"{sum(x < -0.25 for x in losses)} more than 0.25 dB below the best candidate"
            )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"wrote {out}/truth.csv, splits.csv, splits.png; peak RSS {peak:.0f} MiB")


def chart(rows: list[dict], path: Path) -> None:
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = sorted({(r["item"], r["lights"]) for r in rows})
    fig, ax = plt.subplots(figsize=(9, 4))
    for x, case in enumerate(cases):
        mine = [r for r in rows if (r["item"], r["lights"]) == case]
        for offset, kind, colour in ((-0.15, "plain", "tab:red"), (0.15, "auto", "tab:blue")):
            ax.scatter(
                [x + offset] * len(mine),
                [r[f"{kind}_loss_db"] for r in mine],
                color=colour,
                alpha=0.7,
                label=kind if x == 0 else None,
            )
    ax.set_xticks(range(len(cases)), [f"{i}\n{k} lights" for i, k in cases])
    ax.set_xlim(-0.6, len(cases) - 0.4)
    ax.axhline(0, color="gray", lw=0.8)
    ax.set_ylabel("choice's PSNR - best candidate's (dB)\non the lights held out of every stage")
    ax.set_title("auto on object captures: one point per split of the samples")
    ax.legend()
    fig.tight_layout()
    save_png(fig, path)


if __name__ == "__main__":
    main()
