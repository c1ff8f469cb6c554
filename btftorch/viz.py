"""Pictures for people: contact sheets of sample sets (matplotlib, written atomically)."""

from __future__ import annotations

import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from .io import atomic_write, linear_to_srgb  # noqa: E402


def display(image: torch.Tensor) -> torch.Tensor:
    """An image (C, H, W), linear, as sRGB (H, W, 3) in [0, 1] for showing."""
    if image.shape[0] == 1:
        image = image.expand(3, -1, -1)
    return linear_to_srgb(image[:3].clamp(0, 1)).permute(1, 2, 0)


def contact_sheet(
    path: str | os.PathLike,
    images: torch.Tensor,
    configs_deg: torch.Tensor,
    *,
    title: str = "",
    max_images: int = 48,
    columns: int | None = None,
) -> None:
    """A PNG grid of images (N, C, H, W) labelled with their angles (N, 4 degrees).

    At most `max_images` are shown, evenly spread over the set.
    """
    n = images.shape[0]
    pick = torch.linspace(0, n - 1, min(n, max_images)).round().long().unique()
    columns = columns or min(8, len(pick))
    rows = math.ceil(len(pick) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(1.7 * columns, 1.95 * rows + 0.4), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, i in zip(axes.flat, pick.tolist()):
        tl, pl, tv, pv = configs_deg[i].tolist()
        ax.imshow(display(images[i]).numpy(), interpolation="nearest")
        ax.set_title(f"l {tl:.0f}/{pl:.0f}  v {tv:.0f}/{pv:.0f}", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    _save(fig, path)


def energy_plot(path: str | os.PathLike, energy: list[dict]) -> None:
    """Energy against L-BFGS iteration (log scale), one colour per (level, stage)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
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
    _save(fig, path)


def height_panels(path: str | os.PathLike, maps: list, titles: list[str], *, title: str = "") -> None:
    """Height maps (H_i, W_i) side by side at one scale (shared gray range), each at its own size."""
    lo = min(float(m.min()) for m in maps)
    hi = max(float(m.max()) for m in maps)
    widths = [m.shape[1] for m in maps]
    fig, axes = plt.subplots(
        1, len(maps), figsize=(3.2 * len(maps), 3.6), squeeze=False, gridspec_kw={"width_ratios": widths}
    )
    for ax, m, t in zip(axes.flat, maps, titles):
        ax.imshow(m.numpy(), cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
        ax.set_title(f"{t} ({m.shape[0]}x{m.shape[1]})", fontsize=8)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    _save(fig, path)


def scene_panels(path: str | os.PathLike, rows: list, *, title: str = "") -> None:
    """One row per (name, geometric (C, H, W), btf (C, H, W)): the two pictures and 4 x their
    absolute difference, sRGB-encoded."""
    fig, axes = plt.subplots(len(rows), 3, figsize=(9, 3 * len(rows)), squeeze=False)
    for ax_row, (name, geometric, btf) in zip(axes, rows):
        for ax, image, label in zip(
            ax_row,
            (geometric, btf, (geometric - btf).abs() * 4),
            (f"{name}: geometric", f"{name}: BTF", "|difference| x 4"),
        ):
            ax.imshow(display(image).numpy())
            ax.set_title(label, fontsize=9)
            ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def _save(fig, path: str | os.PathLike) -> None:
    fig.tight_layout()
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def height_picture(
    path: str | os.PathLike, height: torch.Tensor, *, mask: torch.Tensor | None = None, title: str = "height"
) -> None:
    """A PNG of a height map (H, W) in texels with a colorbar; texels outside `mask` (H, W)
    bool are left blank and do not set the colour range."""
    values = height.detach().double().clone()
    if mask is not None:
        values[~mask] = float("nan")
    fig, ax = plt.subplots(figsize=(5.2, 4.4 * height.shape[0] / max(height.shape[1], 1) + 0.6))
    shown = ax.imshow(values.numpy(), cmap="viridis", interpolation="nearest")
    fig.colorbar(shown, ax=ax, label="height (texels)")
    ax.set_title(title, fontsize=9)
    ax.axis("off")
    _save(fig, path)


def normals_picture(
    path: str | os.PathLike,
    recovered: torch.Tensor,
    truth: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    title: str = "",
) -> None:
    """A PNG of truth | recovered normals (3, H, W), shown as 0.5 + 0.5 n, and their angular
    error in degrees with a colorbar; outside `mask` (H, W) bool the error is blank."""
    cos = (recovered * truth).sum(0).clamp(-1, 1)
    error = torch.rad2deg(torch.acos(cos)).double()
    if mask is not None:
        error[~mask] = float("nan")
    fig, axes = plt.subplots(1, 3, figsize=(12, 4 * truth.shape[1] / max(truth.shape[2], 1) + 0.8))
    for ax, normals, name in ((axes[0], truth, "truth"), (axes[1], recovered, "recovered")):
        ax.imshow((0.5 + 0.5 * normals).clamp(0, 1).permute(1, 2, 0).numpy(), interpolation="nearest")
        ax.set_title(name, fontsize=9)
    shown = axes[2].imshow(error.numpy(), cmap="magma", vmin=0, vmax=max(10.0, float(error.nanquantile(0.95))))
    fig.colorbar(shown, ax=axes[2], label="angular error (deg)")
    axes[2].set_title(f"error: mean {float(error.nanmean()):.2f} deg", fontsize=9)
    for ax in axes:
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    _save(fig, path)
