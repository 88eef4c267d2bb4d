"""The import structure of `pointocc.data` and of the runtime: every module imports on its own,
imports run one way.

The checks:
    - each module imports in a fresh interpreter, alone (an import cycle that only bites in one
      import order fails here);
    - the static import graph of `pointocc/data/*.py`, module-level and function-level imports
      both, has no cycle, and no reader imports the spec parser `sources.py` back;
    - the same graph of `runtime/` (`pointocc_runtime`, its `recording` package included) has no
      cycle: the pipeline at the bottom, the tuner and the benchmark on it, the stream beside
      it (it drives any pipeline it is given and never imports the module).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "pointocc" / "data"
PACKAGE = "pointocc.data"
RUNTIME = REPO / "runtime"
RUNTIME_PACKAGE = "pointocc_runtime"


def module_name(path: Path, root: Path = DATA, package: str = PACKAGE) -> str:
    """`package` for root's __init__.py, else `package.<sub>.<stem>` of the file under root."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([package, *parts])


MODULES = sorted(module_name(p) for p in DATA.glob("*.py"))
RUNTIME_MODULES = sorted(module_name(p, RUNTIME, RUNTIME_PACKAGE) for p in RUNTIME.rglob("*.py"))


def imported_modules(
    path: Path, modules: set[str], root: Path = DATA, package: str = PACKAGE
) -> set[str]:
    """The modules among `modules` that the file imports anywhere (top level or in a function).

    Relative imports resolve against the file's package; `from . import x` names the module
    `x`, `from .x import y` the module `x` (or `x.y` where that is a module).
    """
    here = module_name(path, root, package)
    package = here if path.stem == "__init__" else here.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module or ""
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        for name in targets:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name and name != here:
                found.add(name)
    return found


def import_graph(root: Path = DATA, package: str = PACKAGE) -> dict[str, set[str]]:
    """module -> the modules of the same package (root's files, sub-packages included) it
    imports."""
    files = sorted(root.rglob("*.py"))
    modules = {module_name(p, root, package) for p in files}
    return {
        module_name(p, root, package): imported_modules(p, modules, root, package) for p in files
    }


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module `start` imports, directly or through others."""
    seen, todo = set(), [start]
    while todo:
        for nxt in graph.get(todo.pop(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle [a, b, ..., a] of the graph, or None (depth-first search)."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_find_cycle_reports_a_cycle_and_accepts_a_chain():
    chain = {"a": {"b"}, "b": {"c"}, "c": set()}
    assert find_cycle(chain) is None
    assert find_cycle({**chain, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"a"}}) == ["a", "a"]


def test_imported_modules_sees_function_level_and_relative_imports(tmp_path):
    reader = tmp_path / "reader.py"
    reader.write_text(
        "from .types import Frame\n"
        "def f():\n"
        "    from . import grid\n"
        "    import pointocc.data.sources\n"
        "    from pointocc import data\n"
    )
    modules = {f"{PACKAGE}.{m}" for m in ("reader", "types", "grid", "sources")} | {PACKAGE}
    assert imported_modules(reader, modules, tmp_path, PACKAGE) == {
        f"{PACKAGE}.types",
        f"{PACKAGE}.grid",
        f"{PACKAGE}.sources",
        PACKAGE,
    }


def test_data_import_graph_has_no_cycle():
    graph = import_graph()
    # The graph is not trivially empty: the spec parser imports the readers.
    assert f"{PACKAGE}.nuscenes" in graph[f"{PACKAGE}.sources"]
    cycle = find_cycle(graph)
    assert cycle is None, f"pointocc/data imports in a circle: {' -> '.join(cycle)}"


def test_only_the_spec_parser_opens_the_readers():
    """`sources.py` imports the readers; no module of pointocc/data imports `sources.py`."""
    graph = import_graph()
    importers = sorted(m for m, deps in graph.items() if f"{PACKAGE}.sources" in deps)
    assert importers == [], f"{importers} import {PACKAGE}.sources; import {PACKAGE}.types instead"
    assert {f"{PACKAGE}.nuscenes", f"{PACKAGE}.occ3d", f"{PACKAGE}.synthetic"} <= graph[
        f"{PACKAGE}.sources"
    ]


def test_runtime_import_graph_has_no_cycle():
    graph = import_graph(RUNTIME, RUNTIME_PACKAGE)
    assert "pointocc_runtime.recording.bag" in graph  # sub-packages are in it
    cycle = find_cycle({m: d - {RUNTIME_PACKAGE} for m, d in graph.items()})
    assert cycle is None, f"runtime/ imports in a circle: {' -> '.join(cycle)}"
    # the package's __init__ gathers the names; no module imports it back
    importers = sorted(m for m, deps in graph.items() if RUNTIME_PACKAGE in deps)
    assert importers == [], f"{importers} import the package; import its modules instead"


def test_the_pipeline_is_below_the_tuner_the_benchmark_and_the_stream():
    graph = import_graph(RUNTIME, RUNTIME_PACKAGE)
    p = "pointocc_runtime."
    below = reachable(graph, p + "pipeline")
    assert not below & {p + "tune", p + "bench"}, "the pipeline imports the tuner or the bench"
    assert p + "pipeline" in graph[p + "tune"] and p + "pipeline" in graph[p + "bench"]
    # the stream answers through `labels`, never through the pipeline module
    assert p + "pipeline" not in reachable(graph, p + "stream")


@pytest.mark.parametrize("module", MODULES + RUNTIME_MODULES)
def test_module_imports_alone_in_a_fresh_interpreter(module):
    result = subprocess.run(
        [sys.executable, "-c", f"import {module}"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, f"import {module} failed:\n{result.stderr[-2000:]}"
