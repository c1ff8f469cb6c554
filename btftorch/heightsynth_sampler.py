"""The height-map sampler: new height maps that look like an exemplar, of any size.

Non-parametric sampling (Efros & Leung 1999): every output texel copies one exemplar texel
whose neighbourhood matches the output's neighbourhood around it, drawn at random among
the exemplar texels whose Gaussian-weighted SSD is within (1 + epsilon) of the best. Made
batched and fast after Lefebvre & Hoppe (2005): the output is synthesised coarse to fine on
a pyramid of output grids against a Gaussian stack of the exemplar (every level at full
resolution, level l blurred for a sample spacing of 2^l texels); what is synthesised is
the map of source coordinates. At each level the coordinates are upsampled from the coarser
level (children continue their parent's copy), jittered, then corrected in ``passes``
parallel passes, each split into 2 x 2 interleaved sub-passes so that updated texels inform
their neighbours within the pass. Two searches per corrected texel:

* ``"exhaustive"``: every exemplar texel is a candidate: the quality reference (slow).
* ``"fast"``: k-coherence candidates (Tong et al. 2002): each exemplar texel keeps a set of
  ``candidates`` texels, itself and the others with the most similar neighbourhoods (found
  by PatchMatch-style propagation and random search over the exemplar, Barnes et al. 2009,
  not by an all-pairs search); an output texel's candidates are the sets of the sources of
  its 3 x 3 neighbours, shifted back by each neighbour's offset, plus a few random texels.
  The (1 + epsilon) rule then draws among those. On coarse levels, where the output grid is
  small, the fast method searches exhaustively too: there that is cheaper than the sets.

Randomness enters by the start of the coarsest level (blocks copied from random places),
by jitter after each upsampling (which breaks up verbatim copies of large regions) and by
the random choice; every draw uses one local :class:`torch.Generator` from ``seed``.

Heights are in texels and float32 (H, W) as in docs/CONVENTIONS.md. They are copied,
never blended: every output height is one exemplar height (the source map says which), so
the output's mean is the exemplar's only up to sampling; recentre it where the zero-mean
convention matters. The exemplar is taken as one period of a tiling (neighbourhoods wrap
around its edges), as height maps are by convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .errors import BtfInputError

__all__ = ["Synthesis", "METHODS", "default_levels", "synthesize_height", "check_int", "check_number", "check_map"]

METHODS = ("fast", "exhaustive")

#: Blur of stack level l: a Gaussian of standard deviation this many times its spacing 2^l.
_STACK_SIGMA = 0.5
#: Distance evaluations (output texels x exemplar texels x passes) of one level below which
#: the fast method searches exhaustively: building the k-coherence sets costs about this.
_EXHAUSTIVE_BUDGET = 1 << 25
#: Propagation jumps of the search for the k-coherence sets: from a random start, and from
#: the sets of the coarser level (already close: the stack levels share one grid).
_SET_JUMPS_COLD = (8, 4, 2, 1, 1)
_SET_JUMPS_WARM = (2, 1)
#: Relative slack of the (1 + epsilon) test for squared distances computed as
#: |a|^2 - 2 a.b + |b|^2 (float32 cancellation), relative to |a|^2 + 1.
_EXPAND_TOL = 1e-5
#: Side of the verbatim blocks that start the coarsest level, over the exemplar's side.
_START_BLOCK = 0.25
#: Spread of heights (relative to the largest, at least 1 texel) at or below which an exemplar
#: counts as constant: float32 noise on a flat map, no texture to copy.
_FLAT_TOL = 1e-6
#: The 2 x 2 sub-passes of a correction pass: the (row, col) parities, in this order.
_SUBPASSES = ((0, 0), (1, 1), (0, 1), (1, 0))


@dataclass(frozen=True)
class Synthesis:
    """The result of :func:`synthesize_height`.

    height: (H, W) float32 texels, each value copied from the exemplar.
    source: (2, H, W) int64, the exemplar (row, col) each output texel copies:
        ``height == exemplar[source[0], source[1]]``.
    extra: (C, H, W) float32, the extra channels copied from the same sources, or None.
    """

    height: torch.Tensor
    source: torch.Tensor
    extra: torch.Tensor | None = None


# ----------------------------------------------------------------------------- checks
# check_int, check_number and check_map are public: heightsynth.check_synthesis checks its arguments with them.


def check_int(name: str, value, minimum: int) -> int:
    """`value` when it is an int >= `minimum`, else a BtfInputError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise BtfInputError(f"{name} must be an int >= {minimum}, got {value!r}")
    return value


def check_number(name: str, value, minimum: float) -> float:
    """`value` as a float when it is a finite number >= `minimum`, else a BtfInputError naming `name`."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise BtfInputError(f"{name} must be a number >= {minimum:g}, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(v) or v < minimum:
        raise BtfInputError(f"{name} must be a finite number >= {minimum:g}, got {value!r}")
    return v


def _size(size) -> tuple[int, int]:
    if isinstance(size, int) and not isinstance(size, bool):
        size = (size, size)
    if (
        not isinstance(size, (tuple, list, torch.Size))
        or len(size) != 2
        or any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in size)
    ):
        raise BtfInputError(f"size must be a positive int or (H, W) of positive ints, got {size!r}")
    return int(size[0]), int(size[1])


def check_map(name: str, x, dims: int) -> torch.Tensor:
    """`x` as float32 when it is a finite real tensor of `dims` (2: (H, W), 3: (C, H, W))
    dimensions, else a BtfInputError naming `name`."""
    shape = "(H, W)" if dims == 2 else "(C, H, W)"
    if not isinstance(x, torch.Tensor) or x.dim() != dims or x.numel() == 0 or x.is_complex():
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise BtfInputError(f"{name} must be a real tensor {shape}, got {got}")
    if not bool(torch.isfinite(x).all()):
        raise BtfInputError(f"{name} holds NaN or Inf values")
    return x.detach().to(torch.float32)


def _check_exemplar(exemplar, patch: int) -> torch.Tensor:
    ex = check_map("exemplar", exemplar, 2)
    if min(ex.shape) < patch:
        raise BtfInputError(f"exemplar ({ex.shape[0]}x{ex.shape[1]}) is smaller than the patch ({patch}x{patch})")
    if float(ex.max() - ex.min()) <= _FLAT_TOL * max(1.0, float(ex.abs().max())):
        raise BtfInputError(
            f"exemplar is constant (every height {float(ex[0, 0]):g}): it has no texture to synthesise from"
        )
    return ex


def default_levels(exemplar_shape: tuple[int, int], patch: int) -> int:
    """Pyramid levels when ``levels`` is None: the coarsest neighbourhood (patch texels of
    spacing 2^(levels - 1)) spans about a third of the exemplar's smaller side.

    Examples
    --------
    >>> default_levels((128, 128), 5), default_levels((64, 96), 7), default_levels((8, 8), 5)
    (4, 2, 1)
    """
    return max(1, 1 + math.floor(math.log2(min(exemplar_shape) / (3 * patch))))


# ----------------------------------------------------------------------------- building blocks


def _gaussian_stack(features: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """Level l of (c, He, We): blurred by a Gaussian of std _STACK_SIGMA * 2^l texels.

    In the Fourier domain: exact on the exemplar's torus for any size and blur (a spatial
    kernel wider than the exemplar could not be padded circularly).
    """
    _, h, w = features.shape
    spec = torch.fft.rfft2(features.double())
    f2 = (
        torch.fft.fftfreq(h, dtype=torch.float64, device=features.device)[:, None] ** 2
        + torch.fft.rfftfreq(w, dtype=torch.float64, device=features.device)[None, :] ** 2
    )
    stack = [features]
    for lev in range(1, levels):
        sigma = _STACK_SIGMA * 2**lev
        blur = torch.exp(-2.0 * math.pi**2 * sigma**2 * f2)
        stack.append(torch.fft.irfft2(spec * blur, s=(h, w)).to(torch.float32))
    return stack


def _window(patch: int, sigma: float, channels: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Offsets (patch^2, 2) of a square neighbourhood and the square roots of its Gaussian
    weights, repeated per channel (channels * patch^2,), so a plain SSD of weighted
    vectors is the Gaussian-weighted SSD."""
    r = patch // 2
    k = torch.arange(-r, r + 1, device=device)
    offs = torch.stack(torch.meshgrid(k, k, indexing="ij"), dim=-1).reshape(-1, 2)
    g = torch.exp(-(offs.square().sum(1).float()) / (2.0 * sigma**2))
    return offs, g.sqrt().repeat(channels)


def _exemplar_vectors(
    level: torch.Tensor, offs: torch.Tensor, spacing: int, weights: torch.Tensor, dims: int | None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Weighted neighbourhood vectors (N, D) of every exemplar texel of one stack level, the
    samples ``spacing`` texels apart (wrapped); with ``dims``, projected onto their first
    principal components (returned as (c patch^2, dims), else None)."""
    _, h, w = level.shape
    ey, ex = torch.arange(h, device=level.device).repeat_interleave(w), torch.arange(w, device=level.device).repeat(h)
    rows = (ey[:, None] + spacing * offs[None, :, 0]) % h
    cols = (ex[:, None] + spacing * offs[None, :, 1]) % w
    vec = level[:, rows, cols].permute(1, 0, 2).reshape(h * w, -1) * weights
    if dims is None or dims >= vec.shape[1]:
        return vec.contiguous(), None
    centred = vec - vec.mean(0)
    _, basis = torch.linalg.eigh((centred.T @ centred).double())
    proj = basis[:, -dims:].flip(1).to(torch.float32)  # eigh sorts eigenvalues ascending
    return (vec @ proj).contiguous(), proj


def _reflect(i: torch.Tensor, n: int) -> torch.Tensor:
    """Indices mirrored into [0, n) (edge texel not repeated), for non-periodic outputs."""
    if n == 1:
        return torch.zeros_like(i)
    i = i % (2 * n - 2)
    return torch.where(i >= n, 2 * n - 2 - i, i)


def _output_vectors(
    feats: torch.Tensor,
    ys: torch.Tensor,
    xs: torch.Tensor,
    offs: torch.Tensor,
    weights: torch.Tensor,
    proj: torch.Tensor | None,
    periodic: bool,
) -> torch.Tensor:
    """Weighted neighbourhood vectors (B, D) of output texels (ys, xs) of the current level's
    features (c, ny, nx): wrapped when periodic, else mirrored at the edges."""
    _, ny, nx = feats.shape
    rows = ys[:, None] + offs[None, :, 0]
    cols = xs[:, None] + offs[None, :, 1]
    if periodic:
        rows, cols = rows % ny, cols % nx
    else:
        rows, cols = _reflect(rows, ny), _reflect(cols, nx)
    vec = feats[:, rows, cols].permute(1, 0, 2).reshape(ys.numel(), -1) * weights
    return vec if proj is None else vec @ proj


def _randint(gen: torch.Generator, low: int, high: int, shape, device: torch.device) -> torch.Tensor:
    """torch.randint drawn by the CPU generator `gen`, put on `device`: a seed makes the
    same numbers on every device."""
    return torch.randint(low, high, shape, generator=gen, device=gen.device).to(device)


def _pick(ok: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Column (B,) drawn uniformly among the True entries of each row of ok (B, M); every row
    has one. Only the True entries are visited, not a random number per entry."""
    rows, cols = ok.nonzero(as_tuple=True)  # row-major: each row's entries are contiguous
    count = torch.bincount(rows, minlength=ok.shape[0])
    start = count.cumsum(0) - count
    draw = torch.rand(ok.shape[0], generator=gen, dtype=torch.float64, device=gen.device).to(ok.device)
    draw = (draw * count).long()
    return cols[start + torch.minimum(draw, count - 1)]


def _search_all(
    a: torch.Tensor, ex: torch.Tensor, ex_sq: torch.Tensor, epsilon: float, gen: torch.Generator
) -> torch.Tensor:
    """Exemplar texel (B,) for each output vector (B, D): random among all within (1 + eps)
    of the best SSD."""
    a_sq = a.square().sum(1, keepdim=True)
    d = torch.addmm(ex_sq[None, :], a, ex.T, alpha=-2.0).add_(a_sq).clamp_min_(0.0)
    best = d.min(dim=1, keepdim=True).values
    return _pick(d <= best * (1.0 + epsilon) + _EXPAND_TOL * (a_sq + 1.0), gen)


def _search_candidates(
    a: torch.Tensor, ex: torch.Tensor, cand: torch.Tensor, valid: torch.Tensor, epsilon: float, gen: torch.Generator
) -> torch.Tensor:
    """Exemplar texel (B,) among candidates (B, K) (valid (B, K) marks the usable ones) for
    each output vector (B, D): random among those within (1 + eps) of the best SSD."""
    d = (ex[cand] - a[:, None, :]).square().sum(-1).masked_fill_(~valid, torch.inf)
    best = d.min(dim=1, keepdim=True).values
    choice = _pick(d <= best * (1.0 + epsilon), gen)
    return cand.gather(1, choice[:, None])[:, 0]


def _unique(cand: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``valid`` (B, K) with repeated candidates of a row cleared (but one), so that the
    random choice is uniform over distinct exemplar texels."""
    col = torch.arange(cand.shape[1], device=cand.device)
    key = torch.where(valid, cand, -1 - col)  # invalid entries never equal anything
    key, order = key.sort(dim=1)
    dup = torch.zeros_like(valid)
    dup.scatter_(1, order[:, 1:], key[:, 1:] == key[:, :-1])
    return valid & ~dup


def _coherence_sets(
    vec: torch.Tensor,
    k: int,
    shape: tuple[int, int],
    radius: int,
    warm: torch.Tensor | None,
    gen: torch.Generator,
    chunk: int,
) -> torch.Tensor:
    """k-coherence sets (N, k) int64 of the exemplar texels (row-major flat indices): column
    0 the texel itself, then k - 1 texels with similar neighbourhood vectors (N, D), nearest
    first, none within ``radius`` texels (Chebyshev, wrapped): those are shifted copies of
    the texel itself, which the coherent candidates already hold.

    Approximate nearest neighbours by PatchMatch: start from ``warm`` (the coarser level's
    sets) or random texels; each round offers every texel the sets of its 4 neighbours at a
    jump distance, shifted back by the jump, plus k - 1 random texels, and keeps the best.
    """
    h, w = shape
    n = h * w
    ids = torch.arange(n, device=vec.device)
    if k == 1:
        return ids[:, None]
    m = k - 1
    ey, ex = ids // w, ids % w
    cur = warm[:, 1:].clone() if warm is not None else _randint(gen, 0, n, (n, m), vec.device)
    step = max(1, chunk // (6 * m * vec.shape[1]))
    for jump in _SET_JUMPS_WARM if warm is not None else _SET_JUMPS_COLD:
        offers = [cur]
        for dy, dx in ((jump, 0), (-jump, 0), (0, jump), (0, -jump)):
            other = cur[((ey + dy) % h) * w + (ex + dx) % w]
            offers.append(((other // w - dy) % h) * w + (other % w - dx) % w)
        offers.append(_randint(gen, 0, n, (n, m), vec.device))
        cand = torch.cat(offers, dim=1)
        dy = (cand // w - ey[:, None]).abs()
        dx = (cand % w - ex[:, None]).abs()
        near = (torch.minimum(dy, h - dy) <= radius) & (torch.minimum(dx, w - dx) <= radius)
        valid = _unique(cand, ~near)
        for i0 in range(0, n, step):  # row blocks bound the (rows, 6 m, D) gather
            i1 = min(n, i0 + step)
            d = (vec[cand[i0:i1]] - vec[i0:i1, None, :]).square().sum(-1)
            d.masked_fill_(~valid[i0:i1], torch.inf)
            cur[i0:i1] = cand[i0:i1].gather(1, d.topk(m, dim=1, largest=False).indices)
    return torch.cat((ids[:, None], cur), dim=1)


def _coherent_candidates(
    src: torch.Tensor,
    ys: torch.Tensor,
    xs: torch.Tensor,
    sets: torch.Tensor,
    spacing: int,
    shape: tuple[int, int],
    periodic: bool,
    n_random: int,
    gen: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidates (B, 9 k + n_random) and their validity for output texels (ys, xs): the
    k-coherence sets of each 3 x 3 neighbour's source shifted back by the neighbour's offset
    (``spacing`` exemplar texels per grid step), plus random texels."""
    h, w = shape
    _, ny, nx = src.shape
    k = torch.arange(-1, 2, device=src.device)
    oy, ox = k.repeat_interleave(3), k.repeat(3)
    qy, qx = ys[:, None] + oy, xs[:, None] + ox
    if periodic:
        inside = torch.ones_like(qy, dtype=torch.bool)
        qy, qx = qy % ny, qx % nx
    else:
        inside = (qy >= 0) & (qy < ny) & (qx >= 0) & (qx < nx)
        qy, qx = qy.clamp(0, ny - 1), qx.clamp(0, nx - 1)
    sy = (src[0, qy, qx] - spacing * oy) % h
    sx = (src[1, qy, qx] - spacing * ox) % w
    cand = sets[sy * w + sx].flatten(1)
    valid = inside.repeat_interleave(sets.shape[1], dim=1)
    rnd = _randint(gen, 0, h * w, (ys.numel(), n_random), src.device)
    cand = torch.cat((cand, rnd), dim=1)
    valid = torch.cat((valid, torch.ones_like(rnd, dtype=torch.bool)), dim=1)
    return cand, _unique(cand, valid)


def _block_start(
    grid: tuple[int, int], spacing: int, shape: tuple[int, int], gen: torch.Generator, device: torch.device
) -> torch.Tensor:
    """Source map (2, ny, nx) of the coarsest level: square blocks of _START_BLOCK of the
    exemplar's smaller side, each a verbatim copy from a random place.

    Random sources texel by texel would be the obvious start, but corrections from noise
    settle on bland neighbourhoods (the mean is the best match to noise): the heights'
    spread then shrinks by a quarter and never recovers. Copied blocks keep the exemplar's
    statistics; the corrections mend their seams and later jitter breaks them up.
    """
    h, w = shape
    side = max(1, round(_START_BLOCK * min(h, w) / spacing))
    ny, nx = grid
    rows, cols = torch.arange(ny, device=device), torch.arange(nx, device=device)
    by, bx = rows // side, cols // side
    oy = _randint(gen, 0, h, (int(by[-1]) + 1, int(bx[-1]) + 1), device)
    ox = _randint(gen, 0, w, oy.shape, device)
    sy = (oy[by][:, bx] + spacing * (rows % side)[:, None]) % h
    sx = (ox[by][:, bx] + spacing * (cols % side)[None, :]) % w
    return torch.stack((sy, sx))


def _upsample(src: torch.Tensor, fine: tuple[int, int], size: tuple[int, int], shape: tuple[int, int]) -> torch.Tensor:
    """Source map of the finer grid ``fine`` from ``src`` (2, cy, cx): each child continues
    its parent's copy, displaced by its offset from the parent in output texels (the grids
    span the same output of ``size``, corners aligned; texel 2i of a grid twice as fine as
    its parent sits on parent texel i)."""
    _, cy, cx = src.shape
    out = []
    for n_f, n_c, length, period in zip(fine, (cy, cx), size, shape):
        child = torch.arange(n_f, device=src.device)
        parent = child * n_c // n_f
        shift = torch.round(child * (length / n_f) - parent * (length / n_c)).long()
        out.append((parent, shift, period))
    (py, dy, h), (px, dx, w) = out
    sy = (src[0][py][:, px] + dy[:, None]) % h
    sx = (src[1][py][:, px] + dx[None, :]) % w
    return torch.stack((sy, sx))


# ----------------------------------------------------------------------------- synthesis


def synthesize_height(
    exemplar: torch.Tensor,
    size,
    *,
    patch: int = 5,
    epsilon: float = 0.1,
    levels: int | None = None,
    passes: int = 2,
    candidates: int = 2,
    random_candidates: int = 2,
    jitter: float = 0.5,
    sigma: float | None = None,
    dims: int | None = None,
    method: str = "fast",
    extra: torch.Tensor | None = None,
    extra_weight: float = 1.0,
    periodic: bool = True,
    seed: int = 0,
    chunk: int = 1 << 22,
) -> Synthesis:
    """Synthesise a height map of ``size`` that looks like ``exemplar`` (see the module doc).

    Parameters
    ----------
    exemplar : (He, We) heights in texels, finite, not constant, one period of a tiling.
    size : output (H, W), or an int for a square; any size.
    patch : odd side of the square neighbourhood (texels of the level's grid), >= 3.
    epsilon : the (1 + epsilon) tolerance on the best Gaussian-weighted SSD, >= 0.
    levels : pyramid levels (None: :func:`default_levels`); level l samples the exemplar
        stack 2^l texels apart.
    passes : correction passes per level (each of 4 interleaved sub-passes).
    candidates : k, the size of the k-coherence sets (fast method), >= 1.
    random_candidates : random exemplar texels added to each texel's candidates (fast).
    jitter : after each upsampling to a level l >= 1, every source moves by a random
        integer offset of at most jitter * 2^l texels per axis (0: none).
    sigma : standard deviation (grid texels) of the Gaussian weights of the SSD; None:
        patch / 3.
    dims : project neighbourhood vectors onto their first ``dims`` principal components
        (faster, approximate); None: full vectors (the exact reference uses None).
    method : "fast" or "exhaustive".
    extra : optional channels (C, He, We) synthesised jointly (e.g. albedo): matched together
        with the height and copied from the same sources.
    extra_weight : weight of each extra channel in the SSD relative to the height, both
        normalised by the exemplar's standard deviation of that channel (0: copied only).
    periodic : the output tiles: neighbourhoods wrap around its edges (else they are
        mirrored there).
    seed : the seed of every random draw.
    chunk : elements of one block of distances (memory bound: a block takes about 4 to 8
        bytes per element); the draws, and so the output, depend on it too.

    Returns
    -------
    :class:`Synthesis`: height (H, W) float32, source (2, H, W) int64, extra (C, H, W).

    Examples
    --------
    >>> from btftorch.procedural import make_height
    >>> ex = make_height("bumps", 32, seed=0)
    >>> out = synthesize_height(ex, (24, 40), levels=2, seed=1)
    >>> tuple(out.height.shape), bool((out.height == ex[out.source[0], out.source[1]]).all())
    ((24, 40), True)
    """
    patch = check_int("patch", patch, 3)
    if patch % 2 == 0:
        raise BtfInputError(f"patch must be odd (a neighbourhood centred on its texel), got {patch}")
    ex = _check_exemplar(exemplar, patch)
    he, we = ex.shape
    out_h, out_w = _size(size)
    epsilon = check_number("epsilon", epsilon, 0.0)
    levels = default_levels((he, we), patch) if levels is None else check_int("levels", levels, 1)
    passes = check_int("passes", passes, 1)
    k = check_int("candidates", candidates, 1)
    n_random = check_int("random_candidates", random_candidates, 0)
    jitter = check_number("jitter", jitter, 0.0)
    sigma = patch / 3.0 if sigma is None else check_number("sigma", sigma, 1e-3)
    dims = None if dims is None else check_int("dims", dims, 1)
    if method not in METHODS:
        raise BtfInputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    extra_weight = check_number("extra_weight", extra_weight, 0.0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise BtfInputError(f"seed must be an int, got {seed!r}")
    chunk = check_int("chunk", chunk, 1)
    channels, scale = ex[None], torch.ones(1, device=ex.device)
    if extra is not None:
        extra = check_map("extra", extra, 3)
        if tuple(extra.shape[1:]) != (he, we):
            raise BtfInputError(f"extra must be (C, {he}, {we}) like the exemplar, got {tuple(extra.shape)}")
        channels = torch.cat((channels, extra))
        scale = torch.cat((scale, torch.full((extra.shape[0],), extra_weight, device=ex.device)))
    # centred, unit-std features: a constant channel becomes 0 (matching ignores it) and the
    # expanded SSD of the exhaustive search does not cancel large values
    centred = channels - channels.mean(dim=(1, 2), keepdim=True)
    std = centred.flatten(1).std(dim=1)
    scale = torch.where(std > 0, scale / std.clamp_min(1e-30), torch.zeros_like(std))
    feats = centred * scale[:, None, None]

    gen = torch.Generator().manual_seed(seed)
    n_ex = he * we
    stack = _gaussian_stack(feats, levels)
    offs, weights = _window(patch, sigma, feats.shape[0], ex.device)
    grids = [(max(1, round(out_h / 2**lev)), max(1, round(out_w / 2**lev))) for lev in range(levels)]
    src = _block_start(grids[-1], 2 ** (levels - 1), (he, we), gen, ex.device)
    sets = None
    for lev in reversed(range(levels)):  # coarse to fine
        spacing = 2**lev
        ny, nx = grids[lev]
        if lev < levels - 1:
            src = _upsample(src, (ny, nx), (out_h, out_w), (he, we))
            amp = int(round(jitter * spacing)) if lev > 0 else 0
            if amp > 0:
                move = _randint(gen, -amp, amp + 1, src.shape, src.device)
                src = (src + move) % torch.tensor([he, we], device=src.device).view(2, 1, 1)
        vec, proj = _exemplar_vectors(stack[lev], offs, spacing, weights, dims)
        exhaustive = method == "exhaustive" or ny * nx * n_ex * passes <= _EXHAUSTIVE_BUDGET
        if exhaustive:
            vec_sq = vec.square().sum(1)
            step = max(1, chunk // n_ex)
        else:
            radius = min(patch // 2 * spacing, (min(he, we) - 1) // 4)
            sets = _coherence_sets(vec, k, (he, we), radius, sets, gen, chunk)
            step = max(1, chunk // ((9 * k + n_random) * vec.shape[1]))
        level_feats = stack[lev][:, src[0], src[1]]
        for _ in range(passes):
            for py, px in _SUBPASSES:
                rows, cols = torch.arange(py, ny, 2, device=src.device), torch.arange(px, nx, 2, device=src.device)
                grid = torch.meshgrid(rows, cols, indexing="ij")
                ys, xs = grid[0].flatten(), grid[1].flatten()
                picked = []
                for i0 in range(0, ys.numel(), step):  # blocks bound the distance matrices
                    by, bx = ys[i0 : i0 + step], xs[i0 : i0 + step]
                    a = _output_vectors(level_feats, by, bx, offs, weights, proj, periodic)
                    if exhaustive:
                        picked.append(_search_all(a, vec, vec_sq, epsilon, gen))
                    else:
                        cand, valid = _coherent_candidates(
                            src, by, bx, sets, spacing, (he, we), periodic, n_random, gen
                        )
                        picked.append(_search_candidates(a, vec, cand, valid, epsilon, gen))
                if not picked:
                    continue
                # a sub-pass updates all its texels at once, from the state before it
                new = torch.cat(picked)
                src[0, ys, xs], src[1, ys, xs] = new // we, new % we
                level_feats[:, ys, xs] = stack[lev][:, src[0, ys, xs], src[1, ys, xs]]
    height = ex[src[0], src[1]]
    copied = None if extra is None else extra[:, src[0], src[1]]
    return Synthesis(height=height, source=src, extra=copied)
