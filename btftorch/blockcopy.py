"""Template-guided block copying: the core of BTF synthesis (Liu, Yu & Shum 2001, step 3).

A gray *template* T (1, H, W), rendered from the recovered height map for the target
configuration, says where the output's bright and dark structure lies; a *reference* R
(C, H', W'), a captured image already warped into place, supplies the real appearance. The
output O (C, H, W) is assembled from verbatim blocks of R, each placed where its gray
version matches T best:

1. R is converted to gray G (Rec. 709 luminance of linear RGB, :func:`to_gray`) and G is
   aligned to T (:func:`align_gray`): same mean and contrast (``"meanstd"``), the same
   histogram (``"histogram"``, sorted-quantile matching) or left alone (``"none"``).
2. A feature detector on T (Sobel gradient magnitude, :func:`feature_priority`) gives every
   pixel a priority; ties go to the earlier pixel in raster order, so the order is total.
3. From the highest-priority unfilled pixel, blocks of each size in ``block_sizes`` centred
   there are matched against G: for each size the reference position of lowest SSD per
   pixel (T's block against G's block, over the whole block: T is known everywhere, so
   pixels already filled count too); the size of lowest biased score wins (``size_bias``)
   and that block is copied from the COLOUR reference into the pixels still unfilled. Every
   block fills at least its centre, so the loop ends with every pixel filled; once few
   holes are left (``hole_fraction``) they are filled with the smallest blocks only.

Batched: one *pass* places many non-overlapping blocks at once. Its candidates are the
unfilled pixels taken greedily in priority order at Chebyshev distance >= F from each other,
F the pass's *footprint* (the first pass: the largest size; later ones: the smallest size
that at most ``spill`` of the previous pass's blocks exceeded, so that small blocks are
packed densely where they win), found exactly by rounds of non-maximum suppression. Blocks
of side <= F centred there cannot overlap; blocks larger than F are kept greedily in
priority order where they overlap no block kept before them, the others
wait for a later pass. The kept blocks never overlap, so a pass copies them all at once.

Matching: SSD expanded as ||t||^2 - 2 t.g + m.g^2 (m the block's mask): the cross term for
all positions by convolution (a depthwise conv2d over each candidate's search window when
``search_radius`` is set, one conv2d over the whole reference when it is None), the last
from an integral image of g^2 (float64), in chunks of at most ``chunk`` elements. A match
depends only on the block's centre and size, not on what is filled, so it is computed once,
when the pixel first becomes a candidate.

Geometry. A block of side s centred at (row, col) p covers rows p - s//2 .. p - s//2 + s - 1
(likewise columns). Without ``periodic`` a block is clipped to the output (its SSD then
runs over the pixels inside, normalised by their number) and matched only where its pixels
fall inside the reference. With ``periodic`` both images are one period of a tiling: blocks
wrap around the edges of the output and of the reference. Images are aligned at their
top-left corners: a block centred at p is searched at reference centres b with
|b - p| <= search_radius per axis (circular distance when periodic; when p is too close to
an edge of a smaller reference for the largest block, around the nearest centre where that
block fits), so every output pixel q copies the reference pixel q + (b - p): with images of
one size its source lies at most ``search_radius`` from q.

Units: the images are linear radiance (docs/CONVENTIONS.md); match errors are mean
squared differences of gray values (the template's units). No randomness: ties between
positions go to the first in raster order of the search window, ties between sizes to the
larger block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import kornia
import torch
import torch.nn.functional as F

from .errors import BtfInputError

__all__ = ["BlockCopy", "ALIGN_METHODS", "LUMINANCE", "to_gray", "align_gray", "feature_priority", "block_copy"]

ALIGN_METHODS = ("meanstd", "histogram", "none")
#: Unfilled pixels at or below which a pass picks its candidates from the matrix of their
#: conflicts instead of by windowed maxima over the image. The matrix costs n^2 a round:
#: at 1024 it made half of a 32 x 32 block copy's time; 64 measured fastest at 32 to 256 a
#: side (both ways pick the same candidates).
_SPARSE_LIMIT = 64
#: Candidates per convolution over the whole reference: more make its output outgrow the
#: caches (measured: throughput halves or worse from 64 at 256 x 256).
_CONV_BATCH = 32
#: Rec. 709 / sRGB luminance weights of LINEAR RGB (kornia's default weights are for
#: gamma-encoded values).
LUMINANCE = (0.2126, 0.7152, 0.0722)


@dataclass(frozen=True)
class BlockCopy:
    """The result of :func:`block_copy` for an output of H x W pixels.

    output: (C, H, W) float32, every pixel a copy of one reference pixel:
        ``output == reference[:, source[0], source[1]]``.
    source: (2, H, W) int64, the reference (row, col) each output pixel copies.
    block_size: (H, W) int64, the side of the block that filled each pixel.
    error: (H, W) float32, the match error of that block: mean squared difference (gray
        units) between the template and the aligned gray reference over the block's pixels.
        The per-pixel residual is ``(template[0] - gray[0][source[0], source[1]]) ** 2``.
    gray: (1, H', W') float32, the aligned gray reference the template was matched against.
    blocks: number of blocks placed; passes: number of batched passes.
    """

    output: torch.Tensor
    source: torch.Tensor
    block_size: torch.Tensor
    error: torch.Tensor
    gray: torch.Tensor
    blocks: int
    passes: int


# ----------------------------------------------------------------------------- checks


def _image(name: str, x, *, gray: bool) -> torch.Tensor:
    """(C, H, W) float32 of a finite real tensor; a gray image may also be (H, W)."""
    ok = (
        isinstance(x, torch.Tensor)
        and not x.is_complex()
        and x.numel() > 0
        and ((x.dim() == 3 and (x.shape[0] == 1 or not gray)) or (gray and x.dim() == 2))
    )
    if not ok:
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        want = "(1, H, W) or (H, W)" if gray else "(C, H, W)"
        raise BtfInputError(f"{name} must be a non-empty real tensor {want}, got {got}")
    x = x.detach().to(torch.float32)
    if not bool(torch.isfinite(x).all()):
        raise BtfInputError(f"{name} holds NaN or Inf values")
    return x if x.dim() == 3 else x[None]


def _int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise BtfInputError(f"{name} must be an int >= {minimum}, got {value!r}")
    return value


def _fraction(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if isinstance(value, bool) or not 0.0 <= v <= 1.0:
        raise BtfInputError(f"{name} must be a number in [0, 1], got {value!r}")
    return v


def _block_sizes(value, *shapes: tuple[int, int]) -> tuple[int, ...]:
    """Distinct block sides, largest first; each must fit every image."""
    if isinstance(value, int) and not isinstance(value, bool):
        value = (value,)
    if (
        not isinstance(value, (tuple, list))
        or not value
        or any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in value)
    ):
        raise BtfInputError(
            f"block_sizes must be a positive int or a non-empty sequence of positive ints, got {value!r}"
        )
    sizes = tuple(sorted(set(value), reverse=True))
    side = min(min(s) for s in shapes)
    if sizes[0] > side:
        dims = " and ".join(f"{h}x{w}" for h, w in shapes)
        raise BtfInputError(
            f"block_sizes: block {sizes[0]} is larger than the images ({dims}); the largest block may be at most {side}"
        )
    return sizes


# ----------------------------------------------------------------------------- gray and alignment


def to_gray(image: torch.Tensor) -> torch.Tensor:
    """Gray (1, H, W) of a linear image (C, H, W): Rec. 709 luminance for RGB (kornia), the
    channel itself for C = 1, the channel mean for any other C.

    Examples
    --------
    >>> to_gray(torch.ones(3, 2, 2)).shape, float(to_gray(torch.ones(3, 2, 2))[0, 0, 0])
    (torch.Size([1, 2, 2]), 1.0)
    """
    img = _image("image", image, gray=False)
    if img.shape[0] == 3:
        return kornia.color.rgb_to_grayscale(img, rgb_weights=torch.tensor(LUMINANCE, device=img.device))
    return img.mean(0, keepdim=True) if img.shape[0] != 1 else img.clone()


def align_gray(gray: torch.Tensor, template: torch.Tensor, *, method: str = "meanstd") -> torch.Tensor:
    """``gray`` (1, H', W') or (H', W') mapped to look like ``template`` (any size), same shape.

    * ``"meanstd"``: ``(g - mean g) * std T / std g + mean T`` (a constant ``gray`` becomes
      the template's mean), so any affine change ``a g + b`` (a > 0) of the gray image aligns
      to the same values.
    * ``"histogram"``: histogram matching by sorted quantiles: a value whose (mid-)rank is
      the fraction q of the way through the sorted ``gray`` becomes the template's quantile
      q (linear interpolation between sorted template values). Non-decreasing; equal values
      map to equal values; with equal sizes and distinct values the output holds exactly the
      template's values.
    * ``"none"``: unchanged (a copy).

    Examples
    --------
    >>> g = torch.tensor([[3.0, 1.0, 2.0, 2.0]]); t = torch.tensor([[0.0, 10.0, 20.0, 30.0]])
    >>> align_gray(g, t, method="histogram")
    tensor([[30.,  0., 15., 15.]])
    >>> align_gray(2 * t + 1, t).tolist()
    [[0.0, 10.0, 20.0, 30.0]]
    """
    if method not in ALIGN_METHODS:
        raise BtfInputError(f"align must be one of {', '.join(ALIGN_METHODS)}, got {method!r}")
    g = _image("gray", gray, gray=True)
    t = _image("template", template, gray=True)
    if method == "none":
        out = g.clone()
    elif method == "meanstd":
        gd, td = g.double(), t.double()
        gs, ts = gd.std(unbiased=False), td.std(unbiased=False)
        scale = ts / gs if float(gs) > 1e-12 * max(1.0, float(gd.abs().max())) else gd.new_zeros(())
        out = ((gd - gd.mean()) * scale + td.mean()).float()
    else:
        flat = g.flatten()
        srt = flat.sort().values
        n, m = flat.numel(), t.numel()
        left = torch.searchsorted(srt, flat, right=False)
        right = torch.searchsorted(srt, flat, right=True)
        q = (left + right - 1).double() / (2.0 * max(1, n - 1))  # mid-rank of ties, in [0, 1]
        tsrt = t.flatten().double().sort().values
        pos = q * (m - 1)
        i0 = pos.floor().long().clamp(0, m - 1)
        i1 = (i0 + 1).clamp(max=m - 1)
        frac = pos - i0
        out = (tsrt[i0] * (1 - frac) + tsrt[i1] * frac).float().reshape(g.shape)
    return out if gray.dim() == 3 else out[0]


def feature_priority(template: torch.Tensor, *, periodic: bool = False) -> torch.Tensor:
    """Feature strength (H, W) float32 of a gray template (1, H, W) or (H, W): its Sobel
    gradient magnitude (kornia, normalised kernel), wrapped around the edges when
    ``periodic`` (else replicated). :func:`block_copy` serves pixels in decreasing order of
    it, ties in raster order.

    Examples
    --------
    >>> t = torch.zeros(1, 5, 6); t[:, :, 3:] = 1.0
    >>> p = feature_priority(t)
    >>> bool(p[:, 2:4].min() > p[:, [0, 5]].max())
    True
    """
    t = _image("template", template, gray=True)
    if periodic:
        t = F.pad(t[None], (1, 1, 1, 1), mode="circular")[0]
        return kornia.filters.sobel(t[None])[0, 0, 1:-1, 1:-1].contiguous()
    return kornia.filters.sobel(t[None])[0, 0]


def _ranks(priority: torch.Tensor) -> torch.Tensor:
    """Distinct ranks (H, W), floats holding exact integers: H W - 1 for the first pixel to
    serve, 0 for the last; higher priority first, ties to the earlier pixel in raster order."""
    flat = priority.flatten()
    order = torch.sort(-flat.double(), stable=True).indices
    dtype = torch.float32 if flat.numel() <= 1 << 24 else torch.float64  # exact integers
    ranks = torch.empty(flat.numel(), dtype=dtype, device=flat.device)
    ranks[order] = torch.arange(flat.numel() - 1, -1, -1, dtype=dtype, device=flat.device)
    return ranks.reshape(priority.shape)


# ----------------------------------------------------------------------------- candidates


def _extend(x: torch.Tensor, r: int, dim: int, periodic: bool, fill: float) -> torch.Tensor:
    """x extended by r entries at both ends of dim: wrapped, or filled with ``fill``."""
    n = x.shape[dim]
    if periodic:
        return x.index_select(dim, torch.arange(-r, n + r, device=x.device) % n)
    shape = list(x.shape)
    shape[dim] = r
    pad = torch.full(shape, fill, dtype=x.dtype, device=x.device)
    return torch.cat((pad, x, pad), dim=dim)


def _window_max(x: torch.Tensor, r: int, periodic: bool, fill: float) -> torch.Tensor:
    """Max of x (H, W) over the (2r + 1)^2 window around each entry (separable, by
    doubling: log2 r maxima of shifted views per axis)."""
    for dim in (0, 1):
        n = x.shape[dim]
        cur = _extend(x, r, dim, periodic, fill)
        width, need = 1, 2 * r + 1
        while 2 * width <= need:
            m = cur.shape[dim]
            cur = torch.maximum(cur.narrow(dim, 0, m - width), cur.narrow(dim, width, m - width))
            width *= 2
        x = torch.maximum(cur.narrow(dim, 0, n), cur.narrow(dim, need - width, n))
    return x


def _candidates(ranks: torch.Tensor, filled: torch.Tensor, reach: int, periodic: bool) -> torch.Tensor:
    """Flat indices (raster order) of the pass's candidates: unfilled pixels taken greedily
    by rank, each at Chebyshev distance > reach (circular when periodic) from every one
    taken before it.

    Exact greedy by rounds: an undecided pixel that outranks every undecided pixel within
    reach is taken (nothing that could still be taken conflicts with it); the undecided
    within reach of a taken one are dropped. On the image by windowed maxima while many
    pixels are undecided, then on the matrix of the conflicts among the few left.
    """
    h, w = filled.shape
    undecided = ~filled
    taken = []
    while int(undecided.sum()) > _SPARSE_LIMIT:
        key = torch.where(undecided, ranks, -1.0)
        new = undecided & (key == _window_max(key, reach, periodic, -1.0))
        taken.append(new.flatten().nonzero()[:, 0])
        undecided &= _window_max(new.to(ranks.dtype), reach, periodic, 0.0) == 0
    free = undecided.flatten().nonzero()[:, 0]
    idx = free[ranks.flatten()[free].argsort(descending=True)]
    conflict = None
    for coord, n in ((idx // w, h), (idx % w, w)):
        d = (coord[:, None] - coord[None, :]).abs()
        if periodic:
            d = torch.minimum(d, n - d)
        conflict = d <= reach if conflict is None else conflict & (d <= reach)
    conflict = conflict.to(torch.float32)
    higher = conflict.tril(-1)  # conflicts with pixels of higher rank (earlier in idx)
    left = torch.ones(idx.numel(), device=idx.device)
    chosen = torch.zeros(idx.numel(), dtype=torch.bool, device=idx.device)
    while bool(left.any()):
        new = (left > 0) & ((higher @ left) == 0)
        chosen |= new
        left = left * ((conflict @ new.to(torch.float32)) == 0)
    return torch.cat(taken + [idx[chosen]]).sort().values


# ----------------------------------------------------------------------------- matching


def _block_index(p: torch.Tensor, s: int, n: int, periodic: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Output indices (N, s) of the blocks of side s centred at p (N,) (wrapped, or
    clamped) and whether each lies inside the output."""
    idx = p[:, None] + (torch.arange(s, device=p.device) - s // 2)
    if periodic:
        return idx % n, torch.ones_like(idx, dtype=torch.bool)
    inside = (idx >= 0) & (idx < n)
    return idx.clamp(0, n - 1), inside


def _windows(x: torch.Tensor, y0: torch.Tensor, x0: torch.Tensor, ky: int, kx: int) -> torch.Tensor:
    """Copies (N, ky, kx) of the windows of x (A, B) with top-left corners (y0, x0) (N,)."""
    return x.unfold(0, ky, 1).unfold(1, kx, 1)[y0, x0]


@dataclass(frozen=True)
class _Axis:
    """One axis of a pass: candidate centres p (N,) on an output of length n, a reference
    of length m, search radius r (None: all), window length k (the search positions)."""

    p: torch.Tensor
    n: int
    m: int
    r: int | None
    k: int
    periodic: bool

    @staticmethod
    def length(m: int, r: int | None) -> int:
        """Search positions per axis: 2 r + 1, or the whole reference."""
        return m if r is None else min(2 * r + 1, m)

    def clip(self, s: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Block offsets [u0, u1] (N,) inside the output and the reference centres
        [bmin, bmax] (N,) where those fall inside the reference, for a block of side s."""
        lo, hi = -(s // 2), s - 1 - s // 2
        if self.periodic:
            return (
                torch.full_like(self.p, lo),
                torch.full_like(self.p, hi),
                torch.zeros_like(self.p),
                torch.full_like(self.p, self.m - 1),
            )
        u0 = torch.clamp(-self.p, min=lo)
        u1 = torch.clamp(self.n - 1 - self.p, max=hi)
        return u0, u1, -u0, self.m - 1 - u1

    def window(
        self, bmin: torch.Tensor, bmax: torch.Tensor, amin: torch.Tensor, amax: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Start ws (N,) of the search window (positions ws .. ws + k - 1, to be wrapped
        when periodic) and their validity (N, k) for a block whose reference centres must
        lie in [bmin, bmax] (N,), the window centred on p moved into [amin, amax] (the
        largest block's range, so that every side has the same window)."""
        p, m, r, k = self.p, self.m, self.r, self.k
        if self.periodic:
            c = p % m
            ws = torch.zeros_like(p) if r is None else c - (r if k < m else m // 2)
            return ws, torch.ones(p.numel(), k, dtype=torch.bool, device=p.device)
        c = torch.minimum(torch.maximum(p, amin), amax)
        ws = torch.zeros_like(p) if k == m else (c - r).clamp(0, m - k)
        b = ws[:, None] + torch.arange(k, device=ws.device)
        valid = (b >= bmin[:, None]) & (b <= bmax[:, None])
        if r is not None:
            valid &= (b - c[:, None]).abs() <= r
        return ws, valid


class _Matcher:
    """Block matching of one template against one gray reference, for the candidates of
    any pass (a match depends on the block's centre and side only, not on what is filled).

    t (H, W): the centred template; g (H', W'): the centred aligned gray reference. The SSD
    of a block is ||t||^2 - 2 (t . g) + (m . g^2), m the block's mask: the cross term by
    convolution, the last from the sums of g^2 over full blocks (or, for blocks clipped by
    the output's edges, their own rectangles) taken from an integral image (float64).
    """

    def __init__(
        self, t: torch.Tensor, g: torch.Tensor, sizes: tuple[int, ...], radius: int | None, periodic: bool, chunk: int
    ):
        self.t, self.g, self.sizes = t, g, sizes
        self.radius, self.periodic, self.chunk = radius, periodic, chunk
        hr, wr = g.shape
        big = sizes[0]
        self.ky, self.kx = _Axis.length(hr, radius), _Axis.length(wr, radius)
        # Margins: centres b of a search window are indices b + ey (rows), b + ex (cols) of
        # the extended box sums, a block row b + u is row b + u + py of the extended g.
        # Periodic windows are unwrapped (ws may be < 0 or > H' - k), so every margin holds
        # a window more.
        self.ey, self.ex = (self.ky, self.kx) if periodic and radius is not None else (0, 0)
        self.py, self.px = big + self.ey, big + self.ex
        self.tpad = _extend(_extend(t, big, 0, periodic, 0.0), big, 1, periodic, 0.0)
        self.gext = _extend(_extend(g, self.py, 0, periodic, 0.0), self.px, 1, periodic, 0.0)
        sq = _extend(_extend(g.double().square(), big, 0, periodic, 0.0), big, 1, periodic, 0.0)
        self.integral = F.pad(sq.cumsum(0).cumsum(1), (1, 0, 1, 0))
        self.box, self.box_ext = {}, {}  # per side: at the centres [0, H') x [0, W'); extended
        for s in sizes:
            lo, hi = -(s // 2), s - 1 - s // 2
            ii = self.integral
            box = (
                ii[big + hi + 1 : big + hi + 1 + hr, big + hi + 1 : big + hi + 1 + wr]
                - ii[big + lo : big + lo + hr, big + hi + 1 : big + hi + 1 + wr]
                - ii[big + hi + 1 : big + hi + 1 + hr, big + lo : big + lo + wr]
                + ii[big + lo : big + lo + hr, big + lo : big + lo + wr]
            ).float()
            self.box[s] = box
            self.box_ext[s] = _extend(_extend(box, self.ey, 0, periodic, 0.0), self.ex, 1, periodic, 0.0)
        self.full = {}  # side -> g padded for one convolution over the whole reference

    def _rect_sums(self, y0: torch.Tensor, x0: torch.Tensor, u0, u1, v0, v1) -> torch.Tensor:
        """Sums (N, ky, kx) of g^2 over rows b + [u0, u1], cols b' + [v0, v1] (offsets (N,))
        for the centres b = y0 + [0, ky), b' = x0 + [0, kx) (non-periodic)."""
        big, ii, ky, kx = self.sizes[0], self.integral, self.ky, self.kx
        top, bottom = y0 + u0 + big, y0 + u1 + 1 + big
        left, right = x0 + v0 + big, x0 + v1 + 1 + big
        return (
            _windows(ii, bottom, right, ky, kx)
            - _windows(ii, top, right, ky, kx)
            - _windows(ii, bottom, left, ky, kx)
            + _windows(ii, top, left, ky, kx)
        )

    def match(
        self, py: torch.Tensor, px: torch.Tensor, sizes: tuple[int, ...]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Best match of the blocks of each side in sizes (some of the matcher's, largest
        first) centred at (py, px) (N,): normalised SSD (S, N) and reference centre rows,
        cols (S, N) int64."""
        periodic, ky, kx, big = self.periodic, self.ky, self.kx, self.sizes[0]
        (h, w), (hr, wr) = self.t.shape, self.g.shape
        ys = _Axis(py, h, hr, self.radius, ky, periodic)
        xs = _Axis(px, w, wr, self.radius, kx, periodic)
        n_cand = py.numel()
        cost = torch.empty(len(sizes), n_cand, device=py.device)
        best = torch.empty(len(sizes), n_cand, device=py.device)
        arg = torch.empty(len(sizes), n_cand, dtype=torch.long, device=py.device)
        # per side: the block's rectangle inside the output, its template values (zero
        # outside) and the search window, the same for every side (anchored on the largest)
        prep = []
        _, _, aymin, aymax = ys.clip(self.sizes[0])
        _, _, axmin, axmax = xs.clip(self.sizes[0])
        for s in sizes:
            lo, hi = -(s // 2), s - 1 - s // 2
            yu0, yu1, ybmin, ybmax = ys.clip(s)
            xu0, xu1, xbmin, xbmax = xs.clip(s)
            wsy, vy = ys.window(ybmin, ybmax, aymin, aymax)
            wsx, vx = xs.window(xbmin, xbmax, axmin, axmax)
            tb = _windows(self.tpad, py + lo + big, px + lo + big, s, s)
            clipped = (yu0 != lo) | (yu1 != hi) | (xu0 != lo) | (xu1 != hi)
            prep.append((s, lo, hi, (yu0, yu1, xu0, xu1), clipped, tb, vy, vx))
            count = ((yu1 - yu0 + 1) * (xu1 - xu0 + 1)).to(torch.float32)
            cost[len(prep) - 1] = tb.square().sum((1, 2)) / count  # ||t||^2, normalised below
        if self.radius is not None:
            # each candidate's own search region, gathered once for all sides: one depthwise
            # convolution per side (a smaller side reads an inner part of the region)
            s0 = sizes[0]
            lo0 = -(s0 // 2)
            ly, lx = ky + s0 - 1, kx + s0 - 1
            step = max(1, self.chunk // (ly * lx + 3 * ky * kx))
            for i0 in range(0, n_cand, step):
                i = torch.arange(i0, min(n_cand, i0 + step), device=py.device)
                reg = _windows(self.gext, wsy[i] + lo0 + self.py, wsx[i] + lo0 + self.px, ly, lx)
                for j, (s, lo, _, rect, clipped, tb, vy, vx) in enumerate(prep):
                    d = lo - lo0
                    part = reg[:, d : d + ky + s - 1, d : d + kx + s - 1] if d else reg
                    out = F.conv2d(part[None], tb[i, None], groups=i.numel())[0].mul_(-2.0)
                    out += _windows(self.box_ext[s], wsy[i] + self.ey, wsx[i] + self.ex, ky, kx)
                    self._clipped(out, i, clipped, wsy, wsx, rect, s)
                    if not periodic:
                        out.masked_fill_(~(vy[i, :, None] & vx[i, None, :]), math.inf)
                    best[j, i], arg[j, i] = out.flatten(1).min(dim=1)
        else:
            # the whole reference: one convolution, over the centres where a full block fits
            # (blocks inside the output), or every centre (padded: periodic, or blocks
            # clipped by the output's edges, masked where they do not fit)
            g4 = self.g[None, None]
            for j, (s, lo, hi, rect, clipped, tb, vy, vx) in enumerate(prep):
                groups = (
                    [(torch.arange(n_cand, device=py.device), True)]
                    if periodic
                    else [(clipped.logical_not().nonzero()[:, 0], False), (clipped.nonzero()[:, 0], True)]
                )
                for idx, padded in groups:
                    if padded:
                        if s not in self.full:
                            mode = "circular" if periodic else "constant"
                            self.full[s] = F.pad(g4, (-lo, hi, -lo, hi), mode=mode)
                        src, box, oy, ox = self.full[s], self.box[s], 0, 0
                    else:
                        src, oy, ox = g4, -lo, -lo
                        box = self.box[s][-lo : hr - hi, -lo : wr - hi]
                    kyy, kxx = box.shape
                    step = max(1, min(_CONV_BATCH, self.chunk // (kyy * kxx)))
                    for i0 in range(0, idx.numel(), step):
                        i = idx[i0 : i0 + step]
                        out = F.conv2d(src, tb[i, None])[0].mul_(-2.0).add_(box)
                        if padded and not periodic:
                            self._clipped(out, i, clipped, wsy, wsx, rect, s)
                            out.masked_fill_(~(vy[i, :, None] & vx[i, None, :]), math.inf)
                        b, a = out.flatten(1).min(dim=1)
                        best[j, i], arg[j, i] = b, (a // kxx + oy) * kx + a % kxx + ox
        for j, (_, _, _, (yu0, yu1, xu0, xu1), *_) in enumerate(prep):
            count = ((yu1 - yu0 + 1) * (xu1 - xu0 + 1)).to(torch.float32)
            cost[j] = (cost[j] + best[j] / count).clamp_min(0.0)
        by, bx = wsy + arg // kx, wsx + arg % kx
        if periodic:
            by, bx = by % hr, bx % wr
        return cost, by, bx

    def _clipped(self, out: torch.Tensor, i: torch.Tensor, clipped: torch.Tensor, wsy, wsx, rect, s: int) -> None:
        """Correct out (n, ky, kx) of candidates i (n,) whose blocks are clipped by the
        output's edges (not periodic): g^2 over their own rectangle, not the full block."""
        c = clipped[i].nonzero()[:, 0]
        sub = max(1, self.chunk // (6 * self.ky * self.kx))
        for c0 in range(0, c.numel(), sub):
            cc = c[c0 : c0 + sub]
            ci = i[cc]
            cy, cx = wsy[ci], wsx[ci]  # not periodic: ey = ex = 0
            own = self._rect_sums(cy, cx, *(r[ci] for r in rect)).float()
            out[cc] += own - _windows(self.box[s], cy, cx, self.ky, self.kx)


def _resolve(
    cand: torch.Tensor, s: torch.Tensor, rank: torch.Tensor, foot: int, shape: tuple[int, int], periodic: bool
) -> torch.Tensor:
    """Which candidates (flat indices (N,), block sides s (N,), ranks (N,)) a pass takes:
    greedily by rank, each whose block overlaps no block taken before it. The candidates lie
    further apart than ``foot``, so only blocks larger than that can overlap.

    Exact greedy by rounds, as :func:`_candidates`, on the matrix of the overlaps of the
    large blocks with all others.
    """
    big = (s > foot).nonzero()[:, 0]
    if big.numel() == 0:
        return torch.ones(cand.numel(), dtype=torch.bool, device=cand.device)
    h, w = shape
    lo, hi = -(s // 2), s - 1 - s // 2
    overlap = torch.ones(big.numel(), cand.numel(), dtype=torch.bool, device=cand.device)
    for coord, n in ((cand // w, h), (cand % w, w)):
        # blocks [p + lo, p + hi] of j and i overlap where lo_j - hi_i <= p_i - p_j <= hi_j - lo_i
        d = coord[None, :] - coord[big, None]  # (large j, any i): p_i - p_j
        lower = lo[big, None] - hi[None, :]
        upper = hi[big, None] - lo[None, :]
        near = (d >= lower) & (d <= upper)
        if periodic:
            near |= ((d - n) >= lower) & ((d - n) <= upper)
            near |= ((d + n) >= lower) & ((d + n) <= upper)
        overlap &= near
    overlap[torch.arange(big.numel(), device=big.device), big] = False
    outranks = rank[big, None] > rank[None, :]  # big j outranks candidate i
    j_over_i = (overlap & outranks).to(torch.float32)
    i_over_j = (overlap & ~outranks).to(torch.float32)
    overlap = overlap.to(torch.float32)
    undecided = torch.ones(cand.numel(), device=cand.device)
    taken = torch.zeros(cand.numel(), dtype=torch.bool, device=cand.device)
    while bool(undecided.any()):
        blocked = (undecided[big] @ j_over_i) > 0  # by an undecided large block of higher rank
        blocked[big] |= (i_over_j @ undecided) > 0  # a large one by any of higher rank
        new = (undecided > 0) & ~blocked
        taken |= new
        fresh = new.to(torch.float32)
        drop = (fresh[big] @ overlap) > 0
        drop[big] |= (overlap @ fresh) > 0
        undecided = undecided * ~(new | drop)
    return taken


# ----------------------------------------------------------------------------- block copy


def block_copy(
    template: torch.Tensor,
    reference: torch.Tensor,
    *,
    block_sizes=(16, 8, 4),
    align: str = "meanstd",
    size_bias: float = 0.1,
    search_radius: int | None = None,
    periodic: bool = False,
    hole_fraction: float = 0.02,
    spill: float = 0.25,
    priority: torch.Tensor | None = None,
    chunk: int = 1 << 22,
) -> BlockCopy:
    """Build an output like ``template`` from blocks of ``reference`` (see the module doc).

    Parameters
    ----------
    template : gray (1, H, W) or (H, W), linear, finite: the target's rendered structure.
    reference : (C, H', W'), linear, finite, warped into place (any size, usually H x W).
    block_sizes : block sides to test (pixels), any order; each at most the smaller side of
        either image.
    align : how the reference's gray is aligned to the template: "meanstd", "histogram" or
        "none" (:func:`align_gray`).
    size_bias : preference for larger blocks, >= 0: the score of a size is its normalised
        SSD times (1 + size_bias)^k, k = 0 for the largest size, 1 for the next and so on;
        a smaller block must beat the next larger one by that factor to win (0: plain
        lowest error; ties always go to the larger block).
    search_radius : reference centres searched per axis around the block's own position
        (pixels, >= 0; 0: the same place only); None: the whole reference.
    periodic : both images tile: blocks and searches wrap around the edges.
    hole_fraction : once at most this fraction of the output is unfilled, the remaining
        holes are filled with the smallest blocks only (their passes hold many more blocks:
        fewer passes for the tail); 0: all sizes to the end, 1: the smallest size only.
    spill : packing of the passes, in [0, 1]: a pass's footprint is the smallest size that
        at most this share of the previous pass's blocks exceeded (0: the largest size any
        of them took). Small blocks then pack densely where they win (fewer passes); blocks
        never overlap whatever the value. Changes which candidates a pass considers, so the
        output a little, not the matching.
    priority : optional (H, W) real tensor replacing :func:`feature_priority` (higher first,
        ties in raster order).
    chunk : elements of one block of matching work (memory bound, about 4 bytes each);
        does not change the result beyond float rounding.

    Returns
    -------
    :class:`BlockCopy`: output (C, H, W), source (2, H, W) int64, block_size (H, W) int64,
    error (H, W), the aligned gray reference, counts of blocks and passes.

    Examples
    --------
    >>> ref = torch.rand(3, 20, 30, generator=torch.Generator().manual_seed(0))
    >>> res = block_copy(to_gray(ref), ref, block_sizes=(8, 4), search_radius=3)
    >>> bool((res.output == ref).all()), bool((res.source[1] == torch.arange(30)).all())
    (True, True)
    """
    tmpl = _image("template", template, gray=True)[0]
    ref = _image("reference", reference, gray=False)
    h, w = tmpl.shape
    hr, wr = ref.shape[1:]
    sizes = _block_sizes(block_sizes, (h, w), (hr, wr))
    if align not in ALIGN_METHODS:
        raise BtfInputError(f"align must be one of {', '.join(ALIGN_METHODS)}, got {align!r}")
    try:
        bias = float(size_bias)
    except (TypeError, ValueError):
        bias = math.nan
    if isinstance(size_bias, bool) or not math.isfinite(bias) or bias < 0:
        raise BtfInputError(f"size_bias must be a finite number >= 0, got {size_bias!r}")
    radius = None if search_radius is None else _int("search_radius", search_radius, 0)
    hole_fraction = _fraction("hole_fraction", hole_fraction)
    spill = _fraction("spill", spill)
    if not isinstance(periodic, bool):
        raise BtfInputError(f"periodic must be True or False, got {periodic!r}")
    chunk = _int("chunk", chunk, 1)
    if priority is None:
        prio = feature_priority(tmpl, periodic=periodic)
    else:
        prio = _image("priority", priority, gray=True)[0]
        if tuple(prio.shape) != (h, w):
            raise BtfInputError(f"priority must be ({h}, {w}) like the template, got {tuple(priority.shape)}")

    gray = align_gray(to_gray(ref), tmpl, method=align)
    mu = tmpl.double().mean().float()
    t, g = tmpl - mu, gray[0] - mu  # centred: smaller terms in the expanded SSD
    ranks = _ranks(prio)
    matcher = _Matcher(t, g, sizes, radius, periodic, chunk)
    dev = tmpl.device
    factor = torch.tensor([(1.0 + bias) ** k for k in range(len(sizes))], device=dev)[:, None]

    n_sizes = len(sizes)
    side = torch.tensor(sizes, device=dev)
    # matches are fixed by a block's centre and side: computed once, when first needed
    m_cost = torch.zeros(n_sizes, h * w, device=dev)
    m_by = torch.zeros(n_sizes, h * w, dtype=torch.long, device=dev)
    m_bx = torch.zeros_like(m_by)
    matched = torch.zeros(n_sizes, h * w, dtype=torch.bool, device=dev)
    source = torch.zeros(h * w, dtype=torch.long, device=dev)  # flat reference index
    size_map = torch.zeros(h * w, dtype=torch.long, device=dev)
    error = torch.zeros(h * w, device=dev)
    filled = torch.zeros(h * w, dtype=torch.bool, device=dev)
    blocks = passes = 0
    holes = int(hole_fraction * h * w)
    foot = 0  # index in sizes of the pass's footprint: candidates lie further apart than it
    while not bool(filled.all()):
        offer = range(n_sizes - 1 if int((~filled).sum()) <= holes else 0, n_sizes)
        foot = max(foot, offer[0])  # the last holes: the smallest blocks only
        cand = _candidates(ranks, filled.view(h, w), sizes[foot] - 1, periodic)
        # the sizes on offer not matched yet, as bits of a code per candidate
        need = ~matched[offer[0] :, cand]
        code = (need.long() << torch.arange(len(offer), device=dev)[:, None]).sum(0)
        for pattern in code.unique().tolist():
            ks = [offer[0] + k for k in range(len(offer)) if pattern >> k & 1]
            if ks:
                sel = cand[code == pattern]
                c, b_y, b_x = matcher.match(sel // w, sel % w, tuple(sizes[k] for k in ks))
                for jj, k in enumerate(ks):
                    m_cost[k, sel], m_by[k, sel], m_bx[k, sel] = c[jj], b_y[jj], b_x[jj]
                    matched[k, sel] = True
        cost = m_cost[offer[0] :, cand] * factor[: len(offer)]
        pick = cost.argmin(dim=0) + offer[0]  # the first minimum: the larger block on ties
        s = side[pick]
        # the next footprint: the smallest side that at most `spill` of the blocks exceed
        counts = torch.bincount(pick, minlength=n_sizes).tolist()
        next_foot = max(k for k in range(n_sizes) if sum(counts[:k]) <= spill * pick.numel())
        taken = _resolve(cand, s, ranks.flatten()[cand], sizes[foot], (h, w), periodic)
        cand, pick, s = cand[taken], pick[taken], s[taken]
        py, px = cand // w, cand % w
        big = int(s.max())
        off = torch.arange(big, device=dev) - big // 2  # offsets of the largest block, holding the others
        own = (off >= -(s[:, None] // 2)) & (off <= s[:, None] - 1 - s[:, None] // 2)
        axes = []
        for p, b, n, m in ((py, m_by, h, hr), (px, m_bx, w, wr)):
            q, inside = _block_index(p, big, n, periodic)
            src = b[pick, cand][:, None] + off
            axes.append((q, own & inside, src % m if periodic else src))
        (qy, my, sy), (qx, mx, sx) = axes
        q = (qy[:, :, None] * w + qx[:, None, :]).flatten()
        keep = (my[:, :, None] & mx[:, None, :]).flatten() & ~filled[q]
        q = q[keep]
        source[q] = (sy[:, :, None] * wr + sx[:, None, :]).flatten()[keep]
        size_map[q] = s[:, None].expand(-1, big * big).flatten()[keep]
        error[q] = m_cost[pick, cand][:, None].expand(-1, big * big).flatten()[keep]
        filled[q] = True
        blocks += cand.numel()
        passes += 1
        foot = next_foot
    source = torch.stack((source // wr, source % wr)).view(2, h, w)
    out = ref[:, source[0], source[1]]
    size_map, error = size_map.view(h, w), error.view(h, w)
    return BlockCopy(
        output=out, source=source, block_size=size_map, error=error, gray=gray, blocks=blocks, passes=passes
    )
