"""Procedural materials: the synthetic ground truth of the regression tests.

Height maps follow docs/CONVENTIONS.md: float32 (H, W), one texel is one unit of
height, zero-mean (the reference plane z = 0 is the mean surface), and periodic: every map
is a sample of a function on the torus of the map size, so the map tiles seamlessly
(opposite edges continue each other, derivatives included wherever the family is smooth).
Any H and W work, not only powers of two.

``amplitude`` means the same in every family: the peak-to-peak height (max - min) of the
returned map, in texels, exactly (the map is rescaled to it). The defaults span 3..6
texels, which at 64..256 texels looks like real mesostructure; slopes stay mostly below
45 degrees except for the steep walls of stones, cracks and thread edges.

Everything is deterministic by ``seed`` (a local :class:`torch.Generator`; the global RNG
is never touched) and vectorised (loops run over a few chunks or octaves, never pixels).
Maps are made on the CPU, where the generator is, whatever torch's default device: a seed
makes the same map on every machine, and the caller moves it to its device.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Sequence

import torch

from .errors import BtfInputError

__all__ = [
    "FAMILIES",
    "ALBEDO_KINDS",
    "bumps",
    "stones",
    "stone_labels",
    "weave",
    "grooves",
    "grooves_wave_vector",
    "cracks",
    "voronoi_labels",
    "make_height",
    "albedo_uniform",
    "albedo_per_feature",
    "albedo_from_height",
    "make_albedo",
    "add_noise",
]

_F64 = torch.float64
_ALBEDO_MIN = 1e-3  # albedo values lie in [_ALBEDO_MIN, 1], inside (0, 1]
#: A map whose peak-to-peak height or standard deviation is at most this is flat (float64
#: rounding of a constant): it is not rescaled, which would blow its rounding up.
_FLAT = 1e-12
#: Elements (rows x W x 25 neighbouring seeds) of one chunk of the Voronoi search: bounds its
#: temporaries to some tens of MB.
_VORONOI_CHUNK = 1 << 21


# ----------------------------------------------------------------------------- helpers


def _size(size) -> tuple[int, int]:
    """(H, W) from an int or a pair; BtfInputError when not positive integers."""
    if isinstance(size, bool):
        raise BtfInputError(f"size must be an int or (H, W), got {size!r}")
    if isinstance(size, int):
        h = w = size
    else:
        try:
            h, w = (int(s) for s in size)
        except (TypeError, ValueError):
            raise BtfInputError(f"size must be an int or (H, W), got {size!r}") from None
        if tuple(size) != (h, w):
            raise BtfInputError(f"size must be whole numbers, got {size!r}")
    if h < 1 or w < 1:
        raise BtfInputError(f"size must be positive, got {(h, w)}")
    return h, w


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise BtfInputError(f"{name} must be a positive number of texels, got {value!r}")
    return value


def _non_negative(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise BtfInputError(f"{name} must be >= 0, got {value!r}")
    return value


def _fraction(name: str, value: float) -> float:
    value = float(value)
    if not (0.0 < value <= 1.0):
        raise BtfInputError(f"{name} must lie in (0, 1], got {value!r}")
    return value


def _generator(seed: int) -> torch.Generator:
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise BtfInputError(f"seed must be an int, got {seed!r}")
    return torch.Generator().manual_seed(seed)


def _finish(h: torch.Tensor, amplitude: float) -> torch.Tensor:
    """Zero-mean float32 map with peak-to-peak ``amplitude`` (a flat map stays flat)."""
    h = h.to(_F64)
    h = h - h.mean()
    ptp = float(h.max() - h.min())
    if ptp > _FLAT:
        h = h * (amplitude / ptp)
    else:
        h = torch.zeros_like(h)
    h = h.to(torch.float32)
    return h - h.mean()


def _smooth_noise(shape: tuple[int, int], gen: torch.Generator, sigma: float) -> torch.Tensor:
    """Periodic Gaussian noise, float64, zero-mean, unit std: white noise filtered in the
    Fourier domain by a Gaussian of spatial standard deviation ``sigma`` texels."""
    h, w = shape
    white = torch.randn((h, w), generator=gen, dtype=_F64)
    fy = torch.fft.fftfreq(h, dtype=_F64)[:, None]
    fx = torch.fft.rfftfreq(w, dtype=_F64)[None, :]
    filt = torch.exp(-2.0 * math.pi**2 * sigma**2 * (fy**2 + fx**2))
    filt[0, 0] = 0.0  # no DC: zero-mean
    out = torch.fft.irfft2(torch.fft.rfft2(white) * filt, s=(h, w))
    std = out.std() if out.numel() > 1 else out.new_tensor(0.0)
    return out / std if float(std) > _FLAT else torch.zeros_like(out)


def _smoothstep(t: torch.Tensor) -> torch.Tensor:
    t = t.clamp(0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _voronoi(
    shape: tuple[int, int],
    cell_size: float,
    gen: torch.Generator,
    *,
    jitter: float,
    warp: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Periodic Voronoi of a jittered grid of seeds on the torus of ``shape``.

    The grid has round(H / cell_size) x round(W / cell_size) cells (at least one), so the
    cells tile the map exactly. Returns (labels (H, W) int64 in [0, n_cells), distance
    (H, W) float64 to the nearest cell border in texels, n_cells). Border distances are
    exact (distance to the bisector of the nearest and each neighbouring seed) up to half a
    cell; farther inside they may be over-estimated, which no family here relies on.
    ``warp`` (2, H, W), a periodic displacement of the sample points, bends the borders.
    """
    h, w = shape
    ny, nx = max(1, round(h / cell_size)), max(1, round(w / cell_size))
    ch, cw = h / ny, w / nx
    u = torch.rand((2, ny, nx), generator=gen, dtype=_F64)
    jy = 0.5 + jitter * (u[0] - 0.5)
    jx = 0.5 + jitter * (u[1] - 0.5)
    # Per grid cell, its 5 x 5 neighbouring seeds relative to the cell's corner (a seed of
    # an offset ±3 cell is never nearer than one at ±2 for border distances < half a cell).
    off = torch.arange(-2, 3)
    cj = torch.arange(ny)[:, None, None, None] + off[None, None, :, None]  # (ny, 1, 5, 1)
    ci = torch.arange(nx)[None, :, None, None] + off[None, None, None, :]  # (1, nx, 1, 5)
    mj, mi = cj % ny, ci % nx
    # float32 from here: positions are small multiples of the cell size (errors ~1e-4 texel)
    f32 = torch.float32
    rel_y = ((off[:, None] + jy[mj, mi]) * ch).reshape(ny, nx, 25).to(f32)
    rel_x = ((off[None, :] + jx[mj, mi]) * cw).reshape(ny, nx, 25).to(f32)
    lab_t = (mj * nx + mi).expand(ny, nx, 5, 5).reshape(ny, nx, 25)
    labels = torch.empty((h, w), dtype=torch.int64)
    border = torch.empty((h, w), dtype=_F64)
    rows_per_chunk = max(1, _VORONOI_CHUNK // (25 * w))
    xs = torch.arange(w, dtype=_F64)
    for r0 in range(0, h, rows_per_chunk):  # chunks bound memory; not a loop over pixels
        r1 = min(h, r0 + rows_per_chunk)
        y = torch.arange(r0, r1, dtype=_F64)[:, None].expand(r1 - r0, w)
        x = xs[None, :].expand(r1 - r0, w)
        if warp is not None:
            y = y + warp[0, r0:r1]
            x = x + warp[1, r0:r1]
        iy = torch.floor(y / ch)
        ix = torch.floor(x / cw)
        cell = (iy.long() % ny) * nx + ix.long() % nx
        dy = rel_y.reshape(-1, 25)[cell] + (iy * ch - y).to(f32)[..., None]  # (r, w, 25)
        dx = rel_x.reshape(-1, 25)[cell] + (ix * cw - x).to(f32)[..., None]
        d2 = dy * dy + dx * dx
        d1sq, i1 = d2.min(dim=-1, keepdim=True)
        dy1, dx1 = dy.gather(-1, i1), dx.gather(-1, i1)
        sep = torch.sqrt((dy - dy1) ** 2 + (dx - dx1) ** 2)
        bis = (d2 - d1sq) / (2.0 * sep.clamp_min(1e-12))
        bis = bis.masked_fill(sep <= 1e-9, math.inf)
        labels[r0:r1] = lab_t.reshape(-1, 25)[cell].gather(-1, i1)[..., 0]
        border[r0:r1] = bis.amin(dim=-1)
    return labels, border, ny * nx


def voronoi_labels(size, *, seed: int, cell_size: float = 32.0, jitter: float = 0.8) -> torch.Tensor:
    """Labels (H, W) int64 of a periodic Voronoi of jittered grid cells of about
    ``cell_size`` texels; the labels wrap around the map edges like the map does."""
    shape = _size(size)
    labels, _, _ = _voronoi(shape, _positive("cell_size", cell_size), _generator(seed), jitter=jitter)
    return labels


# ----------------------------------------------------------------------------- heights


def bumps(size, *, seed: int, amplitude: float = 6.0, feature_size: float = 16.0) -> torch.Tensor:
    """Smooth random bumps: band-limited periodic Gaussian noise (FFT filtering).

    amplitude: peak-to-peak height in texels (default 6; slopes mostly 5..25 degrees).
    feature_size: typical bump diameter (peak to neighbouring valley and back) in texels;
    the white noise is filtered by a Gaussian of standard deviation feature_size / 4.
    Periodic with all derivatives (the filter acts on the torus).
    """
    shape = _size(size)
    amplitude = _positive("amplitude", amplitude)
    feature_size = _positive("feature_size", feature_size)
    gen = _generator(seed)
    return _finish(_smooth_noise(shape, gen, feature_size / 4.0), amplitude)


def _stones_height(
    shape, gen, *, cell_size, wall_width, gap_width, jitter, height_spread, roughness
) -> tuple[torch.Tensor, torch.Tensor]:
    labels, border, n = _voronoi(shape, cell_size, gen, jitter=jitter)
    # Wall: from the middle of the mortar gap, flat for gap/2, then a smoothstep rise of
    # width wall_width (max slope 1.5 x rise / wall_width), then a gentle dome that
    # saturates over about a third of the cell so the tops are flat-ish.
    t = (border - 0.5 * gap_width) / wall_width
    wall = _smoothstep(t)
    q = ((border - 0.5 * gap_width - wall_width) / (0.3 * cell_size)).clamp(0.0, 1.0)
    dome = 1.0 - (1.0 - q) ** 2
    per_stone = 1.0 - height_spread * torch.rand(n, generator=gen, dtype=_F64)
    h = per_stone[labels] * wall * (0.8 + 0.2 * dome)
    if roughness > 0:
        h = h + roughness * wall * _smooth_noise(shape, gen, 1.0)
    return h, labels


def stones(
    size,
    *,
    seed: int,
    amplitude: float = 4.0,
    cell_size: float = 32.0,
    wall_width: float = 2.5,
    gap_width: float = 2.0,
    jitter: float = 0.8,
    height_spread: float = 0.25,
    roughness: float = 0.03,
    return_labels: bool = False,
):
    """Raised stones with steep walls and mortar gaps between them.

    Cells are a periodic Voronoi of a jittered grid (wrap-around distances) with
    round(H / cell_size) x round(W / cell_size) stones. Height as a function of the
    distance d to the cell border: mortar floor for d < gap_width / 2, a smoothstep wall of
    width ``wall_width`` texels, then a flat-ish dome; each stone gets a random height
    factor in [1 - height_spread, 1] and a little fine roughness on its top.

    amplitude: peak-to-peak height in texels (mortar floor to top of the highest stone;
    default 4, so walls rise about 3..4 texels over 2.5 texels, up to about 65 degrees).
    return_labels: also return the per-pixel stone labels (H, W) int64 (the nearest stone;
    mortar pixels belong to a neighbouring stone), as (height, labels).
    """
    shape = _size(size)
    amplitude = _positive("amplitude", amplitude)
    h, labels = _stones_height(
        shape,
        _generator(seed),
        cell_size=_positive("cell_size", cell_size),
        wall_width=_positive("wall_width", wall_width),
        gap_width=_non_negative("gap_width", gap_width),
        jitter=_fraction("jitter", jitter),
        height_spread=_non_negative("height_spread", height_spread),
        roughness=_non_negative("roughness", roughness),
    )
    h = _finish(h, amplitude)
    return (h, labels) if return_labels else h


def stone_labels(size, *, seed: int, cell_size: float = 32.0, jitter: float = 0.8) -> torch.Tensor:
    """The stone labels (H, W) int64 of ``stones`` with the same size, seed, cell_size and
    jitter (they do not depend on the other parameters)."""
    return voronoi_labels(size, seed=seed, cell_size=cell_size, jitter=jitter)


def _weave_counts(size: int, period: float) -> int:
    """Even number of threads across a side nearest to size / period (at least 2)."""
    return max(2, 2 * round(size / (2.0 * period)))


def weave(
    size,
    *,
    seed: int,
    amplitude: float = 3.0,
    period: float = 16.0,
    thread_fraction: float = 0.8,
    variation: float = 0.08,
) -> torch.Tensor:
    """A plain weave: warp threads run along y, weft threads along x, alternately over
    and under.

    period: thread pitch in texels. Plain weave repeats every two threads, so the number of
    threads across each side is the nearest even integer to size / period (at least 2) and
    the pitch actually used is size / that number (per axis; it need not be a whole number
    of texels). The map then tiles exactly.
    thread_fraction: thread width over pitch; the rest is the gap between threads.
    variation: relative random variation of each thread's thickness and a faint slanted
    fibre texture (what the seed changes).
    amplitude: peak-to-peak height in texels (default 3).
    Thread undulation is smooth (a cosine along the thread); thread edges are steep
    (round cross-sections).
    """
    h_, w_ = shape = _size(size)
    amplitude = _positive("amplitude", amplitude)
    period = _positive("period", period)
    frac = _fraction("thread_fraction", thread_fraction)
    variation = _non_negative("variation", variation)
    gen = _generator(seed)
    ny, nx = _weave_counts(h_, period), _weave_counts(w_, period)
    # Thread coordinates at texel centres, u = (c + 1/2) nx / W, split exactly in integers
    # into thread index and position so that the pattern repeats bit for bit.
    num_v = (2 * torch.arange(h_)[:, None] + 1) * ny
    num_u = (2 * torch.arange(w_)[None, :] + 1) * nx
    iv, iu = num_v // (2 * h_), num_u // (2 * w_)
    b = (num_v % (2 * h_)).to(_F64) / (2 * h_) - 0.5  # across-thread positions in [-0.5, 0.5)
    a = (num_u % (2 * w_)).to(_F64) / (2 * w_) - 0.5
    v, u = iv + 0.5 + b, iu + 0.5 + a
    sign_u = 1.0 - 2.0 * (iu % 2).to(_F64)  # (-1)^i
    sign_v = 1.0 - 2.0 * (iv % 2).to(_F64)
    thick_u = 1.0 + variation * (2 * torch.rand(nx, generator=gen, dtype=_F64) - 1)
    thick_v = 1.0 + variation * (2 * torch.rand(ny, generator=gen, dtype=_F64) - 1)
    phase = 2 * math.pi * torch.rand(2, generator=gen, dtype=_F64)
    und, cross = 0.6, 0.4  # undulation and cross-section heights (relative)
    # warp i is over weft j where (i + j) is even: cos(pi (v - 0.5)) = (-1)^j at v = j + .5
    warp_z = und * sign_u * torch.cos(math.pi * (v - 0.5))
    weft_z = -und * sign_v * torch.cos(math.pi * (u - 0.5))
    pa = torch.sqrt((1.0 - (2.0 * a / frac) ** 2).clamp_min(0.0))
    pb = torch.sqrt((1.0 - (2.0 * b / frac) ** 2).clamp_min(0.0))
    # faint fibres twisted across each thread (an integer number per thread: periodic)
    fib_u = 1.0 + variation * torch.cos(2 * math.pi * (3 * v + 2 * a) + phase[0])
    fib_v = 1.0 + variation * torch.cos(2 * math.pi * (3 * u + 2 * b) + phase[1])
    warp = warp_z + cross * thick_u[iu] * pa * fib_u
    weft = weft_z + cross * thick_v[iv] * pb * fib_v
    floor = -(und + 0.25 * cross)
    warp = torch.where(2.0 * a.abs() < frac, warp, torch.full_like(warp, -math.inf))
    weft = torch.where(2.0 * b.abs() < frac, weft, torch.full_like(weft, -math.inf))
    hgt = torch.maximum(torch.maximum(warp, weft), torch.full_like(warp, floor))
    return _finish(hgt.expand(shape), amplitude)


def grooves_wave_vector(size, *, period: float, angle_deg: float = 0.0) -> tuple[int, int, float, float]:
    """The wave vector that ``grooves`` uses: (mx, my, period, angle_deg) actually used.

    A periodic map can only hold grooves whose wave vector is a whole number of cycles per
    tile on each axis: mx = round(W cos(angle) / period) cycles across the width and
    my = round(H sin(angle) / period) across the height (y up; at least one cycle). The
    direction and period actually used are those of (mx / W, my / H); they come closer to
    the request the larger the map is compared to the period.
    """
    h, w = _size(size)
    period = _positive("period", period)
    ang = math.radians(float(angle_deg))
    mx = round(w * math.cos(ang) / period)
    my = round(h * math.sin(ang) / period)
    if mx == 0 and my == 0:
        if abs(math.cos(ang)) * w >= abs(math.sin(ang)) * h:
            mx = 1 if math.cos(ang) >= 0 else -1
        else:
            my = 1 if math.sin(ang) >= 0 else -1
    fx, fy = mx / w, my / h
    return mx, my, 1.0 / math.hypot(fx, fy), math.degrees(math.atan2(fy, fx))


def grooves(
    size,
    *,
    seed: int,
    amplitude: float = 3.0,
    period: float = 16.0,
    angle_deg: float = 0.0,
    groove_width: float | None = None,
    depth_spread: float = 0.2,
    roughness: float = 0.03,
) -> torch.Tensor:
    """Parallel grooves (anisotropic), one every ``period`` texels.

    angle_deg: direction ACROSS the grooves (the wave vector), in degrees from +x (image
    right) toward +y (image up), as phi in the conventions: at 0 the grooves run along
    the columns (image up-down) and the height varies along x. To tile, the wave vector
    must be a whole number of cycles per tile on each axis, so the angle and period are
    rounded to the nearest such (see :func:`grooves_wave_vector`, which says what is used).
    groove_width: width of each groove in texels (default period / 2); the rest is flat
    land. The cross-section is a cos^2 valley (smooth where it meets the land).
    depth_spread: random relative depth variation from groove to groove and slowly along
    each groove; roughness: fine isotropic roughness relative to the depth.
    amplitude: peak-to-peak height in texels (default 3).
    """
    h_, w_ = shape = _size(size)
    amplitude = _positive("amplitude", amplitude)
    mx, my, per, _ = grooves_wave_vector(shape, period=period, angle_deg=angle_deg)
    gw = per / 2.0 if groove_width is None else _positive("groove_width", groove_width)
    gw = min(gw, per)
    depth_spread = _non_negative("depth_spread", depth_spread)
    roughness = _non_negative("roughness", roughness)
    gen = _generator(seed)
    # Phase in cycles, mx c / W - my r / H (y = -row), as an exact fraction over 2 H W:
    # groove k is centred on phase k + 1/2, so the pattern repeats bit for bit.
    r = torch.arange(h_)[:, None]
    c = torch.arange(w_)[None, :]
    den = 2 * h_ * w_
    num = 2 * (mx * c * h_ - my * r * w_) + h_ * w_
    k = torch.div(num, den, rounding_mode="floor")
    s = ((num - k * den).to(_F64) / den - 0.5) * per  # signed distance across the groove
    profile = torch.where(s.abs() < gw / 2, torch.cos(math.pi * s / gw) ** 2, torch.zeros_like(s))
    n_grooves = math.gcd(abs(mx), abs(my))  # distinct grooves on the torus
    per_groove = 1.0 - depth_spread * torch.rand(n_grooves, generator=gen, dtype=_F64)
    along = 1.0 + 0.5 * depth_spread * _smooth_noise(shape, gen, 2.0 * per)
    hgt = -per_groove[k % n_grooves] * along * profile
    if roughness > 0:
        hgt = hgt + roughness * _smooth_noise(shape, gen, 1.0)
    return _finish(hgt, amplitude)


def cracks(
    size,
    *,
    seed: int,
    amplitude: float = 4.0,
    cell_size: float = 40.0,
    crack_width: float = 3.0,
    bend: float = 0.12,
    roughness: float = 0.04,
    return_labels: bool = False,
):
    """A mostly flat surface with narrow, deep cracks along the borders of periodic
    Voronoi cells, plus a little fine roughness.

    crack_width: width of a crack at the top in texels; its cross-section is
    (1 - d / (crack_width / 2))^2 of the distance d to the border (deepest on the border,
    smooth where it meets the flat). The depth varies slowly along the cracks.
    bend: the borders are bent by a periodic smooth displacement of bend x cell_size
    texels (standard deviation), so cracks are not straight.
    roughness: fine roughness relative to the crack depth.
    amplitude: peak-to-peak height in texels (default 4; cracks are steep).
    return_labels: also return the per-pixel cell labels, as (height, labels).
    """
    shape = _size(size)
    amplitude = _positive("amplitude", amplitude)
    cell_size = _positive("cell_size", cell_size)
    crack_width = _positive("crack_width", crack_width)
    bend = _non_negative("bend", bend)
    roughness = _non_negative("roughness", roughness)
    gen = _generator(seed)
    warp = torch.stack([_smooth_noise(shape, gen, cell_size / 3.0), _smooth_noise(shape, gen, cell_size / 3.0)]) * (
        bend * cell_size
    )
    labels, border, _ = _voronoi(shape, cell_size, gen, jitter=0.9, warp=warp)
    depth = 1.0 + 0.25 * _smooth_noise(shape, gen, cell_size / 4.0).clamp(-2.0, 2.0)
    t = (1.0 - border / (0.5 * crack_width)).clamp_min(0.0)
    hgt = -depth * t * t
    if roughness > 0:
        hgt = hgt + roughness * _smooth_noise(shape, gen, 1.0)
    hgt = _finish(hgt, amplitude)
    return (hgt, labels) if return_labels else hgt


#: Height families by name.
FAMILIES: dict[str, Callable[..., torch.Tensor]] = {
    "bumps": bumps,
    "stones": stones,
    "weave": weave,
    "grooves": grooves,
    "cracks": cracks,
}


def _check_params(func: Callable, params: dict, what: str) -> None:
    allowed = [
        p.name
        for p in inspect.signature(func).parameters.values()
        if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name != "seed"
    ]
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise BtfInputError(
            f"unknown parameter(s) {', '.join(map(repr, unknown))} for {what}; known: {', '.join(allowed)}"
        )


def make_height(family: str, size, *, seed: int, **params):
    """The height map of ``family`` (one of FAMILIES) of ``size`` (int or (H, W)).

    ``params`` go to the generator; an unknown family or parameter raises BtfInputError.
    """
    func = FAMILIES.get(family) if isinstance(family, str) else None
    if func is None:
        raise BtfInputError(f"unknown height family {family!r}; known families: {', '.join(FAMILIES)}")
    _check_params(func, params, f"height family {family!r}")
    with torch.device("cpu"):
        return func(size, seed=seed, **params)


# ----------------------------------------------------------------------------- albedo


def _color(name: str, color: Sequence[float]) -> torch.Tensor:
    try:
        t = torch.as_tensor([float(c) for c in color], dtype=_F64)
    except (TypeError, ValueError):
        raise BtfInputError(f"{name} must be three numbers (r, g, b), got {color!r}") from None
    if t.shape != (3,) or not bool(((t > 0) & (t <= 1)).all()):
        raise BtfInputError(f"{name} must be three numbers in (0, 1], got {color!r}")
    return t


def _clamp_albedo(a: torch.Tensor) -> torch.Tensor:
    return a.clamp(_ALBEDO_MIN, 1.0).to(torch.float32)


def albedo_uniform(size, *, color: Sequence[float] = (0.6, 0.5, 0.4)) -> torch.Tensor:
    """A uniform albedo map (3, H, W) float32 of linear RGB ``color`` (each in (0, 1])."""
    h, w = _size(size)
    return _color("color", color).to(torch.float32)[:, None, None].expand(3, h, w).clone()


def albedo_per_feature(
    labels: torch.Tensor,
    *,
    seed: int,
    base: Sequence[float] = (0.6, 0.5, 0.4),
    spread: float = 0.15,
    noise: float = 0.02,
) -> torch.Tensor:
    """A random colour per label plus small texel noise; (3, H, W) float32 in (0, 1].

    labels: int (H, W) tensor (any values, e.g. stone labels). Each label's colour is
    base x (1 + spread x (z + 0.3 z_rgb)) with z a shared brightness and z_rgb a small
    per-channel tint, both standard normal; each texel is then multiplied by
    (1 + noise x standard normal). Values are clamped to [0.001, 1].
    """
    if not isinstance(labels, torch.Tensor) or labels.ndim != 2 or labels.is_floating_point():
        raise BtfInputError("labels must be an integer tensor (H, W)")
    base_t = _color("base", base)
    spread = _non_negative("spread", spread)
    noise = _non_negative("noise", noise)
    gen = _generator(seed)
    uniq, inv = torch.unique(labels, return_inverse=True)
    n = uniq.numel()
    z = torch.randn((n, 1), generator=gen, dtype=_F64) + 0.3 * torch.randn((n, 3), generator=gen, dtype=_F64)
    colors = base_t[None, :] * (1.0 + spread * z)  # (n, 3)
    a = colors[inv].permute(2, 0, 1)  # (3, H, W)
    a = a * (1.0 + noise * torch.randn(a.shape, generator=gen, dtype=_F64))
    return _clamp_albedo(a)


def albedo_from_height(
    height: torch.Tensor,
    *,
    low: Sequence[float] = (0.25, 0.2, 0.15),
    high: Sequence[float] = (0.8, 0.75, 0.7),
) -> torch.Tensor:
    """Albedo correlated with height (dirt in the valleys); (3, H, W) float32 in (0, 1].

    The height is normalised to t in [0, 1] by its min and max, and the albedo is
    low + (high - low) x smoothstep(t): ``low`` in the deepest valley, ``high`` on the
    highest peak. A flat map gets the midpoint.
    """
    if not isinstance(height, torch.Tensor) or height.ndim != 2:
        raise BtfInputError("height must be a tensor (H, W)")
    lo, hi = _color("low", low), _color("high", high)
    hgt = height.to(_F64)
    ptp = float(hgt.max() - hgt.min())
    t = (hgt - hgt.min()) / ptp if ptp > _FLAT else torch.full_like(hgt, 0.5)
    s = _smoothstep(t)
    return _clamp_albedo(lo[:, None, None] + (hi - lo)[:, None, None] * s[None])


ALBEDO_KINDS = ("uniform", "per_feature", "height")


def make_albedo(kind: str, height: torch.Tensor, *, seed: int, labels=None, **params) -> torch.Tensor:
    """Albedo (3, H, W) for a height map: "uniform" | "per_feature" | "height".

    per_feature uses ``labels`` when given, otherwise a periodic Voronoi of the map size
    (``cell_size`` in params, default 32 texels, seeded by ``seed``). ``params`` go to the
    albedo function; an unknown kind or parameter raises BtfInputError.
    """
    if not isinstance(height, torch.Tensor) or height.ndim != 2:
        raise BtfInputError("height must be a tensor (H, W)")
    with torch.device("cpu"):
        return _make_albedo(kind, height.cpu(), seed=seed, labels=labels, **params)


def _make_albedo(kind: str, height: torch.Tensor, *, seed: int, labels=None, **params) -> torch.Tensor:
    if kind == "uniform":
        _check_params(albedo_uniform, params, "albedo kind 'uniform'")
        return albedo_uniform(tuple(height.shape), **params)
    if kind == "per_feature":
        cell_size = params.pop("cell_size", 32.0)
        _check_params(albedo_per_feature, params, "albedo kind 'per_feature' (and cell_size)")
        if labels is None:
            labels = voronoi_labels(tuple(height.shape), seed=seed, cell_size=cell_size)
        elif tuple(labels.shape) != tuple(height.shape):
            raise BtfInputError(f"labels shape {tuple(labels.shape)} differs from height shape {tuple(height.shape)}")
        return albedo_per_feature(labels, seed=seed, **params)
    if kind == "height":
        _check_params(albedo_from_height, params, "albedo kind 'height'")
        return albedo_from_height(height, **params)
    raise BtfInputError(f"unknown albedo kind {kind!r}; known kinds: {', '.join(ALBEDO_KINDS)}")


# ----------------------------------------------------------------------------- noise


def add_noise(images: torch.Tensor, *, sigma: float, seed: int) -> torch.Tensor:
    """``images`` (N, C, H, W) plus Gaussian noise of standard deviation ``sigma`` (linear
    units, 1.0 = white), clamped at 0 from below; same dtype, a new tensor."""
    if not isinstance(images, torch.Tensor) or images.ndim != 4:
        raise BtfInputError("images must be a tensor (N, C, H, W)")
    sigma = _non_negative("sigma", sigma)
    gen = _generator(seed)
    noise = torch.randn(images.shape, generator=gen, dtype=torch.float32, device=gen.device)
    out = images + (sigma * noise).to(device=images.device, dtype=images.dtype)
    return out.clamp_min(0.0)
