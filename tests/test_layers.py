"""The layout's layers (docs/development.md, "Layout"): each subpackage of ``solver`` imports
only from itself and the layers below it, so a module's imports say where it sits."""

from __future__ import annotations

import ast
import sys
from pathlib import Path
from types import FrameType

from solver.dp.table import Table
from solver.plan.relative import plan
from tests.conftest import DETOUR_START, ROOT

# what each part of the code may import, beside itself
ALLOWED = {
    "solver.model": set(),
    "solver.dp": {"solver.model"},
    "solver.nlp": {"solver.model"},
    "solver.plan": {"solver.model", "solver.dp", "solver.nlp"},
    "solver": {"solver.model", "solver.dp", "solver.nlp", "solver.plan"},  # cli, warm-up, figure
    "app": {"solver", "solver.model", "solver.dp", "solver.nlp", "solver.plan"},
    "references": {"solver.model"},
}


def _part(module: str) -> str:
    """The layer of a dotted module name: its subpackage of ``solver``, else its package."""
    names = module.split(".")
    if names[0] == "solver" and len(names) > 2:
        return ".".join(names[:2])
    if names[0] == "solver" and len(names) == 2 and f"solver.{names[1]}" in ALLOWED:
        return f"solver.{names[1]}"
    return names[0]


def _imports(source: Path) -> list[tuple[int, str]]:
    """The modules of this repository that ``source`` imports, with their lines."""
    found = []
    for node in ast.walk(ast.parse(source.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
    ours = [(line, m) for line, m in found if m.split(".")[0] in ("solver", "app", "references")]
    return [(line, m) for line, m in ours if m != "solver"]  # its version: open to every layer


def _module(source: Path) -> str:
    return ".".join(source.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def test_each_layer_imports_only_the_layers_below_it() -> None:
    wrong = []
    for package in ("solver", "app", "references"):
        for source in sorted((ROOT / package).rglob("*.py")):
            part = _part(_module(source))
            for line, imported in _imports(source):
                target = _part(imported)
                if target != part and target not in ALLOWED[part]:
                    wrong.append(f"{source.relative_to(ROOT)}:{line}: {part} imports {imported}")
    assert not wrong, "\n".join(wrong)


def test_the_layers_are_what_the_layout_says() -> None:
    """Every subpackage has its row, and the checker sees a real violation."""
    assert {p.name for p in (ROOT / "solver").iterdir() if (p / "__init__.py").exists()} == {
        "model", "dp", "nlp", "plan",
    }  # fmt: skip
    assert _part("solver.dp.table") == "solver.dp" and _part("solver.cli") == "solver"
    assert _part("solver.plan.memory") not in ALLOWED[_part("solver.dp.table")]  # upward
    assert _part("solver.nlp.sqp") not in ALLOWED[_part("solver.dp.backup")]  # sideways


def test_a_path_request_moves_down_the_layers(small_exact_table: Table) -> None:
    """A path request's calls between the product's modules, traced (``sys.setprofile``) from
    ``solver.plan.relative.plan`` on starts that restart and shift: none goes to a layer its
    caller may not import (a call up the layers), and within ``solver.plan`` they form no cycle
    but the callbacks that ``cores.each`` runs for its caller."""
    edges: set[tuple[str, str]] = set()

    def tracer(frame: FrameType, event: str, arg: object) -> None:
        if event == "call" and frame.f_back is not None:
            callee, caller = frame.f_code.co_filename, frame.f_back.f_code.co_filename
            if callee != caller and _ours(callee) and _ours(caller):
                edges.add((_module(Path(caller)), _module(Path(callee))))

    for start in [(0.81, 0.66, 0.35, -0.32), DETOUR_START, (0.0, 0.95, -1.5, 0.5)]:
        sys.setprofile(tracer)
        try:
            plan(small_exact_table, start)
        finally:
            sys.setprofile(None)
    assert {"solver.plan.relative", "solver.plan.strategy", "solver.nlp.polish"} <= {
        m for edge in edges for m in edge
    }
    up = [(a, b) for a, b in edges if _part(a) != _part(b) and _part(b) not in ALLOWED[_part(a)]]
    assert not up
    within = {(a, b) for a, b in edges if _part(a) == _part(b) == "solver.plan"}
    graph = {a: {b for c, b in within if c == a} for a, _ in within if a != "solver.plan.cores"}
    assert not _cycle(graph), within


def _ours(filename: str) -> bool:
    return filename.startswith(str(ROOT / "solver")) or filename.startswith(str(ROOT / "app"))


def _cycle(graph: dict[str, set[str]]) -> bool:
    """Whether the directed ``graph`` (node: its successors) has a cycle."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(node: str) -> bool:
        state[node] = 1
        for successor in graph.get(node, ()):
            if state.get(successor) == 1 or (successor not in state and visit(successor)):
                return True
        state[node] = 2
        return False

    return any(node not in state and visit(node) for node in list(graph))
