"""Scoring controls at a true state against a table's next stage: the backup's rule (eq. 3-4,
level-set feasibility; docs/algorithm.md, "Closed loop"), compiled.

A control's score is (V, total cost): V the largest violation of the next state's bounds, of
a room's obstacles along the stage's segment and of the next stage's level set, the total its
stage cost (eq. 19) plus the next stage's cost-to-go at the next state; the total is inf
where V > 0. The next stage is the exact last stage in closed form where ``exact`` mode's
stage N-2 allows it (Euler dynamics), the terminal penalty at the last stage of ``paper``
mode, and the next stage's table interpolated elsewhere. ``solver.plan.policy`` searches these
scores; ``solver.plan.candidates`` ranks them (``scores``: the whole grid's, callable from Python,
releasing the GIL).

The kernels take a ``solver.dp.table.TableView`` (``Table.view``): a table's arrays and numbers in
one argument.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from solver.model.dynamics import (
    along,
    angle_violation,
    chord_violation,
    euler_last_stage,
    last_stage,
    moved_violation,
    pendulum_share,
    shaft_share,
    stage_cost,
    step,
    terminal_penalty,
    violation,
)
from solver.model.grid import excluded_by_floor, interpolate, locate, locate_psi, lookup


@numba.njit(cache=True, inline="always")
def score(t, k, x, y, psi, phi, td, pd):
    """(V, total cost) of control (td, pd) at the true state at stage k (eq. 3;
    docs/algorithm.md, "exact mode"): ``partial_score`` and, on a zoh stage's arc, the
    violation along it (``solver.model.dynamics.along``). Inlined: a call would copy the view
    per control."""
    v, total = partial_score(t, k, x, y, psi, phi, td, pd)
    if t.problem.arc_pieces > 1:
        v = max(v, along(x, y, psi, phi, td, pd, t.problem))
    return v, total


@numba.njit(cache=True, inline="always")
def partial_score(t, k, x, y, psi, phi, td, pd):
    """``score`` less the violation along a zoh stage's arc where it has arc pieces (the next
    state's box, its angles and the next stage's level set; the segment's obstacles without
    arc pieces): (V' <= V, total cost). The arc, ~10x dearer than the rest, can only raise V:
    the searches compute it only for a control that V' leaves in the running."""
    p = t.problem
    x1, y1, psi1, phi1 = step(x, y, psi, phi, td, pd, p)
    v_bound = max(chord_violation(x, y, x1, y1, p), angle_violation(psi1, phi1, p))
    if k == t.stages - 1:  # paper mode: terminal penalty, no terminal constraint
        v_tail = -1.0
        cost_next = terminal_penalty(x1, y1, p)
    elif t.exact and k == t.stages - 2 and not p.zoh:
        _, _, cost_next, v_tail = last_stage(x1, y1, psi1, phi1, p)
    else:
        v_tail, cost_next = lookup(
            t.feasibility[k + 1], t.cost_to_go[k + 1], t.grid, x1, y1, psi1, phi1, t.nearest
        )
    return max(v_bound, v_tail), stage_cost(td, pd, p) + cost_next


@numba.njit(cache=True)
def lazily_scored(t, k, x, y, psi, phi, td, pd, best, least):
    """``score`` of control (td, pd) where it can be cheaper and feasible than ``best`` or
    less violating than ``least`` (strictly: the first among equals stays); else (inf, inf),
    which changes neither. The arc is computed only for such a control (``partial_score``).
    Called, not inlined: one compiled copy for both searches (a fresh cache fills ~20 s
    sooner), at the price of the view's copy per control (the whole-grid search ~10 % slower,
    the room's closed loop the same 7.3 ms)."""
    v, total = partial_score(t, k, x, y, psi, phi, td, pd)
    if not (v < least or (v <= 0.0 and total < best)):
        return math.inf, math.inf
    if t.problem.arc_pieces > 1:
        v = max(v, along(x, y, psi, phi, td, pd, t.problem))
    return v, total


@numba.njit(cache=True, inline="always")
def per_axis(t, k):
    """Whether ``score``'s score at stage k is made from terms of one control axis each
    (``axis_terms``): under Euler dynamics, where the next stage is the table (interpolated)
    or the exact last stage (``closed_tail``), since the next heading depends on theta_dot
    alone, the next pendulum angle on phi_dot alone and the displacement is a sum of a
    theta_dot and a phi_dot term; not under zoh nor at paper mode's last stage (``score``
    scores each control)."""
    return not (k == t.stages - 1 or t.problem.zoh)


@numba.njit(cache=True, inline="always")
def closed_tail(t, k):
    """Whether stage k's successor is scored by the exact last stage in closed form
    (``score``; with ``per_axis``: from ``closed_terms``)."""
    return t.exact and k == t.stages - 2 and not t.problem.zoh


@numba.njit(cache=True, inline="always")
def axis_terms(t, x, y, psi, phi, td_values, pd_values):
    """What one control axis alone decides at the true state, once per given value (eq. 10-11,
    19; ``solver.model.dynamics.shaft_share``, ``pendulum_share``): per theta_dot the next heading's
    cell (ip0, ip1, wp) and violation, its share of the displacement and of the stage cost;
    per phi_dot the same for the pendulum's angle."""
    g, p, nearest = t.grid, t.problem, t.nearest
    n_td, n_pd = td_values.size, pd_values.size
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
        dx_td[a], dy_td[a], dpsi = shaft_share(td, s_psi, c_psi, s_phi, c_phi, p)
        psi1 = psi + dpsi
        ip0[a], ip1[a], wp[a] = locate_psi(psi1, g, nearest)
        v_td[a] = -math.inf if p.psi_periodic else violation(psi1, p.psi_lo, p.psi_hi)
        l_td[a] = stage_cost(td, 0.0, p)
    iq = np.empty(n_pd, np.int64)
    wq = np.empty(n_pd)
    v_pd = np.empty(n_pd)
    dx_pd = np.empty(n_pd)
    dy_pd = np.empty(n_pd)
    l_pd = np.empty(n_pd)
    for b in range(n_pd):
        pd = pd_values[b]
        dx_pd[b], dy_pd[b], dphi = pendulum_share(pd, s_psi, c_psi, p)
        phi1 = phi + dphi
        iq[b], wq[b] = locate(phi1, g.phi0, g.hphi, g.nphi, nearest)
        v_pd[b] = violation(phi1, p.phi_lo, p.phi_hi)
        l_pd[b] = stage_cost(0.0, pd, p)
    return (ip0, ip1, wp, v_td, dx_td, dy_td, l_td), (iq, wq, v_pd, dx_pd, dy_pd, l_pd)


@numba.njit(cache=True, inline="always")
def closed_terms(t, psi, phi, td_values, pd_values, closed):
    """Where the tail is ``closed`` (``closed_tail``), what the exact last stage needs of one
    control axis, once per given value: per theta_dot the value, the next heading and its
    sine and cosine; per phi_dot the same for the pendulum's angle (empty arrays where it is
    not ``closed``)."""
    p = t.problem
    n_td, n_pd = (td_values.size, pd_values.size) if closed else (0, 0)
    s_phi, c_phi, s_psi, c_psi = math.sin(phi), math.cos(phi), math.sin(psi), math.cos(psi)
    psi1, s_psi1, c_psi1 = np.empty(n_td), np.empty(n_td), np.empty(n_td)
    for a in range(n_td):
        psi1[a] = psi + shaft_share(td_values[a], s_psi, c_psi, s_phi, c_phi, p)[2]
        s_psi1[a], c_psi1[a] = math.sin(psi1[a]), math.cos(psi1[a])
    phi1, s_phi1, c_phi1 = np.empty(n_pd), np.empty(n_pd), np.empty(n_pd)
    for b in range(n_pd):
        phi1[b] = phi + pendulum_share(pd_values[b], s_psi, c_psi, p)[2]
        s_phi1[b], c_phi1[b] = math.sin(phi1[b]), math.cos(phi1[b])
    return (td_values, psi1, s_psi1, c_psi1), (pd_values, phi1, s_phi1, c_phi1)


@numba.njit(cache=True, inline="always")
def _closed_scored(a, b, x1, y1, bound, p, td_closed, pd_closed):
    """The score of control (a, b) from ``_moved``'s next position and violation, the tail
    the exact last stage (``closed_terms``): ``score``'s arithmetic operation for operation
    (``solver.model.dynamics.last_stage``, then the pair's stage cost), the same scores bitwise."""
    td_of, psi1, s_psi1, c_psi1 = td_closed
    pd_of, phi1, s_phi1, c_phi1 = pd_closed
    _, _, cost_tail, v_tail = euler_last_stage(
        x1, y1, psi1[a], phi1[b], s_psi1[a], c_psi1[a], s_phi1[b], c_phi1[b], p
    )
    v = max(bound, v_tail)
    return v, (stage_cost(td_of[a], pd_of[b], p) + cost_tail if v <= 0.0 else math.inf)


@numba.njit(cache=True, inline="always")
def axis_control(a, b, x, y, nearest, v_next, cost_next, g, p, td_terms, pd_terms):
    """(V, total cost) of control (a, b) from ``axis_terms``, the successor interpolated in
    the next stage's arrays ``v_next``, ``cost_next``; the total is inf where V > 0. (It
    takes the view's parts, not the view: per control, in the search's innermost loop.)"""
    x1, y1, bound = _moved(a, b, x, y, p, td_terms, pd_terms)
    return _scored(a, b, x1, y1, bound, nearest, v_next, cost_next, g, td_terms, pd_terms)


@numba.njit(cache=True, inline="always")
def closed_control(a, b, x, y, p, td_terms, pd_terms, td_closed, pd_closed):
    """``axis_control`` where the successor is the exact last stage (``closed_terms``)."""
    x1, y1, bound = _moved(a, b, x, y, p, td_terms, pd_terms)
    return _closed_scored(a, b, x1, y1, bound, p, td_closed, pd_closed)


@numba.njit(cache=True, inline="always")
def _moved(a, b, x, y, p, td_terms, pd_terms):
    """Control (a, b)'s next position from ``axis_terms`` and the violation of everything but
    the next stage's level set (a lower bound of its V)."""
    v_td, dx_td, dy_td = td_terms[3], td_terms[4], td_terms[5]
    v_pd, dx_pd, dy_pd = pd_terms[2], pd_terms[3], pd_terms[4]
    x1 = x + (dx_td[a] + dx_pd[b])
    y1 = y + (dy_td[a] + dy_pd[b])
    return x1, y1, max(v_td[a], v_pd[b], moved_violation(x, y, x1, y1, p))


@numba.njit(cache=True, inline="always")
def _scored(a, b, x1, y1, bound, nearest, v_next, cost_next, g, td_terms, pd_terms):
    """``axis_control``'s score from ``_moved``'s next position and violation."""
    ip0, ip1, wp, l_td = td_terms[0], td_terms[1], td_terms[2], td_terms[6]
    iq, wq, l_pd = pd_terms[0], pd_terms[1], pd_terms[5]
    ix, wx = locate(x1, g.x0, g.hx, g.nx, nearest)
    iy, wy = locate(y1, g.y0, g.hy, g.ny, nearest)
    v_tail, cost_tail = interpolate(
        v_next, cost_next, ip0[a], ip1[a], wp[a], iq[b], wq[b], ix, wx, iy, wy
    )
    v = max(bound, v_tail)
    return v, (l_td[a] + l_pd[b] + cost_tail if v <= 0.0 else math.inf)


@numba.njit(cache=True)
def improved_pick(t, k, x, y, psi, phi, td_of, pd_of, pick):
    """``pick``, the cheapest feasible control and the least-violating one found so far at
    the true state (cost, td, pd, V, td, pd), updated by each control (td_of[i], pd_of[i])
    in turn as ``score`` scores it: a cheaper feasible one replaces the first, a less
    violating one the second. A control whose V is surely positive and no less than the
    least so far changes neither and is not scored (as in ``searched``)."""
    best_cost, best_td, best_pd, least_v, least_td, least_pd = pick
    if not per_axis(t, k):
        for i in range(td_of.size):
            v, total = lazily_scored(t, k, x, y, psi, phi, td_of[i], pd_of[i], best_cost, least_v)
            if v < least_v:
                least_v, least_td, least_pd = v, td_of[i], pd_of[i]
            if v <= 0.0 and total < best_cost:
                best_cost, best_td, best_pd = total, td_of[i], pd_of[i]
        return best_cost, best_td, best_pd, least_v, least_td, least_pd
    g, p, nearest = t.grid, t.problem, t.nearest
    v_next, cost_next, floor = t.feasibility[k + 1], t.cost_to_go[k + 1], t.floor[k + 1]
    td_terms, pd_terms = axis_terms(t, x, y, psi, phi, td_of, pd_of)
    ip0, ip1 = td_terms[0], td_terms[1]
    closed = closed_tail(t, k)
    td_closed, pd_closed = closed_terms(t, psi, phi, td_of, pd_of, closed)
    for i in range(td_of.size):
        x1, y1, bound = _moved(i, i, x, y, p, td_terms, pd_terms)
        if bound > 0.0 and bound >= least_v:
            continue
        if not closed and excluded_by_floor(floor, ip0[i], ip1[i], x1, y1, g, least_v):
            continue
        if closed:
            v, total = _closed_scored(i, i, x1, y1, bound, p, td_closed, pd_closed)
        else:
            v, total = _scored(
                i, i, x1, y1, bound, nearest, v_next, cost_next, g, td_terms, pd_terms
            )
        if v < least_v:
            least_v, least_td, least_pd = v, td_of[i], pd_of[i]
        if v <= 0.0 and total < best_cost:
            best_cost, best_td, best_pd = total, td_of[i], pd_of[i]
    return best_cost, best_td, best_pd, least_v, least_td, least_pd


@numba.njit(cache=True, nogil=True)
def scores(t, k, x, y, psi, phi):
    """``score`` over the whole control grid: V and total cost, arrays (n_td, n_pd); the
    total is inf where V > 0. Where the scores are per axis (``per_axis``), what depends on one
    control axis is computed once per value (``axis_terms``, ``closed_terms``)."""
    td_values, pd_values = t.td_values, t.pd_values
    n_td, n_pd = td_values.size, pd_values.size
    v_of = np.empty((n_td, n_pd))
    total_of = np.empty((n_td, n_pd))
    if not per_axis(t, k):
        for a in range(n_td):
            for b in range(n_pd):
                v, total = score(t, k, x, y, psi, phi, td_values[a], pd_values[b])
                v_of[a, b], total_of[a, b] = v, (total if v <= 0.0 else math.inf)
        return v_of, total_of
    v_next, cost_next = t.feasibility[k + 1], t.cost_to_go[k + 1]
    closed = closed_tail(t, k)
    td_terms, pd_terms = axis_terms(t, x, y, psi, phi, td_values, pd_values)
    td_closed, pd_closed = closed_terms(t, psi, phi, td_values, pd_values, closed)
    for a in range(n_td):
        for b in range(n_pd):
            if closed:
                v_of[a, b], total_of[a, b] = closed_control(
                    a, b, x, y, t.problem, td_terms, pd_terms, td_closed, pd_closed
                )
            else:
                v_of[a, b], total_of[a, b] = axis_control(
                    a, b, x, y, t.nearest, v_next, cost_next, t.grid, t.problem, td_terms,
                    pd_terms,
                )  # fmt: skip
    return v_of, total_of


@numba.njit(cache=True, nogil=True)
def searched(t, k, x, y, psi, phi):
    """The whole control grid's cheapest feasible control and its least-violating one, as
    ``np.argmin`` picks them from ``scores`` (the first in grid order among equals; the first
    control, at an infinite total, where none is feasible): (a, b, total, a, b, V). Where the
    scores are per axis, a control whose V is surely positive and no less than the least V
    so far can be neither, and its successor is not scored: where the violation without the
    next stage's (``_moved``) says so, or, the next stage interpolated, its floor there
    (``solver.model.grid.level_floor``; together about 3/4 of the grid where none is feasible).
    Otherwise a zoh stage's arc is computed only where the rest of the score leaves the control
    in the running (``lazily_scored``)."""
    n_td, n_pd = t.td_values.size, t.pd_values.size
    if not per_axis(t, k):
        best, best_a, best_b = math.inf, 0, 0
        least, least_a, least_b = math.inf, 0, 0
        for a in range(n_td):
            for b in range(n_pd):
                v, total = lazily_scored(
                    t, k, x, y, psi, phi, t.td_values[a], t.pd_values[b], best, least
                )
                if v < least:
                    least, least_a, least_b = v, a, b
                if v <= 0.0 and total < best:
                    best, best_a, best_b = total, a, b
        return best_a, best_b, best, least_a, least_b, least
    g, p, nearest = t.grid, t.problem, t.nearest
    v_next, cost_next, floor = t.feasibility[k + 1], t.cost_to_go[k + 1], t.floor[k + 1]
    td_terms, pd_terms = axis_terms(t, x, y, psi, phi, t.td_values, t.pd_values)
    ip0, ip1 = td_terms[0], td_terms[1]
    closed = closed_tail(t, k)
    td_closed, pd_closed = closed_terms(t, psi, phi, t.td_values, t.pd_values, closed)
    best, best_a, best_b = math.inf, 0, 0
    least, least_a, least_b = math.inf, 0, 0
    for a in range(n_td):
        for b in range(n_pd):
            x1, y1, bound = _moved(a, b, x, y, p, td_terms, pd_terms)
            if bound > 0.0 and bound >= least:
                continue
            if not closed and excluded_by_floor(floor, ip0[a], ip1[a], x1, y1, g, least):
                continue
            if closed:
                v, total = _closed_scored(a, b, x1, y1, bound, p, td_closed, pd_closed)
            else:
                v, total = _scored(
                    a, b, x1, y1, bound, nearest, v_next, cost_next, g, td_terms, pd_terms
                )
            if v < least:
                least, least_a, least_b = v, a, b
            if total < best:
                best, best_a, best_b = total, a, b
    return best_a, best_b, best, least_a, least_b, least
