"""The hfs stage: the height, albedo and normals of the samples (:func:`recover`), written
(:func:`write_outputs`) and scored (:func:`score`, :func:`score_normals`).

Methods (solver.method): ``hfs``, height from shading (:mod:`btftorch.hfs_solver`: the
height map is the unknown, shadows and highlights down-weighted, L-BFGS); ``photometric``,
robust per-pixel photometric stereo, integrated; ``baseline``, plain least squares,
integrated; ``auto`` (the default), photometric on an object capture and hfs on a tile
(:func:`solver_method`).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import torch

from .brdf import Brdf
from .config import RenderConfig, SolverConfig
from .configsets import random_configs
from .conventions import to_device
from .datasets import GroundTruth, render_options
from .errors import BtfInputError
from .geometry import light_vectors
from .hfs_model import NORMAL
from .hfs_options import HfsOptions
from .hfs_solver import HfsResult, check_finite, solve
from .integration import integrate_normals, integrate_normals_masked
from .interreflection import Bounce
from .io import (
    atomic_write,
    read_albedo,
    read_exr,
    read_height,
    write_albedo,
    write_exr,
    write_height,
    write_normal_maps,
)
from .metrics import height_rmse, normal_error_stats, normals_from_height, psnr
from .photometric import choose_light_distance, choose_response, light_matrix, photometric_stereo, raised
from .render import render
from .samplesets import SampleSet
from .viz import (
    RESIDUAL_LABEL,
    WEIGHT_LABEL,
    contact_sheet,
    energy_plot,
    height_error_picture,
    height_picture,
    map_sheet,
    normals_picture,
)

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- the stage


def interreflected(samples: SampleSet, result: HfsResult) -> tuple[torch.Tensor, torch.Tensor]:
    """The direct render of the recovery at the samples' configurations and its one bounce
    of interreflected light (:mod:`btftorch.interreflection`), both (N, C, H, W)."""
    configs = samples.configs.to(torch.float32)
    model = render(
        result.height,
        result.albedo,
        configs,
        brdf=result.brdf,
        light_intensity=samples.light_intensity,
        normals=result.normals,
    )
    bounced = Bounce(result.height, result.albedo, normals=result.normals).images(configs, model.hit)
    if samples.light_intensity is not None:
        bounced = bounced * samples.light_intensity[:, :, None, None].to(bounced)
    return model.images, bounced


def with_interreflection(
    samples: SampleSet, result: HfsResult, sc: SolverConfig, *, decided: bool = False
) -> HfsResult:
    """Height from shading again, on the samples less the interreflected light the first
    recovery predicts, under the first's coat; the second recovery is kept (``interreflection``
    1: it models one bounce, as the renders then add it) where its render with the bounce fits
    the samples better than the first recovery's direct render does. Else the first, unchanged.
    decided: an earlier recovery of the same material kept the bounce (``result`` took its
    start): kept without the test, from that start. Otherwise the start is chosen again.

    Why: a direct model explains a crevice lit by its neighbours by a brighter albedo and a
    distorted height. On Mitsuba's stones (BENCHMARKS.md, issue 18) the render of the recovery
    rises from 28.57 to 30.07 dB (mean squared residual at the samples 0.72 of the first's);
    a truth of our own direct renderer keeps the first (1.47 of it on a deep tile)."""
    valid = 1.0 if samples.mask is None else samples.mask.to(samples.images)  # outside a mask is no data

    def misfit(modelled: torch.Tensor) -> float:
        return float(((samples.images - modelled) * valid).square().mean())

    direct, bounced = interreflected(samples, result)
    first = misfit(direct)
    second = solve(
        (samples.images - bounced).clamp_min(0),
        samples.configs.to(torch.float32),
        intensity=samples.light_intensity,
        mask=samples.mask,
        periodic=True,
        opts=solver_options(sc),
        coating=result.brdf.coating,  # the same material: its coat was chosen once
        # The samples less the bounce may climb best from another start than the samples did
        # (oracle_cracks_fast: from the first's start alone the bounce model lost, median
        # normal error +57 %).
        start=(result.start or None) if decided else None,
    )
    direct, bounced = interreflected(samples, second)
    modelled = misfit(direct + bounced)
    kept = decided or modelled < first
    log.info(
        "hfs: with one bounce of interreflection the samples' mean squared residual is %.3g against %.3g direct: %s",
        modelled,
        first,
        "modelled" if kept else "direct light only",
    )
    if not kept:
        return result
    second.interreflection = 1.0
    second.warnings = [*result.warnings, *second.warnings]
    return second


def solver_options(sc: SolverConfig) -> HfsOptions:
    """The solver config as HfsOptions (every field but method and heldout)."""
    return HfsOptions(**{f.name: getattr(sc, f.name) for f in fields(HfsOptions)})


def solver_method(sc: SolverConfig, capture: str) -> str:
    """The method solver.method names; auto: photometric on an object capture, hfs on a tile.

    Measured (BENCHMARKS.md, real captures): on objects (DiLiGenT, RTI) robust per-pixel
    photometric stereo has the lower normal error and the better relighting; height from
    shading assumes a tile's mesostructure (a small relief, periodic) and loses there.
    """
    if sc.method != "auto":
        return sc.method
    return "photometric" if capture == "object" else "hfs"


def per_pixel(
    samples: SampleSet, *, trim: float, periodic: bool, light_distance: float = math.inf, response: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(height, albedo, normals) by per-pixel photometric stereo leaving out each pixel's
    `trim` share of darkest and of brightest samples, the normals integrated (Frankot-
    Chellappa on a tile, a free boundary inside the mask otherwise); height zero-mean (over
    the mask); outside the mask everything is zero. light_distance: texels from the image
    centre to the lights (inf: distant; :func:`btftorch.geometry.light_vectors`); response:
    the exponent the values are raised to first (the albedo is in that space)."""
    if (samples.configs[:, 2] > 0).any():
        log.warning("per-pixel photometric stereo treats every sample as seen from the normal (theta_v = 0)")
    lights = light_vectors(light_matrix(samples.configs), tuple(samples.images.shape[-2:]), light_distance)
    images, intensity = raised(samples.images, response), samples.light_intensity
    intensity = None if intensity is None else raised(intensity, response)
    normals, albedo = photometric_stereo(images, lights, intensity, drop_dark=trim, drop_bright=trim)
    if samples.mask is not None:
        # Not data: zero, as measured normal maps leave the background (DiLiGenT).
        normals, albedo = normals * samples.mask, albedo * samples.mask
    if periodic:
        height = integrate_normals(normals)
        height = height - height.mean()
    else:  # zero-mean inside the mask, zero outside
        mask = samples.mask
        if mask is None:
            mask = torch.ones(normals.shape[1:], dtype=torch.bool, device=normals.device)
        height = integrate_normals_masked(normals, mask)
    check_finite(height, "the integrated per-pixel normals")
    return height, albedo, normals


def recover(samples: SampleSet, sc: SolverConfig, *, capture: str = "tile", like: HfsResult | None = None) -> HfsResult:
    """Height, albedo (and per-pixel normals) of a sample set by the configured solver
    (:func:`solver_method`); capture: object (the height's border is free) or tile (periodic).
    like: an earlier recovery of the same material (btfsynth auto's refit on a part of the
    samples), whose choices of model height from shading takes instead of making them again:
    its clear coat, its start and whether it models the interreflection; None: choose."""
    method = solver_method(sc, capture)
    periodic = capture != "object"
    if method == "hfs" and sc.light_distance not in ("auto", "inf"):
        log.warning("solver.light_distance=%s: height from shading models distant lights", sc.light_distance)
    if method == "hfs" and sc.response != "auto" and float(sc.response) != 1:
        log.warning("solver.response=%s: height from shading models the values as decoded", sc.response)
    if method == "hfs":
        result = solve(
            samples.images,
            samples.configs.to(torch.float32),
            intensity=samples.light_intensity,
            mask=samples.mask,
            periodic=periodic,
            opts=solver_options(sc),
            coating=None if like is None else like.brdf.coating,
            start=None if like is None else like.start or None,
        )
        if not (sc.interreflection and periodic) or (like is not None and not like.interreflection):
            return result
        return with_interreflection(samples, result, sc, decided=like is not None)
    if method in ("photometric", "baseline"):
        trim = sc.trim if method == "photometric" else 0.0
        # The baseline is plain least squares under the calibrated lights unless told otherwise.
        setting = "inf" if method == "baseline" and sc.light_distance == "auto" else sc.light_distance
        # The baseline takes the values as decoded, as a user's least squares would.
        response = "1" if method == "baseline" else sc.response
        if like is None:
            distance, exponent = light_model(samples, setting, response, capture=capture, trim=trim)
        else:
            distance, exponent = like.light_distance, like.response
        height, albedo, normals = per_pixel(
            samples, trim=trim, periodic=periodic, light_distance=distance, response=exponent
        )
        return HfsResult(
            height=height,
            albedo=albedo,
            normals=normals if method == "photometric" else None,
            periodic=periodic,
            method=method,
            light_distance=distance,
            response=exponent,
        )
    raise BtfInputError(f"solver.method must be auto, hfs, photometric or baseline; got '{sc.method}'")


def light_model(
    samples: SampleSet, distance: str, response: str, *, capture: str, trim: float = 0.0
) -> tuple[float, float]:
    """The lights' distance (texels from the image centre; inf: distant) and the exponent of the
    values (1: as decoded) that solver.light_distance (auto, inf or a number) and
    solver.response (auto or a number) give the samples of a capture. Under auto an object
    capture's distance is chosen by its samples (:func:`btftorch.photometric.choose_light_distance`),
    and so is its exponent where its files were display-encoded (meta["display_encoded"] of
    :func:`btftorch.samplesets.read_sampleset`; :func:`btftorch.photometric.choose_response`),
    the two together; a tile's lights are distant and its values as decoded. trim: the share of
    each pixel's darkest and brightest samples the solver leaves out, left out of the exponent's
    judgement too."""
    fixed_distance = None  # chosen by the samples
    if distance != "auto" or capture != "object":
        fixed_distance = math.inf if distance == "auto" else float(distance)
    chooses_response = response == "auto" and capture == "object" and bool(samples.meta.get("display_encoded"))
    if fixed_distance is not None and not chooses_response:
        return fixed_distance, 1.0 if response == "auto" else float(response)
    images = samples.images
    if samples.light_intensity is not None:
        images = images / samples.light_intensity[:, :, None, None].to(images).clamp_min(1e-12)
    lights, side = light_matrix(samples.configs), max(images.shape[-2:])
    if chooses_response:
        exponent, chosen, errors = choose_response(
            images, lights, mask=samples.mask, distance=fixed_distance, trim=trim
        )
        if errors:
            best = min(errors, key=errors.get)
            log.info(
                "hfs: values %s (solver.response=auto, display-encoded files: leave-one-out error at %.2f %.3g, "
                "as decoded %.3g)",
                f"raised to {exponent:.2f}" if exponent != 1 else "as decoded",
                best,
                errors[best],
                errors[1.0],
            )
        if fixed_distance is None:
            log.info("hfs: lights %s (solver.light_distance=auto)", _distance_words(chosen, side))
        return chosen, exponent
    exponent = 1.0 if response == "auto" else float(response)
    chosen, errors = choose_light_distance(images, lights, mask=samples.mask, response=exponent)
    if errors:
        log.info(
            "hfs: lights %s (solver.light_distance=auto: leave-one-out error %.3g, distant %.3g)",
            _distance_words(chosen, side),
            errors[chosen],
            errors[math.inf],
        )
    return chosen, exponent


def _distance_words(distance: float, side: int) -> str:
    return "distant" if math.isinf(distance) else f"at {distance:.0f} texels ({distance / side:.1f} image sides)"


#: Above this side the log names the size-aware schedule (solver.fine_schedule_above_texels).
LARGE_TEXELS = 256


@dataclass
class HfsOutputs:
    """What the hfs stage hands on: the recovery, and what metrics.json records of the stage."""

    result: HfsResult
    figures: dict


def run(
    samples: SampleSet, sc: SolverConfig, *, capture: str = "tile", device: torch.device | None = None
) -> HfsOutputs:
    """The hfs stage: height, albedo and normals recovered from the samples (:func:`recover`),
    on `device` (None: the samples')."""
    t0 = time.perf_counter()
    samples = to_device(samples, device)
    method = solver_method(sc, capture)
    log.info(
        "solver %s%s on %d images of %d x %d (%s capture)",
        method,
        " (solver.method=auto)" if sc.method == "auto" else "",
        len(samples),
        samples.images.shape[-1],
        samples.images.shape[-2],
        capture,
    )
    if method == "hfs" and sc.fine_schedule_above_texels == 0 and max(samples.images.shape[-2:]) > LARGE_TEXELS:
        # Measured at 512 x 16 oblique (BENCHMARKS.md): 915 against 72 CPU s, 1.37 against 2.15 deg.
        log.info(
            "hfs: the full schedule at every level; solver.fine_schedule_above_texels=%d is about 10x "
            "faster above %d texels a side, with about 1.6x the normal error",
            LARGE_TEXELS,
            LARGE_TEXELS,
        )
    result = recover(samples, sc, capture=capture)
    # Per-pixel methods sort out no sample: none is an outlier. Pixels outside the mask are no data.
    outliers = 0.0
    if result.classes is not None:
        counted = result.classes if samples.mask is None else result.classes[:, samples.mask]
        outliers = counted.ne(NORMAL).float().mean().item()
    return HfsOutputs(
        result,
        {
            "method": result.method,
            "capture": capture,
            "boundary": "periodic" if result.periodic else "free",
            "normals": "per pixel" if result.normals is not None else "from the height",
            "time_solve_s": time.perf_counter() - t0,
            "images": len(samples),
            "warnings": result.warnings,
            "outlier_share": outliers,
            "brdf": asdict(result.brdf),
            "interreflection": result.interreflection,
            "start": result.start,
            # JSON has no infinity: distant lights are null
            "light_distance": None if math.isinf(result.light_distance) else result.light_distance,
            "response": result.response,
        },
    )


#: Colours of the sample classes in classes.png (linear RGB): normal, shadow, highlight.
CLASS_COLORS = ((0.55, 0.55, 0.55), (0.05, 0.05, 0.4), (1.0, 0.8, 0.1))


def write_outputs(
    folder: Path,
    result: HfsResult,
    configs_deg: torch.Tensor,
    *,
    contact_max: int,
    mask: torch.Tensor | None = None,
    truth_normals: torch.Tensor | None = None,
    truth_height: torch.Tensor | None = None,
) -> None:
    """Height, albedo and normal maps into `folder` (height.exr, albedo.exr, normals.exr and
    normals.png, height.png with a colorbar; normals_error.png and height_error.png, truth |
    recovered | error, where truth_normals (3, H, W) and truth_height (H, W) texels are known);
    classes, weights, residuals and energy where the solve made them. mask (H, W): the pixels
    that are data (pictures leave others blank)."""
    # Files are written from the CPU: everything moves there once.
    result = to_device(result, "cpu")
    configs_deg, mask, truth_normals, truth_height = (
        to_device(x, "cpu") for x in (configs_deg, mask, truth_normals, truth_height)
    )
    write_height(folder / "height.exr", result.height)
    write_albedo(
        folder / "albedo.exr", result.albedo if result.albedo.shape[0] == 3 else result.albedo.expand(3, -1, -1)
    )
    normals = result.surface_normals()
    write_normal_maps(folder, normals)
    height_picture(
        folder / "height.png",
        result.height,
        mask=mask,
        title=f"height ({result.method}; {'periodic' if result.periodic else 'free boundary'})",
    )
    if truth_normals is not None:
        known = truth_normals.norm(dim=0) > 0.5
        normals_picture(
            folder / "normals_error.png",
            normals,
            truth_normals,
            mask=known if mask is None else known & mask,
            title=f"normals ({'per pixel' if result.normals is not None else 'from the height'}, {result.method})",
        )
    if truth_height is not None:
        height_error_picture(
            folder / "height_error.png", result.height, truth_height, mask=mask, title=f"height ({result.method})"
        )
    if result.residual is not None:
        write_exr(folder / "residual.exr", result.residual[:, None].amax(0))
        map_sheet(
            folder / "residual.png",
            result.residual,
            configs_deg,
            label=RESIDUAL_LABEL,
            vmin=0.0,
            vmax=float(result.residual.max().clamp_min(1e-8)),
            title="|residual| per sample, RMS over channels",
            max_images=contact_max,
        )
    if result.classes is not None:
        colors = torch.tensor(CLASS_COLORS)
        contact_sheet(
            folder / "classes.png",
            colors[result.classes.long()].permute(0, 3, 1, 2) ** 2.2,
            configs_deg,
            title="sample classes: gray normal, blue shadow, yellow highlight",
            max_images=contact_max,
        )
    if result.weights is not None:
        map_sheet(
            folder / "weights.png",
            result.weights,
            configs_deg,
            label=WEIGHT_LABEL,
            vmin=0.0,
            vmax=1.0,
            title="sample weights",
            max_images=contact_max,
        )
    if result.energy:
        write_energy(folder, result.energy)


def write_energy(folder: Path, energy: list[dict]) -> None:
    """energy.csv (one row per L-BFGS iteration) and energy.png (energy against iteration)."""
    keys = list(energy[0])
    lines = [",".join(keys)] + [
        ",".join(f"{row[k]:.9g}" if isinstance(row[k], float) else str(row[k]) for k in keys) for row in energy
    ]
    with atomic_write(folder / "energy.csv") as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    energy_plot(folder / "energy.png", energy)


def score_normals(result: HfsResult, truth_normals: torch.Tensor, mask: torch.Tensor | None = None) -> dict:
    """Mean and median angular error (degrees) of the recovery's normals against measured
    ones (3, H, W), where those are known (non-zero) and inside `mask`: the normals written
    (normal_mean_deg, ...), and the height's own (height_normal_mean_deg, ...) where the
    written ones are per pixel. The DiLiGenT benchmark's protocol."""
    known = truth_normals.norm(dim=0) > 0.5
    if mask is not None:
        known &= mask
    if not known.any():
        return {}
    figures = normal_error_stats(result.surface_normals(), truth_normals, known)
    if result.normals is not None:
        of_height = normal_error_stats(result.height_normals(), truth_normals, known)
        figures.update({f"height_{key}": value for key, value in of_height.items()})
    figures["normal_pixels"] = int(known.sum())
    return figures


def score(result: HfsResult, truth: GroundTruth, *, heldout: int, seed: int, render_cfg: RenderConfig) -> dict:
    """Normal errors, height RMSE and relighting PSNR under `heldout` new lights (fixed view).

    The recovery is relit with its own (fitted) brdf; the truth with the true one.
    """
    height, albedo = result.height, result.albedo
    figures = score_normals(result, normals_from_height(truth.height))
    figures.pop("normal_pixels", None)
    figures["height_rmse"] = height_rmse(height, truth.height)
    if heldout > 0:
        opts = render_options(render_cfg, truth.height.numel() * 2 * heldout)
        lights = torch.deg2rad(random_configs(heldout, seed=seed + 1000, max_theta_l=75, fixed_view=True))
        lights = lights.to(truth.height.device)
        truth_images = render(
            truth.height, truth.albedo, lights.float(), brdf=truth.brdf, boundary=truth.boundary, **opts
        ).images
        relit = render(height, albedo, lights.float(), brdf=result.brdf, boundary=truth.boundary, **opts).images
        figures["relight_psnr_db"] = psnr(relit, truth_images)
    return figures


def load_outputs(run_dir: Path) -> HfsResult | None:
    """What an earlier run recovered into `run_dir` (height, albedo, the fitted brdf, the
    per-pixel normals where its solver made them, whether the height tiles, the method), as
    its later stages had it; None where it has no hfs/."""
    if not (run_dir / "hfs" / "height.exr").is_file():
        return None
    metrics = run_dir / "metrics.json"
    figures = json.loads(metrics.read_text())["stages"].get("hfs", {}) if metrics.is_file() else {}
    per_pixel = figures.get("normals") == "per pixel" and (run_dir / "hfs" / "normals.exr").is_file()
    return HfsResult(
        height=read_height(run_dir / "hfs" / "height.exr"),
        albedo=read_albedo(run_dir / "hfs" / "albedo.exr"),
        normals=read_exr(run_dir / "hfs" / "normals.exr") if per_pixel else None,
        periodic=figures.get("boundary", "periodic") == "periodic",
        method=figures.get("method", "hfs"),
        brdf=Brdf(**figures.get("brdf", {})),
        interreflection=float(figures.get("interreflection", 0.0)),
        start=figures.get("start", ""),
        light_distance=math.inf if figures.get("light_distance") is None else float(figures["light_distance"]),
        response=float(figures.get("response", 1.0)),
    )
