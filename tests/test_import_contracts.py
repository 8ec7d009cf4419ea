"""Import contracts over the real import graph: which room of the project may import which.

The graph is read from the source with ``ast`` (every ``import`` and ``from ... import``, also
those inside functions), so a contract holds for code paths no test runs. Each test names the
offending imports as ``module -> imported (file:line)``. docs/ARCHITECTURE.md lists the rooms.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]
#: The project's top-level packages (pyproject.toml's packages, by their top name).
PACKAGES = ("protocol", "viewsynth", "pipeline", "nodes", "bench", "sim", "web")


@dataclass(frozen=True)
class Import:
    """One import statement's target: ``importer`` imports ``imported`` at ``path:line``."""

    importer: str
    imported: str
    path: str
    line: int
    lazy: bool  # inside a function body: runs only when that function is called

    def __str__(self) -> str:
        return f"{self.importer} -> {self.imported} ({self.path}:{self.line}{', lazy' if self.lazy else ''})"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def project_modules() -> dict[str, Path]:
    """Every module of the project's packages, by dotted name."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            out[_module_name(path)] = path
    return out


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports_of(module: str, path: Path) -> list[Import]:
    tree = ast.parse(path.read_text(), str(path))
    modules = project_modules()
    rel = str(path.relative_to(ROOT))
    out: list[Import] = []

    def visit(node: ast.AST, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                out.extend(Import(module, a.name, rel, child.lineno, lazy) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = _resolve(module, path.name == "__init__.py", child)
                for a in child.names:
                    # ``from pkg import sub`` imports the module pkg.sub when there is one
                    target = f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                    out.append(Import(module, target, rel, child.lineno, lazy))
            visit(child, inner)

    visit(tree, False)
    return out


@cache
def import_graph() -> tuple[Import, ...]:
    return tuple(imp for mod, path in project_modules().items() for imp in _imports_of(mod, path))


def _under(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _offending(importers: tuple[str, ...], forbidden: tuple[str, ...], *, module_level_only: bool = False) -> list[str]:
    return list(dict.fromkeys(str(i) for i in import_graph()
                              if _under(i.importer, importers) and _under(i.imported, forbidden)
                              and not (module_level_only and i.lazy)))


def _cycles(edges: dict[str, dict[str, Import]]) -> list[list[Import]]:
    """One cycle (as its chain of imports) per strongly connected component of the graph (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def strongconnect(v: str) -> None:  # recursion depth is bounded by the module count (~100)
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, {}):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in edges.get(v, {}):
                components.append(comp)

    for v in sorted(edges):
        if v not in index:
            strongconnect(v)
    cycles = []
    for comp in components:
        members, start = set(comp), min(comp)
        # breadth-first from start back to start inside the component: the shortest cycle through it
        prev: dict[str, Import] = {}
        frontier, seen, found = [start], {start}, None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w, imp in sorted(edges.get(v, {}).items()):
                    if w == start:
                        found = imp
                        break
                    if w in members and w not in seen:
                        seen.add(w)
                        prev[w] = imp
                        nxt.append(w)
                if found:
                    break
            frontier = nxt
        chain = [found]
        while chain[0].importer != start:
            chain.insert(0, prev[chain[0].importer])
        cycles.append(chain)
    return cycles


def project_edges(include_lazy: bool = False, within: tuple[str, ...] = PACKAGES) -> dict[str, dict[str, Import]]:
    """Imports between project modules under ``within`` (first statement per pair); module-level
    only unless ``include_lazy``."""
    modules = project_modules()
    edges: dict[str, dict[str, Import]] = {}
    for i in import_graph():
        if (include_lazy or not i.lazy) and i.imported in modules and i.imported != i.importer \
                and _under(i.importer, within) and _under(i.imported, within):
            edges.setdefault(i.importer, {}).setdefault(i.imported, i)
    return edges


def test_the_graph_is_read():
    """The walk finds the project's modules and a known import, so an empty graph cannot pass."""
    assert "viewsynth.camera" in project_modules() and "protocol.messages" in project_modules()
    assert any(i.importer == "viewsynth.sfm" and i.imported == "viewsynth.camera" for i in import_graph())
    assert any(i.lazy for i in import_graph())


def test_viewsynth_and_protocol_import_no_processes_stages_benches_or_zenoh():
    bad = _offending(("viewsynth", "protocol"), ("nodes", "pipeline", "bench", "zenoh"))
    assert not bad, "viewsynth/ and protocol/ are pure; forbidden imports:\n" + "\n".join(bad)


def test_pipeline_imports_no_zenoh_and_no_nodes():
    bad = _offending(("pipeline",), ("zenoh", "nodes"))
    assert not bad, "pipeline/ runs without Zenoh and without the processes; forbidden imports:\n" + "\n".join(bad)


def test_nodes_and_pipeline_import_sim_only_lazily():
    bad = _offending(("nodes", "pipeline"), ("sim",), module_level_only=True)
    assert not bad, ("nodes/ and pipeline/ reach the simulator only inside the function that is asked for it "
                     "(camera --source sim / --sim-profile, host --sim-truth, demo); module-level imports:\n"
                     + "\n".join(bad))


def test_sim_imports_only_protocol_and_viewsynth():
    bad = _offending(("sim",), tuple(p for p in PACKAGES if p not in ("sim", "protocol", "viewsynth")))
    assert not bad, "sim/ builds on protocol/ and viewsynth/ only; forbidden imports:\n" + "\n".join(bad)


def _cycle_text(cycles: list[list[Import]]) -> str:
    return "\n".join("  " + " -> ".join([c[0].importer] + [f"{i.imported} ({i.path}:{i.line})" for i in c])
                     for c in cycles)


def test_no_import_cycles():
    cycles = _cycles(project_edges())
    assert not cycles, "module-level import cycles:\n" + _cycle_text(cycles)


def test_no_import_cycles_in_the_pure_rooms_not_even_lazy_ones():
    """viewsynth/, protocol/ and sim/ are layered: a lazy import must not close a circle either
    (viewsynth.camera <-> viewsynth.importers was one)."""
    cycles = _cycles(project_edges(include_lazy=True, within=("viewsynth", "protocol", "sim")))
    assert not cycles, "import cycles (lazy imports included):\n" + _cycle_text(cycles)
