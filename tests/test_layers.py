"""The package's layers (docs/ARCHITECTURE.md): every import looks down or sideways, no cycle.

Read from the source (every import, at the top or inside a function), so a lazy import that
closes a cycle is caught as well.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "btftorch"

#: Top to bottom; a module may import its own layer and those below it.
LAYERS: list[tuple[str, set[str]]] = [
    (
        "commands",
        {"__main__", "app", "examples", "export", "report", "report_jobs", "report_charts", "regress"},
    ),
    ("pipeline", {"pipeline", "runs"}),
    ("stages", {"datasets", "hfs", "heightsynth", "btfsynth", "scene"}),
    (
        "methods",
        {
            "checks",
            "hfs_solver",
            "hfs_model",
            "heightsynth_sampler",
            "btfsynth_methods",
            "blockcopy",
            "references",
            "transfer",
            "interreflection",
            "oracle",
            "relight",
            "photometric",
            "integration",
            "configsets",
            "procedural",
            "surfaces",
            "viz",
            "regress_figures",
        },
    ),
    (
        "core",
        {
            "render",
            "maxmip",
            "maxlod",
            "march",
            "heightfield",
            "lod",
            "quadrics",
            "camera",
            "brdf",
            "metrics",
            "geometry",
            "io",
            "samplesets",
            "formats",
            "ubo2014",
            "dfmf",
            "progress",
        },
    ),
    ("foundations", {"config", "hfs_options", "conventions", "errors"}),
]
#: Modules allowed over MAX_LINES, and why.
LONG_MODULES = {"blockcopy": "one algorithm: multi-scale block matching and its candidate selection"}
MAX_LINES = 700


def _modules() -> dict[str, Path]:
    return {p.stem: p for p in PACKAGE.glob("*.py") if p.stem != "__init__"}


def _imports(path: Path, known: set[str]) -> set[str]:
    """The package modules `path` imports, wherever in the file."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1 or (node.module or "").startswith("btftorch"):
                parts = (node.module or "").split(".")
                module = parts[0] if node.level == 1 else (parts[1] if len(parts) > 1 else "")
                found.update([module] if module else [a.name for a in node.names])
        elif isinstance(node, ast.Import):
            found.update(a.name.split(".")[1] for a in node.names if a.name.startswith("btftorch."))
    return {m for m in found if m in known and m != path.stem}


def _layer_of() -> dict[str, int]:
    return {m: i for i, (_, members) in enumerate(LAYERS) for m in members}


def test_every_module_has_a_layer():
    layer = _layer_of()
    assert sorted(set(_modules()) - set(layer)) == [], "add the new module to LAYERS (and docs/ARCHITECTURE.md)"
    assert sorted(set(layer) - set(_modules())) == [], "a module in LAYERS no longer exists"


@pytest.mark.parametrize("name", sorted(_modules()))
def test_imports_look_down(name):
    layer, modules = _layer_of(), _modules()
    upward = sorted(m for m in _imports(modules[name], set(modules)) if layer[m] < layer[name])
    assert upward == [], f"{name} ({LAYERS[layer[name]][0]}) imports a layer above it: {upward}"


def test_no_import_cycle():
    modules = _modules()
    graph = {name: _imports(path, set(modules)) for name, path in modules.items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = path[path.index(nxt) :] + [nxt] if nxt in path else [node, nxt]
                raise AssertionError(f"import cycle: {' -> '.join(cycle)}")
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


def test_modules_stay_readable_in_size():
    long = {
        name: n
        for name, path in _modules().items()
        if (n := len(path.read_text().splitlines())) > MAX_LINES and name not in LONG_MODULES
    }
    assert long == {}, f"split these modules (or say in LONG_MODULES why one algorithm needs the length): {long}"


def test_the_cycle_check_finds_a_cycle(tmp_path):
    # the checker itself: two modules importing each other, one lazily inside a function
    (tmp_path / "a.py").write_text("from .b import f\n")
    (tmp_path / "b.py").write_text("def f():\n    from .a import g\n")
    assert _imports(tmp_path / "a.py", {"a", "b"}) == {"b"}
    assert _imports(tmp_path / "b.py", {"a", "b"}) == {"a"}
