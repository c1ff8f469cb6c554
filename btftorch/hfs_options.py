"""The options of height from shading (:func:`btftorch.hfs_solver.solve`), apart from the solver.

A module of its own without torch, so that the config schemas (:mod:`btftorch.config`),
which extend these options, load without torch.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class HfsOptions:
    """Weights and schedules of :func:`btftorch.hfs_solver.solve`; every length is in texels of the
    finest level.

    levels > 1 solves coarse to fine; measured so far it helps a flat start but loses detail
    of a baseline start (downsampled images are not images of the downsampled surface), so
    the default is one level from the baseline.
    """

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
    init: str = "baseline"  # baseline | robust (trimmed least squares) | flat
    specular: str = "fit"  # fit: a global GGX lobe joins the model | off: Lambert only
