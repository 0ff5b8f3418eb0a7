"""The package layout is the architecture (README, Layout): read from the source, not from a running import.

- `reftri.core` (frame, kinematics, sampling, regions, stats, tracker) imports nothing from `reftri.io`,
  `reftri.sim`, `reftri.analysis`, `reftri.cli` or `reftri.viz`: the kernel and the Tracker work without files
  and without a simulator;
- no two modules import each other in a circle (imports inside functions count too);
- no module is named like a standard-library module (`reftri/inspect.py` once shadowed `inspect` for every
  script run from that folder). The package `reftri.io` is the one exception, and cannot shadow: `io` is
  imported while the interpreter starts, before any sys.path entry is consulted.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path
from typing import Dict, List, Set

import reftri

PKG = Path(reftri.__file__).resolve().parent
LAYERS_BELOW_CORE = ("reftri.io", "reftri.sim", "reftri.analysis", "reftri.cli", "reftri.viz")


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> Dict[str, Path]:
    return {module_name(p): p for p in PKG.rglob("*.py")}


def imports_of(name: str, path: Path, known: Set[str]) -> Set[str]:
    """Modules of reftri that `path` imports (absolute or relative, at any depth of the file)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    found: Set[str] = set()

    def add(target: str) -> None:
        # the longest known module that `target` names (reftri.core.frame.Frame -> reftri.core.frame)
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target and target != name:
            found.add(target)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "reftri":
                    add(a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                if node.level > 1:
                    base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "reftri":
                continue
            for a in node.names:
                full = f"{mod}.{a.name}"
                add(full if full in known else mod)
    return found


def import_graph() -> Dict[str, Set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports_of(name, path, known) for name, path in mods.items()}


def test_core_imports_no_outer_layer():
    bad: List[str] = []
    for name, deps in import_graph().items():
        if name.startswith("reftri.core"):
            bad += [f"{name} imports {d}" for d in sorted(deps) if d.startswith(LAYERS_BELOW_CORE)]
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    graph = import_graph()
    # package __init__ files that only re-export their own submodules are not edges of a circle
    # (importing reftri.core.x runs reftri.core/__init__ first; that is Python's order, not a dependency)
    cycles: List[List[str]] = []
    state: Dict[str, int] = {}
    stack: List[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if d == "reftri" or (n == "reftri" and d.startswith("reftri.")):
                continue  # the top-level package re-exports the public interface
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_module_named_like_the_standard_library():
    stdlib = set(sys.stdlib_module_names)
    clash = sorted(n for n in modules() if n.rpartition(".")[2] in stdlib and n != "reftri.io")
    assert not clash, f"modules named like standard-library modules: {clash}"


def test_the_graph_sees_known_edges():
    """The rule tests could pass on an empty graph: check that real edges are found (relative and lazy)."""
    g = import_graph()
    assert "reftri.core.frame" in g["reftri.core.tracker"]
    assert "reftri.core.frame" in g["reftri.io.dumps"]
    assert "reftri.core.tracker" in g["reftri.sim.worker"]
    assert "reftri.analysis.methods._common" in g["reftri.analysis.methods.cg"]
