"""Start-up checks of a job's settings, and the checks of captured data, with the key or file
and the figure named.

:func:`check_config` runs before any stage: every range, every choice (for callers that
pass plain strings instead of the schema's Enums), keys that no schema has (added with
Hydra's ``+``), and the settings against each other and against the sizes of the input
files (read from their headers). :func:`check_captures` looks at the pixels of a captured
sample set once it is read. Both raise :class:`~btftorch.errors.BtfInputError` and return
warnings.
"""

from __future__ import annotations

import difflib
import json
import logging
import math
from dataclasses import fields, is_dataclass
from enum import Enum
from pathlib import Path

import torch
from omegaconf import MISSING

from . import config as schemas
from .config import COMPILE_CHOICES, Config
from .configsets import auto_holdout, parse_configs, sample_configs
from .errors import BtfInputError
from .formats import capture_shape
from .io import image_size
from .samplesets import SampleSet

log = logging.getLogger(__name__)

#: The smallest side (texels) of any image or height map a job works on: the solver's
#: smoothness stencil and the renderer's padding need a few texels, and a block-copy or
#: texture statistic on less is meaningless.
MIN_SIDE = 8
#: btfsynth.method=auto scores on a crop of at least this many texels a side.
MIN_SELECT_CROP = 16
#: Height from shading needs this many lights.
MIN_LIGHTS = 3
#: Captured pixels below -NEGATIVE_TOLERANCE are refused: sensor noise about black after a
#: dark-frame subtraction stays within a percent of white; more is a wrong offset or encoding.
NEGATIVE_TOLERANCE = 0.01
#: An image whose brightest pixel is below this (linear) is black: a failed exposure (in
#: 8-bit sRGB it is below code 3).
DARK_MAX = 1e-3
#: A warning when more than this share of an image's valid pixels sit at its maximum value.
SATURATED_SHARE = 0.01


# ----------------------------------------------------------------------------- config


def check_config(cfg: Config) -> list[str]:
    """Refuse a job whose settings are out of range or do not fit together; returns (and
    logs) warnings. Every problem found is in the one message raised."""
    problems = _unknown_keys(cfg, "")
    problems += _ranges(cfg)
    warnings: list[str] = []
    if not problems:
        # The checks against each other and against the files assume each value is in range.
        problems += _together(cfg, warnings)
    if problems:
        raise BtfInputError(
            problems[0] if len(problems) == 1 else f"{len(problems)} settings are wrong:\n  " + "\n  ".join(problems)
        )
    for warning in warnings:
        log.warning("%s", warning)
    return warnings


def _unknown_keys(node, prefix: str) -> list[str]:
    """Keys of a schema node that are none of its fields. OmegaConf.to_object keeps the keys
    Hydra's `+` adds to a structured config as attributes beside the fields: nothing reads them."""
    names = [f.name for f in fields(node)]
    problems = []
    for extra in sorted(set(vars(node)) - set(names)):
        close = difflib.get_close_matches(extra, names, n=1)
        hint = f"did you mean {prefix}{close[0]}?" if close else f"the keys here are {', '.join(names)}"
        problems.append(f"{prefix}{extra}: no stage or group reads this key (added with '+'?); {hint}")
    for f in fields(node):
        value = getattr(node, f.name)
        if is_dataclass(value):
            problems += _unknown_keys(value, f"{prefix}{f.name}.")
    return problems


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _integer(key: str, value, minimum: int | None, *, optional: bool = False) -> list[str]:
    """An integer of at least `minimum` (None: any integer, e.g. a seed)."""
    if (optional and value is None) or (_is_int(value) and (minimum is None or value >= minimum)):
        return []
    bound = "" if minimum is None else f" >= {minimum}"
    return [f"{key} must be an integer{bound}{' or null' if optional else ''}, got {value!r}"]


def _number(
    key: str, value, low: float, high: float = math.inf, *, low_open: bool = False, high_open: bool = False
) -> list[str]:
    """A finite number in the interval from low to high (open or closed at each end)."""
    if (
        _is_number(value)
        and (value > low if low_open else value >= low)
        and (value < high if high_open else value <= high)
    ):
        return []
    left, right = "(" if low_open else "[", ")" if high_open or high == math.inf else "]"
    return [f"{key} must be a number in {left}{low:g}, {high:g}{right}, got {value!r}"]


def _choice(key: str, value, choices) -> list[str]:
    allowed = [c.value for c in choices] if isinstance(choices, type) and issubclass(choices, Enum) else list(choices)
    if isinstance(value, str) and value in allowed:
        return []
    return [f"{key} must be one of {', '.join(allowed)}, got {str(value)!r}"]


def _light_distance(key: str, value) -> list[str]:
    """auto, inf or a positive number of texels (a string from the config, or a number)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if value == "auto" or number > 0:
        return []
    return [f"{key} must be auto, inf or a positive number of texels, got {value!r}"]


def _response(key: str, value) -> list[str]:
    """auto or an exponent in (0, 2] (a string from the config, or a number)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if value == "auto" or 0 < number <= 2:
        return []
    return [f"{key} must be auto or an exponent above 0 and at most 2, got {value!r}"]


def _flag(key: str, value, *, optional: bool = False) -> list[str]:
    if isinstance(value, bool) or (optional and value is None):
        return []
    return [f"{key} must be true or false{' or null' if optional else ''}, got {value!r}"]


def _size(key: str, value, minimum: int) -> list[str]:
    if isinstance(value, (list, tuple)) and len(value) == 2 and all(_is_int(v) and v >= minimum for v in value):
        return []
    return [f"{key} must be [H, W] with both at least {minimum}, got {value!r}"]


def _ranges(cfg: Config) -> list[str]:
    """Each setting on its own: type, range or choice."""
    p: list[str] = []
    p += _dataset_ranges(cfg.dataset)
    rc = cfg.render
    p += _choice("render.method", rc.method, schemas.RenderMethod)
    p += _number("render.step", rc.step, 0, low_open=True)
    p += _choice("render.interpolation", rc.interpolation, schemas.Interpolation)
    p += _choice("render.compile", str(rc.compile).lower(), COMPILE_CHOICES)
    p += _integer("render.chunk", rc.chunk, 1)
    sc = cfg.solver
    p += _choice("solver.method", sc.method, schemas.SolverMethod)
    p += _choice("solver.init", sc.init, schemas.HfsInit)
    p += _choice("solver.specular", sc.specular, schemas.SpecularMode)
    p += _number("solver.trim", sc.trim, 0, 0.5, high_open=True)
    p += _light_distance("solver.light_distance", sc.light_distance)
    p += _response("solver.response", sc.response)
    for key in ("levels", "stages", "history", "line_search_evals"):
        p += _integer(f"solver.{key}", getattr(sc, key), 1)
    p += _integer("solver.max_iter", sc.max_iter, 0)
    p += _integer("solver.heldout", sc.heldout, 0)
    # The size-aware schedule: 0 turns it off; the coarse level must hold a pyramid's worth.
    p += _integer("solver.fine_schedule_above_texels", sc.fine_schedule_above_texels, 0)
    p += _integer("solver.full_schedule_texels", sc.full_schedule_texels, MIN_SIDE)
    p += _integer("solver.fine_stages", sc.fine_stages, 1)
    p += _integer("solver.fine_max_iter", sc.fine_max_iter, 1)
    for key in ("smoothness", "albedo_prior", "shadow_ratio", "highlight_margin"):
        p += _number(f"solver.{key}", getattr(sc, key), 0)
    p += _number("solver.smoothness_decay", sc.smoothness_decay, 0, 1, low_open=True)
    p += _number("solver.edge_sigma", sc.edge_sigma, 0, low_open=True)
    for key in ("shadow_weight", "highlight_weight"):
        p += _number(f"solver.{key}", getattr(sc, key), 0, 1)
    p += _number("solver.attached_cos", sc.attached_cos, 0, 1, high_open=True)
    p += _flag("solver.cast_shadows", sc.cast_shadows)
    hc = cfg.heightsynth
    p += _size("heightsynth.size", hc.size, MIN_SIDE)
    p += _choice("heightsynth.method", hc.method, schemas.HeightsynthMethod)
    if not (_is_int(hc.patch) and hc.patch >= 3 and hc.patch % 2 == 1):
        p.append(
            f"heightsynth.patch must be an odd integer >= 3 (a neighbourhood centred on its texel), got {hc.patch!r}"
        )
    p += _number("heightsynth.epsilon", hc.epsilon, 0)
    p += _integer("heightsynth.levels", hc.levels, 1, optional=True)
    p += _integer("heightsynth.passes", hc.passes, 1)
    p += _integer("heightsynth.candidates", hc.candidates, 1)
    p += _integer("heightsynth.random_candidates", hc.random_candidates, 0)
    p += _number("heightsynth.jitter", hc.jitter, 0)
    p += _integer("heightsynth.seed", hc.seed, None)
    p += _flag("heightsynth.periodic", hc.periodic) + _flag("heightsynth.albedo", hc.albedo)
    p += _btfsynth_ranges(cfg.btfsynth)
    p += _scene_ranges(cfg.scene)
    oc = cfg.output
    p += _choice("output.sample_ext", oc.sample_ext, schemas.SampleExt)
    if oc.bits not in (8, 16) or isinstance(oc.bits, bool):
        p.append(f"output.bits must be 8 or 16, got {oc.bits!r}")
    p += _flag("output.ground_truth", oc.ground_truth) + _flag("output.contact_sheet", oc.contact_sheet)
    p += _integer("output.contact_max", oc.contact_max, 1)
    if not isinstance(cfg.stages, (list, tuple)) or not cfg.stages:
        p.append(f"stages must list at least one of {', '.join(s.value for s in schemas.Stage)}, got {cfg.stages!r}")
    else:
        for stage in cfg.stages:
            p += _choice("stages", stage, schemas.Stage)
        twice = sorted({str(s) for s in cfg.stages if list(cfg.stages).count(s) > 1})
        if twice:
            p.append(f"stages lists {', '.join(twice)} more than once: {[str(s) for s in cfg.stages]}")
    p += _integer("threads", cfg.threads, 0)
    p += _choice("device", cfg.device, schemas.Device)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        p.append("device=cuda: torch sees no CUDA device here (device=auto or device=cpu runs on the CPU)")
    p += _flag("resume", cfg.resume) + _flag("overwrite", cfg.overwrite)
    return p


def _dataset_ranges(ds) -> list[str]:
    kind = getattr(ds, "kind", None)
    if kind not in ("synthetic", "heightmap", "folder"):
        return [f"dataset.kind must be synthetic, heightmap or folder; got {kind!r}"]
    p = _flag("dataset.isotropic", ds.isotropic)
    if kind == "folder":
        if ds.path == MISSING:
            p.append("dataset.path is required for dataset=folder (dataset.path=FOLDER)")
        p += _integer("dataset.downsample", ds.downsample, 1)
        p += _integer("dataset.holdout", ds.holdout, 0)
        p += _choice("dataset.capture", ds.capture, schemas.CaptureKind)
        p += _integer("dataset.lights", ds.lights, MIN_LIGHTS, optional=True)
        p += _integer("dataset.lights_seed", ds.lights_seed, None)
        if ds.lights is not None and ds.holdout:
            p.append(
                f"dataset.lights={ds.lights} and dataset.holdout={ds.holdout}: choose one "
                "(lights keeps that many spread captures and holds out the others)"
            )
        return p
    p += _integer("dataset.seed", ds.seed, None)
    p += _number("dataset.brdf.specular", ds.brdf.specular, 0, 1)
    p += _number("dataset.brdf.roughness", ds.brdf.roughness, 0, 1, low_open=True)
    p += _number("dataset.noise", ds.noise, 0)
    p += _choice("dataset.renderer", ds.renderer, schemas.TruthRenderer)
    p += _integer("dataset.spp", ds.spp, 1) + _flag("dataset.interreflection", ds.interreflection)
    uniform = kind == "heightmap" and ds.albedo is None or getattr(ds, "albedo", None) == "uniform"
    if ds.renderer == "mitsuba" and _is_number(ds.brdf.specular) and ds.brdf.specular > 0 and not uniform:
        p.append(
            "dataset.renderer=mitsuba with brdf.specular > 0 renders Mitsuba's roughplastic, which takes "
            "one albedo: set dataset.albedo=uniform"
        )
    p += _choice("dataset.boundary", ds.boundary, schemas.Boundary)
    s = ds.samples
    p += _choice("dataset.samples.kind", s.kind, schemas.SamplingKind)
    p += _integer("dataset.samples.count", s.count, 1)
    p += _integer("dataset.samples.seed", s.seed, None)
    p += _number("dataset.samples.max_theta_l", s.max_theta_l, 0, 90, high_open=True)
    p += _number("dataset.samples.max_theta_v", s.max_theta_v, 0, 90, high_open=True)
    p += _number("dataset.samples.calibration_deg", s.calibration_deg, 0, 90, high_open=True)
    if kind == "synthetic":
        p += _choice("dataset.family", ds.family, schemas.Family)
        p += _size("dataset.size", ds.size, MIN_SIDE)
        p += _choice("dataset.albedo", ds.albedo, schemas.AlbedoKind)
    else:
        p += _number("dataset.height_scale", ds.height_scale, 0, math.inf, low_open=True, high_open=True)
        if ds.height == MISSING:
            p.append("dataset.height is required for dataset=heightmap (dataset.height=FILE.exr)")
    return p


def _btfsynth_ranges(bc) -> list[str]:
    p = _choice("btfsynth.mode", bc.mode, schemas.BtfsynthMode)
    p += _choice("btfsynth.method", bc.method, schemas.BtfsynthMethod)
    p += _choice("btfsynth.shading", bc.shading, schemas.Shading)
    p += _choice("btfsynth.align", bc.align, schemas.Align)
    p += _integer("btfsynth.k", bc.k, 1)
    p += _flag("btfsynth.rotate", bc.rotate, optional=True) + _flag("btfsynth.economy", bc.economy)
    if (
        not isinstance(bc.block_sizes, (list, tuple))
        or not bc.block_sizes
        or not all(_is_int(b) and b >= 1 for b in bc.block_sizes)
    ):
        p.append(f"btfsynth.block_sizes must be a non-empty list of positive integers, got {bc.block_sizes!r}")
    p += _integer("btfsynth.search_radius", bc.search_radius, 0, optional=True)
    p += _number("btfsynth.max_distance", bc.max_distance, 0)
    p += _integer("btfsynth.batch", bc.batch, 1)
    p += _integer("btfsynth.holdout", bc.holdout, 1)
    p += _integer("btfsynth.select_crop", bc.select_crop, MIN_SELECT_CROP, optional=True)
    p += _integer("btfsynth.num_shards", bc.num_shards, 1)
    if not p and not (_is_int(bc.shard) and 0 <= bc.shard < bc.num_shards):
        p.append(f"btfsynth.shard must be an integer in [0, {bc.num_shards}) (btfsynth.num_shards), got {bc.shard!r}")
    p += _flag("btfsynth.previews", bc.previews)
    return p


def _scene_ranges(sc) -> list[str]:
    p = []
    if not isinstance(sc.shapes, (list, tuple)) or not sc.shapes:
        p.append(f"scene.shapes must list at least one of plane, sphere, cylinder, got {sc.shapes!r}")
    else:
        for shape in sc.shapes:
            p += _choice("scene.shapes", shape, schemas.SceneShape)
    p += _size("scene.size", sc.size, 1)
    p += _number("scene.tolerance_deg", sc.tolerance_deg, 0, 90, low_open=True)
    for key in ("texels_per_unit", "radius", "distance", "width"):
        p += _number(f"scene.{key}", getattr(sc, key), 0, low_open=True)
    p += _number("scene.fov_deg", sc.fov_deg, 0, 180, low_open=True, high_open=True)
    p += _flag("scene.orthographic", sc.orthographic)
    p += _choice("scene.path", sc.path, schemas.ScenePath)
    if not (
        isinstance(sc.light, (list, tuple))
        and len(sc.light) == 2
        and all(map(_is_number, sc.light))
        and 0 <= sc.light[0] < 90
    ):
        p.append(f"scene.light must be [theta, phi] in degrees with theta in [0, 90), got {sc.light!r}")
    return p


# ----------------------------------------------------------------------------- settings together


def _together(cfg: Config, warnings: list[str]) -> list[str]:
    """The settings against each other and against the input files."""
    stages = [str(s) for s in cfg.stages]
    p = _stage_order(cfg, stages)
    if p:
        return p
    # A suite entry on data this machine lacks is recorded as a skip by the run: its files
    # are not checked here.
    if not all(Path(path).exists() for path in cfg.suite.requires or []):
        return []
    ds, bc = cfg.dataset, cfg.btfsynth
    if "dataset" in stages and ds.kind != "folder":
        try:
            sample_configs(
                ds.samples.kind,
                ds.samples.count,
                seed=ds.samples.seed,
                max_theta_l=ds.samples.max_theta_l,
                max_theta_v=ds.samples.max_theta_v,
            )
        except BtfInputError as err:
            p.append(str(err))
    for spec, key in ((cfg.configs, "configs"), (bc.configs, "btfsynth.configs")):
        if spec is not None:
            try:
                parse_configs(spec, key=key)
            except BtfInputError as err:
                p.append(str(err))
    shape = _samples_shape(cfg, stages, p)
    if shape is not None:
        count, h, w = shape
        if "hfs" in stages and count < MIN_LIGHTS:
            p.append(
                f"{_samples_key(cfg, stages)}: {count} samples; height from shading (stage hfs) needs at "
                f"least {MIN_LIGHTS}"
            )
        if "btfsynth" in stages and bc.k > count:
            p.append(f"btfsynth.k={bc.k} exceeds the {count} samples")
        if "btfsynth" in stages and bc.method == "auto" and bc.mode == "reconstruct" and count >= 4:
            held = auto_holdout(bc.holdout, count)
            if held < bc.holdout:
                warnings.append(
                    f"btfsynth.holdout={bc.holdout}: method auto holds out {held} of the {count} samples "
                    f"(the solver keeps {MIN_LIGHTS})"
                )
        p += _block_sizes_fit(cfg, stages, (h, w))
    if "heightsynth" in stages and cfg.heightsynth.exemplar:
        p += _map_size("heightsynth.exemplar", cfg.heightsynth.exemplar, cfg.heightsynth.patch)
    elif cfg.heightsynth.exemplar:
        warnings.append(
            f"heightsynth.exemplar={cfg.heightsynth.exemplar} is not read: the heightsynth stage does not run"
        )
    if "btfsynth" in stages or "scene" in stages:
        isotropic = getattr(ds, "isotropic", True) if "dataset" in stages else True
        if not isotropic and (bc.rotate or bc.economy):
            p.append(
                "btfsynth.rotate / btfsynth.economy: the material is anisotropic (dataset.isotropic=false): "
                "its samples cannot be rotated (set both to false)"
            )
        if bc.mode == "synthesize" and bc.method in ("nearest", "blend"):
            p.append(
                f"btfsynth.method={bc.method} copies the captured surface and cannot make a new one "
                "(btfsynth.mode=synthesize): use blockcopy, render or auto"
            )
    return p


#: What each stage needs from the stages before it (or from from_run).
_NEEDS = {"hfs": ("dataset",), "btfsynth": ("dataset", "hfs"), "scene": ("dataset", "hfs")}


def _stage_order(cfg: Config, stages: list[str]) -> list[str]:
    """Each stage's inputs come from a stage listed before it or from from_run (as
    pipeline.load_run loads them: only for stages not listed)."""
    run = Path(cfg.from_run) if cfg.from_run else None
    if run is not None and not run.is_dir():
        return [f"from_run: '{run}' is not a folder"]
    supplied = set()
    if run is not None:
        outputs = {
            "dataset": run / "samples" / "manifest.json",
            "hfs": run / "hfs" / "height.exr",
            "heightsynth": run / "heightsynth" / "height_synth.exr",
        }
        supplied = {stage for stage, path in outputs.items() if stage not in stages and path.is_file()}
    p = []
    for i, stage in enumerate(stages):
        ready = supplied | set(stages[:i])
        needs = list(_NEEDS.get(stage, ()))
        if stage == "heightsynth" and not cfg.heightsynth.exemplar:
            needs.append("hfs")
        if stage == "btfsynth" and cfg.btfsynth.mode == "synthesize":
            needs.append("heightsynth")
        missing = [n for n in needs if n not in ready]
        if missing:
            source = f" (or from_run with their outputs; {run} has none)" if run else " (or from_run=RUN_FOLDER)"
            extra = " or heightsynth.exemplar=PATH" if stage == "heightsynth" else ""
            mode = " (btfsynth.mode=synthesize)" if "heightsynth" in missing and stage == "btfsynth" else ""
            p.append(
                f"stages: '{stage}'{mode} needs the {', '.join(repr(m) for m in missing)} stage(s) before it"
                f"{extra}{source}; stages are {stages}"
            )
    return p


def _samples_key(cfg: Config, stages: list[str]) -> str:
    if "dataset" not in stages:
        return f"from_run={cfg.from_run}"
    return f"dataset.path={cfg.dataset.path}" if cfg.dataset.kind == "folder" else "dataset.samples.count"


def _samples_shape(cfg: Config, stages: list[str], problems: list[str]) -> tuple[int, int, int] | None:
    """(samples, H, W) the stages after the dataset stage work on, from the config and the
    input files' headers; None when unknown. Problems with the files go to `problems`."""
    ds = cfg.dataset
    if "dataset" not in stages:
        manifest = Path(cfg.from_run or "") / "samples" / "manifest.json"
        if not cfg.from_run or not manifest.is_file():
            return None
        try:
            listed = json.loads(manifest.read_text())
            return len(listed["samples"]), int(listed["meta"]["height"]), int(listed["meta"]["width"])
        except (ValueError, KeyError, TypeError):
            return None  # the dataset loader names what is wrong with it
    if ds.kind == "synthetic":
        return ds.samples.count, *ds.size
    if ds.kind == "heightmap":
        found = _map_size("dataset.height", ds.height, MIN_SIDE)
        if found:
            problems += found
            return None
        if ds.albedo is not None and not Path(ds.albedo).is_file():
            problems.append(f"dataset.albedo: '{ds.albedo}' does not exist")
        return ds.samples.count, *image_size(ds.height)
    if ds.mask is not None and not Path(ds.mask).is_file():
        problems.append(f"dataset.mask: '{ds.mask}' does not exist")
        return None
    try:
        count, h, w = capture_shape(ds.path, mask=ds.mask)
    except BtfInputError as err:
        problems.append(f"dataset.path: {err}")
        return None
    k = ds.downsample
    if min(h // k, w // k) < MIN_SIDE:
        problems.append(
            f"dataset.path: the images of {ds.path} are {w} x {h} (width x height)"
            f"{f', {w // k} x {h // k} after dataset.downsample={k}' if k > 1 else ''}; "
            f"at least {MIN_SIDE} x {MIN_SIDE} texels are needed"
        )
        return None
    if ds.holdout and not 1 <= ds.holdout <= count - MIN_LIGHTS:
        problems.append(
            f"dataset.holdout must be between 1 and {count - MIN_LIGHTS} (the solver needs "
            f"{MIN_LIGHTS} captures) for {count} captures in {ds.path}; got {ds.holdout}"
        )
        return None
    if ds.lights is not None and _is_int(ds.lights) and ds.lights > count:
        problems.append(f"dataset.lights={ds.lights}: {ds.path} has {count} captures")
        return None
    return (count - ds.holdout if ds.lights is None else ds.lights), h // k, w // k


def _map_size(key: str, path: str, minimum: int) -> list[str]:
    """A height map file that exists, reads, and has at least `minimum` texels a side."""
    if not Path(path).is_file():
        return [f"{key}: '{path}' does not exist"]
    try:
        h, w = image_size(path)
    except BtfInputError as err:
        return [f"{key}: {err}"]
    if min(h, w) < minimum:
        return [f"{key}: '{path}' is {w} x {h} texels (width x height); at least {minimum} x {minimum} are needed"]
    return []


def _block_sizes_fit(cfg: Config, stages: list[str], size: tuple[int, int]) -> list[str]:
    """Block copying's largest block fits every image it copies from and into: the samples,
    the new surface (synthesize mode) and the crop method auto scores on."""
    bc = cfg.btfsynth
    if bc.method not in ("auto", "blockcopy") or not ({"btfsynth", "scene"} & set(stages)):
        return []
    sides = {f"the samples ({size[0]} x {size[1]})": min(size)}
    if bc.mode == "synthesize" and "btfsynth" in stages:
        sides[f"heightsynth.size ({cfg.heightsynth.size[0]} x {cfg.heightsynth.size[1]})"] = min(cfg.heightsynth.size)
    if bc.method == "auto" and bc.mode == "reconstruct" and bc.select_crop is not None:
        sides[f"btfsynth.select_crop ({bc.select_crop})"] = bc.select_crop
    largest = max(bc.block_sizes)
    too_small = [what for what, side in sides.items() if side < largest]
    if not too_small:
        return []
    return [
        f"btfsynth.block_sizes: block {largest} is larger than {' and '.join(too_small)}; the largest block "
        f"may be at most {min(sides.values())} (btfsynth.method={bc.method})"
    ]


# ----------------------------------------------------------------------------- captured data


def check_captures(samples: SampleSet, where: str) -> list[str]:
    """Refuse captured images that are black or negative beyond noise; warn about saturated
    ones. `where` names the folder. Returns (and logs) the warnings."""
    names = samples.files or [f"sample {i}" for i in range(len(samples))]
    images = samples.images
    # (N, C, valid pixels); without a mask a view, not a copy of what may be a dense BTF
    values = images.flatten(2) if samples.mask is None else images[..., samples.mask]
    low = float(values.min())
    if low < -NEGATIVE_TOLERANCE:
        negative = values < -NEGATIVE_TOLERANCE
        worst = int(values.amin((1, 2)).argmin())
        raise BtfInputError(
            f"{where}: {int(negative.sum())} pixel values ({float(negative.float().mean()):.2%}) are below "
            f"-{NEGATIVE_TOLERANCE:g}, down to {low:g} (in '{names[worst]}'): radiance is not negative; "
            "a wrong black level or a signed encoding?"
        )
    peaks = values.amax((1, 2))
    dark = [names[i] for i in (peaks < DARK_MAX).nonzero().flatten().tolist()]
    if dark:
        shown = ", ".join(f"'{n}'" for n in dark[:3]) + (f" and {len(dark) - 3} more" if len(dark) > 3 else "")
        raise BtfInputError(
            f"{where}: {len(dark)} of {len(names)} images are black (brightest pixel below "
            f"{DARK_MAX:g}): {shown}; a failed exposure? remove them"
        )
    at_peak = (values == peaks[:, None, None]).any(1).float().mean(1)  # share of pixels with a channel at the max
    saturated = (at_peak > SATURATED_SHARE).nonzero().flatten().tolist()
    warnings = []
    if saturated:
        worst = max(saturated, key=lambda i: float(at_peak[i]))
        warnings.append(
            f"{where}: {len(saturated)} of {len(names)} images have more than {SATURATED_SHARE:.0%} of "
            f"their pixels at their maximum (saturated), up to {float(at_peak[worst]):.1%} in "
            f"'{names[worst]}' (at {float(peaks[worst]):g}): clipped highlights read as flat, bright "
            "texture"
        )
    for warning in warnings:
        log.warning("%s", warning)
    return warnings
