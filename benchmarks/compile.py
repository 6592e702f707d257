"""How long numba compiles on an empty cache (docs/benchmarks.md, "Service").

    python benchmarks/compile.py [tables/default.toml]

Each in a fresh ``NUMBA_CACHE_DIR`` and a process of its own, one after another: the build's
kernels (``solver.dp.backup.compile_kernels``), each part of the service's code alone
(``solver.warmup.warm_up(cfg, part)`` for ``solver.warmup.PARTS``), and then the parts as the
build command and ``python -m app --build-missing`` compile them, a process per part at once
on one cache (``solver.warmup.warming_up``), with the service's own warm-up after them (what
is left: loaded from that cache). Prints each one's seconds.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

CODE = """
import sys, time
from solver.model.parse import load_config
cfg = load_config(sys.argv[2])
began = time.perf_counter()
if sys.argv[1] == "kernels":
    from solver.dp.backup import compile_kernels
    compile_kernels(cfg)
elif sys.argv[1] == "all":
    from solver.warmup import warm_up
    warm_up(cfg)
else:
    from solver.warmup import warm_up
    warm_up(cfg, sys.argv[1])
print(f"{time.perf_counter() - began:.1f}")
"""


def _start(what: str, config: str, cache: str) -> subprocess.Popen[str]:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache}
    command = [sys.executable, "-c", CODE, what, config]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, text=True)


def _seconds(process: subprocess.Popen[str]) -> float:
    out, _ = process.communicate()
    if process.returncode:
        raise SystemExit(f"the compile failed (exit status {process.returncode})")
    return float(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("config", nargs="?", default="tables/default.toml")
    args = parser.parse_args()
    from solver.warmup import PARTS

    print(f"{args.config}, numba on an empty cache, one process each:")
    for what in ("kernels", *PARTS):
        with tempfile.TemporaryDirectory(prefix="sphere-dp-numba-") as cache:
            print(f"  {what} alone: {_seconds(_start(what, args.config, cache)):.1f} s", flush=True)
    with tempfile.TemporaryDirectory(prefix="sphere-dp-numba-") as cache:
        began = time.perf_counter()
        processes = {part: _start(part, args.config, cache) for part in PARTS}
        parts = ", ".join(f"{part} {_seconds(p):.1f} s" for part, p in processes.items())
        rest = _seconds(_start("all", args.config, cache))
        print(
            f"  the parts at once ({parts}), then the service's warm-up {rest:.1f} s: "
            f"{time.perf_counter() - began:.1f} s in all",
            flush=True,
        )


if __name__ == "__main__":
    main()
