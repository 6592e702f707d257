"""The control endpoint as a controller (solver.plan.controller, docs/http-api.md): asking at every
stage follows the plan, a state a little outside the region is brought back, and every answer
keeps the pendulum's bound at the next state."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from solver.dp.build import build_table
from solver.dp.table import Table, open_table
from solver.model.dynamics import step
from solver.model.errors import InputError
from solver.plan.controller import control_toward
from solver.plan.memory import plans_of
from solver.plan.policy import control_at
from solver.plan.recovery import recovery, scored
from solver.plan.relative import plan
from tests.conftest import coarse_relative_config, dop853_stage, room_config

GOAL = (0.4, -0.2)


@pytest.fixture(scope="module")
def relative_zoh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = coarse_relative_config("relative_zoh", dynamics="zoh")
    return build_table(cfg, tmp_path_factory.mktemp("tables") / "relative_zoh.h5").path  # type: ignore[return-value]


@pytest.fixture(scope="module")
def small_room(tmp_path_factory: pytest.TempPathFactory) -> Table:
    cfg = room_config("room_controller", stages=6, horizon_s=9.0, nx=25, ny=17, npsi=16, nphi=5)
    return build_table(cfg, tmp_path_factory.mktemp("tables") / "room_controller.h5")


def _held(table: Table, state: np.ndarray, td: float, pd: float) -> np.ndarray:
    """One stage of eq. 2 with the control held, by DOP853 (apart from solver.model.dynamics)."""
    return dop853_stage(table.cfg, state, td, pd)[-1]  # type: ignore[no-any-return]


def test_asking_at_every_stage_follows_the_plan(relative_zoh: Path) -> None:
    """A robot on eq. 2 (an independent integrator) that asks ``refined`` at every stage from
    a start applies the start's polished plan: the same controls, cost and landing; the plan is
    made once (the memory holds one plan), each later answer read from it."""
    followed = 0
    rng = np.random.default_rng(3)
    for _ in range(12):
        r, bearing = 0.55 * math.sqrt(rng.uniform()), rng.uniform(-math.pi, math.pi)
        start = (
            GOAL[0] + r * math.cos(bearing), GOAL[1] + r * math.sin(bearing),
            rng.uniform(-math.pi, math.pi), rng.uniform(-0.45, 0.45),
        )  # fmt: skip
        table = open_table(relative_zoh)  # a fresh process's memory: no plans yet
        path = plan(table, start, GOAL)
        if not path.feasible:
            continue
        state, controls = np.array(start), []
        for k in range(table.cfg.stages):
            c = control_toward(table, tuple(map(float, state)), k, "refined", GOAL)
            assert c.feasible and not c.excursions
            controls.append((c.theta_dot, c.phi_dot))
            state = _held(table, state, c.theta_dot, c.phi_dot)
        applied = np.array(controls)
        planned = np.column_stack([path.theta_dot, path.phi_dot])
        assert applied == pytest.approx(planned, abs=1e-6)
        assert math.hypot(state[0] - GOAL[0], state[1] - GOAL[1]) < 1e-6
        assert len(plans_of(table).candidates(0, GOAL)) == 1
        followed += 1
    assert followed >= 6


def test_a_state_past_the_pendulum_bound_is_brought_back(relative_zoh: Path) -> None:
    """phi 0.03 rad past its bound, within the margin: feasible false, the excursion named with
    its size, and a control whose next state is back within the bound; past the margin a 422's
    error naming it."""
    table = open_table(relative_zoh)
    hi = table.cfg.state_bounds[3].hi
    state = (GOAL[0] + 0.3, GOAL[1] + 0.1, 2.0, hi + 0.03)
    for method in ("refined", "reoptimised", "nearest"):
        c = control_toward(table, state, 2, method, GOAL)
        assert not c.feasible
        assert [e.field for e in c.excursions] == ["phi"]
        assert c.excursions[0].excess == pytest.approx(0.03, abs=1e-5)
        after = step(*state, c.theta_dot, c.phi_dot, table.problem)
        assert after[3] <= hi
    with pytest.raises(InputError, match="recovery margin"):
        control_toward(table, (*state[:3], hi + 0.06), 2, "refined", GOAL)


def test_a_start_past_the_range_is_brought_back(relative_zoh: Path) -> None:
    """A relative table's start 1 cm beyond its range (sensor noise at the range's edge), within
    the margin: feasible false, the range named with its excess, and a control whose next
    state is within the range; past the margin a 422's error naming it."""
    table = open_table(relative_zoh)
    reach = table.cfg.range_m
    assert reach is not None
    state = (GOAL[0] + reach + 0.01, GOAL[1], math.pi / 2, 0.0)  # heading toward the goal
    for method in ("refined", "reoptimised", "nearest"):
        c = control_toward(table, state, 0, method, GOAL)
        assert not c.feasible
        assert [e.bound for e in c.excursions] == [f"range {reach:g} m"]
        assert c.excursions[0].excess == pytest.approx(0.01, abs=1e-9)
        x1, y1, _, _ = step(*state, c.theta_dot, c.phi_dot, table.problem)
        assert math.hypot(x1 - GOAL[0], y1 - GOAL[1]) <= reach
    with pytest.raises(InputError, match="recovery margin"):
        control_toward(table, (GOAL[0] + reach + 0.06, *state[1:]), 0, "refined", GOAL)


def test_a_state_in_a_clearance_zone_is_brought_out(small_room: Table) -> None:
    """Inside the pillar's clearance zone (not its outline) and past the box: feasible false,
    the excursions named, and the control's next state clear of the pillar and in the box
    (distances computed here from the config's outline); inside the outline an error."""
    cfg = small_room.cfg
    room = cfg.room
    assert room is not None
    pillar = next(o for o in room.obstacles if o.name == "pillar")
    cx, cy, r, _ = pillar.numbers
    state = (cx - r - 0.06, cy, 0.3, 0.0)  # 4 cm inside the clearance of 0.1 m
    for stage in (0, 2):
        c = control_toward(small_room, state, stage, "refined")
        assert not c.feasible
        assert [e.bound for e in c.excursions] == ["clearance of 'pillar'"]
        assert c.excursions[0].excess == pytest.approx(0.04, abs=1e-5)
        x1, y1, _, _ = step(*state, c.theta_dot, c.phi_dot, small_room.problem)
        assert math.hypot(x1 - cx, y1 - cy) - r >= room.clearance_m - 1e-6
    box = cfg.state_bounds[0]
    past = (box.hi + 0.02, 0.8, math.pi, 0.0)
    c = control_toward(small_room, past, 1, "refined")
    assert not c.feasible and [e.field for e in c.excursions] == ["x"]
    assert step(*past, c.theta_dot, c.phi_dot, small_room.problem)[0] <= box.hi
    with pytest.raises(InputError, match="outline of obstacle 'pillar'"):
        control_toward(small_room, (cx - r + 0.01, cy, 0.0, 0.0), 1, "refined")


def test_every_answer_keeps_the_pendulum_bound(small_exact_table: Table) -> None:
    """Between the pendulum's last two nodes, the nearest node's stored control can carry phi
    past its bound; the answer's phi_dot is limited to land on it (phi' = phi + dt*phi_dot)."""
    cfg = small_exact_table.cfg
    hi, dt = cfg.state_bounds[3].hi, cfg.dt_s
    below = hi - small_exact_table.grid.hphi + 0.06  # the node below the bound is the nearest
    found = 0
    rng = np.random.default_rng(0)
    for _ in range(300):
        state = (rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(-1, 1), below)
        stored = control_at(small_exact_table, state, 3, "nearest")
        c = control_toward(small_exact_table, state, 3, "nearest")
        assert state[3] + dt * c.phi_dot <= hi + 1e-12
        if state[3] + dt * stored.phi_dot > hi:
            assert c.phi_dot == pytest.approx((hi - state[3]) / dt)
            found += 1
        else:
            assert c.phi_dot == pytest.approx(stored.phi_dot, abs=1e-7)  # (float32 stored)
    assert found >= 3


def test_an_unreachable_states_answer_keeps_the_region_where_a_control_can(
    small_room: Table,
) -> None:
    """At admissible states from which the goal cannot be reached in time (seeded, late
    stages), the answer says so, and its next state keeps the box, the pendulum's bound and the
    clearance wherever the recovery search finds a control that does: a least-violating plan
    may trade a bound for the goal's distance, the robot's next answer would then be refused."""
    cfg = small_room.cfg
    rng = np.random.default_rng(3)
    (bx, by, _, bphi) = cfg.state_bounds
    unreachable = 0
    for _ in range(400):
        stage = int(rng.integers(cfg.stages - 3, cfg.stages - 1))
        state = (rng.uniform(bx.lo, bx.hi), rng.uniform(by.lo, by.hi),
                 rng.uniform(-math.pi, math.pi), rng.uniform(bphi.lo, bphi.hi))  # fmt: skip
        try:
            if cfg.check_state(state, stage, recover=True):
                continue
        except InputError:
            continue
        if control_at(small_room, state, stage, "nearest").feasible:
            continue
        c = control_toward(small_room, state, stage, "refined")
        if c.feasible:
            continue
        unreachable += 1
        kept = recovery(small_room.view, stage, *state)[2] <= 0.0
        v, _, _ = scored(small_room.view, stage, *state, c.theta_dot, c.phi_dot)
        assert not kept or v <= 0.0, (stage, state, c)
        if unreachable == 40:
            break
    assert unreachable >= 20
