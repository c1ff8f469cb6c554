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

    Images with a side above fine_schedule_above_texels (0, the default: none) are solved
    with the full schedule on their pyramid level of at most full_schedule_texels a side (the
    choice of start included: baseline, or the flat start when a glossy lobe is found); each
    finer level then starts from the baseline start at that level plus the upsampled coarser
    correction and runs fine_stages stages of fine_max_iter L-BFGS iterations with the full
    schedule's last fine_stages smoothness weights, the lobe kept, the cast shadows upsampled
    from the coarser level and the rectified views' hits marched at each stage's start.
    Images up to fine_schedule_above_texels a side are solved as before. Measured
    (BENCHMARKS.md, issue 20) at 512 x 512 from 16 oblique samples: 2 x 20 iterations give
    2.15 deg mean normal error in 74-79 CPU s (96-129 before the fused data term), 1 x 20
    2.95 deg in 67 s before it, against 1.37 deg in 915 s for the full schedule: opt-in, as
    the error is still 1.6 times the full schedule's.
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
    fine_schedule_above_texels: int = 0
    full_schedule_texels: int = 128
    fine_stages: int = 2
    fine_max_iter: int = 20
