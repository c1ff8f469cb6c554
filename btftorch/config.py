"""Structured-config schemas of the Hydra application.

The YAML files in btftorch/conf fill these in; Hydra checks every key and type against them,
so a mistyped key, a wrong type or a value outside a choice (the Enums below) fails at
start-up with a message naming the key. They are plain dataclasses: the pipeline takes them
from any caller, Hydra or not, and btftorch.checks.check_config checks the ranges and how the
settings fit together. No torch here: composing a config does not load it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Dict, List, Optional

from omegaconf import MISSING

from .hfs_options import HfsOptions


class Choice(str, Enum):
    """A setting with a fixed set of values. OmegaConf refuses any other at composition; the
    members compare equal to their strings, so the library functions take them as strings."""

    def __str__(self) -> str:
        # Messages, file names and logs show the value, as they did for plain strings.
        return self.value


# Member names are the values: OmegaConf reads a YAML or command-line value by name.
class SamplingKind(Choice):
    random = "random"
    rti = "rti"
    ubo81 = "ubo81"


class Device(Choice):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class Boundary(Choice):
    periodic = "periodic"
    clamp = "clamp"


class TruthRenderer(Choice):
    ours = "ours"
    mitsuba = "mitsuba"


class MitsubaVariant(Choice):
    scalar_rgb = "scalar_rgb"
    llvm_ad_rgb = "llvm_ad_rgb"


class Family(Choice):
    bumps = "bumps"
    stones = "stones"
    weave = "weave"
    grooves = "grooves"
    cracks = "cracks"


class AlbedoKind(Choice):
    uniform = "uniform"
    per_feature = "per_feature"
    height = "height"


class RenderMethod(Choice):
    maxmip = "maxmip"
    fixed = "fixed"


class Interpolation(Choice):
    bilinear = "bilinear"
    bicubic = "bicubic"


class SolverMethod(Choice):
    auto = "auto"
    hfs = "hfs"
    photometric = "photometric"
    baseline = "baseline"


class CaptureKind(Choice):
    auto = "auto"
    object = "object"
    tile = "tile"


class HfsInit(Choice):
    baseline = "baseline"
    robust = "robust"
    flat = "flat"


class SpecularMode(Choice):
    fit = "fit"
    off = "off"


class HeightsynthMethod(Choice):
    fast = "fast"
    exhaustive = "exhaustive"


class BtfsynthMode(Choice):
    reconstruct = "reconstruct"
    synthesize = "synthesize"


class BtfsynthMethod(Choice):
    auto = "auto"
    blockcopy = "blockcopy"
    nearest = "nearest"
    blend = "blend"
    render = "render"
    transfer = "transfer"
    residual = "residual"
    hybrid = "hybrid"


class Shading(Choice):
    template = "template"
    reference = "reference"


class Align(Choice):
    meanstd = "meanstd"
    histogram = "histogram"
    none = "none"


class SceneShape(Choice):
    plane = "plane"
    sphere = "sphere"
    cylinder = "cylinder"


class ScenePath(Choice):
    auto = "auto"
    btf = "btf"
    cast = "cast"


class SampleExt(Choice):
    exr = "exr"
    png = "png"
    jpg = "jpg"
    jpeg = "jpeg"
    tif = "tif"
    tiff = "tiff"


class Stage(Choice):
    dataset = "dataset"
    hfs = "hfs"
    heightsynth = "heightsynth"
    btfsynth = "btfsynth"
    scene = "scene"


#: render.compile stays a string: the command line reads `true` and `false` as booleans, which
#: no Enum member takes; btftorch.checks checks its value.
COMPILE_CHOICES = ("auto", "true", "false")


@dataclass
class BrdfConfig:
    specular: float = 0.0
    roughness: float = 0.3


@dataclass
class SamplingConfig:
    """The sparse capture: `count` configurations of a `kind` (random, rti, ubo81).

    calibration_deg: the images are made at the true lights, but each sample records its
    light rotated by this angle (a random axis, seeded): a miscalibrated capture.
    """

    kind: SamplingKind = SamplingKind.random
    count: int = 24
    seed: int = 0
    max_theta_l: float = 75.0
    max_theta_v: float = 60.0
    calibration_deg: float = 0.0


@dataclass
class RenderedDataset:
    """What every dataset made by rendering a known surface shares.

    renderer: who renders the samples and the ground truth: ours (btftorch.render, the model
    the method fits) or mitsuba (btftorch.oracle: Mitsuba 3 path tracing, an independent
    truth; brdf.specular > 0 becomes its roughplastic, which needs a uniform albedo), with
    `spp` samples a pixel and `interreflection` (else direct light and shadows only), in
    Mitsuba's `mitsuba_variant` (scalar_rgb: reproducible on every machine; llvm_ad_rgb:
    several times faster, needs libLLVM >= 19, draws other noise from the same seed).
    """

    seed: int = 0
    brdf: BrdfConfig = field(default_factory=BrdfConfig)
    noise: float = 0.0
    boundary: Boundary = Boundary.periodic
    isotropic: bool = True
    samples: SamplingConfig = field(default_factory=SamplingConfig)
    renderer: TruthRenderer = TruthRenderer.ours
    spp: int = 64
    interreflection: bool = True
    mitsuba_variant: MitsubaVariant = MitsubaVariant.scalar_rgb


@dataclass
class SyntheticDataset(RenderedDataset):
    kind: str = "synthetic"
    family: Family = Family.stones
    size: List[int] = field(default_factory=lambda: [128, 128])
    albedo: AlbedoKind = AlbedoKind.per_feature
    height_params: Dict[str, Any] = field(default_factory=dict)
    albedo_params: Dict[str, Any] = field(default_factory=dict)


@dataclass
class HeightmapDataset(RenderedDataset):
    """A height file (EXR or float TIFF in texels; a 16-bit or 8-bit PNG/TIFF in [0, 1] of its
    type's range) times height_scale (texels per unit value), and an optional albedo file."""

    kind: str = "heightmap"
    height: str = MISSING
    albedo: Optional[str] = None
    height_scale: float = 1.0


@dataclass
class FolderDataset:
    """Captured samples from a folder. capture: object (one fixed view, absolute lights: not
    periodic, references not rotated) | tile (a rectified, periodic material sample) | auto
    (object when every sample has one view). lights: keep this many captures spread over the
    light directions by farthest-point selection (seeded by lights_seed), the others held out
    (as holdout does, which it excludes)."""

    kind: str = "folder"
    path: str = MISSING
    mask: Optional[str] = None
    isotropic: bool = True
    downsample: int = 1
    holdout: int = 0
    capture: CaptureKind = CaptureKind.auto
    lights: Optional[int] = None
    lights_seed: int = 0


@dataclass
class RenderConfig:
    """method: maxmip | fixed; interpolation: bilinear | bicubic; compile: auto | true | false."""

    method: RenderMethod = RenderMethod.maxmip
    step: float = 0.1
    interpolation: Interpolation = Interpolation.bilinear
    compile: str = "auto"
    chunk: int = 1 << 19


@dataclass
class SolverConfig(HfsOptions):
    """The height, albedo and normals of the samples (btftorch.hfs.recover).

    method: auto (photometric on an object capture, hfs on a tile) | hfs (height from
    shading) | photometric (robust per-pixel photometric stereo, each pixel's `trim` share of
    darkest and of brightest samples left out, integrated) | baseline (plain least squares,
    integrated). The HfsOptions fields (btftorch.hfs_options) with their defaults (init and
    specular as choices), plus the number of held-out lights a synthetic job is scored under.
    interreflection: a tile's height from shading also tries a model with one bounce of diffuse
    light between texels and keeps it where it fits the samples better
    (btftorch.hfs.with_interreflection; false: direct light only, one solve).
    light_distance: the lights of the per-pixel solvers, in texels from the image centre (an RTI
    dome's radius): auto (photometric on an object capture: the distance its samples say best,
    btftorch.photometric.choose_light_distance, distant unless it clearly fits better; otherwise
    distant) | inf (distant, as the calibration file says) | a number. Height from shading
    models distant lights.
    response: the exponent the per-pixel solver raises the decoded values to before modelling
    them (the btfsynth stage maps what it makes back): auto (photometric on an object capture
    whose files were display-encoded, JPEG or PNG decoded by the sRGB curve: the exponent its
    samples say best, btftorch.photometric.choose_response, 1 unless it clearly fits better;
    otherwise 1) | a number (1: the values as decoded).
    """

    init: HfsInit = HfsInit.baseline
    specular: SpecularMode = SpecularMode.fit
    method: SolverMethod = SolverMethod.auto
    trim: float = 0.2
    heldout: int = 16
    interreflection: bool = True
    light_distance: str = "auto"
    response: str = "auto"


@dataclass
class HeightsynthConfig:
    """Height-map synthesis (btftorch.heightsynth_sampler.synthesize_height; see its parameters).

    exemplar: a height file (EXR, texels); None takes the height the hfs stage recovered
    (and synthesises its albedo jointly when `albedo` is true). size: output [H, W].
    """

    exemplar: Optional[str] = None
    size: List[int] = field(default_factory=lambda: [256, 256])
    method: HeightsynthMethod = HeightsynthMethod.fast
    patch: int = 5
    epsilon: float = 0.1
    levels: Optional[int] = None
    passes: int = 2
    candidates: int = 2
    random_candidates: int = 2
    jitter: float = 0.5
    periodic: bool = True
    albedo: bool = True
    seed: int = 0


@dataclass
class BtfsynthConfig:
    """BTF synthesis (btftorch.btfsynth_methods.synthesize_btf; see its parameters).

    configs: the wanted configurations (as the top-level `configs`; None: those). mode:
    reconstruct (the captured surface, from the hfs stage's height) | synthesize (the new
    surface of the heightsynth stage). method: auto (the best of btfsynth.AUTO_CANDIDATES at
    predicting left-out samples, `holdout` of them, from a height recovered from the others with
    the hfs stage's model; btfsynth.AUTO_DEFAULT unless beaten by more than the noise) |
    blockcopy | nearest | blend | render | transfer | residual.
    select_crop: auto fits and scores on the central crop of at most this many texels a side
    of a tile (None: the whole sample; an object capture is always scored whole).
    rotate: rotate references to the target (None: when the material is isotropic).
    economy: synthesize only distinct (theta_l, theta_v, |phi_l - phi_v|) and rotate.
    shard / num_shards: this job makes configurations shard, shard + n, shard + 2n, ...
    previews: also write PNG previews (sRGB) beside the EXR images. half: the EXR images in
    half floats (half the disk; 11 bits of mantissa, about 1e-3 relative).
    """

    configs: Optional[str] = None
    mode: BtfsynthMode = BtfsynthMode.reconstruct
    method: BtfsynthMethod = BtfsynthMethod.auto
    shading: Shading = Shading.template
    k: int = 3
    rotate: Optional[bool] = None
    economy: bool = False
    block_sizes: List[int] = field(default_factory=lambda: [16, 8, 4])
    search_radius: Optional[int] = 16
    align: Align = Align.meanstd
    max_distance: float = 0.5
    batch: int = 8
    holdout: int = 4
    select_crop: Optional[int] = 64
    shard: int = 0
    num_shards: int = 1
    previews: bool = False
    half: bool = False


@dataclass
class SceneConfig:
    """The scene stage (btftorch.scene): each shape pictured geometrically and with the BTF.

    shapes: plane | sphere | cylinder. size: picture [H, W]. tolerance_deg: the quantisation
    of the configurations the pictures need. texels_per_unit: table texels per world unit.
    light: [theta, phi] degrees in the world frame (camera on +z, x right, y up). camera:
    distance from the origin on +z, fov_deg, orthographic (then `width` world units across).
    path: how the recovered material is pictured: btf (a BTF made for the configurations the
    pictures need, with the btfsynth settings, method auto: the btfsynth stage's choice, else
    blockcopy, then looked up) | cast (its height, albedo and lobe ray cast directly) | auto
    (both priced first, the cheaper for one frame taken; the break-even frames are logged).
    """

    shapes: List[SceneShape] = field(default_factory=lambda: [SceneShape.sphere, SceneShape.cylinder, SceneShape.plane])
    size: List[int] = field(default_factory=lambda: [192, 192])
    tolerance_deg: float = 10.0
    texels_per_unit: float = 64.0
    radius: float = 1.0
    light: List[float] = field(default_factory=lambda: [50.0, 30.0])
    distance: float = 5.0
    fov_deg: float = 30.0
    orthographic: bool = False
    width: float = 2.4
    path: ScenePath = ScenePath.auto


@dataclass
class OutputConfig:
    sample_ext: SampleExt = SampleExt.exr
    bits: int = 16
    ground_truth: bool = True
    contact_sheet: bool = True
    contact_max: int = 48


@dataclass
class SuiteConfig:
    """What a job is in the benchmark suite; set by conf/suite and conf/preset, read by
    btftorch-report and btftorch-regress, never by the pipeline.

    entry: the suite entry (conf/suite/ENTRY.yaml). family: the row group of the report's
    per-family table. variant: e.g. diffuse, glossy_noisy, capture. note: what the entry is
    (shown beside a skip). requires: paths that must exist (real captures); when one is
    absent the job is a skip, not a failure. preset: the preset applied (conf/preset).
    """

    entry: Optional[str] = None
    family: Optional[str] = None
    variant: Optional[str] = None
    note: str = ""
    requires: List[str] = field(default_factory=list)
    preset: Optional[str] = None


@dataclass
class Config:
    dataset: Any = MISSING
    render: RenderConfig = field(default_factory=RenderConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    heightsynth: HeightsynthConfig = field(default_factory=HeightsynthConfig)
    btfsynth: BtfsynthConfig = field(default_factory=BtfsynthConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    configs: str = "ubo81:41"
    stages: List[Stage] = field(default_factory=lambda: [Stage.dataset, Stage.hfs, Stage.btfsynth])
    from_run: Optional[str] = None
    threads: int = 0
    device: Device = Device.auto
    resume: bool = True
    overwrite: bool = False
    suite: SuiteConfig = field(default_factory=SuiteConfig)
