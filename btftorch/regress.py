"""Scripted regression: a small, fast subset of the suite against stored reference figures.

    btftorch-regress [--jobs a,b] [--out DIR] [--reference PATH] [--all] [--strict-times] [--fail-on-times]
    btftorch-regress --update --reason "why the figures moved" [--jobs a,b]
    btftorch-regress --from DIR            # compare a finished run folder again, no runs

Runs the jobs of JOBS (suite entries and presets at tiny sizes, every stage and dataset kind
covered) in this process through btftorch.pipeline.run with configs composed as the
`btftorch` command composes them, one run folder each under --out (default
outputs/regress/DATE_TIME; each holds .hydra/overrides.yaml and config.yaml, so
btftorch-report can read it). Every figure of every job's metrics.json is compared with
the reference (default btftorch/regression_reference.json), where each figure is stored
with its direction and tolerance beside it:

* higher (PSNR, SSIM): may not drop by more than abs + rel x |reference|;
* lower (normal error, height RMSE, texture distances): may not grow by more than that;
* time (every *time* figure): compared against rel (50%) plus a floor (abs seconds) of the
  reference scaled by the machine's load: a fixed torch workload is timed before and after
  each job, and the reference time is multiplied by (calibration now) / (calibration when the
  reference was made), within [1, 4] (it only loosens). A time past its tolerance is printed
  as "slower" and never fails the run: wall clocks of tiny jobs on a shared machine spread
  wider than any tolerance that would still catch a real slowdown, and CI's verdict must not
  depend on noise. --fail-on-times makes "slower" a failure, for a person checking speed by
  hand on a quiet machine. Times are not compared at all against a reference written on
  another processor / core count / thread count unless --strict-times;
* same (counts, sizes, the status of the job, strings): must be equal;
* info (fitted lobe, outlier share, held-out scores of the candidates, the method auto chose):
  printed when it moved beyond its tolerance, never a failure.

The job's settings (its overrides and the composed config, portable paths) are stored too: a
changed setting is a failure (the figures are no longer comparable: --update with a reason).
A figure in the reference that a job no longer reports is a failure; a new one is listed.
Prints what moved (every row with --all), writes DIR/regress.csv, exits 1 on a regression,
2 when there is no reference or a usage error, 0 otherwise.

--update rewrites the reference from this run (kept tolerances of figures already there;
the rules below for new ones) and appends the reason and date to its history; a job that
failed is refused (fix it or drop it from JOBS).

Run:  btftorch-regress   (installed with the package; from a checkout: .venv/bin/btftorch-regress)
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import datetime as _dt  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

#: The folder above the package: the checkout in a development install.
ROOT = Path(__file__).resolve().parents[1]

from .errors import EXIT_INPUT_ERROR  # noqa: E402
from .io import write_bytes, write_csv  # noqa: E402
from .regress_figures import (  # noqa: E402
    FAILING,
    MACHINE_KEYS,
    SLOWER,
    compare,
    failed,
    flatten,
    job_figures,
    machine_matches,
    make_reference,
)

#: The exit status of a run where a figure failed its tolerance (or --update found a failed job).
EXIT_REGRESSION = 1
#: The widest a value (characters) and a column of the printed table may be.
_VALUE_CHARS, _COLUMN_CHARS = 40, 48
#: The failed figures the closing line names (regress.csv has them all).
_LISTED_FAILURES = 10

#: Shipped with the package: the figures a development install is held to.
REFERENCE = Path(__file__).resolve().parent / "regression_reference.json"

#: Tiny sizes every synthetic job shares (synthetic only: heightmap and folder have no size or samples).
TINY_SOLVER = [
    "configs=ubo81:729",
    "solver.max_iter=5",
    "solver.stages=1",
    "solver.heldout=4",
    "heightsynth.size=[32,32]",
    "btfsynth.block_sizes=[8,4]",
]
TINY = ["dataset.size=[32,32]", "dataset.samples.count=6", *TINY_SOLVER]

#: name -> overrides. "{run}" is this run's folder (a folder job reads an earlier job's samples).
JOBS: dict[str, list[str]] = {
    # isotropic, glossy; preset fast (btfsynth by render)
    "stones_glossy_fast": ["suite=stones_glossy", "preset=fast", *TINY],
    # anisotropic (references not rotated), Lambertian
    "grooves_diffuse_fast": ["suite=grooves_diffuse", "preset=fast", *TINY],
    # noise on the samples; method auto (held-out selection, block copying among the candidates)
    "cracks_glossy_noisy_balanced": ["suite=cracks_glossy_noisy", "preset=balanced", *TINY],
    # a height map given as a file (64 x 64, shipped beside the suite configs)
    "heightmap_dimples_fast": ["suite=heightmap_dimples", "preset=fast", "dataset.samples.count=6", *TINY_SOLVER],
    # every stage: height synthesis and the scene too, block copying
    "bumps_diffuse_all_stages": [
        "suite=bumps_diffuse",
        "preset=fast",
        *TINY,
        "btfsynth.method=blockcopy",
        "stages=[dataset,hfs,heightsynth,btfsynth,scene]",
        "heightsynth.size=[32,32]",
        "scene.size=[24,24]",
        "scene.shapes=[plane,sphere]",
        "scene.tolerance_deg=30",
        "scene.texels_per_unit=16",
        # the BTF path (scene.path=auto casts a scene this small): the scene's use of btfsynth
        "scene.path=btf",
    ],
    # an independent truth: samples and ground truth by Mitsuba 3 (path tracing, interreflection)
    "oracle_cracks_fast": ["suite=oracle_cracks_diffuse", "preset=fast", *TINY, "dataset.spp=16"],
    # a folder dataset (the samples the first job wrote, as captured photos: several views,
    # so a tile) with the default solver
    "folder_photo_fast": [
        "dataset=folder",
        "preset=fast",
        "dataset.path={run}/stones_glossy_fast/samples",
        "dataset.downsample=1",
        *TINY_SOLVER,
    ],
}

#: Config keys that are words about a job or how it runs, not settings that change its figures.
SETTINGS_IGNORED = ("suite.note", "resume")


# --------------------------------------------------------------------------- running


def portable(value, run_dir: Path):
    """A config value without this machine's paths: the run folder as {run}, the checkout as {repo}."""
    if isinstance(value, str):
        for path, tag in ((str(run_dir), "{run}"), (str(ROOT), "{repo}")):
            if path and value.startswith(path):
                value = tag + value[len(path) :]
        return value
    if isinstance(value, list):
        return [portable(v, run_dir) for v in value]
    return value


def compose(overrides=()):
    """The config the `btftorch` command composes for these overrides (a DictConfig)."""
    from hydra import compose as hydra_compose  # noqa: PLC0415
    from hydra import initialize_config_module  # noqa: PLC0415

    from btftorch import app  # noqa: PLC0415

    app.register_configs()
    with initialize_config_module(version_base="1.3", config_module="btftorch.conf"):
        return hydra_compose(config_name="config", overrides=list(overrides))


def settings_of(cfg, run_dir: Path) -> dict:
    from omegaconf import OmegaConf  # noqa: PLC0415

    flat = flatten(OmegaConf.to_container(cfg, resolve=True))
    return {k: portable(v, run_dir) for k, v in sorted(flat.items()) if k not in SETTINGS_IGNORED}


def calibrate(chunks: int = 12) -> float:
    """Seconds of a fixed small torch workload (convolution, elementwise, matmul, Python loop;
    about 0.2 s on an idle 2-core machine): how fast the machine is for us right now.

    Time figures are compared after scaling the reference by (calibration now) / (calibration
    then) of the job, so a machine busy with other work does not read as a regression.
    """
    import torch  # noqa: PLC0415

    g = torch.Generator().manual_seed(0)
    x, w = torch.rand(1, 8, 128, 128, generator=g), torch.rand(8, 8, 3, 3, generator=g)
    m = torch.rand(256, 256, generator=g)
    t0 = time.perf_counter()
    for _ in range(chunks):
        for _ in range(6):
            y = (torch.nn.functional.conv2d(x, w, padding=1).sin() * 0.5).cumsum(-1)
            m @ m
            sum(float(v) for v in y[0, 0, :64, 0])
    return time.perf_counter() - t0


def run_jobs(names: list[str], run_dir: Path) -> dict:
    """Run the named jobs into run_dir/NAME; returns the `current` shape compare() takes."""
    from omegaconf import OmegaConf  # noqa: PLC0415

    from btftorch import app, pipeline  # noqa: PLC0415

    run_dir.mkdir(parents=True, exist_ok=True)
    current: dict = {"machine": pipeline.machine_info(), "jobs": {}}
    start = time.perf_counter()
    for name in names:
        overrides = [o.replace("{run}", str(run_dir)) for o in JOBS[name]]
        out = run_dir / name
        calibration = calibrate()
        t0 = time.perf_counter()
        cfg = compose(overrides)
        hydra_dir = out / ".hydra"
        hydra_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, hydra_dir / "config.yaml")
        write_bytes(hydra_dir / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(overrides)).encode())
        plain = app.to_config(cfg)
        missing = [p for p in plain.suite.requires if not Path(p).exists()]
        message = ""
        if missing:
            metrics = {
                "machine": current["machine"],
                "stages": {},
                "skipped": {"reason": plain.suite.note, "missing": missing},
            }
            write_bytes(out / "metrics.json", json.dumps(metrics, indent=2).encode())
        else:
            try:
                metrics = pipeline.run(plain, out, keep=(".hydra",))
            except Exception as err:  # noqa: BLE001 - recorded (metrics.json has the stage) and compared
                message = f"{type(err).__name__}: {err}"
                path = out / "metrics.json"
                metrics = json.loads(path.read_text()) if path.is_file() else {"failure": {"stage": "?"}}
        elapsed = time.perf_counter() - t0
        calibration = 0.5 * (calibration + calibrate())  # before and after the job
        current["jobs"][name] = {
            "overrides": list(JOBS[name]),
            "settings": settings_of(cfg, run_dir),
            "figures": job_figures(metrics),
            "failure_message": message,
            "calibration_s": calibration,
        }
        status = current["jobs"][name]["figures"]["status"]
        print(
            f"  {name}: {status} in {elapsed:.1f} s (calibration {calibration:.3f} s)"
            f"{(' - ' + message) if message else ''}",
            flush=True,
        )
    current["total_time_s"] = time.perf_counter() - start
    write_bytes(run_dir / "current.json", json.dumps(current, indent=2, default=str).encode())
    return current


def load_current(run_dir: Path) -> dict:
    path = run_dir / "current.json"
    if not path.is_file():
        raise SystemExit(f"regress.py: {path} not found (--from takes a folder an earlier regress.py run wrote)")
    return json.loads(path.read_text())


# --------------------------------------------------------------------------- output


def _short(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.5g}"
    text = repr(v) if not isinstance(v, str) else v
    return text if len(text) <= _VALUE_CHARS else text[: _VALUE_CHARS - 1] + "\u2026"


def print_table(rows: list[dict], *, every: bool = False) -> None:
    shown = [r for r in rows if every or r["verdict"] not in ("same",)]
    if not shown:
        print("nothing moved beyond its tolerance")
        return
    widths = [
        max(len(h), *(len(_short(r[k])) for r in shown))
        for h, k in (
            ("job", "job"),
            ("figure", "figure"),
            ("reference", "reference"),
            ("now", "current"),
            ("verdict", "verdict"),
        )
    ]
    widths = [min(w, _COLUMN_CHARS) for w in widths]
    head = ["job", "figure", "reference", "now", "verdict", "delta / rule"]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)) + "  " + head[-1])
    for r in shown:
        cells = [_short(r[k]) for k in ("job", "figure", "reference", "current", "verdict")]
        tail = r["delta"] + (
            f" [{r['rule']}]" if r["verdict"] in FAILING + (SLOWER, "improved", "moved") and r["rule"] else ""
        )
        print("  ".join(c[:w].ljust(w) for c, w in zip(cells, widths)) + "  " + tail)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--jobs", help=f"comma-separated subset of: {', '.join(JOBS)}")
    p.add_argument("--out", help="run folder (default outputs/regress/DATE_TIME)")
    p.add_argument("--reference", default=str(REFERENCE))
    p.add_argument("--from", dest="from_dir", help="compare the run folder of an earlier regress.py run (no runs)")
    p.add_argument("--update", action="store_true", help="rewrite the reference from this run (needs --reason)")
    p.add_argument("--reason", help="why the reference changes (stored with the date)")
    p.add_argument("--all", action="store_true", help="print every figure, not only those that moved")
    p.add_argument("--strict-times", action="store_true", help="compare times even on another machine")
    p.add_argument(
        "--fail-on-times",
        action="store_true",
        help="a time past its tolerance fails the run (by hand on a quiet machine; never in CI)",
    )
    args = p.parse_args(argv)
    if args.update and not (args.reason and args.reason.strip()):
        p.error('--update needs --reason "..." (stored in the reference with the date)')
    names = list(JOBS) if not args.jobs else [n.strip() for n in args.jobs.split(",") if n.strip()]
    unknown = [n for n in names if n not in JOBS]
    if unknown:
        p.error(f"unknown job(s) {unknown}; known: {', '.join(JOBS)}")
    if "folder_photo_fast" in names and "stones_glossy_fast" not in names and not args.from_dir:
        names.insert(0, "stones_glossy_fast")  # its samples are the folder job's input
    logging.basicConfig(level=logging.ERROR)
    reference_path = Path(args.reference)
    reference = json.loads(reference_path.read_text()) if reference_path.is_file() else None
    if args.from_dir:
        run_dir = Path(args.from_dir)
        current = load_current(run_dir)
    else:
        stamp = _dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
        run_dir = Path(args.out) if args.out else Path("outputs") / "regress" / stamp
        print(f"regression subset: {len(names)} jobs into {run_dir}", flush=True)
        current = run_jobs(names, run_dir)
        print(f"ran in {current['total_time_s']:.1f} s")
    subset = names if args.jobs else None
    if args.update:
        bad = [
            n
            for n, j in current["jobs"].items()
            if (subset is None or n in subset) and j["figures"].get("status") == "failed"
        ]
        if bad:
            first = current["jobs"][bad[0]].get("failure_message")
            print(f"regress.py: not updating: {', '.join(bad)} failed ({first})")
            return EXIT_REGRESSION
        new = make_reference(current, reference, reason=args.reason.strip(), jobs=subset)
        write_bytes(reference_path, (json.dumps(new, indent=2, default=str) + "\n").encode())
        print(f"wrote {reference_path} ({len(new['jobs'])} jobs): {args.reason.strip()}")
        return 0
    if reference is None:
        print(f'regress.py: no reference at {reference_path}: run with --update --reason "first reference"')
        return EXIT_INPUT_ERROR
    if not machine_matches(reference.get("machine") or {}, current.get("machine") or {}):
        ref_m, cur_m = reference.get("machine") or {}, current.get("machine") or {}
        print(
            "note: the reference was written on "
            + ", ".join(f"{k} {ref_m.get(k)}" for k in MACHINE_KEYS)
            + "; this run: "
            + ", ".join(f"{k} {cur_m.get(k)}" for k in MACHINE_KEYS)
            + (": times compared anyway (--strict-times)" if args.strict_times else ": times not compared")
        )
    rows = compare(reference, current, strict_times=args.strict_times, jobs=subset)
    print_table(rows, every=args.all)
    write_csv(
        run_dir / "regress.csv",
        ["job", "figure", "reference", "current", "verdict", "delta", "rule"],
        [{k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in r.items()} for r in rows],
    )
    bad = failed(rows, times_fail=args.fail_on_times)
    counts = {v: sum(r["verdict"] == v for r in rows) for v in sorted({r["verdict"] for r in rows})}
    print(
        f"{len(rows)} figures: "
        + ", ".join(f"{n} {v}" for v, n in counts.items())
        + f"; reference of {reference.get('updated', '?')} ({reference.get('reason', '')})"
    )
    print(f"details: {run_dir / 'regress.csv'}; report: btftorch-report {run_dir}")
    slower = [r for r in rows if r["verdict"] == SLOWER]
    if slower and not args.fail_on_times:
        print(f"{len(slower)} time(s) past their tolerance, reported only (--fail-on-times makes them fail)")
    if bad:
        print(
            f"REGRESSION: {len(bad)} figure(s) failed their tolerance: "
            + ", ".join(f"{r['job']} {r['figure']}" for r in bad[:_LISTED_FAILURES])
            + (" ..." if len(bad) > _LISTED_FAILURES else "")
        )
        return EXIT_REGRESSION
    print("no regression")
    return 0


if __name__ == "__main__":
    sys.exit(main())
