"""sphere-dp solver: the paper's model, exact DP tables in HDF5, and the rollouts that read them."""

import hashlib
import os
from pathlib import Path

__version__ = "0.1.0"


def _numba_cache_by_source() -> None:
    """Unless ``NUMBA_CACHE_DIR`` is set, point numba's cache at a folder named by a hash of this
    package's compiled modules (those that use numba; docs/development.md, "The numba
    cache"): numba invalidates an entry only when its own file changes, so a kernel that
    inlines a function from an edited module would run the old code. Runs before any module
    here imports numba, which reads it then."""
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    digest = hashlib.sha256()
    package = Path(__file__).parent
    for source in sorted(package.rglob("*.py")):
        text = source.read_bytes()
        if b"\nimport numba\n" in text:
            digest.update(source.relative_to(package).as_posix().encode() + b"\0" + text)
    try:
        home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    except RuntimeError:  # no home directory: numba's own place (beside the sources)
        return
    os.environ["NUMBA_CACHE_DIR"] = str(home / "sphere-dp" / "numba" / digest.hexdigest()[:16])


_numba_cache_by_source()
