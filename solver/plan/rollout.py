"""Paths from a start through a table, in the three modes of docs/http-api.md.

- ``closed_loop``: feedback; at every stage the control is re-chosen at the true state
  (``solver.plan.policy.reoptimise``), the last stage exact in ``exact`` mode (docs/algorithm.md,
  "Closed loop");
  ``feasible`` is the table's verdict at the true start (the re-optimised V at stage 0 is
  <= 0), or the path itself proves it (it reaches the goal with admissible controls and
  states: a certificate, whatever the interpolated V said). That feedback rule is improved by
  rollouts of it (Bertsekas' rollout algorithm, simulated on the true model): where the table
  says feasible but the rule alone does not reach (the interpolated V is optimistic near the
  edge of the reachable set), the path is rescued by the ``RESCUE_CANDIDATES`` best-ranked
  table controls and the bound-landing controls at each stage; with
  ``[solver] rollout_candidates = M``, a path that reaches at a higher cost than the table's
  estimate at its start is improved by M of them.
  ``deviates_at`` names the first stage where the path leaves the rule;
- ``open_loop``: the paper's "exact" trajectory: the grid path's control sequence applied to
  the model from the true start;
- ``grid``: the paper's "approximated" trajectory: from the node nearest to the current point,
  apply the control stored there; the path lists the start node and then each ``f(node, u)``.
  For ``grid`` and ``open_loop``, ``feasible`` is the verdict stored at the start node.

Every step goes through ``solver.model.dynamics.step`` (eq. 10-11); the cost is eq. 19 and the
energy ``sum dt*(omega_shaft^2 + omega_pendulum^2)`` with the motor speeds of eq. 13. ``admissible``
says whether every state and control of the path is inside its bounds (and, in a room, every
stage's segment clear of the obstacles).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from solver.dp.table import Table
from solver.model.config import STATE_AXES, State
from solver.model.dynamics import admissible, plan_cost, replay, step
from solver.model.errors import InputError
from solver.model.grid import nearest_node, node_values
from solver.plan.candidates import bound_controls, ranked
from solver.plan.cores import each
from solver.plan.policy import closed_loop, closed_loop_after, reoptimised, stored_control

MODES = ("closed_loop", "open_loop", "grid")
# How many of the table's best-ranked controls a rescue tries at each stage.
RESCUE_CANDIDATES = 32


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
    deviates_at: int | None = None  # closed loop: where the (table's) path first left the rule
    refined: bool = False  # polished by solver.nlp.polish
    table_cost: float | None = None  # the table's path's cost, where a polish was tried
    optimality: dict[str, Any] | None = None  # the polish's convergence, where one was tried
    refine_note: str | None = None  # why a tried polish was not kept

    @property
    def good(self) -> bool:
        """Reaches the goal with every state and control in bounds."""
        return self.reached and self.admissible

    def to_dict(self, table: str) -> dict[str, Any]:
        return {"table": table, **asdict(self)}


def rollout(
    table: Table, start: State, mode: str = "closed_loop", stage: int = 0, improve: bool = True
) -> Path:
    """The path from ``start`` at ``stage`` (N - stage controls) in ``mode``; a closed loop is
    rescued or improved by rollouts (module docstring) unless ``improve`` is False.
    ``InputError`` on bad input."""
    table.cfg.check_stage(stage)
    table.cfg.check_state(start, stage)
    if mode == "closed_loop":
        states, controls, feasible, estimate = _closed_loop(table, start, stage)
        path = _path(table, mode, start, stage, states, controls, feasible)
        if improve:
            return _improved(table, path, feasible, estimate)
        return replace(path, feasible=True) if path.good else path
    elif mode in ("grid", "open_loop"):
        states, controls, feasible = _grid(table, start, stage)
        if mode == "open_loop":
            states = _apply(table, start, controls)
    else:
        raise InputError("mode", f"mode={mode!r} must be one of {', '.join(MODES)}")
    return _path(table, mode, start, stage, states, controls, feasible)


def _candidates(table: Table, path: Path, feasible: bool, estimate: float) -> int:
    """How many controls per stage rollouts try on ``path``, the feedback rule's closed loop:
    ``RESCUE_CANDIDATES`` where the table deems the start ``feasible`` but the path does not
    reach; ``rollout_candidates`` where it reaches at a higher cost than the table's
    ``estimate`` at its start (an interpolated cost-to-go broke its promise on the way);
    otherwise none."""
    if not feasible:
        return 0
    if not path.good:
        return RESCUE_CANDIDATES
    return table.cfg.rollout_candidates if path.cost > estimate else 0


def _scored(table: Table, path: Path) -> tuple[bool, float]:
    """The table's verdict and cost-to-go estimate at a closed loop's start (one search)."""
    stage = table.cfg.stages - len(path.theta_dot)
    here = reoptimised(table, stage, (path.x[0], path.y[0], path.psi[0], path.phi[0]))
    return bool(here.v <= 0.0), float(here.cost)


def improvable(table: Table, path: Path) -> bool:
    """Whether ``improved`` would change ``path``, a closed loop run without ``improve``."""
    return path.mode == "closed_loop" and _candidates(table, path, *_scored(table, path)) > 0


def improved(
    table: Table, path: Path, deadline: float | None = None, reach_only: bool = False
) -> Path:
    """``path``, a closed loop run without ``improve``, as ``rollout`` with it answers (no
    candidate tried past ``deadline``, ``time.monotonic()``; None: none); with ``reach_only``
    a rescue ends at the first path that reaches (a polish takes it on from there)."""
    return _improved(table, path, *_scored(table, path), deadline, reach_only)


def _improved(
    table: Table,
    path: Path,
    feasible: bool,
    estimate: float,
    deadline: float | None = None,
    reach_only: bool = False,
) -> Path:
    """The feedback rule's ``path`` rescued or improved where ``_candidates`` says (as
    ``_improve``); ``feasible`` once it reaches."""
    m = _candidates(table, path, feasible, estimate)
    if m:
        path = _improve(table, path, m, not path.good, deadline, reach_only)
    return replace(path, feasible=True) if path.good else path


def _closed_loop(
    table: Table, start: State, first: int
) -> tuple[list[State], list[tuple[float, float]], bool, float]:
    """The feedback rule from ``start`` at stage ``first``: states, controls, the table's
    verdict at the start and its cost-to-go estimate there (inf when infeasible)."""
    states, controls, estimate, v = closed_loop(table.view, first, *start)
    return (
        [start, *(tuple(s) for s in states[1:].tolist())],
        [tuple(u) for u in controls.tolist()],
        bool(v <= 0.0),
        float(estimate),
    )


def _improve(
    table: Table,
    path: Path,
    candidates: int,
    rescue: bool,
    deadline: float | None = None,
    reach_only: bool = False,
) -> Path:
    """The closed loop's ``path`` improved by rollouts.

    For k = first, first + 1, ..., N - 2: at the current path's state of stage k (while it is
    admissible), each of the ``candidates`` controls of lowest table cost
    (``solver.plan.candidates.ranked``) and, in a ``rescue``, each control that lands on a bound
    (``solver.plan.candidates.bound_controls``: detours that ride a bound the table's grid misses),
    followed by the feedback rule from the next state, replaces the path if it reaches the goal
    admissibly and the path does not, or does so more cheaply. A path that does not reach thus
    leaves the rule at the earliest stage where that reaches. A stage's candidates run on every
    core (``solver.plan.cores``); none is begun past ``deadline`` (``time.monotonic()``; None:
    none): the best path by then. A ``rescue`` that is ``reach_only`` ends at the first stage
    where a path reaches.
    """
    cfg = table.cfg
    first = cfg.stages - len(path.theta_dot)
    states = list(zip(path.x, path.y, path.psi, path.phi, strict=True))
    controls = list(zip(path.theta_dot, path.phi_dot, strict=True))
    best = path
    for k in range(first, cfg.stages - 1):
        i = k - first
        if not _admissible(table, states[i : i + 1], []):
            break
        if deadline is not None and time.monotonic() >= deadline:
            break
        tried = ranked(table, k, states[i])[:candidates]
        if rescue:
            tried += bound_controls(table, states[i])
        tried = [u for u in tried if u != controls[i]]

        def tail(u: tuple[float, float], here: State = states[i], k: int = k) -> Any:
            """``u`` at stage k's state, then the rule; None where it lands outside the
            admissible region."""
            after = tuple(float(v) for v in step(*here, *u, table.problem))
            if not _admissible(table, [here, after], []):  # type: ignore[list-item]
                return None
            return u, _closed_loop(table, after, k + 1)  # type: ignore[arg-type]

        for outcome in each(tail, tried, deadline):
            if outcome is None:  # inadmissible, or past the deadline
                continue
            u, (tail_states, tail_controls, _, _) = outcome
            candidate = _path(
                table,
                path.mode,
                states[0],
                first,
                states[: i + 1] + tail_states,
                controls[:i] + [u] + tail_controls,
                path.feasible,
                deviates_at=k if best.deviates_at is None else best.deviates_at,
            )
            if candidate.good and (not best.good or candidate.cost < best.cost):
                best = candidate
        if best.good and rescue and reach_only:
            break
        if best.good:
            states = list(zip(best.x, best.y, best.psi, best.phi, strict=True))
            controls = list(zip(best.theta_dot, best.phi_dot, strict=True))
    return best


def alternatives(table: Table, path: Path, count: int) -> list[np.ndarray]:
    """The controls (n, 2) of the feedback rule's closed loops from ``path``'s start after each
    of the ``count`` cheapest-ranked first controls there (``solver.plan.candidates.ranked``) other
    than the path's own: the same start's other basins, as the table sees them (the polish's
    restarts); the loops run on every core (``solver.plan.cores``)."""
    first = table.cfg.stages - len(path.theta_dot)
    start = (path.x[0], path.y[0], path.psi[0], path.phi[0])
    if first == table.cfg.stages - 1:  # one control left: the closed form's, no basins
        return []
    own = (path.theta_dot[0], path.phi_dot[0])
    tried = [u for u in ranked(table, first, start)[: count + 1] if u != own][:count]
    view = table.view
    loops = each(lambda u: closed_loop_after(view, first, *start, *u), tried)
    return [u for u in loops if u is not None]  # (none is: no deadline)


def simulated(table: Table, path: Path, controls: list[tuple[float, float]]) -> Path:
    """``path`` with ``controls`` applied from its start instead, re-simulated by the model and
    re-checked (reached, admissible)."""
    first = table.cfg.stages - len(path.theta_dot)
    start = (path.x[0], path.y[0], path.psi[0], path.phi[0])
    states = _apply(table, start, controls)
    return _path(table, path.mode, start, first, states, controls, path.feasible, path.deviates_at)


def applied(table: Table, start: State, stage: int, controls: list[tuple[float, float]]) -> Path:
    """The closed loop of ``controls`` from ``start`` at ``stage``, simulated by the model and
    checked (reached, admissible)."""
    states = _apply(table, start, controls)
    return _path(table, "closed_loop", start, stage, states, controls, True)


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
        td, pd = stored_control(table.view, k, ip, iq, ix, iy)
        u = (float(td), float(pd))
        controls.append(u)
        states.append(tuple(float(s) for s in step(*node, *u, table.problem)))  # type: ignore[arg-type]
    return states, controls, feasible


def _admissible(table: Table, states: list[State], controls: list[tuple[float, float]]) -> bool:
    """Whether every state and control is in bounds and, in a room, every segment between
    consecutive states clear of the obstacles (``solver.model.dynamics.admissible``)."""
    return bool(
        admissible(
            np.array(states, dtype=np.float64).reshape(-1, 4),
            np.array(controls, dtype=np.float64).reshape(-1, 2),
            table.problem,
        )
    )


def _apply(table: Table, start: State, controls: list[tuple[float, float]]) -> list[State]:
    states = replay(
        np.array(start, dtype=np.float64),
        np.array(controls, dtype=np.float64).reshape(-1, 2),
        table.problem,
    )
    return [start, *(tuple(s) for s in states[1:].tolist())]


def _path(
    table: Table,
    mode: str,
    start: State,
    first: int,
    states: list[State],
    controls: list[tuple[float, float]],
    feasible: bool,
    deviates_at: int | None = None,
) -> Path:
    cfg, p = table.cfg, table.problem
    theta_dot = [u[0] for u in controls]
    phi_dot = [u[1] for u in controls]
    omega_shaft = [cfg.gear_shaft * td for td in theta_dot]
    omega_pendulum = [cfg.gear_pendulum * pd for pd in phi_dot]
    cost = float(plan_cost(np.array(controls, dtype=np.float64).reshape(-1, 2), p))
    energy = sum(
        cfg.dt_s * (w1 * w1 + w2 * w2) for w1, w2 in zip(omega_shaft, omega_pendulum, strict=True)
    )
    end_x, end_y = states[-1][0], states[-1][1]
    error = math.hypot(end_x - cfg.goal[0], end_y - cfg.goal[1])
    return Path(
        mode=mode,
        start=dict(zip(STATE_AXES, start, strict=True)),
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
        deviates_at=deviates_at,
    )
