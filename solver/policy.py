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
  This is what the closed-loop rollout applies.

A state from which no control is feasible gets the least-violating control and
``feasible = False``; its cost-to-go is infinite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from solver.config import InputError
from solver.grid import interpolate, locate, locate_psi, lookup, nearest_node
from solver.model import (
    angle_violation,
    last_stage,
    position_violation,
    stage_cost,
    step,
    terminal_penalty,
    violation,
)
from solver.table import Table

# What ``control_at`` reads from a table; ``refined`` (the first control of the polished plan
# from the state) is planned by ``solver.relative.control_toward``.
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


@numba.njit(cache=True)
def _evaluate(k, x, y, psi, phi, td, pd, n_stages, exact, nearest, arrays_v, arrays_cost, g, p):
    """(v, total cost) of control (td, pd) at the true state at stage k (eq. 3;
    docs/algorithm.md, "exact mode")."""
    x1, y1, psi1, phi1 = step(x, y, psi, phi, td, pd, p)
    v_bound = max(position_violation(x1, y1, p), angle_violation(psi1, phi1, p))
    if k == n_stages - 1:  # paper mode: terminal penalty, no terminal constraint
        v_tail = -1.0
        cost_next = terminal_penalty(x1, y1, p)
    elif exact and k == n_stages - 2 and not p.zoh:
        _, _, cost_next, v_tail = last_stage(x1, y1, psi1, phi1, p)
    else:
        v_tail, cost_next = lookup(
            arrays_v[k + 1], arrays_cost[k + 1], g, x1, y1, psi1, phi1, nearest
        )
    return max(v_bound, v_tail), stage_cost(td, pd, p) + cost_next


@numba.njit(cache=True, inline="always")
def _per_axis(k, n_stages, exact, p):
    """Whether ``_evaluate``'s successor at stage k is interpolated from terms of one control
    axis each (``_axis_terms``): under Euler dynamics, where the tail is interpolated, since
    the next heading depends on theta_dot alone and the displacement is a sum of a theta_dot
    and a phi_dot term; not under zoh (``_evaluate`` scores each control)."""
    return not (k == n_stages - 1 or exact and k == n_stages - 2 or p.zoh)


@numba.njit(cache=True, inline="always")
def _axis_terms(x, y, psi, phi, nearest, g, p, td_values, pd_values):
    """What one control axis alone decides at the true state, once per grid value (eq. 10-11,
    19): per theta_dot the next heading's cell (ip0, ip1, wp) and violation, its share of the
    displacement and of the stage cost; per phi_dot the same for the pendulum's angle."""
    n_td, n_pd = td_values.size, pd_values.size
    rdt = p.radius_m * p.dt_s
    c_phi, s_phi, s_psi, c_psi = math.cos(phi), math.sin(phi), math.sin(psi), math.cos(psi)
    ip0 = np.empty(n_td, np.int64)
    ip1 = np.empty(n_td, np.int64)
    wp = np.empty(n_td)
    v_td = np.empty(n_td)
    dx_td = np.empty(n_td)
    dy_td = np.empty(n_td)
    l_td = np.empty(n_td)
    for a in range(n_td):
        td = td_values[a]
        psi1 = psi - p.dt_s * td * s_phi
        ip0[a], ip1[a], wp[a] = locate_psi(psi1, g, nearest)
        v_td[a] = -math.inf if p.psi_periodic else violation(psi1, p.psi_lo, p.psi_hi)
        dx_td[a] = -rdt * td * c_phi * s_psi
        dy_td[a] = rdt * td * c_phi * c_psi
        l_td[a] = p.dt_s * td * td
    iq = np.empty(n_pd, np.int64)
    wq = np.empty(n_pd)
    v_pd = np.empty(n_pd)
    dx_pd = np.empty(n_pd)
    dy_pd = np.empty(n_pd)
    l_pd = np.empty(n_pd)
    for b in range(n_pd):
        pd = pd_values[b]
        phi1 = phi + p.dt_s * pd
        iq[b], wq[b] = locate(phi1, g.phi0, g.hphi, g.nphi, nearest)
        v_pd[b] = violation(phi1, p.phi_lo, p.phi_hi)
        dx_pd[b] = rdt * pd * c_psi
        dy_pd[b] = rdt * pd * s_psi
        l_pd[b] = p.dt_s * p.phi_dot_weight * pd * pd
    return (ip0, ip1, wp, v_td, dx_td, dy_td, l_td), (iq, wq, v_pd, dx_pd, dy_pd, l_pd)


@numba.njit(cache=True, inline="always")
def _grid_control(a, b, x, y, nearest, v_next, cost_next, g, p, td_terms, pd_terms):
    """(V, total cost) of grid control (a, b) from ``_axis_terms``, the successor interpolated
    in the next stage's arrays; the total is inf where V > 0."""
    ip0, ip1, wp, v_td, dx_td, dy_td, l_td = td_terms
    iq, wq, v_pd, dx_pd, dy_pd, l_pd = pd_terms
    x1 = x + (dx_td[a] + dx_pd[b])
    y1 = y + (dy_td[a] + dy_pd[b])
    ix, wx = locate(x1, g.x0, g.hx, g.nx, nearest)
    iy, wy = locate(y1, g.y0, g.hy, g.ny, nearest)
    v_tail, cost_tail = interpolate(
        v_next, cost_next, ip0[a], ip1[a], wp[a], iq[b], wq[b], ix, wx, iy, wy
    )
    v = max(v_td[a], v_pd[b], position_violation(x1, y1, p), v_tail)
    return v, (l_td[a] + l_pd[b] + cost_tail if v <= 0.0 else math.inf)


@numba.njit(cache=True)
def _pair_scores(
    k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, g, p, td_of, pd_of
):
    """V and total cost of each control (td_of[i], pd_of[i]) as ``_evaluate`` scores it (the
    total inf where V > 0), arrays (n,); an interpolated tail through their per-axis terms."""
    n = td_of.size
    v_of = np.empty(n)
    total_of = np.full(n, np.inf)
    if not _per_axis(k, n_stages, exact, p):
        for i in range(n):
            v, total = _evaluate(
                k, x, y, psi, phi, td_of[i], pd_of[i], n_stages, exact, nearest, arrays_v,
                arrays_cost, g, p,
            )  # fmt: skip
            v_of[i] = v
            if v <= 0.0:
                total_of[i] = total
        return v_of, total_of
    v_next, cost_next = arrays_v[k + 1], arrays_cost[k + 1]
    td_terms, pd_terms = _axis_terms(x, y, psi, phi, nearest, g, p, td_of, pd_of)
    for i in range(n):
        v_of[i], total_of[i] = _grid_control(
            i, i, x, y, nearest, v_next, cost_next, g, p, td_terms, pd_terms
        )
    return v_of, total_of


@numba.njit(cache=True)
def _scores(
    k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, g, p, td_values, pd_values
):
    """``_evaluate`` over the whole control grid: V and total cost, arrays (n_td, n_pd); the
    total is inf where V > 0. Where the successor is interpolated, what depends on one control
    axis is computed once per value (``_axis_terms``)."""
    n_td, n_pd = td_values.size, pd_values.size
    if not _per_axis(k, n_stages, exact, p):
        every = np.arange(n_td * n_pd)  # the grid's controls, row-major
        v, total = _pair_scores(
            k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, g, p,
            td_values[every // n_pd], pd_values[every % n_pd],
        )  # fmt: skip
        return v.reshape((n_td, n_pd)), total.reshape((n_td, n_pd))
    v_of = np.empty((n_td, n_pd))
    total_of = np.empty((n_td, n_pd))
    v_next, cost_next = arrays_v[k + 1], arrays_cost[k + 1]
    td_terms, pd_terms = _axis_terms(x, y, psi, phi, nearest, g, p, td_values, pd_values)
    for a in range(n_td):
        for b in range(n_pd):
            v_of[a, b], total_of[a, b] = _grid_control(
                a, b, x, y, nearest, v_next, cost_next, g, p, td_terms, pd_terms
            )
    return v_of, total_of


@numba.njit(cache=True, nogil=True)
def scores(
    k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, g, p, td_values, pd_values
):
    """``_scores``, callable from Python: (V, total cost) of every grid control."""
    return _scores(
        k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, g, p, td_values,
        pd_values,
    )  # fmt: skip


@numba.njit(cache=True)
def _descend(
    k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, stored_td, stored_pd, g,
    p, td_values, pd_values,
):  # fmt: skip
    """The cheapest grid control that a local search finds at the true state at stage k:
    (a, b, total cost, least V seen); a = -1 where it found no feasible control.

    Seeds: the controls stored at the feasible nodes of the state's cell (the backup's argmins
    there, rounded to the grid). From each seed no descent has passed through, steepest descent
    over the 3 x 3 neighbouring grid controls until none is cheaper. The best of all controls
    evaluated (the first in grid order among equals) is returned: the grid's argmin where the
    total cost is unimodal around the seeds (``benchmarks/search.py`` measures how often).
    Controls are scored as ``_scores`` scores them (``_grid_control`` where ``_per_axis``, else
    ``_evaluate``). Multilinear lookups only: a nearest-node lookup makes the
    cost flat over runs of controls, where a descent stalls."""
    n_td, n_pd = td_values.size, pd_values.size
    per_axis = _per_axis(k, n_stages, exact, p)
    v_next, cost_next = arrays_v[min(k + 1, n_stages - 1)], arrays_cost[min(k + 1, n_stages - 1)]
    # the per-axis terms serve ``_per_axis`` tails only: none are computed for the others
    n_td_terms, n_pd_terms = (n_td, n_pd) if per_axis else (0, 0)
    td_terms, pd_terms = _axis_terms(
        x, y, psi, phi, nearest, g, p, td_values[:n_td_terms], pd_values[:n_pd_terms]
    )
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
        if arrays_v[k, node[0], node[1], node[2], iy] > 0.0:
            continue
        a = round((stored_td[k, node[0], node[1], node[2], iy] - td_values[0]) / h_td)
        b = round((stored_pd[k, node[0], node[1], node[2], iy] - pd_values[0]) / h_pd)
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
                        if per_axis:
                            v, total = _grid_control(
                                i, j, x, y, nearest, v_next, cost_next, g, p, td_terms, pd_terms
                            )
                        else:
                            v, total = _evaluate(
                                k, x, y, psi, phi, td_values[i], pd_values[j], n_stages, exact,
                                nearest, arrays_v, arrays_cost, g, p,
                            )  # fmt: skip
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


@numba.njit(cache=True)
def _patch(td0, pd0, td_values, pd_values, refine):
    """The refined patch around (td0, pd0): one grid step either way at ``1/refine`` of the
    grid step, within the control bounds, (td0, pd0) itself left out; as (td, pd) arrays."""
    td_lo, td_hi = td_values[0], td_values[-1]
    pd_lo, pd_hi = pd_values[0], pd_values[-1]
    h_td = (td_hi - td_lo) / max(td_values.size - 1, 1) / refine
    h_pd = (pd_hi - pd_lo) / max(pd_values.size - 1, 1) / refine
    out_td = np.empty((2 * refine - 1) ** 2)
    out_pd = np.empty((2 * refine - 1) ** 2)
    n = 0
    for i in range(-refine + 1, refine):
        td = td0 + i * h_td
        if td < td_lo or td > td_hi:
            continue
        for j in range(-refine + 1, refine):
            pd = pd0 + j * h_pd
            if pd < pd_lo or pd > pd_hi or (i == 0 and j == 0):
                continue
            out_td[n], out_pd[n] = td, pd
            n += 1
    return out_td[:n], out_pd[:n]


@numba.njit(cache=True)
def _bound_controls(x, y, psi, phi, p, td_values, pd_values):
    """Controls that put the next state exactly on a bound (eq. 10-11 solved for one control):
    phi on each of its bounds (with each grid theta_dot); on a workspace table x or y on each
    side of the box (for each grid theta_dot, the phi_dot that does it) and psi on each of its
    bounds (for each grid phi_dot). Only those within the control bounds; as (td, pd) arrays.

    Optimal paths ride the bounds they press against (the pendulum's angle, the box's sides
    near a corner goal); a grid of controls lands on a bound by accident only. The box and
    heading controls solve Euler's step (eq. 10-11): under ``zoh`` they are candidates near the
    bound, scored like any other (phi is linear in time under both: its controls are exact)."""
    n_td, n_pd = td_values.size, pd_values.size
    out_td = np.empty(6 * n_td + 2 * n_pd)
    out_pd = np.empty(6 * n_td + 2 * n_pd)
    n = 0
    rdt = p.radius_m * p.dt_s
    c_phi, s_phi, s_psi, c_psi = math.cos(phi), math.sin(phi), math.sin(psi), math.cos(psi)
    for bound in (p.phi_lo, p.phi_hi):
        pd = (bound - phi) / p.dt_s
        if p.phi_dot_lo <= pd <= p.phi_dot_hi:
            for a in range(n_td):
                out_td[n], out_pd[n] = td_values[a], pd
                n += 1
    if not p.psi_periodic:
        for a in range(n_td):
            td = td_values[a]
            for bound, along_x in (
                (p.x_lo, True),
                (p.x_hi, True),
                (p.y_lo, False),
                (p.y_hi, False),
            ):
                if along_x:  # x' = x + rdt*(-td*cos(phi)*sin(psi) + pd*cos(psi))
                    if abs(c_psi) < 1e-12:
                        continue
                    pd = ((bound - x) / rdt + td * c_phi * s_psi) / c_psi
                else:  # y' = y + rdt*(td*cos(phi)*cos(psi) + pd*sin(psi))
                    if abs(s_psi) < 1e-12:
                        continue
                    pd = ((bound - y) / rdt - td * c_phi * c_psi) / s_psi
                if p.phi_dot_lo <= pd <= p.phi_dot_hi:
                    out_td[n], out_pd[n] = td, pd
                    n += 1
        if abs(s_phi) > 1e-12:
            for bound in (p.psi_lo, p.psi_hi):  # psi' = psi - dt*td*sin(phi)
                td = (psi - bound) / (p.dt_s * s_phi)
                if p.theta_dot_lo <= td <= p.theta_dot_hi:
                    for b in range(n_pd):
                        out_td[n], out_pd[n] = td, pd_values[b]
                        n += 1
    return out_td[:n], out_pd[:n]


@numba.njit(cache=True, nogil=True)
def reoptimise(
    k,
    x,
    y,
    psi,
    phi,
    n_stages,
    exact,
    nearest,
    arrays_v,
    arrays_cost,
    g,
    p,
    td_values,
    pd_values,
    stored_td,
    stored_pd,
    refine,
):
    """Best control at the true state at stage k: (theta_dot, phi_dot, cost_to_go, V).

    Searches the table's control grid by the local search ``_descend``, seeded with the
    controls stored around the state, and over the whole grid (``_scores``; the first in grid
    order among equals) where that finds nothing feasible or the lookup is ``nearest``. Then,
    with ``refine > 1``, a finer set: a patch around the winner spanning one grid step either
    way at ``1/refine`` of the grid step, and the controls that put the next state exactly on
    a bound (``_bound_controls``). V is the least V among the controls tried: <= 0 exactly
    when a feasible one was found.
    """
    if exact and k == n_stages - 1:
        td, pd, cost, v = last_stage(x, y, psi, phi, p)
        if v > 0.0:  # the closed form is out of bounds: apply the nearest admissible control
            td = min(max(td, p.theta_dot_lo), p.theta_dot_hi)
            pd = min(max(pd, p.phi_dot_lo), p.phi_dot_hi)
            cost = math.inf
        return td, pd, cost, v
    a = -1
    if not nearest:
        a, b, best_cost, best_v = _descend(
            k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, stored_td,
            stored_pd, g, p, td_values, pd_values,
        )  # fmt: skip
    if a >= 0:
        best_td = least_td = td_values[a]
        best_pd = least_pd = pd_values[b]
    else:
        v_of, total_of = _scores(
            k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, g, p,
            td_values, pd_values,
        )  # fmt: skip
        n_pd = pd_values.size
        best, least = np.argmin(total_of), np.argmin(v_of)
        best_td, best_pd = td_values[best // n_pd], pd_values[best % n_pd]
        least_td, least_pd = td_values[least // n_pd], pd_values[least % n_pd]
        best_cost, best_v = total_of.flat[best], v_of.flat[least]
    if refine > 1:
        td0, pd0 = (best_td, best_pd) if best_v <= 0.0 else (least_td, least_pd)
        patch_td, patch_pd = _patch(td0, pd0, td_values, pd_values, refine)
        bound_td, bound_pd = _bound_controls(x, y, psi, phi, p, td_values, pd_values)
        refined_td = np.concatenate((patch_td, bound_td))
        refined_pd = np.concatenate((patch_pd, bound_pd))
        refined_v, refined_total = _pair_scores(
            k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, g, p,
            refined_td, refined_pd,
        )  # fmt: skip
        for i in range(refined_td.size):
            td, pd, v, total = refined_td[i], refined_pd[i], refined_v[i], refined_total[i]
            if v < best_v:
                best_v, least_td, least_pd = v, td, pd
            if v <= 0.0 and total < best_cost:
                best_cost, best_td, best_pd = total, td, pd
    if best_v <= 0.0:
        return best_td, best_pd, best_cost, best_v
    return least_td, least_pd, math.inf, best_v


def _search_args(
    table: Table, stage: int, state: tuple[float, float, float, float]
) -> tuple[Any, ...]:
    """The arguments of the numba search (``scores``, ``reoptimise``) for a table at a state."""
    cfg = table.cfg
    return (
        stage,
        *state,
        cfg.stages,
        cfg.mode == "exact",
        cfg.lookup == "nearest",
        table.arrays.feasibility,
        table.arrays.cost_to_go,
        table.grid,
        table.problem,
        *table.controls,
    )


def reoptimised(
    table: Table, stage: int, state: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    """``reoptimise`` for a table: (theta_dot, phi_dot, cost_to_go, V) at the true state."""
    stored = (table.arrays.theta_dot, table.arrays.phi_dot)
    args = (*_search_args(table, stage, state), *stored, table.cfg.rollout_refine)
    return reoptimise(*args)


def ranked(
    table: Table, stage: int, state: tuple[float, float, float, float]
) -> list[tuple[float, float]]:
    """The table's feasible grid controls at the true state, cheapest total first (the whole
    grid's scores, ``_scores``; equals in grid order)."""
    _, total = scores(*_search_args(table, stage, state))
    order = np.argsort(total, axis=None, kind="stable")
    order = order[np.isfinite(total.flat[order])]
    td, pd = table.controls
    return [(float(td[i // pd.size]), float(pd[i % pd.size])) for i in order]


def bound_controls(
    table: Table, state: tuple[float, float, float, float]
) -> list[tuple[float, float]]:
    """``_bound_controls`` for a table: the controls that put the next state exactly on a
    bound."""
    td, pd = _bound_controls(*state, table.problem, *table.controls)
    return [(float(a), float(b)) for a, b in zip(td, pd, strict=True)]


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
        node = (stage, *nearest_node(g, x, y, psi, phi))
        td, pd = arrays.theta_dot[node], arrays.phi_dot[node]
        v, cost = arrays.feasibility[node], arrays.cost_to_go[node]
    else:
        v_k = arrays.feasibility[stage]
        v, cost = lookup(v_k, arrays.cost_to_go[stage], g, x, y, psi, phi, False)
        if v <= 0.0:
            _, td = lookup(v_k, arrays.theta_dot[stage], g, x, y, psi, phi, False)
            _, pd = lookup(v_k, arrays.phi_dot[stage], g, x, y, psi, phi, False)
        else:  # no feasible neighbour to interpolate from: the nearest node's control
            node = (stage, *nearest_node(g, x, y, psi, phi))
            td, pd = arrays.theta_dot[node], arrays.phi_dot[node]
    feasible = bool(v <= 0.0)
    return Control(
        stage, float(td), float(pd), float(cost) if feasible else math.inf, feasible, method
    )
