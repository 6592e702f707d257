"""numba's cache folder is named by the compiled modules' sources (``solver/__init__.py``): an
edit to any of them (one whose code others inline) or a move leads to a fresh folder, so no stale
compiled code is run; an edit elsewhere keeps the folder and its compiled code."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT


def _cache_dir(package_parent: Path, cache_home: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env |= {"XDG_CACHE_HOME": str(cache_home), "PYTHONPATH": str(package_parent)}
    code = "import os, solver; print(os.environ['NUMBA_CACHE_DIR'], solver.__file__)"
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=package_parent,  # "-c" puts the working directory first on the path
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    folder, source = result.stdout.split()
    assert Path(source).parent == package_parent / "solver"  # the copy, not the checkout
    return folder


def test_an_edit_to_compiled_code_is_never_served_from_the_old_cache(tmp_path: Path) -> None:
    shutil.copytree(
        ROOT / "solver", tmp_path / "solver", ignore=shutil.ignore_patterns("__pycache__")
    )
    cache_home = tmp_path / "cache"
    first = _cache_dir(tmp_path, cache_home)
    assert first.startswith(str(cache_home / "sphere-dp" / "numba"))
    assert _cache_dir(tmp_path, cache_home) == first  # the same sources: the same folder

    with (tmp_path / "solver" / "dp" / "progress.py").open("a") as f:  # no compiled code in it
        f.write("\n# an edit\n")
    assert _cache_dir(tmp_path, cache_home) == first

    with (tmp_path / "solver" / "model" / "dynamics.py").open("a") as f:  # inlined into the kernels
        f.write("\n# an edit\n")
    edited = _cache_dir(tmp_path, cache_home)
    assert edited != first and Path(edited).parent == Path(first).parent

    nlp = tmp_path / "solver" / "nlp"
    (nlp / "sqp.py").rename(nlp / "moved.py")  # the same code at another path
    assert _cache_dir(tmp_path, cache_home) not in (first, edited)
