#!/usr/bin/env python
"""btftorch on real fixed-view captures: normal accuracy (DiLiGenT), relighting (RTI) and the
time/error trade-off of the solver.

Parts (--part, default all):
- diligent: for each DiLiGenT object (pot2, goblet, reading) and each --lights K (4, 8, 16, 32),
  K of the 96 lights picked by farthest-point spread (btftorch.geometry.spread_subset, --seed);
  mean and median angular error (degrees) inside mask & |normal_gt| > 0.5 of (a) per-pixel
  least-squares photometric stereo from the same K (no trimming, no integration), (b) the
  default recovery hfs.recover(subset, SolverConfig(), capture="object"): its written normals
  (surface_normals) and its height's normals (height_normals), with the time of recover; and
  once per object (c) per-pixel least squares on all 96 lights. Writes diligent.csv and
  diligent_lights.png (error against K, one panel per object, LS-96 dashed).
- rti: for each RTI capture (item1, item6, item7), --rti-lights spread lights (--seed) as
  samples, every other light held out. PSNR (dB, linear, peak 1) and SSIM over all pixels of
  each held-out prediction after one least-squares gain per image (as bench_relight.py):
  least-squares Lambert relighting, PTM, the render of the default recovery (its height,
  albedo, BRDF and surface normals, boundary clamp), the registered methods on that recovery
  (transfer, residual, hybrid), and the default pipeline's BTF
  (stages dataset, hfs, btfsynth with dataset.lights, configs = the held-out lights), and
  the blend of the nearest samples. Targets: the best per-pixel baseline + 1 dB for the
  render, + 2 dB for the pipeline (issue 17); the pipeline's BTF (auto) + 1 dB over the best
  of blend, render and PTM (issue 18). Writes rti.csv (rti_K.csv for K lights other than 8)
  and rti_per_image_K.csv (each held-out image's PSNR for PTM and the registered methods, its light's
  elevation and the distance to the nearest sample light). Where the error is, per method: the
  share of the squared error in the worst 1 % of (pixel, held-out image) pairs, the share of
  those the prediction is darker than the capture, and the PSNR were they exact.
- tradeoff: DiLiGenT pot2, 8 spread lights, downsample 1, 2, 4 (datasets.folder_dataset):
  photometric (the default on an object) and hfs with max_iter 10 and 40; mean angular error of
  the written normals against the downsampled measured normals, and the time of hfs.recover.
  Writes tradeoff.csv and tradeoff.png (time, log, against error).

Data: $BTFTORCH_DATA (default ./data) /diligent/<object> and /rti/<item>.
Outputs (atomic) in --out (outputs/bench_real); the pipeline runs in --out/pipeline/<item>.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_real.py
One part:  ... scripts/bench_real.py --part rti
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

from _bench import DATA, ints, names, save_png, write_bytes, write_csv  # noqa: E402

from btftorch import btfsynth_methods, datasets, hfs, relight  # noqa: E402
from btftorch.config import SolverConfig  # noqa: E402
from btftorch.geometry import config_directions, spread_subset  # noqa: E402
from btftorch.io import read_normal_map  # noqa: E402
from btftorch.metrics import angular_error, psnr, ssim  # noqa: E402
from btftorch.photometric import light_matrix, near_light_ratio, photometric_stereo, raised  # noqa: E402
from btftorch.render import render  # noqa: E402
from btftorch.samplesets import read_sampleset  # noqa: E402

DILIGENT_FIELDS = ["object", "lights", "seed", "method", "mean_deg", "median_deg", "pixels", "time_s", "solver"]
RTI_FIELDS = [
    "item",
    "method",
    "lights",
    "seed",
    "heldout",
    "psnr_db",
    "ssim",
    "target_db",
    "met",
    "missed_by_db",
    "time_s",
    "time_recover_s",
    "time_render_s",
    "time_total_s",
    "pipeline_psnr_db",
    "pipeline_ssim",
    "pipeline_method",
    "solver",
    "light_distance",
    "response",
    "samples_target_db",
    "samples_met",
    "worst_share",
    "worst_darker",
    "psnr_without_worst_db",
]
PER_IMAGE_FIELDS = ["item", "method", "theta_l_deg", "nearest_sample", "psnr_db", "share"]
TRADEOFF_FIELDS = ["object", "downsample", "size", "lights", "seed", "method", "max_iter", "mean_deg", "median_deg"]
TRADEOFF_FIELDS += ["pixels", "time_s"]


def gained(predicted: torch.Tensor, captured: torch.Tensor) -> torch.Tensor:
    """Each predicted image (N, C, H, W) times its least-squares gain onto the capture (bench_relight.py)."""
    gain = (predicted * captured).sum((1, 2, 3)) / predicted.square().sum((1, 2, 3)).clamp_min(1e-12)
    return predicted * gain[:, None, None, None]


def spread(configs: torch.Tensor, count: int, seed: int) -> torch.Tensor:
    """The indices of `count` spread lights, as the pipeline's dataset.lights picks them."""
    chosen = spread_subset(config_directions(configs.double())[0], count, seed=seed)
    assert torch.equal(chosen, datasets.spread_lights(configs, count, seed=seed)[0])
    return chosen


def errors(normals: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor) -> dict:
    err = angular_error(normals.float(), truth.float(), mask).double()
    return dict(mean_deg=err.mean().item(), median_deg=err.median().item(), pixels=int(mask.sum()))


#: The worst share of (pixel, held-out image) pairs whose part of the squared error is reported.
WORST = 0.01


def score(predicted: torch.Tensor, captured: torch.Tensor) -> dict:
    """PSNR and SSIM after the gain; and where the error is: the share of the squared error in
    the WORST 1 % of (pixel, image) pairs, the share of those the prediction is darker than the
    capture (a glint it missed), and the PSNR were they exact."""
    predicted = gained(predicted.float(), captured).clamp(0, 1)
    difference = (predicted - captured).mean(1).flatten()
    error = (predicted - captured).square().mean(1).flatten()
    worst = error.argsort(descending=True)[: max(1, int(WORST * error.numel()))]
    rest = error.sum() - error[worst].sum()
    return dict(
        psnr_db=psnr(predicted, captured),
        ssim=ssim(predicted, captured),
        worst_share=float(error[worst].sum() / error.sum().clamp_min(1e-20)),
        worst_darker=float((difference[worst] < 0).float().mean()),
        psnr_without_worst_db=float(10 * torch.log10(error.numel() / rest.clamp_min(1e-20))),
    )


def timed(fn, *a, **kw):
    t0 = time.perf_counter()
    value = fn(*a, **kw)
    return value, time.perf_counter() - t0


# ----------------------------------------------------------------------------- diligent


def part_diligent(args) -> list[dict]:
    rows = []
    print("object  lights  method            mean_deg  median_deg  time_s")

    def show(r):
        print(
            f"{r['object']:7s} {r['lights']:6d}  {r['method']:16s}  {r['mean_deg']:8.2f}  {r['median_deg']:10.2f}  "
            f"{r['time_s']:6.2f}",
            flush=True,
        )

    for obj in args.objects:
        folder = Path(args.data) / "diligent" / obj
        if not folder.is_dir():
            print(f"{obj}: {folder} absent, skipped")
            continue
        s = read_sampleset(folder)
        truth = read_normal_map(folder / "normal_gt.exr")
        mask = truth.norm(dim=0) > 0.5
        if s.mask is not None:
            mask &= s.mask
        base = dict(object=obj, seed=args.seed)
        (normals, _), elapsed = timed(photometric_stereo, s.images, light_matrix(s.configs), s.light_intensity)
        rows.append(dict(base, lights=len(s), method="ls_all", **errors(normals, truth, mask), time_s=elapsed))
        show(rows[-1])
        for k in args.lights:
            sub = s.subset(spread(s.configs, k, args.seed))
            (normals, _), elapsed = timed(
                photometric_stereo, sub.images, light_matrix(sub.configs), sub.light_intensity
            )
            rows.append(dict(base, lights=k, method="ls", **errors(normals, truth, mask), time_s=elapsed))
            show(rows[-1])
            rec, elapsed = timed(hfs.recover, sub, SolverConfig(), capture="object")
            for method, n in (("btftorch_surface", rec.surface_normals()), ("btftorch_height", rec.height_normals())):
                rows.append(
                    dict(base, lights=k, method=method, **errors(n, truth, mask), time_s=elapsed, solver=rec.method)
                )
                show(rows[-1])
    return rows


def chart_diligent(out: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objects = list(dict.fromkeys(r["object"] for r in rows))
    fig, axes = plt.subplots(1, len(objects), figsize=(4.6 * len(objects), 3.8), squeeze=False)
    styles = {"ls": ("LS-K (per pixel)", "C0"), "btftorch_surface": ("btftorch normals", "C1")}
    styles["btftorch_height"] = ("btftorch from height", "C2")
    for ax, obj in zip(axes[0], objects):
        mine = [r for r in rows if r["object"] == obj]
        for method, (label, color) in styles.items():
            pts = sorted((r["lights"], r["mean_deg"]) for r in mine if r["method"] == method)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=label, color=color)
        for r in mine:
            if r["method"] == "ls_all":
                ax.axhline(r["mean_deg"], ls="--", color="k", lw=1, label=f"LS-{r['lights']}")
        ax.set_xscale("log", base=2)
        ticks = sorted({r["lights"] for r in mine if r["method"] == "ls"})
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.set_title(obj)
        ax.set_xlabel("lights")
        ax.set_ylabel("mean angular error (deg)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_png(fig, out / "diligent_lights.png")


# ----------------------------------------------------------------------------- rti


def run_pipeline(folder: Path, held_configs: torch.Tensor, lights: int, seed: int, run_dir: Path) -> dict:
    """The default pipeline (dataset, hfs, btfsynth) on `lights` spread lights of the capture,
    the BTF made at the held-out configurations; (images in held-out order, metrics.json)."""
    from hydra import compose, initialize_config_module

    from btftorch import app, pipeline

    rows = "theta_l,phi_l,theta_v,phi_v\n" + "".join(
        ",".join(f"{v:.12f}" for v in row) + "\n" for row in torch.rad2deg(held_configs.double()).tolist()
    )
    configs_file = run_dir.parent / f"{run_dir.name}_configs.csv"
    write_bytes(configs_file, rows.encode())
    app.register_configs()
    overrides = [
        "dataset=folder",
        f"dataset.path={folder}",
        f"dataset.lights={lights}",
        f"dataset.lights_seed={seed}",
        f"configs={configs_file}",
        "stages=[dataset,hfs,btfsynth]",
        "overwrite=true",
        "resume=false",
    ]
    with initialize_config_module(version_base="1.3", config_module="btftorch.conf"):
        cfg = app.to_config(compose(config_name="config", overrides=overrides))
    returned = pipeline.run(cfg, run_dir)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics.get("time_total_s") == returned.get("time_total_s")
    btf = read_sampleset(run_dir / "btfsynth" / "btf")
    order = []
    for c in held_configs.double():
        match = ((btf.configs.double() - c).abs().max(dim=1).values < 1e-6).nonzero().flatten()
        if len(match) != 1:
            raise RuntimeError(f"{run_dir}: {len(match)} BTF images at held-out configuration {c.tolist()}")
        order.append(int(match[0]))
    return dict(images=btf.images[torch.tensor(order)], metrics=metrics, written=len(btf))


def per_image_rows(item, method, predicted, captured, held_lights, sample_lights) -> list[dict]:
    """PSNR of each held-out image (after its gain), with its light's elevation and the
    distance to the nearest sample light: where a method's error comes from."""
    fitted = gained(predicted.float(), captured).clamp(0, 1)
    mse = (fitted - captured).square().mean((1, 2, 3)).clamp_min(1e-12)
    nearest = torch.cdist(held_lights.double(), sample_lights.double()).min(1).values
    theta = torch.rad2deg(torch.acos(held_lights[:, 2].clamp(-1, 1)))
    share = mse / mse.sum()
    return [
        dict(
            item=item,
            method=method,
            theta_l_deg=float(t),
            nearest_sample=float(d),
            psnr_db=float(-10 * m.log10()),
            share=float(w),
        )
        for t, d, m, w in zip(theta, nearest, mse, share)
    ]


def part_rti(args) -> list[dict]:
    rows = []
    per_image: list[list[dict]] = []
    out = Path(args.out)
    header = "item   method    lights  heldout  psnr_db  ssim    target_db  met  missed_db  time_s  worst1%  darker"
    print(header)

    def show(r):
        target = f"{r['target_db']:9.2f}  {r['met']:3s}  {r['missed_by_db']:9.2f}" if "target_db" in r else " " * 26
        print(
            f"{r['item']:6s} {r['method']:9s} {r['lights']:6d}  {r['heldout']:7d}  {r['psnr_db']:7.2f}  "
            f"{r['ssim']:.4f}  {target}  {r['time_s']:6.2f}  {r['worst_share']:7.2f}  {r['worst_darker']:6.2f}",
            flush=True,
        )

    for item in args.items:
        folder = Path(args.data) / "rti" / item
        if not folder.is_dir():
            print(f"{item}: {folder} absent, skipped")
            continue
        s = read_sampleset(folder)
        lights = config_directions(s.configs.double())[0].float()
        chosen = spread(s.configs, args.rti_lights, args.seed)
        held = torch.tensor([i for i in range(len(s)) if i not in set(chosen.tolist())])
        captured = s.images[held].clamp(0, 1)
        base = dict(item=item, lights=args.rti_lights, seed=args.seed, heldout=len(held))
        mine = []
        fit, t_fit = timed(relight.fit_lambert, s.images[chosen], lights[chosen])
        predicted, t_pred = timed(relight.relight_lambert, fit, lights[held])
        mine.append(dict(base, method="lambert", **score(predicted, captured), time_s=t_fit + t_pred))
        fit, t_fit = timed(relight.fit_ptm, s.images[chosen], lights[chosen])
        predicted, t_pred = timed(relight.relight_ptm, fit, lights[held])
        mine.append(dict(base, method="ptm", **score(predicted, captured), time_s=t_fit + t_pred))
        per_image.append(per_image_rows(item, "ptm", predicted, captured, lights[held], lights[chosen]))
        best = max(r["psnr_db"] for r in mine)
        # The RTI target's best baseline is per pixel; issue 18's also counts the blend of samples.

        def judged(row, margin):
            row["target_db"] = best + margin
            row["met"] = "yes" if row["psnr_db"] >= row["target_db"] else "no"
            row["missed_by_db"] = max(0.0, row["target_db"] - row["psnr_db"])
            return row

        rec, t_rec = timed(hfs.recover, s.subset(chosen), SolverConfig(), capture="object")

        def rendered():
            images = render(
                rec.height,
                rec.albedo,
                s.configs[held].float(),
                brdf=rec.brdf,
                boundary="clamp",
                normals=rec.surface_normals(),
            ).images
            near = near_light_ratio(rec.surface_normals(), lights[held], rec.light_distance)
            images = images if near is None else images * near
            return raised(images, 1 / rec.response)

        predicted, t_render = timed(rendered)
        row = dict(base, method="render", **score(predicted, captured), time_s=t_rec + t_render)
        row.update(time_recover_s=t_rec, time_render_s=t_render, solver=rec.method, light_distance=rec.light_distance)
        row.update(response=rec.response)
        mine.append(judged(row, 1.0))
        for registered in btfsynth_methods.REGISTERED:
            predicted, t_registered = timed(
                lambda: btfsynth_methods.synthesize_btf(
                    s.configs[held],
                    s.images[chosen],
                    s.configs[chosen],
                    height=rec.height,
                    albedo=rec.albedo,
                    brdf=rec.brdf,
                    normals=rec.normals,
                    light_distance=rec.light_distance,
                    response=rec.response,
                    method=registered,
                    periodic=False,
                    rotate=False,
                )[0]
            )
            row = dict(base, method=registered, **score(predicted, captured), time_s=t_rec + t_registered)
            row.update(
                time_recover_s=t_rec,
                time_render_s=t_registered,
                solver=rec.method,
                light_distance=rec.light_distance,
                response=rec.response,
            )
            mine.append(judged(row, 1.0))
            per_image.append(per_image_rows(item, registered, predicted, captured, lights[held], lights[chosen]))
        predicted, t_blend = timed(
            lambda: btfsynth_methods.synthesize_btf(
                s.configs[held], s.images[chosen], s.configs[chosen], method="blend", periodic=False, rotate=False
            )[0]
        )
        mine.append(dict(base, method="blend", **score(predicted, captured), time_s=t_blend))
        result = run_pipeline(folder, s.configs[held], args.rti_lights, args.seed, out / "pipeline" / item)
        metrics = result["metrics"]
        stages = metrics.get("stages", {})
        accuracy = stages.get("btfsynth", {}).get("accuracy", {})
        row = dict(base, method="pipeline", **score(result["images"], captured), time_s=metrics["time_total_s"])
        row.update(
            time_total_s=metrics["time_total_s"],
            time_recover_s=stages.get("hfs", {}).get("time_s"),
            pipeline_psnr_db=accuracy.get("psnr_db"),
            pipeline_ssim=accuracy.get("ssim"),
            pipeline_method="/".join(
                str(stages.get("btfsynth", {}).get(k)) for k in ("method", "shading") if k in stages.get("btfsynth", {})
            ),
            solver=stages.get("hfs", {}).get("method"),
            light_distance=stages.get("hfs", {}).get("light_distance"),
            response=stages.get("hfs", {}).get("response"),
        )
        mine.append(judged(row, 2.0))
        # Issue 18's target: the product's BTF (auto) 1 dB above the best of blend, render and PTM.
        rival = max(r["psnr_db"] for r in mine if r["method"] in ("blend", "render", "ptm"))
        row.update(samples_target_db=rival + 1, samples_met="yes" if row["psnr_db"] >= rival + 1 else "no")
        for r in mine:
            show(r)
        verdict = "met" if row["samples_met"] == "yes" else f"missed by {rival + 1 - row['psnr_db']:.2f} dB"
        print(f"  {item}: pipeline (auto) {row['psnr_db']:.2f} dB, target {rival + 1:.2f} dB: {verdict}", flush=True)
        print(
            f"  {item}: recover {t_rec:.2f} s ({rec.method}), render {t_render:.2f} s; "
            f"pipeline {metrics['time_total_s']:.1f} s total, its BTF {result['written']} images, "
            f"btfsynth method {row['pipeline_method'] or '?'}, "
            f"metrics.json accuracy (no gain) PSNR {accuracy.get('psnr_db', float('nan')):.2f} dB "
            f"SSIM {accuracy.get('ssim', float('nan')):.4f}",
            flush=True,
        )
        rows += mine
    flat = [r for block in per_image for r in block]
    if flat:
        write_csv(out / f"rti_per_image_{args.rti_lights}.csv", PER_IMAGE_FIELDS, flat)
    return rows


# ----------------------------------------------------------------------------- tradeoff


def part_tradeoff(args) -> list[dict]:
    rows = []
    folder = Path(args.data) / "diligent" / args.tradeoff_object
    if not folder.is_dir():
        print(f"{folder} absent, skipped")
        return rows
    print("object  down  size     method       max_iter  mean_deg  median_deg  time_s")
    methods = [("photometric", None)] + [("hfs", m) for m in args.max_iters]
    for d in args.downsamples:
        ds = datasets.folder_dataset(str(folder), downsample=d)
        s, truth = ds.samples, ds.normals_truth
        mask = truth.norm(dim=0) > 0.5
        if s.mask is not None:
            mask &= s.mask
        sub = s.subset(spread(s.configs, args.tradeoff_lights, args.seed))
        for method, max_iter in methods:
            sc = SolverConfig(method=method) if max_iter is None else SolverConfig(method=method, max_iter=max_iter)
            rec, elapsed = timed(hfs.recover, sub, sc, capture=ds.capture)
            h, w = s.images.shape[-2:]
            row = dict(
                object=args.tradeoff_object,
                downsample=d,
                size=f"{w}x{h}",
                lights=args.tradeoff_lights,
                seed=args.seed,
                method=method,
                max_iter=max_iter if max_iter is not None else "",
                **errors(rec.surface_normals(), truth, mask),
                time_s=elapsed,
            )
            rows.append(row)
            print(
                f"{row['object']:7s} {d:4d}  {row['size']:7s}  {method:11s}  {str(row['max_iter']):>8s}  "
                f"{row['mean_deg']:8.2f}  {row['median_deg']:10.2f}  {elapsed:6.2f}",
                flush=True,
            )
    return rows


def chart_tradeoff(out: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    labels = list(dict.fromkeys((r["method"], r["max_iter"]) for r in rows))
    for i, (method, max_iter) in enumerate(labels):
        pts = sorted((r for r in rows if (r["method"], r["max_iter"]) == (method, max_iter)), key=lambda r: r["time_s"])
        label = method if max_iter == "" else f"{method} max_iter {max_iter}"
        ax.plot([r["time_s"] for r in pts], [r["mean_deg"] for r in pts], "o-", color=f"C{i}", label=label)
        for r in pts:
            ax.annotate(
                f"/{r['downsample']} ({r['size']})",
                (r["time_s"], r["mean_deg"]),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
            )
    ax.set_xscale("log")
    ax.set_xlabel("time of hfs.recover (s, log)")
    ax.set_ylabel("mean angular error (deg)")
    obj = rows[0]["object"]
    ax.set_title(f"DiLiGenT {obj}, {rows[0]['lights']} lights: time against error (labels: downsample)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_png(fig, out / "tradeoff.png")


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", default="all", help="diligent, rti, tradeoff (comma list) or all")
    p.add_argument("--data", default=str(DATA))
    p.add_argument("--objects", default="pot2,goblet,reading")
    p.add_argument("--lights", default="4,8,16,32")
    p.add_argument("--items", default="item1,item6,item7")
    p.add_argument("--rti-lights", type=int, default=8)
    p.add_argument("--tradeoff-object", default="pot2")
    p.add_argument("--tradeoff-lights", type=int, default=8)
    p.add_argument("--downsamples", default="1,2,4")
    p.add_argument("--max-iters", default="10,40")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/bench_real")
    args = p.parse_args(argv)
    args.objects, args.items, args.lights = names(args.objects), names(args.items), ints(args.lights)
    args.downsamples, args.max_iters = ints(args.downsamples), ints(args.max_iters)
    parts = ["diligent", "rti", "tradeoff"] if args.part == "all" else names(args.part)
    out = Path(args.out)
    print(f"data {args.data}; torch {torch.__version__}, {torch.get_num_threads()} threads", flush=True)
    for part in parts:
        t0 = time.perf_counter()
        print(f"== {part}", flush=True)
        if part == "diligent":
            rows = part_diligent(args)
            if rows:
                write_csv(out / "diligent.csv", DILIGENT_FIELDS, rows)
                chart_diligent(out, rows)
        elif part == "rti":
            rows = part_rti(args)
            if rows:
                write_csv(out / ("rti.csv" if args.rti_lights == 8 else f"rti_{args.rti_lights}.csv"), RTI_FIELDS, rows)
        elif part == "tradeoff":
            rows = part_tradeoff(args)
            if rows:
                write_csv(out / "tradeoff.csv", TRADEOFF_FIELDS, rows)
                chart_tradeoff(out, rows)
        else:
            raise SystemExit(f"unknown part '{part}' (diligent, rti, tradeoff, all)")
        print(f"{part}: {time.perf_counter() - t0:.0f} s; wrote {out}/{part}.*", flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak:.0f} MiB", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
