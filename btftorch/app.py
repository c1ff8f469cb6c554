"""The ``btftorch`` command: a Hydra application over :func:`btftorch.pipeline.run`.

It only builds the config and calls the pipeline. User mistakes (a config that does not
compose, bad input, an output that cannot be written) end in one message and exit status 2,
without a traceback; Ctrl-C in one line and 130; a bug in its traceback, a line saying so and
1. In a multirun a failing job is logged and the sweep goes on; at its end a line per failed
job, and the exit status of the worst failure.
"""

from __future__ import annotations

import os

# torch's OpenMP workers spin while idle by default; on small shared machines that makes
# every short op wait for a descheduled thread (measured 10-100x slower on 2 cores).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import json  # noqa: E402
import logging  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import textwrap  # noqa: E402
import traceback  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import hydra  # noqa: E402
from hydra.core.config_store import ConfigStore  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.errors import CompactHydraException  # noqa: E402
from hydra.experimental.callback import Callback  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig, MissingMandatoryValue, OmegaConf  # noqa: E402
from omegaconf.errors import OmegaConfBaseException  # noqa: E402

from . import config as schemas  # noqa: E402
from .errors import EXIT_BUG, EXIT_INPUT_ERROR, BtfInputError, run_command  # noqa: E402

log = logging.getLogger("btftorch")

#: The exit status of Ctrl-C: 128 + SIGINT, as a shell reports it.
_EXIT_INTERRUPTED = 130


def register_configs() -> None:
    """Put the schemas where the YAML files' defaults lists look for them."""
    cs = ConfigStore.instance()
    cs.store(name="btftorch_schema", node=schemas.Config)
    cs.store(group="dataset", name="synthetic_schema", node=schemas.SyntheticDataset)
    cs.store(group="dataset", name="heightmap_schema", node=schemas.HeightmapDataset)
    cs.store(group="dataset", name="folder_schema", node=schemas.FolderDataset)
    cs.store(group="render", name="render_schema", node=schemas.RenderConfig)
    cs.store(group="solver", name="solver_schema", node=schemas.SolverConfig)
    cs.store(group="output", name="output_schema", node=schemas.OutputConfig)
    cs.store(group="heightsynth", name="heightsynth_schema", node=schemas.HeightsynthConfig)
    cs.store(group="btfsynth", name="btfsynth_schema", node=schemas.BtfsynthConfig)
    cs.store(group="scene", name="scene_schema", node=schemas.SceneConfig)
    if not OmegaConf.has_resolver("btf_pid"):
        # Run folders carry the process id beside the microsecond time, so two runs started
        # at the same moment never share a folder.
        OmegaConf.register_new_resolver("btf_pid", os.getpid)
    if not OmegaConf.has_resolver("btf_conf"):
        # ${btf_conf:suite/x.exr}: a file shipped beside the packaged configs (btftorch/conf).
        OmegaConf.register_new_resolver("btf_conf", _conf_path)


def _conf_path(relative: str = "") -> str:
    """The absolute path of `relative` inside the packaged config folder btftorch/conf."""
    from . import conf  # noqa: PLC0415

    return os.path.join(os.path.dirname(os.path.abspath(conf.__file__)), str(relative))


def to_config(cfg: DictConfig) -> schemas.Config:
    """The composed Hydra config as the pipeline's plain dataclasses; a value left missing
    (dataset.path of dataset=folder) is a BtfInputError naming its key."""
    try:
        return OmegaConf.to_object(cfg)
    except MissingMandatoryValue as err:
        raise BtfInputError(f"{err.full_key}: no value given; add {err.full_key}=... to the command") from None
    except OmegaConfBaseException as err:
        raise BtfInputError(f"{err.full_key}: {str(err).splitlines()[0]}") from None


#: HYDRA_FULL_ERROR=1 as the developer set it (main sets it for itself): then every error is
#: raised with its whole traceback, user mistakes included.
_developer_errors = False
#: Set when Hydra hands the job its config: an error before it is about the command line.
_job_started = False
#: Where a sweep's failed jobs leave their records (below hydra.sweep.dir).
FAILED_JOBS = "failed_jobs"


@dataclass
class JobFailure:
    """A failed sweep job: its record, FAILED_JOBS/NUM.json, read at the end of the sweep."""

    job: int
    overrides: list[str]
    folder: str
    message: str
    bug: bool


# The jobs may run in other processes (joblib) or on other machines (Slurm), so they tell
# the sweep's end through files in the sweep folder, not through memory.
class SweepFailures(Callback):
    """Ends a multirun with a line per failed job, and main with a non-zero exit status."""

    failures: list[JobFailure] = []

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        shutil.rmtree(Path(config.hydra.sweep.dir) / FAILED_JOBS, ignore_errors=True)  # an earlier sweep's

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        folder = Path(config.hydra.sweep.dir) / FAILED_JOBS
        failures = sorted((JobFailure(**json.loads(p.read_text())) for p in folder.glob("*.json")), key=lambda f: f.job)
        SweepFailures.failures = failures
        if failures:
            print(f"btftorch: {len(failures)} job(s) of the sweep failed:", file=sys.stderr)
        for f in failures:
            print(
                f"  job {f.job} ({' '.join(f.overrides) or 'no overrides'}): {f.message} [{f.folder}]", file=sys.stderr
            )


def _record_failure(hydra_cfg, out: str, err: Exception) -> None:
    from .io import atomic_write  # noqa: PLC0415 - io loads torch, which a config error never needs

    bug = not isinstance(err, BtfInputError)
    message = f"a bug: {type(err).__name__}: {err} (traceback in the job's log)" if bug else str(err)
    failure = JobFailure(
        job=hydra_cfg.job.num,
        overrides=list(hydra_cfg.overrides.task),
        folder=out,
        message=message.splitlines()[0] if message else type(err).__name__,
        bug=bug,
    )
    try:
        with atomic_write(Path(hydra_cfg.sweep.dir) / FAILED_JOBS / f"{failure.job}.json") as tmp:
            Path(tmp).write_text(json.dumps(asdict(failure)))
    except OSError:
        log.warning("could not record the failure for the sweep's summary")


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def _main(cfg: DictConfig) -> dict | None:
    global _job_started
    _job_started = True
    hydra_cfg = HydraConfig.get()
    out = hydra_cfg.runtime.output_dir
    multirun = hydra_cfg.mode == RunMode.MULTIRUN
    # What Hydra wrote into the run folder for this run before it: not another run's files.
    keep = tuple(name for name in (hydra_cfg.output_subdir, f"{hydra_cfg.job.name}.log") if name)
    try:
        config = to_config(cfg)
        # Imported here: a config error ends before torch loads (seconds), and torch loads
        # after the environment is set.
        from .pipeline import run  # noqa: PLC0415

        metrics = run(config, out, keep=keep)
    except Exception as err:
        if _developer_errors and not multirun:
            raise
        if isinstance(err, BtfInputError):
            log.error("%s", err)
        else:
            # Hydra drops the traceback of a failing sweep job: the job's log keeps it.
            log.exception("a bug in btftorch (please report it with this traceback); metrics.json records the stage")
        if multirun:
            _record_failure(hydra_cfg, out, err)
            return None
        sys.exit(EXIT_INPUT_ERROR if isinstance(err, BtfInputError) else EXIT_BUG)
    from .runs import summary  # noqa: PLC0415

    for line in summary(metrics, out):
        log.info("%s", line)
    log.info("run folder: %s", out)
    return metrics


#: Shown by ``btftorch --help``: what the tool does; the groups and examples are added.
HELP_HEAD = """btftorch {version}: a dense Bidirectional Texture Function (BTF) from a sparse set of photos of a
material, each with a known light and view direction (docs/CONVENTIONS.md). Training-free:
height from shading (or photometric stereo) recovers the relief, albedo and gloss; the BTF is made
for every wanted light and view by carrying the captured samples through that geometry, by
template-guided block copying, or by rendering the recovery; a new, statistically equivalent
surface of any size can be grown from the recovered height.

Usage: btftorch [GROUP=CHOICE ...] [KEY=VALUE ...]     (Hydra overrides; --multirun sweeps them)
       btftorch --version | --help | --hydra-help | --cfg job (print the composed config)
"""

HELP_EXAMPLES = """Examples:
  btftorch                                              # the default job: a synthetic stones tile, 24 samples
  btftorch dataset=folder dataset.path=CAPTURE          # your capture (RTI .lp, DiLiGenT, manifest.json, angle-named)
  btftorch dataset=folder dataset.path=CAPTURE dataset.lights=8   # keep 8 spread lights, predict the others
  btftorch stages=[btfsynth] from_run=RUN configs=ubo81 # the whole 81 x 81 BTF from an earlier run's recovery
  btftorch --multirun +experiment=suite hydra/launcher=joblib hydra.launcher.n_jobs=2   # the benchmark suite

Outputs: each run writes one folder, outputs/DATE/TIME-PID (hydra.run.dir=DIR to choose; a sweep:
outputs/multirun/DATE/TIME/N): samples/, hfs/ (height, albedo, normal maps and their pictures),
btfsynth/btf/ (the BTF: EXR images and manifest.json), metrics.json (every figure) and
summary.md (the key figures, the method chosen, warnings, the files to open); the log ends
with the same summary. A finished run of the same config is not run again (resume=false).
Your own configs: ./conf/GROUP/NAME.yaml of the folder you run from (e.g. conf/experiment/x.yaml
is +experiment=x). Other commands: btftorch-merge (join BTF shards), btftorch-report (a sweep's
report), btftorch-regress (the regression check), btftorch-export (a run's material for renderers).
"""

#: Config groups used by the packaged config itself, not chosen by a user.
_INTERNAL_GROUPS = ("preset_dataset",)


def config_groups(*folders: Path) -> dict[str, list[str]]:
    """The config groups of the given config folders and their choices (YAML files), in name
    order; Hydra's schema entries (structured configs, no file) are not choices."""
    groups: dict[str, set[str]] = {}
    for folder in folders:
        if not folder.is_dir():
            continue
        for sub in folder.iterdir():
            names = {f.stem for f in sub.glob("*.yaml")} if sub.is_dir() else set()
            if names and sub.name not in _INTERNAL_GROUPS:
                groups.setdefault(sub.name, set()).update(names)
    return {name: sorted(choices) for name, choices in sorted(groups.items())}


def help_page() -> str:
    """``btftorch --help``: what the tool does, its config groups and their choices (the
    packaged ones and ./conf's), examples, and where the outputs go."""
    from . import __version__  # noqa: PLC0415

    groups = config_groups(Path(_conf_path()), Path("conf"))
    width = max(len(g) for g in groups) + 2
    lines = [HELP_HEAD.format(version=__version__), "Groups (GROUP=CHOICE; an experiment as +experiment=NAME):"]
    for name, choices in groups.items():
        shown = ", ".join(choices) if len(choices) <= 8 else ", ".join(choices[:8]) + f", ... ({len(choices)} in all)"
        wrapped = textwrap.wrap(shown, 96 - width)
        lines += [f"  {name if i == 0 else '':<{width}}{part}" for i, part in enumerate(wrapped)]
    lines += [
        "",
        "Settings: KEY=VALUE of the groups' fields (btftorch --cfg job lists them all with their values).",
        "",
    ]
    return "\n".join(lines) + HELP_EXAMPLES


def _report(err: BaseException) -> int:
    """Say what ended the command outside a job's own report; returns the exit status."""
    if isinstance(err, KeyboardInterrupt):
        print("btftorch: interrupted", file=sys.stderr)
        return _EXIT_INTERRUPTED
    if isinstance(err, (CompactHydraException, OmegaConfBaseException, BtfInputError)):
        cause = f"\n{err.__cause__}" if isinstance(err.__cause__, OmegaConfBaseException) else ""
        print(f"btftorch: {err}{cause}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    if isinstance(err, ValueError) and not _job_started:  # Hydra's reading of the command line
        print(f"btftorch: {err} (btftorch --help)", file=sys.stderr)
        return EXIT_INPUT_ERROR
    if isinstance(err, OSError):  # Hydra's own writes: the run folder, its .hydra/ and log
        print(f"btftorch: cannot write the run folder: {err}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    traceback.print_exception(err)
    print("btftorch: this is a bug in btftorch; please report it with the traceback above", file=sys.stderr)
    return EXIT_BUG


def main() -> None:
    """Console entry point. A ./conf folder (user and experiment configs) joins the search path."""
    global _developer_errors
    if any(a in ("-h", "--help") for a in sys.argv[1:]):
        print(help_page())
        return
    if "--version" in sys.argv[1:]:
        from . import __version__  # noqa: PLC0415

        print(f"btftorch {__version__}")
        return
    register_configs()
    if os.path.isdir("conf") and not any(
        a in ("-cd", "--config-dir") or a.startswith("--config-dir=") for a in sys.argv[1:]
    ):
        sys.argv.insert(1, f"--config-dir={os.path.abspath('conf')}")
    # Hydra reports a config error itself, with exit status 1; told to raise it, it lets it end
    # here as every user mistake does.
    _developer_errors = os.environ.get("HYDRA_FULL_ERROR") == "1"
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        _main()
    except SystemExit:
        raise
    except BaseException as err:
        if _developer_errors:
            raise
        sys.exit(_report(err))
    if SweepFailures.failures:
        sys.exit(EXIT_BUG if any(f.bug for f in SweepFailures.failures) else EXIT_INPUT_ERROR)


def merge_main(argv: list[str] | None = None) -> int:
    """``btftorch-merge OUT FOLDER...``: join BTF folders (the shards of a multirun) into one."""
    import argparse  # noqa: PLC0415

    from .samplesets import merge_samplesets  # noqa: PLC0415

    parser = argparse.ArgumentParser(prog="btftorch-merge", description=merge_main.__doc__.split(": ", 1)[1])
    parser.add_argument("out", help="the folder to write (created)")
    parser.add_argument("folders", nargs="+", help="BTF or sample-set folders with a manifest.json")
    args = parser.parse_args(argv)
    return run_command(
        "btftorch-merge",
        lambda: merge_samplesets(args.folders, args.out),
        lambda count: f"{count} images from {len(args.folders)} folders in {args.out}",
    )


if __name__ == "__main__":
    main()
