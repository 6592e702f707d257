"""A build on a dask cluster against the local build (docs/scale-out.md, docs/benchmarks.md).

    python benchmarks/cluster.py [--config tables/default.toml tables/room.toml] [--repeats 2]

For each config, in one run on this machine: the local build (numba on every core, as
``python -m solver build``) and on one core, then the same config on a
``distributed.LocalCluster`` of 1 and of 2 single-threaded worker processes, and of one worker
with 2 threads (``solver.dp.cluster``; each task's kernel on one numba thread); every build once
in each of ``--repeats`` rounds. Prints per build the medians of the wall time of the backup,
evaluations/s, evaluations/s per core and its ratio to the local build's of the same round
(the efficiency, with its range), and, per stage, the bytes scattered to the workers and
gathered back, the tasks, and the seconds spent scattering; each cluster table is checked
bitwise against the local one. Then the constants of the scale-out model in the README: the
throughput per core of a task, the per-stage fixed cost, the scatter bandwidth, and what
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

from solver.dp.backup import compile_kernels, next_stage_of
from solver.dp.build import build_table
from solver.dp.cluster import ClusterStages, connect
from solver.dp.table import DATASETS, evaluations, stage_evaluations
from solver.model.config import Config
from solver.model.parse import load_config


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
            table = build_table(cfg, path, None, stages.solve)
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


CLUSTERS = ((1, 1), (2, 1), (1, 2))  # (workers, threads each)


def _report(cfg: Config, out: Path, repeats: int) -> None:
    total = evaluations(cfg)
    cores = os.cpu_count() or 1
    print(f"\n## {cfg.name}: {total:.3g} evaluations, {cfg.stages} stages, {cores} cores here")
    local_path = out / f"{cfg.name}-local.h5"
    compile_kernels(cfg)
    times: dict[str, list[float]] = {}
    runs = {}
    same = True
    for _ in range(repeats):  # each kind of build once per round, the rounds one after another
        times.setdefault("local", []).append(
            float(build_table(cfg, local_path).attrs["build_seconds"])
        )
        numba.set_num_threads(1)
        one = build_table(cfg, out / f"{cfg.name}-one.h5").attrs["build_seconds"]
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        times.setdefault("one", []).append(float(one))
        for workers, threads in CLUSTERS:
            path = out / f"{cfg.name}-cluster{workers}x{threads}.h5"
            seconds, stages = _cluster_build(cfg, path, workers, threads)
            runs[workers, threads] = stages
            times.setdefault(f"{workers}x{threads}", []).append(seconds)
            same = same and _bitwise_equal(path, local_path)
    print(f"median of {repeats} rounds; efficiency: evaluations/s per core over the local "
          f"build's, each round's range in brackets")  # fmt: skip
    print(f"{'build':28} {'backup s':>9} {'evals/s':>9} {'per core':>9} {'efficiency':>10}")
    rows = [
        (f"local, numba on {cores} cores", "local", cores),
        ("local, numba on 1 core", "one", 1),
    ]
    rows += [
        (f"cluster, {w} worker{'s' if w > 1 else ''} x {t}", f"{w}x{t}", w * t) for w, t in CLUSTERS
    ]
    for label, key, used in rows:
        seconds = statistics.median(times[key])
        efficiency = [local_s * cores / (s * used)
                      for s, local_s in zip(times[key], times["local"], strict=True)]  # fmt: skip
        print(f"{label:28} {seconds:9.2f} {total / seconds:9.3g} {total / seconds / used:9.3g} "
              f"{statistics.median(efficiency):10.2f} [{min(efficiency):.2f}-"
              f"{max(efficiency):.2f}]")  # fmt: skip
    print("every cluster table bitwise the local one" if same else "a cluster table DIFFERS")
    one = statistics.median(times["one"])
    print("\nper stage, 2 workers (N-1 first):")
    t = runs[2, 1].transfers
    print(f"{'stage':>5} {'scattered MB':>12} {'gathered MB':>11} {'tasks':>5} "
          f"{'scatter s':>9} {'stage s':>8}")  # fmt: skip
    for i in range(len(t.tasks)):
        print(f"{i + 1:5} {t.scattered[i] / 1e6:12.1f} {t.gathered[i] / 1e6:11.1f} "
              f"{t.tasks[i]:5} {t.scatter_seconds[i]:9.3f} {t.stage_seconds[i]:8.2f}")  # fmt: skip
    # the model's constants (docs/scale-out.md)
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
    parser.add_argument("--repeats", type=int, default=2, help="rounds of every build")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=Path.cwd()) as tmp:
        for config in args.config:
            _report(load_config(config), Path(tmp), args.repeats)
            sys.stdout.flush()


if __name__ == "__main__":
    main()
