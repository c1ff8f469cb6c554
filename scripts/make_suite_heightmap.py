"""Write the suite's height-map entry: btftorch/conf/suite/dimples_64.exr (64 x 64, texels).

No randomness: offset rows of spherical dimples (period 16 texels, the odd rows shifted by
half a period) on a gentle diagonal ripple, periodic across the border, zero-mean, 4 texels
peak to peak. It is none of the procedural families, so the heightmap path sees a surface
the synthetic entries do not. Re-running writes the same file (same values).

Run:  cd /work/main && .venv/bin/python scripts/make_suite_heightmap.py [--out PATH]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

from btftorch.io import write_height

DEFAULT = Path(__file__).resolve().parents[1] / "btftorch" / "conf" / "suite" / "dimples_64.exr"


def dimples(size: int = 64, period: int = 16, radius: float = 6.5, amplitude: float = 4.0) -> torch.Tensor:
    """The height map (size, size), float32; size must be a multiple of 2 * period."""
    if size % (2 * period):
        raise ValueError(f"size {size} must be a multiple of 2 x period {period} to tile")
    y, x = torch.meshgrid(
        torch.arange(size, dtype=torch.float64) + 0.5, torch.arange(size, dtype=torch.float64) + 0.5, indexing="ij"
    )
    row = torch.floor(y / period)
    shift = (row % 2) * (period / 2)
    dx = torch.remainder(x - shift, period) - period / 2
    dy = torch.remainder(y, period) - period / 2
    r2 = dx.square() + dy.square()
    cap = torch.sqrt(torch.clamp(radius**2 - r2, min=0.0))  # a spherical cap below the plane
    ripple = 0.35 * radius * torch.sin(2 * math.pi * (x + 2 * y) / size)
    h = -cap + ripple
    h = h - h.mean()
    h = h * (amplitude / float(h.max() - h.min()))
    return h.to(torch.float32)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(DEFAULT))
    args = p.parse_args(argv)
    write_height(args.out, dimples())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
