"""Backward recursion of dynamic programming over the quantized states and controls.

For every stage k = N-1, ..., 0, every node s and every control u of the grid (paper eq. 3-4):

    s'        = f(s, u)                                   (eq. 10-11,
    ``solver.model.dynamics.step``) v(s, u)   = max(bound violation of s', V_{k+1}(s'))   (level-set
    feasibility) V_k(s)    = min_u v(s, u)
    J_k(s)    = min over u with v(s, u) <= 0 of  L(u) + J_{k+1}(s')     (eq. 3-4, 19)

``V_{k+1}`` is interpolated multilinearly and ``J_{k+1}`` from feasible nodes only
(``solver.model.grid``). The two modes differ only at the end of the horizon:

- ``paper``: ``J_N`` is the terminal penalty at the nodes, ``V_N = -1`` (no terminal
  constraint), next-state lookup nearest-node or linear as configured;
- ``exact``: stage N-1 is solved in closed form at every node
  (``solver.model.dynamics.last_stage``), and, under Euler dynamics, stage N-2 evaluates that
  closed form at the true next state instead of interpolating it (under ``zoh`` the landing is
  a Newton iteration, ~80 times an Euler landing's cost: too dear for every node and control;
  stage N-1 is interpolated).

The model does not depend on x and y, so for one (psi, phi, u) the next state's offset and the
(psi', phi') interpolation weights are the same over the whole x-y plane. Per cell (psi, phi) and
theta_dot the kernel blends the two psi' neighbour planes once (for every phi'; under ``zoh``,
where psi' depends on phi_dot too, per control, for the two phi' planes it reads); per phi_dot
the x-y shift is uniform, so each output row is a weighted sum of 8 contiguous, shifted source rows
with weights constant along y: vectorised passes over the rows compute V, then (only in rows with
a feasible node) the feasible weight and masked cost. These stages compute in float32, the tables'
type; a float32 V too close to 0 to trust its sign is recomputed by the float64 lookup, so the
verdicts V <= 0 are the float64 ones. The closed-form stages stay in float64.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from solver.dp.analytic import backup_analytic, last_stage_nodes
from solver.dp.interpolated import backup_interpolated
from solver.dp.table import TABLE_DTYPE, StageArrays, store_controls
from solver.model.config import Config
from solver.model.dynamics import (
    Problem,
    problem_of,
)
from solver.model.grid import Grid, control_values, grid_of

ProgressCallback = Callable[[int, int], None]


class Stage(NamedTuple):
    """One stage's results, each (npsi, nphi, nx, ny) float32: what a backup writes (the
    controls as values, stored by ``solver.dp.table.store_controls``)."""

    v: np.ndarray
    cost: np.ndarray
    theta_dot: np.ndarray
    phi_dot: np.ndarray


class NextStage(NamedTuple):
    """What a backup reads of stage k + 1, each (npsi, nphi, nx, ny) float32: V, the feasible
    nodes' weight (1 where V <= 0, else 0) and the cost-to-go masked to them (0 elsewhere)."""

    v: np.ndarray
    feasible: np.ndarray
    masked_cost: np.ndarray


class StageWork(NamedTuple):
    """One stage of a build: its index k and how it is solved: ``"last"`` (exact mode's
    stage N-1 in closed form), ``"before_last"`` (exact mode's stage N-2 under Euler, the
    closed form at the true next state), ``"terminal"`` (paper mode's stage N-1, from the
    terminal penalty) or ``"interpolated"`` (from stage k + 1's arrays)."""

    k: int
    kind: str


def stage_order(cfg: Config) -> list[StageWork]:
    """The stages in the order a build solves them, N-1 first (module docstring)."""
    n = cfg.stages
    if cfg.mode != "exact":
        return [StageWork(n - 1, "terminal")] + [
            StageWork(k, "interpolated") for k in range(n - 2, -1, -1)
        ]
    order = [StageWork(n - 1, "last")]
    if cfg.dynamics != "zoh":  # under zoh stage N-2 is interpolated (module docstring)
        order.append(StageWork(n - 2, "before_last"))
    return order + [StageWork(k, "interpolated") for k in range(n - 1 - len(order), -1, -1)]


# How a build solves one stage into its arrays: ``(cfg, work, next_stage, out)``, with
# ``next_stage`` None unless ``work.kind`` is "interpolated" (``solver.dp.cluster`` splits it
# among workers; ``solve_stage`` is the local one).
StageSolver = Callable[[Config, StageWork, "NextStage | None", Stage], None]


def solve(
    cfg: Config,
    out: StageArrays,
    progress: ProgressCallback | None = None,
    solve_one: StageSolver | None = None,
) -> float:
    """Fill ``out`` by backward recursion; return the wall time of the backup in seconds.

    Each stage is solved by ``solve_one`` (default: ``solve_stage``, here); the kernels are
    compiled (or loaded from numba's cache) first, outside the timing. ``progress(done,
    total)`` is called after each stage.
    """
    compile_kernels(cfg)
    solve_one = solve_one or solve_stage
    v, cost = np.asarray(out.feasibility), np.asarray(out.cost_to_go)
    # a stage's controls as the kernels write them (float32), stored by ``store_controls``
    theta_dot, phi_dot = (np.empty(v.shape[1:], TABLE_DTYPE) for _ in range(2))
    start = time.perf_counter()
    for done, work in enumerate(stage_order(cfg), 1):
        next_stage = None
        if work.kind == "interpolated":
            next_stage = next_stage_of(v[work.k + 1], cost[work.k + 1])
        solve_one(cfg, work, next_stage, Stage(v[work.k], cost[work.k], theta_dot, phi_dot))
        store_controls(out, cfg, work.k, theta_dot, phi_dot)
        if progress:
            progress(done, cfg.stages)
    return time.perf_counter() - start


def next_stage_of(v: np.ndarray, cost: np.ndarray) -> NextStage:
    """What a backup reads of a stage whose V and cost-to-go are ``v`` and ``cost``."""
    return NextStage(
        v=v,
        feasible=(v <= 0).astype(TABLE_DTYPE),
        masked_cost=np.where(v <= 0, cost, 0).astype(TABLE_DTYPE),
    )


def solve_stage(
    cfg: Config, work: StageWork, next_stage: NextStage | None, out: Stage, first_psi: int = 0
) -> None:
    """Solve the heading rows ``first_psi ..`` of stage ``work`` that ``out`` holds (each
    ``(rows, nphi, nx, ny)`` float32; all rows by default), all their cells in parallel.

    A row's result depends only on the next stage, so any split of the rows gives the same
    bits: the unit of work ``solver.dp.cluster`` hands to its workers.
    """
    g, p = grid_of(cfg), problem_of(cfg)
    td, pd = control_values(cfg)
    if work.kind == "last":
        _check_arrays(g, td, pd, first_psi, **_named("out_", out))
        last_stage_nodes(g, p, first_psi, out)
    elif work.kind == "before_last":
        backup_before_last(g, p, td, pd, out, first_psi)
    else:
        if work.kind == "terminal":
            next_stage = next_stage_of(*_terminal_arrays(cfg, g, p))
        assert next_stage is not None
        backup_stage(next_stage, g, p, td, pd, cfg.lookup == "nearest", out, first_psi)


def compile_kernels(cfg: Config) -> float:
    """Compile the kernels for ``cfg``'s argument types by a call on a 2x2x2x2 grid (from
    numba's on-disk cache when it is current); return the seconds it took."""
    start = time.perf_counter()
    tiny = np.zeros((2, 2, 2, 2), TABLE_DTYPE)
    g, p = Grid(0.0, 1.0, 2, 0.0, 1.0, 2, 0.0, 1.0, 2, 0.0, 1.0, 2, False), problem_of(cfg)
    td, pd = control_values(cfg)
    out = Stage(tiny, tiny, tiny, tiny)
    last_stage_nodes(g, p, 0, out)
    backup_interpolated(NextStage(tiny, tiny, tiny), g, p, td, pd, False, 0, out)
    backup_analytic(g, p, td, pd, 0, out)
    return time.perf_counter() - start


def _terminal_arrays(cfg: Config, g: Grid, p: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Paper mode's stage N: V = -1 everywhere, J = terminal penalty at the nodes."""
    x = g.x0 + g.hx * np.arange(g.nx)
    y = g.y0 + g.hy * np.arange(g.ny)
    plane = p.terminal_penalty * ((x[:, None] - p.goal_x_m) ** 2 + (y[None, :] - p.goal_y_m) ** 2)
    cost = np.ascontiguousarray(
        np.broadcast_to(plane, (g.npsi, g.nphi, g.nx, g.ny)), dtype=TABLE_DTYPE
    )
    return np.full_like(cost, -1.0), cost


def backup_stage(
    next_stage: NextStage,
    g: Grid,
    p: Problem,
    td_values: np.ndarray,
    pd_values: np.ndarray,
    nearest: bool,
    out: Stage,
    first_psi: int = 0,
) -> None:
    """One stage of the backward recursion from the next stage's arrays (module docstring),
    at the heading rows ``first_psi ..`` that ``out`` holds, all cells in parallel, after
    checking the arrays: float32, C-contiguous, stage-shaped ``(npsi, nphi, nx, ny)`` (``out``
    ``(rows, nphi, nx, ny)``; controls float64)."""
    _check_arrays(g, td_values, pd_values, first_psi, **_named("next_", next_stage))
    _check_arrays(g, td_values, pd_values, first_psi, **_named("out_", out))
    backup_interpolated(next_stage, g, p, td_values, pd_values, bool(nearest), first_psi, out)


def backup_before_last(
    g: Grid,
    p: Problem,
    td_values: np.ndarray,
    pd_values: np.ndarray,
    out: Stage,
    first_psi: int = 0,
) -> None:
    """Exact mode's stage N-2 under Euler dynamics: the next stage is the exact last stage,
    evaluated in closed form at the true next state (``backup_analytic``); the arrays
    checked as by ``backup_stage``."""
    _check_arrays(g, td_values, pd_values, first_psi, **_named("out_", out))
    backup_analytic(g, p, td_values, pd_values, first_psi, out)


def _named(prefix: str, arrays: Stage | NextStage) -> dict[str, np.ndarray]:
    return {prefix + name: array for name, array in arrays._asdict().items()}


def _check_arrays(
    g: Grid,
    td_values: np.ndarray,
    pd_values: np.ndarray,
    first_psi: int,
    **stage_arrays: np.ndarray,
) -> None:
    """Float32, C-contiguous arrays of the stage's shape; those named ``out_*`` may hold
    only the heading rows ``first_psi ..`` (``solve_stage``)."""
    shape = (g.npsi, g.nphi, g.nx, g.ny)
    for name, array in stage_arrays.items():
        if array.dtype != TABLE_DTYPE or not array.flags.c_contiguous:
            raise TypeError(f"{name} must be a C-contiguous float32 array")
        block = name.startswith("out_") and array.ndim == 4
        rows, first = (array.shape[0], first_psi) if block else (g.npsi, 0)
        if array.shape != (rows, *shape[1:]) or not 0 <= first <= g.npsi - rows:
            raise ValueError(
                f"{name} has shape {array.shape} from heading row {first}, expected "
                f"{shape}" + (" or a block of its rows" if block else "")
            )
    for name, array in {"td_values": td_values, "pd_values": pd_values}.items():
        if array.dtype != np.float64 or array.ndim != 1:
            raise TypeError(f"{name} must be a 1-D float64 array")
