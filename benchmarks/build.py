"""Backup kernel throughput and the cost of a build (docs/benchmarks.md, Build).

    python benchmarks/build.py [--config tables/default.toml] [--repeats 3]

Prints, in one run:
- evaluations/s of the numba kernel on the config (median of repeats; one evaluation per
  state, per control, per stage), and under the other dynamics (``euler``, ``zoh``) on the
  same grid, with the ratio of the two;
- evaluations/s of the plain vectorised-NumPy backup (``references.backup``) on a grid small
  enough to finish in seconds, and the ratio of the two;
- JIT compile time with an empty numba cache, and the load time from a warm cache;
- wall time, peak resident memory and file size of ``python -m solver build`` of the config.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from solver.dp.backup import solve
from solver.dp.table import StageArrays, evaluations
from solver.model.parse import load_config, parse_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # references/: not installed
from references.backup import reference_solve  # noqa: E402

SMALL_GRID = {"x": 7, "y": 7, "psi": 7, "phi": 5}


def _small_config(text: str) -> str:
    lines = []
    for line in text.splitlines():
        key = line.split("=")[0].strip()
        if key in SMALL_GRID and line.strip().startswith(key) and "[" in line:
            lo_hi = line.split("[", 1)[1].rsplit(",", 1)[0]
            line = f"{key} = [{lo_hi}, {SMALL_GRID[key]}]"
        lines.append(line)
    return "\n".join(lines) + "\n"


def _compile_seconds(cache_dir: str) -> float:
    code = (
        "import time; from solver.model.parse import load_config; from solver.dp.backup import "
        "compile_kernels; print(compile_kernels(load_config('tables/default.toml')))"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    out.check_returncode()
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", default="tables/default.toml")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cfg = load_config(args.config)
    n_eval = evaluations(cfg)
    print(
        f"config {args.config}: states {cfg.state_shape}, controls {cfg.control_shape}, "
        f"N = {cfg.stages}, {n_eval:.3g} evaluations per build; {os.cpu_count()} CPUs"
    )

    with tempfile.TemporaryDirectory() as cache:
        cold = _compile_seconds(cache)
        warm = _compile_seconds(cache)
    print(f"JIT compile: {cold:.2f} s with an empty cache, {warm:.3f} s from numba's cache")

    arrays = StageArrays.allocate(cfg)
    seconds = [solve(cfg, arrays) for _ in range(args.repeats)]
    kernel_rate = n_eval / statistics.median(seconds)
    print(
        f"kernel: median {statistics.median(seconds):.3f} s per backup "
        f"({', '.join(f'{s:.3f}' for s in seconds)}), {kernel_rate:.3g} evaluations/s"
    )

    other = replace(cfg, dynamics="zoh" if cfg.dynamics == "euler" else "euler")
    other_seconds = [solve(other, arrays) for _ in range(args.repeats)]
    times = {cfg.dynamics: seconds, other.dynamics: other_seconds}
    print(
        f"kernel under {other.dynamics} dynamics, same grid: median "
        f"{statistics.median(other_seconds):.3f} s "
        f"({', '.join(f'{s:.3f}' for s in other_seconds)}); zoh / euler "
        f"{statistics.median(times['zoh']) / statistics.median(times['euler']):.2f}x"
    )

    small = parse_config(_small_config(cfg.source_toml), name="small")
    started = time.perf_counter()
    reference_solve(small)
    numpy_seconds = time.perf_counter() - started
    numpy_rate = evaluations(small) / numpy_seconds
    small_arrays = StageArrays.allocate(small)
    small_kernel = evaluations(small) / min(solve(small, small_arrays) for _ in range(3))
    print(
        f"NumPy reference on {small.state_shape} states: {numpy_seconds:.2f} s, "
        f"{numpy_rate:.3g} evaluations/s (kernel on that grid: {small_kernel:.3g}/s)"
    )
    print(f"ratio kernel (default grid) / NumPy: {kernel_rate / numpy_rate:.0f}x")

    with tempfile.TemporaryDirectory() as out:
        # VmHWM, the peak resident size of this process image (ru_maxrss would carry over
        # the parent's peak across fork and exec)
        code = (
            "import re; from pathlib import Path; from solver.cli import main; "
            f"main(['build', {args.config!r}, '--out', {out!r}]); "
            "print(re.search(r'VmHWM:\\s+(\\d+)', Path('/proc/self/status').read_text())[1])"
        )
        started = time.perf_counter()
        result = subprocess.run(
            [sys.executable, "-c", code], check=True, capture_output=True, text=True
        )
        wall = time.perf_counter() - started
        peak_mb = int(result.stdout.strip().splitlines()[-1]) / 1024
        size_mb = sum(p.stat().st_size for p in Path(out).glob("*.h5")) / 1e6
    print(
        f"build: {wall:.2f} s wall (process start, compile-cache load, backup, checksums, "
        f"fsync), peak RSS {peak_mb:.0f} MB, file {size_mb:.1f} MB "
        f"(limit 1.5 x size + 200 = {1.5 * size_mb + 200:.0f} MB)"
    )


if __name__ == "__main__":
    main()
