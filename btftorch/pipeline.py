"""The pipeline: runs the stages a job asks for and writes their outputs into a run folder.

It takes the plain dataclass configs of :mod:`btftorch.config` (Hydra builds them, but any
caller can) and calls the stage functions; nothing here depends on Hydra.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import platform
import shutil
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, fields, is_dataclass
from pathlib import Path

import torch

from . import __version__
from . import btfsynth, scene, surfaces
from .checks import check_captures, check_config
from .config import BtfsynthConfig, Config, HeightsynthConfig, RenderConfig, SceneConfig, SolverConfig
from .datasets import (
    Dataset,
    folder_dataset,
    heightmap_truth,
    parse_configs,
    perturb_lights,
    random_configs,
    render_samples,
    sample_configs,
    synthetic_truth,
)
from .errors import BtfInputError, BtfOutputError
from .heightsynth import check_synthesis, synthesize
from .hfs import HfsOptions, HfsResult, baseline, solve
from .io import (
    SampleSet,
    atomic_write,
    is_temporary,
    read_albedo,
    read_exr,
    read_height,
    read_sampleset,
    remove_temporaries,
    sample_names,
    sampleset_files,
    write_albedo,
    write_exr,
    write_height,
    write_image,
    write_manifest,
    write_sampleset,
)
from .metrics import (height_rmse, masked_psnr, normal_error_stats, normals_from_height, psnr, ssim, ssim_map,
                      texture_metrics)
from .render import Brdf, render
from .viz import contact_sheet, energy_plot, height_panels, scene_panels

log = logging.getLogger(__name__)

#: Rendering more pixels than this in one job pays for compiling the marchers (about 30 s).
COMPILE_PIXELS = 10_000_000


def cpu_name() -> str:
    """The processor's model name (Linux /proc/cpuinfo), else what platform reports."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """What the figures of a run depend on: processor, cores, threads, versions."""
    return {
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "btftorch": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def peak_rss_mib() -> float | None:
    """The process's peak resident memory so far (MiB; None where the platform cannot say).
    A sweep worker that ran earlier jobs reports the largest of them too."""
    try:
        import resource  # noqa: PLC0415 - POSIX only
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024 if sys.platform == "darwin" else 1024)  # bytes on macOS, KiB on Linux


def use_compile(setting: str, pixels: int) -> bool:
    """Whether to torch.compile the marchers: 'true', 'false' or 'auto' (large jobs only)."""
    setting = str(setting).lower()
    return setting == "true" or (setting == "auto" and pixels > COMPILE_PIXELS)


def render_options(rc, pixels: int) -> dict:
    """Keyword options of btftorch.render.render from a render config, for a job of `pixels`."""
    return {"method": rc.method, "step": rc.step, "interpolation": rc.interpolation,
            "chunk": rc.chunk, "compiled": use_compile(rc.compile, pixels)}


def build_dataset(ds, *, configs_deg: torch.Tensor | None = None, render_cfg=None) -> Dataset:
    """The Dataset a dataset config describes (synthetic, heightmap or folder)."""
    if ds.kind == "folder":
        return folder_dataset(ds.path, mask=ds.mask, isotropic=ds.isotropic, downsample=ds.downsample)
    brdf = Brdf(specular=ds.brdf.specular, roughness=ds.brdf.roughness)
    if ds.kind == "synthetic":
        truth = synthetic_truth(ds.family, tuple(ds.size), seed=ds.seed, albedo=ds.albedo,
                                height_params=dict(ds.height_params), albedo_params=dict(ds.albedo_params),
                                brdf=brdf)
        truth.boundary = ds.boundary
    else:  # heightmap (checks.check_config knows no other kind)
        truth = heightmap_truth(ds.height, ds.albedo, brdf=brdf, boundary=ds.boundary)
    s = ds.samples
    sample_deg = sample_configs(s.kind, s.count, seed=s.seed, max_theta_l=s.max_theta_l,
                                max_theta_v=s.max_theta_v)
    pixels = truth.height.numel() * (len(sample_deg) + (0 if configs_deg is None else len(configs_deg)))
    options = render_options(render_cfg or RenderConfig(), pixels)
    samples = render_samples(truth, sample_deg, noise=ds.noise, seed=ds.seed + 2, **options)
    samples.configs = perturb_lights(samples.configs, s.calibration_deg, seed=s.seed + 4)
    samples.meta = {"synthetic": ds.kind == "synthetic", "noise": ds.noise}
    return Dataset(samples=samples, truth=truth, isotropic=ds.isotropic)


def _plain(cfg) -> dict:
    return asdict(cfg) if is_dataclass(cfg) else dict(cfg)


def run_dataset_stage(cfg: Config, out: Path, context: dict) -> dict:
    """Make or read the samples; write them, the ground truth and a contact sheet into `out`.

    Leaves the Dataset in context["dataset"] for the stages after it.
    """
    ds = cfg.dataset
    configs_deg = None
    if ds.kind != "folder" and cfg.output.ground_truth:
        # A btfsynth job is scored on its own shard: the truth renders only those configurations.
        configs_deg = btfsynth_targets(cfg)[0] if "btfsynth" in cfg.stages else parse_configs(cfg.configs)
    t0 = time.perf_counter()
    data = build_dataset(ds, configs_deg=configs_deg, render_cfg=cfg.render)
    warnings = []
    if ds.kind == "folder":
        warnings = data.samples.meta.get("read_warnings", []) + check_captures(data.samples, ds.path)
    if ds.kind == "folder" and ds.holdout:
        keep, held = btfsynth.holdout_split(data.samples.configs, ds.holdout)
        context["heldout_captures"] = data.samples.subset(held)
        data.samples = data.samples.subset(keep)
    context["dataset"] = data
    context["periodic"] = data.truth is not None and data.truth.boundary == "periodic"
    figures: dict = {"samples": len(data.samples), "image_size": list(data.samples.images.shape[-2:]),
                     "time_samples_s": time.perf_counter() - t0}
    if "heldout_captures" in context:
        figures["heldout_captures"] = len(context["heldout_captures"])
    if warnings:
        figures["warnings"] = warnings
    provenance = {"btftorch": __version__, "dataset": _plain(ds)}
    if ds.kind != "folder":
        write_sampleset(out / "samples", data.samples, ext=cfg.output.sample_ext, bits=cfg.output.bits,
                        meta={"provenance": provenance})
    if data.truth is not None and configs_deg is not None:
        t1 = time.perf_counter()
        truth = data.truth
        pixels = truth.height.numel() * len(configs_deg)
        rendered = render(truth.height, truth.albedo, torch.deg2rad(configs_deg), brdf=truth.brdf,
                          boundary=truth.boundary, progress=True, **render_options(cfg.render, pixels))
        btf = SampleSet(images=rendered.images, configs=torch.deg2rad(configs_deg))
        # Where the truth is in cast shadow: the btfsynth stage scores those pixels apart.
        context["ground_truth_shadow"] = rendered.shadow
        figures["time_ground_truth_s"] = time.perf_counter() - t1
        figures["ground_truth_configs"] = len(configs_deg)
        gt = out / "ground_truth"
        write_height(gt / "height.exr", truth.height)
        write_albedo(gt / "albedo.exr", truth.albedo)
        write_sampleset(gt / "btf", btf, ext="exr", meta={"provenance": provenance})
        context["ground_truth_btf"] = btf
        with atomic_write(gt / "material.json") as tmp:
            Path(tmp).write_text(json.dumps({"brdf": asdict(truth.brdf), "boundary": truth.boundary,
                                             "isotropic": data.isotropic}, indent=2))
    if cfg.output.contact_sheet:
        s: SampleSet = data.samples
        contact_sheet(out / "contact_sheet.png", s.images, s.configs_degrees(),
                      title=f"{len(s)} samples ({ds.kind}{': ' + ds.family if ds.kind == 'synthetic' else ''})",
                      max_images=cfg.output.contact_max)
    return figures


def hfs_options(sc: SolverConfig) -> HfsOptions:
    """The solver config as HfsOptions (every field but method and heldout)."""
    return HfsOptions(**{f.name: getattr(sc, f.name) for f in fields(HfsOptions)})


def recover(samples: SampleSet, sc: SolverConfig) -> HfsResult:
    """Height and albedo of a sample set by the configured solver (hfs or baseline)."""
    if sc.method == "hfs":
        return solve(samples.images, samples.configs.to(torch.float32), intensity=samples.light_intensity,
                     mask=samples.mask, opts=hfs_options(sc))
    if sc.method == "baseline":
        if (samples.configs[:, 2] > 0).any():
            log.warning("the baseline treats every sample as seen from the normal (theta_v = 0)")
        height, albedo = baseline(samples.images, samples.configs.to(torch.float32), samples.light_intensity)
        k, _, h, w = samples.images.shape
        return HfsResult(height=height - height.mean(), albedo=albedo, classes=torch.zeros(k, h, w, dtype=torch.uint8),
                         weights=torch.ones(k, h, w), residual=torch.zeros(k, h, w))
    raise BtfInputError(f"solver.method must be hfs or baseline; got '{sc.method}'")


def score_recovery(height: torch.Tensor, albedo: torch.Tensor, truth, *, heldout: int, seed: int,
                   render_opts: dict, brdf: Brdf = Brdf()) -> dict:
    """Normal errors, height RMSE and relighting PSNR under `heldout` new lights (fixed view).

    The recovery is relit with its own (fitted) brdf; the truth with the true one.
    """
    figures = normal_error_stats(normals_from_height(height), normals_from_height(truth.height))
    figures["height_rmse"] = height_rmse(height, truth.height)
    if heldout > 0:
        lights = torch.deg2rad(random_configs(heldout, seed=seed + 1000, max_theta_l=75, fixed_view=True))
        truth_images = render(truth.height, truth.albedo, lights.float(), brdf=truth.brdf,
                              boundary=truth.boundary, **render_opts).images
        relit = render(height, albedo, lights.float(), brdf=brdf, boundary=truth.boundary, **render_opts).images
        figures["relight_psnr_db"] = psnr(relit, truth_images)
    return figures


def run_hfs_stage(cfg: Config, out: Path, context: dict) -> dict:
    """Recover height and albedo from the samples; write maps, classes, residuals and energy."""
    data: Dataset = context["dataset"]
    samples = data.samples
    sc = cfg.solver
    t0 = time.perf_counter()
    result = recover(samples, sc)
    figures: dict = {"method": sc.method, "time_solve_s": time.perf_counter() - t0,
                     "images": len(samples), "warnings": result.warnings,
                     "outlier_share": (result.classes != 0).float().mean().item(),
                     "brdf": asdict(result.brdf)}
    context["recovered"] = result
    folder = out / "hfs"
    write_height(folder / "height.exr", result.height)
    write_albedo(folder / "albedo.exr", result.albedo if result.albedo.shape[0] == 3
                 else result.albedo.expand(3, -1, -1))
    write_exr(folder / "residual.exr", result.residual[:, None].amax(0))
    configs_deg = samples.configs_degrees()
    class_colors = torch.tensor([[0.55, 0.55, 0.55], [0.05, 0.05, 0.4], [1.0, 0.8, 0.1]])
    contact_sheet(folder / "classes.png", class_colors[result.classes.long()].permute(0, 3, 1, 2) ** 2.2,
                  configs_deg, title="sample classes: gray normal, blue shadow, yellow highlight",
                  max_images=cfg.output.contact_max)
    contact_sheet(folder / "weights.png", result.weights[:, None], configs_deg, title="sample weights",
                  max_images=cfg.output.contact_max)
    peak = float(result.residual.max().clamp_min(1e-8))
    contact_sheet(folder / "residual.png", (result.residual[:, None] / peak), configs_deg,
                  title=f"|residual| per sample (white = {peak:.3g})", max_images=cfg.output.contact_max)
    if result.energy:
        write_energy(folder, result.energy)
    if data.truth is not None:
        opts = render_options(cfg.render, data.truth.height.numel() * 2 * sc.heldout)
        figures["accuracy"] = score_recovery(result.height, result.albedo, data.truth, heldout=sc.heldout,
                                             seed=cfg.dataset.seed, render_opts=opts, brdf=result.brdf)
    return figures


def write_energy(folder: Path, energy: list[dict]) -> None:
    """energy.csv (one row per L-BFGS iteration) and energy.png (energy against iteration)."""
    keys = list(energy[0])
    lines = [",".join(keys)] + [",".join(f"{row[k]:.9g}" if isinstance(row[k], float) else str(row[k])
                                         for k in keys) for row in energy]
    with atomic_write(folder / "energy.csv") as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    energy_plot(folder / "energy.png", energy)


def run_heightsynth_stage(cfg: Config, out: Path, context: dict) -> dict:
    """Grow a new height map (and albedo) from the exemplar; write it, a picture and its statistics."""
    hc: HeightsynthConfig = cfg.heightsynth
    albedo = None
    if hc.exemplar:
        exemplar = read_height(hc.exemplar)
        if not torch.isfinite(exemplar).all():
            raise BtfInputError(f"heightsynth.exemplar: {hc.exemplar} holds NaN or Inf heights")
        source = str(hc.exemplar)
    elif "recovered" in context:
        exemplar = context["recovered"].height
        albedo = context["recovered"].albedo if hc.albedo else None
        source = "recovered height (stage hfs)"
    else:
        raise BtfInputError("stages: 'heightsynth' needs heightsynth.exemplar=PATH or the 'hfs' stage before it")
    t0 = time.perf_counter()
    result = synthesize(exemplar, tuple(hc.size), patch=hc.patch, epsilon=hc.epsilon, levels=hc.levels,
                        passes=hc.passes, candidates=hc.candidates, random_candidates=hc.random_candidates,
                        jitter=hc.jitter, method=hc.method, extra=albedo, periodic=hc.periodic, seed=hc.seed)
    figures: dict = {"exemplar": source, "exemplar_size": list(exemplar.shape), "size": list(hc.size),
                     "method": hc.method, "time_synthesis_s": time.perf_counter() - t0}
    t1 = time.perf_counter()
    figures["statistics"] = texture_metrics(result.height, exemplar)
    figures["warning"] = check_synthesis(result.height, exemplar)
    figures["time_metrics_s"] = time.perf_counter() - t1
    # CONVENTIONS: synthetic height maps are zero-mean (the library keeps exemplar values).
    figures["mean_removed"] = result.height.mean().item()
    context["synthesized"] = (result.height - figures["mean_removed"], result.extra)
    folder = out / "heightsynth"
    write_height(folder / "height_synth.exr", result.height - figures["mean_removed"])
    if result.extra is not None:
        write_albedo(folder / "albedo_synth.exr", result.extra)
    height_panels(folder / "exemplar_vs_synth.png", [exemplar, result.height], ["exemplar", "synthesized"],
                  title=f"heightsynth ({hc.method}, patch {hc.patch}, seed {hc.seed}); same gray scale")
    return figures


def shard_configs(targets: torch.Tensor, shard: int, num_shards: int) -> torch.Tensor:
    """The rows of targets (M, 4) that shard `shard` of `num_shards` makes: shard, shard + n, ..."""
    return targets[shard::num_shards]


def btfsynth_targets(cfg: Config) -> tuple[torch.Tensor, str]:
    """The configurations (degrees) this job's btfsynth stage makes (its shard) and their spec."""
    bc = cfg.btfsynth
    spec = bc.configs or cfg.configs
    targets = parse_configs(spec, key="btfsynth.configs" if bc.configs else "configs")
    return shard_configs(targets, bc.shard, bc.num_shards), spec


def run_btfsynth_stage(cfg: Config, out: Path, context: dict) -> dict:
    """The BTF at btfsynth.configs (this shard's), written image by image into btfsynth/btf.

    Images already in that folder (a killed or repeated run) are read back, not made again.
    Scored against the ground truth's BTF when the dataset stage rendered the same configurations.
    """
    bc: BtfsynthConfig = cfg.btfsynth
    data: Dataset = context["dataset"]
    recovered: HfsResult = context["recovered"]
    if bc.mode == "synthesize":
        height, albedo = context["synthesized"]
        if albedo is None:  # an exemplar file without albedo: the recovered mean colour, uniform
            albedo = recovered.albedo.mean((1, 2), keepdim=True).expand(-1, *height.shape)
        periodic = True
    else:  # reconstruct
        height, albedo, periodic = recovered.height, recovered.albedo, context.get("periodic", False)
    targets_deg, spec = btfsynth_targets(cfg)
    targets = torch.deg2rad(targets_deg.double())
    samples = data.samples
    options = dict(height=height, albedo=albedo, brdf=recovered.brdf, k=bc.k, isotropic=data.isotropic,
                   rotate=bc.rotate, periodic=periodic, block_sizes=tuple(bc.block_sizes),
                   search_radius=bc.search_radius, align=bc.align, max_distance=bc.max_distance, batch=bc.batch)
    figures: dict = {"mode": bc.mode, "configs": len(targets), "shard": [bc.shard, bc.num_shards]}
    folder = out / "btfsynth" / "btf"
    names = sample_names(targets, "exr")
    todo = torch.tensor([not (context.get("resume") and (folder / n).is_file()) for n in names], dtype=torch.bool)
    figures["resumed"] = int((~todo).sum())
    method, shading = bc.method, bc.shading
    t0 = time.perf_counter()
    if method == "auto" and len(samples) < 4:
        method = "blockcopy"
        figures["auto_skipped"] = f"{len(samples)} samples: too few to hold any out; blockcopy used"
        log.warning("btfsynth.method=auto: %s", figures["auto_skipped"])
    if method == "auto" and bc.mode == "synthesize":
        # A new surface has no held-out truth; verbatim copies keep the samples' statistics
        # best (BENCHMARKS.md, synthesize mode), the template's shading keeps only the render's.
        method, shading = "blockcopy", "reference"
        figures["auto_rule"] = "synthesize mode: blockcopy with verbatim (reference) shading"
    if method == "auto" and todo.any():
        (method, shading), figures["auto_scores_db"] = choose_method(samples, cfg, options)
        figures["time_select_s"] = time.perf_counter() - t0
    elif method == "auto":  # nothing left to make: the earlier run's choice stands
        meta = json.loads((folder / "manifest.json").read_text()).get("meta", {}) if (
            folder / "manifest.json").is_file() else {}
        method, shading = meta.get("method", "blockcopy"), meta.get("shading", shading)
    figures["method"], figures["shading"] = method, shading
    context["btfsynth_choice"] = (method, shading)
    if todo.any():
        positions = todo.nonzero().squeeze(1)

        def write(index: torch.Tensor, batch: torch.Tensor) -> None:
            for i, image in zip(positions[index].tolist(), batch):
                _write_btf_image(folder, names[i], image, previews=bc.previews)

        _, refs, warnings = btfsynth.synthesize(targets[todo], samples.images, samples.configs, method=method,
                                                mode=bc.mode, shading=shading, economy=bc.economy, write=write,
                                                progress=True, **options)
        figures["warnings"] = warnings
        figures["nearest_distance_max"] = refs.distance[:, 0].max().item()
    elapsed = time.perf_counter() - t0
    figures["time_synthesis_s"] = elapsed
    figures["time_per_image_s"] = elapsed / max(1, int(todo.sum()))
    size = tuple(height.shape) if method in ("blockcopy", "render") else tuple(samples.images.shape[-2:])
    write_manifest(folder, names, targets, size=(samples.images.shape[1], *size),
                   meta={"method": method, "shading": shading, "mode": bc.mode, "configs": spec,
                         "shard": [bc.shard, bc.num_shards], "btftorch": __version__})
    truth = context.get("ground_truth_btf")
    scored = (truth is not None and bc.mode == "reconstruct" and truth.configs.shape == targets.shape
              and torch.allclose(truth.configs, targets, atol=1e-9))
    shown = torch.linspace(0, len(names) - 1, min(len(names), cfg.output.contact_max)).round().long().unique()
    on_sheet = set(shown.tolist())
    shadow = context.get("ground_truth_shadow") if scored else None
    sheet, sums = [], dict.fromkeys(("sse", "ssim", "sse_shadow", "ssim_shadow", "shadow_values"), 0.0)
    # Read back in chunks: a dense BTF need not fit in memory.
    for start in range(0, len(names), 64):
        index = range(start, min(start + 64, len(names)))
        chunk = torch.stack([read_exr(folder / names[i]) for i in index])
        sheet += [chunk[i - start] for i in index if i in on_sheet]
        if scored:
            a, b = chunk.clamp(0, 1), truth.images[start:start + len(index)].clamp(0, 1)
            error, similarity = (a - b).double().square(), ssim_map(a, b).double()
            sums["sse"] += float(error.mean()) * len(index)
            sums["ssim"] += float(similarity.mean()) * len(index)
            if shadow is not None:
                dark = shadow[start:start + len(index), None].expand_as(error)
                sums["sse_shadow"] += float(error[dark].sum())
                sums["ssim_shadow"] += float(similarity[dark].sum())
                sums["shadow_values"] += int(dark.sum())
    if cfg.output.contact_sheet:
        contact_sheet(out / "btfsynth" / "contact_sheet.png", torch.stack(sheet), targets_deg[shown],
                      title=f"synthesized BTF ({method}, {bc.mode}, {len(targets)} configurations)",
                      max_images=cfg.output.contact_max)
    held = context.get("heldout_captures")
    if held is not None and bc.mode == "reconstruct":
        # Real data has no truth BTF: the captures kept out of every stage are predicted instead.
        predicted = btfsynth.synthesize(held.configs, samples.images, samples.configs, method=method,
                                        shading=shading, **options)[0].clamp(0, 1)
        captured, mask = held.images.clamp(0, 1), held.mask
        figures["accuracy"] = {"psnr_db": psnr(predicted, captured) if mask is None else masked_psnr(
                                   predicted, captured, mask),
                               "ssim": ssim(predicted, captured, mask=mask), "heldout_captures": len(held)}
    if scored:
        figures["accuracy"] = {"psnr_db": 10 * math.log10(1 / max(sums["sse"] / len(names), 1e-12)),
                               "ssim": sums["ssim"] / len(names)}
        if shadow is not None:
            # Pixels in the truth's cast shadow (attached shadow is shading): where the
            # relief must be right, not only the shading.
            values = sums["shadow_values"]
            figures["accuracy"]["shadow_share"] = values / truth.images.numel()
            if values:
                figures["accuracy"]["psnr_shadow_db"] = 10 * math.log10(1 / max(sums["sse_shadow"] / values, 1e-12))
                figures["accuracy"]["ssim_shadow"] = sums["ssim_shadow"] / values
    return figures


def choose_method(samples: SampleSet, cfg: Config, options: dict) -> tuple[tuple[str, str], dict]:
    """btfsynth.method=auto: hold out btfsynth.holdout samples, recover the height from the
    others with the same solver, and take the candidate that predicts the held-out ones best
    (reconstruct mode; a new surface has no held-out truth and follows a fixed rule). All of
    it on the central btfsynth.select_crop texels, where the sample is larger."""
    # The solver needs 3 samples of its own.
    keep, held = btfsynth.holdout_split(samples.configs, min(cfg.btfsynth.holdout, len(samples) - 3))
    images, mask, periodic = samples.images, samples.mask, options["periodic"]
    crop = cfg.btfsynth.select_crop
    if crop is not None:
        h, w = images.shape[-2:]
        if h > crop or w > crop:
            top, left = max(0, (h - crop) // 2), max(0, (w - crop) // 2)
            window = (slice(top, top + crop), slice(left, left + crop))
            # A crop of a tile no longer wraps around.
            images, periodic = images[..., window[0], window[1]], False
            mask = None if mask is None else mask[window]
    kept = SampleSet(images=images, configs=samples.configs, light_intensity=samples.light_intensity,
                     mask=mask).subset(keep)
    fit = recover(kept, cfg.solver)
    trial = {**options, "height": fit.height, "albedo": fit.albedo, "brdf": fit.brdf, "periodic": periodic}
    return btfsynth.select_method(kept.images, kept.configs, images[held], samples.configs[held], **trial)


def run_scene_stage(cfg: Config, out: Path, context: dict) -> dict:
    """Each scene shape pictured by ray casting its relief and with the BTF, side by side.

    The relief is the true height (synthetic data) or the recovered one; the BTF is made
    from the samples for the union of the configurations the pictures need.
    """
    sc: SceneConfig = cfg.scene
    data: Dataset = context["dataset"]
    recovered: HfsResult = context["recovered"]
    truth = data.truth
    table, albedo, brdf = ((truth.height, truth.albedo, truth.brdf) if truth is not None
                           else (recovered.height, recovered.albedo, recovered.brdf))
    try:
        lod = surfaces.build_lod(table, scale=sc.texels_per_unit, amplitude=1.0 / sc.texels_per_unit)
        theta, phi = (math.radians(a) for a in sc.light)
        light = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
        camera = surfaces.Camera(position=(0.0, 0.0, sc.distance), fov=math.radians(sc.fov_deg),
                                 orthographic=sc.orthographic, width=sc.width)
        size = tuple(sc.size)
        needs = {shape: scene.scene_configs(shape, lod, camera, light, size=size,
                                            tolerance=math.radians(sc.tolerance_deg), radius=sc.radius)
                 for shape in sc.shapes}
    except ValueError as err:
        raise BtfInputError(f"scene: {err}") from None
    every = torch.cat([n.configs for n in needs.values()])
    union, inverse = scene.quantize_configs(every, math.radians(sc.tolerance_deg))
    bc = cfg.btfsynth
    method, shading = context.get("btfsynth_choice", (bc.method, bc.shading))
    method = "blockcopy" if method == "auto" else method
    t0 = time.perf_counter()
    btf, _, warnings = btfsynth.synthesize(
        union, data.samples.images, data.samples.configs, height=recovered.height, albedo=recovered.albedo,
        brdf=recovered.brdf, method=method, shading=shading, k=bc.k, isotropic=data.isotropic, rotate=bc.rotate,
        periodic=True, block_sizes=tuple(bc.block_sizes), search_radius=bc.search_radius, align=bc.align,
        max_distance=bc.max_distance, batch=bc.batch, progress=True)
    figures: dict = {"method": method, "shading": shading, "tolerance_deg": sc.tolerance_deg,
                     "configs_union": len(union), "configs_full_ubo81": 81 * 81,
                     "time_synthesis_s": time.perf_counter() - t0, "warnings": warnings, "shapes": {}}
    panels, start = [], 0
    for shape, need in needs.items():
        index = torch.where(need.index >= 0, inverse[start:start + len(need.configs)][need.index.clamp_min(0)], -1)
        start += len(need.configs)
        t1 = time.perf_counter()
        picture = scene.shade(need._replace(index=index), btf)
        t_shade = time.perf_counter() - t1
        quadric = {"plane": surfaces.plane, "sphere": surfaces.sphere, "cylinder": surfaces.cylinder}[shape]
        t2 = time.perf_counter()
        geo = surfaces.render_geometric(quadric() if shape == "plane" else quadric(sc.radius), lod, camera, light,
                                        albedo=albedo, brdf=brdf, size=size)
        t_geo = time.perf_counter() - t2
        a, b = picture.clamp(0, 1)[None], geo.images.clamp(0, 1)[None]
        figures["shapes"][shape] = {"configs_needed": len(need.configs), "psnr_db": psnr(a, b), "ssim": ssim(a, b),
                                    "time_geometric_s": t_geo, "time_btf_shading_s": t_shade}
        panels.append((shape, geo.images, picture))
    scene_panels(out / "scene" / "scenes.png", panels,
                 title=f"geometric (ray cast relief) | BTF ({method}, {len(union)} configurations at "
                       f"{sc.tolerance_deg:g} deg) | |difference| x 4")
    return figures


def _write_btf_image(folder: Path, name: str, image: torch.Tensor, *, previews: bool) -> None:
    """One BTF image (linear EXR, and an sRGB PNG preview when asked), each written atomically."""
    write_exr(folder / name, image)
    if previews:
        write_image(folder.parent / "previews" / Path(name).with_suffix(".png"), image.clamp(0, 1), bits=8)


def load_run(run_dir: str | os.PathLike, cfg: Config, context: dict) -> list[str]:
    """Fill context with the outputs of an earlier run for the stages this job does not run.

    samples/ (and ground_truth/btf when btfsynth runs) for 'dataset', hfs/ for 'hfs',
    heightsynth/ for 'heightsynth'; returns what was loaded.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise BtfInputError(f"from_run: '{run_dir}' is not a folder")
    loaded = []
    if "dataset" not in cfg.stages:
        if not (run_dir / "samples" / "manifest.json").is_file():
            raise BtfInputError(f"from_run: '{run_dir}' has no samples/ (a folder dataset writes none): "
                                "list 'dataset' in stages")
        samples = read_sampleset(run_dir / "samples")
        ds = samples.meta.get("provenance", {}).get("dataset", {})
        context["dataset"] = Dataset(samples=samples, isotropic=bool(ds.get("isotropic", True)))
        context["periodic"] = ds.get("kind") != "folder" and ds.get("boundary", "periodic") == "periodic"
        truth = run_dir / "ground_truth" / "btf"
        if "btfsynth" in cfg.stages and (truth / "manifest.json").is_file():
            context["ground_truth_btf"] = read_sampleset(truth)
        loaded.append("dataset")
    if "hfs" not in cfg.stages and (run_dir / "hfs" / "height.exr").is_file():
        metrics = run_dir / "metrics.json"
        brdf = json.loads(metrics.read_text())["stages"].get("hfs", {}).get("brdf", {}) if metrics.is_file() else {}
        height = read_height(run_dir / "hfs" / "height.exr")
        context["recovered"] = HfsResult(height=height, albedo=read_albedo(run_dir / "hfs" / "albedo.exr"),
                                         classes=torch.zeros(0), weights=torch.zeros(0), residual=torch.zeros(0),
                                         brdf=Brdf(**brdf))
        loaded.append("hfs")
    synth = run_dir / "heightsynth" / "height_synth.exr"
    if "heightsynth" not in cfg.stages and synth.is_file():
        albedo = run_dir / "heightsynth" / "albedo_synth.exr"
        context["synthesized"] = (read_height(synth), read_albedo(albedo) if albedo.is_file() else None)
        loaded.append("heightsynth")
    return loaded


def from_run_files(run_dir: Path, stages: list[str]) -> list[Path]:
    """The files :func:`load_run` may read from the run `run_dir` for a job of `stages`."""
    files = []
    if "dataset" not in stages:
        files += sampleset_files(run_dir / "samples")
        if "btfsynth" in stages:
            files += sampleset_files(run_dir / "ground_truth" / "btf")
    if "hfs" not in stages:
        files += [run_dir / "hfs" / "height.exr", run_dir / "hfs" / "albedo.exr", run_dir / "metrics.json"]
    if "heightsynth" not in stages:
        files += [run_dir / "heightsynth" / "height_synth.exr", run_dir / "heightsynth" / "albedo_synth.exr"]
    return files


STAGES = {"dataset": run_dataset_stage, "hfs": run_hfs_stage, "heightsynth": run_heightsynth_stage,
          "btfsynth": run_btfsynth_stage, "scene": run_scene_stage}


def run(cfg: Config, out_dir: str | os.PathLike, *, keep: tuple[str, ...] = ()) -> dict:
    """Run the stages `cfg.stages` in order into `out_dir`; returns and writes metrics.json.

    The folder must be this run's (see :func:`claim_folder`): empty, or holding a run of this
    same config and inputs, which is resumed, or `overwrite` set. `keep` names what the caller
    wrote there for this run before it (Hydra's .hydra/ and log file): no run's outputs.
    """
    check_config(cfg)
    out = Path(out_dir)
    if cfg.from_run and Path(cfg.from_run).resolve() == out.resolve():
        raise BtfInputError(f"from_run: '{cfg.from_run}' is this run's own folder; write the run elsewhere")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    digest = run_digest(cfg)
    same = claim_folder(out, digest, overwrite=cfg.overwrite, keep=keep)
    if remove_temporaries(out):
        log.info("%s: removed the temporary files of an interrupted run", out)
    done = _finished_metrics(out, digest) if cfg.resume and same else None
    if done is not None:
        log.info("%s already holds a finished run of this config and inputs (resume=false runs it again)", out)
        return done
    metrics: dict = {"machine": machine_info(), "config_sha256": digest.config_sha256,
                     "inputs_sha256": digest.inputs_sha256, "stages": {}}
    start = time.perf_counter()
    # Images an interrupted run left are kept only if that run had this same config and inputs.
    context: dict = {"resume": cfg.resume and same}
    with atomic_write(out / RUN_MARKER) as tmp:
        Path(tmp).write_text(json.dumps(asdict(digest), indent=1))
    # A suite entry on data this machine lacks (real captures) is a skip, not a failure.
    missing = [str(path) for path in (cfg.suite.requires or []) if not Path(path).exists()]
    if missing:
        metrics["skipped"] = {"reason": cfg.suite.note or "required data absent", "missing": missing}
        metrics["time_total_s"] = time.perf_counter() - start
        _write_metrics(out, metrics)
        log.warning("skipped: %s absent (%s)", ", ".join(missing), cfg.suite.note)
        return metrics
    if cfg.from_run:
        metrics["from_run"] = {"folder": str(cfg.from_run), "loaded": load_run(cfg.from_run, cfg, context)}
    for stage in cfg.stages:
        t0 = time.perf_counter()
        log.info("stage %s", stage)
        try:
            figures = STAGES[stage](cfg, out, context)
        except (Exception, KeyboardInterrupt) as err:
            # The run's record says where and why it stopped (a sweep's report lists it), where
            # the disk takes it: a full one may, the failed write's temporary being gone.
            metrics["failure"] = {"stage": stage, "type": type(err).__name__, "message": str(err) or "interrupted"}
            metrics["time_total_s"] = time.perf_counter() - start
            with contextlib.suppress(OSError):
                _write_metrics(out, metrics)
            raise
        figures["time_s"] = time.perf_counter() - t0
        metrics["stages"][stage] = figures
        log.info("stage %s done in %.2f s", stage, figures["time_s"])
    metrics["time_total_s"] = time.perf_counter() - start
    metrics["peak_rss_mib"] = peak_rss_mib()
    _write_metrics(out, metrics)
    return metrics


#: A run folder's owner, written before any output (metrics.json comes only at the end).
RUN_MARKER = "run_digest.json"


@dataclass
class RunDigest:
    """Which run a folder holds: its config and the content of its input files.

    settings: what config_sha256 hashes; inputs: the SHA-256 of the files each config key
    names (input_files). Both are kept to say what differs when a folder is refused.
    """

    config_sha256: str
    inputs_sha256: str
    settings: dict
    inputs: dict

    def same_run(self, other: RunDigest | None) -> bool:
        return other is not None and (other.config_sha256, other.inputs_sha256) == (
            self.config_sha256, self.inputs_sha256)

    def differences(self, old: RunDigest) -> str:
        """What differs from the run `old`, for a message."""
        if old.config_sha256 != self.config_sha256:
            was, now = dict(_flat(old.settings)), dict(_flat(self.settings))
            keys = [k for k in sorted(was.keys() | now.keys()) if was.get(k) != now.get(k)]
            shown = ", ".join(f"{k}: {was.get(k, 'absent')!r} -> {now.get(k, 'absent')!r}" for k in keys[:6])
            return (f"another config (its config_sha256 {old.config_sha256[:12]}, this run's "
                    f"{self.config_sha256[:12]}: {shown}{', ...' if len(keys) > 6 else ''})")
        keys = [k for k in sorted(old.inputs.keys() | self.inputs.keys()) if old.inputs.get(k) != self.inputs.get(k)]
        return (f"other inputs (its inputs_sha256 {old.inputs_sha256[:12]}, this run's "
                f"{self.inputs_sha256[:12]}: the files of {', '.join(keys)} changed)")


def _flat(settings: dict, prefix: str = "") -> Iterator[tuple[str, object]]:
    for key, value in settings.items():
        if isinstance(value, dict):
            yield from _flat(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _settings(cfg: Config) -> dict:
    """The settings that decide a run's results (not threads, resume or overwrite), as JSON values."""
    settings = {k: v for k, v in asdict(cfg).items() if k not in ("threads", "resume", "overwrite")}
    return json.loads(json.dumps(settings, default=str))


def config_digest(cfg: Config) -> str:
    """SHA-256 of the settings that decide a run's results."""
    return hashlib.sha256(json.dumps(_settings(cfg), sort_keys=True).encode()).hexdigest()


def input_files(cfg: Config) -> dict[str, list[Path]]:
    """The files a run reads, by the config key that names them."""
    ds, files = cfg.dataset, {}
    if "dataset" in cfg.stages and ds.kind == "folder":
        files["dataset.path"] = sampleset_files(ds.path)
        if ds.mask:
            files["dataset.mask"] = [Path(ds.mask)]
    elif "dataset" in cfg.stages and ds.kind == "heightmap":
        files["dataset.height"] = [Path(ds.height)]
        if ds.albedo:
            files["dataset.albedo"] = [Path(ds.albedo)]
    for key, spec in (("configs", cfg.configs), ("btfsynth.configs", cfg.btfsynth.configs)):
        if spec and str(spec).strip().partition(":")[0] != "ubo81":
            files[key] = [Path(spec)]
    if "heightsynth" in cfg.stages and cfg.heightsynth.exemplar:
        files["heightsynth.exemplar"] = [Path(cfg.heightsynth.exemplar)]
    if cfg.from_run:
        files["from_run"] = from_run_files(Path(cfg.from_run), cfg.stages)
    return files


def run_digest(cfg: Config) -> RunDigest:
    """The config's digest and the SHA-256 of the content of every input file.

    Every file is hashed in full: on item1 (60 JPEGs, 4.4 MB) that takes 8 ms (50 ms from a
    cold cache) where decoding them takes 4 s, and SHA-256 runs at about 1.2 GB/s, so even a
    dense BTF loaded with from_run costs seconds beside minutes of reading it. Sizes and
    modification times would be cheaper still, but miss a file replaced by one of the same
    size with its time kept (cp -p, rsync -t, a restored backup).
    """
    inputs = {}
    for key, paths in input_files(cfg).items():
        h = hashlib.sha256()
        for path in paths:
            h.update(f"{path}\0{_file_sha256(path)}\n".encode())
        inputs[key] = h.hexdigest()
    return RunDigest(config_sha256=config_digest(cfg),
                     inputs_sha256=hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest(),
                     settings=_settings(cfg), inputs=inputs)


def _file_sha256(path: Path) -> str:
    """SHA-256 of a file's content; 'absent' for no file (the stage that reads it says so)."""
    if not path.is_file():
        return "absent"
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def claim_folder(out: Path, digest: RunDigest, *, overwrite: bool, keep: tuple[str, ...] = ()) -> bool:
    """Make `out` the folder of the run `digest`; True when it holds (part of) this same run.

    Absent, empty (but for `keep`) or holding a skipped run, it is taken. Holding another run
    (another config or other inputs) or files of none, it is refused with a BtfInputError
    naming both, unless `overwrite`: then it is emptied first, the marker first, so that a
    folder half emptied claims no run. A file in `keep` is emptied, not removed: the caller
    has it open (Hydra's log), and its lines so far are the old run's.
    """
    recorded = _recorded_digest(out)
    if digest.same_run(recorded):
        return True
    # A temporary alone (the marker's own, killed while written) makes no run.
    held = [p for p in out.iterdir() if p.name not in keep and not is_temporary(p.name)] if out.is_dir() else []
    if not held:
        return False
    if not overwrite and not _skipped(out):
        what = (digest.differences(recorded) if recorded is not None else
                f"files of no btftorch run (no {RUN_MARKER}; a run of an earlier version has none)")
        raise BtfInputError(f"run folder '{out}' holds {what}: choose another folder (hydra.run.dir=...) "
                            "or add overwrite=true to replace what it holds")
    try:
        (out / RUN_MARKER).unlink(missing_ok=True)
        for entry in held:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink(missing_ok=True)
        for name in keep:
            if (out / name).is_file():
                os.truncate(out / name, 0)
    except OSError as err:
        raise BtfOutputError(f"cannot empty run folder '{out}': {err}") from err
    if recorded is not None and overwrite:
        log.warning("overwrite=true: removed the run of config_sha256 %s from %s", recorded.config_sha256[:12], out)
    return False


def _recorded_digest(out: Path) -> RunDigest | None:
    try:
        return RunDigest(**json.loads((out / RUN_MARKER).read_text()))
    except (OSError, ValueError, TypeError):
        return None


def _skipped(out: Path) -> bool:
    """Whether `out` holds a skipped run (a suite entry's absent data): nothing to keep."""
    try:
        return "skipped" in json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return False


def _finished_metrics(out: Path, digest: RunDigest) -> dict | None:
    """The metrics of a finished run of `digest` (config and inputs) in `out`, or None: absent,
    unreadable, another run, failed, or skipped (its data may be present now)."""
    try:
        metrics = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    finished = (metrics.get("config_sha256") == digest.config_sha256
                and metrics.get("inputs_sha256") == digest.inputs_sha256 and "time_total_s" in metrics
                and "failure" not in metrics and "skipped" not in metrics)
    return metrics if finished else None


def _write_metrics(out: Path, metrics: dict) -> None:
    with atomic_write(out / "metrics.json") as tmp:
        Path(tmp).write_text(json.dumps(metrics, indent=2))
