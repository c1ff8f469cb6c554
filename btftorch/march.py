"""The ray-marching core both marchers share: the batch driver, the fixed step, bisection,
the shadow bias.

:mod:`btftorch.render` marches heightfields in texture space (:mod:`btftorch.maxmip`, fixed
step), :mod:`btftorch.maxlod` perturbed quadrics (max LOD, fixed step); each writes one step
function over a batch of rays (constants (F, R), state (S, R)) and its own proof of how many
steps its rays can take, and hands both to :func:`drive`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

#: Shadow rays start this high (texels) above their hit point, along the normal of the
#: surface the relief is measured from (the reference plane, a quadric's base), so that the
#: surface they leave does not shadow itself; :func:`shadow_bias` adds the hit's own
#: uncertainty.
SHADOW_BIAS_TEXELS = 2e-3
#: float32 keeps this many bits fewer than float64 (the mantissas: 52 - 23).
_FLOAT32_BITS_SHORT = 29


def shadow_bias(hit_uncertainty: float = 0.0) -> float:
    """How high (texels) a shadow ray starts above a hit known to within `hit_uncertainty`
    texels along its view ray (0 for an exact intersection; a bracket refined by bisection)."""
    return SHADOW_BIAS_TEXELS + hit_uncertainty


def float32_spacing(x: float) -> float:
    """float32's ulp at |x| (at least at 1): a step this long or longer always moves a ray on."""
    return math.ulp(max(abs(x), 1.0)) * 2.0**_FLOAT32_BITS_SHORT


def drive(
    step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    rays: torch.Tensor,
    state: torch.Tensor,
    *,
    finished: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    max_iterations: int,
    compact_every: int = 1,
) -> tuple[torch.Tensor, int, int]:
    """Iterate `step(rays, state) -> state` until `finished(rays, state)` (R,) holds for every
    ray; returns the final state (S, R), the iterations taken and the work (iterations summed
    over the rays still marching, independent of timing and batching).

    A finished ray must be left alone by later steps: finished rays are dropped only once
    they are a quarter of the batch (checked every `compact_every` steps), which keeps the
    batch small and in cache without paying for a compaction every step. max_iterations:
    the caller's proven bound for these rays; a ray still marching past it is a bug, not a
    slow scene.
    """
    out = state.clone()
    ids = torch.arange(state.shape[1], device=state.device)
    iterations = work = 0
    marching = ids.numel()
    while ids.numel():
        if iterations >= max_iterations:
            raise RuntimeError(
                f"{ids.numel()} rays still marching after {iterations} iterations, past the "
                f"marcher's bound {max_iterations} (a bug): the first has constants "
                f"{rays[:, 0].tolist()} and state {state[:, 0].tolist()}"
            )
        work += marching * compact_every
        for _ in range(compact_every):
            state = step(rays, state)
        iterations += compact_every
        done = finished(rays, state)
        n_done = int(done.sum())
        marching = ids.numel() - n_done
        if n_done * 4 >= ids.numel():
            out[:, ids[done]] = state[:, done]
            keep = (~done).nonzero().squeeze(1)
            ids, rays, state = ids[keep], rays[:, keep], state[:, keep]
    return out, iterations, work


def fixed_step(
    below: Callable[[torch.Tensor], torch.Tensor],
    t: torch.Tensor,
    t_end: torch.Tensor,
    step: float,
    active: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the fixed-step reference marcher: the rays (R,) at t move to t1 = min(t +
    step, t_end) and test it with `below(t1)` (R,) bool (inside the relief there). Returns t1,
    hit (active and below at t1: a crossing bracketed in [t, t1]) and at_end (t1 = t_end);
    each marcher records them in its own state layout."""
    t1 = torch.minimum(t + step, t_end)
    return t1, active & below(t1), t1 >= t_end


def bisect(
    inside: Callable[[torch.Tensor], torch.Tensor], lo: torch.Tensor, hi: torch.Tensor, iterations: int
) -> torch.Tensor:
    """Refine crossings bracketed in [lo, hi] (R,) (outside at lo, inside at hi) by bisection,
    `inside(t)` (R,) bool testing the rays at t; returns hi, within (hi - lo) / 2^iterations."""
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        below = inside(mid)
        hi = torch.where(below, mid, hi)
        lo = torch.where(below, lo, mid)
    return hi
