"""The control endpoint as a controller (docs/http-api.md; docs/algorithm.md, "The control
endpoint").

A robot measures its state, asks for the control at its stage, holds it for the stage and asks
again. ``control_toward`` answers for any table, by ``method``:

- ``refined``: the first control of the polished plan from the state over the remaining
  stages (receding horizon), answered from the plans this process served (``solver.plan.memory``)
  where it can: a state within ``FOLLOW_M`` / ``FOLLOW_RAD`` of a plan's state at its stage gets
  that plan's control (asking at every stage follows the plan); a state within ``TRACK_M`` /
  ``TRACK_RAD`` of one gets that plan's tail polished from the state (``solver.nlp.polish.polish``,
  the plain SQP: the same basin from a good guess); any other the full polish
  (``solver.plan.relative.refined``: the table's closed loop polished, with its restarts). Each new
  plan that reaches is remembered.
- the table's methods (``solver.plan.policy.control_at``); ``reoptimised`` on a relative table is
  the first control of the feedback rule's closed loop in the frame ``rotation`` picks.

A state outside the admissible region by at most the recovery margin (``Config.check_state``
with ``recover``) is answered with ``feasible: false``, its excursions, and the control that
brings it back: the better (``solver.plan.recovery.better``: least violation at the next state,
then cost) of the control planned from the nearest admissible state (``projected``), its
phi_dot corrected to reach the same next pendulum angle, and the recovery search's
(``solver.plan.recovery.recovery``).

Every answer keeps the pendulum's bound at the next state where the control bounds allow
(``phi' = phi + dt*phi_dot`` under both dynamics): a plan may ride a bound within the model's
tolerance, and the robot would then stand a hair past it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from solver.dp.table import Table
from solver.model.config import Config, Excursion
from solver.nlp.polish import polish
from solver.nlp.sqp import PLAIN
from solver.plan.memory import Plan, distance, plans_of
from solver.plan.policy import Control, control_at
from solver.plan.recovery import better, recovery, scored
from solver.plan.relative import Goal, checked, refined, rotation, rotations, to_table_frame
from solver.plan.rollout import State, applied

# A state this close to a remembered plan's state at its stage is on that plan (the robot's
# integration of the same controls differs from the model's by ~1e-10).
FOLLOW_M = 1e-5
FOLLOW_RAD = 1e-5
# ... and this close, near enough for that plan's tail to be polished from it.
TRACK_M = 0.05
TRACK_RAD = 0.05


def control_toward(
    table: Table, state: State, stage: int, method: str, goal: Goal | None = None
) -> Control:
    """The control at ``state`` and ``stage`` by ``method`` (module docstring): on a workspace
    table toward its fixed goal, on a relative table toward the world ``goal``. ``InputError``
    naming the field on bad input, a state beyond the recovery margin included."""
    state, world_goal = checked(table, state, goal, stage)
    cfg = table.cfg
    cfg.check_stage(stage)
    excursions = _excursions(
        cfg, state if world_goal is None else _frame(state, world_goal, 0.0), stage
    )
    if excursions:
        return _recovered(table, state, stage, method, world_goal, excursions)
    return _kept(cfg, state, _answer(table, state, stage, method, world_goal))


def _excursions(cfg: Config, state: State, stage: int) -> tuple[Excursion, ...]:
    """The excursions of ``state`` (a relative table's in the goal's frame) outside the region
    within the recovery margin; ``InputError`` beyond it."""
    return cfg.check_state(state, stage, recover=True)


def _answer(table: Table, state: State, stage: int, method: str, goal: Goal | None) -> Control:
    """The control at an admissible ``state`` by ``method``."""
    if method == "refined":
        return _followed(table, state, stage, goal)
    if goal is None:
        return control_at(table, state, stage, method)
    a, path = rotation(table, state, goal, stage)
    if method == "reoptimised" and path.good:  # the plan's cost is measured, not estimated
        return Control(stage, path.theta_dot[0], path.phi_dot[0], path.cost, True, method)
    return control_at(table, to_table_frame(state, goal, a), stage, method)


def _frame(state: State, goal: Goal | None, a: float) -> State:
    return state if goal is None else to_table_frame(state, goal, a)


def _followed(table: Table, state: State, stage: int, goal: Goal | None) -> Control:
    """``refined``'s control (module docstring): from a remembered plan the state is on, a
    polish of one it is near, or a new plan."""
    cfg, memory = table.cfg, plans_of(table)
    near: tuple[float, Plan, State] | None = None
    for key, plan in memory.candidates(stage, goal):
        here = _frame(state, goal, plan.rotation)
        position, angle = distance(plan, stage, here)
        if position <= FOLLOW_M and angle <= FOLLOW_RAD:
            memory.touch(key)
            td, pd = plan.controls[stage - plan.first]
            cost = plan.cost_from(stage, cfg.phi_dot_weight, cfg.dt_s)
            return Control(stage, float(td), float(pd), cost, True, "refined")
        closeness = max(position / TRACK_M, angle / TRACK_RAD)
        if closeness <= 1.0 and (near is None or closeness < near[0]):
            near = (closeness, plan, here)
    if near is not None and (tracked := _tracked(table, near[1], near[2], stage)) is not None:
        return _remembered(table, tracked)
    a, path = refined(table, state, goal, stage)
    if not path.good:
        return _least_violating(
            table, _frame(state, goal, a), stage, path.theta_dot[0], path.phi_dot[0]
        )
    states = np.column_stack([path.x, path.y, path.psi, path.phi])
    controls = np.column_stack([path.theta_dot, path.phi_dot])
    return _remembered(table, Plan(stage, states, controls, goal, a))


def _least_violating(table: Table, here: State, stage: int, td: float, pd: float) -> Control:
    """The answer at an admissible state ``here`` (its frame) from which the goal cannot be
    reached in time: (``td``, ``pd``), the first control of its least-violating plan, unless
    that leaves the next state outside the region and the recovery search's control
    (``solver.plan.recovery``: least violation first, then the goal) keeps it nearer: a
    polish that trades a bound for the goal's distance would take the robot past the
    recovery margin."""
    if stage < table.cfg.stages - 1:
        view = table.view
        v, v_tail, total = scored(view, stage, *here, td, pd)
        if v > 0.0:
            searched = recovery(view, stage, *here)
            if better(searched[2], searched[3], searched[4], v, v_tail, total):
                td, pd = searched[0], searched[1]
    return Control(stage, float(td), float(pd), math.inf, False, "refined")


def _tracked(table: Table, plan: Plan, here: State, stage: int) -> Plan | None:
    """``plan``'s tail from ``stage`` polished from ``here`` (its frame) by the plain SQP, if
    it converges and passes the exact re-check."""
    result = polish(table.problem, here, plan.controls[stage - plan.first :], elastic=PLAIN)
    if not result.converged:
        return None
    path = applied(table, here, stage, [(float(a), float(b)) for a, b in result.controls])
    if not path.good:
        return None
    states = np.column_stack([path.x, path.y, path.psi, path.phi])
    return Plan(stage, states, result.controls, plan.goal, plan.rotation)


def _remembered(table: Table, plan: Plan) -> Control:
    """Remember ``plan`` and answer its first control."""
    plans_of(table).add(plan)
    cfg = table.cfg
    td, pd = plan.controls[0]
    cost = plan.cost_from(plan.first, cfg.phi_dot_weight, cfg.dt_s)
    return Control(plan.first, float(td), float(pd), cost, True, "refined")


def _recovered(
    table: Table,
    state: State,
    stage: int,
    method: str,
    goal: Goal | None,
    excursions: tuple[Excursion, ...],
) -> Control:
    """The control that brings a state outside the region back (module docstring)."""
    cfg = table.cfg
    here = _frame(state, goal, rotations(table, state)[0] if goal is not None else 0.0)
    view = table.view
    if stage == cfg.stages - 1:  # the exact landing from the state itself
        td, pd, v, v_tail, total = recovery(view, stage, *here)
    else:
        back = projected(cfg, state, goal if stage == 0 else None)
        planned = _answer(table, back, stage, method, goal)
        td = planned.theta_dot
        pd = _clipped(cfg, planned.phi_dot + (back[3] - state[3]) / cfg.dt_s)
        v, v_tail, total = scored(view, stage, *here, td, pd)
        searched = recovery(view, stage, *here)
        if better(searched[2], searched[3], searched[4], v, v_tail, total):
            td, pd, v, v_tail, total = searched
    cost = float(total) if max(v, v_tail) <= 0.0 else math.inf
    answer = Control(stage, float(td), float(pd), cost, False, method, excursions)
    return _kept(cfg, state, answer)


def projected(cfg: Config, state: State, goal: Goal | None = None) -> State:
    """The admissible state nearest to ``state`` (one within the recovery margin outside the
    region): each bounded component clamped into its bounds; on a relative table with the
    world ``goal`` of a start, the position pulled toward it onto the table's range; in a
    room, the position pushed out of each obstacle's clearance zone along the outline's normal
    (and clamped again)."""
    x, y, psi, phi = state
    (bx, by, bpsi, bphi) = cfg.state_bounds
    phi = min(max(phi, bphi.lo), bphi.hi)
    if not cfg.periodic_heading:
        psi = min(max(psi, bpsi.lo), bpsi.hi)
    if cfg.relative:
        reach = cfg.range_m or math.inf
        if goal is not None and (distance := math.hypot(x - goal[0], y - goal[1])) > reach:
            pulled = reach * (1 - 1e-9) / distance
            x, y = goal[0] + (x - goal[0]) * pulled, goal[1] + (y - goal[1]) * pulled
        return x, y, psi, phi
    x, y = min(max(x, bx.lo), bx.hi), min(max(y, by.lo), by.hi)
    room = cfg.room
    for _ in range(len(room.obstacles) if room is not None else 0):
        assert room is not None
        found = room.deepest(x, y)
        if found is None:
            break
        obstacle, _ = found
        depth = obstacle.depth(x, y, room.clearance_m)
        if obstacle.shape == "disc":
            nx, ny = x - obstacle.numbers[0], y - obstacle.numbers[1]
        else:
            x0, y0, x1, y1 = obstacle.numbers
            nx, ny = x - min(max(x, x0), x1), y - min(max(y, y0), y1)
        norm = math.hypot(nx, ny)  # > 0: the state is outside the outline (check_state)
        x, y = x + nx / norm * (depth + 1e-9), y + ny / norm * (depth + 1e-9)
        x, y = min(max(x, bx.lo), bx.hi), min(max(y, by.lo), by.hi)
    return x, y, psi, phi


def _clipped(cfg: Config, phi_dot: float) -> float:
    bounds = cfg.control_bounds[1]
    return min(max(phi_dot, bounds.lo), bounds.hi)


def _kept(cfg: Config, state: State, control: Control) -> Control:
    """``control`` with phi_dot limited so that the next pendulum angle ``phi + dt*phi_dot``
    stays within its bounds, where the control bounds allow (module docstring)."""
    phi_bounds, dt = cfg.state_bounds[3], cfg.dt_s
    lo = max(cfg.control_bounds[1].lo, (phi_bounds.lo - state[3]) / dt)
    hi = min(cfg.control_bounds[1].hi, (phi_bounds.hi - state[3]) / dt)
    if lo > hi or lo <= control.phi_dot <= hi:
        return control
    return replace(control, phi_dot=min(max(control.phi_dot, lo), hi))
