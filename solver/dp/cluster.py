"""Builds on a running ``dask.distributed`` cluster (docs/scale-out.md).

Two levels of parallelism, both on the cluster's own scheduler:

- several configs at once: each build is driven by a thread of the client, all submitting to
  the same cluster; a table of at most ``WHOLE_BELOW`` state-control evaluations is solved
  whole by one task (``solver.dp.backup.solve`` on the worker);
- within a larger table's stage the heading rows are independent given the next stage
  (``solver.dp.backup.solve_stage``), so each stage scatters the next stage's arrays to every
  worker once, solves blocks of rows as tasks (``BLOCKS_PER_THREAD`` per worker thread, for
  balance) and gathers the blocks into the file being built.

Either way the client writes the file, atomically, as a local build does (``solver.dp.build``),
and the table is bitwise the local one: a row's bits depend only on the next stage, never on
which process or thread solved it (on workers whose CPUs compile numba's code alike). A task
runs its kernel on one numba thread: the worker's threads are the parallelism, where numba's
threading layer is thread-safe (OpenMP, as in the image, or TBB; else they take turns).

A worker lost mid-build costs nothing but time: the scheduler re-runs its tasks elsewhere
(the scattered arrays live on every worker), and a stage whose work the cluster dropped all the
same (cancelled its tasks: seen once in a test that kills a worker) is solved once more from a
fresh scatter while the scheduler answers. Every wait has a timeout (``TIMEOUT_ENV``):
a build during which no task finishes for that long, a scheduler that cannot be reached or is
lost, fails with a ``ClusterError`` that says so, and leaves no file under the final name.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import CancelledError, ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numba
import numpy as np

from solver.dp.backup import NextStage, Stage, StageWork, solve, solve_stage
from solver.dp.build import Progress, build_table
from solver.dp.table import DATASETS, TABLE_DTYPE, StageArrays, Table, evaluations
from solver.model.config import Config

SCHEDULER_ENV = "SPHERE_DP_SCHEDULER"
TIMEOUT_ENV = "SPHERE_DP_CLUSTER_TIMEOUT"
DEFAULT_TIMEOUT_S = 300.0
WHOLE_BELOW = 1e9  # evaluations: ~5 s on one core of this machine
BLOCKS_PER_THREAD = 8

ProgressFor = Callable[[Config], Callable[[int, int], None] | None]


class ClusterError(Exception):
    """A cluster build that could not run or finish: the message says why."""


class WorkDropped(ClusterError):
    """Work the cluster cancelled: its scheduler was lost or restarted, or a task's input was
    lost with a worker."""


def timeout_from_env() -> float:
    """Seconds a build waits without progress (``TIMEOUT_ENV``, default 300)."""
    text = os.environ.get(TIMEOUT_ENV, "")
    try:
        value = float(text) if text else DEFAULT_TIMEOUT_S
    except ValueError:
        raise ClusterError(f"{TIMEOUT_ENV}={text!r} is not a number of seconds") from None
    if not value > 0:
        raise ClusterError(f"{TIMEOUT_ENV}={text!r} must be positive")
    return value


def connect(address: str, timeout_s: float) -> Any:
    """A ``distributed.Client`` of the scheduler at ``address``, or a ``ClusterError``."""
    try:
        from distributed import Client
    except ImportError:
        raise ClusterError(
            "a cluster build needs dask.distributed: pip install -e '.[cluster]'"
        ) from None
    try:
        return Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"no dask scheduler at {address} ({exc})") from None


@dataclass
class Transfers:
    """What a split build moved and waited for, per stage: bytes scattered to the workers
    (each copy counted) and gathered back, tasks, seconds scattering and seconds in all."""

    scattered: list[int] = field(default_factory=list)
    gathered: list[int] = field(default_factory=list)
    tasks: list[int] = field(default_factory=list)
    scatter_seconds: list[float] = field(default_factory=list)
    stage_seconds: list[float] = field(default_factory=list)


class ClusterStages:
    """``solver.dp.backup.StageSolver`` on a cluster: each stage's heading rows in blocks, one
    task each (module docstring); ``transfers`` counts what moved."""

    def __init__(self, client: Any, timeout_s: float, blocks: int | None = None) -> None:
        self.client = client
        self.timeout_s = timeout_s
        self.blocks = blocks
        self.transfers = Transfers()

    def solve(self, cfg: Config, out: StageArrays, progress: Progress | None) -> float:
        """``solver.dp.backup.solve`` with each stage solved on the cluster (``build_table``'s
        solver)."""
        return solve(cfg, out, progress, solve_one=self)

    def __call__(
        self, cfg: Config, work: StageWork, next_stage: NextStage | None, out: Stage
    ) -> None:
        """Solve stage ``work`` into ``out``; a stage whose work the cluster dropped is solved
        once more, from a fresh scatter, where the scheduler still answers (else the
        ``ClusterError`` of asking it)."""
        try:
            self._stage(cfg, work, next_stage, out)
        except WorkDropped:  # ``_stage`` first asks the scheduler for its workers
            self._stage(cfg, work, next_stage, out)

    def _stage(
        self, cfg: Config, work: StageWork, next_stage: NextStage | None, out: Stage
    ) -> None:
        started = time.perf_counter()
        threads = _threads(self.client, self.timeout_s)
        blocks = self.blocks or BLOCKS_PER_THREAD * sum(threads.values())
        scattered, scatter_started = 0, time.perf_counter()
        inputs: Any = None
        if next_stage is not None:
            inputs = _call(
                lambda: self.client.scatter([next_stage], broadcast=True, hash=False)[0],
                "scattering the next stage",
                self.timeout_s,
            )
            scattered = sum(a.nbytes for a in next_stage) * len(threads)
        scatter_seconds = time.perf_counter() - scatter_started
        rows = _row_blocks(cfg.state_shape[2], blocks)
        futures = {
            self.client.submit(
                _solve_rows, cfg, work, inputs, first, count, pure=False,
                key=f"{cfg.name}-stage{work.k}-rows{first}-{os.urandom(4).hex()}",
            ): first
            for first, count in rows
        }  # fmt: skip
        gathered = 0
        try:
            for future, block in _completed(
                self.client, futures, self.timeout_s, f"{cfg.name} stage {work.k}"
            ):
                first = futures[future]
                for target, part in zip(out, block, strict=True):
                    target[first : first + part.shape[0]] = part
                gathered += sum(part.nbytes for part in block)
        finally:  # on a failure, the stage's other tasks stop taking the workers' time
            with contextlib.suppress(Exception):
                self.client.cancel([*futures, *([inputs] if inputs is not None else [])])
        self.transfers.scattered.append(scattered)
        self.transfers.gathered.append(gathered)
        self.transfers.tasks.append(len(rows))
        self.transfers.scatter_seconds.append(scatter_seconds)
        self.transfers.stage_seconds.append(time.perf_counter() - started)


def solve_whole(client: Any, timeout_s: float) -> Callable[..., float]:
    """``solver.dp.backup.solve``'s signature, solved by one task on the cluster: the arrays
    come back to the client (for tables of at most ``WHOLE_BELOW`` evaluations)."""

    def run(cfg: Config, out: StageArrays, progress: Callable[[int, int], None] | None) -> float:
        key = f"{cfg.name}-whole-{os.urandom(4).hex()}"
        future = client.submit(_solve_table, cfg, pure=False, key=key)
        ((_, (arrays, seconds)),) = _completed(client, {future: 0}, timeout_s, f"{cfg.name}")
        for name in DATASETS:
            getattr(out, name)[...] = getattr(arrays, name)
        if progress:
            progress(cfg.stages, cfg.stages)
        return float(seconds)

    return run


def build_on_cluster(
    jobs: Sequence[tuple[Config, Path]],
    address: str,
    timeout_s: float,
    progress_for: ProgressFor | None = None,
    whole_below: float = WHOLE_BELOW,
) -> list[Table]:
    """Build each ``(config, path)`` on the cluster at ``address``, all at once (module
    docstring); the tables in ``jobs``' order. The first failure is raised once every build
    has ended; a failed build leaves its path as it was."""
    if not jobs:
        return []
    client = connect(address, timeout_s)
    try:

        def build(job: tuple[Config, Path]) -> Table:
            cfg, path = job
            progress = progress_for(cfg) if progress_for else None
            if evaluations(cfg) <= whole_below:
                return build_table(cfg, path, progress, solve_whole(client, timeout_s))
            return build_table(cfg, path, progress, ClusterStages(client, timeout_s).solve)

        with ThreadPoolExecutor(max(1, len(jobs)), thread_name_prefix="build") as pool:
            futures = [pool.submit(build, job) for job in jobs]
            errors = [f.exception() for f in futures]
        for error in errors:
            if error is not None:
                raise error
        return [f.result() for f in futures]
    finally:
        _close(client)


# numba's ``workqueue`` threading layer (the one left where neither OpenMP nor TBB is
# installed, as in a slim Python image) is not thread-safe: two threads launching parallel
# kernels at once give wrong results. A worker's tasks then take turns (``_kernel_turn``).
_KERNEL_LOCK = threading.Lock()
_SAFE_LAYERS = ("omp", "tbb")


@contextlib.contextmanager
def _kernel_turn() -> Iterator[None]:
    """Hold ``_KERNEL_LOCK`` around a task's kernels unless numba's threading layer, known
    once a parallel kernel has run in this process, is thread-safe."""
    try:
        safe = numba.threading_layer() in _SAFE_LAYERS
    except ValueError:  # no parallel kernel has run here yet: the layer is not chosen
        safe = False
    if safe:
        yield
    else:
        with _KERNEL_LOCK:
            yield


def _solve_rows(
    cfg: Config, work: StageWork, next_stage: NextStage | None, first: int, count: int
) -> Stage:
    """A task: heading rows ``first .. first + count - 1`` of stage ``work``."""
    numba.set_num_threads(1)
    nx, ny, _, nphi = cfg.state_shape
    shape = (count, nphi, nx, ny)
    out = Stage(*(np.empty(shape, TABLE_DTYPE) for _ in range(4)))
    with _kernel_turn():
        solve_stage(cfg, work, next_stage, out, first)
    return out


def _solve_table(cfg: Config) -> tuple[StageArrays, float]:
    """A task: a whole table, in memory, and the seconds its backup took."""
    numba.set_num_threads(1)
    arrays = StageArrays.allocate(cfg)
    with _kernel_turn():
        return arrays, solve(cfg, arrays)


def _row_blocks(rows: int, blocks: int) -> list[tuple[int, int]]:
    """``rows`` split into at most ``blocks`` contiguous blocks as even as can be: (first,
    count) each."""
    blocks = max(1, min(blocks, rows))
    bounds = [math.floor(rows * b / blocks) for b in range(blocks + 1)]
    return [(lo, hi - lo) for lo, hi in zip(bounds, bounds[1:], strict=False) if hi > lo]


def _threads(client: Any, timeout_s: float) -> dict[str, int]:
    """Every worker's threads by address, waiting (within the timeout) for at least one."""
    deadline = time.monotonic() + timeout_s
    while True:
        threads = _call(
            partial(_within, client.nthreads, timeout_s),
            "asking the scheduler for its workers",
            timeout_s,
        )
        if threads:
            return threads
        if time.monotonic() > deadline:
            raise ClusterError(f"the cluster had no worker for {timeout_s:g} s")
        time.sleep(0.2)


def _within(fn: Callable[[], Any], timeout_s: float) -> Any:
    """``fn()``, or a ``TimeoutError`` after ``timeout_s`` (for the client's calls that take
    no timeout of their own; the thread left waiting ends with the client)."""
    pool = ThreadPoolExecutor(1, thread_name_prefix="cluster-call")
    try:
        return pool.submit(fn).result(timeout=timeout_s)
    finally:
        pool.shutdown(wait=False)


def _completed(
    client: Any, futures: dict[Any, int], timeout_s: float, what: str
) -> Iterator[tuple[Any, Any]]:
    """Each future with its result as it finishes, waiting at most ``timeout_s`` for the
    next one."""
    from distributed import wait

    def next_done() -> tuple[set[Any], set[Any]]:
        with client.as_current():
            return wait(pending, timeout=timeout_s, return_when="FIRST_COMPLETED")

    pending = set(futures)
    while pending:
        done, pending = _call(next_done, what, timeout_s)
        for future in done:
            yield future, _call(partial(future.result, timeout=timeout_s), what, timeout_s)


def _call(fn: Callable[[], Any], what: str, timeout_s: float) -> Any:
    """``fn()``; a wait past ``timeout_s``, work the cluster cancelled or a lost connection
    as a ``ClusterError`` naming ``what`` was under way."""
    try:
        return fn()
    except TimeoutError:
        raise ClusterError(
            f"{what}: nothing finished within {timeout_s:g} s (${TIMEOUT_ENV}): is the "
            "scheduler up, and has it workers?"
        ) from None
    except CancelledError:
        raise WorkDropped(
            f"{what}: the cluster dropped the work (its scheduler was lost or restarted)"
        ) from None
    except OSError as exc:
        raise ClusterError(f"{what}: lost the connection to the cluster ({exc})") from None
    except Exception as exc:  # raised by a task on a worker (KilledWorker, other code there)
        raise ClusterError(f"{what}: a task failed ({type(exc).__name__}: {exc})") from None


def _close(client: Any) -> None:
    with contextlib.suppress(OSError, TimeoutError):  # a scheduler gone: nothing to close
        client.close(timeout=5)
