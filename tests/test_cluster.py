"""Builds on a real dask.distributed cluster on loopback (solver.dp.cluster): a LocalCluster of
two worker processes, and, for the faults, a scheduler and workers run as their own processes
(``dask scheduler``, ``dask worker``), killed for real."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest

from solver.dp.build import build_table
from solver.dp.cluster import ClusterError, ClusterStages, build_on_cluster, connect
from solver.dp.table import DATASETS
from solver.model.config import Config
from solver.model.parse import load_config
from tests.conftest import (
    ROOT,
    coarse_relative_config,
    config_text,
    local_cluster,
    room_config,
    small_config,
)

distributed = pytest.importorskip("distributed")  # the '.[cluster]' extra, in '.[dev]' too

DASK = Path(sys.executable).with_name("dask")


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """A LocalCluster on 127.0.0.1: a real scheduler, 2 single-threaded worker processes."""
    with local_cluster() as local:
        yield local.scheduler_address


def _assert_same_table(built: Path, reference: Path) -> None:
    """Bitwise: every dataset's bytes, and the checksums the build stored."""
    with h5py.File(built) as a, h5py.File(reference) as b:
        for name in DATASETS:
            assert np.array_equal(a[name][...], b[name][...], equal_nan=True), name
            assert a[name].attrs["sha256"] == b[name].attrs["sha256"], name


def _local(cfg: Config, directory: Path) -> Path:
    path = directory / "local" / f"{cfg.name}.h5"
    build_table(cfg, path)
    return path


def test_a_table_split_into_row_blocks_is_bitwise_the_local_one(
    cluster: str, tmp_path: Path
) -> None:
    """Every kind of stage split among the workers: exact mode (closed-form last stages),
    paper mode (terminal penalty), a room, a relative table (periodic heading)."""
    configs = [
        small_config("exact", stages=5, nx=9, ny=8, npsi=7, nphi=5),
        small_config("paper", mode="paper", stages=4, npsi=6),
        room_config(),
        coarse_relative_config("relative"),
    ]
    jobs = [(cfg, tmp_path / "cluster" / f"{cfg.name}.h5") for cfg in configs]
    build_on_cluster(jobs, cluster, timeout_s=60, whole_below=0)  # every table split
    for cfg, path in jobs:
        _assert_same_table(path, _local(cfg, tmp_path))


def test_blocks_of_one_row_and_of_uneven_sizes_give_the_same_bits(
    cluster: str, tmp_path: Path
) -> None:
    cfg = small_config("blocks", stages=4, npsi=7)
    reference = _local(cfg, tmp_path)
    client = connect(cluster, 60)
    try:
        for blocks in (7, 3):
            stages = ClusterStages(client, 60, blocks=blocks)
            path = tmp_path / f"blocks{blocks}.h5"
            build_table(cfg, path, None, stages.solve)
            _assert_same_table(path, reference)
            assert stages.transfers.tasks == [blocks] * cfg.stages
            assert all(n > 0 for n in stages.transfers.gathered)
    finally:
        client.close()


def test_several_small_configs_are_built_at_once_one_task_each(
    cluster: str, tmp_path: Path
) -> None:
    configs = [small_config(f"whole{i}", stages=3 + i, npsi=5 + i) for i in range(3)]
    jobs = [(cfg, tmp_path / "cluster" / f"{cfg.name}.h5") for cfg in configs]
    tables = build_on_cluster(jobs, cluster, timeout_s=60)
    assert [t.cfg.name for t in tables] == [c.name for c in configs]
    for cfg, path in jobs:
        _assert_same_table(path, _local(cfg, tmp_path))


@pytest.mark.slow
def test_the_default_table_built_on_the_cluster_is_bitwise_the_local_one(
    cluster: str, tmp_path: Path
) -> None:
    cfg = load_config(ROOT / "tables" / "default.toml")
    path = tmp_path / "cluster" / "default.h5"
    build_on_cluster([(cfg, path)], cluster, timeout_s=300)
    _assert_same_table(path, _local(cfg, tmp_path))


def test_the_cli_builds_on_the_scheduler_it_is_given(cluster: str, tmp_path: Path) -> None:
    config = tmp_path / "cli.toml"
    config.write_text(config_text(stages=3))
    env = {**os.environ, "SPHERE_DP_SCHEDULER": cluster}
    done = subprocess.run(
        [sys.executable, "-m", "solver", "build", str(config), "--out", str(tmp_path / "out")],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert f"on the cluster at {cluster}" in done.stdout
    _assert_same_table(tmp_path / "out" / "cli.h5", _local(load_config(config), tmp_path))


def test_no_scheduler_at_the_address_is_a_clear_error_soon() -> None:
    started = time.monotonic()
    with pytest.raises(ClusterError, match="no dask scheduler at tcp://127.0.0.1:9"):
        connect("tcp://127.0.0.1:9", timeout_s=2)
    assert time.monotonic() - started < 30


def test_the_cli_says_so_when_no_scheduler_answers(tmp_path: Path) -> None:
    config = tmp_path / "cli.toml"
    config.write_text(config_text(stages=3))
    env = {**os.environ, "SPHERE_DP_CLUSTER_TIMEOUT": "2"}
    done = subprocess.run(
        [sys.executable, "-m", "solver", "build", str(config), "--scheduler", "tcp://127.0.0.1:9"],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert done.returncode == 1
    assert "error: no dask scheduler at tcp://127.0.0.1:9" in done.stderr
    assert not (tmp_path / "cli.h5").exists()


# --- faults, with a scheduler and workers in processes of their own ------------------------


WORKER = ("worker", "--nthreads", "1", "--no-nanny", "--host", "127.0.0.1", "--no-dashboard")


class Processes:
    """A ``dask scheduler`` and ``dask worker`` processes on 127.0.0.1 (killed at the end)."""

    def __init__(self, directory: Path, workers: int) -> None:
        self.file = directory / "scheduler.json"
        self.scheduler = self._start(
            "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
            "--scheduler-file", str(self.file),
        )  # fmt: skip
        deadline = time.monotonic() + 60
        while not self.file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        self.address = json.loads(self.file.read_text())["address"]
        self.workers = [self._start(*WORKER, self.address) for _ in range(workers)]
        client = distributed.Client(self.address, timeout=30)
        client.wait_for_workers(workers, timeout=60)
        client.close()

    @staticmethod
    def _start(*args: str) -> subprocess.Popen[bytes]:
        return subprocess.Popen([str(DASK), *args], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip

    def close(self) -> None:
        for process in [*self.workers, self.scheduler]:
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGKILL)
            process.wait()


@pytest.fixture
def processes(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Processes]:
    started = Processes(tmp_path, workers=request.param)
    try:
        yield started
    finally:
        started.close()


# About 4e9 evaluations: each stage's tasks run for a second or so on this machine's cores.
FAULT_CONFIG = {"stages": 10, "horizon_s": 10.0, "nx": 31, "ny": 31, "npsi": 24, "nphi": 11,
                "ntd": 41, "npd": 37}  # fmt: skip


def _build_in_thread(
    name: str, address: str, directory: Path, timeout_s: float
) -> tuple[Config, Path, threading.Thread, dict[str, object]]:
    """A ``FAULT_CONFIG`` table named ``name`` built on the cluster by a thread; the outcome
    gets its tables or its error."""
    cfg = small_config(name, **FAULT_CONFIG)  # type: ignore[arg-type]
    path = directory / "cluster" / f"{name}.h5"
    outcome: dict[str, object] = {}

    def run() -> None:
        try:
            outcome["tables"] = build_on_cluster([(cfg, path)], address, timeout_s, whole_below=0)
        except BaseException as exc:  # noqa: BLE001  (the test inspects it)
            outcome["error"] = exc

    thread = threading.Thread(target=run)
    thread.start()
    return cfg, path, thread, outcome


def _busy_worker(address: str, stage: int) -> int:
    """The process id of a worker running a task of ``stage`` (waited for: the build is under
    way there)."""
    client = distributed.Client(address, timeout=30)
    try:
        pids = client.run(os.getpid)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            for worker, keys in client.processing().items():
                if any(f"-stage{stage}-" in str(key) for key in keys):
                    return int(pids[worker])
            time.sleep(0.02)
        raise AssertionError(f"the build never ran a task of stage {stage}")
    finally:
        client.close()


@pytest.mark.parametrize("processes", [2], indirect=True)
def test_a_worker_killed_mid_build_still_gives_the_identical_table(
    processes: Processes, tmp_path: Path
) -> None:
    cfg, path, thread, outcome = _build_in_thread("fault", processes.address, tmp_path, 120)
    victim = _busy_worker(processes.address, stage=6)  # mid-build, mid-stage
    os.kill(victim, signal.SIGKILL)
    thread.join(240)
    assert not thread.is_alive(), "the build hung"
    assert "error" not in outcome, outcome.get("error")
    dead = [w for w in processes.workers if w.pid == victim]
    assert dead and dead[0].wait(10) == -signal.SIGKILL  # it really died, mid-build
    _assert_same_table(path, _local(cfg, tmp_path))


@pytest.mark.parametrize("processes", [1], indirect=True)
def test_a_lost_scheduler_is_a_clear_error_within_the_timeout_and_leaves_no_file(
    processes: Processes, tmp_path: Path
) -> None:
    _, path, thread, outcome = _build_in_thread("lost", processes.address, tmp_path, 5)
    _busy_worker(processes.address, stage=7)
    os.killpg(processes.scheduler.pid, signal.SIGKILL)
    killed = time.monotonic()
    thread.join(120)
    assert not thread.is_alive(), "the build hung"
    assert time.monotonic() - killed < 60
    assert isinstance(outcome.get("error"), ClusterError), outcome
    assert re.search("dropped the work|nothing finished within|lost the connection",
                     str(outcome["error"])), outcome  # fmt: skip
    assert not path.exists()
    assert not list(path.parent.glob("*.tmp"))  # the temporary file removed too


@pytest.mark.parametrize("processes", [2], indirect=True)
def test_a_client_killed_mid_build_leaves_no_file_under_the_final_name(
    processes: Processes, tmp_path: Path
) -> None:
    config = tmp_path / "killed.toml"
    config.write_text(config_text(**FAULT_CONFIG))  # type: ignore[arg-type]
    client = subprocess.Popen(
        [sys.executable, "-m", "solver", "build", str(config), "--scheduler", processes.address],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        _busy_worker(processes.address, stage=7)
        client.kill()
        client.wait(30)
    finally:
        if client.poll() is None:
            client.kill()
    assert not (tmp_path / "killed.h5").exists()
