"""The layout's layers (docs/development.md, "Layout"): each subpackage of ``solver`` imports
only from itself and the layers below it, so a module's imports say where it sits."""

from __future__ import annotations

import ast
from pathlib import Path

from tests.conftest import ROOT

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
