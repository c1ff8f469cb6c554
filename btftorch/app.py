"""The ``btftorch`` command: a Hydra application over :func:`btftorch.pipeline.run`.

It only builds the config and calls the pipeline. User mistakes end in one message and exit
status 2, without a traceback; in a multirun the failing job is logged and the sweep goes on.
"""

from __future__ import annotations

import os

# torch's OpenMP workers spin while idle by default; on small shared machines that makes
# every short op wait for a descheduled thread (measured 10-100x slower on 2 cores).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import logging  # noqa: E402
import sys  # noqa: E402

import hydra  # noqa: E402
from hydra.core.config_store import ConfigStore  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from . import config as schemas  # noqa: E402
from .errors import BtfInputError  # noqa: E402

log = logging.getLogger("btftorch")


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
    """The composed Hydra config as the pipeline's plain dataclasses."""
    return OmegaConf.to_object(cfg)


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def _main(cfg: DictConfig) -> dict | None:
    from .pipeline import run  # noqa: PLC0415 - torch loads after the environment is set

    out = HydraConfig.get().runtime.output_dir
    try:
        metrics = run(to_config(cfg), out)
    except BtfInputError as err:
        log.error("%s", err)
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            return None
        sys.exit(2)
    except Exception:
        # Hydra drops the traceback of a failing sweep job; keep it in the job's log.
        log.exception("the run failed (metrics.json records the stage)")
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            return None
        raise
    log.info("run folder: %s", out)
    return metrics


def main() -> None:
    """Console entry point. A ./conf folder (user and experiment configs) joins the search path."""
    register_configs()
    if os.path.isdir("conf") and not any(a in ("-cd", "--config-dir") or a.startswith("--config-dir=")
                                         for a in sys.argv[1:]):
        sys.argv.insert(1, f"--config-dir={os.path.abspath('conf')}")
    _main()


def merge_main(argv: list[str] | None = None) -> int:
    """``btftorch-merge OUT FOLDER...``: join BTF folders (the shards of a multirun) into one."""
    import argparse  # noqa: PLC0415

    from .io import merge_samplesets  # noqa: PLC0415

    parser = argparse.ArgumentParser(prog="btftorch-merge", description=merge_main.__doc__.split(": ", 1)[1])
    parser.add_argument("out", help="the folder to write (created)")
    parser.add_argument("folders", nargs="+", help="BTF or sample-set folders with a manifest.json")
    args = parser.parse_args(argv)
    try:
        count = merge_samplesets(args.folders, args.out)
    except BtfInputError as err:
        print(f"btftorch-merge: {err}", file=sys.stderr)
        return 2
    print(f"{count} images from {len(args.folders)} folders in {args.out}")
    return 0


if __name__ == "__main__":
    main()
