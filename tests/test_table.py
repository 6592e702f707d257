"""Table files: round trip, memory mapping, atomic writes, and every refusal of the reader."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from solver.dp import backup, build
from solver.dp.backup import solve
from solver.dp.build import build_table
from solver.dp.table import (
    DATASETS,
    NO_CONTROL,
    SCHEMA_VERSION,
    StageArrays,
    Table,
    TableError,
    open_table,
    store_controls,
    stored_controls,
)
from solver.model.grid import level_floor
from tests.conftest import ROOT, small_config

CFG = small_config("tiny", mode="exact", horizon_s=8.0)


@pytest.fixture()
def built(tmp_path: Path) -> Path:
    build_table(CFG, tmp_path / "tiny.h5")
    return tmp_path / "tiny.h5"


def test_round_trip_equals_an_in_memory_solve(built: Path) -> None:
    loaded = open_table(built, verify=True)
    expected = StageArrays.allocate(CFG)
    solve(CFG, expected)
    for name in DATASETS:
        mapped = getattr(loaded.arrays, name)
        assert not mapped.flags.writeable and not mapped.flags.owndata  # a read-only mapping
        assert np.array_equal(mapped, getattr(expected, name))
    meta = loaded.metadata()
    assert meta["name"] == "tiny" and meta["kind"] == "workspace" and meta["mode"] == "exact"
    assert meta["dynamics"] == "euler"
    assert meta["state_shape"] == [6, 7, 5, 4] and meta["control_shape"] == [5, 4]
    assert meta["N"] == 4 and meta["T"] == 8.0 and meta["schema_version"] == SCHEMA_VERSION
    assert meta["size_bytes"] == built.stat().st_size
    assert meta["build_seconds"] > 0 and meta["built_at"].endswith("+00:00")
    assert set(meta["checksums"]) == set(DATASETS)
    assert loaded.cfg.source_toml == CFG.source_toml
    with h5py.File(built) as f:  # docs/tables.md: contiguous, uncompressed, allocated
        for name in DATASETS:
            assert f[name].chunks is None and f[name].compression is None
            assert f[name].id.get_offset() is not None


def test_a_stage_s_controls_are_stored_as_grid_indices() -> None:
    """``store_controls``: grid controls round-trip as their float32 values, (0, 0) where a
    node has none becomes ``NO_CONTROL`` (and reads back as (0, 0)), a control off the grid is
    refused before stage N-1, and stage N-1 keeps its values as they are."""
    arrays = StageArrays.allocate(CFG)
    td, pd = (np.array(a.values()).astype(np.float32) for a in CFG.control_grid)
    shape = arrays.control.shape[1:]
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, td.size, shape), rng.integers(0, pd.size, shape)
    theta_dot, phi_dot = td[i], pd[j]
    theta_dot[0, 0, 0, 0] = phi_dot[0, 0, 0, 0] = 0.0
    store_controls(arrays, CFG, 0, theta_dot, phi_dot)
    assert arrays.control[0, 0, 0, 0, 0] == NO_CONTROL
    back = stored_controls(arrays, CFG, 0)
    assert np.array_equal(back[0], theta_dot) and np.array_equal(back[1], phi_dot)
    off = theta_dot.copy()
    off[1, 0, 0, 0] = np.float32(td[1] + 0.01)
    with pytest.raises(ValueError, match="off the grid"):
        store_controls(arrays, CFG, 1, off, phi_dot)
    last = CFG.stages - 1
    store_controls(arrays, CFG, last, off, phi_dot)
    assert np.all(arrays.control[last] == NO_CONTROL)
    assert np.array_equal(stored_controls(arrays, CFG, last)[0], off)


def _expect_refusal(path: Path, message: str, verify: bool = False) -> None:
    with pytest.raises(TableError) as err:
        open_table(path, verify=verify)
    assert str(path) in str(err.value) and message in str(err.value)


def test_wrong_schema_version_is_refused(built: Path) -> None:
    with h5py.File(built, "r+") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    _expect_refusal(built, f"schema version {SCHEMA_VERSION + 1} is not supported")


def test_missing_dataset_is_refused(built: Path) -> None:
    with h5py.File(built, "r+") as f:
        del f["last_control"]
    _expect_refusal(built, "dataset 'last_control' is missing")


def test_flipped_byte_fails_the_checksum(built: Path) -> None:
    with h5py.File(built) as f:
        offset = f["cost_to_go"].id.get_offset()
    with open(built, "r+b") as fh:
        fh.seek(offset + 17)
        byte = fh.read(1)
        fh.seek(offset + 17)
        fh.write(bytes([byte[0] ^ 0xFF]))
    open_table(built)  # structure is sound: served without verify ...
    _expect_refusal(built, "dataset 'cost_to_go' does not match its sha256", verify=True)


def test_truncated_file_is_refused(built: Path) -> None:
    with open(built, "r+b") as fh:
        fh.truncate(built.stat().st_size // 2)
    with pytest.raises(TableError, match=str(built)):
        open_table(built)


def test_chunked_dataset_is_refused(built: Path) -> None:
    with h5py.File(built, "r+") as f:
        data = f["feasibility"][...]
        del f["feasibility"]
        f.create_dataset("feasibility", data=data, chunks=True, compression="gzip")
    _expect_refusal(built, "dataset 'feasibility' is chunked or compressed")


def test_wrong_shape_and_dtype_are_refused(built: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.h5"
    shutil.copy(built, other)
    with h5py.File(built, "r+") as f:
        del f["control"]
        f.create_dataset("control", shape=(1, 2, 3), dtype=np.float32)
    _expect_refusal(built, "dataset 'control' has shape (1, 2, 3)")
    with h5py.File(other, "r+") as f:
        shape = f["control"].shape
        del f["control"]
        f.create_dataset("control", shape=shape, dtype=np.float64)
    _expect_refusal(other, "dataset 'control' has dtype float64")


def test_not_a_table(tmp_path: Path) -> None:
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not an hdf5 file at all" * 10)
    _expect_refusal(junk, "not a readable HDF5 file")
    _expect_refusal(tmp_path / "absent.h5", "no such file")
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["x"] = np.zeros(3)
    _expect_refusal(plain, "no schema_version attribute")


def test_embedded_config_is_validated(built: Path) -> None:
    with h5py.File(built, "r+") as f:
        f.attrs["config_toml"] = CFG.source_toml.replace("stages = 4", "stages = 0")
    _expect_refusal(built, "embedded config is invalid: task.stages")


def test_failed_build_leaves_the_old_table_and_no_temporary(built: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    before = built.read_bytes()

    def explode(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise RuntimeError("killed midway")

    monkeypatch.setattr(build, "solve", explode)
    with pytest.raises(RuntimeError, match="killed midway"):
        build_table(CFG, built)
    assert built.read_bytes() == before
    assert sorted(os.listdir(built.parent)) == ["tiny.h5"]
    assert backup.solve is not explode  # only the build module's reference was replaced


def test_build_killed_midway_leaves_the_old_table(built: Path) -> None:
    """SIGKILL during a build: the table under the final name is the old one, intact."""
    before = built.read_bytes()
    config = built.parent / "tiny.toml"
    config.write_text(
        small_config(
            "tiny", nx=41, ny=41, npsi=31, nphi=15, ntd=16, npd=15, stages=10, horizon_s=10.0
        ).source_toml
    )
    process = subprocess.Popen(
        [sys.executable, "-m", "solver", "build", str(config)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    while not list(built.parent.glob(".tiny.h5.*.tmp")):
        assert process.poll() is None and time.monotonic() < deadline, "build ended too soon"
        time.sleep(0.01)
    time.sleep(0.3)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert built.read_bytes() == before
    open_table(built, verify=True)
    assert [p.name for p in built.parent.glob("*.h5")] == ["tiny.h5"]


def _resident_bytes_of(path: Path) -> int:
    """Resident bytes of this process's mappings of ``path`` (/proc/self/smaps)."""
    total, inside = 0, False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        fields = line.split()
        if len(fields) >= 5 and "-" in fields[0] and ":" in fields[3]:  # a mapping's header
            inside = len(fields) >= 6 and fields[5] == str(path)
        elif inside and fields[0] == "Rss:":
            total += int(fields[1]) * 1024
    return total


def test_verifying_checksums_does_not_make_the_table_resident(
    small_exact_table: Table, tmp_path: Path
) -> None:
    """A worker verifies its tables in the background; that must not pull them into its
    resident memory (docs/benchmarks.md: RSS does not grow with table size)."""
    assert small_exact_table.path is not None
    copy = tmp_path / "copy.h5"
    shutil.copy(small_exact_table.path, copy)
    table = open_table(copy, verify=True)
    size = copy.stat().st_size
    assert size > 5e6 and _resident_bytes_of(copy) < 0.05 * size
    table.arrays.cost_to_go[0].sum()  # reading a stage through the mapping makes it resident
    assert _resident_bytes_of(copy) > 0.05 * size / 4


def test_the_level_floor_is_read_without_making_the_table_resident(
    small_exact_table: Table, tmp_path: Path
) -> None:
    """A table's view reads V for its floor (``solver.model.grid.level_floor``) with plain reads:
    the same floor as through the mapping, none of V's pages resident; where the file was
    replaced since it was opened, the floor of the mapped arrays."""
    assert small_exact_table.path is not None
    copy = tmp_path / "copy.h5"
    shutil.copy(small_exact_table.path, copy)
    table = open_table(copy)
    floor = table.view.floor
    assert _resident_bytes_of(copy) < 0.05 * copy.stat().st_size
    expected = level_floor(np.asarray(table.arrays.feasibility))  # through the mapping
    assert np.array_equal(floor, expected)
    replaced = open_table(copy)
    copy.unlink()
    build_table(CFG, copy)  # another table at the same path
    assert np.array_equal(replaced.view.floor, expected)
