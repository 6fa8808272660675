"""Layers point down: pamerge's import graph has no cycle, backends know no episode loop, and no library
module imports the command line.

The graph is read from the source with :mod:`ast`, so it holds every import a module can make: at module
level, inside functions (lazy imports) and under ``if TYPE_CHECKING:``. An import of ``pamerge.a.b``
also imports the package ``pamerge.a`` (its ``__init__`` runs first), so that is an edge too; the root
package ``pamerge`` imports nothing at import time (checked below), so edges to it are left out.
Imports under ``TYPE_CHECKING`` never run: they count for the backend and command-line rules (a backend
that names the env in a type hint still knows the env) but not for cycles.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pamerge

PACKAGE = Path(pamerge.__file__).resolve().parent

# Known exceptions: (importer, imported) edges that break the rules and are allowed for now, each with a
# comment saying why and what removes it. Each entry must be an edge of the graph (a stale entry fails
# the test, so the list stays exact); the cycle and backend checks run on the graph without them. The
# last one (highway/drawing.py running an episode through pamerge.runner, which closed the cycle env ->
# highway -> drawing -> runner -> env) went when the episode frames moved to pamerge.frames.
KNOWN_EXCEPTIONS: set[tuple[str, str]] = set()

BACKENDS = ("pamerge.highway", "pamerge.sumo")
"""Packages that talk to one simulator each and know no episode loop and no env."""
ABOVE_BACKENDS = ("pamerge.runner", "pamerge.env", "pamerge.train", "pamerge.evaluate")
"""What a backend never imports."""


def _modules() -> dict[str, Path]:
    """``{dotted name: file}`` of every module of the package."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        found[".".join(parts)] = path
    return found


MODULES = _modules()


def _owner(name: str) -> str | None:
    """The module ``name`` (dotted) lives in: itself, or the nearest enclosing package/module."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes inside ``if TYPE_CHECKING:`` blocks."""
    inside: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                inside.update(id(n) for n in ast.walk(child))
    return inside


def _imports(module: str, path: Path) -> dict[str, bool]:
    """``{imported pamerge module: runs}`` of ``module``; ``runs`` is False when only imported under
    ``TYPE_CHECKING``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    typing_only = _type_checking_nodes(tree)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: dict[str, bool] = {}

    def add(target: str | None, node: ast.AST) -> None:
        if target is None or target == module:
            return
        runs = id(node) not in typing_only
        while target not in ("pamerge", module) and not module.startswith(target + "."):
            found[target] = found.get(target, False) or runs
            target = target.rpartition(".")[0]  # the packages above it are imported too

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "pamerge":
                    add(_owner(alias.name), node)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package of this module, level - 1 packages up
                up = package
                for _ in range(node.level - 1):
                    up = up.rpartition(".")[0]
                base = f"{up}.{base}" if base else up
            if base.split(".")[0] != "pamerge":
                continue
            for alias in node.names:
                full = f"{base}.{alias.name}"
                add(full if full in MODULES else _owner(base), node)
    return found


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _edges(*, typing_too: bool) -> set[tuple[str, str]]:
    return {(a, b) for a, out in GRAPH.items() for b, runs in out.items() if runs or typing_too}


def _cycle(edges: set[tuple[str, str]]) -> list[str] | None:
    """One cycle of the directed graph ``edges`` as a path ``[a, b, ..., a]``, or None."""
    succ: dict[str, list[str]] = {}
    for a, b in sorted(edges):
        succ.setdefault(a, []).append(b)
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in succ.get(node, []):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(succ):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_the_graph_is_read_from_the_source():
    # A few edges known to exist, at module level, lazily inside a function, and under TYPE_CHECKING.
    assert GRAPH["pamerge.train"]["pamerge.parallel"] is True
    assert GRAPH["pamerge.cli"]["pamerge.train"] is True  # inside _train
    assert GRAPH["pamerge.analysis"]["pamerge.record.trace"] is False  # TYPE_CHECKING only
    assert GRAPH["pamerge.analysis"]["pamerge.record"] is False  # its package, imported first
    assert _cycle({("a", "b"), ("b", "c"), ("c", "a")}) == ["a", "b", "c", "a"]
    assert _cycle({("a", "b"), ("b", "c")}) is None


def test_known_exceptions_are_still_edges():
    stale = KNOWN_EXCEPTIONS - _edges(typing_too=True)
    assert not stale, f"these imports are gone: remove them from KNOWN_EXCEPTIONS: {sorted(stale)}"


def test_no_import_cycle():
    cycle = _cycle(_edges(typing_too=False) - KNOWN_EXCEPTIONS)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_backends_know_no_episode_loop_and_no_env():
    bad = sorted(
        (a, b)
        for a, b in _edges(typing_too=True) - KNOWN_EXCEPTIONS
        if a.startswith(BACKENDS) and b.startswith(ABOVE_BACKENDS)
    )
    assert not bad, f"a backend imports what is above it: {bad}"


def test_library_modules_never_import_the_command_line():
    bad = sorted(a for a, b in _edges(typing_too=True) if b == "pamerge.cli" and a != "pamerge.cli")
    assert not bad, f"library modules import pamerge.cli: {bad}"


def test_the_package_imports_nothing_at_import_time():
    tree = ast.parse((PACKAGE / "__init__.py").read_text())
    top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert all(
        isinstance(n, ast.ImportFrom) and n.module in ("__future__", "typing") for n in top
    ), [ast.unparse(n) for n in top]
