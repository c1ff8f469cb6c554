#!/usr/bin/env python
"""Agreement check of btftorch's renderer against the Mitsuba 3 oracle (btftorch/oracle.py).

A smooth height (procedural "bumps", default amplitude, seed 0), uniform albedo 0.5,
Lambertian, direct light with cast shadows (Mitsuba path tracer, max_depth = 2), a handful of
configurations with theta_l up to 60 degrees and theta_v 0 and up to 45 degrees. Per
configuration, PSNR in dB (peak 1.0 = a white Lambertian texel facing the light):

* btf_vs_centre: btftorch against Mitsuba with one ray through each texel centre (as btftorch
  samples; deterministic for direct light, so no noise floor);
* btf_vs_box: btftorch against Mitsuba averaging --spp jittered rays over each texel (box);
* box_seeds: Mitsuba box seed 0 against seed 1, the noise floor of btf_vs_box;
* btf_vs_gi: btftorch against Mitsuba with interreflection (max_depth = -1, box, --spp), and
  direct_vs_gi: Mitsuba direct (box) against Mitsuba GI, what interreflection adds;
* shadow_mismatch: share of pixels that one renderer shades as lit and the other as shadowed
  (|difference| > 0.05 where either image is 0), against the centre render; shadowed: share of
  pixels btftorch shades as shadowed (or facing away: radiance 0).

Two heights: the family as made and 4 times as high (--gains), the second so that the
configurations cast shadows. Last row of each: "all", PSNR over all configurations together.
One roughplastic render (alpha 0.3) per height runs as a smoke test; its mean and time are
printed. Times are seconds per image.

Run:  cd /work/main && OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_oracle.py
Output: outputs/bench_oracle/oracle.csv (atomic).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import torch  # noqa: E402
from _bench import floats, write_csv  # noqa: E402

from btftorch.metrics import psnr  # noqa: E402
from btftorch.oracle import available, render_mitsuba  # noqa: E402
from btftorch.procedural import make_height  # noqa: E402
from btftorch.render import render  # noqa: E402

#: Configurations (theta_l, phi_l, theta_v, phi_v), degrees.
CONFIGS_DEG = [
    (0, 0, 0, 0),
    (30, 0, 0, 0),
    (60, 45, 0, 0),
    (45, 120, 30, 200),
    (60, 200, 45, 30),
    (30, 300, 45, 90),
]
ALBEDO = 0.5
#: A pixel differs in shadow when the renders differ by more than this (radiance) and one is 0.
SHADOW_STEP = 0.05
FIELDS = [
    "gain",
    "relief",
    "config",
    "btf_vs_centre",
    "btf_vs_box",
    "box_seeds",
    "btf_vs_gi",
    "direct_vs_gi",
    "shadow_mismatch",
    "shadowed",
    "spp",
    "size",
    "t_centre_s",
    "t_box_s",
    "t_gi_s",
]


def _timed(fn, n):
    t = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t) / n


def _shadow_mismatch(a: torch.Tensor, b: torch.Tensor) -> float:
    dark = (a == 0) | (b == 0)
    return float(((a - b).abs() > SHADOW_STEP)[dark].float().sum() / a.numel())


def _row(name, imgs, spp, size, times):
    btf, centre, box0, box1, gi = imgs
    return {
        "config": name,
        "btf_vs_centre": psnr(btf, centre),
        "btf_vs_box": psnr(btf, box0),
        "box_seeds": psnr(box0, box1),
        "btf_vs_gi": psnr(btf, gi),
        "direct_vs_gi": psnr(box0, gi),
        "shadow_mismatch": _shadow_mismatch(btf, centre),
        "shadowed": float((btf == 0).float().mean()),
        "spp": spp,
        "size": size,
        "t_centre_s": times[0],
        "t_box_s": times[1],
        "t_gi_s": times[2],
    }


def _case(h: torch.Tensor, gain: float, args) -> list[dict]:
    """The rows of one height (the family's times `gain`): per configuration, then "all"."""
    rho = torch.full((1, args.size, args.size), ALBEDO)
    cfg = torch.deg2rad(torch.tensor(CONFIGS_DEG, dtype=torch.float64)).float()
    n = cfg.shape[0]
    relief = float(h.max() - h.min())
    print(f"\n{args.family} x{gain:g} {args.size}x{args.size}, relief {relief:.2f} texels, albedo {ALBEDO}")
    btf = render(h, rho, cfg).images
    centre, t_c = _timed(lambda: render_mitsuba(h, rho, cfg, pixel="centre"), n)
    box0, t_b = _timed(lambda: render_mitsuba(h, rho, cfg, spp=args.spp, seed=0), n)
    box1 = render_mitsuba(h, rho, cfg, spp=args.spp, seed=1)
    gi, t_g = _timed(lambda: render_mitsuba(h, rho, cfg, spp=args.spp, max_depth=-1), n)
    times = (t_c, t_b, t_g)
    rows = []
    for k, c in enumerate(CONFIGS_DEG):
        imgs = [x[k : k + 1] for x in (btf, centre, box0, box1, gi)]
        rows.append(_row("tl{}_pl{}_tv{}_pv{}".format(*c), imgs, args.spp, args.size, times))
    rows.append(_row("all", (btf, centre, box0, box1, gi), args.spp, args.size, times))
    for r in rows:
        r.update(gain=gain, relief=relief)
    rp, t_rp = _timed(lambda: render_mitsuba(h, rho, cfg[4:5], spp=args.spp, bsdf="roughplastic"), 1)
    print(f"{'config':<22}" + "".join(f"{f:>16}" for f in FIELDS[3:10]))
    for r in rows:
        print(f"{r['config']:<22}" + "".join(f"{r[f]:>16.4g}" for f in FIELDS[3:10]))
    print(f"spp {args.spp} (box, GI); centre: 1 ray/pixel.", end=" ")
    print(f"seconds per image: centre {t_c:.3f}, box {t_b:.3f}, GI {t_g:.3f}")
    print(f"roughplastic (alpha 0.3, {CONFIGS_DEG[4]}): mean {float(rp.mean()):.4f}, {t_rp:.3f} s/image")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--family", default="bumps")
    p.add_argument("--gains", type=floats, default=[1.0, 4.0], help="height multipliers (1 = as made)")
    p.add_argument("--out", default="outputs/bench_oracle")
    args = p.parse_args(argv)
    if not available():
        print("mitsuba is not installed (pip install 'btftorch[oracle]')", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    base = make_height(args.family, (args.size, args.size), seed=0).float()
    rows = []
    for gain in args.gains:
        rows += _case(base * gain, gain, args)
    out = Path(args.out)
    write_csv(out / "oracle.csv", FIELDS, rows)
    print(f"wrote {out / 'oracle.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
