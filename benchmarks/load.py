"""Sustained mixed load against a real uvicorn worker (the deployment issue's load figure).

    python benchmarks/load.py [--tables tables] [--seconds 60] [--connections 64] [--warmup 5]
                              [--workers 1 2]

wrk holds the connections for the whole run, cycling through a single control, a batch of
three controls and a closed-loop path on the default table. Prints requests/s, latency
percentiles, the error count (non-2xx responses and socket errors) and the worker's resident
memory at start, after a short warm-up run (which maps in the table pages these requests read)
and after the measured run: the drift is from the warm-up to the end. With ``--workers 1 2``
one run per count of uvicorn workers (the tables mapped read-only by each: one copy in the page
cache), each worker's memory, and the requests/s against the first count's.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import tempfile
import time
from pathlib import Path

from service import Server, _memory, _rss_mb

LUA = """
local requests = {}
local json = {["Content-Type"] = "application/json"}
init = function(args)
  requests[1] = wrk.format("GET", "/v1/tables/default/control?x=0.31&y=0.22&psi=0.1&phi=0.05")
  requests[2] = wrk.format("POST", "/v1/tables/default/controls", json,
    '{"states": [[0.1, 0.2, 0, 0], [0.5, 0.5, 0.3, 0.1], [0.8, 0.2, -0.4, 0]]}')
  requests[3] = wrk.format("POST", "/v1/tables/default/path", json,
    '{"start": {"x": 0.1, "y": 0.1, "psi": 0, "phi": 0}}')
end
local i = 0
request = function()
  i = i % 3 + 1
  return requests[i]
end
"""


def _wrk(connections: int, seconds: int, script: str, url: str) -> str:
    command = ["wrk", "-t2", f"-c{connections}", f"-d{seconds}s", "--timeout", "10s", "--latency"]
    return subprocess.run(
        [*command, "-s", script, url], capture_output=True, text=True, check=True
    ).stdout


def _worker_pids(server: Server, workers: int) -> list[int]:
    """The processes that answer: the server itself, or its uvicorn workers (the children it
    spawned to serve, not multiprocessing's resource tracker)."""
    if workers == 1:
        return [server.process.pid]
    pid = server.process.pid
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        spawned = [
            int(c) for c in children
            if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()
        ]  # fmt: skip
        if len(spawned) >= workers:
            return spawned
        time.sleep(0.1)
    raise RuntimeError(f"{workers} workers did not start")


def _cpu_seconds(pid: int) -> float:
    """User and system CPU time of a process so far (``/proc/PID/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _run(args: argparse.Namespace, workers: int, lua: str) -> float:
    """One measured run against ``workers`` uvicorn workers; prints it, returns requests/s."""
    server = Server(args.tables, workers=str(workers))
    try:
        pids = _worker_pids(server, workers)
        started_text = [_memory(pid) for pid in pids]
        _wrk(args.connections, args.warmup, lua, server.url)
        before = [(_rss_mb(pid), _rss_mb(pid, "RssAnon")) for pid in pids]
        before_text = [_memory(pid) for pid in pids]
        cpu_before = [_cpu_seconds(pid) for pid in pids]
        out = _wrk(args.connections, args.seconds, lua, server.url)
        cpu = [_cpu_seconds(pid) - c for pid, c in zip(pids, cpu_before, strict=True)]
        after = [(_rss_mb(pid), _rss_mb(pid, "RssAnon")) for pid in pids]
        after_text = [_memory(pid) for pid in pids]
    finally:
        server.stop()
    rate = re.search(r"Requests/sec:\s+([\d.]+)", out)
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    sockets = re.search(r"Socket errors: (.*)", out)
    latency = {p: re.search(rf"\s{p}%\s+(\S+)", out) for p in ("50", "99")}
    print(
        f"{workers} worker{'s' if workers > 1 else ''}, {args.connections} connections for "
        f"{args.seconds} s, control / batch / path mixed:"
    )
    print(
        f"  {float(rate[1]) if rate else 0:.0f} requests/s, "
        f"p50 {latency['50'][1] if latency['50'] else '?'}, "
        f"p99 {latency['99'][1] if latency['99'] else '?'}"
    )
    print(
        f"  errors: non-2xx {int(non2xx[1]) if non2xx else 0}, "
        f"socket {sockets[1] if sockets else 'none'}"
    )
    print(f"  CPU seconds per worker during the run: {', '.join(f'{c:.1f}' for c in cpu)}")
    for i, pid in enumerate(pids):
        print(f"  worker {i + 1} (pid {pid}) at start:     {started_text[i]}")
        print(f"  worker {i + 1} after the warm-up:   {before_text[i]}")
        print(f"  worker {i + 1} after the run:       {after_text[i]}")
        print(
            f"  worker {i + 1} drift: RSS {after[i][0] / before[i][0] - 1:+.1%}, "
            f"anonymous (private) {after[i][1] / before[i][1] - 1:+.1%}"
        )
    return float(rate[1]) if rate else 0.0


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tables", type=Path, default=Path("tables"))
    parser.add_argument("--seconds", type=int, default=60)
    parser.add_argument("--connections", type=int, default=64)
    parser.add_argument("--warmup", type=int, default=5, help="seconds of load before 'before'")
    parser.add_argument(
        "--workers", type=int, nargs="+", default=[1], help="uvicorn workers, one run each"
    )
    args = parser.parse_args()
    with tempfile.NamedTemporaryFile("w", suffix=".lua") as lua:
        lua.write(LUA)
        lua.flush()
        rates = {workers: _run(args, workers, lua.name) for workers in args.workers}
    if len(rates) > 1:
        first = args.workers[0]
        for workers, rate in rates.items():
            print(f"{workers} workers: {rate / rates[first]:.2f} x the requests/s of {first}")


if __name__ == "__main__":
    main()
