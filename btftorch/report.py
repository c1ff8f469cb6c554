"""One self-contained HTML report of a sweep: every job's metrics.json and overrides together.

    btftorch-report MULTIRUN_FOLDER [MORE_FOLDERS...] [--out DIR] [--stability CSV|none] [--thumb PX]

A job is any folder below the given ones holding metrics.json or .hydra/ (a Hydra multirun's
numbered job folders, a btftorch-regress run folder, single runs). Written into --out
(default MULTIRUN_FOLDER/report):

* report.html: the page, with every figure and thumbnail embedded as a base64 PNG data URI
  (no server, no network, no external script or style sheet: open it from disk or mail it);
* pareto.png: total time against the held-out BTF PSNR (stages.btfsynth.accuracy.psnr_db)
  of every job, coloured by preset, each entry's jobs joined and its Pareto front (no job of
  the same entry is both faster and more accurate) circled, for all jobs and per family;
* stage_times.png: each job's time split over its stages (stacked shares, total beside);
* jobs.csv: one row per job (entry, family, preset, settings, status, accuracy, times,
  whether it is on the Pareto front);
* presets.png / presets.csv: each preset's median time and accuracy over the entries every
  preset scored, how often it was the most accurate and the fastest;
* stability_sweeps.png / .csv: for jobs that vary one stability factor (noise, highest light,
  sample count, calibration error, specular strength), each stage's figure against it;
* the stability CSVs found (scripts/bench_hfs.py --part stability) copied beside the page.

Per-family table (normal error, height RMSE, relighting and BTF PSNR/SSIM, the method
btfsynth.method=auto chose, height-synthesis statistics and scene PSNR when present, times),
failures (stage, type, message), skips (a suite entry whose data is absent, with its note),
jobs without metrics.json (killed or still running), and thumbnails of each job's pictures.

Run:  btftorch-report outputs/multirun/DATE/TIME
"""

from __future__ import annotations

import argparse
import base64
import csv
import datetime as _dt
import html
import math
import shutil
import sys
from pathlib import Path

from .io import write_bytes, write_csv
from .report_charts import job_label, pareto_chart, preset_chart, stability_chart, stage_time_chart, thumbnail
from .report_jobs import (
    CSV_FIELDS,
    FAMILY_COLUMNS,
    PRESET_FIELDS,
    STABILITY_KEYS,
    STABILITY_PLACES,
    collect_jobs,
    find_stability,
    job_rows,
    machine_text,
    preset_summary,
    stability_rows,
)

#: The pictures shown per job, in order: (caption, path in the job folder). EXR maps are
#: shown as gray images scaled to their own range.
THUMBNAILS = [
    ("samples", "contact_sheet.png"),
    ("hfs height", "hfs/height.exr"),
    ("hfs classes", "hfs/classes.png"),
    ("hfs residual", "hfs/residual.png"),
    ("hfs energy", "hfs/energy.png"),
    ("heightsynth", "heightsynth/exemplar_vs_synth.png"),
    ("btfsynth", "btfsynth/contact_sheet.png"),
    ("scene", "scene/scenes.png"),
]
#: The longer side of a thumbnail by default (pixels).
THUMB_PX = 240
#: The most characters of a failure message the page shows (the job's metrics.json has it all).
FAILURE_MESSAGE_CHARS = 2000
#: A job's label above its pictures: long enough for its settings (a chart's axis gets a shorter one).
PICTURES_LABEL_CHARS = 200
#: Numbers of this size and above are shown whole: digits after the point say nothing there.
_WHOLE_FROM = 1e4


def esc(value) -> str:
    """HTML text; a '://' in quoted messages is written as an entity so the page holds no link."""
    return html.escape(str(value)).replace("://", ":&#47;&#47;")


def _fmt(v, digits: int = 3) -> str:
    if v is None or v == "":
        return ""
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v) or math.isinf(v):
            return str(v)
        return f"{v:.{digits}g}" if abs(v) < _WHOLE_FROM else f"{v:.0f}"
    return str(v)


def _img(data: bytes, alt: str, cls: str = "") -> str:
    b64 = base64.b64encode(data).decode("ascii")
    return f'<img class="{cls}" alt="{esc(alt)}" src="data:image/png;base64,{b64}">'


def _table(header: list[str], rows: list[list], cls: str = "") -> str:
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


CSS = """
body{font-family:sans-serif;margin:1.2em;color:#222;max-width:1600px}
h1{font-size:1.4em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ccc}
h3{font-size:1em;margin:1em 0 .3em}
table{border-collapse:collapse;font-size:12px;margin:.4em 0}
th,td{border:1px solid #ccc;padding:2px 6px;text-align:left;vertical-align:top}
th{background:#eee}tr.pareto td{background:#fff6d5}
.num{font-variant-numeric:tabular-nums}
.ok{color:#1b7a1b}.failed{color:#b00}.skipped{color:#a60}.nometrics{color:#666}
img.chart{max-width:100%;border:1px solid #ddd}
.thumbs{display:flex;flex-wrap:wrap;gap:6px}.thumbs figure{margin:0;font-size:11px;text-align:center}
img.thumb{border:1px solid #ddd;display:block}
pre{background:#f6f6f6;padding:4px;font-size:11px;white-space:pre-wrap;max-width:1200px}
.note{color:#555;font-size:12px}
"""


def _write_charts(jobs: list[dict], out: Path, title: str) -> tuple[dict[str, bytes], list[dict]]:
    """Write the charts and presets.csv / stability_sweeps.csv into `out`: the charts drawn, by
    file name, and the preset summary."""
    charts = {}

    def keep(name: str, data: bytes | None) -> None:
        if data is not None:
            write_bytes(out / name, data)
            charts[name] = data

    keep("pareto.png", pareto_chart(jobs, title))
    keep("stage_times.png", stage_time_chart(jobs, title))
    summary = preset_summary(jobs)
    if summary:
        write_csv(out / "presets.csv", PRESET_FIELDS, summary)
        keep("presets.png", preset_chart(jobs, summary, title))
    swept = stability_rows(jobs)
    if swept:
        write_csv(out / "stability_sweeps.csv", list(swept[0]), swept)
        keep("stability_sweeps.png", stability_chart(swept, title))
    return charts, summary


def _head(folders: list[Path], jobs: list[dict], counts: dict, machines: str) -> list[str]:
    return [
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>btftorch report</title>"
        f"<style>{CSS}</style></head><body>",
        "<h1>btftorch sweep report</h1>",
        f"<p>{esc(', '.join(str(f) for f in folders))}<br>{len(jobs)} jobs: {counts['ok']} ok, "
        f"{counts['failed']} failed, {counts['skipped']} skipped, {counts['no metrics']} without metrics.json"
        f"<br>machine: {esc(machines)}<br>written {esc(_dt.datetime.now().isoformat(timespec='seconds'))}"
        f" by btftorch-report; figures also in pareto.png, stage_times.png, jobs.csv beside this page.</p>",
    ]


def _pareto_section(charts: dict) -> list[str]:
    parts = ["<h2>Time against held-out BTF PSNR (Pareto front)</h2>"]
    if "pareto.png" not in charts:
        return parts + ["<p>No job has a held-out BTF PSNR (stages.btfsynth.accuracy.psnr_db): no Pareto chart.</p>"]
    return parts + [
        "<p class='note'>Each point a job (colour: preset); grey lines join the jobs of one suite "
        "entry (the same data, so their PSNRs compare); circled: on its entry's Pareto front (no "
        "job of the same entry both faster and more accurate). Per-family panels follow the overall "
        "one. PSNR is stages.btfsynth.accuracy.psnr_db: against the ground-truth BTF for synthetic "
        "and height-map data, on held-out captures (dataset.holdout) for real ones.</p>",
        _img(charts["pareto.png"], "Pareto chart", "chart"),
    ]


#: The presets table: (header, key of a preset_summary row).
PRESET_COLUMNS = [
    ("preset", "preset"),
    ("entries", "entries"),
    ("median total (s)", "median_time_total_s"),
    ("mean total (s)", "mean_time_total_s"),
    ("median PSNR (dB)", "median_btf_psnr_db"),
    ("mean PSNR (dB)", "mean_btf_psnr_db"),
    ("mean shadow PSNR (dB)", "mean_btf_psnr_shadow_db"),
    ("mean SSIM", "mean_btf_ssim"),
    ("mean normal error (deg)", "mean_normal_mean_deg"),
    ("median gain (dB)", "median_gain_db"),
    ("mean gain (dB)", "mean_gain_db"),
    ("gain range (dB)", "gain_range"),
    ("median time ratio", "median_time_ratio"),
    ("most accurate", "most_accurate"),
    ("fastest", "fastest"),
]


def _presets_section(summary: list[dict], charts: dict) -> list[str]:
    parts = ["<h2>Presets</h2>"]
    if not summary:
        return parts + ["<p>No suite entry was scored at every preset present.</p>"]
    parts.append(
        "<p class='note'>Over the suite entries every preset scored (jobs without other settings). "
        "Read it as the price of each step: PSNR is shown as the gain over the same entry's job at "
        f"{esc(summary[0]['reference'])} (entries differ by tens of dB among themselves), the "
        "black line joins the presets' medians, bars span the entries, a grey line is one entry. "
        "Most accurate / fastest: on how many entries that preset won.</p>"
    )
    if "presets.png" in charts:
        parts.append(_img(charts["presets.png"], "presets on the time-accuracy curve", "chart"))
    rows = [{**r, "gain_range": f"{r['min_gain_db']:+.2f} to {r['max_gain_db']:+.2f}"} for r in summary]
    table = _table([h for h, _ in PRESET_COLUMNS], [[esc(_fmt(r.get(k))) for _, k in PRESET_COLUMNS] for r in rows])
    return parts + [table]


def _stage_times_section(charts: dict) -> list[str]:
    if "stage_times.png" not in charts:
        return ["<h2>Stage time shares</h2>", "<p>No job recorded stage times.</p>"]
    return ["<h2>Stage time shares</h2>", _img(charts["stage_times.png"], "stage time shares", "chart")]


def _family_section(jobs: list[dict]) -> list[str]:
    """A table per family of the figures any job has, and its heightsynth warnings."""
    parts = ["<h2>Per family</h2>"]
    present = [(h, k) for h, k in FAMILY_COLUMNS if any(k in j["figures"] for j in jobs)]
    header = ["job", "entry", "variant", "preset", "settings", "status"] + [h for h, _ in present]
    for family in sorted({j["family"] for j in jobs}):
        members = [j for j in jobs if j["family"] == family]
        parts.append(f"<h3>{esc(family)}</h3>")
        body = []
        for j in members:
            cells = [esc(j[k]) for k in ("name", "entry", "variant", "preset", "settings")]
            cells.append(f"<span class='{j['status'].replace(' ', '')}'>{esc(j['status'])}</span>")
            cells += [f"<span class='num'>{esc(_fmt(j['figures'].get(k)))}</span>" for _, k in present]
            body.append(cells)
        parts.append(_table(header, body))
        warnings = [(j["name"], j["figures"]["synth_warning"]) for j in members if j["figures"].get("synth_warning")]
        parts += [f"<p class='note'>{esc(name)} heightsynth warning: {esc(w)}</p>" for name, w in warnings]
    return parts


def _failures_section(jobs: list[dict]) -> list[str]:
    """Failed jobs (stage, type, message), then those without metrics.json (their log's tail)."""
    parts = ["<h2>Failures</h2>"]
    failed = [j for j in jobs if j["status"] == "failed"]
    if failed:
        rows = [
            [esc(j[k]) for k in ("name", "entry", "preset", "settings")]
            + [esc(j["failure"].get("stage", "")), esc(j["failure"].get("type", ""))]
            + [f"<pre>{esc(str(j['failure'].get('message', ''))[:FAILURE_MESSAGE_CHARS])}</pre>"]
            for j in failed
        ]
        parts.append(_table(["job", "entry", "preset", "settings", "stage", "type", "message"], rows))
        parts.append(
            "<p class='note'>Re-running the sweep into the same folder (hydra.sweep.dir=...) repeats the "
            "failed jobs; btfsynth keeps the images it already wrote.</p>"
        )
    else:
        parts.append("<p>No job failed.</p>")
    nometrics = [j for j in jobs if j["status"] == "no metrics"]
    if nometrics:
        parts.append("<h3>Jobs without metrics.json (killed, still running, or stopped before the pipeline)</h3>")
        rows = [
            [esc(j["name"]), esc(j["entry"]), esc(j["settings"]), f"<pre>{esc(j.get('log_tail', ''))}</pre>"]
            for j in nometrics
        ]
        parts.append(_table(["job", "entry", "settings", "log (last lines)"], rows))
    return parts


def _skips_section(jobs: list[dict]) -> list[str]:
    skipped = [j for j in jobs if j["status"] == "skipped"]
    if not skipped:
        return ["<h2>Skips</h2>", "<p>No job was skipped.</p>"]
    rows = [
        [esc(j["name"]), esc(j["entry"]), esc(j["skip"].get("note", "")), esc(", ".join(j["skip"].get("missing", [])))]
        for j in skipped
    ]
    return ["<h2>Skips</h2>", _table(["job", "entry", "note", "missing"], rows)]


def _sweeps_section(charts: dict) -> list[str]:
    parts = ["<h2>Stability of each stage (sweeps)</h2>"]
    factors = esc(", ".join(STABILITY_KEYS))
    if "stability_sweeps.png" not in charts:
        return parts + [f"<p>No stability sweep among these jobs (a job varying one of {factors}).</p>"]
    return parts + [
        "<p class='note'>Jobs whose only setting beyond suite and preset is one of "
        f"{factors} (btftorch --multirun +experiment=stability_*): each row of "
        "panels one factor, each panel one stage's figure (hfs normal error, heightsynth coherence, "
        "btfsynth PSNR overall and in cast shadow). Figures also in stability_sweeps.csv.</p>",
        _img(charts["stability_sweeps.png"], "stability sweeps", "chart"),
    ]


def _stability_section(found: list[Path], out: Path) -> list[str]:
    """Each stability CSV (and its chart) copied beside the page and shown."""
    parts = ["<h2>Stability (height from shading)</h2>"]
    if not found:
        return parts + [
            "<p>No stability CSV found (none in the folders, none at "
            f"{esc(', '.join(STABILITY_PLACES))}): run <code>scripts/bench_hfs.py --part stability</code> "
            "and pass it with --stability.</p>"
        ]
    for path in found:
        copy = out / path.name
        png = path.with_suffix(".png")
        if copy.resolve() != path.resolve():
            shutil.copyfile(path, copy)
            if png.is_file():
                shutil.copyfile(png, copy.with_suffix(".png"))
        parts.append(
            f"<h3>{esc(path)}</h3><p class='note'>copied beside this page as "
            f"<a href='{esc(copy.name)}'>{esc(copy.name)}</a>"
            f"{' (chart: ' + esc(png.name) + ')' if png.is_file() else ' (no chart beside it)'}</p>"
        )
        if png.is_file():
            parts.append(_img(png.read_bytes(), "stability chart", "chart"))
        parts.append(_stability_table(path))
    return parts


def _pictures_section(jobs: list[dict], thumb: int) -> list[str]:
    """Each job's pictures (THUMBNAILS) that exist and can be read, downscaled."""
    parts = [f"<h2>Pictures (downscaled to {thumb} px)</h2>"]
    for j in jobs:
        figs = []
        for caption, rel in THUMBNAILS:
            p = j["path"] / rel
            data = thumbnail(p, thumb) if p.is_file() else None
            if data:
                figs.append(f"<figure>{_img(data, caption, 'thumb')}<figcaption>{esc(caption)}</figcaption></figure>")
        if figs:
            parts.append(f"<h3>{esc(job_label(j, PICTURES_LABEL_CHARS))}</h3><div class='thumbs'>{''.join(figs)}</div>")
    return parts


def build_report(
    folders: list[Path],
    out: Path,
    *,
    stability: list[str] | None = None,
    thumb: int = THUMB_PX,
    thumbnails: bool = True,
) -> dict:
    """Write report.html, pareto.png, stage_times.png and jobs.csv into `out`; returns a summary."""
    out.mkdir(parents=True, exist_ok=True)
    jobs = collect_jobs(folders, skip=out)
    machines = machine_text(jobs)
    charts, summary = _write_charts(jobs, out, f"{', '.join(str(f) for f in folders)}\n{machines}")
    write_csv(out / "jobs.csv", CSV_FIELDS, job_rows(jobs))
    stab = find_stability(folders, stability, skip=out)
    counts = {s: sum(j["status"] == s for j in jobs) for s in ("ok", "failed", "skipped", "no metrics")}
    parts = (
        _head(folders, jobs, counts, machines)
        + _pareto_section(charts)
        + _presets_section(summary, charts)
        + _stage_times_section(charts)
        + _family_section(jobs)
        + _failures_section(jobs)
        + _skips_section(jobs)
        + _sweeps_section(charts)
        + _stability_section(stab, out)
        + (_pictures_section(jobs, thumb) if thumbnails else [])
        + ["</body></html>"]
    )
    write_bytes(out / "report.html", "\n".join(parts).encode("utf-8"))
    return {
        "jobs": len(jobs),
        **counts,
        "html": out / "report.html",
        "stability": [str(p) for p in stab],
        "charts": sorted(charts),
    }


def _stability_table(path: Path, limit: int = 200) -> str:
    """The stability CSV as a table (the columns that say most), at most `limit` rows."""
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, csv.Error) as err:
        return f"<p>could not read {esc(path)}: {esc(err)}</p>"
    if not rows:
        return "<p>(empty)</p>"
    wanted = ["factor", "value", "method", "normal_mean_deg", "psnr_heldout_db", "time_s", "finite", "error"]
    cols = [c for c in wanted if c in rows[0]] or list(rows[0])
    body = [[esc(_fmt(_num(r.get(c, "")))) for c in cols] for r in rows[:limit]]
    more = f"<p class='note'>{len(rows) - limit} more rows in the CSV</p>" if len(rows) > limit else ""
    return _table(cols, body) + more


def _num(text: str):
    try:
        return float(text) if any(ch in text for ch in ".eE") else int(text)
    except (TypeError, ValueError):
        return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", help="multirun folder(s) (or any folder holding run folders)")
    p.add_argument("--out", help="where to write (default: FIRST_FOLDER/report)")
    p.add_argument(
        "--stability",
        action="append",
        help="a stability CSV (repeatable); 'none': no stability section search "
        f"(default: *stability*.csv in the folders, else {', '.join(STABILITY_PLACES)})",
    )
    p.add_argument("--thumb", type=int, default=THUMB_PX, help="thumbnail size (pixels, longer side)")
    p.add_argument("--no-thumbnails", action="store_true", help="leave the job pictures out")
    args = p.parse_args(argv)
    folders = [Path(f) for f in args.folders]
    for f in folders:
        if not f.is_dir():
            p.error(f"{f} is not a folder")
    out = Path(args.out) if args.out else folders[0] / "report"
    summary = build_report(folders, out, stability=args.stability, thumb=args.thumb, thumbnails=not args.no_thumbnails)
    print(
        f"{summary['jobs']} jobs ({summary['ok']} ok, {summary['failed']} failed, {summary['skipped']} skipped, "
        f"{summary['no metrics']} without metrics.json); wrote {summary['html']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
