"""Every command README.md documents runs from a clone: no ../shared, no real captures.

The README's ```bash blocks are parsed, every line whose program is a btftorch command is
taken (``\\`` continuations joined, ``.venv/bin/`` dropped, comments cut) and run by bash as
written, in a fresh folder and in the order of its block, with the overrides of TINY appended
to make it seconds. ``$BTFTORCH_DATA`` is a folder holding synthetic captures in the real
layouts (make_rti_capture, and a DiLiGenT folder made from one), so the data commands run too.
A command that TINY does not cover fails the test: a README and its test cannot drift apart.
"""

from __future__ import annotations

import importlib
import os
import re
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import torch

from btftorch import io
from btftorch.examples import LP_NAME, make_rti_capture

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PYPROJECT = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
#: The programs the README may call: pyproject's console scripts (name -> module:function). Read
#: by pattern, not tomllib, which Python 3.10 lacks.
SCRIPTS: dict[str, str] = dict(
    re.findall(r'^([\w-]+) = "([\w.]+:\w+)"$', PYPROJECT.split("[project.scripts]")[1].split("\n[")[0], flags=re.M)
)

#: A synthetic job of 16 x 16 texels, 4 samples, 9 configurations, 3 L-BFGS iterations.
SYNTH = (
    "dataset.size=[16,16] dataset.samples.count=4 configs=ubo81:729 solver.max_iter=3 solver.specular=off "
    "btfsynth.method=render heightsynth.size=[16,16]"
)
#: ... its dataset stage only: for commands about what the samples are.
SAMPLES = f"{SYNTH} stages=[dataset]"
#: A capture of the test's data folder (24 x 24 texels) as it is.
FOLDER = "dataset.downsample=1 configs=ubo81:729 btfsynth.method=render heightsynth.size=[16,16]"
#: A joblib sweep of one job (or a few tiny ones) in one worker: no second process to start.
ONE_WORKER = "hydra.launcher.n_jobs=1"
#: One suite entry at preset fast, tiny.
SUITE = f"suite=stones_diffuse preset=fast {SYNTH} {ONE_WORKER}"
#: Slurm is absent here and in CI: these commands are listed, and skipped with this reason.
SLURM = "needs a Slurm cluster (hydra/launcher=submitit_slurm)"

#: README commands whose exit status 1 is a verdict, not a failure to run, and the line that shows
#: the verdict was reached: btftorch-regress exits 1 when a figure moved past its tolerance against
#: the committed reference, which CI's own regress step judges; here it must run and compare.
VERDICTS = {"btftorch-regress": " figures: "}

#: README command (a prefix of it; the longest prefix wins) -> what makes it tiny.
TINY: dict[str, str] = {
    "btftorch-example data/rti/example": "--size 24 --lights 8",
    "btftorch dataset=folder dataset.path=data/rti/example": FOLDER,
    "btftorch dataset.family=weave": SAMPLES,
    "btftorch dataset.brdf.specular=0.4": SAMPLES,
    "btftorch hydra.run.dir=outputs/mine": SYNTH,  # the next commands read its truth and its recovery
    "btftorch-export": "",
    "btftorch dataset=heightmap": "dataset.samples.count=4 configs=ubo81:729 stages=[dataset]",
    "btftorch stages=[dataset,hfs] hydra.run.dir=outputs/mat": SYNTH,
    # the sweep folder the merge command names, placeholders and all
    "btftorch --multirun stages=[btfsynth] from_run=outputs/mat": (
        f"configs=ubo81:729 btfsynth.method=render hydra.sweep.dir=outputs/multirun/DATE/TIME {ONE_WORKER}"
    ),
    "btftorch-merge": "",
    "btftorch --multirun dataset.family=bumps,stones": f"dataset.family=stones {SAMPLES} {ONE_WORKER}",
    "btftorch --multirun +experiment=families hydra/launcher=joblib": f"dataset.family=stones {SAMPLES} {ONE_WORKER}",
    "btftorch --multirun +experiment=families hydra/launcher=submitit_slurm": SLURM,
    "btftorch --multirun +experiment=suite hydra/launcher=joblib": SUITE,
    # composes the glob and the presets; the stages' run is the suite command's above
    "btftorch --multirun 'suite=glob(*_glossy*)'": f"suite=stones_glossy preset=fast {SAMPLES} {ONE_WORKER}",
    "btftorch --multirun +experiment=suite hydra/launcher=submitit_slurm": SLURM,
    # run for the loop's first value (noise): one of its levels, at preset fast
    "btftorch --multirun +experiment=stability_$f": f"dataset.noise=0.01 preset=fast {SYNTH} {ONE_WORKER}",
    "btftorch-report": "",
    "btftorch-regress": "--jobs grooves_diffuse_fast --out outputs/regress/tiny",
    # the reference rewritten is the workspace's copy, from the run the command before made
    "btftorch-regress --update": "--from outputs/regress/tiny --reference regression_reference.json",
    "btftorch dataset=folder dataset.path=$BTFTORCH_DATA/rti/item1": FOLDER,
    "btftorch dataset=folder dataset.path=$BTFTORCH_DATA/diligent/pot2": FOLDER,
    "btftorch suite=item1 preset=fast": FOLDER,
}


@dataclass
class Block:
    """One ```bash block: its commands in order, the section it is in, and the variables of a
    ``for VAR in A B ...`` loop around them (bound to the first value: one pass is the check)."""

    section: str
    commands: list[str] = field(default_factory=list)
    loop: dict[str, str] = field(default_factory=dict)


def _logical_lines(body: str) -> list[str]:
    """The block's lines with ``\\`` continuations joined."""
    return re.sub(r"\\\n\s*", " ", body).splitlines()


def _command(line: str) -> str | None:
    """The btftorch command a line runs (comment cut, ``.venv/bin/`` dropped), else None."""
    line = re.sub(r"\s+#.*$", "", line).strip()
    line = re.sub(r"^\.venv/bin/", "", line)
    return line if line.split(" ", 1)[0].startswith("btftorch") else None


def readme_blocks() -> list[Block]:
    """The README's bash blocks that run a btftorch command, with the heading above each."""
    blocks, section = [], ""
    for part in re.split(r"(```bash\n.*?```)", README.read_text(encoding="utf-8"), flags=re.S):
        if not part.startswith("```bash"):
            headings = re.findall(r"^#+ (.+)$", part, flags=re.M)
            section = headings[-1] if headings else section
            continue
        block = Block(section)
        for line in _logical_lines(part[len("```bash\n") : -3]):
            loop = re.match(r"\s*for (\w+) in (\S+)", line)
            if loop:
                block.loop[loop[1]] = loop[2]
            elif (command := _command(line)) is not None:
                block.commands.append(command)
        if block.commands:
            blocks.append(block)
    return blocks


def tiny(command: str) -> str | None:
    """TINY's overrides for `command` (its longest prefix there), or None when none covers it."""
    prefixes = [p for p in TINY if command.startswith(p)]
    return TINY[max(prefixes, key=len)] if prefixes else None


BLOCKS = readme_blocks()
COMMANDS = [c for b in BLOCKS for c in b.commands]


def test_tiny_covers_every_readme_command_and_nothing_else():
    missing = [c for c in COMMANDS if tiny(c) is None]
    assert not missing, f"README commands without tiny overrides in TINY (add them): {missing}"
    stale = [p for p in TINY if not any(c.startswith(p) for c in COMMANDS)]
    assert not stale, f"TINY entries that no README command starts with (remove them): {stale}"
    unknown = sorted({c.split(" ", 1)[0] for c in COMMANDS} - set(SCRIPTS))
    assert not unknown, f"README commands that pyproject.toml's [project.scripts] does not install: {unknown}"


def _diligent(capture: Path, out: Path) -> None:
    """The DiLiGenT layout of an RTI capture: linear 16-bit PNGs, filenames.txt,
    light_directions.txt, light_intensities.txt (white), a full mask.png."""
    rows = [line.split() for line in (capture / LP_NAME).read_text().splitlines()[1:]]
    names = [f"{i:03d}.png" for i in range(1, len(rows) + 1)]
    for name, row in zip(names, rows):
        io.write_image(out / name, io.read_image(capture / row[0]), bits=16, srgb=False)
    io.write_image(out / "mask.png", torch.ones(1, *io.read_image(out / names[0]).shape[-2:]))
    (out / "filenames.txt").write_text("".join(f"{n}\n" for n in names))
    (out / "light_directions.txt").write_text("".join(" ".join(r[1:]) + "\n" for r in rows))
    (out / "light_intensities.txt").write_text("1 1 1\n" * len(rows))


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """A $BTFTORCH_DATA holding what the README names: RTI captures and a DiLiGenT object."""
    root = tmp_path_factory.mktemp("data")
    for item, lights in (("example", 12), ("item1", 16)):
        make_rti_capture(root / "rti" / item, size=(24, 24), lights=lights, seed=len(item))
    _diligent(root / "rti" / "item1", root / "diligent" / "pot2")
    return root


@pytest.fixture(scope="module")
def bin_dir(tmp_path_factory) -> Path:
    """The console scripts as pip writes them, for this interpreter (no reinstall needed
    when pyproject gains one)."""
    folder = tmp_path_factory.mktemp("bin")
    for name, target in SCRIPTS.items():
        module, func = target.split(":")
        script = folder / name
        script.write_text(
            textwrap.dedent(f"""\
                #!{sys.executable}
                import sys
                from {module} import {func}
                sys.argv[0] = {name!r}
                sys.exit({func}())
            """)
        )
        script.chmod(0o755)
    return folder


def _run(command: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", "-c", command], cwd=cwd, env=env, capture_output=True, text=True, timeout=600, check=False
    )


def _env(bin_dir: Path, data: Path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    env.update(PATH=f"{bin_dir}{os.pathsep}{env['PATH']}", BTFTORCH_DATA=str(data), OMP_WAIT_POLICY="PASSIVE")
    return {**env, **extra}


def _workspace(tmp_path: Path, data: Path) -> Path:
    """A fresh folder to run a block in: ./data is $BTFTORCH_DATA (the default), and a copy
    of the regression reference for the command that rewrites one."""
    ws = tmp_path / "ws"
    shutil.copytree(data, ws / "data")
    shutil.copy(ROOT / "btftorch" / "regression_reference.json", ws)
    return ws


def _run_block(block: Block, root: Path, data: Path, bin_dir: Path) -> str | None:
    """Run a block's commands in order in a fresh folder; what the first failure said, or None."""
    ws = _workspace(root, data)
    env = _env(bin_dir, ws / "data", **block.loop)
    for command in block.commands:
        overrides = tiny(command)
        if overrides is None:
            return f"no tiny overrides for README command {command!r} (add it to TINY)"
        if overrides == SLURM:
            continue
        res = _run(f"{command} {overrides}", ws, env)
        verdict = res.returncode == 1 and command in VERDICTS and VERDICTS[command] in res.stdout
        if res.returncode != 0 and not verdict:
            return f"{command} {overrides}\nexit {res.returncode}\n{res.stdout[-3000:]}{res.stderr[-3000:]}"
    return None


#: Blocks of 15 s and more here (several jobs, multiruns, a regress job).
SLOW_SECTIONS = ("Using it", "A large BTF, in shards", "The benchmark suite, presets, report and regression check")


@pytest.mark.parametrize(
    "block",
    [pytest.param(b, marks=[pytest.mark.slow] if b.section in SLOW_SECTIONS else []) for b in BLOCKS],
    ids=[f"{i}-" + re.sub(r"\W+", "-", b.section.lower()).strip("-") for i, b in enumerate(BLOCKS)],
)
def test_readme_block_runs(block, tmp_path, data, bin_dir):
    failure = _run_block(block, tmp_path, data, bin_dir)
    assert failure is None, failure


@pytest.mark.parametrize("command", [c for c in COMMANDS if tiny(c) == SLURM])
def test_slurm_commands(command):
    pytest.skip(f"{SLURM}: {command}")


def _entry(program: str):
    """The function a console script calls."""
    module, func = SCRIPTS[program].split(":")
    return getattr(importlib.import_module(module), func)


def test_help_and_version(monkeypatch, capsys):
    """In this process (the block tests run the installed form): each program's own help."""
    version = re.search(r'^version = "(.+)"$', PYPROJECT, flags=re.M)[1]
    monkeypatch.setattr(sys, "argv", ["btftorch", "--version"])
    _entry("btftorch")()
    assert capsys.readouterr().out.strip() == f"btftorch {version}"
    monkeypatch.setattr(sys, "argv", ["btftorch", "--help"])
    _entry("btftorch")()
    page = capsys.readouterr().out
    assert all(group in page for group in ("dataset", "solver", "preset", "suite"))
    for program in sorted({c.split(" ", 1)[0] for c in COMMANDS} - {"btftorch"}):
        monkeypatch.setattr(sys, "argv", [program, "--help"])
        with pytest.raises(SystemExit) as end:
            _entry(program)(["--help"])
        assert end.value.code == 0 and capsys.readouterr().out.startswith(f"usage: {program}"), program
