"""Layers point down: every module of marl_sp imports alone, and its imports form no cycle (docs/design.md's
layers), with project imports at the top of a module, not hidden in functions, but in the entry points."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import marl_sp

PACKAGE = Path(marl_sp.__file__).resolve().parent
#: Functions that may import the project inside them: the console scripts and the apps' ``main``s.
ENTRY_MODULES = ("marl_sp.cli",)
ENTRY_FUNCTIONS = ("main",)


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


class _Imports(ast.NodeVisitor):
    """The project modules one module imports: (module, the function the import is in, or None)."""

    def __init__(self, module: str) -> None:
        self.module, self.functions, self.found = module, [], []

    def visit_FunctionDef(self, node: ast.FunctionDef | ast.AsyncFunctionDef) -> None:
        self.functions.append(node.name)
        self.generic_visit(node)
        self.functions.pop()

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        assert not node.level, f"{self.module}: a relative import; the project's are absolute"
        base = node.module
        for alias in node.names:
            self._add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base)

    def _add(self, target: str) -> None:
        if target.split(".")[0] != PACKAGE.name:
            return
        function = self.functions[0] if self.functions else None
        # importing a.b.c runs the packages a.b first, unless the importer is inside them already
        parts = target.split(".")
        for i in range(2, len(parts)):
            package = ".".join(parts[:i])
            if package in MODULES and not (self.module + ".").startswith(package + "."):
                self.found.append((package, function))
        self.found.append((target if target in MODULES else target.rpartition(".")[0], function))


def project_imports(module: str) -> list[tuple[str, str | None]]:
    visitor = _Imports(module)
    visitor.visit(ast.parse(MODULES[module].read_text(), str(MODULES[module])))
    return visitor.found


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph as its modules in order (the first repeated at the end), or None."""
    state: dict[str, str] = {}  # "open" while on the path, "done" after

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt, [*path, nxt])):
                return cycle
        state[node] = "done"
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start, [start])):
            return cycle
    return None


def test_the_project_imports_form_no_cycle_and_none_hides_in_a_function():
    graph = {m: {target for target, _ in project_imports(m) if target != m} for m in MODULES}
    assert graph["marl_sp.train"] >= {"marl_sp.config", "marl_sp.run"}  # the parser reads imports
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)
    hidden = {
        f"{m} imports {target} in {function}()": None
        for m in MODULES
        if m not in ENTRY_MODULES
        for target, function in project_imports(m)
        if function is not None and function not in ENTRY_FUNCTIONS
    }
    assert not hidden, "project imports inside functions (they belong at the top): " + "; ".join(hidden)


def test_the_cycle_finder_names_a_cycle_and_passes_a_layered_graph():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


# One fresh interpreter imports the third-party libraries once; each project module is then imported
# alone in a fork of it with no project module loaded (a python -c per module pays torch's import each).
IMPORT_ALONE = """
import importlib, os, sys
names = sys.argv[1:]
for name in names:
    importlib.import_module(name)
for name in [m for m in sys.modules if m.split(".")[0] == "marl_sp"]:
    del sys.modules[name]
failed = 0
for name in names:
    pid = os.fork()
    if pid == 0:
        try:
            importlib.import_module(name)
        except BaseException as err:
            print(f"{name} does not import alone: {type(err).__name__}: {err}", flush=True)
            os._exit(1)
        os._exit(0)
    failed += os.waitpid(pid, 0)[1] != 0
sys.exit(1 if failed else 0)
"""


@pytest.mark.slow  # make test at most 90 s; the import graph's test stays fast
def test_every_module_imports_alone():
    done = subprocess.run(
        [sys.executable, "-c", IMPORT_ALONE, *MODULES], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
