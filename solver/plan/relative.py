"""Plans between world positions through a relative table (docs/algorithm.md, "Any start,
any goal").

``plan`` is the entry point for a path request to any table (``solver.plan.controller`` answers
control requests): a workspace table has its goal fixed and is planned as is.

A relative table is solved in the goal's frame: the goal is its origin and the heading axis is
periodic. The model (eq. 10-11) does not depend on the position and turns with the heading: a
world displacement is ``R(psi) [phi_dot, theta_dot*cos(phi)]``, so rotating the world by ``a``
maps a solution onto a solution with ``psi + a`` and the same controls and cost. A request in
world coordinates is therefore translated and rotated into the table's frame,

    p_table = R(a) (p_world - goal),    psi_table = psi_world + a,

planned there with the table's own rollout, and its states mapped back; controls, cost, energy
and terminal error do not change. ``rotation`` chooses ``a`` among a few candidates by the
plans they give; the start-goal distance, which the table's range bounds, is the same in every
frame.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

from solver.dp.table import Table
from solver.model.config import STATE_AXES, check_finite
from solver.model.errors import InputError
from solver.plan.rollout import Path, State, improved, rollout
from solver.plan.strategy import polished

# A path request's planning time (``refined``): past it no polish but the table's own plans'
# begins, nor the rescue (on arcs a room's polish iteration costs ~13x an Euler one's).
PLANNING_TIME_S = 2.0

Goal = tuple[float, float]


def rotations(table: Table, start: State) -> list[float]:
    """The candidate rotations of a request: ``cfg.rotations`` of them, each putting the start's
    heading on one of evenly spaced heading nodes (no heading interpolation at the start).

    A quarter turn maps a square grid centred on the goal onto itself, node for node, when a
    quarter turn is a whole number of heading steps: frames a quarter turn apart then give the
    same plan, so on such a grid the frames are spread over a quarter turn, not a whole one."""
    g, count = table.grid, table.cfg.rotations
    square = g.nx == g.ny and math.isclose(g.hx, g.hy) and math.isclose(g.x0, g.y0)
    centred = math.isclose(g.x0 + (g.nx - 1) * g.hx, -g.x0, abs_tol=1e-12)
    span = g.npsi // 4 if square and centred and g.npsi % 4 == 0 else g.npsi
    nodes = [round(j * span / count) for j in range(count)]
    return [math.remainder(g.psi0 + i * g.hpsi - start[2], 2 * math.pi) for i in nodes]


def rotation(table: Table, start: State, goal: Goal, stage: int = 0) -> tuple[float, Path]:
    """The rotation ``a`` of the world into the table's frame for a request, and the table-frame
    closed-loop path from ``start`` at ``stage`` under it (``rotation_candidates``' first)."""
    a, paths = rotation_candidates(table, start, goal, stage)
    return a, paths[0]


def rotation_candidates(
    table: Table,
    start: State,
    goal: Goal,
    stage: int = 0,
    improve: bool = True,
    deadline: float | None = None,
    reach_only: bool = False,
) -> tuple[float, list[Path]]:
    """The rotation ``a`` of the world into the table's frame for a request, and table-frame
    closed-loop paths from ``start`` at ``stage`` under it: the answer first, then (if
    ``improve``) the feedback rule's path it was improved from.

    The model is exactly rotation-invariant but the table's interpolation is not, so each
    candidate (``rotations``) is a different, exactly simulated plan of the same problem. The
    one kept reaches the goal with admissible states and controls at the least cost under the
    feedback rule alone, and is then improved by rollouts (``solver.plan.rollout``) if ``improve``;
    if none reaches, the first candidate whose start the table deems feasible is kept (rescued
    by rollouts if ``improve``: the polish rescues it otherwise), and failing that the one that
    ends nearest to the goal. Ties go to the earlier candidate. No rollout is tried past
    ``deadline``, and with ``reach_only`` a rescue ends at its first path that reaches
    (``solver.plan.rollout.improved``).
    """
    candidates: list[tuple[float, Path]] = []
    refused: InputError | None = None
    for a in rotations(table, start):
        try:
            path = rollout(
                table, to_table_frame(start, goal, a), "closed_loop", stage, improve=False
            )
        except InputError as exc:  # under way, a state can be outside the extent in this frame
            refused = refused or exc
            continue
        candidates.append((a, path))
    if not candidates:
        assert refused is not None  # cfg.rotations >= 1
        raise refused
    a, path = min(
        candidates, key=lambda c: (not c[1].good, c[1].cost if c[1].good else c[1].terminal_error)
    )
    if path.good:
        return a, [improved(table, path, deadline), path] if improve else [path]
    for a_rescued, rule in candidates:
        if rule.feasible:  # the first frame whose start the table deems feasible
            if not improve:
                return a_rescued, [rule]
            rescued = improved(table, rule, deadline, reach_only)
            if rescued.good:
                return a_rescued, [rescued, rule]
            break
    return a, [path]


def refined(table: Table, start: State, goal: Goal | None, stage: int = 0) -> tuple[float, Path]:
    """The polished closed loop from ``start`` at ``stage`` and the rotation ``a`` of its frame
    (0 on a workspace table, ``goal`` None): the feedback rule's path (a relative table's
    frames') polished (``solver.plan.strategy.polished``). Where no polish passes and that path does
    not reach, the table's own answer (``rollout`` with ``improve``: rescued by rollouts) is
    polished instead, or returned as it is where it reaches and no polish of it passes: a
    polish never answers worse than the table's path it polished, whose cost is the answer's
    ``table_cost``. That rescue ends at its first path that reaches (the polish improves it):
    dearer, unpolished, than ``plan``'s with ``refine`` off, which goes on rolling out. Past
    ``PLANNING_TIME_S`` from the call no polish but the table's own plans' begins
    (``solver.plan.strategy.polished``) and no rollout of the rescue: the answer is the best
    plan by then."""
    deadline = time.monotonic() + PLANNING_TIME_S
    a, paths = _table_paths(table, start, goal, stage, improve=False)
    path = polished(table, paths, deadline)
    if path.refined or path.good or time.monotonic() >= deadline:
        return a, path
    a_answer, answers = _table_paths(table, start, goal, stage, True, deadline, reach_only=True)
    return (a_answer, polished(table, answers, deadline)) if answers[0].good else (a, path)


def _table_paths(
    table: Table,
    start: State,
    goal: Goal | None,
    stage: int,
    improve: bool,
    deadline: float | None = None,
    reach_only: bool = False,
) -> tuple[float, list[Path]]:
    """The table's closed loops from ``start`` at ``stage``, the answer first, and the rotation
    of their frame: ``rotation_candidates`` on a relative table, the rule's path (improved by
    rollouts if ``improve``, none tried past ``deadline``, a rescue ``reach_only`` as
    ``solver.plan.rollout.improved``) on a workspace table, in its own frame."""
    if goal is None:
        path = rollout(table, start, "closed_loop", stage, improve=False)
        return 0.0, [improved(table, path, deadline, reach_only) if improve else path]
    return rotation_candidates(table, start, goal, stage, improve, deadline, reach_only)


def to_table_frame(state: State, goal: Goal, a: float) -> State:
    """A world state in the table's frame under rotation ``a`` (module docstring)."""
    dx, dy = state[0] - goal[0], state[1] - goal[1]
    c, s = math.cos(a), math.sin(a)
    return (c * dx - s * dy, s * dx + c * dy, state[2] + a, state[3])


def to_world(state: State, goal: Goal, a: float) -> State:
    """The inverse of ``to_table_frame``."""
    c, s = math.cos(a), math.sin(a)
    x, y = state[0], state[1]
    return (goal[0] + c * x + s * y, goal[1] - s * x + c * y, state[2] - a, state[3])


def checked(table: Table, start: State, goal: Goal | None, stage: int) -> tuple[State, Goal | None]:
    """The start, its heading wrapped into [-pi, pi] on a relative table (a periodic axis: any
    finite heading is one of these), and the goal to plan toward in world coordinates, or None
    for a workspace table (whose goal is fixed); ``InputError`` naming the field for a goal
    missing, not finite or not the fixed one, a non-finite start or a stage out of range."""
    cfg = table.cfg
    if not cfg.relative:
        if goal is not None and tuple(goal) != cfg.goal:
            raise InputError(
                "goal",
                f"table {cfg.name!r} is a workspace table: its goal is fixed at "
                f"({cfg.goal[0]:g}, {cfg.goal[1]:g}); omit goal",
            )
        return start, None
    if goal is None:
        raise InputError("goal", f"table {cfg.name!r} is a relative table: give the goal")
    for name, value in zip(("x", "y"), goal, strict=True):
        if not math.isfinite(value):
            raise InputError("goal", f"goal {name} must be a finite number, got {value!r}")
    for name, value in zip(STATE_AXES, start, strict=True):
        check_finite(name, value)
    cfg.check_stage(stage)
    x, y, psi, phi = start
    return (x, y, math.remainder(psi, 2 * math.pi), phi), goal


def plan(
    table: Table,
    start: State,
    goal: Goal | None = None,
    mode: str = "closed_loop",
    improve: bool = True,
    refine: bool = True,
) -> Path:
    """The path from ``start`` in ``mode``: on a relative table to ``goal``, both in world
    coordinates, with the answer's states, start and goal in world coordinates; on a workspace
    table to its fixed goal (``goal`` omitted or equal to it). A closed loop is the feedback
    rule's path polished (``solver.plan.strategy``: its restarts stand in for rollouts; in a
    room, where they are off, rollouts run only as a rescue, ``refined``) if ``refine``, else
    the rule's path improved by rollouts if ``improve``. ``InputError`` on bad input, a start
    beyond a relative table's range included."""
    start, world_goal = checked(table, start, goal, 0)
    refine = refine and mode == "closed_loop"
    if world_goal is None:
        if not refine:
            return rollout(table, start, mode, improve=improve)
        return refined(table, start, None)[1]
    if refine:
        a, path = refined(table, start, world_goal)
    else:
        a, paths = rotation_candidates(table, start, world_goal)
        path = paths[0]
    if mode != "closed_loop":
        path = rollout(table, to_table_frame(start, world_goal, a), mode)
    world = [
        to_world(s, world_goal, a) for s in zip(path.x, path.y, path.psi, path.phi, strict=True)
    ]
    return replace(
        path,
        start=dict(zip(STATE_AXES, start, strict=True)),
        goal={"x": world_goal[0], "y": world_goal[1]},
        x=[s[0] for s in world],
        y=[s[1] for s in world],
        psi=[s[2] for s in world],
        phi=[s[3] for s in world],
    )
