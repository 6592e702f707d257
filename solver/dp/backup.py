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

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import numba
import numpy as np

from solver.dp.table import TABLE_DTYPE, StageArrays
from solver.model.config import Config
from solver.model.dynamics import (
    BOUND_TOLERANCE,
    Problem,
    angle_violation,
    arc_clearance,
    arc_points,
    clearance_violation,
    control_violation,
    euler_landing,
    inside_violation,
    last_stage,
    pendulum_share,
    problem_of,
    shaft_share,
    stage_cost,
    step,
    turn_violation,
    violation,
)
from solver.model.grid import Grid, control_values, grid_of, locate, locate_psi, multilinear
from solver.model.room import depth_along, near, point_segment_distance, reach_box

ProgressCallback = Callable[[int, int], None]


class Stage(NamedTuple):
    """One stage's results, each (npsi, nphi, nx, ny) float32: what a backup writes."""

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
    arrays = [np.asarray(a) for a in (out.feasibility, out.cost_to_go, out.theta_dot, out.phi_dot)]

    def stage(k: int) -> Stage:
        return Stage(*(a[k] for a in arrays))

    start = time.perf_counter()
    for done, work in enumerate(stage_order(cfg), 1):
        next_stage = None
        if work.kind == "interpolated":
            after = stage(work.k + 1)
            next_stage = next_stage_of(after.v, after.cost)
        solve_one(cfg, work, next_stage, stage(work.k))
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
        _last_stage_nodes(g, p, first_psi, out)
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
    _last_stage_nodes(g, p, 0, out)
    _backup_interpolated(NextStage(tiny, tiny, tiny), g, p, td, pd, False, 0, out)
    _backup_analytic(g, p, td, pd, 0, out)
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
    _backup_interpolated(next_stage, g, p, td_values, pd_values, bool(nearest), first_psi, out)


def backup_before_last(
    g: Grid,
    p: Problem,
    td_values: np.ndarray,
    pd_values: np.ndarray,
    out: Stage,
    first_psi: int = 0,
) -> None:
    """Exact mode's stage N-2 under Euler dynamics: the next stage is the exact last stage,
    evaluated in closed form at the true next state (``_backup_analytic``); the arrays
    checked as by ``backup_stage``."""
    _check_arrays(g, td_values, pd_values, first_psi, **_named("out_", out))
    _backup_analytic(g, p, td_values, pd_values, first_psi, out)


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


# PARALLEL_BODIES: numba (0.68) loses writes made through a NamedTuple's array fields inside
# a ``prange`` body, and NamedTuples of arrays built in one read out of bounds; so a parallel
# loop's body unpacks its arrays before the loop or calls a function that does the work.


@numba.njit(cache=True, parallel=True, nogil=True)
def _last_stage_nodes(g, p, first_psi, out):
    """Exact stage N-1 at every node of the heading rows ``first_psi ..`` that ``out`` holds
    (``solver.model.dynamics.last_stage``)."""
    out_v, out_cost, out_td, out_pd = out  # (see ``PARALLEL_BODIES``)
    for row in numba.prange(out_v.shape[0]):
        ip = first_psi + row
        psi = g.psi0 + ip * g.hpsi
        for iq in range(g.nphi):
            phi = g.phi0 + iq * g.hphi
            for ix in range(g.nx):
                x = g.x0 + ix * g.hx
                for iy in range(g.ny):
                    y = g.y0 + iy * g.hy
                    td, pd, cost, v = last_stage(x, y, psi, phi, p)
                    out_v[row, iq, ix, iy] = v
                    out_cost[row, iq, ix, iy] = cost if v <= 0.0 else math.inf
                    out_td[row, iq, ix, iy] = td
                    out_pd[row, iq, ix, iy] = pd


# The interpolated stages compute in float32, the tables' type, one float32 lane per node along
# y, rows padded to a multiple of LANES. A float32 V within BORDER (relative to the largest
# |V| it was interpolated from; its rounding error is below 1e-6 of that) of 0 is settled in
# float64 by the float64 lookup, so every verdict V <= 0 is the float64 one.
LANES = 16
SCALAR = np.float32
TINY = np.float32(1e-45)  # the least positive float32: keeps a positive violation positive
BORDER = 1e-6


@numba.njit(cache=True, inline="always")
def _narrow(value):
    """``value`` as float32, a positive value staying positive (so v <= 0 keeps its verdict)."""
    narrow = SCALAR(value)
    return TINY if value > 0.0 and narrow <= 0.0 else narrow


@numba.njit(cache=True)
def _y_padding(g, p, td_values, pd_values):
    """Columns of edge values that a y row may need on either side, so that a row read at any
    control's y shift stays inside the padded row (a bound on |dy| / hy, plus margin)."""
    td_max = max(abs(td_values.min()), abs(td_values.max()))
    pd_max = max(abs(pd_values.min()), abs(pd_values.max()))
    return int(p.radius_m * p.dt_s * (td_max + pd_max) / g.hy) + 2


class Keeps(NamedTuple):
    """A cell's running choice per node (nx, nyv) float32: the least V seen and its control,
    the cheapest feasible total and its control (controls as grid indices, -1 for none)."""

    least_v: np.ndarray
    least_u: np.ndarray
    best_cost: np.ndarray
    best_u: np.ndarray


class Layout(NamedTuple):
    """Where the blended next stage lies in ``q`` (``_blend_psi``): a third of ``volume``
    floats per array, ``plane`` per phi' plane, ``nyp`` per row, of which ``pad`` columns of
    padding before the row; ``left`` and ``right`` edge columns filled for this theta_dot."""

    volume: int
    plane: int
    nyp: int
    pad: int
    left: int
    right: int


class Successor(NamedTuple):
    """Where a control moves a cell's nodes: the next angles' cell, heading nodes jp0, jp1
    (weight wp on jp1), pendulum nodes jq, jq + 1 (weight wq on jq + 1), and the contact
    point's displacement (dx, dy)."""

    jp0: int
    jp1: int
    wp: float
    jq: int
    wq: float
    dx: float
    dy: float


class Rows(NamedTuple):
    """Per output row i (x) of a cell, for one control: the first source row's offset in
    ``q``, the 8 weights, the row's own violation (x and the angles), the tolerance within
    which its float32 V is settled in float64, the next x's cell (i0, weight a), and the
    row's own x."""

    start: np.ndarray
    weights: np.ndarray
    v: np.ndarray
    tol: np.ndarray
    i0: np.ndarray
    a: np.ndarray
    x: np.ndarray


class Columns(NamedTuple):
    """Per output column j (y), for one control: the next y's violation and cell (iy0, wy),
    and the column's own y."""

    v: np.ndarray
    iy0: np.ndarray
    wy: np.ndarray
    y: np.ndarray


@numba.njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def _backup_interpolated(next_stage, g, p, td_values, pd_values, nearest, first_psi, out):
    """A stage whose next stage is interpolated (module docstring), at the heading rows
    ``first_psi ..`` that ``out`` holds.

    Per cell (psi, phi) and heading rate theta_dot, the next heading psi' is fixed: the two
    psi' neighbour planes of V, feasibility and masked cost are blended once, for every phi'
    plane, into y-padded float32 rows (``q``). Per phi_dot, the x-y shift is then the same at
    every node, so each output row is a weighted sum of 8 contiguous source rows (2 phi'
    planes x 2 x rows x 2 y offsets) with weights constant along y (``_accumulate``). Where
    one y offset and weight would not reproduce the per-node lookup, ``_accumulate_general``
    reads node by node.
    """
    nx, ny, nphi = g.nx, g.ny, g.nphi
    v_next = next_stage.v
    pad = _y_padding(g, p, td_values, pd_values)
    nyv = -(-ny // LANES) * LANES
    nyp = pad + nyv + pad + 1
    plane = nx * nyp
    volume = nphi * plane
    row_max = np.empty((g.npsi, nphi, nx))  # the largest |V| of each row, without temporaries
    for jp in range(g.npsi):
        for jq in range(nphi):
            for i in range(nx):
                largest = 0.0
                for j in range(ny):
                    largest = max(largest, abs(v_next[jp, jq, i, j]))
                row_max[jp, jq, i] = largest
    layout = Layout(volume=volume, plane=plane, nyp=nyp, pad=pad, left=0, right=0)
    for cell in numba.prange(out.v.shape[0] * nphi):
        _interpolated_cell(
            first_psi + cell // nphi, cell % nphi, next_stage, row_max, layout, g, p, td_values,
            pd_values, nearest, out, cell // nphi,
        )  # fmt: skip


@numba.njit(cache=True, error_model="numpy")
def _interpolated_cell(
    ip, iq, next_stage, row_max, layout, g, p, td_values, pd_values, nearest, out, row
):
    """``_backup_interpolated`` at cell (psi node ip, phi node iq): every control at every
    node of the x-y plane, written to ``out``'s heading row ``row`` (a function of its own:
    ``PARALLEL_BODIES``)."""
    nx, ny, nphi = g.nx, g.ny, g.nphi
    npd = pd_values.size
    v_next = next_stage.v
    volume, plane, nyp, pad = layout.volume, layout.plane, layout.nyp, layout.pad
    nyv = -(-ny // LANES) * LANES
    psi = g.psi0 + ip * g.hpsi
    phi = g.phi0 + iq * g.hphi
    q = np.zeros(3 * volume, SCALAR)
    jq_of = np.empty(npd, np.int64)
    wq_of = np.empty(npd)
    for ipd in range(npd):
        _, _, _, phi1 = step(0.0, 0.0, psi, phi, td_values[0], pd_values[ipd], p)
        jq_of[ipd], wq_of[ipd] = locate(phi1, g.phi0, g.hphi, nphi, nearest)
    q_lo, q_hi = jq_of.min(), jq_of.max() + 1
    columns = Columns(
        v=np.full(nyv, np.inf, SCALAR),  # the padding lanes are never feasible
        iy0=np.empty(ny, np.int64),
        wy=np.empty(ny),
        y=g.y0 + g.hy * np.arange(ny),
    )
    rows = Rows(
        start=np.empty(nx, np.int64),
        weights=np.empty((nx, 8), SCALAR),
        v=np.empty(nx, SCALAR),
        tol=np.empty(nx, SCALAR),
        i0=np.empty(nx, np.int64),
        a=np.empty(nx),
        x=g.x0 + g.hx * np.arange(nx),
    )
    keeps = Keeps(
        least_v=np.full((nx, nyv), np.inf, SCALAR),
        least_u=np.full((nx, nyv), -1.0, SCALAR),
        best_cost=np.full((nx, nyv), np.inf, SCALAR),
        best_u=np.full((nx, nyv), -1.0, SCALAR),
    )
    blended = np.full((nphi, nx), -1.0, SCALAR)  # zoh: the control whose rows q holds
    arc = Arc(
        points=np.zeros((p.arc_pieces + 1, 3)),
        inverse_length2=np.zeros(p.arc_pieces),
        extent=np.zeros(6),
    )
    v_row = np.empty(nyv, SCALAR)
    for itd in range(td_values.size):
        td = td_values[itd]
        _, _, psi1, _ = step(0.0, 0.0, psi, phi, td, pd_values[0], p)
        jp0, jp1, wp = locate_psi(psi1, g, nearest)  # psi' of every phi_dot under Euler
        # the edge columns this theta_dot's y shifts read
        oy_lo, oy_hi = 0, -1
        for ipd in range(npd):
            _, dy, _, _ = step(0.0, 0.0, psi, phi, td, pd_values[ipd], p)
            oy = int(math.floor(dy / g.hy))
            oy_lo, oy_hi = min(oy_lo, oy), max(oy_hi, oy)
        left = min(-oy_lo, pad)
        right = min(oy_hi + 1, nyp - pad - ny)
        layout = Layout(volume=volume, plane=plane, nyp=nyp, pad=pad, left=left, right=right)
        if not p.zoh:
            _blend(next_stage, jp0, jp1, wp, q_lo, q_hi, layout, q)
        for ipd in range(npd):
            pd = pd_values[ipd]
            dx, dy, psi1, phi1 = step(0.0, 0.0, psi, phi, td, pd, p)
            v_angles = angle_violation(psi1, phi1, p)
            if p.arc_pieces > 1:
                v_angles = max(v_angles, _trace_arc(psi, phi, td, pd, p, arc))
            jq, wq = jq_of[ipd], wq_of[ipd]
            if p.zoh:  # this control's psi', for the two phi' planes it reads: V's
                # rows now, the others' as ``_accumulate`` needs them (``blended``)
                jp0, jp1, wp = locate_psi(psi1, g, nearest)
                _blend_psi(v_next, jp0, jp1, wp, jq, jq + 1, layout, q, 0)
            at = Successor(jp0=jp0, jp1=jp1, wp=wp, jq=jq, wq=wq, dx=dx, dy=dy)
            # the y shift as one offset and weight for the whole row, checked against
            # the per-node lookup (clamped at the edges, where the padding repeats them)
            s = dy / g.hy
            oy = int(math.floor(s))
            b = s - oy
            if nearest:
                b = 1.0 if b >= 0.5 else 0.0
            uniform = -left <= oy < min(right, pad)
            for j in range(ny):
                y1 = g.y0 + j * g.hy + dy
                columns.v[j] = _narrow(
                    violation(y1, p.y_lo, p.y_hi) if p.arc_pieces == 1
                    else _extent_violation(g.y0 + j * g.hy, arc.extent[2:4], y1, p.y_lo, p.y_hi, p)
                )  # fmt: skip
                columns.iy0[j], columns.wy[j] = locate(y1, g.y0, g.hy, ny, nearest)
                shifted = min(max(j + oy + b, 0.0), ny - 1.0)
                if abs(shifted - (columns.iy0[j] + columns.wy[j])) > 1e-9:
                    uniform = False
            w0 = (1.0 - wq) * (1.0 - b)
            w1 = (1.0 - wq) * b
            w2 = wq * (1.0 - b)
            w3 = wq * b
            for i in range(nx):
                x1 = g.x0 + i * g.hx + dx
                v_x = (
                    violation(x1, p.x_lo, p.x_hi) if p.arc_pieces == 1
                    else _extent_violation(g.x0 + i * g.hx, arc.extent[0:2], x1, p.x_lo, p.x_hi, p)
                )  # fmt: skip
                rows.v[i] = _narrow(max(v_angles, v_x))
                i0, a = locate(x1, g.x0, g.hx, nx, nearest)
                rows.i0[i], rows.a[i] = i0, a
                rows.start[i] = jq * plane + i0 * nyp + pad
                a0 = 1.0 - a
                weights = (a0 * w0, a0 * w1, a0 * w2, a0 * w3, a * w0, a * w1, a * w2, a * w3)
                for k in range(8):
                    rows.weights[i, k] = weights[k]
                largest = 0.0
                for jp in (jp0, jp1):
                    for c in range(2):
                        for r in range(2):
                            largest = max(largest, row_max[jp, jq + c, i0 + r])
                rows.tol[i] = BORDER * largest
            cost_here = stage_cost(td, pd, p)
            u = SCALAR(itd * npd + ipd)
            if uniform:
                _accumulate(
                    q, layout, rows, oy, columns, SCALAR(cost_here), u, keeps, v_row,
                    next_stage, at, blended, arc, p,
                )  # fmt: skip
            else:
                _accumulate_general(next_stage, at, rows, columns, cost_here, u, keeps, arc, p)
    _write_cell(keeps, td_values, pd_values, row, iq, ny, out)


@numba.njit(cache=True, inline="always")
def _blend(next_stage, jp0, jp1, wp, q_lo, q_hi, layout, q):
    """``_blend_psi`` of the next stage's three arrays into their thirds of ``q``."""
    volume = layout.volume
    _blend_psi(next_stage.v, jp0, jp1, wp, q_lo, q_hi, layout, q, 0)
    _blend_psi(next_stage.feasible, jp0, jp1, wp, q_lo, q_hi, layout, q, volume)
    _blend_psi(next_stage.masked_cost, jp0, jp1, wp, q_lo, q_hi, layout, q, 2 * volume)


@numba.njit(cache=True, fastmath={"contract"})
def _blend_psi(array, jp0, jp1, wp, q_lo, q_hi, layout, q, offset):
    """q[offset + (jq*nx + i)*nyp + pad + j] = ``array`` (one of the next stage's) at heading
    psi' (between nodes jp0 and jp1, weight wp on jp1), phi' node jq, node (i, j), for jq in
    [q_lo, q_hi], in float32; each row extended with its edge values by ``layout.left`` and
    ``layout.right`` columns."""
    for jq in range(q_lo, q_hi + 1):
        for i in range(array.shape[2]):
            _blend_row(array, jp0, jp1, wp, jq, i, layout, q, offset)


@numba.njit(cache=True, fastmath={"contract"}, inline="always")
def _blend_row(array, jp0, jp1, wp, jq, i, layout, q, offset):
    """Row (jq, i) of ``_blend_psi``."""
    nx, ny = array.shape[2], array.shape[3]
    w0 = SCALAR(1.0 - wp)
    w1 = SCALAR(wp)
    start = np.uint64(offset + (jq * nx + i) * layout.nyp + layout.pad)
    row0 = array[jp0, jq, i]
    row1 = array[jp1, jq, i]
    for j in range(ny):
        q[start + np.uint64(j)] = w0 * row0[j] + w1 * row1[j]
    first = q[start]
    before = start - np.uint64(layout.left)
    for k in range(layout.left):
        q[before + np.uint64(k)] = first
    last = q[start + np.uint64(ny - 1)]
    end = start + np.uint64(ny)
    for k in range(layout.right):
        q[end + np.uint64(k)] = last


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")
def _accumulate(
    q, layout, rows, oy, columns, cost_here, u, keeps, v_row, next_stage, at, blended, arc, p
):  # fmt: skip
    """One control at every node of a cell: output row i is read from rows i0, i0 + 1 of
    phi' planes jq, jq + 1 (from ``rows.start[i]``, shifted by ``oy`` columns) with the 8
    weights ``rows.weights[i]``.

    A first pass per row computes V (``_settle`` redoes in float64 any within ``rows.tol``
    of 0), a second keeps the least-violating control; only a row with a feasible node takes
    the third, the feasible weight and the masked cost, and keeps the cheapest feasible
    control. In a room, the first pass's V is raised by the obstacles' clearance violation
    along each node's segment (``_clearance_row``). Under ``zoh`` the rows that third pass
    reads are blended into ``q`` here, once per control (``blended[jq, i] == u``: the control
    whose rows q holds).
    Unsigned offsets: no negative-index wrap-around in the loops."""
    least_v, least_u, best_cost, best_u = keeps
    one = np.uint64(1)
    u_plane = np.uint64(layout.plane)
    u_row = np.uint64(layout.nyp)
    u_volume = np.uint64(layout.volume)
    inf = SCALAR(np.inf)
    nan = SCALAR(np.nan)
    vy = columns.v
    for i in range(least_v.shape[0]):
        w = rows.weights
        k0, k1, k2, k3 = w[i, 0], w[i, 1], w[i, 2], w[i, 3]
        k4, k5, k6, k7 = w[i, 4], w[i, 5], w[i, 6], w[i, 7]
        v_x = rows.v[i]
        tol = rows.tol[i]
        r0 = np.uint64(rows.start[i] + oy)
        r1 = r0 + u_row
        r2 = r0 + u_plane
        r3 = r2 + u_row
        unsure = False
        for j in range(least_v.shape[1]):
            c0 = np.uint64(j) + r0
            c1 = np.uint64(j) + r1
            c2 = np.uint64(j) + r2
            c3 = np.uint64(j) + r3
            v_tail = (
                k0 * q[c0] + k1 * q[c0 + one] + k2 * q[c2] + k3 * q[c2 + one]
                + k4 * q[c1] + k5 * q[c1 + one] + k6 * q[c3] + k7 * q[c3 + one]
            )  # fmt: skip
            v_bound = max(v_x, vy[j])
            close = (abs(v_tail) <= tol) & (v_bound <= 0.0)
            v_row[j] = nan if close else max(v_bound, v_tail)
            unsure |= close
        if unsure:
            _settle(next_stage.v, at, rows.i0[i], rows.a[i], columns, v_x, v_row)
        if p.obstacles.shape[0] and p.arc_pieces > 1:
            _arc_clearance_row(p, rows.x[i], columns.y, arc, v_row)
        elif p.obstacles.shape[0]:
            _clearance_row(p, rows.x[i], columns.y, at.dx, at.dy, v_row)
        # (a loop of its own: with fewer arrays in each, each is vectorised)
        feasible = False
        for j in range(least_v.shape[1]):
            v = v_row[j]
            bv = least_v[i, j]
            less = v < bv
            least_u[i, j] = u if less else least_u[i, j]
            least_v[i, j] = v if less else bv
            feasible |= v <= 0.0
        if not feasible:
            continue
        if p.zoh:
            for plane_q in (at.jq, at.jq + 1):
                for r in (rows.i0[i], rows.i0[i] + 1):
                    if blended[plane_q, r] != u:
                        blended[plane_q, r] = u
                        _blend_row(next_stage.feasible, at.jp0, at.jp1, at.wp, plane_q, r,
                                   layout, q, layout.volume)  # fmt: skip
                        _blend_row(next_stage.masked_cost, at.jp0, at.jp1, at.wp, plane_q, r,
                                   layout, q, 2 * layout.volume)  # fmt: skip
        f0 = r0 + u_volume
        f1 = r1 + u_volume
        f2 = r2 + u_volume
        f3 = r3 + u_volume
        m0 = f0 + u_volume
        m1 = f1 + u_volume
        m2 = f2 + u_volume
        m3 = f3 + u_volume
        for j in range(least_v.shape[1]):
            a0 = np.uint64(j) + f0
            a1 = np.uint64(j) + f1
            a2 = np.uint64(j) + f2
            a3 = np.uint64(j) + f3
            b0 = np.uint64(j) + m0
            b1 = np.uint64(j) + m1
            b2 = np.uint64(j) + m2
            b3 = np.uint64(j) + m3
            den = (
                k0 * q[a0] + k1 * q[a0 + one] + k2 * q[a2] + k3 * q[a2 + one]
                + k4 * q[a1] + k5 * q[a1 + one] + k6 * q[a3] + k7 * q[a3 + one]
            )  # fmt: skip
            num = (
                k0 * q[b0] + k1 * q[b0 + one] + k2 * q[b2] + k3 * q[b2 + one]
                + k4 * q[b1] + k5 * q[b1 + one] + k6 * q[b3] + k7 * q[b3 + one]
            )  # fmt: skip
            total = cost_here + (num / den if den > 0.0 else inf)
            bc = best_cost[i, j]
            take = (v_row[j] <= 0.0) & (total < bc)
            best_u[i, j] = u if take else best_u[i, j]
            best_cost[i, j] = total if take else bc


@numba.njit(cache=True)
def _settle(v_next, at, i0, a, columns, v_x, v_row):
    """V again, by the float64 lookup (``solver.model.grid.multilinear``), at the nodes of a row
    whose float32 V was too close to 0 to trust its sign (``v_row`` NaN there)."""
    for j in range(columns.iy0.size):
        if v_row[j] != v_row[j]:
            v_tail = multilinear(
                v_next, at.jp0, at.jp1, at.wp, at.jq, at.wq, i0, a, columns.iy0[j], columns.wy[j]
            )
            v_row[j] = max(max(v_x, columns.v[j]), _narrow(v_tail))


@numba.njit(cache=True)
def _clearance_row(p, x, y, dx, dy, v_row):
    """Raise ``v_row[j]`` to the obstacles' clearance violation of the segment from node
    (x, y[j]) by (dx, dy) (``solver.model.dynamics.clearance_violation``): at the nodes whose
    segment is ``near`` an obstacle, found among the row's nodes in the y range where it may be."""
    ny = y.size
    hy = y[1] - y[0] if ny > 1 else 1.0
    per_width = 1.0 / max(p.x_hi - p.x_lo, p.y_hi - p.y_lo)
    inverse_length2 = 1.0 / (dx * dx + dy * dy) if dx * dx + dy * dy > 0.0 else 0.0
    for o in range(p.obstacles.shape[0]):
        obstacle = p.obstacles[o]
        x0, y0, x1, y1 = reach_box(obstacle, p.clearance_m)
        if min(x, x + dx) > x1 or max(x, x + dx) < x0:  # (``near``'s test in x)
            continue
        # the segment's y extent [y + min(dy, 0), y + max(dy, 0)] meets [y0, y1] (``near``'s
        # test in y) in this range of the row's nodes, with a node's margin either side
        j_lo = max(0, int(math.floor((y0 - max(dy, 0.0) - y[0]) / hy)) - 1)
        j_hi = min(ny - 1, int(math.ceil((y1 - min(dy, 0.0) - y[0]) / hy)) + 1)
        for j in range(j_lo, j_hi + 1):
            if min(y[j], y[j] + dy) > y1 or max(y[j], y[j] + dy) < y0:
                continue
            depth = depth_along(obstacle, p.clearance_m, x, y[j], dx, dy, inverse_length2)
            v = _narrow(depth * per_width - BOUND_TOLERANCE)
            if v > v_row[j]:
                v_row[j] = v


class Arc(NamedTuple):
    """A workspace zoh stage's arc for one control from a cell
    (``solver.model.dynamics.arc_points``, from the origin): its points (m + 1, 3), each chord's 1 /
    length^2 (m), and its extent (``_trace_arc``): the least and largest x and y of the points
    between the ends, the largest distance of any point from the chord between the ends plus the
    arc's sag, and 0."""

    points: np.ndarray
    inverse_length2: np.ndarray
    extent: np.ndarray


@numba.njit(cache=True)
def _trace_arc(psi, phi, td, pd, p, arc):
    """Fill ``arc`` for control (td, pd) from the cell's angles; return the violation of a
    bounded heading within the stage (``solver.model.dynamics.turn_violation``)."""
    points = arc.points
    arc_points(0.0, 0.0, psi, phi, td, pd, p, points)
    m = points.shape[0] - 1
    ex, ey = points[m, 0], points[m, 1]
    extent = arc.extent
    extent[0], extent[1], extent[2], extent[3] = np.inf, -np.inf, np.inf, -np.inf
    spread = 0.0
    for k in range(m + 1):
        if 0 < k < m:
            extent[0], extent[1] = min(extent[0], points[k, 0]), max(extent[1], points[k, 0])
            extent[2], extent[3] = min(extent[2], points[k, 1]), max(extent[3], points[k, 1])
        if k < m:
            dx, dy = points[k + 1, 0] - points[k, 0], points[k + 1, 1] - points[k, 1]
            arc.inverse_length2[k] = 1.0 / (dx * dx + dy * dy) if dx * dx + dy * dy > 0 else 0.0
        spread = max(spread, point_segment_distance(points[k, 0], points[k, 1], 0.0, 0.0, ex, ey))
    extent[4] = spread + p.arc_sag_m
    return turn_violation(psi, phi, td, pd, p)


@numba.njit(cache=True, inline="always")
def _extent_violation(node, extent, end, lo, hi, p):
    """The violation of [lo, hi] along an arc from ``node`` (one coordinate): its points
    between the ends ``arc_box_m`` inside (their least and largest offsets ``extent``), its
    ``end`` as it is (``solver.model.dynamics.arc_violation``'s, in units of the width)."""
    v = violation(end, lo, hi)
    v = max(v, inside_violation(node + extent[0], lo, hi, p.arc_box_m))
    return max(v, inside_violation(node + extent[1], lo, hi, p.arc_box_m))


@numba.njit(cache=True)
def _arc_clearance_row(p, x, y, arc, v_row):
    """``_clearance_row`` along the arcs from node (x, y[j])
    (``solver.model.dynamics.arc_clearance``): at the nodes whose arc's box meets an obstacle's
    zone, where the chord between the arc's ends bounds its depth above (by ``arc.extent[4]``: every
    point of the arc is that close to
    it) by more than ``v_row[j]``, the arc's chords one by one."""
    points = arc.points
    m = points.shape[0] - 1
    ny = y.size
    hy = y[1] - y[0] if ny > 1 else 1.0
    per_width = 1.0 / max(p.x_hi - p.x_lo, p.y_hi - p.y_lo)
    ex, ey = points[m, 0], points[m, 1]
    inverse = 1.0 / (ex * ex + ey * ey) if ex * ex + ey * ey > 0.0 else 0.0
    reach = p.clearance_m + p.arc_sag_m
    ox_lo, ox_hi = min(0.0, ex, arc.extent[0]), max(0.0, ex, arc.extent[1])
    oy_lo, oy_hi = min(0.0, ey, arc.extent[2]), max(0.0, ey, arc.extent[3])
    for o in range(p.obstacles.shape[0]):
        obstacle = p.obstacles[o]
        x0, y0, x1, y1 = reach_box(obstacle, reach)
        if x + ox_lo > x1 or x + ox_hi < x0:
            continue
        j_lo = max(0, int(math.floor((y0 - oy_hi - y[0]) / hy)) - 1)
        j_hi = min(ny - 1, int(math.ceil((y1 - oy_lo - y[0]) / hy)) + 1)
        for j in range(j_lo, j_hi + 1):
            if y[j] + oy_lo > y1 or y[j] + oy_hi < y0:
                continue
            bound = depth_along(obstacle, p.clearance_m, x, y[j], ex, ey, inverse)
            if _narrow((bound + arc.extent[4]) * per_width - BOUND_TOLERANCE) <= v_row[j]:
                continue  # the arc cannot raise it
            depth = -math.inf
            for k in range(m):
                ax, ay = x + points[k, 0], y[j] + points[k, 1]
                dx, dy = points[k + 1, 0] - points[k, 0], points[k + 1, 1] - points[k, 1]
                if near(obstacle, reach, ax, ay, ax + dx, ay + dy):
                    chord = depth_along(
                        obstacle, p.clearance_m, ax, ay, dx, dy, arc.inverse_length2[k]
                    )
                    depth = max(depth, chord + p.arc_sag_m)
            v = _narrow(depth * per_width - BOUND_TOLERANCE)
            if v > v_row[j]:
                v_row[j] = v


@numba.njit(cache=True)
def _accumulate_general(next_stage, at, rows, columns, cost_here, u, keeps, arc, p):
    """``_accumulate`` by the float64 lookup node by node, at the per-node y lookups
    (``columns.iy0``, ``columns.wy``): the fallback where one y offset and weight per row
    would not do."""
    jp0, jp1, wp, jq, wq, _, _ = at
    for i in range(keeps.least_v.shape[0]):
        i0, a = rows.i0[i], rows.a[i]
        for j in range(columns.iy0.size):
            j0, b = columns.iy0[j], columns.wy[j]
            v_tail = multilinear(next_stage.v, jp0, jp1, wp, jq, wq, i0, a, j0, b)
            den = multilinear(next_stage.feasible, jp0, jp1, wp, jq, wq, i0, a, j0, b)
            num = multilinear(next_stage.masked_cost, jp0, jp1, wp, jq, wq, i0, a, j0, b)
            v = max(max(rows.v[i], columns.v[j]), _narrow(v_tail))
            x, y = rows.x[i], columns.y[j]
            if p.arc_pieces > 1:
                v = max(v, _narrow(arc_clearance(arc.points, x, y, p)))
            else:
                v = max(v, _narrow(clearance_violation(x, y, x + at.dx, y + at.dy, p)))
            if v < keeps.least_v[i, j]:
                keeps.least_v[i, j] = v
                keeps.least_u[i, j] = u
            if v <= 0.0:
                total = SCALAR(cost_here + (num / den if den > 0.0 else math.inf))
                if total < keeps.best_cost[i, j]:
                    keeps.best_cost[i, j] = total
                    keeps.best_u[i, j] = u


@numba.njit(cache=True, inline="always")
def _write_cell(keeps, td_values, pd_values, row, iq, ny, out):
    """Store a cell's result at ``out``'s heading row ``row``: V, and the cheapest feasible
    control and its cost where V <= 0, else cost inf and the least-violating control (0, 0 if
    there is none)."""
    npd = pd_values.size
    for i in range(keeps.least_v.shape[0]):
        for j in range(ny):
            v = keeps.least_v[i, j]
            out.v[row, iq, i, j] = v
            if v <= 0.0:
                out.cost[row, iq, i, j] = keeps.best_cost[i, j]
                u = int(keeps.best_u[i, j])
            else:
                out.cost[row, iq, i, j] = math.inf
                u = int(keeps.least_u[i, j])
            out.theta_dot[row, iq, i, j] = td_values[u // npd] if u >= 0 else 0.0
            out.phi_dot[row, iq, i, j] = pd_values[u % npd] if u >= 0 else 0.0


class Landing(NamedTuple):
    """Stage N-2's next state for one control (``_accumulate_analytic``): the next angles and
    their sines and cosines; per output row (x) its violation and the landing's x distance,
    per column (y) the same for y (distances in units of rho*dt); the rows' x and the
    columns' y, and the control's displacement (dx, dy)."""

    psi1: float
    phi1: float
    s_psi: float
    c_psi: float
    s_phi: float
    c_phi: float
    row_v: np.ndarray
    to_goal_x: np.ndarray
    column_v: np.ndarray
    to_goal_y: np.ndarray
    x: np.ndarray
    y: np.ndarray
    dx: float
    dy: float


@numba.njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def _backup_analytic(g, p, td_values, pd_values, first_psi, out):
    """Stage N-2 of exact mode: the next stage is the exact last stage, evaluated in closed
    form (``solver.model.dynamics.last_stage``) at the true next state. The trigonometry of the next
    angles is the same over the x-y plane and taken out of the node loops; the arithmetic is
    ``last_stage``'s, operation for operation; at the heading rows ``first_psi ..`` that
    ``out`` holds."""
    for cell in numba.prange(out.v.shape[0] * g.nphi):
        row, iq = cell // g.nphi, cell % g.nphi
        _analytic_cell(first_psi + row, iq, g, p, td_values, pd_values, out, row)


@numba.njit(cache=True, error_model="numpy")
def _analytic_cell(ip, iq, g, p, td_values, pd_values, out, row):
    """``_backup_analytic`` at cell (psi node ip, phi node iq), written to ``out``'s heading
    row ``row`` (``PARALLEL_BODIES``)."""
    nx, ny = g.nx, g.ny
    npd = pd_values.size
    rdt = p.radius_m * p.dt_s
    psi = g.psi0 + ip * g.hpsi
    phi = g.phi0 + iq * g.hphi
    column_v = np.empty(ny)
    to_goal_y = np.empty(ny)
    row_v = np.empty(nx)
    to_goal_x = np.empty(nx)
    v_row = np.empty(ny)
    total_row = np.empty(ny)
    x_nodes = g.x0 + g.hx * np.arange(nx)
    y_nodes = g.y0 + g.hy * np.arange(ny)
    keeps = Keeps(
        least_v=np.full((nx, ny), math.inf),
        least_u=np.full((nx, ny), -1.0),
        best_cost=np.full((nx, ny), math.inf),
        best_u=np.full((nx, ny), -1.0),
    )
    for itd in range(td_values.size):
        td = td_values[itd]
        for ipd in range(npd):
            pd = pd_values[ipd]
            u = float(itd * npd + ipd)
            dx, dy, psi1, phi1 = step(0.0, 0.0, psi, phi, td, pd, p)
            cost_here = stage_cost(td, pd, p)
            v_angles = angle_violation(psi1, phi1, p)
            for j in range(ny):
                y1 = g.y0 + j * g.hy + dy
                column_v[j] = violation(y1, p.y_lo, p.y_hi)
                to_goal_y[j] = (p.goal_y_m - y1) / rdt
            for i in range(nx):
                x1 = g.x0 + i * g.hx + dx
                row_v[i] = max(v_angles, violation(x1, p.x_lo, p.x_hi))
                to_goal_x[i] = (p.goal_x_m - x1) / rdt
            landing = Landing(
                psi1=psi1,
                phi1=phi1,
                s_psi=math.sin(psi1),
                c_psi=math.cos(psi1),
                s_phi=math.sin(phi1),
                c_phi=math.cos(phi1),
                row_v=row_v,
                to_goal_x=to_goal_x,
                column_v=column_v,
                to_goal_y=to_goal_y,
                x=x_nodes,
                y=y_nodes,
                dx=dx,
                dy=dy,
            )
            _accumulate_analytic(p, landing, cost_here, u, keeps, v_row, total_row)
    _write_cell(keeps, td_values, pd_values, row, iq, ny, out)


@numba.njit(cache=True, error_model="numpy", fastmath={"arcp", "contract"})
def _accumulate_analytic(p, landing, cost_here, u, keeps, v_row, total_row):
    """One control at every node of a cell, the next stage in closed form: per row, V and
    the cost (``solver.model.dynamics.last_stage``'s arithmetic: ``euler_landing`` and the shares of
    eq. 10-11, with the next angles' trigonometry given), then the least-violating keep,
    then, in a row with a feasible node, the cheapest keep; three loops, each vectorised.
    In a room, V is raised by the obstacles' clearance violation along both segments, the
    node's to the next state and that one's to the goal."""
    psi1, phi1, s_psi, c_psi, s_phi, c_phi, row_v, to_goal_x, vy, to_goal_y = landing[:10]
    least_v, least_u, best_cost, best_u = keeps
    for i in range(least_v.shape[0]):
        v_x = row_v[i]
        gx = to_goal_x[i]
        for j in range(least_v.shape[1]):
            td2, pd2 = euler_landing(gx, to_goal_y[j], s_psi, c_psi, c_phi)
            psi2 = psi1 + shaft_share(td2, s_psi, c_psi, s_phi, c_phi, p)[2]
            phi2 = phi1 + pendulum_share(pd2, s_psi, c_psi, p)[2]
            v_tail = max(control_violation(td2, pd2, p), angle_violation(psi2, phi2, p))
            v_row[j] = max(max(v_x, vy[j]), v_tail)
            total_row[j] = cost_here + stage_cost(td2, pd2, p)
        if p.obstacles.shape[0]:
            x = landing.x[i]
            x1 = x + landing.dx
            for j in range(least_v.shape[1]):
                y = landing.y[j]
                y1 = y + landing.dy
                v_room = max(
                    clearance_violation(x, y, x1, y1, p),
                    clearance_violation(x1, y1, p.goal_x_m, p.goal_y_m, p),
                )
                v_row[j] = max(v_row[j], v_room)
        feasible = False
        for j in range(least_v.shape[1]):
            v = v_row[j]
            bv = least_v[i, j]
            less = v < bv
            least_u[i, j] = u if less else least_u[i, j]
            least_v[i, j] = v if less else bv
            feasible |= v <= 0.0
        if not feasible:
            continue
        for j in range(least_v.shape[1]):
            total = total_row[j]
            bc = best_cost[i, j]
            take = (v_row[j] <= 0.0) & (total < bc)
            best_u[i, j] = u if take else best_u[i, j]
            best_cost[i, j] = total if take else bc
