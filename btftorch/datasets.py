"""Datasets: where samples come from, with ground truth when it is known.

Three kinds, one result (:class:`Dataset`): a synthetic material (a procedural height map
with albedo and BRDF, rendered), a height map given as a file (rendered the same way), and a
folder of captured samples (no ground truth); the configurations a synthetic one is
rendered at come from :func:`btftorch.configsets.sample_configs`.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from . import __version__, procedural
from .brdf import Brdf
from .checks import check_captures
from .config import FolderDataset, HeightmapDataset, OutputConfig, RenderConfig, SyntheticDataset
from .configsets import holdout_split, perturb_lights, sample_configs
from .conventions import to_device
from .errors import BtfInputError
from .formats import read_capture
from .geometry import config_directions, group_by_view, spread_subset
from .io import (
    atomic_write,
    read_albedo,
    read_exr,
    read_height,
    read_normal_map,
    write_albedo,
    write_exr,
    write_height,
)
from .progress import Progress
from .render import RenderResult, render
from .samplesets import (
    DILIGENT_NORMALS,
    SampleSet,
    manifest_samples,
    read_sampleset,
    sample_names,
    write_manifest,
    write_sampleset,
)
from .viz import contact_sheet

log = logging.getLogger(__name__)

#: Rendering more pixels than this in one job pays for compiling the marchers (about 30 s).
COMPILE_PIXELS = 10_000_000
#: Pixels of the ground-truth BTF rendered and held at once: 81 images at 256 x 256, a whole
#: ubo81 view (its lights share the view's rays), about 130 MB of images and hits.
TRUTH_CHUNK_PIXELS = 81 * 256 * 256

#: A dataset config, of any kind.
DatasetConfig = SyntheticDataset | HeightmapDataset | FolderDataset


@dataclass(frozen=True)
class Oracle:
    """An independent renderer of the truth (:mod:`btftorch.oracle`, Mitsuba 3): samples a
    pixel, interreflection (else direct light and shadows), the random seed, Mitsuba's variant."""

    spp: int = 64
    interreflection: bool = True
    seed: int = 0
    variant: str = "scalar_rgb"


@dataclass
class GroundTruth:
    """What a synthetic dataset knows exactly: height (H, W) texels, albedo (C, H, W), BRDF;
    oracle: rendered by Mitsuba (else by our renderer, the model the method fits)."""

    height: torch.Tensor
    albedo: torch.Tensor
    brdf: Brdf
    boundary: str = "periodic"
    oracle: Oracle | None = None


def truth_images(
    truth: GroundTruth, configs: torch.Tensor, *, shadow: bool = True, progress: bool = True, **render_options
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(images (N, C, H, W), cast shadow (N, H, W) bool, or None when not `shadow`) of the
    truth at configs (N, 4) radians: by its oracle when it has one (the shadow by our
    renderer's test of the same height), else by :func:`btftorch.render.render` with
    render_options."""

    def ours() -> RenderResult:
        return render(
            truth.height,
            truth.albedo,
            configs,
            brdf=truth.brdf,
            boundary=truth.boundary,
            progress=progress,
            **render_options,
        )

    if truth.oracle is None:
        made = ours()
        return made.images, made.shadow if shadow else None
    from .oracle import ALL_BOUNCES, DIRECT_LIGHT, render_mitsuba  # noqa: PLC0415 - optional: mitsuba loads only for an oracle truth

    # Mitsuba takes numpy arrays: it renders from the CPU, and its images join the device once.
    images = render_mitsuba(
        truth.height.cpu(),
        truth.albedo.cpu(),
        configs.cpu(),
        spp=truth.oracle.spp,
        max_depth=ALL_BOUNCES if truth.oracle.interreflection else DIRECT_LIGHT,
        seed=truth.oracle.seed,
        bsdf="roughplastic" if truth.brdf.specular > 0 else "diffuse",
        roughness=truth.brdf.roughness,
        periodic=truth.boundary == "periodic",
        variant=truth.oracle.variant,
        progress=progress,
    ).to(truth.height.device)
    return images, ours().shadow if shadow else None


#: What a set of samples shows: a captured object (one fixed view, absolute lights: the height
#: has a free boundary and references are not rotated) or a rectified tile of a material.
CAPTURES = ("object", "tile")


@dataclass
class Dataset:
    """Samples to work from, and the ground truth when the data is synthetic. capture: one
    of CAPTURES, and why (capture_reason); normals_truth (3, H, W): measured unit normals
    (DiLiGenT's normal_gt.exr; zero where unknown), when the folder has them."""

    samples: SampleSet
    truth: GroundTruth | None = None
    isotropic: bool = True
    capture: str = "tile"
    capture_reason: str = "a rendered tile"
    normals_truth: torch.Tensor | None = None


# ----------------------------------------------------------------------------- datasets


@dataclass
class TruthBtf:
    """The ground-truth BTF on disk: EXR files `names` in `folder` at configs (M, 4) radians,
    read a few at a time (a dense BTF need not fit in memory)."""

    folder: Path
    names: list[str]
    configs: torch.Tensor

    def __len__(self) -> int:
        return len(self.names)

    def read(self, index: Iterable[int]) -> torch.Tensor:
        """The images (len(index), C, H, W) at positions `index`."""
        return torch.stack([read_exr(self.folder / self.names[i]) for i in index])


def cast_shadow(
    height: torch.Tensor,
    configs: torch.Tensor,
    *,
    boundary: str,
    chunk_pixels: int = TRUTH_CHUNK_PIXELS,
    **render_options,
) -> torch.Tensor:
    """Where a height map (H, W) lies in cast shadow (N, H, W) bool at configs (N, 4) radians,
    by :func:`btftorch.render.render`'s test, a chunk of configurations at a time."""
    shadow = torch.zeros(len(configs), *height.shape, dtype=torch.bool, device=height.device)
    order, per_chunk = group_by_view(configs)[1], max(1, chunk_pixels // height.numel())
    white = torch.ones(1, *height.shape, device=height.device)
    for first in range(0, len(configs), per_chunk):
        idx = order[first : first + per_chunk]
        shadow[idx] = render(height, white, configs[idx], boundary=boundary, **render_options).shadow
    return shadow


def write_truth_btf(
    folder: Path,
    truth: GroundTruth,
    configs: torch.Tensor,
    *,
    resume: bool = False,
    chunk_pixels: int = TRUTH_CHUNK_PIXELS,
    **render_options,
) -> tuple[TruthBtf, torch.Tensor]:
    """Render the truth at configs (M, 4) radians into `folder`, a chunk of configurations
    (whole views) at a time, each image a float32 EXR written atomically as its chunk is
    made; no manifest: the caller writes it once every image is there, so that a killed run
    leaves none claiming missing files. resume: images already in `folder` are kept, only
    their cast shadow is found again. Returns the BTF and its cast shadow (M, H, W) bool."""
    names = sample_names(configs, "exr")
    present = torch.tensor([resume and (folder / n).is_file() for n in names], dtype=torch.bool, device=configs.device)
    shadow = torch.zeros(len(names), *truth.height.shape, dtype=torch.bool, device=truth.height.device)
    order, per_chunk = group_by_view(configs)[1], max(1, chunk_pixels // truth.height.numel())
    bar = Progress(len(names), desc="ground truth", unit="image", enabled=True)
    for first in range(0, len(names), per_chunk):
        idx = order[first : first + per_chunk]
        make, kept = idx[~present[idx]], idx[present[idx]]
        if len(make):
            images, shadow[make] = truth_images(truth, configs[make], progress=False, **render_options)
            for i, image in zip(make.tolist(), images):
                write_exr(folder / names[i], image)
        if len(kept):
            shadow[kept] = cast_shadow(truth.height, configs[kept], boundary=truth.boundary, **render_options)
        bar.update(len(idx))
    bar.close()
    return TruthBtf(folder=folder, names=names, configs=configs), shadow


def render_samples(
    truth: GroundTruth, configs_deg: torch.Tensor, *, noise: float = 0.0, seed: int = 0, **render_options
) -> SampleSet:
    """Rectified images of a known material at configurations (N, 4) in degrees, as a SampleSet.

    render_options go to :func:`btftorch.render.render` (method, interpolation, compiled, ...).
    """
    configs = torch.deg2rad(configs_deg).to(truth.height.device)
    images = truth_images(truth, configs, shadow=False, **render_options)[0]
    if noise > 0:
        images = procedural.add_noise(images, sigma=noise, seed=seed)
    return SampleSet(images=images, configs=configs)


def synthetic_truth(
    family: str,
    size: tuple[int, int],
    *,
    seed: int,
    albedo: str = "per_feature",
    height_params: dict | None = None,
    albedo_params: dict | None = None,
    brdf: Brdf = Brdf(),
) -> GroundTruth:
    """A procedural material: height map of a family, albedo of a kind, and a BRDF."""
    params = dict(height_params or {})
    labels = None
    if albedo == "per_feature" and family in ("stones", "cracks"):
        height, labels = procedural.make_height(family, size, seed=seed, return_labels=True, **params)
    else:
        height = procedural.make_height(family, size, seed=seed, **params)
    albedo_map = procedural.make_albedo(albedo, height, seed=seed + 1, labels=labels, **(albedo_params or {}))
    return GroundTruth(height=height, albedo=albedo_map, brdf=brdf)


def heightmap_truth(
    height_path: str,
    albedo_path: str | None = None,
    *,
    brdf: Brdf = Brdf(),
    boundary: str = "periodic",
    color=(0.6, 0.5, 0.4),
    height_scale: float = 1.0,
) -> GroundTruth:
    """A material from a height file (:func:`btftorch.io.read_height`) times height_scale
    (texels per unit value: a 16-bit PNG holds values in [0, 1]) and an optional albedo.exr
    (uniform otherwise).

    The height is made zero-mean (the reference plane is the mean surface).
    """
    height = read_height(height_path) * height_scale
    if not torch.isfinite(height).all():
        raise BtfInputError(f"{height_path}: height map holds NaN or Inf values")
    height = height - height.mean()
    if albedo_path:
        albedo = read_albedo(albedo_path)
        if albedo.shape[1:] != height.shape:
            raise BtfInputError(
                f"{albedo_path}: albedo is {tuple(albedo.shape[1:])} but the height map "
                f"{height_path} is {tuple(height.shape)}"
            )
    else:
        albedo = procedural.albedo_uniform(tuple(height.shape), color=color)
    return GroundTruth(height=height, albedo=albedo, brdf=brdf, boundary=boundary)


def recognise_capture(configs: torch.Tensor, setting: str = "auto") -> tuple[str, str]:
    """(capture, reason) of samples at configs (N, 4) radians: `setting` when it is object or
    tile, else (auto) an object when every sample has one view (a fixed camera: RTI,
    DiLiGenT, a single-view manifest), a tile otherwise.

    >>> import math
    >>> recognise_capture(torch.tensor([[0.3, 0.0, 0.0, 0.0], [0.5, 2.0, 0.0, 0.0]]))
    ('object', 'auto: all 2 samples have one view (theta_v 0.0, phi_v 0.0 deg)')
    """
    if setting in CAPTURES:
        return setting, "set by dataset.capture"
    views = torch.unique(torch.round(torch.rad2deg(configs[:, 2:]) * 1e3) / 1e3, dim=0)
    if len(views) == 1:
        tv, pv = views[0].tolist()
        return "object", f"auto: all {len(configs)} samples have one view (theta_v {tv:.1f}, phi_v {pv:.1f} deg)"
    return "tile", f"auto: the samples have {len(views)} views"


def spread_lights(configs: torch.Tensor, count: int, *, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(kept, held out) indices of N samples (N, 4) radians: `count` kept, spread over the light
    directions by farthest-point selection from a seeded first (:func:`btftorch.geometry.spread_subset`),
    in the order chosen; the others held out, in folder order.

    >>> c = torch.deg2rad(torch.tensor([[40.0, a, 0, 0] for a in range(0, 360, 45)]))
    >>> kept, held = spread_lights(c, 4, seed=0)
    >>> sorted(kept.tolist()), held.tolist()
    ([0, 2, 4, 6], [1, 3, 5, 7])
    """
    n = len(configs)
    if isinstance(count, bool) or not isinstance(count, int) or not 3 <= count <= n:
        raise BtfInputError(f"dataset.lights must be a whole number in [3, {n}] (the captures), got {count!r}")
    kept = spread_subset(config_directions(configs.to(torch.float64))[0], count, seed=seed)
    held = torch.ones(n, dtype=torch.bool, device=configs.device)
    held[kept] = False
    return kept, held.nonzero().squeeze(1)


def folder_dataset(
    path: str,
    *,
    mask: str | None = None,
    isotropic: bool = True,
    downsample: int = 1,
    capture: str = "auto",
) -> Dataset:
    """Captured samples from a folder (any form of CONVENTIONS.md); no ground truth but the
    measured normals a DiLiGenT folder has (normal_gt.exr).

    downsample: average each `downsample` x `downsample` block of texels into one (the edge
    rows and columns that do not fill a block are dropped); a coarse texel is valid when all
    of its fine texels are. capture: see :func:`recognise_capture`.
    """
    if isinstance(downsample, bool) or not isinstance(downsample, int) or downsample < 1:
        raise BtfInputError(f"dataset.downsample must be a whole number of at least 1, got {downsample!r}")
    samples = read_capture(path, mask=mask)
    normals_file = Path(path) / DILIGENT_NORMALS
    normals = read_normal_map(normals_file) if normals_file.is_file() else None
    if normals is not None and normals.shape[-2:] != samples.images.shape[-2:]:
        raise BtfInputError(
            f"{normals_file}: normals are {tuple(normals.shape[-2:])}, the images {tuple(samples.images.shape[-2:])}"
        )
    if downsample > 1:
        k = downsample
        h, w = samples.images.shape[-2] // k, samples.images.shape[-1] // k
        if min(h, w) < 8:
            raise BtfInputError(f"{path}: dataset.downsample={k} leaves {h} x {w} texels; at least 8 x 8 needed")
        samples.images = F.avg_pool2d(samples.images[..., : h * k, : w * k], k)
        if samples.mask is not None:
            fine = samples.mask[: h * k, : w * k].float()[None, None]
            samples.mask = (-F.max_pool2d(-fine, k))[0, 0] > 0.5
            if not samples.mask.any():
                raise BtfInputError(
                    f"{path}: dataset.downsample={k} leaves no valid texel: no {k} x {k} block "
                    "of the mask is valid throughout"
                )
        if normals is not None:
            pooled = F.avg_pool2d(normals[None, :, : h * k, : w * k], k)[0]
            length = pooled.norm(dim=0, keepdim=True)
            normals = torch.where(length > 0.5, pooled / length.clamp_min(1e-12), torch.zeros_like(pooled))
        samples.meta = {**samples.meta, "downsample": k}
    kind, reason = recognise_capture(samples.configs, capture)
    return Dataset(
        samples=samples, truth=None, isotropic=isotropic, capture=kind, capture_reason=reason, normals_truth=normals
    )


# ----------------------------------------------------------------------------- the stage


def use_compile(setting: str, pixels: int) -> bool:
    """Whether to torch.compile the marchers: 'true', 'false' or 'auto' (large jobs only)."""
    setting = str(setting).lower()
    return setting == "true" or (setting == "auto" and pixels > COMPILE_PIXELS)


def render_options(rc: RenderConfig, pixels: int) -> dict:
    """Keyword options of btftorch.render.render from a render config, for a job of `pixels`."""
    return {
        "method": rc.method,
        "step": rc.step,
        "interpolation": rc.interpolation,
        "chunk": rc.chunk,
        "compiled": use_compile(rc.compile, pixels),
    }


def missing_renderer(ds: DatasetConfig) -> str | None:
    """Why this machine cannot render the dataset's truth (Mitsuba absent), or None."""
    if getattr(ds, "renderer", "ours") != "mitsuba":
        return None
    from .oracle import LLVM_VARIANT, available, llvm_available  # noqa: PLC0415 - optional

    if not available():
        return "dataset.renderer=mitsuba: mitsuba is not installed (pip install btftorch[oracle])"
    if str(ds.mitsuba_variant) == LLVM_VARIANT and not llvm_available():
        return f"dataset.mitsuba_variant={LLVM_VARIANT}: Mitsuba's llvm variant needs libLLVM >= 19 (libllvm19)"
    return None


def build_dataset(
    ds: DatasetConfig,
    *,
    configs_deg: torch.Tensor | None = None,
    render_cfg: RenderConfig | None = None,
    device: torch.device | None = None,
) -> Dataset:
    """The Dataset a dataset config describes (synthetic, heightmap or folder); configs_deg:
    the configurations the ground truth will be rendered at too (for the compile decision);
    device: where its tensors go (the maps are made or read on the CPU, then moved once);
    None: the CPU."""
    if ds.kind == "folder":
        data = folder_dataset(
            ds.path, mask=ds.mask, isotropic=ds.isotropic, downsample=ds.downsample, capture=ds.capture
        )
        data.samples, data.normals_truth = to_device(data.samples, device), to_device(data.normals_truth, device)
        return data
    brdf = Brdf(specular=ds.brdf.specular, roughness=ds.brdf.roughness)
    if ds.kind == "synthetic":
        truth = synthetic_truth(
            ds.family,
            tuple(ds.size),
            seed=ds.seed,
            albedo=ds.albedo,
            height_params=dict(ds.height_params),
            albedo_params=dict(ds.albedo_params),
            brdf=brdf,
        )
        truth.boundary = ds.boundary
    else:  # heightmap (checks.check_config knows no other kind)
        truth = heightmap_truth(ds.height, ds.albedo, brdf=brdf, boundary=ds.boundary, height_scale=ds.height_scale)
    if ds.renderer == "mitsuba":
        truth.oracle = Oracle(
            spp=ds.spp, interreflection=ds.interreflection, seed=ds.seed, variant=str(ds.mitsuba_variant)
        )
    truth = to_device(truth, device)
    s = ds.samples
    sample_deg = sample_configs(s.kind, s.count, seed=s.seed, max_theta_l=s.max_theta_l, max_theta_v=s.max_theta_v)
    pixels = truth.height.numel() * (len(sample_deg) + (0 if configs_deg is None else len(configs_deg)))
    options = render_options(render_cfg or RenderConfig(), pixels)
    samples = render_samples(truth, sample_deg, noise=ds.noise, seed=ds.seed + 2, **options)
    samples.configs = perturb_lights(samples.configs, s.calibration_deg, seed=s.seed + 4)
    samples.meta = {"synthetic": ds.kind == "synthetic", "noise": ds.noise}
    return Dataset(samples=samples, truth=truth, isotropic=ds.isotropic)


@dataclass
class DatasetOutputs:
    """What the dataset stage hands on: the samples (and truth) to work from; periodic: the
    surface tiles; heldout: captures kept out of every stage (dataset.holdout); truth_configs
    (M, 4) radians: where the ground truth is wanted, rendered with truth_options (the render
    keywords) by :func:`write_outputs` into truth_btf (on disk, ground_truth/btf), and
    truth_shadow (M, H, W) where it lies in cast shadow; figures: what metrics.json records
    of the stage."""

    data: Dataset
    periodic: bool
    heldout: SampleSet | None = None
    truth_configs: torch.Tensor | None = None
    truth_options: dict = field(default_factory=dict)
    truth_btf: TruthBtf | None = None
    truth_shadow: torch.Tensor | None = None
    figures: dict = field(default_factory=dict)


def run(
    ds: DatasetConfig,
    render_cfg: RenderConfig,
    *,
    truth_configs_deg: torch.Tensor | None = None,
    device: torch.device | None = None,
) -> DatasetOutputs:
    """Make or read the samples; where the dataset has a ground truth and truth_configs_deg
    (N, 4) degrees are given, the truth is to be rendered there, as :func:`write_outputs`
    writes it (streamed: a dense BTF need not fit in memory). device: where the samples and
    the truth are (None: the CPU)."""
    t0 = time.perf_counter()
    data = build_dataset(ds, configs_deg=truth_configs_deg, render_cfg=render_cfg, device=device)
    warnings = []
    if ds.kind == "folder":
        warnings = data.samples.meta.get("read_warnings", []) + check_captures(data.samples, ds.path)
    heldout = None
    if ds.kind == "folder" and (ds.holdout or ds.lights is not None):
        if ds.lights is not None:
            keep, held = spread_lights(data.samples.configs, ds.lights, seed=ds.lights_seed)
        else:
            keep, held = holdout_split(data.samples.configs, ds.holdout)
        heldout = data.samples.subset(held) if len(held) else None
        data.samples = data.samples.subset(keep)
    outputs = DatasetOutputs(
        data=data, periodic=data.truth is not None and data.truth.boundary == "periodic", heldout=heldout
    )
    figures = outputs.figures
    figures.update(
        {
            "samples": len(data.samples),
            "image_size": list(data.samples.images.shape[-2:]),
            "time_samples_s": time.perf_counter() - t0,
        }
    )
    if heldout is not None:
        figures["heldout_captures"] = len(heldout)
    figures["capture"], figures["capture_reason"] = data.capture, data.capture_reason
    if ds.kind == "folder":
        log.info("capture: %s (%s)", data.capture, data.capture_reason)
    if warnings:
        figures["warnings"] = warnings
    if data.truth is not None and truth_configs_deg is not None:
        outputs.truth_configs = torch.deg2rad(truth_configs_deg).to(data.truth.height.device)
        outputs.truth_options = render_options(render_cfg, data.truth.height.numel() * len(truth_configs_deg))
        figures["ground_truth_configs"] = len(truth_configs_deg)
    return outputs


def write_outputs(
    out: Path, ds: DatasetConfig, outputs: DatasetOutputs, oc: OutputConfig, *, resume: bool = False
) -> None:
    """samples/ (made samples only), ground_truth/ and the contact sheet, into `out`. The
    truth's BTF, where run asked for it, is rendered here as it is written
    (:func:`write_truth_btf`; resume: keeping the images a killed run left), and set in
    `outputs` (truth_btf on disk, truth_shadow in memory) with its time in the figures."""
    data = outputs.data
    samples = to_device(data.samples, "cpu")  # files are written from the CPU
    provenance = {"btftorch": __version__, "dataset": asdict(ds) if is_dataclass(ds) else dict(ds)}
    if ds.kind != "folder":
        write_sampleset(out / "samples", samples, ext=oc.sample_ext, bits=oc.bits, meta={"provenance": provenance})
    if outputs.truth_configs is not None:
        truth, gt = data.truth, out / "ground_truth"
        write_height(gt / "height.exr", truth.height)
        write_albedo(gt / "albedo.exr", truth.albedo)
        t0 = time.perf_counter()
        # Where the truth is in cast shadow: the btfsynth stage scores those pixels apart.
        btf, outputs.truth_shadow = write_truth_btf(
            gt / "btf", truth, outputs.truth_configs, resume=resume, **outputs.truth_options
        )
        outputs.figures["time_ground_truth_s"] = time.perf_counter() - t0
        write_manifest(
            btf.folder,
            btf.names,
            btf.configs,
            size=(truth.albedo.shape[0], *truth.height.shape),
            meta={"provenance": provenance},
        )
        outputs.truth_btf = btf
        with atomic_write(gt / "material.json") as tmp:
            Path(tmp).write_text(
                json.dumps(
                    {
                        "brdf": asdict(truth.brdf),
                        "boundary": truth.boundary,
                        "isotropic": data.isotropic,
                        "renderer": "ours" if truth.oracle is None else {"mitsuba": asdict(truth.oracle)},
                    },
                    indent=2,
                )
            )
    if oc.contact_sheet:
        s = samples
        contact_sheet(
            out / "contact_sheet.png",
            s.images,
            s.configs_degrees(),
            title=f"{len(s)} samples ({ds.kind}{': ' + ds.family if ds.kind == 'synthetic' else ''})",
            max_images=oc.contact_max,
        )


def load_outputs(run_dir: Path, *, truth_btf: bool) -> DatasetOutputs:
    """The samples an earlier run wrote into `run_dir` (and its ground-truth BTF when
    `truth_btf` and it has one); the ground truth itself is not kept."""
    if not (run_dir / "samples" / "manifest.json").is_file():
        raise BtfInputError(
            f"from_run: '{run_dir}' has no samples/ (a folder dataset writes none): list 'dataset' in stages"
        )
    samples = read_sampleset(run_dir / "samples")
    ds = samples.meta.get("provenance", {}).get("dataset", {})
    outputs = DatasetOutputs(
        data=Dataset(samples=samples, isotropic=bool(ds.get("isotropic", True))),
        periodic=ds.get("kind") != "folder" and ds.get("boundary", "periodic") == "periodic",
    )
    truth = run_dir / "ground_truth" / "btf"
    if truth_btf and (truth / "manifest.json").is_file():
        names, configs = manifest_samples(truth)
        outputs.truth_btf = TruthBtf(folder=truth, names=names, configs=configs)
        height = run_dir / "ground_truth" / "height.exr"
        if height.is_file():
            # The cast shadow is not written; the truth's height gives it again, so that a
            # btfsynth job from this run scores shadows as the whole run did.
            outputs.truth_shadow = cast_shadow(
                read_height(height), configs.to(torch.float32), boundary="periodic" if outputs.periodic else "clamp"
            )
    return outputs
