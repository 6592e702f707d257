"""The service's table registry: every broken file is skipped with a log line naming the file
and the reason, and the sound tables are served."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from app.registry import Registry
from solver.table import SCHEMA_VERSION, Table


def test_broken_files_are_skipped_and_named(
    tmp_path: Path, small_exact_table: Table, caplog: pytest.LogCaptureFixture
) -> None:
    assert small_exact_table.path is not None
    for name in ("good", "truncated", "schema", "chunked", "missing"):
        shutil.copy(small_exact_table.path, tmp_path / f"{name}.h5")
    with open(tmp_path / "truncated.h5", "r+b") as fh:
        fh.truncate(4096)
    with h5py.File(tmp_path / "schema.h5", "r+") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 7
    with h5py.File(tmp_path / "chunked.h5", "r+") as f:
        data = f["cost_to_go"][...]
        del f["cost_to_go"]
        f.create_dataset("cost_to_go", data=data, chunks=True, compression="gzip")
    with h5py.File(tmp_path / "missing.h5", "r+") as f:
        del f["theta_dot"]
    (tmp_path / "notes.txt").write_text("not a table, not even looked at")

    with caplog.at_level(logging.INFO, logger="app.registry"):
        registry = Registry.load(tmp_path)

    assert list(registry.tables) == ["good"] and registry.ready
    reasons = {
        "truncated.h5": "not a readable HDF5 file",
        "schema.h5": f"schema version {SCHEMA_VERSION + 7} is not supported",
        "chunked.h5": "dataset 'cost_to_go' is chunked or compressed",
        "missing.h5": "dataset 'theta_dot' is missing",
    }
    assert set(registry.skipped) == set(reasons)
    for file, reason in reasons.items():
        lines = [r.getMessage() for r in caplog.records if file in r.getMessage()]
        assert len(lines) == 1 and reason in lines[0] and lines[0].startswith("skipping table")
    assert any("serving table 'good'" in r.getMessage() for r in caplog.records)
    np.testing.assert_array_equal(
        registry.tables["good"].arrays.cost_to_go, small_exact_table.arrays.cost_to_go
    )


def test_empty_and_absent_directories(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="app.registry"):
        assert not Registry.load(tmp_path).ready
        assert not Registry.load(tmp_path / "absent").ready
    messages = [r.getMessage() for r in caplog.records]
    assert f"no valid table in {tmp_path}" in messages
    assert any("does not exist" in m and "absent" in m for m in messages)
