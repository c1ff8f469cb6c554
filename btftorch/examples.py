"""Example inputs for a machine that has no real captures: a synthetic RTI object capture.

A fresh clone has no ``$BTFTORCH_DATA``, yet the folder dataset, the object-capture path
(photometric stereo, free boundary) and the RTI suite entries are only exercised by one.
:func:`make_rti_capture` writes the layout the public RealRTI captures use (``dirs.lp``: the
count, then ``imageNN.jpg lx ly lz`` rows; 8-bit sRGB JPEGs numbered from 00; one view from
above), so whatever reads it reads a real one the same way:

    btftorch-example outputs/example
    btftorch dataset=folder dataset.path=outputs/example
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from pathlib import Path

import torch

from .brdf import Brdf
from .errors import BtfInputError, run_command
from .io import atomic_write, write_image
from .procedural import FAMILIES, make_albedo, make_height
from .render import render

#: The light file's name and the images' pattern in the RealRTI captures.
LP_NAME = "dirs.lp"
_IMAGE = re.compile(r"image\d+\.jpg")
#: Lights lie uniformly in solid angle up to this angle from the normal (a dome's usual reach).
MAX_THETA_DEG = 75.0
#: The glossy lobe: real objects are seldom Lambertian, and a lobe is what the solver must resist.
GLOSS = Brdf(specular=0.3, roughness=0.3)
#: One exposure for all images (their relative brightness is the data) that keeps this share of
#: every image's pixels below 0.95: highlights kept, none of the saturation the dataset stage
#: warns about (beyond 1% of an image at its maximum).
_EXPOSURE_QUANTILE = 0.995


def _light_directions(count: int, seed: int) -> torch.Tensor:
    """(count, 2) radians theta, phi, uniform in solid angle over the cap up to MAX_THETA_DEG."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand((count, 2), generator=gen, dtype=torch.float64)
    cos_max = math.cos(math.radians(MAX_THETA_DEG))
    theta = torch.acos(1 - u[:, 0] * (1 - cos_max))
    return torch.stack((theta, 2 * math.pi * u[:, 1]), dim=1)


def _lp_text(names: list[str], lights: torch.Tensor) -> str:
    """The ``.lp`` file: unit vectors toward the light, x right, y up, z toward the camera."""
    theta, phi = lights.unbind(1)
    omega = torch.stack((theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()), dim=1)
    rows = [f"{n} {x:g} {y:g} {z:g}" for n, (x, y, z) in zip(names, omega.tolist())]
    return "\n".join([str(len(names)), *rows]) + "\n"


def _claim(out: Path, names: list[str]) -> None:
    """Make `out` ready to hold the capture: a folder holding anything but an earlier capture
    is refused (the reader would take the strangers for unlisted images); an earlier capture's
    images that this one does not rewrite are removed, so dirs.lp lists exactly the folder."""
    if out.exists() and not out.is_dir():
        raise BtfInputError(f"'{out}' exists and is not a folder")
    present = {p.name for p in out.iterdir()} if out.is_dir() else set()
    strangers = sorted(n for n in present if n != LP_NAME and not _IMAGE.fullmatch(n))
    if strangers:
        raise BtfInputError(f"'{out}' holds '{strangers[0]}', not an example capture: choose an empty folder")
    for stale in sorted(present - set(names) - {LP_NAME}):
        (out / stale).unlink()


def make_rti_capture(
    out: str | os.PathLike, *, family: str = "stones", size=(96, 96), lights: int = 24, seed: int = 0
) -> Path:
    """Write a synthetic RTI object capture of a procedural `family` into `out`; returns its path.

    The height is the family's (seeded), rendered by btftorch's renderer with cast shadows and
    the GLOSS lobe at a fixed view from above, its borders clamped, not wrapped: an object
    photographed on a stand, as the real captures are. Each file is written atomically.
    """
    if isinstance(lights, bool) or not isinstance(lights, int) or lights < 3:
        raise BtfInputError(f"lights must be a whole number >= 3 (photometric stereo needs three), got {lights!r}")
    height = make_height(family, size, seed=seed)
    if min(height.shape) < 8:
        raise BtfInputError(f"size must be at least 8 x 8 texels (what btftorch reads), got {tuple(height.shape)}")
    albedo = make_albedo("height", height, seed=seed)
    directions = _light_directions(lights, seed)
    configs = torch.cat((directions, torch.zeros_like(directions)), dim=1).float()
    images = render(height, albedo, configs, brdf=GLOSS, boundary="clamp").images
    brightest = torch.quantile(images[:, :, ::2, ::2].flatten(1), _EXPOSURE_QUANTILE, dim=1).max()
    images = images * (0.95 / brightest.clamp_min(1e-6))
    out = Path(out)
    names = [f"image{i:02d}.jpg" for i in range(lights)]
    _claim(out, names)
    for name, image in zip(names, images):
        write_image(out / name, image)
    with atomic_write(out / LP_NAME) as tmp:
        Path(tmp).write_text(_lp_text(names, directions), encoding="utf-8")
    return out


def main(argv: list[str] | None = None) -> int:
    """``btftorch-example OUT``: a small synthetic RTI capture (JPEGs and dirs.lp) to run btftorch on."""
    parser = argparse.ArgumentParser(prog="btftorch-example", description=main.__doc__.split(": ", 1)[1])
    parser.add_argument("out", type=Path, help="the folder to write (created; an earlier example there is replaced)")
    parser.add_argument("--family", default="stones", choices=sorted(FAMILIES), help="the relief (default: stones)")
    parser.add_argument("--size", type=int, default=96, help="the images' side in pixels (default: 96)")
    parser.add_argument("--lights", type=int, default=24, help="how many images, one light each (default: 24)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the relief and the lights (default: 0)")
    args = parser.parse_args(argv)
    return run_command(
        "btftorch-example",
        lambda: make_rti_capture(args.out, family=args.family, size=args.size, lights=args.lights, seed=args.seed),
        lambda out: (
            f"{args.lights} images and {LP_NAME} in {out}; run btftorch on it with:\n"
            f"  btftorch dataset=folder dataset.path={out}"
        ),
    )


if __name__ == "__main__":
    sys.exit(main())
