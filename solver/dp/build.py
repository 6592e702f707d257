"""``build_table``: solve a config straight into a new table file, atomically (docs/tables.md).

The arrays are computed in place in the file's memory-mapped datasets (``solver.dp.table``
writes the empty file and maps it), so a build holds one copy of the table; the file is built
under a temporary name in the target directory, fsynced and renamed over the final name.
"""

from __future__ import annotations

import datetime as dt
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np

from solver.dp.backup import solve
from solver.dp.table import (
    StageArrays,
    Table,
    TableError,
    arrays_of,
    build_digest,
    create_datasets,
    fsync_dir,
    map_datasets,
    open_table,
    sha256_of,
)
from solver.model.config import Config

Progress = Callable[[int, int], None]


def build_table(
    cfg: Config,
    path: str | Path,
    progress: Progress | None = None,
    solver: Callable[[Config, StageArrays, Progress | None], float] | None = None,
) -> Table:
    """Solve ``cfg`` straight into a new table file at ``path``, atomically (module docstring).

    The arrays are computed in place in the file's memory-mapped datasets, so a build holds
    one copy of the table; ``solver`` fills them (default: ``solver.dp.backup.solve``, here;
    ``solver.dp.cluster`` passes one that runs on a cluster). On any failure the temporary file
    is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        offsets = create_datasets(tmp, cfg)
        arrays = map_datasets(tmp, "r+", cfg, offsets)
        build_seconds = (solver or solve)(cfg, arrays, progress)
        for array in arrays_of(arrays).values():
            assert isinstance(array, np.memmap)
            array.flush()
        checksums = {name: sha256_of(a) for name, a in arrays_of(arrays).items()}
        del arrays
        with h5py.File(tmp, "r+") as f:
            f.attrs["built_at"] = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
            f.attrs["build_seconds"] = build_seconds
            for name, digest in checksums.items():
                f[name].attrs["sha256"] = digest
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return open_table(path)


def is_current(file: Path, config_text: str) -> bool:
    """Whether ``file`` is a valid table of this config text built by this code (the same
    ``build_digest``): what ``python -m solver build --if-missing`` keeps."""
    try:
        table = open_table(file)
    except TableError:
        return False
    same_code = table.attrs.get("build_digest") == build_digest()
    return table.cfg.source_toml == config_text and same_code
