#!/usr/bin/env python
"""Benchmark of BTF synthesis (btftorch/btfsynth_methods.py, btftorch/btfsynth.py): accuracy, speed and their trade-off.

Parts (--part, default all):
- accuracy: reconstruct mode on synthetic families with ground truth. Per family: the truth
  (procedural height, per-feature albedo, a GGX lobe), --inputs sparse samples (random lights
  up to 75 deg, views up to 60 deg, rectified), height, albedo and lobe recovered by hfs_solver.solve
  (default options), and --heldout configurations drawn from ubo81 x ubo81 (seeded). Every
  method predicts them; PSNR and SSIM (kornia) against the truth's renders, and PSNR over the
  pixels in cast shadow in the truth. Families: stones and cracks (isotropic), grooves
  (anisotropic: no rotation).
- real: the RTI captures of $BTFTORCH_DATA/rti (item1, item6; halved), --real-inputs lights
  spread over the set as samples (the former hfs_photo preset), the other lights held out.
- speed: time per 256 x 256 image (template, references, copying) for k = 1 and 3, and the
  whole ubo81 x ubo81 BTF at --full-size with and without the isotropic economy (peak RSS).
- sweep: held-out PSNR against time per image over block sizes, k and methods (stones).
- synth: synthesize mode: a 512 x 512 height grown from the recovered one (heightsynth), its
  BTF at a few configurations, and the texture statistics of btftorch.metrics between each
  output image and its nearest sample (gray); the render of the grown height is the baseline.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_btfsynth.py
Smoke test:  ... scripts/bench_btfsynth.py --quick
Writes bench_btfsynth_<part>.csv / .png in --out (atomically).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from _bench import DATA, names, reset_peak_rss, save_png, status_kib, write_csv  # noqa: E402

from btftorch import btfsynth, btfsynth_methods, heightsynth_sampler, hfs, hfs_solver, photometric, references  # noqa: E402
from btftorch.blockcopy import to_gray  # noqa: E402
from btftorch.brdf import Brdf  # noqa: E402
from btftorch.configsets import (  # noqa: E402
    holdout_split,  # noqa: E402
    random_configs,
    ubo81_configs,
)
from btftorch.datasets import synthetic_truth  # noqa: E402
from btftorch.errors import BtfInputError  # noqa: E402
from btftorch.metrics import psnr, ssim, texture_metrics  # noqa: E402
from btftorch.render import render  # noqa: E402
from btftorch.runs import cpu_name  # noqa: E402
from btftorch.samplesets import read_sampleset  # noqa: E402

FAMILIES = {
    "stones": dict(brdf=Brdf(specular=0.15, roughness=0.3), isotropic=True),
    "cracks": dict(brdf=Brdf(specular=0.15, roughness=0.3), isotropic=True),
    "grooves": dict(brdf=Brdf(specular=0.15, roughness=0.3), isotropic=False),
}
FIELDS = [
    "part",
    "family",
    "method",
    "size",
    "inputs",
    "heldout",
    "k",
    "block_sizes",
    "psnr_db",
    "ssim",
    "psnr_shadow_db",
    "shadow_share",
    "time_per_image_s",
    "images",
    "time_total_s",
    "peak_rss_mib",
    "hfs_time_s",
    "warnings",
    "threads",
    "torch_version",
]
#: (label, synthesize_btf keywords); "auto" is chosen by btfsynth.select_method first.
VARIANTS = {
    "blockcopy/template": dict(method="blockcopy", shading="template"),
    "blockcopy/reference": dict(method="blockcopy", shading="reference"),
    "nearest": dict(method="nearest"),
    "blend": dict(method="blend"),
    "render": dict(method="render"),
    "auto": None,
}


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


def predict(
    label: str,
    targets,
    samples,
    configs,
    *,
    rec,
    isotropic: bool,
    periodic: bool = True,
    k: int = 3,
    block_sizes=(16, 8, 4),
    search_radius=16,
    hfs_opts=None,
    **extra,
):
    """(images, seconds per image, warnings, chosen label) of one variant."""
    options = dict(
        height=rec.height,
        albedo=rec.albedo,
        brdf=rec.brdf,
        k=k,
        isotropic=isotropic,
        periodic=periodic,
        block_sizes=block_sizes,
        search_radius=search_radius,
        **extra,
    )
    t0 = time.perf_counter()
    if VARIANTS[label] is None:  # as the pipeline's method=auto: the height refitted without the held-out
        keep, held = holdout_split(configs, 4)
        fit = hfs_solver.solve(samples[keep], configs[keep].float(), opts=hfs_opts or hfs.HfsOptions())
        trial = {**options, "height": fit.height, "albedo": fit.albedo, "brdf": fit.brdf}
        (method, shading), _ = btfsynth.select_method(
            samples[keep], configs[keep], samples[held], configs[held], default=btfsynth.AUTO_DEFAULT["tile"], **trial
        )
        chosen = f"{method}/{shading}"
    else:
        method, shading, chosen = VARIANTS[label]["method"], VARIANTS[label].get("shading", "template"), label
    out, _, warnings = btfsynth_methods.synthesize_btf(
        targets, samples, configs, method=method, shading=shading, **options
    )
    return out, (time.perf_counter() - t0) / len(targets), warnings, chosen


def score(out, truth, shadow=None) -> dict:
    a, b = out.clamp(0, 1), truth.clamp(0, 1)
    row = dict(psnr_db=psnr(a, b), ssim=ssim(a, b))
    if shadow is not None:
        row["psnr_shadow_db"] = masked_psnr(out, truth, shadow) if shadow.any() else float("nan")
        row["shadow_share"] = shadow.float().mean().item()
    return row


def common() -> dict:
    return dict(threads=torch.get_num_threads(), torch_version=torch.__version__)


def family_case(fam: str, size: int, inputs: int, heldout: int, seed: int):
    """Truth, samples, recovery and held-out truth of one synthetic family."""
    spec = FAMILIES[fam]
    truth = synthetic_truth(fam, (size, size), seed=seed, albedo="per_feature")
    cfg_in = torch.deg2rad(random_configs(inputs, seed=seed + 1, max_theta_l=75, max_theta_v=60).double())
    samples = render(truth.height, truth.albedo, cfg_in.float(), brdf=spec["brdf"]).images
    t0 = time.perf_counter()
    rec = hfs_solver.solve(samples, cfg_in.float())
    hfs_time = time.perf_counter() - t0
    targets = heldout_configs(heldout, seed + 2)
    ref = render(truth.height, truth.albedo, targets.float(), brdf=spec["brdf"])
    return spec, truth, cfg_in, samples, rec, hfs_time, targets, ref


def part_accuracy(args) -> list[dict]:
    rows = []
    for fam in args.families:
        spec, _, cfg_in, samples, rec, hfs_time, targets, ref = family_case(
            fam, args.size, args.inputs, args.heldout, args.seed
        )
        print(
            f"[{fam}] hfs {hfs_time:.1f} s, lobe {rec.brdf.specular:.3f}/{rec.brdf.roughness:.2f}; "
            f"{100 * ref.shadow.float().mean():.1f}% of held-out pixels in cast shadow",
            flush=True,
        )
        for label in args.methods:
            out, per_image, warnings, chosen = predict(
                label, targets, samples, cfg_in, rec=rec, k=args.k, isotropic=spec["isotropic"]
            )
            row = dict(
                part="accuracy",
                family=fam,
                method=chosen if label != "auto" else f"auto={chosen}",
                size=args.size,
                inputs=args.inputs,
                heldout=len(targets),
                k=args.k,
                **score(out, ref.images, ref.shadow),
                time_per_image_s=per_image,
                hfs_time_s=hfs_time,
                warnings=" | ".join(warnings),
                **common(),
            )
            rows.append(row)
            print(
                f"  {row['method']:<26} PSNR {row['psnr_db']:6.2f} dB  SSIM {row['ssim']:.3f}  shadow PSNR "
                f"{row['psnr_shadow_db']:6.2f} dB  {per_image:.3f} s/image",
                flush=True,
            )
    return rows


def part_real(args) -> list[dict]:
    from bench_hfs_real import photo_options, spread_lights

    data = DATA / "rti"
    rows = []
    if not data.is_dir():
        print(f"{data} not present: real part skipped")
        return rows
    for item in args.items:
        try:
            s = read_sampleset(data / item)
        except BtfInputError as err:
            print(f"{item} skipped: {err}")
            continue
        images, configs = F.avg_pool2d(s.images, 2), s.configs.double()
        pick = spread_lights(photometric.light_matrix(configs.float()), args.real_inputs, args.seed)
        rest = torch.tensor([i for i in range(len(configs)) if i not in set(pick.tolist())])
        t0 = time.perf_counter()
        rec = hfs_solver.solve(images[pick], configs[pick].float(), opts=photo_options())
        hfs_time = time.perf_counter() - t0
        print(
            f"[{item}] {images.shape[-1]}x{images.shape[-2]}, {len(pick)} inputs, {len(rest)} held out, "
            f"hfs_photo {hfs_time:.1f} s",
            flush=True,
        )
        for label in args.methods:
            # A captured object is one surface, not a tile; its lights are absolute (no rotation).
            out, per_image, warnings, chosen = predict(
                label,
                configs[rest],
                images[pick],
                configs[pick],
                rec=rec,
                k=args.k,
                isotropic=False,
                periodic=False,
                hfs_opts=photo_options(),
            )
            row = dict(
                part="real",
                family=item,
                method=chosen if label != "auto" else f"auto={chosen}",
                size=images.shape[-1],
                inputs=len(pick),
                heldout=len(rest),
                k=args.k,
                **score(out, images[rest]),
                time_per_image_s=per_image,
                hfs_time_s=hfs_time,
                **common(),
            )
            rows.append(row)
            print(
                f"  {row['method']:<26} PSNR {row['psnr_db']:6.2f} dB  SSIM {row['ssim']:.3f}  {per_image:.3f} s/image",
                flush=True,
            )
    return rows


def part_speed(args) -> list[dict]:
    rows = []
    _, _, cfg_in, samples, rec, _, targets, ref = family_case("stones", 256, args.inputs, args.speed_images, args.seed)
    for k in (1, 3):
        for label in ("blockcopy/template", "blockcopy/reference"):
            times = []
            for _ in range(args.repeats):
                out, per_image, _, _ = predict(label, targets, samples, cfg_in, rec=rec, k=k, isotropic=True)
                times.append(per_image)
            per_image = sorted(times)[len(times) // 2]
            rows.append(
                dict(
                    part="speed",
                    family="stones",
                    method=label,
                    size=256,
                    inputs=args.inputs,
                    heldout=len(targets),
                    k=k,
                    **score(out, ref.images),
                    time_per_image_s=per_image,
                    **common(),
                )
            )
            print(
                f"  256x256 {label:<20} k={k}: {per_image:.3f} s/image (median of {args.repeats}), "
                f"PSNR {rows[-1]['psnr_db']:.2f} dB",
                flush=True,
            )
    size = args.full_size
    _, truth, cfg_in, samples, rec, _, _, _ = family_case("stones", size, args.inputs, 1, args.seed)
    full = torch.deg2rad(ubo81_configs().double())
    if args.full_configs:
        full = full[:: max(1, len(full) // args.full_configs)]
    check = torch.arange(0, len(full), max(1, len(full) // 100))
    truth_images = render(truth.height, truth.albedo, full[check].float(), brdf=FAMILIES["stones"]["brdf"]).images
    for economy in (True, False):
        kept = {}

        def write(index, batch):
            for i, image in zip(index.tolist(), batch):
                if i in wanted:
                    kept[i] = image

        wanted = set(check.tolist())
        reset_peak_rss()
        t0 = time.perf_counter()
        btfsynth_methods.synthesize_btf(
            full,
            samples,
            cfg_in,
            height=rec.height,
            albedo=rec.albedo,
            brdf=rec.brdf,
            method="blockcopy",
            shading="template",
            k=3,
            economy=economy,
            write=write,
            progress=True,
        )
        total = time.perf_counter() - t0
        made = torch.stack([kept[i] for i in check.tolist()])
        peak = status_kib("VmHWM")
        rows.append(
            dict(
                part="speed",
                family="stones",
                method=f"blockcopy/template economy={economy}",
                size=size,
                inputs=args.inputs,
                heldout=len(full),
                k=3,
                images=len(full),
                time_total_s=total,
                time_per_image_s=total / len(full),
                **score(made, truth_images),
                peak_rss_mib=peak / 1024 if peak else float("nan"),
                **common(),
            )
        )
        print(
            f"  whole {len(full)}-image BTF at {size}x{size}, economy {economy}: {total:.0f} s "
            f"({total / len(full):.3f} s/image), PSNR on {len(check)} of them {rows[-1]['psnr_db']:.2f} dB, "
            f"peak RSS {rows[-1]['peak_rss_mib']:.0f} MiB",
            flush=True,
        )
    return rows


def part_sweep(args) -> list[dict]:
    rows = []
    _, _, cfg_in, samples, rec, _, targets, ref = family_case(
        "stones", args.size, args.inputs, args.sweep_heldout, args.seed
    )
    grid = [(label, k, (16, 8, 4)) for label in ("blockcopy/template", "blockcopy/reference") for k in (1, 3, 5)]
    grid += [(label, 3, bs) for label in ("blockcopy/template", "blockcopy/reference") for bs in ((32, 16, 8), (8, 4))]
    grid += [(label, k, (16, 8, 4)) for label in ("blend",) for k in (1, 3, 5)] + [("render", 1, (16, 8, 4))]
    for label, k, bs in grid:
        out, per_image, _, _ = predict(label, targets, samples, cfg_in, rec=rec, k=k, isotropic=True, block_sizes=bs)
        rows.append(
            dict(
                part="sweep",
                family="stones",
                method=label,
                size=args.size,
                inputs=args.inputs,
                heldout=len(targets),
                k=k,
                block_sizes="-".join(map(str, bs)),
                **score(out, ref.images, ref.shadow),
                time_per_image_s=per_image,
                **common(),
            )
        )
        print(
            f"  {label:<20} k={k} blocks {bs}: PSNR {rows[-1]['psnr_db']:6.2f} dB, {per_image:.3f} s/image", flush=True
        )
    return rows


def part_synth(args) -> list[dict]:
    rows = []
    spec, _, cfg_in, samples, rec, _, _, _ = family_case("stones", args.size, args.inputs, 1, args.seed)
    t0 = time.perf_counter()
    grown = heightsynth_sampler.synthesize_height(
        rec.height, (args.synth_size, args.synth_size), extra=rec.albedo, seed=args.seed
    )
    grow_time = time.perf_counter() - t0
    rec = dataclasses.replace(rec, height=grown.height - grown.height.mean(), albedo=grown.extra)
    targets = torch.deg2rad(
        torch.tensor([[45, 0, 0, 0], [60, 90, 30, 0], [30, 200, 45, 90], [70, 45, 15, 270]], dtype=torch.float64)
    )
    print(f"[synthesize mode] {args.synth_size}^2 height grown in {grow_time:.1f} s", flush=True)
    for label in ("blockcopy/template", "blockcopy/reference", "render"):
        out, per_image, _, _ = predict(label, targets, samples, cfg_in, rec=rec, isotropic=True, mode="synthesize")
        refs = references.reference_set(targets, cfg_in, k=1)
        for m in range(len(targets)):
            nearest = references.warp_reference(samples[refs.index[m]], refs.rotation[m], refs.mirrored[m])[0]
            stats = texture_metrics(to_gray(out[m].clamp(0, 1))[0], to_gray(nearest.clamp(0, 1))[0])
            rows.append(
                dict(
                    part="synth",
                    family="stones",
                    method=label,
                    size=args.synth_size,
                    inputs=args.inputs,
                    heldout=m,
                    time_per_image_s=per_image,
                    **{f"stat_{k}": v for k, v in stats.items()},
                    **common(),
                )
            )
        last = [r for r in rows if r["method"] == label]
        keys = ("stat_hist_w1", "stat_spectrum_dist", "stat_autocorr_dist", "stat_coherence", "stat_completeness")
        print(
            f"  {label:<20} {per_image:.2f} s/image; "
            + ", ".join(f"{k[5:]} {sum(r[k] for r in last) / len(last):.4f}" for k in keys if k in last[0]),
            flush=True,
        )
    return rows


PARTS = {"accuracy": part_accuracy, "real": part_real, "speed": part_speed, "sweep": part_sweep, "synth": part_synth}


def chart(out: Path, part: str, rows: list[dict], info: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("psnr_db", "PSNR (dB)")] + (
        [("psnr_shadow_db", "PSNR in cast shadow (dB)")]
        if any(r.get("psnr_shadow_db") == r.get("psnr_shadow_db") and "psnr_shadow_db" in r for r in rows)
        else []
    )
    fig, axes = plt.subplots(1, len(keys), figsize=(5.6 * len(keys), 4.2), squeeze=False)
    methods = sorted({r["method"] for r in rows})
    for ax, (key, label) in zip(axes[0], keys):
        for i, m in enumerate(methods):
            pts = [r for r in rows if r["method"] == m and key in r]
            ax.scatter([r["time_per_image_s"] for r in pts], [r[key] for r in pts], label=m, color=f"C{i % 10}")
            for r in pts:
                tag = r["family"] if part != "sweep" else f"k{r['k']} {r.get('block_sizes', '')}"
                ax.annotate(tag, (r["time_per_image_s"], r[key]), fontsize=6, xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_xlabel("time per image (s, log)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6)
    fig.suptitle(info, fontsize=8)
    fig.tight_layout()
    save_png(fig, out / f"bench_btfsynth_{part}.png")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", default="all", help=f"comma list of {', '.join(PARTS)} or all")
    p.add_argument("--families", default="stones,cracks,grooves")
    p.add_argument("--items", default="item1,item6")
    p.add_argument("--methods", default=",".join(VARIANTS))
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--inputs", type=int, default=16)
    p.add_argument("--real-inputs", type=int, default=16)
    p.add_argument("--heldout", type=int, default=200)
    p.add_argument("--sweep-heldout", type=int, default=60)
    p.add_argument("--speed-images", type=int, default=12)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--full-size", type=int, default=64, help="image size of the whole ubo81 x ubo81 BTF")
    p.add_argument("--full-configs", type=int, default=0, help="thin the whole BTF to about this many (0: all)")
    p.add_argument("--synth-size", type=int, default=512)
    p.add_argument("--k", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/bench_btfsynth")
    p.add_argument("--quick", action="store_true", help="tiny sizes and counts (a smoke test)")
    args = p.parse_args()
    if args.quick:
        args.size, args.heldout, args.families, args.sweep_heldout = 48, 12, "stones", 6
        args.speed_images, args.repeats, args.full_size, args.full_configs = 2, 1, 32, 60
        args.synth_size, args.real_inputs = 96, 12
    args.families, args.items, args.methods = names(args.families), names(args.items), names(args.methods)
    parts = list(PARTS) if args.part == "all" else names(args.part)
    out = Path(args.out)
    info = (
        f"BTF synthesis: {args.inputs} inputs, k {args.k}; {cpu_name()}, {os.cpu_count()} cores, "
        f"{torch.get_num_threads()} threads, torch {torch.__version__}"
    )
    for part in parts:
        t0 = time.perf_counter()
        print(f"== {part}", flush=True)
        rows = PARTS[part](args)
        if rows:
            fields = FIELDS + sorted({k for r in rows for k in r} - set(FIELDS))
            write_csv(out / f"bench_btfsynth_{part}.csv", fields, rows)
            if part != "synth":
                chart(out, part, rows, f"{part}: " + info)
        print(f"{part}: {time.perf_counter() - t0:.0f} s; wrote {out}/bench_btfsynth_{part}.*", flush=True)


if __name__ == "__main__":
    main()
