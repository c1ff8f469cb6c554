"""The btfsynth stage: the BTF of the material at the wanted (light, view) configurations
(:func:`run`), written image by image (:func:`write_outputs`) and scored against the ground
truth (:func:`score`) or against captures held out of every stage (:func:`score_heldout`).

The methods themselves are :mod:`btftorch.btfsynth_methods`; which one a job uses is chosen
here: ``btfsynth.method=auto`` holds samples out, recovers the surface from the others and
takes the candidate that predicts the held-out ones best (:func:`choose_method`,
:func:`select_method`).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from . import __version__, hfs, hfs_solver
from .btfsynth_methods import NEEDS_HEIGHT, REGISTERED, synthesize_btf
from .config import BtfsynthConfig, SolverConfig
from .configsets import auto_holdout, holdout_split, parse_configs
from .conventions import to_device
from .datasets import TruthBtf
from .errors import BtfInputError
from .io import read_exr, write_exr, write_image
from .metrics import masked_psnr, psnr, ssim, ssim_map
from .samplesets import SampleSet, sample_names, write_manifest
from .viz import contact_sheet

if TYPE_CHECKING:
    from .heightsynth import Surface

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- method choice

#: What ``method="auto"`` chooses among: (method, shading) pairs. The residual of the
#: registered samples is one of them; the nearest-sample transfer only on an object capture:
#: on the independent-truth tiles it copies one sample's noise (BENCHMARKS.md, issue 18: up
#: to 9 dB below the render, and auto's held-out samples did not show it).
AUTO_CANDIDATES = (
    ("blockcopy", "template"),
    ("blockcopy", "reference"),
    ("blend", "template"),
    ("render", "template"),
    ("residual", "template"),
)
#: ... and on an object capture (one fixed view), the hybrid too: the mean of the residual and
#: the nearest-sample transfer, measured there above both on all 6 RTI runs (BENCHMARKS.md,
#: "Kriged residuals"). The transfer alone is not offered: it is half of the hybrid, and
#: the one or two held-out samples of a sparse dome judged it "clearly" better by the small
#: steady difference of two near-equal predictions (item7 from 8 lights: 0.16 dB on the split,
#: 0.58 dB worse on the lights held out of every stage).
OBJECT_CANDIDATES = (*AUTO_CANDIDATES, ("hybrid", "template"))
#: The registered samples (issue 18's method) in the form each capture kind measured best:
#: the residual on tiles (auto's pick on the 20 synthetic family tiles and the 8 independent-truth
#: entries; heightmap_dimples had the render 0.04 dB ahead of it), the hybrid on objects
#: (the mean of the transfer and the residual: above the transfer, the best candidate before
#: it, on all 6 RTI runs; BENCHMARKS.md, "Kriged residuals").
#: auto keeps it unless another candidate predicts the held-out samples better by more than
#: their noise: on 30 splits of the RTI samples the plain winner was another candidate on 8,
#: each 0.8-2.9 dB worse than the transfer on the lights held out of every stage; auto's
#: choice is on 2 (BENCHMARKS.md, "auto on object captures").
AUTO_DEFAULT = {"tile": ("residual", "template"), "object": ("hybrid", "template")}
#: Fewest samples method auto chooses from: one held out, and the solver's 3 to refit without it.
AUTO_MIN_SAMPLES = 4
#: Floor of the mean squared error of a PSNR: an exact prediction scores 120 dB, not infinity.
_MSE_FLOOR = 1e-12


def select_method(
    images: torch.Tensor,
    configs: torch.Tensor,
    truth: torch.Tensor,
    truth_configs: torch.Tensor,
    *,
    candidates: tuple[tuple[str, str], ...] = AUTO_CANDIDATES,
    default: tuple[str, str] | None = None,
    mode: str = "reconstruct",
    **options,
) -> tuple[tuple[str, str], dict[str, float]]:
    """The (method, shading) that best predicts held-out samples truth (H, C, H', W') at
    truth_configs (H, 4) radians from the kept ones, images (N, C, H', W') at configs (N, 4):
    the highest PSNR (dB, peak 1) wins, except over `default` (one of the candidates, or
    None): that stays unless the winner's squared error is lower by more than one standard
    error of the difference over the held-out images (paired; one image has none, so the
    default stays), as a few held-out samples do not tell near ties apart.

    options: those of :func:`synthesize_btf` (height, albedo, brdf, k, ...). For a fair choice
    the height and albedo must be recovered WITHOUT the held-out samples (see
    :func:`holdout_split`): fitted to them, the render and the template look better than
    they are. In synthesize mode the candidates that cannot make a new surface are skipped.
    Returns the winner and the score of every candidate ("method/shading": dB).
    """
    pool = [c for c in candidates if mode == "reconstruct" or c[0] in ("blockcopy", "render")]
    if options.get("height") is None or options.get("albedo") is None:
        pool = [c for c in pool if c[0] not in REGISTERED]
    options = {**options, "k": min(options.get("k", 3), len(images)), "progress": False}
    scores: dict[str, float] = {}
    per_image: dict[tuple[str, str], torch.Tensor] = {}
    for method, shading in pool:
        predicted = synthesize_btf(truth_configs, images, configs, method=method, shading=shading, **options)[0]
        per_image[method, shading] = (predicted.clamp(0, 1) - truth.clamp(0, 1)).square().flatten(1).mean(1).double()
        scores[f"{method}/{shading}"] = float(
            10 * torch.log10(1 / per_image[method, shading].mean().clamp_min(_MSE_FLOOR))
        )
    best = max(pool, key=lambda c: scores[f"{c[0]}/{c[1]}"])
    kept = ""
    if default in per_image and best != default and not clearly_better(per_image[best], per_image[default]):
        best, kept = default, f"; {'/'.join(default)} kept: within one standard error of the winner"
    log.info(
        "btfsynth auto: %s (held-out PSNR %s%s)",
        "/".join(best),
        ", ".join(f"{k} {v:.2f} dB" for k, v in scores.items()),
        kept,
    )
    return best, scores


def clearly_better(errors: torch.Tensor, than: torch.Tensor) -> bool:
    """Whether the squared errors (H,) of one prediction of H held-out images are lower than
    those of another, `than`, by more than one standard error of their paired difference (a
    single image has none: never).

    >>> clearly_better(torch.tensor([1.0, 1.0, 1.0]), torch.tensor([2.0, 2.1, 1.9]))
    True
    >>> clearly_better(torch.tensor([2.0, 1.0]), torch.tensor([1.0, 3.0]))  # better by 0.5 +- 1.5
    False
    """
    gain = (than - errors).double()
    if len(gain) < 2:
        return False
    return bool(gain.mean() > gain.std() / math.sqrt(len(gain)))


# ----------------------------------------------------------------------------- the stage


def targets(bc: BtfsynthConfig, configs: str) -> tuple[torch.Tensor, str]:
    """The configurations (degrees) a job's btfsynth stage makes and their spec: btfsynth.configs
    (else the top-level `configs`), shard bc.shard of bc.num_shards (shard, shard + n, ...)."""
    spec = bc.configs or configs
    wanted = parse_configs(spec, key="btfsynth.configs" if bc.configs else "configs")
    return wanted[bc.shard :: bc.num_shards], spec


def synthesis_options(bc: BtfsynthConfig) -> dict:
    """The keywords of :func:`synthesize_btf` that the btfsynth config sets (not the surface, the
    method or the shading): every stage that synthesizes takes them from here."""
    return {
        "k": bc.k,
        "rotate": bc.rotate,
        "economy": bc.economy,
        "block_sizes": tuple(bc.block_sizes),
        "search_radius": bc.search_radius,
        "align": bc.align,
        "max_distance": bc.max_distance,
        "batch": bc.batch,
    }


def choose_method(
    samples: SampleSet,
    bc: BtfsynthConfig,
    solver: SolverConfig,
    options: dict,
    *,
    capture: str = "tile",
    recovered: hfs_solver.HfsResult | None = None,
) -> tuple[tuple[str, str], dict]:
    """btfsynth.method=auto: hold out :func:`auto_holdout` samples, recover the height from the
    others with the same solver, and take the candidate that predicts the held-out ones best
    (reconstruct mode; a new surface has no held-out truth and follows a fixed rule). All of
    it on the central btfsynth.select_crop texels, where the sample is larger. options: the
    keywords of :func:`synthesize_btf` for the whole surface. recovered: the job's recovery
    from all the samples, whose model (coat, start, interreflection) the refit takes: the
    candidates are judged with the model the BTF is made with, and the refit does not choose
    it again (None: the refit chooses)."""
    # The solver needs 3 samples of its own.
    keep, held = holdout_split(samples.configs, auto_holdout(bc.holdout, len(samples), capture=capture))
    images, mask, periodic = samples.images, samples.mask, options["periodic"]
    # A tile is stationary, so its centre stands for it; an object is not (item1's centre
    # picked block copying, the whole image the transfer, 1 dB better on the other lights).
    crop = bc.select_crop if capture == "tile" else None
    if crop is not None:
        h, w = images.shape[-2:]
        if h > crop or w > crop:
            top, left = max(0, (h - crop) // 2), max(0, (w - crop) // 2)
            window = (slice(top, top + crop), slice(left, left + crop))
            # A crop of a tile no longer wraps around.
            images, periodic = images[..., window[0], window[1]], False
            mask = None if mask is None else mask[window]
    kept = SampleSet(images=images, configs=samples.configs, light_intensity=samples.light_intensity, mask=mask).subset(
        keep
    )
    fit = hfs.recover(kept, solver, capture=capture, like=recovered)
    trial = {
        **options,
        "height": fit.height,
        "albedo": fit.albedo,
        "brdf": fit.brdf,
        "normals": fit.normals,
        "interreflection": fit.interreflection,
        "light_distance": fit.light_distance,
        "response": fit.response,
        "periodic": periodic,
    }
    candidates = OBJECT_CANDIDATES if capture == "object" else AUTO_CANDIDATES
    return select_method(
        kept.images,
        kept.configs,
        images[held],
        samples.configs[held],
        candidates=candidates,
        default=AUTO_DEFAULT[capture],
        **trial,
    )


@dataclass
class BtfsynthInputs:
    """What the btfsynth stage works from: the samples, the recovery (its height and albedo in
    reconstruct mode, its fitted brdf always), the new surface (synthesize mode), whether the
    recovered surface tiles, and the configurations wanted (degrees) with their spec."""

    samples: SampleSet
    isotropic: bool
    recovered: hfs_solver.HfsResult
    targets_deg: torch.Tensor
    spec: str
    synthesized: Surface | None = None
    periodic: bool = False
    capture: str = "tile"


@dataclass
class BtfsynthOutputs:
    """What the btfsynth stage made: the images' names in its folder, at targets (M, 4)
    radians; the method and shading used; options: the :func:`synthesize_btf` keywords it ran
    with (surface included); size (C, H, W) of an image; what metrics.json records."""

    names: list[str]
    targets: torch.Tensor
    mode: str
    method: str
    shading: str
    options: dict
    size: tuple[int, int, int]
    figures: dict


def run(
    inputs: BtfsynthInputs,
    bc: BtfsynthConfig,
    solver: SolverConfig,
    *,
    folder: Path,
    resume: bool,
    device: torch.device | None = None,
) -> BtfsynthOutputs:
    """The BTF at the wanted configurations, written image by image into `folder` as it is made.

    Images already there (a killed or repeated run of the same config, `resume`) are read
    back, not made again. method auto: chosen by :func:`choose_method` (solver: its refit).
    device: where the inputs are moved, once (None: the samples').
    """
    device = inputs.samples.images.device if device is None else device
    recovered, samples = to_device(inputs.recovered, device), to_device(inputs.samples, device)
    synthesized = to_device(inputs.synthesized, device)
    if bc.mode == "synthesize":
        if synthesized is None:
            raise BtfInputError("btfsynth.mode=synthesize needs the heightsynth stage before it (or from_run)")
        height, albedo = synthesized.height, synthesized.albedo
        if albedo is None:  # an exemplar file without albedo: the recovered mean colour, uniform
            albedo = recovered.albedo.mean((1, 2), keepdim=True).expand(-1, *height.shape)
        periodic = True
    else:  # reconstruct
        height, albedo, periodic = recovered.height, recovered.albedo, inputs.periodic
    wanted = torch.deg2rad(inputs.targets_deg.double()).to(device)
    options = dict(
        height=height,
        albedo=albedo,
        brdf=recovered.brdf,
        normals=recovered.normals if bc.mode == "reconstruct" else None,
        interreflection=recovered.interreflection,
        light_distance=recovered.light_distance if bc.mode == "reconstruct" else math.inf,
        response=recovered.response,
        isotropic=inputs.isotropic,
        periodic=periodic,
        **synthesis_options(bc),
    )
    figures: dict = {"mode": bc.mode, "configs": len(wanted), "shard": [bc.shard, bc.num_shards]}
    if bc.rotate is None and inputs.capture == "object" and bc.mode == "reconstruct":
        # An object's lights are absolute: a sample rotated to another azimuth shows the
        # wrong image (isotropy holds for its material, not for the object).
        options["rotate"] = False
        figures["rotate"] = "off: an object capture"
    names = sample_names(wanted, "exr")
    todo = torch.tensor([not (resume and (folder / n).is_file()) for n in names], dtype=torch.bool, device=device)
    figures["resumed"] = int((~todo).sum())
    method, shading = bc.method, bc.shading
    t0 = time.perf_counter()
    if method == "auto" and len(samples) < AUTO_MIN_SAMPLES:
        method = "blockcopy"
        figures["auto_skipped"] = f"{len(samples)} samples: too few to hold any out; blockcopy used"
        log.warning("btfsynth.method=auto: %s", figures["auto_skipped"])
    if method == "auto" and bc.mode == "synthesize":
        # A new surface has no held-out truth; verbatim copies keep the samples' statistics
        # best (BENCHMARKS.md, synthesize mode), the template's shading keeps only the render's.
        method, shading = "blockcopy", "reference"
        figures["auto_rule"] = "synthesize mode: blockcopy with verbatim (reference) shading"
    if method == "auto" and todo.any():
        (method, shading), scores = choose_method(
            samples, bc, solver, options, capture=inputs.capture, recovered=recovered
        )
        figures["auto_scores_db"] = scores
        winner = max(scores, key=scores.get)
        if winner != f"{method}/{shading}":
            figures["auto_kept"] = (
                f"{method}/{shading} kept over {winner}: within one standard error of the held-out samples"
            )
        figures["time_select_s"] = time.perf_counter() - t0
    elif method == "auto":  # nothing left to make: the earlier run's choice stands
        meta = (
            json.loads((folder / "manifest.json").read_text()).get("meta", {})
            if (folder / "manifest.json").is_file()
            else {}
        )
        method, shading = meta.get("method", "blockcopy"), meta.get("shading", shading)
    figures["method"], figures["shading"] = method, shading
    if todo.any():
        positions = todo.nonzero().squeeze(1)
        pixels = math.prod(height.shape) if method in NEEDS_HEIGHT else samples.images[0, 0].numel()
        disk = int(todo.sum()) * samples.images.shape[1] * pixels * (2 if bc.half else 4)  # bytes: half or float32
        log.info("btfsynth: %d images by %s/%s, about %.2f GB on disk", int(todo.sum()), method, shading, disk / 1e9)

        def write(index: torch.Tensor, batch: torch.Tensor) -> None:
            for i, image in zip(positions[index].tolist(), batch):
                _write_btf_image(folder, names[i], image, previews=bc.previews, half=bc.half)

        _, refs, warnings = synthesize_btf(
            wanted[todo],
            samples.images,
            samples.configs,
            method=method,
            mode=bc.mode,
            shading=shading,
            write=write,
            progress=True,
            planned=wanted,
            **options,
        )
        figures["warnings"] = warnings
        figures["nearest_distance_max"] = refs.distance[:, 0].max().item()
    elapsed = time.perf_counter() - t0
    figures["time_synthesis_s"] = elapsed
    figures["time_per_image_s"] = elapsed / max(1, int(todo.sum()))
    size = tuple(height.shape) if method in NEEDS_HEIGHT else tuple(samples.images.shape[-2:])
    return BtfsynthOutputs(names, wanted, bc.mode, method, shading, options, (samples.images.shape[1], *size), figures)


def _write_btf_image(folder: Path, name: str, image: torch.Tensor, *, previews: bool, half: bool) -> None:
    """One BTF image (linear EXR, and an sRGB PNG preview when asked), each written atomically."""
    # ZIP shrinks a float32 render by 2 % for 10 ms of CPU at 256 x 256 (a tenth of a transferred
    # image's time); a half-float one by 38 %.
    write_exr(folder / name, image, half=half, compress=half)
    if previews:
        write_image(folder.parent / "previews" / Path(name).with_suffix(".png"), image.clamp(0, 1), bits=8)


def write_outputs(
    folder: Path, outputs: BtfsynthOutputs, bc: BtfsynthConfig, spec: str, *, contact_max: int | None
) -> None:
    """The manifest of the BTF in `folder` and, unless contact_max is None, a contact sheet
    of at most contact_max of its images beside it."""
    write_manifest(
        folder,
        outputs.names,
        outputs.targets,
        size=outputs.size,
        meta={
            "method": outputs.method,
            "shading": outputs.shading,
            "mode": outputs.mode,
            "configs": spec,
            "shard": [bc.shard, bc.num_shards],
            "btftorch": __version__,
        },
    )
    if contact_max is None:
        return
    shown = torch.linspace(0, len(outputs.names) - 1, min(len(outputs.names), contact_max)).round().long().unique()
    sheet = torch.stack([read_exr(folder / outputs.names[i]) for i in shown.tolist()])
    contact_sheet(
        folder.parent / "contact_sheet.png",
        sheet,
        torch.rad2deg(outputs.targets[shown]),
        title=f"synthesized BTF ({outputs.method}, {outputs.mode}, {len(outputs.names)} configurations)",
        max_images=contact_max,
    )


#: Images read back at once to score a BTF: a dense one need not fit in memory.
SCORE_CHUNK = 64


def score(
    folder: Path, outputs: BtfsynthOutputs, truth: TruthBtf | None, truth_shadow: torch.Tensor | None = None
) -> dict | None:
    """PSNR and SSIM of the BTF in `folder` against the ground truth's (read from its folder,
    SCORE_CHUNK images of each at a time), where the truth was rendered at the same
    configurations (reconstruct mode); apart too over the pixels in the truth's cast shadow
    (truth_shadow (M, H, W)). None where it cannot be scored."""
    if (
        truth is None
        or outputs.mode != "reconstruct"
        or truth.configs.shape != outputs.targets.shape
        or not torch.allclose(truth.configs, outputs.targets, atol=1e-9)
    ):
        return None
    names = outputs.names
    # The images are read from their files: scored on the CPU.
    truth_shadow = None if truth_shadow is None else truth_shadow.cpu()
    sums = dict.fromkeys(("sse", "ssim", "sse_shadow", "ssim_shadow", "shadow_values", "values"), 0.0)
    for start in range(0, len(names), SCORE_CHUNK):
        index = range(start, min(start + SCORE_CHUNK, len(names)))
        chunk = torch.stack([read_exr(folder / names[i]) for i in index])
        a, b = chunk.clamp(0, 1), truth.read(index).clamp(0, 1)
        error, similarity = (a - b).double().square(), ssim_map(a, b).double()
        sums["values"] += error.numel()
        sums["sse"] += float(error.mean()) * len(index)
        sums["ssim"] += float(similarity.mean()) * len(index)
        if truth_shadow is not None:
            dark = truth_shadow[start : start + len(index), None].expand_as(error)
            sums["sse_shadow"] += float(error[dark].sum())
            sums["ssim_shadow"] += float(similarity[dark].sum())
            sums["shadow_values"] += int(dark.sum())
    accuracy = {
        "psnr_db": 10 * math.log10(1 / max(sums["sse"] / len(names), _MSE_FLOOR)),
        "ssim": sums["ssim"] / len(names),
    }
    if truth_shadow is not None:
        # Pixels in the truth's cast shadow (attached shadow is shading): where the
        # relief must be right, not only the shading.
        values = sums["shadow_values"]
        accuracy["shadow_share"] = values / sums["values"]
        if values:
            accuracy["psnr_shadow_db"] = 10 * math.log10(1 / max(sums["sse_shadow"] / values, _MSE_FLOOR))
            accuracy["ssim_shadow"] = sums["ssim_shadow"] / values
    return accuracy


def score_heldout(
    outputs: BtfsynthOutputs, samples: SampleSet, held: SampleSet, *, folder: Path | None = None
) -> dict | None:
    """PSNR and SSIM of the captures `held` (kept out of every stage) predicted from `samples`
    the way the BTF was made: real data has no truth BTF. None in synthesize mode. Where the
    BTF in `folder` holds every held-out configuration (e.g. configs = the held-out lights),
    its images are the prediction; otherwise they are made."""
    if outputs.mode != "reconstruct":
        return None
    gap = (held.configs[:, None].double() - outputs.targets[None].double()).abs().amax(2)  # (held, targets)
    closest, at = gap.min(1) if gap.numel() else (torch.ones(len(held)), torch.zeros(len(held), dtype=torch.long))
    if folder is not None and bool((closest < 1e-6).all()):
        images = [read_exr(folder / outputs.names[i]) for i in at.tolist()]
        predicted = torch.stack(images).to(held.images.device).clamp(0, 1)
    else:
        predicted = synthesize_btf(
            held.configs,
            samples.images,
            samples.configs,
            method=outputs.method,
            shading=outputs.shading,
            **outputs.options,
        )[0].clamp(0, 1)
    captured, mask = held.images.clamp(0, 1), held.mask
    return {
        "psnr_db": psnr(predicted, captured) if mask is None else masked_psnr(predicted, captured, mask),
        "ssim": ssim(predicted, captured, mask=mask),
        "heldout_captures": len(held),
    }
