"""The service under load, over loopback (docs/benchmarks.md, Service).

    python benchmarks/service.py [--tables tables] [--seconds 10] [--big]

Starts the real server (``python -m app``, one worker) on a free loopback port and drives it
with wrk (Debian's ``wrk``). Prints, in one run:
- requests/s and p50/p99 latency of ``GET .../control`` with each method (``reoptimised``,
  the default: a search over the table's controls; ``interpolated`` and ``nearest``: reads of
  the table) against ``GET /healthz`` served by the same process and settings, alternated five
  times, with the median ratio of each;
- p50/p99 latency of a closed-loop ``POST .../path`` on the default table (one connection);
- the latency at the client of polished and unpolished paths (``"refine": false``) and of
  ``method=refined`` controls from 200 seeded random admissible starts of the default table
  (and 100 of the room, where the tables hold one), one request at a time on one connection,
  p50/p90/p99;
- the worker's resident memory after start and its time from process start to ready;
- the app's own time per request, its ASGI callable driven directly in this process (no
  server, no network): ``/healthz`` and the control request with each method, medians;
- with ``--big``: the same memory and start figures for a table of >= 1 GB, built here into a
  temporary directory (not committed).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from asgi import asgi_get  # type: ignore[import-not-found]

from app.main import create_app
from app.settings import Settings
from solver.plan.policy import METHODS

CONTROL = "/v1/tables/default/control?x=0.31&y=0.22&psi=0.1&phi=0.05"
PATH_BODY = {"start": {"x": 0.0, "y": 0.0, "psi": 0.0, "phi": 0.0}}
ROUNDS = 5  # each endpoint measured this many times, alternating; medians reported
BIG_GRID = {"x": 61, "y": 61, "psi": 61, "phi": 29}  # 6.6e6 states x 10 stages x 16 B


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rss_mb(pid: int, field: str = "VmRSS") -> float:
    """Resident memory in MiB; ``RssAnon`` is the private part, ``RssFile`` the mapped-file part
    (the tables' pages, shared with other workers and reclaimable by the kernel)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field}")


def _memory(pid: int) -> str:
    return (
        f"RSS {_rss_mb(pid):.0f} MiB (anonymous {_rss_mb(pid, 'RssAnon'):.0f} MiB, "
        f"file-backed {_rss_mb(pid, 'RssFile'):.0f} MiB)"
    )


class Server:
    """``python -m app`` (as the Docker image runs it) on a free loopback port, serving
    ``tables``, with ``settings`` as ``SPHERE_DP_`` variables; ready when constructed."""

    def __init__(self, tables: Path, ready_timeout_s: float = 120.0, **settings: str) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "SPHERE_DP_TABLES_DIR": str(tables), "SPHERE_DP_LOG_LEVEL": "warning"}
        env |= {f"SPHERE_DP_{key.upper()}": value for key, value in settings.items()}
        env |= {"SPHERE_DP_HOST": "127.0.0.1", "SPHERE_DP_PORT": str(self.port)}
        started = time.perf_counter()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "app"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        while True:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if self.process.poll() is not None or time.perf_counter() - started > ready_timeout_s:
                raise RuntimeError("the server did not become ready")
            time.sleep(0.02)
        self.ready_s = time.perf_counter() - started
        self.memory = _memory(self.process.pid)

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(timeout=10)


def wrk(url: str, seconds: int, connections: int, script: str | None = None) -> dict[str, float]:
    command = ["wrk", "-t1", f"-c{connections}", f"-d{seconds}s", "--latency", url]
    if script:
        command[1:1] = ["-s", script]
    out = subprocess.run(command, capture_output=True, text=True, check=True).stdout
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))  # type: ignore[union-attr]
    non_2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    # wrk's "Socket errors: connect 0, read 0, write 0, timeout 0" (printed where any occurred)
    socket = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    errors = int(non_2xx.group(1)) if non_2xx else 0
    errors += sum(int(n) for n in socket.groups()) if socket else 0

    def percentile(p: str) -> float:
        value, unit = re.search(rf"\s{p}%\s+([\d.]+)(us|ms|s)", out).groups()  # type: ignore[union-attr]
        return float(value) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[unit]

    return {
        "rate": rate,
        "p50_ms": percentile("50"),
        "p99_ms": percentile("99"),
        "errors": errors,  # every kind: non-2xx answers, failed connections, reads, timeouts
    }


def _big_tables(directory: Path) -> Path:
    text = Path("tables/default.toml").read_text()
    for axis, n in BIG_GRID.items():
        text = re.sub(rf"^{axis} = \[(.*), \d+\]$", rf"{axis} = [\1, {n}]", text, flags=re.M)
    (directory / "big.toml").write_text(text)
    subprocess.run(
        [sys.executable, "-m", "solver", "build", str(directory / "big.toml")],
        check=True,
        stderr=subprocess.DEVNULL,
    )
    (directory / "big.toml").unlink()
    return directory


async def _asgi_medians(
    tables: Path, urls: dict[str, str], repeats: int = 5000
) -> dict[str, float]:
    """Median microseconds per GET of each url through the app's ASGI callable, in-process."""
    app = create_app(Settings(tables_dir=tables))

    async def get(url: str) -> int:
        path, _, query = url.partition("?")
        return await asgi_get(app, path, query)

    medians = {}
    async with app.router.lifespan_context(app):
        for name, url in urls.items():
            if await get(url) != 200:
                raise RuntimeError(f"{url} did not answer 200")
            times = []
            for _ in range(repeats):
                started = time.perf_counter()
                await get(url)
                times.append(time.perf_counter() - started)
            medians[name] = statistics.median(times) * 1e6
    return medians


def _random_starts(url: str, file: Path, count: int = 200) -> None:
    """Client-side latency of paths (polished and not) and refined controls from seeded random
    admissible starts (the accuracy benchmark's: in a room, clear of the obstacles, any
    heading), one request at a time (the workload users send, not one easy start)."""
    import numpy as np
    from accuracy import _random_case  # type: ignore[import-not-found]

    from solver.dp.table import open_table

    cfg = open_table(file).cfg
    rng = np.random.default_rng(0)
    starts = [_random_case(cfg, rng)[0] for _ in range(count)]
    timings: dict[str, list[float]] = {"path polished": [], "path refine=false": [],
                                       "control method=refined": []}  # fmt: skip
    path_url, control_url = f"/v1/tables/{cfg.name}/path", f"/v1/tables/{cfg.name}/control"
    with httpx.Client(base_url=url, timeout=30) as client:
        for x, y, psi, phi in starts:
            start = {"x": x, "y": y, "psi": psi, "phi": phi}
            requests = {
                "path polished": client.build_request("POST", path_url, json={"start": start}),
                "path refine=false": client.build_request(
                    "POST", path_url, json={"start": start, "refine": False}
                ),
                "control method=refined": client.build_request(
                    "GET", control_url, params={**start, "method": "refined"}
                ),
            }
            for name, request in requests.items():
                t0 = time.perf_counter()
                client.send(request).raise_for_status()
                timings[name].append((time.perf_counter() - t0) * 1e3)
    for name, ms in timings.items():
        p50, p90, p99 = np.percentile(ms, [50, 90, 99])
        print(
            f"{cfg.name}: {name:24} from {count} random starts: p50 {p50:.1f} ms, p90 "
            f"{p90:.1f} ms, p99 {p99:.1f} ms (one connection, at the client)"
        )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tables", type=Path, default=Path("tables"))
    parser.add_argument("--seconds", type=int, default=10)
    parser.add_argument("--connections", type=int, default=8)
    parser.add_argument("--big", action="store_true", help="also a >= 1 GB table")
    args = parser.parse_args()

    server = Server(args.tables)
    print(f"worker with {args.tables}: ready {server.ready_s:.2f} s after start, {server.memory}")
    try:
        urls = {"GET /healthz (trivial)": "/healthz"}
        urls |= {f"GET .../control {m}": f"{CONTROL}&method={m}" for m in METHODS}
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in urls}
        for _ in range(ROUNDS):
            for name, url in urls.items():
                runs[name].append(wrk(server.url + url, args.seconds, args.connections))
        trivial = runs["GET /healthz (trivial)"]
        for name, measured in runs.items():
            ratios = [r["rate"] / t["rate"] for r, t in zip(measured, trivial, strict=True)]
            print(
                f"{name:34} {statistics.median(r['rate'] for r in measured):6.0f} req/s, "
                f"p50 {statistics.median(r['p50_ms'] for r in measured):.2f} ms, "
                f"p99 {statistics.median(r['p99_ms'] for r in measured):.2f} ms, "
                f"errors {sum(r['errors'] for r in measured)}; / trivial: median "
                f"{statistics.median(ratios):.1%} ({', '.join(f'{r:.1%}' for r in ratios)})"
            )
        print(f"({args.connections} connections, {args.seconds} s per run)")
        with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as lua:
            lua.write(
                'wrk.method = "POST"\nwrk.headers["Content-Type"] = "application/json"\n'
                f"wrk.body = '{json.dumps(PATH_BODY)}'\n"
            )
        path = wrk(server.url + "/v1/tables/default/path", args.seconds, 1, lua.name)
        os.unlink(lua.name)
        print(
            f"POST .../path closed loop: p50 {path['p50_ms']:.2f} ms, p99 {path['p99_ms']:.2f} "
            f"ms, {path['rate']:.0f} req/s (1 connection, latency seen by the client)"
        )
        _random_starts(server.url, args.tables / "default.h5")
        if (args.tables / "room.h5").exists():
            _random_starts(server.url, args.tables / "room.h5", count=100)
        print(f"worker after the load: {_memory(server.process.pid)}")
    finally:
        server.stop()

    medians = asyncio.run(_asgi_medians(args.tables, urls))
    print(
        "in-process, the app's ASGI callable driven directly (median per request): "
        + ", ".join(f"{name.removeprefix('GET ')} {us:.0f} us" for name, us in medians.items())
    )

    if args.big:
        with tempfile.TemporaryDirectory() as tmp:
            directory = _big_tables(Path(tmp))
            size_gb = sum(p.stat().st_size for p in directory.glob("*.h5")) / 1e9
            big = Server(directory)
            try:
                httpx.get(
                    big.url + "/v1/tables/big/control?x=0.3&y=0.2&psi=0&phi=0"
                ).raise_for_status()
                after = _memory(big.process.pid)
            finally:
                big.stop()
            print(
                f"worker with a {size_gb:.2f} GB table: ready {big.ready_s:.2f} s after start, "
                f"{big.memory} at ready; {after} after a control request"
            )


if __name__ == "__main__":
    main()
