"""The service's table registry: every broken file is skipped with a log line naming the file
and the reason, and the sound tables are served."""

from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.registry import Registry
from app.settings import Settings
from solver.dp.build import build_table
from solver.dp.table import SCHEMA_VERSION, Table
from tests.conftest import small_config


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
        del f["control"]
    (tmp_path / "notes.txt").write_text("not a table, not even looked at")
    (tmp_path / "dangling.h5").symlink_to(tmp_path / "nowhere.h5")
    (tmp_path / "folder.h5").mkdir()
    shutil.copy(small_exact_table.path, tmp_path / "a?b#c.h5")  # breaks the viewer's URLs

    with caplog.at_level(logging.INFO, logger="app.registry"):
        registry = Registry.load(tmp_path)

    assert list(registry.tables) == ["good"] and registry.ready
    reasons = {
        "truncated.h5": "not a readable HDF5 file",
        "schema.h5": f"schema version {SCHEMA_VERSION + 7} is not supported",
        "chunked.h5": "dataset 'cost_to_go' is chunked or compressed",
        "missing.h5": "dataset 'control' is missing",
        "dangling.h5": "cannot be read (No such file or directory)",
        "folder.h5": "not a regular file",
        "a?b#c.h5": "may hold only letters, digits, '_' and '-'",
    }
    assert set(registry.skipped) == set(reasons)
    for file, reason in reasons.items():
        lines = [r.getMessage() for r in caplog.records if file in r.getMessage()]
        assert len(lines) == 1 and reason in lines[0] and lines[0].startswith("skipping table")
    assert any("serving table 'good'" in r.getMessage() for r in caplog.records)
    # the HDF5 library's own message goes to the log, not to /readyz; no path either
    assert "Unable to" not in registry.skipped["truncated.h5"]
    assert any(
        "truncated.h5" in r.getMessage() and "Unable to" in r.getMessage() for r in caplog.records
    )
    assert not any(str(tmp_path) in reason for reason in registry.skipped.values())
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


def test_a_directory_missing_at_start_or_for_a_while_is_served_once_back(
    tmp_path: Path, small_exact_table: Table, caplog: pytest.LogCaptureFixture
) -> None:
    """A tables directory absent at start leaves the service unready but watching: once the
    directory appears with a table, it is served; removed for a while, what was served stays
    served and the rescans go on; back with a new table, that one is served instead (the file
    of the first is gone: it is withdrawn)."""
    assert small_exact_table.path is not None
    directory = tmp_path / "mounted"
    settings = Settings(tables_dir=directory, reload_interval_s=0.05)

    def until(condition: object, what: str) -> None:
        deadline = time.monotonic() + 10
        while not condition():  # type: ignore[operator]
            assert time.monotonic() < deadline, what
            time.sleep(0.02)

    with (
        caplog.at_level(logging.INFO, logger="app.registry"),
        TestClient(create_app(settings)) as client,
    ):
        assert client.get("/readyz").status_code == 503
        staging = tmp_path / "staging"
        staging.mkdir()
        shutil.copy(small_exact_table.path, staging / "first.h5")
        staging.rename(directory)  # the volume is mounted late
        until(lambda: client.get("/readyz").status_code == 200, "the late directory was not served")
        shutil.rmtree(directory)
        time.sleep(0.3)  # several rescans of a missing directory
        assert client.get("/v1/tables/first").status_code == 200
        directory.mkdir()
        shutil.copy(small_exact_table.path, directory / "second.h5")
        until(
            lambda: "second" in client.get("/readyz").json()["tables"],
            "the directory's return was not noticed",
        )
        assert list(client.get("/readyz").json()["tables"]) == ["second"]
        assert client.get("/v1/tables/first").status_code == 404
    messages = [r.getMessage() for r in caplog.records]
    assert sum("does not exist" in m for m in messages) == 2  # once per absence, not per scan


def test_hot_reload_swaps_sound_builds_and_refuses_broken_ones(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A table replaced by atomic rename is served without a restart and without a failed
    request; a broken replacement is refused with a log line and the old build stays."""
    live = tmp_path / "live.h5"
    build_table(small_config("live", horizon_s=8.0, nx=6), live)
    settings = Settings(tables_dir=tmp_path, reload_interval_s=0.05)
    with (
        caplog.at_level(logging.INFO, logger="app.registry"),
        TestClient(create_app(settings)) as client,
    ):
        first = client.get("/readyz").json()["tables"]["live"]["build"]
        assert client.get("/v1/tables/live").json()["state_shape"][0] == 6

        build_table(small_config("live", horizon_s=8.0, nx=9), live)  # tmp file, then rename
        deadline = time.monotonic() + 10
        while client.get("/v1/tables/live").json()["state_shape"][0] != 9:
            response = client.get(
                "/v1/tables/live/control", params={"x": 0.3, "y": 0.2, "psi": 0, "phi": 0}
            )
            assert response.status_code == 200  # served throughout, old build or new
            assert time.monotonic() < deadline, "the new build was not picked up"
            time.sleep(0.02)
        second = client.get("/readyz").json()["tables"]["live"]["build"]
        assert second != first

        junk = tmp_path / ".live.h5.junk.tmp"
        junk.write_bytes(b"half a table" * 100)
        os.replace(junk, live)
        deadline = time.monotonic() + 10
        while "live.h5" not in client.get("/readyz").json()["skipped"]:
            assert time.monotonic() < deadline, "the broken replacement was not noticed"
            time.sleep(0.02)
        ready = client.get("/readyz").json()
        assert ready["tables"]["live"]["build"] == second and ready["ready"] is True
        assert (
            client.get(
                "/v1/tables/live/control", params={"x": 0.3, "y": 0.2, "psi": 0, "phi": 0}
            ).status_code
            == 200
        )
    refusals = [
        r.getMessage() for r in caplog.records if "refusing the replacement" in r.getMessage()
    ]
    assert (
        len(refusals) == 1 and "'live'" in refusals[0] and "not a readable HDF5 file" in refusals[0]
    )
    assert any("reloaded table 'live'" in r.getMessage() for r in caplog.records)


def test_a_flipped_byte_is_withdrawn_after_start(
    tmp_path: Path, small_exact_table: Table, caplog: pytest.LogCaptureFixture
) -> None:
    assert small_exact_table.path is not None
    for name in ("good", "flipped"):
        shutil.copy(small_exact_table.path, tmp_path / f"{name}.h5")
    with h5py.File(tmp_path / "flipped.h5") as f:
        offset = f["last_control"].id.get_offset()
    with open(tmp_path / "flipped.h5", "r+b") as fh:
        fh.seek(offset + 1000)
        byte = fh.read(1)
        fh.seek(offset + 1000)
        fh.write(bytes([byte[0] ^ 0x01]))
    settings = Settings(tables_dir=tmp_path, reload_interval_s=0)
    with (
        caplog.at_level(logging.INFO, logger="app.registry"),
        TestClient(create_app(settings)) as client,
    ):
        deadline = time.monotonic() + 10
        while "flipped.h5" not in client.get("/readyz").json()["skipped"]:
            assert time.monotonic() < deadline, "the checksum was not checked"
            time.sleep(0.02)
        assert list(client.get("/readyz").json()["tables"]) == ["good"]
        assert client.get("/v1/tables/flipped").status_code == 404
    lines = [
        r.getMessage() for r in caplog.records if "withdrawing table 'flipped'" in r.getMessage()
    ]
    assert (
        len(lines) == 1 and "dataset 'last_control' does not match its sha256 checksum" in lines[0]
    )


def test_a_byte_flipped_in_place_in_a_served_file_never_reaches_a_request(
    tmp_path: Path, small_exact_table: Table, caplog: pytest.LogCaptureFixture
) -> None:
    """A served file edited in place (same inode, same size): the edit is refused by its
    checksum, named, and the requests go on being answered from the verified build, with the
    same answers as before the edit."""
    assert small_exact_table.path is not None
    served = tmp_path / "live.h5"
    shutil.copy(small_exact_table.path, served)
    with h5py.File(served) as f:
        offset = f["control"].id.get_offset()
    query = {"x": 0.3, "y": 0.2, "psi": 0.1, "phi": 0.0, "method": "nearest"}
    settings = Settings(tables_dir=tmp_path, reload_interval_s=0.05)
    with (
        caplog.at_level(logging.INFO, logger="app.registry"),
        TestClient(create_app(settings)) as client,
    ):
        before = client.get("/v1/tables/live/control", params=query).json()
        build = client.get("/readyz").json()["tables"]["live"]["build"]
        with open(served, "r+b") as fh:  # every byte of control flipped, in place
            fh.seek(offset)
            flipped = bytes(b ^ 0xFF for b in fh.read(small_exact_table.arrays.control.nbytes))
            fh.seek(offset)
            fh.write(flipped)
        deadline = time.monotonic() + 10
        while "live.h5" not in client.get("/readyz").json()["skipped"]:
            assert client.get("/v1/tables/live/control", params=query).json() == before
            assert time.monotonic() < deadline, "the edit was not noticed"
            time.sleep(0.02)
        assert client.get("/v1/tables/live/control", params=query).json() == before
        assert client.get("/readyz").json()["tables"]["live"]["build"] == build
    assert any(
        "refusing the replacement of table 'live'" in r.getMessage()
        and "does not match its sha256 checksum" in r.getMessage()
        for r in caplog.records
    )
