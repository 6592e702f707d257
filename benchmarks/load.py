"""Sustained mixed load against a real uvicorn worker (the deployment issue's load figure).

    python benchmarks/load.py [--tables tables] [--seconds 60] [--connections 64] [--warmup 5]

wrk holds the connections for the whole run, cycling through a single control, a batch of
three controls and a closed-loop path on the default table. Prints requests/s, latency
percentiles, the error count (non-2xx responses and socket errors) and the worker's resident
memory at start, after a short warm-up run (which maps in the table pages these requests read)
and after the measured run: the drift is from the warm-up to the end.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import tempfile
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


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tables", type=Path, default=Path("tables"))
    parser.add_argument("--seconds", type=int, default=60)
    parser.add_argument("--connections", type=int, default=64)
    parser.add_argument("--warmup", type=int, default=5, help="seconds of load before 'before'")
    args = parser.parse_args()
    server = Server(args.tables)
    try:
        with tempfile.NamedTemporaryFile("w", suffix=".lua") as lua:
            lua.write(LUA)
            lua.flush()
            started_text = _memory(server.process.pid)
            _wrk(args.connections, args.warmup, lua.name, server.url)
            before, before_anon = (_rss_mb(server.process.pid, f) for f in ("VmRSS", "RssAnon"))
            before_text = _memory(server.process.pid)
            out = _wrk(args.connections, args.seconds, lua.name, server.url)
            after, after_anon = (_rss_mb(server.process.pid, f) for f in ("VmRSS", "RssAnon"))
            after_text = _memory(server.process.pid)
    finally:
        server.stop()
    rate = re.search(r"Requests/sec:\s+([\d.]+)", out)
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    sockets = re.search(r"Socket errors: (.*)", out)
    latency = {p: re.search(rf"\s{p}%\s+(\S+)", out) for p in ("50", "99")}
    print(f"{args.connections} connections for {args.seconds} s, control / batch / path mixed:")
    print(
        f"  {float(rate[1]) if rate else 0:.0f} requests/s, "
        f"p50 {latency['50'][1] if latency['50'] else '?'}, "
        f"p99 {latency['99'][1] if latency['99'] else '?'}"
    )
    print(
        f"  errors: non-2xx {int(non2xx[1]) if non2xx else 0}, "
        f"socket {sockets[1] if sockets else 'none'}"
    )
    print(f"  worker at start:     {started_text}")
    print(f"  after the warm-up:   {before_text}")
    print(f"  after the run:       {after_text}")
    print(
        f"  drift: RSS {after / before - 1:+.1%}, "
        f"anonymous (private) {after_anon / before_anon - 1:+.1%}"
    )


if __name__ == "__main__":
    main()
