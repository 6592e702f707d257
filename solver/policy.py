"""The optimal control at a state, read from a table three ways (SPEC §5 ``method``).

- ``nearest``: the control stored at the nearest node;
- ``interpolated``: the stored controls interpolated multilinearly from the feasible
  neighbouring nodes (the nearest node's control where none is feasible);
- ``reoptimised``: the control re-chosen at the true state by the backup's own rule (eq. 3-4
  with level-set feasibility), over the table's control grid refined ``rollout_refine`` times;
  in ``exact`` mode the last stage is solved in closed form and the stage before it evaluates
  that closed form at the true next state. This is what the closed-loop rollout applies.

A state from which no control is feasible gets the least-violating control and
``feasible = False``; its cost-to-go is infinite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba

from solver.grid import locate, lookup
from solver.model import (
    angle_violation,
    last_stage,
    position_violation,
    stage_cost,
    step,
    terminal_penalty,
)
from solver.table import Table

METHODS = ("nearest", "interpolated", "reoptimised")


@dataclass(frozen=True)
class Control:
    stage: int
    theta_dot: float
    phi_dot: float
    cost_to_go: float
    feasible: bool
    method: str


@numba.njit(cache=True)
def reoptimise(
    k, x, y, psi, phi, n_stages, exact, nearest, arrays_v, arrays_cost, g, p, td_values, pd_values
):
    """Best control at the true state at stage k: (theta_dot, phi_dot, cost_to_go, V)."""
    if exact and k == n_stages - 1:
        td, pd, cost, v = last_stage(x, y, psi, phi, p)
        if v > 0.0:  # the closed form is out of bounds: apply the nearest admissible control
            td = min(max(td, p.theta_dot_lo), p.theta_dot_hi)
            pd = min(max(pd, p.phi_dot_lo), p.phi_dot_hi)
            cost = math.inf
        return td, pd, cost, v
    best_cost = math.inf
    best_v = math.inf
    best_td = 0.0
    best_pd = 0.0
    least_td = 0.0
    least_pd = 0.0
    for td in td_values:
        for pd in pd_values:
            x1, y1, psi1, phi1 = step(x, y, psi, phi, td, pd, p)
            v_bound = max(position_violation(x1, y1, p), angle_violation(psi1, phi1, p))
            if k == n_stages - 1:  # paper mode: terminal penalty, no terminal constraint
                v_tail = -1.0
                cost_next = terminal_penalty(x1, y1, p)
            elif exact and k == n_stages - 2:
                _, _, cost_next, v_tail = last_stage(x1, y1, psi1, phi1, p)
            else:
                v_tail, cost_next = lookup(
                    arrays_v[k + 1], arrays_cost[k + 1], g, x1, y1, psi1, phi1, nearest
                )
            v = max(v_bound, v_tail)
            if v < best_v:
                best_v = v
                least_td = td
                least_pd = pd
            if v <= 0.0:
                total = stage_cost(td, pd, p) + cost_next
                if total < best_cost:
                    best_cost = total
                    best_td = td
                    best_pd = pd
    if best_v <= 0.0:
        return best_td, best_pd, best_cost, best_v
    return least_td, least_pd, math.inf, best_v


@numba.njit(cache=True)
def nearest_node(g, x, y, psi, phi):
    """Indices (psi, phi, x, y) of the node nearest to the state."""
    ip, wp = locate(psi, g.psi0, g.hpsi, g.npsi, True)
    iq, wq = locate(phi, g.phi0, g.hphi, g.nphi, True)
    ix, wx = locate(x, g.x0, g.hx, g.nx, True)
    iy, wy = locate(y, g.y0, g.hy, g.ny, True)
    return ip + int(wp), iq + int(wq), ix + int(wx), iy + int(wy)


def control_at(
    table: Table, state: tuple[float, float, float, float], stage: int, method: str
) -> Control:
    """The control for ``state`` at ``stage`` by ``method`` (module docstring).

    Raises ``ValueError`` naming the field for a state outside the admissible region, a
    non-finite component, a stage out of range or an unknown method.
    """
    cfg, arrays, g = table.cfg, table.arrays, table.grid
    cfg.check_state(state)
    if not 0 <= stage <= cfg.stages - 1:
        raise ValueError(f"stage={stage} is out of range [0, {cfg.stages - 1}]")
    if method not in METHODS:
        raise ValueError(f"method={method!r} must be one of {', '.join(METHODS)}")
    x, y, psi, phi = state
    if method == "reoptimised":
        td, pd, cost, v = reoptimise(
            stage,
            x,
            y,
            psi,
            phi,
            cfg.stages,
            cfg.mode == "exact",
            cfg.lookup == "nearest",
            arrays.feasibility,
            arrays.cost_to_go,
            g,
            table.problem,
            *table.candidates,
        )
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
