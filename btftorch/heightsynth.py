"""The heightsynth stage: a new height map (and albedo) grown from an exemplar
(:func:`run`), written (:func:`write_outputs`), scored against its exemplar (:func:`score`,
with the failure check :func:`check_synthesis`) and read back (:func:`load_outputs`).

The sampler (Efros-Leung non-parametric sampling, made fast after Lefebvre & Hoppe) is
:mod:`btftorch.heightsynth_sampler`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from .config import HeightsynthConfig
from .conventions import to_device
from .errors import BtfInputError
from .heightsynth_sampler import Synthesis, check_int, check_map, check_number, synthesize_height
from .io import read_albedo, read_height, write_albedo, write_height
from .metrics import autocorrelation_distance, nearest_patches, texture_metrics
from .viz import height_panels

if TYPE_CHECKING:
    from .hfs_solver import HfsResult

__all__ = [
    "check_synthesis",
    "Surface",
    "HeightsynthOutputs",
    "run",
    "score",
    "write_outputs",
    "load_outputs",
]

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- failure check


def check_synthesis(
    height: torch.Tensor,
    exemplar: torch.Tensor,
    *,
    patch: int = 7,
    lag: int = 16,
    factor: float = 2.0,
    margin: float = 0.1,
) -> str | None:
    """A warning (also logged) when a synthesis is far worse than the exemplar is to itself.

    Two failures, each judged against the exemplar's own figure with its columns split in
    halves (the yardstick of what a different piece of the same texture scores):

    * garbage growth (Efros & Leung's failure: the synthesis wanders into neighbourhoods the
      exemplar never has): the mean nearest-patch distance (see
      :func:`btftorch.metrics.nearest_patches`) of the output's patches to the right half's,
      against the left half's to the right half's (like for like: the same reference);
    * broken structure (patches are plausible but laid out wrongly, as when a regular
      lattice or long straight grooves come out of phase): the autocorrelation distance
      (lags up to ``lag``, clipped to below half the half's side,
      :func:`btftorch.metrics.autocorrelation_distance`) of the output to the exemplar,
      against the left half's to the right half's.

    A figure fails when it exceeds ``factor`` x the exemplar's own + ``margin``. The margin
    matters for very regular exemplars, whose halves are near copies of each other (own
    patch distance about 0.01): another sample of the same weave scores about 0.08 there,
    and is no failure. Returns the message naming the failed figures, or None. Cost: an
    exhaustive patch search of the output against half the exemplar.

    Examples
    --------
    >>> from btftorch.procedural import make_height
    >>> ex = make_height("weave", 64, seed=0)
    >>> check_synthesis(torch.roll(ex, (5, 9), (0, 1)), ex, lag=8) is None
    True
    >>> noise = ex.flatten()[torch.randperm(ex.numel(), generator=torch.Generator().manual_seed(0))]
    >>> check_synthesis(noise.reshape(ex.shape), ex, lag=8)[:26]
    'synthesis looks incoherent'
    """
    ex = check_map("exemplar", exemplar, 2)
    out = check_map("height", height, 2)
    patch = check_int("patch", patch, 1)
    factor = check_number("factor", factor, 1.0)
    margin = check_number("margin", margin, 0.0)
    half = ex.shape[1] // 2
    if min(ex.shape[0], half) < max(patch, 3):
        raise BtfInputError(
            f"check_synthesis: half the exemplar ({ex.shape[0]}x{half}) is smaller than the patch ({patch}x{patch})"
        )
    lag = min(check_int("lag", lag, 1), (min(ex.shape[0], half, *out.shape) - 1) // 2)
    left, right = ex[:, :half], ex[:, half:]
    figures = {
        "patch distance": (
            float(nearest_patches(out, right, patch=patch).output_dist.mean()),
            float(nearest_patches(left, right, patch=patch).output_dist.mean()),
        ),
        "autocorrelation distance": (
            autocorrelation_distance(out, ex, lag=lag),
            autocorrelation_distance(left, right, lag=lag),
        ),
    }
    failed = [
        f"{name} {got:.3f} against the exemplar's own {own:.3f} (limit {factor:g} x own + {margin:g})"
        for name, (got, own) in figures.items()
        if got > factor * own + margin
    ]
    if not failed:
        return None
    msg = (
        f"synthesis looks incoherent: {'; '.join(failed)}; try a larger patch, more levels, "
        f"less jitter or a smaller epsilon, or a larger exemplar"
    )
    log.warning(msg)
    return msg


# ----------------------------------------------------------------------------- the stage


@dataclass
class Surface:
    """A new surface: height (H, W) texels, zero-mean (CONVENTIONS), and its albedo (C, H, W)
    where one was synthesized with it."""

    height: torch.Tensor
    albedo: torch.Tensor | None = None


@dataclass
class HeightsynthOutputs:
    """What the heightsynth stage hands on: the surface, the library's synthesis (exemplar
    values kept) and the exemplar it grew from, and what metrics.json records of the stage."""

    surface: Surface
    synthesis: Synthesis
    exemplar: torch.Tensor
    figures: dict


def run(
    hc: HeightsynthConfig, recovered: HfsResult | None = None, *, device: torch.device | None = None
) -> HeightsynthOutputs:
    """Grow a new height map (and albedo) from heightsynth.exemplar, else from the recovered
    height, on `device` (None: the exemplar's; a file's is read on the CPU)."""
    albedo = None
    if hc.exemplar:
        exemplar = read_height(hc.exemplar)
        if not torch.isfinite(exemplar).all():
            raise BtfInputError(f"heightsynth.exemplar: {hc.exemplar} holds NaN or Inf heights")
        source = str(hc.exemplar)
    elif recovered is not None:
        exemplar = recovered.height
        albedo = recovered.albedo if hc.albedo else None
        source = "recovered height (stage hfs)"
    else:
        raise BtfInputError("stages: 'heightsynth' needs heightsynth.exemplar=PATH or the 'hfs' stage before it")
    exemplar, albedo = to_device(exemplar, device), to_device(albedo, device)
    t0 = time.perf_counter()
    result = synthesize_height(
        exemplar,
        tuple(hc.size),
        patch=hc.patch,
        epsilon=hc.epsilon,
        levels=hc.levels,
        passes=hc.passes,
        candidates=hc.candidates,
        random_candidates=hc.random_candidates,
        jitter=hc.jitter,
        method=hc.method,
        extra=albedo,
        periodic=hc.periodic,
        seed=hc.seed,
    )
    figures: dict = {
        "exemplar": source,
        "exemplar_size": list(exemplar.shape),
        "size": list(hc.size),
        "method": hc.method,
        "time_synthesis_s": time.perf_counter() - t0,
    }
    mean = result.height.mean().item()
    figures["mean_removed"] = mean
    return HeightsynthOutputs(Surface(result.height - mean, result.extra), result, exemplar, figures)


def score(outputs: HeightsynthOutputs) -> dict:
    """The synthesis's texture statistics against its exemplar, and a warning where they differ."""
    t0 = time.perf_counter()
    height = outputs.synthesis.height
    figures = {
        "statistics": texture_metrics(height, outputs.exemplar),
        "warning": check_synthesis(height, outputs.exemplar),
    }
    figures["time_metrics_s"] = time.perf_counter() - t0
    return figures


def write_outputs(folder: Path, outputs: HeightsynthOutputs, hc: HeightsynthConfig) -> None:
    """The new height (and albedo) and a picture of it beside its exemplar, into `folder`."""
    surface = to_device(outputs.surface, "cpu")  # files are written from the CPU
    write_height(folder / "height_synth.exr", surface.height)
    if surface.albedo is not None:
        write_albedo(folder / "albedo_synth.exr", surface.albedo)
    height_panels(
        folder / "exemplar_vs_synth.png",
        [outputs.exemplar.cpu(), outputs.synthesis.height.cpu()],
        ["exemplar", "synthesized"],
        title=f"heightsynth ({hc.method}, patch {hc.patch}, seed {hc.seed}); one height scale",
    )


def load_outputs(run_dir: Path) -> Surface | None:
    """The surface an earlier run synthesized into `run_dir`, or None."""
    height = run_dir / "heightsynth" / "height_synth.exr"
    if not height.is_file():
        return None
    albedo = run_dir / "heightsynth" / "albedo_synth.exr"
    return Surface(read_height(height), read_albedo(albedo) if albedo.is_file() else None)
