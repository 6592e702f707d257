"""The optimal control at a state, read from a table three ways (docs/http-api.md, ``method``).

- ``nearest``: the control stored at the nearest node;
- ``interpolated``: the stored controls interpolated multilinearly from the feasible
  neighbouring nodes (the nearest node's control where none is feasible);
- ``reoptimised``: the control re-chosen at the true state by the backup's own rule (eq. 3-4
  with level-set feasibility) over the table's control grid, searched locally from the
  controls the table stores around the state (the whole grid where that finds nothing
  feasible), and, with ``rollout_refine > 1``, a patch around the winner at
  ``1/rollout_refine`` of the grid step and the controls that land the next state exactly on
  a bound;
  in ``exact`` mode the last stage is solved in closed form and, under Euler dynamics, the
  stage before it evaluates that closed form at the true next state (under ``zoh`` the
  closed form is a Newton iteration, too dear per control: stage N-1's table is read).
  This is what the closed-loop rollout applies (``closed_loop``: the whole loop, one compiled
  call).

A state from which no control is feasible gets the least-violating control and
``feasible = False``; its cost-to-go is infinite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from solver.dp.table import Table
from solver.model.config import Excursion, State
from solver.model.dynamics import last_stage, step
from solver.model.errors import InputError
from solver.model.grid import interpolate, locate, locate_psi, lookup, nearest_node
from solver.plan.candidates import landing_controls, patch
from solver.plan.scoring import (
    axis_control,
    axis_terms,
    closed_control,
    closed_tail,
    closed_terms,
    improved_pick,
    per_axis,
    score,
    searched,
)

# What ``control_at`` reads from a table; ``refined`` (the first control of the polished plan
# from the state) is planned by ``solver.plan.controller.control_toward``.
TABLE_METHODS = ("nearest", "interpolated", "reoptimised")
METHODS = (*TABLE_METHODS, "refined")


@dataclass(frozen=True)
class Control:
    stage: int
    theta_dot: float
    phi_dot: float
    cost_to_go: float
    feasible: bool
    method: str
    excursions: tuple[Excursion, ...] = ()  # a state outside the region (solver.plan.controller)


@numba.njit(cache=True)
def descend(t, k, x, y, psi, phi):
    """The cheapest grid control that a local search finds at the true state at stage k:
    (a, b, total cost, least V seen); a = -1 where it found no feasible control.

    Seeds: the controls stored at the feasible nodes of the state's cell (the backup's argmins
    there, rounded to the grid). From each seed no descent has passed through, steepest descent
    over the 3 x 3 neighbouring grid controls until none is cheaper. The best of all controls
    evaluated (the first in grid order among equals) is returned: the grid's argmin where the
    total cost is unimodal around the seeds (``benchmarks/search.py`` measures how often).
    Controls are scored as ``solver.plan.scoring.scores`` scores them. Multilinear lookups
    only: a nearest-node lookup makes the cost flat over runs of controls, where a descent
    stalls."""
    g, td_values, pd_values = t.grid, t.td_values, t.pd_values
    n_td, n_pd = td_values.size, pd_values.size
    on_axes = per_axis(t, k)
    last = t.stages - 1
    v_next, cost_next = t.feasibility[min(k + 1, last)], t.cost_to_go[min(k + 1, last)]
    # the per-axis terms serve ``per_axis`` scores only: none are computed for the others
    n_td_terms, n_pd_terms = (n_td, n_pd) if on_axes else (0, 0)
    closed = closed_tail(t, k)
    td_on, pd_on = td_values[:n_td_terms], pd_values[:n_pd_terms]
    td_terms, pd_terms = axis_terms(t, x, y, psi, phi, td_on, pd_on)
    td_closed, pd_closed = closed_terms(t, psi, phi, td_on, pd_on, closed)
    total_of = np.full((n_td, n_pd), np.nan)  # nan: not evaluated yet
    passed = np.zeros((n_td, n_pd), np.bool_)  # a descent has been at this control
    # the control grid's steps (1 on an axis of one value: every control rounds to it)
    h_td = (td_values[-1] - td_values[0]) / (n_td - 1) if n_td > 1 else 1.0
    h_pd = (pd_values[-1] - pd_values[0]) / (n_pd - 1) if n_pd > 1 else 1.0
    jp0, jp1, _ = locate_psi(psi, g, False)
    jq, _ = locate(phi, g.phi0, g.hphi, g.nphi, False)
    jx, _ = locate(x, g.x0, g.hx, g.nx, False)
    jy, _ = locate(y, g.y0, g.hy, g.ny, False)
    best, best_a, best_b, least_v = math.inf, -1, -1, math.inf
    for corner in range(16):
        node = (jp1 if corner & 8 else jp0, jq + (corner >> 2 & 1), jx + (corner >> 1 & 1))
        iy = jy + (corner & 1)
        if t.feasibility[k, node[0], node[1], node[2], iy] > 0.0:
            continue
        td_stored, pd_stored = stored_control(t, k, node[0], node[1], node[2], iy)
        a = round((td_stored - td_values[0]) / h_td)
        b = round((pd_stored - pd_values[0]) / h_pd)
        a, b = min(max(a, 0), n_td - 1), min(max(b, 0), n_pd - 1)
        if passed[a, b]:  # a descent went on from here already
            continue
        here = math.inf
        while True:
            passed[a, b] = True
            next_a, next_b = a, b
            for i in range(max(a - 1, 0), min(a + 2, n_td)):
                for j in range(max(b - 1, 0), min(b + 2, n_pd)):
                    total = total_of[i, j]
                    if total != total:
                        if on_axes and closed:
                            v, total = closed_control(
                                i, j, x, y, t.problem, td_terms, pd_terms, td_closed, pd_closed
                            )
                        elif on_axes:
                            v, total = axis_control(
                                i, j, x, y, t.nearest, v_next, cost_next, g, t.problem,
                                td_terms, pd_terms,
                            )  # fmt: skip
                        else:
                            v, total = score(t, k, x, y, psi, phi, td_values[i], pd_values[j])
                            total = total if v <= 0.0 else math.inf
                        total_of[i, j] = total
                        least_v = min(least_v, v)
                        if total < best or total == best and i * n_pd + j < best_a * n_pd + best_b:
                            best, best_a, best_b = total, i, j
                    if total < here:
                        here, next_a, next_b = total, i, j
            if (next_a, next_b) == (a, b):
                break
            a, b = next_a, next_b
    return (best_a if best < math.inf else -1), best_b, best, least_v


@numba.njit(cache=True, nogil=True)
def stored_control(t, k, ip, iq, ix, iy):
    """The control the table stores at a node of stage k (``solver.dp.table``: a grid index,
    stage N-1's as values), float32: ``solver.dp.table.stored_controls``' for one node."""
    if k == t.stages - 1:
        return t.last_control[0, ip, iq, ix, iy], t.last_control[1, ip, iq, ix, iy]
    u = int(t.control[k, ip, iq, ix, iy])
    n_pd = t.pd_stored.size
    if u >= t.td_stored.size * n_pd:  # NO_CONTROL (or a damaged file, before its checksum)
        return np.float32(0.0), np.float32(0.0)
    return t.td_stored[u // n_pd], t.pd_stored[u % n_pd]


@numba.njit(cache=True, nogil=True)
def interpolated_control(t, k, x, y, psi, phi):
    """The stored controls at stage k interpolated multilinearly from the feasible nodes of
    the state's cell (as ``solver.model.grid.lookup`` interpolates the cost-to-go)."""
    g = t.grid
    ip0, ip1, wp = locate_psi(psi, g, False)
    iq, wq = locate(phi, g.phi0, g.hphi, g.nphi, False)
    ix, wx = locate(x, g.x0, g.hx, g.nx, False)
    iy, wy = locate(y, g.y0, g.hy, g.ny, False)
    v = np.empty((2, 2, 2, 2))
    td = np.empty((2, 2, 2, 2))
    pd = np.empty((2, 2, 2, 2))
    for a in range(2):
        for b in range(2):
            for c in range(2):
                for d in range(2):
                    node = (ip1 if a else ip0, iq + b, ix + c, iy + d)
                    v[a, b, c, d] = t.feasibility[k, node[0], node[1], node[2], node[3]]
                    td[a, b, c, d], pd[a, b, c, d] = stored_control(t, k, *node)
    return (
        interpolate(v, td, 0, 1, wp, 0, wq, 0, wx, 0, wy)[1],
        interpolate(v, pd, 0, 1, wp, 0, wq, 0, wx, 0, wy)[1],
    )


@numba.njit(cache=True, nogil=True)
def reoptimise(t, k, x, y, psi, phi):
    """Best control at the true state at stage k: (theta_dot, phi_dot, cost_to_go, V).

    Searches the table's control grid by the local search ``descend``, seeded with the
    controls stored around the state, and over the whole grid (``solver.plan.scoring.searched``;
    the first in grid order among equals) where that finds nothing feasible or the lookup is
    ``nearest``.
    Then, with ``t.refine > 1``, a finer set: a patch around the winner spanning one grid step
    either way at ``1/refine`` of the grid step, and the controls that put the next state
    exactly on a bound (``solver.plan.candidates``). V is the least V among the controls tried:
    <= 0 exactly when a feasible one was found.
    """
    p, td_values, pd_values = t.problem, t.td_values, t.pd_values
    if t.exact and k == t.stages - 1:
        td, pd, cost, v = last_stage(x, y, psi, phi, p)
        if v > 0.0:  # the closed form is out of bounds: apply the nearest admissible control
            td = min(max(td, p.theta_dot_lo), p.theta_dot_hi)
            pd = min(max(pd, p.phi_dot_lo), p.phi_dot_hi)
            cost = math.inf
        return td, pd, cost, v
    a = -1
    if not t.nearest:
        a, b, best_cost, best_v = descend(t, k, x, y, psi, phi)
    if a >= 0:
        best_td = least_td = td_values[a]
        best_pd = least_pd = pd_values[b]
    else:
        best_a, best_b, best_cost, least_a, least_b, best_v = searched(t, k, x, y, psi, phi)
        best_td, best_pd = td_values[best_a], pd_values[best_b]
        least_td, least_pd = td_values[least_a], pd_values[least_b]
    if t.refine > 1:
        td0, pd0 = (best_td, best_pd) if best_v <= 0.0 else (least_td, least_pd)
        patch_td, patch_pd = patch(td0, pd0, td_values, pd_values, t.refine)
        bound_td, bound_pd = landing_controls(x, y, psi, phi, p, td_values, pd_values)
        refined_td = np.concatenate((patch_td, bound_td))
        refined_pd = np.concatenate((patch_pd, bound_pd))
        pick = (best_cost, best_td, best_pd, best_v, least_td, least_pd)
        pick = improved_pick(t, k, x, y, psi, phi, refined_td, refined_pd, pick)
        best_cost, best_td, best_pd, best_v, least_td, least_pd = pick
    if best_v <= 0.0:
        return best_td, best_pd, best_cost, best_v
    return least_td, least_pd, math.inf, best_v


@numba.njit(cache=True, nogil=True)
def closed_loop(t, first, x, y, psi, phi):
    """The feedback rule from (x, y, psi, phi) at stage ``first``: ``reoptimise`` at the true
    state of every stage, its control applied by ``solver.model.dynamics.step``. The states
    (N - first + 1, 4), the controls (N - first, 2), and the cost-to-go and V that
    ``reoptimise`` finds at the start (the table's estimate and verdict there)."""
    n = t.stages - first
    states = np.empty((n + 1, 4))
    controls = np.empty((n, 2))
    states[0] = x, y, psi, phi
    estimate, verdict = math.inf, math.inf
    for i in range(n):
        td, pd, cost, v = reoptimise(t, first + i, x, y, psi, phi)
        if i == 0:
            estimate, verdict = cost, v
        controls[i] = td, pd
        x, y, psi, phi = step(x, y, psi, phi, td, pd, t.problem)
        states[i + 1] = x, y, psi, phi
    return states, controls, estimate, verdict


@numba.njit(cache=True, nogil=True)
def closed_loop_after(t, first, x, y, psi, phi, td, pd):
    """The controls (N - first, 2) of control (td, pd) at (x, y, psi, phi) at stage
    ``first`` followed by the feedback rule (``closed_loop``) from the state it leads to."""
    x1, y1, psi1, phi1 = step(x, y, psi, phi, td, pd, t.problem)
    controls = np.empty((t.stages - first, 2))
    controls[0] = td, pd
    controls[1:] = closed_loop(t, first + 1, x1, y1, psi1, phi1)[1]
    return controls


class Choice(NamedTuple):
    """The control ``reoptimised`` chose at a true state, and the table's view of that state."""

    theta_dot: float
    phi_dot: float
    cost: float  # the cost-to-go estimate there
    v: float  # the level set there (<= 0: the table deems the state feasible)


def reoptimised(table: Table, stage: int, state: State) -> Choice:
    """``reoptimise`` for a table, at the true state."""
    return Choice(*reoptimise(table.view, stage, *state))


def control_at(
    table: Table, state: tuple[float, float, float, float], stage: int, method: str
) -> Control:
    """The control for ``state`` at ``stage`` by ``method`` (module docstring).

    Raises ``InputError`` naming the field for a state outside the admissible region, a
    non-finite component, a stage out of range or an unknown method.
    """
    cfg, arrays, g = table.cfg, table.arrays, table.grid
    cfg.check_stage(stage)
    cfg.check_state(state, stage)
    if method not in TABLE_METHODS:
        raise InputError("method", f"method={method!r} must be one of {', '.join(TABLE_METHODS)}")
    x, y, psi, phi = state
    if method == "reoptimised":
        td, pd, cost, v = reoptimised(table, stage, state)
    elif method == "nearest":
        node = nearest_node(g, x, y, psi, phi)
        td, pd = stored_control(table.view, stage, *node)
        v, cost = arrays.feasibility[(stage, *node)], arrays.cost_to_go[(stage, *node)]
    else:
        v, cost = lookup(
            arrays.feasibility[stage], arrays.cost_to_go[stage], g, x, y, psi, phi, False
        )
        if v <= 0.0:
            td, pd = interpolated_control(table.view, stage, x, y, psi, phi)
        else:  # no feasible neighbour to interpolate from: the nearest node's control
            td, pd = stored_control(table.view, stage, *nearest_node(g, x, y, psi, phi))
    feasible = bool(v <= 0.0)
    return Control(
        stage, float(td), float(pd), float(cost) if feasible else math.inf, feasible, method
    )
