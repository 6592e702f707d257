"""Paths from a start through a table, in the three modes of SPEC §5.

- ``closed_loop``: feedback; at every stage the control is re-chosen at the true state
  (``solver.policy.reoptimise``), the last stage exact in ``exact`` mode (SPEC §3.3);
  ``feasible`` is the table's verdict at the true start (the re-optimised V at stage 0 is
  <= 0), or the path itself proves it (it reaches the goal with admissible controls and
  states: a certificate, whatever the interpolated V said);
- ``open_loop``: the paper's "exact" trajectory: the grid path's control sequence applied to
  the model from the true start;
- ``grid``: the paper's "approximated" trajectory: from the node nearest to the current point,
  apply the control stored there; the path lists the start node and then each ``f(node, u)``.
  For ``grid`` and ``open_loop``, ``feasible`` is the verdict stored at the start node.

Every step goes through ``solver.model.step`` (eq. 10-11); the cost is eq. 19 and the energy
``sum dt*(omega_shaft^2 + omega_pendulum^2)`` with the motor speeds of eq. 13. ``admissible``
says whether every state and control of the path is inside its bounds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

from solver.config import InputError
from solver.grid import node_values
from solver.model import (
    angle_violation,
    control_violation,
    position_violation,
    stage_cost,
    step,
)
from solver.policy import nearest_node, reoptimised
from solver.table import Table

MODES = ("closed_loop", "open_loop", "grid")


@dataclass(frozen=True)
class Path:
    mode: str
    start: dict[str, float]
    goal: dict[str, float]
    t: list[float]
    x: list[float]
    y: list[float]
    psi: list[float]
    phi: list[float]
    theta_dot: list[float]
    phi_dot: list[float]
    omega_shaft: list[float]
    omega_pendulum: list[float]
    cost: float
    energy: float
    terminal_error: float
    reached: bool
    feasible: bool
    admissible: bool

    def to_dict(self, table: str) -> dict[str, Any]:
        return {"table": table, **asdict(self)}


State = tuple[float, float, float, float]


def rollout(table: Table, start: State, mode: str = "closed_loop", stage: int = 0) -> Path:
    """The path from ``start`` at ``stage`` (N - stage controls) in ``mode``; ``InputError``
    on bad input."""
    table.cfg.check_state(start)
    if not 0 <= stage <= table.cfg.stages - 1:
        raise InputError("stage", f"stage={stage} is out of range [0, {table.cfg.stages - 1}]")
    if mode == "closed_loop":
        states, controls, feasible = _closed_loop(table, start, stage)
        path = _path(table, mode, start, stage, states, controls, feasible)
        if path.reached and path.admissible:
            path = replace(path, feasible=True)
        return path
    elif mode in ("grid", "open_loop"):
        states, controls, feasible = _grid(table, start, stage)
        if mode == "open_loop":
            states = _apply(table, start, controls)
    else:
        raise InputError("mode", f"mode={mode!r} must be one of {', '.join(MODES)}")
    return _path(table, mode, start, stage, states, controls, feasible)


def _closed_loop(
    table: Table, start: State, first: int
) -> tuple[list[State], list[tuple[float, float]], bool]:
    cfg, p = table.cfg, table.problem
    states, controls = [start], []
    feasible = False
    state = start
    for k in range(first, cfg.stages):
        td, pd, _, v = reoptimised(table, k, state)
        if k == first:  # the table's verdict at the true start
            feasible = bool(v <= 0.0)
        controls.append((float(td), float(pd)))
        state = tuple(float(s) for s in step(*state, td, pd, p))  # type: ignore[assignment]
        states.append(state)
    return states, controls, feasible


def _grid(
    table: Table, start: State, first: int
) -> tuple[list[State], list[tuple[float, float]], bool]:
    x, y, psi, phi = node_values(table.cfg)
    arrays = table.arrays
    ip, iq, ix, iy = nearest_node(table.grid, *start)
    feasible = bool(arrays.feasibility[first, ip, iq, ix, iy] <= 0.0)
    states: list[State] = [(float(x[ix]), float(y[iy]), float(psi[ip]), float(phi[iq]))]
    controls = []
    for k in range(first, table.cfg.stages):
        ip, iq, ix, iy = nearest_node(table.grid, *states[-1])
        node = (float(x[ix]), float(y[iy]), float(psi[ip]), float(phi[iq]))
        u = (float(arrays.theta_dot[k, ip, iq, ix, iy]), float(arrays.phi_dot[k, ip, iq, ix, iy]))
        controls.append(u)
        states.append(tuple(float(s) for s in step(*node, *u, table.problem)))  # type: ignore[arg-type]
    return states, controls, feasible


def _admissible(table: Table, states: list[State], controls: list[tuple[float, float]]) -> bool:
    p = table.problem
    return all(
        position_violation(x, y, p) <= 0.0 and angle_violation(psi, phi, p) <= 0.0
        for x, y, psi, phi in states
    ) and all(control_violation(td, pd, p) <= 0.0 for td, pd in controls)


def _apply(table: Table, start: State, controls: list[tuple[float, float]]) -> list[State]:
    states = [start]
    for u in controls:
        states.append(tuple(float(s) for s in step(*states[-1], *u, table.problem)))  # type: ignore[arg-type]
    return states


def _path(
    table: Table,
    mode: str,
    start: State,
    first: int,
    states: list[State],
    controls: list[tuple[float, float]],
    feasible: bool,
) -> Path:
    cfg, p = table.cfg, table.problem
    theta_dot = [u[0] for u in controls]
    phi_dot = [u[1] for u in controls]
    omega_shaft = [cfg.gear_shaft * td for td in theta_dot]
    omega_pendulum = [cfg.gear_pendulum * pd for pd in phi_dot]
    cost = sum(float(stage_cost(td, pd, p)) for td, pd in controls)
    energy = sum(
        cfg.dt_s * (w1 * w1 + w2 * w2) for w1, w2 in zip(omega_shaft, omega_pendulum, strict=True)
    )
    end_x, end_y = states[-1][0], states[-1][1]
    error = math.hypot(end_x - cfg.goal[0], end_y - cfg.goal[1])
    return Path(
        mode=mode,
        start=dict(zip(("x", "y", "psi", "phi"), start, strict=True)),
        goal={"x": cfg.goal[0], "y": cfg.goal[1]},
        t=[k * cfg.dt_s for k in range(first, cfg.stages + 1)],
        x=[s[0] for s in states],
        y=[s[1] for s in states],
        psi=[s[2] for s in states],
        phi=[s[3] for s in states],
        theta_dot=theta_dot,
        phi_dot=phi_dot,
        omega_shaft=omega_shaft,
        omega_pendulum=omega_pendulum,
        cost=cost,
        energy=energy,
        terminal_error=error,
        reached=error <= cfg.goal_tolerance_m,
        feasible=feasible,
        admissible=_admissible(table, states, controls),
    )
