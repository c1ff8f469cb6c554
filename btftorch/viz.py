"""Pictures for people: contact sheets of sample sets and maps with their units (matplotlib, written atomically).

Every picture function returns its (closed) figure so a caller or a test can check what it shows.
"""

from __future__ import annotations

import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from .io import atomic_write, linear_to_srgb  # noqa: E402

#: The caption of every contact sheet: what its "L a/b  V c/d" labels mean.
SHEET_KEY = "key: L = light theta/phi, V = view theta/phi, in degrees"
#: Colorbar labels, one per quantity, with the unit.
HEIGHT_LABEL = "height (texels)"
WEIGHT_LABEL = "weight (0-1)"
RESIDUAL_LABEL = "|residual| (linear radiance)"
DIFFERENCE_LABEL = "|difference| (linear radiance)"
#: Resolution of every PNG: dots per inch of the figure sizes (inches) below.
_DPI = 110
#: Font size (points) of a figure's title; a truth | recovered | error comparison takes the larger.
_TITLE_SIZE = 9
_COMPARISON_TITLE_SIZE = 10


def display(image: torch.Tensor) -> torch.Tensor:
    """An image (C, H, W), linear, as sRGB (H, W, 3) in [0, 1] for showing."""
    if image.shape[0] == 1:
        image = image.expand(3, -1, -1)
    return linear_to_srgb(image[:3].clamp(0, 1)).permute(1, 2, 0)


def sheet_label(config_deg: torch.Tensor) -> str:
    """The label of one contact-sheet panel, (4,) degrees: capitals and a wide gap so light and view cannot be
    confused (read with SHEET_KEY)."""
    tl, pl, tv, pv = config_deg.tolist()
    return f"L {tl:.0f}/{pl:.0f}  V {tv:.0f}/{pv:.0f}"


def contact_sheet(
    path: str | os.PathLike,
    images: torch.Tensor,
    configs_deg: torch.Tensor,
    *,
    title: str = "",
    max_images: int = 48,
    columns: int | None = None,
) -> Figure:
    """A PNG grid of images (N, C, H, W), linear, shown sRGB-encoded, labelled with their angles (N, 4 degrees).

    At most `max_images` are shown, evenly spread over the set.
    """
    pick = _spread(images.shape[0], max_images)
    tiles = torch.stack([display(images[i]) for i in pick])
    fig, ax, canvas = _sheet(tiles, configs_deg[pick], fill=1.0, columns=columns, title=title)
    ax.imshow(canvas.numpy(), interpolation="nearest")
    return _save(fig, path)


def map_sheet(
    path: str | os.PathLike,
    maps: torch.Tensor,
    configs_deg: torch.Tensor,
    *,
    label: str,
    vmin: float,
    vmax: float,
    title: str = "",
    max_images: int = 48,
    columns: int | None = None,
) -> Figure:
    """A contact sheet of one scalar map per sample (N, H, W) on one colour scale [vmin, vmax], with one colorbar
    labelled `label` (the quantity and its unit): a gray sheet hides what white stands for."""
    pick = _spread(maps.shape[0], max_images)
    fig, ax, canvas = _sheet(
        maps[pick].float(), configs_deg[pick], fill=float("nan"), columns=columns, title=title, colorbar_in=0.8
    )
    shown = ax.imshow(canvas.numpy(), cmap="magma", vmin=vmin, vmax=vmax, interpolation="nearest")
    fig.colorbar(shown, ax=ax, label=label, shrink=0.8, fraction=0.8 / fig.get_figwidth(), pad=0.01)
    return _save(fig, path)


def _spread(count: int, most: int) -> list[int]:
    """Up to `most` indices evenly spread over `count` samples, the first and the last among them."""
    return torch.linspace(0, count - 1, min(count, most)).round().long().unique().tolist()


#: A contact sheet's panel: the band above each tile for its label, as a fraction of the tile's height, and the gap
#: between tiles, as a fraction of its width.
_LABEL_BAND = 0.16
_GAP = 0.06
#: Inches of a contact sheet's figure above and below its panels: its title, and the key as its caption.
_SHEET_MARGIN_IN = 0.3


def _sheet(
    tiles: torch.Tensor,
    configs_deg: torch.Tensor,
    *,
    fill: float,
    columns: int | None,
    title: str,
    colorbar_in: float = 0.0,
) -> tuple[Figure, Axes, torch.Tensor]:
    """A contact sheet's figure, its one axes and the canvas to show there: the tiles (N, H, W[, 3]) on a grid,
    `fill` between them, each labelled with its angles (N, 4 degrees) in a band above it; the key is the figure's
    caption. One picture and N labels draw in a fifth of the time of N axes under a layout engine.
    colorbar_in: inches of width kept for a colorbar."""
    count, height, width = tiles.shape[:3]
    columns = columns or min(8, count)
    rows = math.ceil(count / columns)
    band, gap = math.ceil(_LABEL_BAND * height), math.ceil(_GAP * width)
    canvas = torch.full((rows * (band + height), columns * (width + gap) - gap, *tiles.shape[3:]), fill)
    fig = plt.figure(figsize=(1.7 * columns + colorbar_in, 1.95 * rows + 2 * _SHEET_MARGIN_IN))
    margin = _SHEET_MARGIN_IN / fig.get_figheight()
    ax = fig.add_axes((0.01, margin, 0.98, 1 - 2 * margin))
    for k in range(count):
        row, column = divmod(k, columns)
        top, left = row * (band + height) + band, column * (width + gap)
        canvas[top : top + height, left : left + width] = tiles[k]
        ax.text(left + width / 2, top - 0.2 * band, sheet_label(configs_deg[k]), fontsize=7, ha="center", va="bottom")
    ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=_TITLE_SIZE)
    fig.supxlabel(SHEET_KEY, fontsize=7)
    return fig, ax, canvas


def energy_plot(path: str | os.PathLike, energy: list[dict]) -> Figure:
    """Energy against L-BFGS iteration (log scale), one colour per (level, stage)."""
    fig, ax = plt.subplots(figsize=(6, 3.5), layout="constrained")
    step = 0
    groups: dict = {}
    for row in energy:
        groups.setdefault((row["level"], row["stage"]), []).append((step, row["energy"]))
        step += 1
    for (level, stage), points in groups.items():
        xs, ys = zip(*points)
        ax.plot(xs, ys, marker=".", label=f"level {level}, stage {stage}")
    if any(row["energy"] > 0 for row in energy):  # an exact fit (energy 0) has nothing to log-scale
        ax.set_yscale("log")
    ax.set_xlabel("L-BFGS iteration (all stages)")
    ax.set_ylabel("energy")
    ax.legend(fontsize=7)
    return _save(fig, path)


def height_panels(path: str | os.PathLike, maps: list, titles: list[str], *, title: str = "") -> Figure:
    """Height maps (H_i, W_i) in texels side by side, each at its own size, on one gray scale with one colorbar:
    the maps are compared by their heights, so they share the scale."""
    lo = min(float(m.min()) for m in maps)
    hi = max(float(m.max()) for m in maps)
    widths = [m.shape[1] for m in maps]
    fig, axes = plt.subplots(
        1,
        len(maps),
        figsize=(3.2 * len(maps) + 0.9, 3.6),
        squeeze=False,
        gridspec_kw={"width_ratios": widths},
        layout="constrained",
    )
    for ax, m, t in zip(axes.flat, maps, titles):
        shown = ax.imshow(m.numpy(), cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
        ax.set_title(f"{t} ({m.shape[0]}x{m.shape[1]})", fontsize=8)
        ax.axis("off")
    fig.colorbar(shown, ax=list(axes.flat), label=HEIGHT_LABEL, shrink=0.8)
    return _save(fig, path, title=title)


def scene_panels(path: str | os.PathLike, rows: list, *, title: str = "") -> Figure:
    """One row per (name, geometric (C, H, W), btf (C, H, W)), linear: the two pictures sRGB-encoded, and their
    difference as a map with a colorbar, so the size of a difference can be read off, not guessed from a
    brightened image."""
    fig, axes = plt.subplots(len(rows), 3, figsize=(9.8, 3 * len(rows)), squeeze=False, layout="constrained")
    for (ax_geo, ax_btf, ax_diff), (name, geometric, btf) in zip(axes, rows):
        for ax, image, label in ((ax_geo, geometric, f"{name}: geometric"), (ax_btf, btf, f"{name}: BTF")):
            ax.imshow(display(image).numpy())
            ax.set_title(label, fontsize=9)
        difference = (geometric - btf).square().mean(0).sqrt()
        shown = ax_diff.imshow(difference.numpy(), cmap="magma", vmin=0, vmax=max(float(difference.max()), 1e-6))
        fig.colorbar(shown, ax=ax_diff, label=DIFFERENCE_LABEL, shrink=0.8)
        ax_diff.set_title(f"{name}: RMS |difference| over channels, max {float(difference.max()):.3g}", fontsize=9)
        for ax in (ax_geo, ax_btf, ax_diff):
            ax.axis("off")
    return _save(fig, path, title=title)


def _save(fig: Figure, path: str | os.PathLike, *, title: str = "", title_size: int = _TITLE_SIZE) -> Figure:
    """`fig` (titled `title` where one is given) written to `path` as a PNG, and closed."""
    if title:
        fig.suptitle(title, fontsize=title_size)
    with atomic_write(path) as tmp:
        # zlib's fastest level: a third of the time of its default, for files about 10 % larger.
        fig.savefig(tmp, dpi=_DPI, format="png", pil_kwargs={"compress_level": 1})
    plt.close(fig)
    return fig


def height_picture(
    path: str | os.PathLike, height: torch.Tensor, *, mask: torch.Tensor | None = None, title: str = "height"
) -> Figure:
    """A PNG of a height map (H, W) in texels with a colorbar; texels outside `mask` (H, W)
    bool are left blank and do not set the colour range."""
    values = _masked(height, mask)
    fig, ax = plt.subplots(figsize=(5.2, 4.4 * height.shape[0] / max(height.shape[1], 1) + 0.6), layout="constrained")
    shown = ax.imshow(values.numpy(), cmap="viridis", interpolation="nearest")
    fig.colorbar(shown, ax=ax, label=HEIGHT_LABEL)
    ax.set_title(title, fontsize=9)
    ax.axis("off")
    return _save(fig, path)


def height_error_picture(
    path: str | os.PathLike,
    recovered: torch.Tensor,
    truth: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    title: str = "",
) -> Figure:
    """A PNG of truth | recovered height (H, W) texels on one scale, and recovered - truth. A height is known only up
    to a constant, so each is shown less its mean over `mask` (H, W) bool, as the height RMSE is scored; outside
    the mask is blank."""
    truth_shown = _centred(truth, mask)
    recovered_shown = _centred(recovered, mask)
    error = recovered_shown - truth_shown
    both = torch.cat([truth_shown.flatten(), recovered_shown.flatten()])
    both = both[~both.isnan()]
    reach = max(float(error.abs().nan_to_num(0).max()), 1e-6)
    fig, axes = plt.subplots(
        1, 3, figsize=(13, 4 * truth.shape[0] / max(truth.shape[1], 1) + 0.8), layout="constrained"
    )
    for ax, values, name in ((axes[0], truth_shown, "truth"), (axes[1], recovered_shown, "recovered")):
        shown = ax.imshow(
            values.numpy(), cmap="viridis", vmin=float(both.min()), vmax=float(both.max()), interpolation="nearest"
        )
        ax.set_title(name, fontsize=9)
    fig.colorbar(shown, ax=list(axes[:2]), label="height less its mean (texels)", shrink=0.8)
    shown = axes[2].imshow(error.numpy(), cmap="RdBu_r", vmin=-reach, vmax=reach, interpolation="nearest")
    fig.colorbar(shown, ax=axes[2], label="recovered - truth (texels)", shrink=0.8)
    axes[2].set_title(f"error: RMSE {float(error.square().nanmean().sqrt()):.3g} texels", fontsize=9)
    return _save_error_panels(fig, axes, path, title)


def _masked(values: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """values (H, W) as float64 with NaN outside `mask`: matplotlib leaves NaN blank and out of the colour range."""
    out = values.detach().double().clone()
    if mask is not None:
        out[~mask] = float("nan")
    return out


def _centred(height: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """A height (H, W) less its mean over `mask`, NaN outside it."""
    values = _masked(height, mask)
    return values - values.nanmean()


def normals_picture(
    path: str | os.PathLike,
    recovered: torch.Tensor,
    truth: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    title: str = "",
) -> Figure:
    """A PNG of truth | recovered normals (3, H, W), shown as 0.5 + 0.5 n, and their angular
    error in degrees with a colorbar; outside `mask` (H, W) bool the error is blank."""
    cos = (recovered * truth).sum(0).clamp(-1, 1)
    error = _masked(torch.rad2deg(torch.acos(cos)), mask)
    fig, axes = plt.subplots(
        1, 3, figsize=(12, 4 * truth.shape[1] / max(truth.shape[2], 1) + 0.8), layout="constrained"
    )
    for ax, normals, name in ((axes[0], truth, "truth"), (axes[1], recovered, "recovered")):
        ax.imshow((0.5 + 0.5 * normals).clamp(0, 1).permute(1, 2, 0).numpy(), interpolation="nearest")
        ax.set_title(f"{name} (RGB = 0.5 + 0.5 n)", fontsize=9)
    shown = axes[2].imshow(error.numpy(), cmap="magma", vmin=0, vmax=max(10.0, float(error.nanquantile(0.95))))
    fig.colorbar(shown, ax=axes[2], label="angular error (degrees)")
    axes[2].set_title(f"error: mean {float(error.nanmean()):.2f} deg", fontsize=9)
    return _save_error_panels(fig, axes, path, title)


def _save_error_panels(fig: Figure, axes, path: str | os.PathLike, title: str) -> Figure:
    """Save a truth | recovered | error figure: its maps without axes, under a comparison's title."""
    for ax in axes:
        ax.axis("off")
    return _save(fig, path, title=title, title_size=_COMPARISON_TITLE_SIZE)
