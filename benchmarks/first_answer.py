"""A newcomer's first answer: the README's main command from a fresh clone (README, "Quick start").

    python benchmarks/first_answer.py [--rev HEAD] [--limit 900]

Clones this checkout's ``--rev`` into a temporary folder, makes a fresh virtual environment
there (``pip install -e .``, timed), and runs ``python -m app --build-missing`` with an empty
numba cache (``XDG_CACHE_HOME`` pointed at the temporary folder). Every 0.5 s it asks each
default table for a path (``POST /v1/tables/NAME/path``) until each answers 200, and prints when
each first did, counted from the command, with the resident memory (RSS) of the service's
process then. Then it stops the service, starts it again (the later start: tables and cache
there) and prints how long ``/readyz`` took and the RSS after one path.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

BASE = "http://127.0.0.1:8000"
STARTS = {
    "paper": {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}},
    "default": {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}},
    "relative": {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}, "goal": {"x": 1.0, "y": 0.5}},
    "room": {"start": {"x": 0.4, "y": 1.6, "psi": 0, "phi": 0}},
}


def answers(table: str) -> bool:
    """Whether ``table`` answers a path request with a 200 now."""
    request = urllib.request.Request(
        f"{BASE}/v1/tables/{table}/path",
        data=json.dumps(STARTS[table]).encode(),
        headers={"content-type": "application/json"},
    )
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status == 200
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        return False


def rss_mb(pid: int) -> float:
    """The resident memory of process ``pid`` (the service's one worker; not its build and
    warm-up processes), MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1e3
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rev", default="HEAD")
    parser.add_argument("--limit", type=float, default=900.0, help="seconds to wait in all")
    args = parser.parse_args()
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="first-answer-") as folder:
        clone = Path(folder) / "sphere-dp"
        subprocess.run(["git", "clone", "-q", str(root), str(clone)], check=True)
        subprocess.run(["git", "-C", str(clone), "checkout", "-q", args.rev], check=True)
        env = {**os.environ, "XDG_CACHE_HOME": str(Path(folder) / "cache")}
        env.pop("NUMBA_CACHE_DIR", None)
        began = time.perf_counter()
        subprocess.run([sys.executable, "-m", "venv", ".venv"], cwd=clone, check=True)
        subprocess.run(
            [".venv/bin/pip", "install", "-q", "-e", "."],
            cwd=clone,
            check=True,
            capture_output=True,
        )
        print(f"venv and pip install -e .: {time.perf_counter() - began:.1f} s", flush=True)
        command = [".venv/bin/python", "-m", "app", "--build-missing"]
        log = open(Path(folder) / "app.log", "w")  # noqa: SIM115 (closed below)
        began = time.perf_counter()
        service = subprocess.Popen(command, cwd=clone, env=env, stdout=log, stderr=log)
        waiting = set(STARTS)
        try:
            while waiting and time.perf_counter() - began < args.limit:
                for table in sorted(waiting):
                    if answers(table):
                        waiting.discard(table)
                        print(
                            f"{table}: first path answered {time.perf_counter() - began:.1f} s "
                            f"after the command; the service's RSS {rss_mb(service.pid):.0f} MB",
                            flush=True,
                        )
                time.sleep(0.5)
            if waiting:
                print(f"not answered within {args.limit:.0f} s: {', '.join(sorted(waiting))}")
            sizes = {f.stem: f.stat().st_size / 1e6 for f in sorted(clone.glob("tables/*.h5"))}
            print(
                "tables: "
                + ", ".join(f"{name} {mb:.0f} MB" for name, mb in sizes.items())
                + f"; {sum(sizes.values()):.0f} MB in all"
            )
        finally:
            service.terminate()
            service.wait(30)
        began = time.perf_counter()
        service = subprocess.Popen(command[:3], cwd=clone, env=env, stdout=log, stderr=log)
        try:
            while not answers("paper"):
                if time.perf_counter() - began > 120:
                    raise SystemExit("the later start did not answer within 120 s")
                time.sleep(0.1)
            print(
                f"later start: a path answered {time.perf_counter() - began:.1f} s after the "
                f"command; the service's RSS {rss_mb(service.pid):.0f} MB"
            )
        finally:
            service.terminate()
            service.wait(30)
            log.close()


if __name__ == "__main__":
    main()
