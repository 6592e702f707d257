"""The service's compiled code for a config, compiled (or loaded from numba's on-disk cache)
ahead of the first request: by the build command beside its backups, so that a fresh install's
first start does not compile for minutes, and by the service as it opens each table.

numba compiles on one core per process; the code is in ``PARTS`` that share little, so a fresh
cache is filled by a process per part (``warming_up``) on as many cores.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from functools import partial
from multiprocessing.process import BaseProcess

import numpy as np

from solver.dp.table import NO_CONTROL, StageArrays, Table, arrays_of
from solver.model.config import Axis, Config
from solver.model.errors import InputError
from solver.nlp.polish import polish
from solver.plan.policy import TABLE_METHODS, control_at
from solver.plan.relative import plan
from solver.plan.rollout import MODES, rollout

# The control methods' and the rollouts' code; the polish's, then a path request's plan (the
# strategy's, after the polish it calls: were that part to plan, it would compile the polish
# again beside this one, whose cache is not yet written).
PARTS = ("plans", "polish")
# Each part's process's niceness: the polish is the longest to compile, the first answer's
# critical path, so the other part yields it its core (and the builds beside, ``app.builder``).
NICENESS = {"plans": 5, "polish": 0}
REPORT_S = 1.0  # a piece of the warm-up this long was compiled: said on the console


def warm_up(
    cfg: Config, part: str | None = None, report: Callable[[str], None] | None = None
) -> float:
    """A control by each method, a path in each mode, the polish and a path request's polished
    plan (its restarts included) on a 2x2x2x2, two-stage stand-in with ``cfg`` and the table's
    array types (read-only float32), so numba's code for them is compiled or loaded; ``part``
    one of ``PARTS`` alone (None: all); each piece that took ``REPORT_S`` or more (compiled)
    told to ``report``; the seconds it took."""
    started = time.perf_counter()
    x, y, psi, phi = (Axis(a.lo, a.hi, 2) for a in cfg.state_grid)
    # two stages of the config's own length: the same compiled code, and the stand-in's plans
    # (a room's restarts polish dozens of them) cost milliseconds
    stages = min(cfg.stages, 2)
    cfg = replace(cfg, state_grid=(x, y, psi, phi), stages=stages, horizon_s=stages * cfg.dt_s)
    arrays = StageArrays.allocate(cfg)
    arrays.feasibility.fill(-1.0)
    arrays.cost_to_go.fill(0.0)
    arrays.control.fill(NO_CONTROL)
    arrays.last_control.fill(0.0)
    for array in arrays_of(arrays).values():  # read-only, as a mapped table's
        array.flags.writeable = False
    stand_in = Table(cfg, arrays)
    # at the goal (clear of a room's obstacles), the angles mid-range
    psi_bounds, phi_bounds = cfg.state_bounds[2:]
    state = (*cfg.goal, (psi_bounds.lo + psi_bounds.hi) / 2, (phi_bounds.lo + phi_bounds.hi) / 2)
    pieces: list[tuple[str, Callable[[], object]]] = []
    if part in (None, "plans"):
        pieces += [
            (f"the {method} control", partial(control_at, stand_in, state, 0, method))
            for method in TABLE_METHODS
        ]
        pieces += [
            (f"the {mode} rollout", partial(rollout, stand_in, state, mode)) for mode in MODES
        ]
    if part in (None, "polish"):
        pieces += [
            ("the polish", partial(polish, stand_in.problem, state, np.zeros((cfg.stages, 2)))),
            ("a path request's plan", partial(_plan_away, stand_in, cfg)),
        ]
    for i, (name, piece) in enumerate(pieces, 1):
        began = time.perf_counter()
        piece()
        if report is not None and time.perf_counter() - began >= REPORT_S:  # compiled, not loaded
            report(f"{name} compiled ({i} of {len(pieces)}, {time.perf_counter() - started:.0f} s)")
    return time.perf_counter() - started


def warm_up_all(configs: Sequence[Config], part: str | None = None, niceness: int = 0) -> None:
    """``warm_up`` of ``part`` for each config, on stdout a line for each piece compiled and
    one when each config is ready, the process's niceness raised by ``niceness``."""
    os.nice(niceness)
    for cfg in configs:
        label = f"{cfg.name}: the service's compiled code ({part or 'all'})"

        def said(line: str, label: str = label) -> None:
            print(f"{label}: {line}", flush=True)

        seconds = warm_up(cfg, part, said)
        print(f"{label} ready in {seconds:.1f} s", flush=True)


def warming_up(configs: Sequence[Config]) -> list[BaseProcess]:
    """``warm_up_all`` of ``configs`` started in a process per part of ``PARTS`` (spawned:
    numba's state is not forked), the processes returned (daemons: they end with their
    parent)."""
    context = multiprocessing.get_context("spawn")
    processes: list[BaseProcess] = [
        context.Process(target=warm_up_all, args=(list(configs), part, NICENESS[part]), daemon=True)
        for part in PARTS
    ]
    for process in processes:
        process.start()
    return processes


def _plan_away(stand_in: Table, cfg: Config) -> None:
    """A path request's plan on ``stand_in`` from the first admissible start of a few spread
    over the box (on a relative table, toward a goal beside the start): its zero cost-to-go
    breaks the polished plan's promise, so the restarts' code is compiled too."""
    for fraction in (0.25, 0.75, 0.5):
        start = tuple(b.lo + fraction * (b.hi - b.lo) for b in cfg.state_bounds)
        goal = (start[0] + 0.1, start[1]) if cfg.relative else None
        try:
            plan(stand_in, start, goal)  # type: ignore[arg-type]
            return
        except InputError:  # in an obstacle's clearance, say
            continue
