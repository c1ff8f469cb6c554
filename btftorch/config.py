"""Structured-config schemas of the Hydra application.

The YAML files in btftorch/conf fill these in; Hydra checks every key and type against them,
so a mistyped key or a wrong type fails at start-up with a message naming the key. They are
plain dataclasses: the pipeline takes them from any caller, Hydra or not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from omegaconf import MISSING


@dataclass
class BrdfConfig:
    specular: float = 0.0
    roughness: float = 0.3


@dataclass
class SamplingConfig:
    """The sparse capture: `count` configurations of a `kind` (random, rti, ubo81)."""

    kind: str = "random"
    count: int = 24
    seed: int = 0
    max_theta_l: float = 75.0
    max_theta_v: float = 60.0


@dataclass
class RenderedDataset:
    """What every dataset made by rendering a known surface shares."""

    seed: int = 0
    brdf: BrdfConfig = field(default_factory=BrdfConfig)
    noise: float = 0.0
    boundary: str = "periodic"
    isotropic: bool = True
    samples: SamplingConfig = field(default_factory=SamplingConfig)


@dataclass
class SyntheticDataset(RenderedDataset):
    kind: str = "synthetic"
    family: str = "stones"
    size: List[int] = field(default_factory=lambda: [128, 128])
    albedo: str = "per_feature"
    height_params: Dict[str, Any] = field(default_factory=dict)
    albedo_params: Dict[str, Any] = field(default_factory=dict)


@dataclass
class HeightmapDataset(RenderedDataset):
    kind: str = "heightmap"
    height: str = MISSING
    albedo: Optional[str] = None


@dataclass
class FolderDataset:
    kind: str = "folder"
    path: str = MISSING
    mask: Optional[str] = None
    isotropic: bool = True


@dataclass
class RenderConfig:
    """method: maxmip | fixed; interpolation: bilinear | bicubic; compile: auto | true | false."""

    method: str = "maxmip"
    step: float = 0.1
    interpolation: str = "bilinear"
    compile: str = "auto"
    chunk: int = 1 << 19


@dataclass
class SolverConfig:
    """Height from shading (method hfs) or its baseline (least-squares photometric stereo).

    Every field but method and heldout is an HfsOptions field (btftorch.hfs).
    """

    method: str = "hfs"
    init: str = "baseline"
    levels: int = 1
    stages: int = 3
    smoothness: float = 0.001
    smoothness_decay: float = 0.3
    albedo_prior: float = 1e-3
    edge_sigma: float = 0.2
    max_iter: int = 40
    history: int = 10
    line_search_evals: int = 25
    shadow_ratio: float = 0.4
    highlight_margin: float = 0.1
    shadow_weight: float = 0.02
    highlight_weight: float = 0.02
    attached_cos: float = 0.05
    cast_shadows: bool = True
    heldout: int = 16


@dataclass
class OutputConfig:
    sample_ext: str = "exr"
    bits: int = 16
    ground_truth: bool = True
    contact_sheet: bool = True
    contact_max: int = 48


@dataclass
class Config:
    dataset: Any = MISSING
    render: RenderConfig = field(default_factory=RenderConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    configs: str = "ubo81:41"
    stages: List[str] = field(default_factory=lambda: ["dataset", "hfs"])
    threads: int = 0
