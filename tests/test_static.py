"""ruff (lint and format), mypy and hadolint over the code, as part of the test run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT

PATHS = ["app", "solver", "references", "tests", "benchmarks"]


def _run(*command: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("args", [["check", *PATHS], ["format", "--check", *PATHS]])
def test_ruff(args: list[str]) -> None:
    result = _run(sys.executable, "-m", "ruff", *args)
    assert result.returncode == 0, result.stdout + result.stderr


def test_mypy() -> None:
    result = _run(sys.executable, "-m", "mypy")
    assert result.returncode == 0, result.stdout + result.stderr


def test_hadolint() -> None:
    hadolint = Path(sys.executable).parent / "hadolint"
    result = _run(str(hadolint), "Dockerfile")
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_app_never_imports_what_builds_tables() -> None:
    code = (
        "import sys, app.main\n"
        "bad = [m for m in sys.modules if m.startswith('references')"
        " or m in ('solver.dp.backup', 'solver.dp.build')]\n"
        "assert not bad, bad\n"
    )
    result = _run(sys.executable, "-c", code)
    assert result.returncode == 0, result.stdout + result.stderr


def test_compiled_code_needs_no_scipy() -> None:
    """The service and the image install no SciPy, and numba compiles ``@``, ``np.dot`` and
    ``np.linalg`` into calls to BLAS and LAPACK that it finds through SciPy (the image's build
    failed on it once): the modules of compiled code use none of them (``solver.nlp.linalg``
    has the loops they need)."""
    import ast

    compiled = [
        path.relative_to(ROOT / "solver").with_suffix("").as_posix()
        for path in sorted((ROOT / "solver").rglob("*.py"))
        if "\nimport numba\n" in path.read_text()
    ]
    assert "dp/interpolated" in compiled and "nlp/sqp" in compiled
    for name in compiled:
        tree = ast.parse((ROOT / "solver" / f"{name}.py").read_text())
        for node in ast.walk(tree):
            assert not isinstance(node, ast.BinOp | ast.AugAssign) or not isinstance(
                node.op, ast.MatMult
            ), f"solver/{name}.py:{node.lineno}: '@'"
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
                used = f"{node.value.id}.{node.attr}"
                assert used not in ("np.dot", "np.linalg"), (
                    f"solver/{name}.py:{node.lineno}: {used}"
                )
