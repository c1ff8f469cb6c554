"""The charts and thumbnails of btftorch-report, as PNG bytes (matplotlib, Pillow): time
against accuracy with its Pareto fronts, the presets, the stability sweeps, stage-time shares."""

from __future__ import annotations

import io
import math
from pathlib import Path

from .report_jobs import STABILITY_FIGURES, STABILITY_KEYS, STAGE_ORDER, preset_jobs

STAGE_COLORS = {
    "dataset": "#8da0cb",
    "hfs": "#66c2a5",
    "heightsynth": "#e5c494",
    "btfsynth": "#fc8d62",
    "scene": "#a6d854",
}
PRESET_COLORS = {"fast": "#1b9e77", "balanced": "#7570b3", "best": "#d95f02", "none": "#666666"}
#: The colour of a preset not in PRESET_COLORS (a user's own).
OTHER_PRESET_COLOR = "#e7298a"
#: Job names are written beside the front's points only up to this many jobs in a panel (more overlap).
_ANNOTATE_MAX_JOBS = 12
#: A time axis is logarithmic when its slowest job is this many times its fastest.
_LOG_TIME_SPAN = 10


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend, imported when a chart is drawn (seconds)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt  # noqa: PLC0415

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def job_label(job: dict, width: int = 48) -> str:
    text = f"{job['name']}: {job['entry'] if job['entry'] != '-' else job['family']} [{job['preset']}]"
    if job["settings"]:
        text += " " + job["settings"]
    return text if len(text) <= width else text[: width - 1] + "\u2026"


def pareto_chart(jobs: list[dict], title: str) -> bytes | None:
    """Time against BTF PSNR, all jobs then per family; each entry's jobs joined and its Pareto
    front circled (job["pareto"]); None when no job has a PSNR."""
    plt = _pyplot()
    scored = [j for j in jobs if "btf_psnr_db" in j["figures"] and "time_total_s" in j["figures"]]
    if not scored:
        return None
    families = sorted({j["family"] for j in scored})
    groups = [("all jobs", scored)] + (
        [(f, [j for j in scored if j["family"] == f]) for f in families] if len(families) > 1 else []
    )
    cols = min(3, len(groups))
    rows = math.ceil(len(groups) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.0 * rows), squeeze=False)
    for ax, (name, group) in zip(axes.flat, groups):
        pts = [(j["figures"]["time_total_s"], j["figures"]["btf_psnr_db"]) for j in group]
        for entry in sorted({j["entry"] for j in group}):
            # one entry's jobs joined from fastest to slowest (the same data: comparable PSNR)
            line = sorted(p for p, j in zip(pts, group) if j["entry"] == entry)
            ax.plot(*zip(*line), color="#cccccc", lw=0.8, zorder=1)
        for preset in sorted({j["preset"] for j in group}):
            idx = [i for i, j in enumerate(group) if j["preset"] == preset]
            ax.scatter(
                [pts[i][0] for i in idx],
                [pts[i][1] for i in idx],
                s=28,
                color=PRESET_COLORS.get(preset, OTHER_PRESET_COLOR),
                label=f"preset {preset}",
                zorder=3,
            )
        front = [i for i, j in enumerate(group) if j.get("pareto")]
        ax.scatter(
            [pts[i][0] for i in front],
            [pts[i][1] for i in front],
            s=90,
            facecolors="none",
            edgecolors="black",
            zorder=4,
            label="on its entry's Pareto front",
        )
        if len(group) <= _ANNOTATE_MAX_JOBS:
            for i in front:
                ax.annotate(group[i]["name"], pts[i], textcoords="offset points", xytext=(4, 4), fontsize=7)
        if max(p[0] for p in pts) > _LOG_TIME_SPAN * max(min(p[0] for p in pts), 1e-9):
            ax.set_xscale("log")
        ax.set_xlabel("total time (s)")
        ax.set_ylabel("held-out BTF PSNR (dB)")
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    for ax in list(axes.flat)[len(groups) :]:
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _png(fig)


def preset_chart(jobs: list[dict], summary: list[dict], title: str) -> bytes | None:
    """Each entry's presets joined (thin, PSNR as the gain over its own reference-preset job),
    the presets' medians on top (large, with the range of the gains)."""
    plt = _pyplot()
    if not summary:
        return None
    reference = summary[0]["reference"]
    presets, by_entry = preset_jobs(jobs)
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    for _, got in sorted(by_entry.items()):
        figures = {p: got[p]["figures"] for p in presets}
        base = figures[reference]["btf_psnr_db"]
        ax.plot(
            [figures[p]["time_total_s"] for p in presets],
            [figures[p]["btf_psnr_db"] - base for p in presets],
            color="#bbbbbb",
            lw=0.8,
            zorder=1,
        )
    for r in summary:
        low, high = r["median_gain_db"] - r["min_gain_db"], r["max_gain_db"] - r["median_gain_db"]
        ax.errorbar(
            r["median_time_total_s"],
            r["median_gain_db"],
            yerr=[[low], [high]],
            fmt="none",
            ecolor=PRESET_COLORS.get(r["preset"], OTHER_PRESET_COLOR),
            elinewidth=1.2,
            capsize=4,
            zorder=2,
        )
        ax.scatter(
            r["median_time_total_s"],
            r["median_gain_db"],
            s=140,
            zorder=3,
            color=PRESET_COLORS.get(r["preset"], OTHER_PRESET_COLOR),
            edgecolors="black",
            label=f"{r['preset']}: median {r['median_time_total_s']:.0f} s, "
            f"{r['median_gain_db']:+.2f} dB (mean {r['mean_gain_db']:+.2f})",
        )
    ax.plot(
        [r["median_time_total_s"] for r in summary],
        [r["median_gain_db"] for r in summary],
        color="black",
        lw=1.5,
        zorder=2,
    )
    ax.axhline(0, color="black", lw=0.5)
    ax.set_xscale("log")
    ax.set_xlabel("total time per job (s, log)")
    ax.set_ylabel(f"BTF PSNR minus the same entry's at {reference} (dB)")
    ax.set_title(
        f"presets over {summary[0]['entries']} suite entries (grey: one entry; bars: range over entries)", fontsize=9
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    return _png(fig)


def stability_chart(rows: list[dict], title: str) -> bytes | None:
    """One row of panels per factor, one panel per stage's figure, a line per (entry, preset)."""
    plt = _pyplot()
    factors = [k for k in STABILITY_KEYS if any(r["factor"] == k for r in rows)]
    if not factors:
        return None
    cols = len(STABILITY_FIGURES)
    fig, axes = plt.subplots(len(factors), cols, figsize=(4.0 * cols, 2.9 * len(factors)), squeeze=False)
    for i, factor in enumerate(factors):
        mine = [r for r in rows if r["factor"] == factor]
        for c, (key, label) in enumerate(STABILITY_FIGURES):
            ax = axes[i, c]
            for line in sorted({(r["entry"], r["preset"]) for r in mine}):
                pts = [
                    (r["value"], r[key])
                    for r in mine
                    if (r["entry"], r["preset"]) == line and isinstance(r[key], (int, float)) and math.isfinite(r[key])
                ]
                if pts:
                    ax.plot(
                        *zip(*pts),
                        marker="o",
                        ms=4,
                        color=PRESET_COLORS.get(line[1], OTHER_PRESET_COLOR),
                        label=f"{line[0]} [{line[1]}]",
                    )
            ax.set_xlabel(STABILITY_KEYS[factor], fontsize=8)
            ax.set_title(label, fontsize=9)
            ax.grid(alpha=0.3)
            if c == 0:
                ax.legend(fontsize=6)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    return _png(fig)


def stage_time_chart(jobs: list[dict], title: str) -> bytes | None:
    """Each job's stage times as shares of its total (stacked bars), the total in seconds beside."""
    plt = _pyplot()
    timed = [j for j in jobs if any(k.startswith("time_") and k != "time_total_s" for k in j["figures"])]
    if not timed:
        return None
    stages = [s for s in STAGE_ORDER if any(f"time_{s}_s" in j["figures"] for j in timed)]
    stages += sorted(
        {
            k[5:-2]
            for j in timed
            for k in j["figures"]
            if k.startswith("time_")
            and k.endswith("_s")
            and k not in ("time_total_s", "btf_time_per_image_s")
            and k[5:-2] not in stages
        }
    )
    fig, ax = plt.subplots(figsize=(9, 1.9 + 0.3 * len(timed)))
    y = list(range(len(timed)))[::-1]
    left = [0.0] * len(timed)
    for s in stages:
        shares = []
        for j in timed:
            total = sum(j["figures"].get(f"time_{t}_s", 0.0) for t in stages) or 1.0
            shares.append(j["figures"].get(f"time_{s}_s", 0.0) / total)
        ax.barh(y, shares, left=left, color=STAGE_COLORS.get(s, None), label=s, height=0.7)
        left = [a + b for a, b in zip(left, shares)]
    for yi, j in zip(y, timed):
        total = j["figures"].get("time_total_s")
        text = f"{total:.1f} s" if isinstance(total, (int, float)) else ""
        if j["status"] != "ok":
            text += f" ({j['status']})"
        ax.text(1.01, yi, text, va="center", fontsize=7)
    ax.set_yticks(y)
    ax.set_yticklabels([job_label(j) for j in timed], fontsize=7)
    ax.set_ylim(-0.6, len(timed) - 0.4)
    ax.set_xlim(0, 1.18)
    ax.set_xticks([0, 0.25, 0.5, 0.75, 1.0])
    ax.set_xlabel("share of the job's stage time (total beside the bar)")
    ax.legend(fontsize=7, ncol=len(stages), loc="lower left", bbox_to_anchor=(0.0, 1.0), frameon=False)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    return _png(fig)


def thumbnail(path: Path, size: int) -> bytes | None:
    """A downscaled PNG of a picture (PNG) or a map (EXR, gray, own range); None if unreadable."""
    try:
        import numpy as np  # noqa: PLC0415
        from PIL import Image  # noqa: PLC0415

        if path.suffix.lower() == ".exr":
            from btftorch.io import read_exr  # noqa: PLC0415

            data = read_exr(path).float()
            data = data[:3].mean(0) if data.shape[0] >= 3 else data[0]
            lo, hi = float(data.min()), float(data.max())
            arr = ((data - lo) / max(hi - lo, 1e-12) * 255).clamp(0, 255).byte().numpy()
            image = Image.fromarray(np.ascontiguousarray(arr), mode="L")
        else:
            image = Image.open(path)
            image.load()
            if image.mode not in ("RGB", "RGBA", "L"):
                image = image.convert("RGB")
        image.thumbnail((size, size))
        if image.mode != "L":  # a 256-colour palette: a third of the bytes, no visible loss at this size
            image = image.convert("RGB").quantize(256)
        buf = io.BytesIO()
        image.save(buf, format="PNG", optimize=True)
        return buf.getvalue()
    except Exception:  # noqa: BLE001 - a picture that cannot be read is left out, not fatal
        return None
