"""Mixed load on a real server while an operator and an attacker do their worst (the reliability
issue's chaos figure).

    python benchmarks/chaos.py [--tables tables] [--seconds 60] [--clients 6]

Copies the default, paper and relative tables into a temporary directory and serves it with
``python -m app`` (one worker, a 1 s rescan). ``--clients`` threads send light requests
(controls, unpolished paths on ``default`` and ``paper``) and one thread heavy ones (polished
paths, relative plans) while one thread times ``/healthz``. Meanwhile, in turn, every few seconds:

1. ``cp`` of ``default.h5`` over the served file (the same inode rewritten in place);
2. ``truncate`` of the served ``paper.h5`` to 4 KiB, later put back by ``cp``;
3. an in-place edit: every byte of a dataset of the served ``default.h5`` flipped, later put back;
4. the tables directory gone for 3 s (renamed away) and back;
5. 150 slow clients: request heads sent in part, then nothing;
6. 32 heavy requests at once (relative batches of 16 states).

Prints the requests, the failures by kind (a 503 that sheds load is counted apart: it is the
answer the service promises past ``MAX_HEAVY``), the longest outage (the longest time without
a successful light request) and the ``/healthz`` latency (p50, p99, max).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import shutil
import socket
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import httpx
import numpy as np
from service import Server

LIGHT = [
    ("GET", "/v1/tables/default/control?x=0.31&y=0.22&psi=0.1&phi=0.05", None),
    ("GET", "/v1/tables/paper/control?x=0.4&y=0.3&psi=0.2&phi=0&method=nearest", None),
    (
        "POST",
        "/v1/tables/default/path",
        {"start": {"x": 0.2, "y": 0.1, "psi": 0, "phi": 0}, "refine": False},
    ),
]
HEAVY = [
    ("POST", "/v1/tables/default/path", {"start": {"x": 0.3, "y": 0.2, "psi": 0.1, "phi": 0}}),
    (
        "POST",
        "/v1/tables/relative/path",
        {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}, "goal": {"x": 0.8, "y": 0.5}},
    ),
]
RELATIVE_BATCH = {
    "states": [[0.1 * i, 0.05 * i, 0.2 * i, 0.0] for i in range(16)],
    "goal": {"x": 1.0, "y": 0.5},
}


class Record:
    """Outcomes by kind and the times of successful light requests, from many threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.kinds: Counter[str] = Counter()
        self.light_ok: list[float] = []
        self.burst = (0.0, 0.0)  # when the 32 heavy requests ran (wall clock)

    def add(self, kind: str, light: bool) -> None:
        with self.lock:
            self.kinds[kind] += 1
            if light and kind == "200":
                self.light_ok.append(time.monotonic())


def _send(client: httpx.Client, method: str, url: str, body: object) -> str:
    try:
        return str(client.request(method, url, json=body).status_code)
    except httpx.HTTPError as exc:
        return type(exc).__name__


def _load(url: str, requests: list, light: bool, record: Record, stop: threading.Event) -> None:  # type: ignore[type-arg]
    with httpx.Client(base_url=url, timeout=30) as client:
        i = 0
        while not stop.is_set():
            method, path, body = requests[i % len(requests)]
            record.add(_send(client, method, path, body), light)
            i += 1


def _health(url: str, stop: Any, latencies: Any) -> None:
    """``/healthz`` timed in a process of its own (the load's threads would otherwise hold its
    GIL): each latency in ms, or -1 for a failure, sent on ``latencies`` at the end."""
    times = []
    with httpx.Client(base_url=url, timeout=30) as client:
        while not stop.is_set():
            t0 = time.perf_counter()
            kind = _send(client, "GET", "/healthz", None)
            latency = (time.perf_counter() - t0) * 1e3 if kind == "200" else -1.0
            times.append((time.time(), latency))
            time.sleep(0.01)
    latencies.send(times)


def _flip(file: Path, dataset: str) -> None:
    with h5py.File(file) as f:
        offset, size = f[dataset].id.get_offset(), f[dataset].id.get_storage_size()
    with open(file, "r+b") as fh:
        fh.seek(offset)
        data = np.frombuffer(fh.read(size), dtype=np.uint8) ^ 0xFF
        fh.seek(offset)
        fh.write(data.tobytes())


def _slow_clients(port: int, count: int) -> list[socket.socket]:
    sockets = []
    for _ in range(count):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
        sockets.append(s)
    return sockets


def _chaos(url: str, port: int, served: Path, source: Path, pause: float, record: Record) -> None:
    """The six events of the module docstring, ``pause`` seconds apart, each logged."""

    def event(name: str) -> None:
        print(f"  {time.strftime('%H:%M:%S')} {name}", flush=True)

    event("cp default.h5 over the served file")
    shutil.copyfile(source / "default.h5", served / "default.h5")
    time.sleep(pause)
    event("truncate the served paper.h5 to 4 KiB")
    os.truncate(served / "paper.h5", 4096)
    time.sleep(pause / 2)
    shutil.copyfile(source / "paper.h5", served / "paper.h5")
    time.sleep(pause / 2)
    event("flip every byte of theta_dot in the served default.h5, in place")
    _flip(served / "default.h5", "theta_dot")
    time.sleep(pause / 2)
    shutil.copyfile(source / "default.h5", served / "default.h5")
    time.sleep(pause / 2)
    event("the tables directory gone for 3 s")
    away = served.with_name("away")
    served.rename(away)
    time.sleep(3)
    away.rename(served)
    time.sleep(pause)
    event("150 slow clients (request heads in part)")
    sockets = _slow_clients(port, 150)
    time.sleep(pause)
    for s in sockets:
        s.close()
    event("32 heavy requests at once (relative batches of 16)")
    record.burst = (time.time(), 0.0)
    with ThreadPoolExecutor(32) as pool, httpx.Client(base_url=url, timeout=60) as client:
        kinds = list(
            pool.map(
                lambda _: _send(client, "POST", "/v1/tables/relative/controls", RELATIVE_BATCH),
                range(32),
            )
        )
    record.burst = (record.burst[0], time.time())
    for kind in kinds:
        record.add(kind, False)
    time.sleep(pause)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tables", type=Path, default=Path("tables"))
    parser.add_argument("--seconds", type=float, default=60)
    parser.add_argument("--clients", type=int, default=6)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        served = Path(tmp) / "tables"
        served.mkdir()
        for name in ("default", "paper", "relative"):
            shutil.copyfile(args.tables / f"{name}.h5", served / f"{name}.h5")
        server = Server(served, reload_interval_s="1", head_timeout_s="2")
        record, stop = Record(), threading.Event()
        threads = [
            threading.Thread(target=_load, args=(server.url, LIGHT, True, record, stop))
            for _ in range(args.clients)
        ]
        threads.append(
            threading.Thread(target=_load, args=(server.url, HEAVY, False, record, stop))
        )
        health_stop, (receiving, sending) = multiprocessing.Event(), multiprocessing.Pipe(False)
        health = multiprocessing.Process(target=_health, args=(server.url, health_stop, sending))
        began = time.monotonic()
        health.start()
        for thread in threads:
            thread.start()
        try:
            pause = max(1.0, (args.seconds - 3) / 8)
            _chaos(server.url, server.port, served, args.tables, pause, record)
            time.sleep(max(0.0, args.seconds - (time.monotonic() - began)))
        finally:
            stopped = time.monotonic()
            stop.set()
            health_stop.set()
            for thread in threads:
                thread.join()
            health_ms = np.array(receiving.recv())
            health.join()
            alive = server.process.poll() is None
            server.stop()
    ended = time.monotonic()
    kinds = dict(record.kinds)
    total = sum(kinds.values())
    shed = kinds.pop("503", 0)
    ok = kinds.pop("200", 0)
    times = [began, *sorted(t for t in record.light_ok if t <= stopped), stopped]
    outage, since = max((b - a, a) for a, b in zip(times, times[1:], strict=False))
    if np.any(health_ms[:, 1] < 0):
        kinds["/healthz failed"] = int(np.sum(health_ms[:, 1] < 0))
    health = health_ms[health_ms[:, 1] >= 0, 1]
    at, latency = health_ms[:, 0], health_ms[:, 1]
    burst = latency[(at >= record.burst[0]) & (at <= record.burst[1]) & (latency >= 0)]
    print(f"{ended - began:.0f} s, server alive at the end: {alive}")
    print(
        f"requests {total}: 200 {ok}, shed (503 Retry-After) {shed}, "
        f"failures {sum(kinds.values())} {kinds}"
    )
    at = time.strftime("%H:%M:%S", time.localtime(time.time() - (time.monotonic() - since)))
    print(f"longest outage (no successful light request) {outage * 1e3:.0f} ms, from {at}")
    print(
        f"/healthz p50 {np.percentile(health, 50):.1f} ms, p99 {np.percentile(health, 99):.1f} ms, "
        f"max {health.max():.1f} ms over {health.size} requests; while the 32 heavy requests "
        f"ran ({record.burst[1] - record.burst[0]:.1f} s): p99 {np.percentile(burst, 99):.1f} ms "
        f"over {burst.size}"
    )


if __name__ == "__main__":
    main()
