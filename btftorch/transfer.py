"""Registered transfer: captured samples carried to a wanted configuration through the
recovered geometry, so that what the samples saw (and the model misses) reaches the BTF.

For a wanted configuration C and each of its reference samples r (the nearest by the plain
configuration distance, not rotated: registration needs the same surface point):

1. the surface point P each output pixel sees: the hit of its view ray on the recovered
   height (the renderer's, rectified as CONVENTIONS: the ray through the pixel's point of
   the reference plane z = 0);
2. where P appears in the reference: the point of the reference plane its view ray (toward
   the reference's viewer) crosses, p_r = P_xy - P_z (w_x, w_y) / w_z (rows go down);
3. whether P is what the reference shows there (visibility: the reference's own hit at p_r
   within VISIBLE_TEXELS of P, softly);
4. the reference's captured value at p_r times the model's change of configuration,
   (M_C(P) + e) / (M_r(P) + e), the model being the render of the recovery (height, albedo,
   lobe, and the per-pixel normals where the solver made them; cast shadows included);
   a reference is trusted less as the change grows (:data:`CHANGE_SCALE`, in log ratio);
5. the references blended by their configuration weights (continuous as the target moves),
   and the render itself mixed in with a weight that grows from 0 at a captured
   configuration to FALLBACK_WEIGHT at the coverage distance: where no reference sees a
   point, or the change is large, the result falls back smoothly to the render.

At a captured configuration the nearest reference is that sample with all the weight, its
point is the pixel itself and the change is 1: the sample is reproduced.

:func:`residual` (btfsynth.method=residual) registers the samples the same way but carries
what the model misses as an additive residual, captured - model, kriged over every sample that
sees the point (:func:`kriging_weights`: the Gaussian-process mean in configuration distance,
the render its prior): what no single lobe says but every sample shows alike (interreflection
filling crevices, a BSDF that is not ours, a smooth gain) is kept, one sample's noise is
averaged away, and far from every sample the residual goes to 0 and the result to the render.
A narrow bump at distance 0 (:data:`EXACT_SCALE`) reproduces a captured sample.
Measured against the independent truth (BENCHMARKS.md, issue 18, with the clear coat and the
bounce in the model): above the render on all 8 entries, where the nearest-sample transfer
fell up to 9 dB below it.

btfsynth.method=hybrid is the mean of the two, the object captures' default: on the RTI
captures their errors are partly independent (BENCHMARKS.md, "Kriged residuals").
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import NamedTuple

import torch

from .geometry import config_directions, config_distance
from .heightfield import bilinear
from .render import RenderResult

#: The 3D distance (texels) at which a reference's hit no longer counts as the same point.
VISIBLE_TEXELS = 0.75
#: A reference's weight falls as exp(-(log change / CHANGE_SCALE)^2).
CHANGE_SCALE = 1.0
#: The render's weight beside references of total weight 1, at the coverage distance.
FALLBACK_WEIGHT = 0.1
#: e in the model's change, as a share of the model's mean radiance: keeps the change finite
#: in shadow (measured on the RTI captures: 0.02 lets shadowed references blow up, 0.2 not).
RATIO_FLOOR = 0.2
#: The scale of :func:`residual`'s kernel, in units of the samples' spacing (the median
#: distance from a sample to its nearest other): measured on the oracle entries and the RTI
#: captures from 8 and 16 lights, where the best fixed scale halved with the spacing
#: (BENCHMARKS.md, "Kriged residuals": 1-2.5 spacings within 0.4 dB of the best there).
KRIGING_SPACINGS = 1.5
#: The kriging's nugget (the samples' noise over the kernel's variance) where too few samples
#: choose one (:func:`choose_nugget`): 0.1, good on both the path-traced oracle entries (0.3
#: best there) and the RTI captures (0.01-0.1 best).
KRIGING_NOISE = 0.1
#: The nuggets :func:`choose_nugget` tries: from a real capture's consistent residual to the
#: noise of samples whose model is exact (our own noisy synthetic tiles: 1 and more).
KRIGING_NUGGETS = (0.03, 0.1, 0.3, 1.0, 3.0)
#: Surface points per sample of :func:`choose_nugget`'s leave-one-out (a stride beyond).
LEAVE_ONE_OUT_TEXELS = 32768
#: The bump that makes a captured configuration its own sample: exp(-(d / EXACT_SCALE)^2),
#: too narrow to reach any other configuration of ubo81.
EXACT_SCALE = 0.02


def seen_at(hit: torch.Tensor, views: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where surface points hit (b, 3, P) (column, row, height) appear in rectified images of
    view directions views (b, 3): (column, row) (b, P) on the reference plane.

    >>> col, row = seen_at(torch.tensor([[[4.0], [2.0], [1.0]]]), torch.tensor([[0.6, 0.0, 0.8]]))
    >>> col.item(), row.item()
    (3.25, 2.0)
    """
    slope_x = views[:, 0] / views[:, 2]
    slope_y = views[:, 1] / views[:, 2]
    col = hit[:, 0] - hit[:, 2] * slope_x[:, None]
    row = hit[:, 1] + hit[:, 2] * slope_y[:, None]
    return col, row


def _registered(
    fields: torch.Tensor, point: torch.Tensor, views: torch.Tensor, ref: torch.Tensor, channels: int, *, periodic: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What reference `ref` (b,) holds at the surface points (b, 3, P) the targets' pixels see:
    its captured and model values (b, C, P) there and whether it sees the same point (b, P),
    softly within VISIBLE_TEXELS. fields (N, H, W, 2C + 3): captured, model, the sample's own
    (unwrapped) hit; views (b, 3): the reference's view direction per target."""
    b, p = point.shape[0], point.shape[2]
    h, w = fields.shape[1:3]
    col, row = seen_at(point, views)
    if not periodic:
        col, row = col.clamp(0, w - 1), row.clamp(0, h - 1)
    layer = ref[:, None].expand(b, p).reshape(-1)
    got = bilinear(fields, col.reshape(-1), row.reshape(-1), layer).reshape(b, p, -1).permute(0, 2, 1)
    captured, modelled, seen = got[:, :channels], got[:, channels : 2 * channels], got[:, 2 * channels :]
    gap = seen - point
    if periodic:  # hits are unwrapped: compare them modulo the tile
        gap[:, 0] = torch.remainder(gap[:, 0] + w / 2, w) - w / 2
        gap[:, 1] = torch.remainder(gap[:, 1] + h / 2, h) - h / 2
    return captured, modelled, torch.exp(-(gap.square().sum(1) / VISIBLE_TEXELS**2))


class Samples(NamedTuple):
    """What the registration reads of the captured samples, made once a job (:func:`samples`).

    fields (N, H, W, 2C + 3): captured value, model value, the sample's own (unwrapped) hit;
    views (N, 3): the samples' view directions; floor: e of the model's change (radiance);
    among (N, N): the samples' configuration distances to each other."""

    fields: torch.Tensor
    views: torch.Tensor
    floor: float
    among: torch.Tensor


def samples(images: torch.Tensor, model: RenderResult, sample_configs: torch.Tensor) -> Samples:
    """The :class:`Samples` of the captured `images` (N, C, H, W) with the model at the
    samples' configurations sample_configs (N, 4) radians."""
    views = config_directions(sample_configs.to(torch.float64))[1].to(torch.float32)
    floor = RATIO_FLOOR * float(model.images.mean().clamp_min(1e-6))
    fields = torch.cat((images, model.images, model.hit), 1).permute(0, 2, 3, 1).contiguous()
    configs = sample_configs.to(torch.float64)
    return Samples(fields, views, floor, config_distance(configs, configs).to(torch.float32))


def _lookups(known: Samples, point: torch.Tensor, refs: torch.Tensor, channels: int, *, periodic: bool):
    """_registered for every target (b,) and reference refs (b, k), each distinct (point,
    reference) pair looked up once: targets of one view see the same points (a batch of the
    BTF stage is one view). Returns captured, modelled (D, C, P) and visible (D, P) of the D
    distinct pairs, and which pair (b, k) each target and reference is."""
    b, k = refs.shape
    same = torch.unique(point.reshape(b, -1), dim=0, return_inverse=True)[1]
    pair = same[:, None] * known.fields.shape[0] + refs
    distinct, inverse = torch.unique(pair.reshape(-1), return_inverse=True)
    first = torch.zeros(len(distinct), dtype=torch.long, device=refs.device)
    first = first.scatter_(0, inverse, torch.arange(b * k, device=refs.device)) // k
    ref = distinct % known.fields.shape[0]
    captured, modelled, visible = _registered(
        known.fields, point[first], known.views[ref], ref, channels, periodic=periodic
    )
    return captured, modelled, visible, inverse.reshape(b, k)


def transfer(
    target: RenderResult,
    nearest: torch.Tensor,
    weights: torch.Tensor,
    coverage: torch.Tensor,
    known: Samples,
    *,
    periodic: bool = True,
) -> torch.Tensor:
    """Images (b, C, H, W) at b targets from the job's captured samples ``known``
    (:func:`samples`: the captures with the model at their configurations).

    target: the model at the targets (images, hits); nearest (b, k) sample indices and their
    weights (b, k) (summing to 1); coverage (b,) in [0, 1]: 0 at a captured configuration,
    1 at or beyond the coverage distance (scales the render's weight).
    """
    b, c, h, w = target.images.shape
    fallback = FALLBACK_WEIGHT * coverage.to(torch.float32)
    num = fallback[:, None, None] * target.images.reshape(b, c, -1)
    den = fallback[:, None].expand(b, h * w).clone()
    point = target.hit.reshape(b, 3, -1)
    captured, modelled, visible, pair = _lookups(known, point, nearest, c, periodic=periodic)
    for j in range(nearest.shape[1]):
        at = pair[:, j]
        # Clamped: a noisy recovery's albedo may dip below 0, and a change must stay positive.
        change = (target.images.reshape(b, c, -1).clamp_min(0) + known.floor) / (
            modelled[at].clamp_min(0) + known.floor
        )
        trust = torch.exp(-(change.mean(1).log() / CHANGE_SCALE).square())
        weight = weights[:, j, None].to(torch.float32) * visible[at] * trust
        num += weight[:, None] * captured[at] * change
        den += weight
    # Nothing trusted and no fallback (a captured configuration whose point no reference
    # sees): the render.
    empty = den <= 1e-6
    out = torch.where(empty[:, None], target.images.reshape(b, c, -1), num / den.clamp_min(1e-6)[:, None])
    return out.reshape(b, c, h, w)


def transfer_weights(distance: torch.Tensor) -> torch.Tensor:
    """Weights (b, k) of the k nearest references from sorted distances (b, k + 1) (the last:
    the first sample left out): inverse-square in distance, tapered by (1 - d / d_next) so
    that a reference's weight reaches 0 as it leaves the set (continuous as the target
    moves); an exact match takes all the weight.

    >>> [round(x, 4) for x in transfer_weights(torch.tensor([[0.1, 0.2, 0.4]]))[0].tolist()]
    [0.8571, 0.1429]
    """
    kept, nxt = distance[:, :-1], distance[:, -1:]
    taper = (1 - kept / nxt.clamp_min(1e-12)).clamp_min(0)
    raw = taper / kept.square().clamp_min(1e-18)
    exact = kept[:, :1] <= 1e-9
    raw = torch.where(exact, (kept <= 1e-9).to(raw.dtype), raw)
    total = raw.sum(1, keepdim=True)
    return torch.where(total > 0, raw / total.clamp_min(1e-30), torch.full_like(raw, 1.0 / kept.shape[1]))


def coverage_of(distance: torch.Tensor, max_distance: float) -> torch.Tensor:
    """(b,) in [0, 1]: the nearest reference's configuration distance (b,) over max_distance,
    smoothly (sin^2 ramp), 0 at a captured configuration."""
    x = (distance / max(max_distance, 1e-9)).clamp(0, 1)
    return torch.sin(x * math.pi / 2).square()


def spacing(among: torch.Tensor) -> float:
    """The samples' spacing: the median over samples of the distance to the nearest other,
    from their distances among (N, N) (1 for a single sample).

    >>> round(spacing(torch.tensor([[0.0, 0.2, 0.5], [0.2, 0.0, 0.4], [0.5, 0.4, 0.0]])), 6)
    0.2
    """
    if among.shape[0] < 2:
        return 1.0
    others = among + torch.diag(torch.full((among.shape[0],), math.inf, dtype=among.dtype, device=among.device))
    return float(others.min(1).values.median())


def kriging_weights(
    distance: torch.Tensor, among: torch.Tensor, *, scale: float, noise: float = KRIGING_NOISE
) -> torch.Tensor:
    """Weights (b, N) of N samples' values at b targets: simple kriging (the mean of a
    Gaussian process of prior 0, kernel exp(-d^2 / (2 scale^2)), nugget `noise`), plus a
    narrow bump (:data:`EXACT_SCALE`) that hands a captured configuration its own sample's
    value. distance (b, N): the targets' to the samples; among (N, N): the samples' own.
    Continuous in the targets; far from every sample all weights go to 0.

    >>> among = torch.tensor([[0.0, 0.5], [0.5, 0.0]])
    >>> [round(x, 3) for x in kriging_weights(torch.tensor([[0.0, 0.5]]), among, scale=0.5)[0].tolist()]
    [1.0, 0.0]
    >>> kriging_weights(torch.tensor([[9.0, 9.0]]), among, scale=0.5).abs().max().item() < 1e-12
    True
    """
    gram = torch.exp(-among.double().square() / (2 * scale**2))
    solve = gram + noise * torch.eye(len(gram), dtype=gram.dtype, device=gram.device)
    near = torch.exp(-distance.double().square() / (2 * scale**2))
    weights = torch.linalg.solve(solve, near.T).T
    # The process's own estimate at each sample, replaced there by the sample: bump x (e_j - G_j).
    at_samples = torch.linalg.solve(solve, gram).T
    bump = torch.exp(-((distance.double() / EXACT_SCALE) ** 2))
    return (weights + bump - bump @ at_samples).to(distance.dtype)


def _kriged(weights: torch.Tensor, lookups: Iterator[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """The kriged residual (b, C, P) from weights (b, N) and, sample by sample (memory: one
    sample's lookups at a time), its visibility (b, P) and residual (b, C, P) at the points.
    A sample that does not see a point lends its weight to the mean residual of those that do:
    a residual all samples share arrives whole, whichever of them see the point."""
    seen = local = local_weight = unseen = 0.0
    for j, (visible, difference) in enumerate(lookups):
        weight = weights[:, j, None]
        seen = seen + (weight * visible)[:, None] * difference
        local = local + (weight.abs() * visible)[:, None] * difference
        local_weight = local_weight + weight.abs() * visible
        unseen = unseen + weight * (1 - visible)
    return seen + unseen[:, None] * local / local_weight.clamp_min(1e-6)[:, None]


def choose_nugget(known: Samples, *, periodic: bool = True) -> float:
    """The nugget of :func:`residual`'s kriging (the samples' noise over the residual's
    variance) among :data:`KRIGING_NUGGETS`: the one whose kriging predicts each sample's
    residual best from the others (leave-one-out, every other sample registered to the
    sample's own surface points, at most :data:`LEAVE_ONE_OUT_TEXELS` of them). Noisy samples
    of an exact model want a large one, a real capture's consistent residual a small one
    (BENCHMARKS.md, "Kriged residuals"). Fewer than 3 samples: :data:`KRIGING_NOISE`."""
    n, h, w, width = known.fields.shape
    if n < 3:
        return KRIGING_NOISE
    c = (width - 3) // 2
    among = known.among.double()
    scale = KRIGING_SPACINGS * spacing(among)
    gram = torch.exp(-among.square() / (2 * scale**2))
    stride = max(1, math.ceil(math.sqrt(h * w / LEAVE_ONE_OUT_TEXELS)))
    errors = torch.zeros(len(KRIGING_NUGGETS), dtype=torch.float64, device=among.device)
    for i in range(n):
        own = known.fields[i, ::stride, ::stride].reshape(-1, width).T  # (2C + 3, P)
        others = torch.tensor([j for j in range(n) if j != i], device=among.device)
        sub, eye = gram[others][:, others], torch.eye(n - 1, dtype=gram.dtype, device=gram.device)
        weights = torch.stack([torch.linalg.solve(sub + nugget * eye, gram[others, i]) for nugget in KRIGING_NUGGETS])

        def lookups(point: torch.Tensor, others: torch.Tensor = others):
            for j in others.tolist():
                ref = torch.tensor([j], device=others.device)
                captured, modelled, visible = _registered(
                    known.fields, point, known.views[ref], ref, c, periodic=periodic
                )
                yield visible, captured - modelled

        predicted = _kriged(weights.to(torch.float32), lookups(own[2 * c :][None]))
        errors += (predicted - (own[:c] - own[c : 2 * c])[None]).double().square().sum((1, 2))
    return KRIGING_NUGGETS[int(errors.argmin())]


def residual(
    target: RenderResult,
    distance: torch.Tensor,
    known: Samples,
    *,
    periodic: bool = True,
    noise: float = KRIGING_NOISE,
) -> torch.Tensor:
    """Images (b, C, H, W) at b targets: the model at the targets plus the captured samples'
    registered residuals (captured - model at the point each output pixel sees), kriged over
    all N samples (:func:`kriging_weights`, scale :data:`KRIGING_SPACINGS` x the samples'
    :func:`spacing`, nugget `noise`: the job's :func:`choose_nugget`); a sample that does not
    see a point lends its weight there to the visible samples' mean residual.

    target: the model at the targets (images, hits); distance (b, N): each target's
    configuration distance to every sample; known: the job's captured samples (:func:`samples`).
    """
    b, c, h, w = target.images.shape
    n = known.fields.shape[0]
    point = target.hit.reshape(b, 3, -1)
    among = known.among.to(distance.device)
    weights = kriging_weights(distance, among, scale=KRIGING_SPACINGS * spacing(among), noise=noise)
    same = torch.unique(point.reshape(b, -1), dim=0, return_inverse=True)[1]
    first = same.new_zeros(int(same.max()) + 1).scatter_(0, same, torch.arange(b, device=same.device))

    def lookups():  # each distinct point set once
        for j in range(n):
            ref = torch.full_like(first, j)
            captured, modelled, visible = _registered(
                known.fields, point[first], known.views[ref], ref, c, periodic=periodic
            )
            yield visible[same], (captured - modelled)[same]

    estimate = _kriged(weights.to(torch.float32), lookups())
    return (target.images.reshape(b, c, -1) + estimate).reshape(b, c, h, w)
