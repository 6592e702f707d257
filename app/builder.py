"""The main command's builds (``python -m app --build-missing``): the tables of the tables
directory's configs whose files are missing or stale, built beside the service, which serves
each one as it appears.

The service's compiled code is compiled first, in a process per part (``solver.warmup``),
while the builds run in another (``python -m solver build``, the cheapest first:
``build_work``); the service starts once that code is in numba's cache, so that no worker
compiles it (a worker that compiles holds its memory), and its hot reload then serves each
table that the build renames into place. Stopping the service stops the build with SIGTERM,
on which a build removes its temporary file: nothing half-written is ever left in the
directory.
"""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from solver.dp.build import is_current
from solver.dp.table import evaluations
from solver.model.config import Config
from solver.model.dynamics import problem_of
from solver.model.parse import load_config
from solver.warmup import warming_up

log = logging.getLogger("app.builder")

STOP_WAIT_S = 30.0  # how long a stopped build may take to remove its temporary file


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
    command = [sys.executable, "-m", "solver", "build", "--no-warm-up"]  # the stale ones only
    build = subprocess.Popen([*command, "--out", str(directory), *(str(p) for p, _ in stale)])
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
        _stop(build)


def _exit(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


def _stop(build: subprocess.Popen[bytes]) -> None:
    """Stop ``build`` if it still runs: SIGTERM (its temporary file removed), then SIGKILL."""
    if build.poll() is not None:
        return
    build.terminate()
    try:
        build.wait(timeout=STOP_WAIT_S)
    except subprocess.TimeoutExpired:
        build.kill()
        build.wait()
