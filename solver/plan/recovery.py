"""The control that brings a state back into the admissible region (docs/http-api.md), compiled.

A robot's measured state may lie a little outside the region the table covers: past the box or
an angle's bound, or inside an obstacle's clearance zone (sensor noise, model mismatch). The
control it gets is chosen by "least violation first, then the goal", over the table's control
grid with ``FINER`` steps between its values: each control's next state
(``solver.model.dynamics.step``) is scored first by the largest violation of its bounds and of the
clearance at that point (the start's own violation left out: it is the one being corrected),
then by the next stage's level set there (eq. 3-4's rule), and among those that violate
neither, by its stage cost plus the next stage's cost-to-go. At the last stage the next state
is the goal's: the exact landing (``solver.model.dynamics.exact_last_control``), clipped to the
control bounds.
"""

from __future__ import annotations

import math

import numba

from solver.model.dynamics import (
    angle_violation,
    clearance_violation,
    exact_last_control,
    position_violation,
    stage_cost,
    step,
)
from solver.model.grid import lookup

# The search's grid: the table's control grid with FINER steps between its values (a
# correction of a few centimetres needs rates between the table's).
FINER = 4


@numba.njit(cache=True, inline="always")
def next_violation(t, k, x, y, psi, phi, td, pd):
    """(V_state, V_tail, total cost) of control (td, pd) at stage k from a state that may lie
    outside the region: the largest violation of the next state's bounds and clearance (at
    the point), stage k + 1's level set there, and the stage cost plus stage k + 1's
    cost-to-go there."""
    p = t.problem
    x1, y1, psi1, phi1 = step(x, y, psi, phi, td, pd, p)
    v = max(position_violation(x1, y1, p), angle_violation(psi1, phi1, p))
    if p.obstacles.shape[0]:
        v = max(v, clearance_violation(x1, y1, x1, y1, p))
    v_tail, cost_next = lookup(
        t.feasibility[k + 1], t.cost_to_go[k + 1], t.grid, x1, y1, psi1, phi1, t.nearest
    )
    return v, v_tail, stage_cost(td, pd, p) + cost_next


@numba.njit(cache=True, nogil=True)
def recovery(t, k, x, y, psi, phi):
    """The control that brings the state at stage k back (module docstring): (theta_dot,
    phi_dot, V_state, V_tail, total cost) of the best grid control by ``better``."""
    p = t.problem
    if k == t.stages - 1:
        td, pd, _ = exact_last_control(x, y, psi, phi, p)
        td = min(max(td, p.theta_dot_lo), p.theta_dot_hi)
        pd = min(max(pd, p.phi_dot_lo), p.phi_dot_hi)
        _, _, psi1, phi1 = step(x, y, psi, phi, td, pd, p)
        return td, pd, angle_violation(psi1, phi1, p), -1.0, stage_cost(td, pd, p)
    best = (0.0, 0.0, math.inf, math.inf, math.inf)
    td_lo, td_step = t.td_values[0], _step(t.td_values) / FINER
    pd_lo, pd_step = t.pd_values[0], _step(t.pd_values) / FINER
    for a in range((t.td_values.size - 1) * FINER + 1):
        for b in range((t.pd_values.size - 1) * FINER + 1):
            td, pd = td_lo + a * td_step, pd_lo + b * pd_step
            v, v_tail, total = next_violation(t, k, x, y, psi, phi, td, pd)
            if better(v, v_tail, total, best[2], best[3], best[4]):
                best = (td, pd, v, v_tail, total)
    return best


@numba.njit(cache=True, inline="always")
def _step(values):
    return values[1] - values[0] if values.size > 1 else 0.0


@numba.njit(cache=True, inline="always")
def better(v, v_tail, total, best_v, best_tail, best_total):
    """Whether (v, v_tail, total) comes before the best so far: the lesser violation of the
    next state's own bounds and clearance, then of the level set, any value <= 0 counting as
    none, then the lesser total."""
    v, best_v = max(v, 0.0), max(best_v, 0.0)
    if v != best_v:
        return v < best_v
    v_tail, best_tail = max(v_tail, 0.0), max(best_tail, 0.0)
    return v_tail < best_tail or v_tail == best_tail and total < best_total


@numba.njit(cache=True, nogil=True)
def scored(t, k, x, y, psi, phi, td, pd):
    """``next_violation`` callable from Python, at a stage before the last."""
    return next_violation(t, k, x, y, psi, phi, td, pd)
