"""A room built on request while the service answers (docs/benchmarks.md, "Tables on demand").

    python benchmarks/on_demand.py [--config tables/room.toml] [--control-table tables/default.h5]
        [--idle-s 20] [--cluster]

Starts the real server (``python -m app``, one worker, a token) on a loopback port, serving a
copy of the control table, and a client that asks it for controls (``GET .../control``,
``method=reoptimised``, seeded random states inside the box) one after another throughout.
First ``--idle-s`` seconds with nothing else; then ``PUT /v1/tables/on-demand`` with the
config read by ``tomllib`` and sent as JSON, the job polled every 0.1 s until it is done and
then a path asked from a seeded start of the new room (``POST .../path``) every 0.1 s until
one is answered. With ``--cluster`` the same again with the build on a ``LocalCluster`` of two
single-threaded worker processes (``SPHERE_DP_SCHEDULER`` set for the service), and on two
``dask worker`` processes on ``SCHED_IDLE`` (a cluster sharing the service's cores, run as
docs/operations.md says).

Prints: the time from the PUT to the job's ``done`` and to the first path answered, the
build's own figures (its ``progress``), and the control latency at the client, p50 / p99 and
their count, idle and while the table was being built and loaded (and each of those two
parts alone), with the ratio of the p99s (the issue asks for at most 2x).
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from service import Server  # type: ignore[import-not-found]

from solver.dp.table import open_table
from solver.model.parse import load_config

TOKEN = "on-demand-benchmark-token"
NAME = "on-demand"


class Controls(threading.Thread):
    """A client asking for controls one after another; each latency kept with its time."""

    def __init__(self, url: str, table: str, box: list[tuple[float, float]]) -> None:
        super().__init__(daemon=True)
        self.url, self.table, self.box = url, table, box
        self.samples: list[tuple[float, float]] = []  # (when, seconds)
        self.failures = 0
        self.stopping = threading.Event()

    def run(self) -> None:
        rng = np.random.default_rng(38)
        with httpx.Client(base_url=self.url, timeout=30) as client:
            while not self.stopping.is_set():
                x, y, psi, phi = (rng.uniform(lo, hi) for lo, hi in self.box)
                query = {"x": x, "y": y, "psi": psi, "phi": phi, "stage": 0}
                began = time.perf_counter()
                response = client.get(f"/v1/tables/{self.table}/control", params=query)
                self.samples.append((began, time.perf_counter() - began))
                self.failures += response.status_code != 200

    def between(self, start: float, end: float) -> np.ndarray:
        return np.array([s for t, s in self.samples if start <= t < end])


def _figures(latencies: np.ndarray) -> str:
    p50, p99 = np.percentile(latencies * 1e3, [50, 99])
    return f"p50 {p50:.2f} ms, p99 {p99:.2f} ms ({latencies.size} requests)"


def _inner_box(table_file: Path) -> list[tuple[float, float]]:
    """Each state axis's bounds, shrunk by a tenth of its width at each end."""
    cfg = open_table(table_file).cfg
    box = []
    for b in cfg.state_bounds:
        pad = 0.1 * (b.hi - b.lo)
        box.append((b.lo + pad, b.hi - pad))
    return box


def _room_start(config: Path) -> dict[str, float]:
    """A start in the new room clear of its obstacles: its box's lower-left grid corner."""
    cfg = load_config(config)
    x, y = cfg.state_grid[0].lo, cfg.state_grid[1].lo
    return {"x": x + 0.05, "y": y + 0.6, "psi": 0.0, "phi": 0.0}


def run(args: argparse.Namespace, scheduler: str | None) -> None:
    where = f"on the cluster at {scheduler}" if scheduler else "in a build process here"
    with tempfile.TemporaryDirectory(prefix="sphere-dp-on-demand-") as directory:
        tables = Path(directory)
        shutil.copyfile(args.control_table, tables / args.control_table.name)
        settings: dict[str, Any] = {"admin_token": TOKEN, "reload_interval_s": "0.2"}
        if scheduler:
            settings["scheduler"] = scheduler
        server = Server(tables, **settings)
        controls = Controls(server.url, args.control_table.stem, _inner_box(args.control_table))
        description = tomllib.loads(args.config.read_text())
        try:
            controls.start()
            idle_from = time.perf_counter()
            time.sleep(args.idle_s)
            idle_to = time.perf_counter()
            auth = {"Authorization": f"Bearer {TOKEN}"}
            with httpx.Client(base_url=server.url, timeout=60, headers=auth) as client:
                put = client.put(f"/v1/tables/{NAME}", json=description)
                assert put.status_code == 202, put.text
                put_at = time.perf_counter()
                job_id = put.json()["id"]
                while (job := client.get(f"/v1/jobs/{job_id}").json())["state"] in (
                    "queued",
                    "running",
                ):
                    time.sleep(0.1)
                done_at = time.perf_counter()
                assert job["state"] == "done", job
                start = _room_start(args.config)
                while True:
                    path = client.post(f"/v1/tables/{NAME}/path", json={"start": start})
                    if path.status_code == 200:
                        break
                    assert path.status_code == 404, path.text  # not served yet
                    time.sleep(0.1)
                path_at = time.perf_counter()
        finally:
            controls.stopping.set()
            controls.join(timeout=30)
            server.stop()
    progress = job["progress"]
    print(f"build {where}:")
    print(
        f"  PUT -> done {done_at - put_at:.1f} s, -> first path {path_at - put_at:.1f} s "
        f"(the path: reached {path.json()['reached']}, cost {path.json()['cost']:.3f}); the "
        f"build's own {progress['elapsed_s']:.1f} s, {progress['stages']} stages, "
        f"{job['estimate']['evaluations']:.3g} evaluations"
    )
    idle, busy = controls.between(idle_from, idle_to), controls.between(put_at, path_at)
    print(f"  control latency idle:        {_figures(idle)}")
    print(f"  control latency during build: {_figures(busy)}")
    print(f"    of which PUT -> done:         {_figures(controls.between(put_at, done_at))}")
    print(f"    of which done -> first path:  {_figures(controls.between(done_at, path_at))}")
    ratio = np.percentile(busy, 99) / np.percentile(idle, 99)
    print(f"  p99 during / idle: {ratio:.2f}x (target <= 2x); failed requests {controls.failures}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", type=Path, default=Path("tables/room.toml"))
    parser.add_argument("--control-table", type=Path, default=Path("tables/default.h5"))
    parser.add_argument("--idle-s", type=float, default=20.0)
    parser.add_argument("--cluster", action="store_true", help="also build on a LocalCluster")
    args = parser.parse_args()
    run(args, None)
    if args.cluster:
        import distributed

        with distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster:
            run(args, cluster.scheduler_address)
        with (
            distributed.LocalCluster(
                n_workers=0, host="127.0.0.1", dashboard_address=None
            ) as cluster,
            _idle_workers(cluster.scheduler_address, 2),
        ):
            print("(the cluster's 2 workers on SCHED_IDLE: chrt --idle 0 dask worker ...)")
            run(args, cluster.scheduler_address)


@contextlib.contextmanager
def _idle_workers(address: str, count: int) -> Iterator[None]:
    """``count`` single-threaded ``dask worker`` processes for ``address`` on Linux's
    ``SCHED_IDLE``, as docs/operations.md runs a cluster on the service's own machine."""
    import distributed

    dask = Path(sys.executable).with_name("dask")
    command = ["chrt", "--idle", "0", str(dask), "worker", address, "--nthreads", "1",
               "--no-nanny", "--host", "127.0.0.1", "--no-dashboard"]  # fmt: skip
    workers = [
        subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(count)
    ]
    try:
        with distributed.Client(address, timeout=30) as client:
            client.wait_for_workers(count, timeout=60)
        yield
    finally:
        for worker in workers:
            worker.terminate()
            worker.wait(timeout=30)


if __name__ == "__main__":
    main()
