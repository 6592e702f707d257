"""The main command's builds (``python -m app --build-missing``): the tables of the tables
directory's configs whose files are missing or stale, built beside the service, which serves
each one as it appears.

The service's compiled code is compiled first, in a process per part (``solver.warmup``),
while the cheapest table builds in another (``python -m solver build``: ``build_work``); the
service starts once that code is in numba's cache, so that no worker compiles it (a worker
that compiles holds its memory). The other tables build after that one, cheapest first, at
a lower priority: they take the cores the compile that the first answer waits on leaves
idle. The hot reload serves each table that a build renames into place. Stopping the service
stops the build with SIGTERM, on which a build removes its temporary file: nothing
half-written is ever left in the directory.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from app.jobs import stop_build
from solver.dp.build import is_current
from solver.dp.table import evaluations
from solver.model.config import Config
from solver.model.dynamics import problem_of
from solver.model.parse import load_config
from solver.warmup import warming_up

log = logging.getLogger("app.builder")

REST_NICENESS = 10  # of the builds after the first (``_Builds``)


def stale_configs(directory: Path) -> list[tuple[Path, Config]]:
    """The configs (``directory/*.toml``) whose tables (``NAME.h5`` beside them) are missing
    or stale (``solver.dp.build.is_current``), the cheapest build first (``build_work``);
    ``ConfigError`` for a config that is not valid, before anything is built."""
    loaded = [(path, load_config(path)) for path in sorted(directory.glob("*.toml"))]
    stale = [
        (path, cfg)
        for path, cfg in loaded
        if not is_current(directory / f"{cfg.name}.h5", cfg.source_toml)
    ]
    return sorted(stale, key=lambda item: build_work(item[1]))


def build_work(cfg: Config) -> int:
    """A build's work: its evaluations, each checking the stage's arc on ``arc_pieces``
    chords in a room on ``zoh`` (the default tables' backups: default 45 s, relative 58 s,
    room 150 s, in that order here; by evaluations alone the room came second)."""
    return evaluations(cfg) * problem_of(cfg).arc_pieces


@contextmanager
def building(directory: Path) -> Iterator[None]:
    """Build the stale tables of ``directory`` beside the service (module docstring): enters
    once the service's compiled code is ready, and on exit stops a build still running."""
    stale = stale_configs(directory)
    if not stale:
        yield
        return
    names = ", ".join(cfg.name for _, cfg in stale)
    builds = _Builds(directory, stale)
    # uvicorn, stopped by SIGTERM, raises it again once it has shut down: as an exit, so that
    # the build is stopped below rather than left running
    previous = signal.signal(signal.SIGTERM, _exit)
    warming = []
    try:
        started = time.perf_counter()
        print(
            f"building {names} beside the service; compiling the service's code first "
            "(minutes on a fresh install, seconds after) ...",
            flush=True,
        )
        warming = warming_up([cfg for _, cfg in stale])
        for process in warming:
            process.join()
        if any(process.exitcode != 0 for process in warming):
            log.error("compiling the service's code failed; each worker compiles it itself")
        print(
            f"the service starts ({time.perf_counter() - started:.0f} s); it serves each table "
            "as its build ends",
            flush=True,
        )
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        for process in warming:
            if process.is_alive():
                process.terminate()
        builds.stop()


class _Builds:
    """``python -m solver build`` of the stale configs into ``directory``: the cheapest alone
    first (the first answer's table), then the rest at ``REST_NICENESS``, which yields the
    cores to the service's compile and, once it serves, to its requests."""

    def __init__(self, directory: Path, stale: list[tuple[Path, Config]]) -> None:
        self._lock = threading.Lock()
        self._stopped = False
        self._process = _build(directory, stale[:1])
        threading.Thread(target=self._then, args=(directory, stale[1:]), daemon=True).start()

    def _then(self, directory: Path, rest: list[tuple[Path, Config]]) -> None:
        self._process.wait()
        with self._lock:
            if rest and not self._stopped:
                self._process = _build(directory, rest)
                os.setpriority(os.PRIO_PROCESS, self._process.pid, REST_NICENESS)

    def stop(self) -> None:
        """Stop the build running, and start no other."""
        with self._lock:
            self._stopped = True
            process = self._process
        stop_build(process)


def _build(directory: Path, stale: list[tuple[Path, Config]]) -> subprocess.Popen[bytes]:
    command = [sys.executable, "-m", "solver", "build", "--no-warm-up", "--out", str(directory)]
    return subprocess.Popen([*command, *(str(path) for path, _ in stale)])


def _exit(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)
