"""A build on a dask cluster against the local build (README, "Scale-out"; docs/benchmarks.md).

    python benchmarks/cluster.py [--config tables/default.toml tables/room.toml]

For each config, in one run on this machine: the local build (numba on every core, as
``python -m solver build``) and on one core, then the same config on a
``distributed.LocalCluster`` of 1 and of 2 single-threaded worker processes, and of one worker
with 2 threads (``solver.cluster``; each task's kernel on one numba thread). Prints per
build: wall time of the backup, evaluations/s, evaluations/s per core and its ratio to the
local build's (the efficiency), and, per stage, the bytes scattered to the
workers and gathered back, the tasks, and the seconds spent scattering; each cluster table is
checked bitwise against the local one. Then the constants of the scale-out model in the README:
the throughput per core of a task, the per-stage fixed cost, the scatter bandwidth, and what
reading the next stage from a shared file (the alternative to scattering it) costs here.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numba
import numpy as np

from solver.backup import compile_kernels, next_stage_of, solve
from solver.build import build_table
from solver.cluster import ClusterStages, connect
from solver.config import Config, load_config
from solver.table import DATASETS, evaluations, stage_evaluations


def _bitwise_equal(a: Path, b: Path) -> bool:
    with h5py.File(a) as fa, h5py.File(b) as fb:
        return all(fa[n].attrs["sha256"] == fb[n].attrs["sha256"] for n in DATASETS)


def _cluster_build(
    cfg: Config, path: Path, workers: int, threads: int = 1
) -> tuple[float, ClusterStages]:
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=workers, threads_per_worker=threads, processes=True, host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:  # fmt: skip
        client = connect(cluster.scheduler_address, 300)
        try:
            client.run(compile_kernels, cfg)  # numba's cache loaded, as on a warm worker
            stages = ClusterStages(client, 300)
            table = build_table(cfg, path, None, lambda c, a, p: solve(c, a, p, solve_one=stages))
            return float(table.attrs["build_seconds"]), stages
        finally:
            client.close()


def _shared_read_seconds(path: Path, k: int) -> float:
    """Seconds to read stage ``k``'s V and cost-to-go from the table file (page cache warm)
    and derive what a backup reads: what a worker would pay per stage instead of a scatter."""
    with h5py.File(path) as f:
        offsets = {n: f[n].id.get_offset() for n in ("feasibility", "cost_to_go")}
        shape = f["feasibility"].shape
    times = []
    for _ in range(5):
        started = time.perf_counter()
        v, cost = (
            np.array(np.memmap(path, np.float32, "r", offset=offsets[n], shape=shape)[k])
            for n in ("feasibility", "cost_to_go")
        )
        next_stage_of(v, cost)
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def _report(cfg: Config, out: Path) -> None:
    total = evaluations(cfg)
    cores = os.cpu_count() or 1
    print(f"\n## {cfg.name}: {total:.3g} evaluations, {cfg.stages} stages, {cores} cores here")
    local_path = out / f"{cfg.name}-local.h5"
    compile_kernels(cfg)
    local = float(build_table(cfg, local_path).attrs["build_seconds"])
    local_rate = total / local
    print(f"{'build':28} {'backup s':>9} {'evals/s':>9} {'per core':>9} {'efficiency':>10}")
    print(f"{'local, numba on ' + str(cores) + ' cores':28} {local:9.2f} {local_rate:9.3g} "
          f"{local_rate / cores:9.3g} {'1.00':>10}")  # fmt: skip
    numba.set_num_threads(1)
    one = float(build_table(cfg, out / f"{cfg.name}-one.h5").attrs["build_seconds"])
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    print(f"{'local, numba on 1 core':28} {one:9.2f} {total / one:9.3g} {total / one:9.3g} "
          f"{total / one / (local_rate / cores):10.2f}")  # fmt: skip
    runs = {}
    for workers, threads in ((1, 1), (2, 1), (1, 2)):
        path = out / f"{cfg.name}-cluster{workers}x{threads}.h5"
        seconds, stages = _cluster_build(cfg, path, workers, threads)
        runs[workers, threads] = (seconds, stages)
        rate, used = total / seconds, workers * threads
        same = "bitwise the local table" if _bitwise_equal(path, local_path) else "DIFFERS"
        label = f"cluster, {workers} worker" + ("s" if workers > 1 else "") + f" x {threads}"
        print(f"{label:28} {seconds:9.2f} {rate:9.3g} {rate / used:9.3g} "
              f"{rate / used / (local_rate / cores):10.2f}  {same}")  # fmt: skip
    print("\nper stage, 2 workers (N-1 first):")
    _, stages = runs[2, 1]
    t = stages.transfers
    print(f"{'stage':>5} {'scattered MB':>12} {'gathered MB':>11} {'tasks':>5} "
          f"{'scatter s':>9} {'stage s':>8}")  # fmt: skip
    for i in range(len(t.tasks)):
        print(f"{i + 1:5} {t.scattered[i] / 1e6:12.1f} {t.gathered[i] / 1e6:11.1f} "
              f"{t.tasks[i]:5} {t.scatter_seconds[i]:9.3f} {t.stage_seconds[i]:8.2f}")  # fmt: skip
    # the model's constants (README, "Scale-out")
    per_core = total / one
    scatters = [(b, s) for b, s in zip(t.scattered, t.scatter_seconds, strict=True) if b]
    bandwidth = sum(b for b, _ in scatters) / sum(s for _, s in scatters)
    scatter_s = statistics.median(s for _, s in scatters)
    fixed = [
        stage_s - evals / (2 * per_core) for stage_s, evals in
        zip(t.stage_seconds, stage_evaluations(cfg), strict=True)
    ]  # fmt: skip
    shared = _shared_read_seconds(local_path, 1)
    print(
        f"\nmodel constants: a task's throughput {per_core:.3g} evaluations/s per core; "
        f"scatter bandwidth {bandwidth / 1e6:.0f} MB/s (loopback); per-stage time beyond "
        f"compute/2 cores, median {statistics.median(fixed):.2f} s; reading the next stage "
        f"from the file here instead of a scatter: {shared * 1e3:.0f} ms a worker, against a "
        f"scatter of {scatter_s * 1e3:.0f} ms to both"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", nargs="+", default=["tables/default.toml", "tables/room.toml"])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=Path.cwd()) as tmp:
        for config in args.config:
            _report(load_config(config), Path(tmp))
            sys.stdout.flush()


if __name__ == "__main__":
    main()
