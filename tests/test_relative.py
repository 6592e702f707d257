"""Goal-relative tables (docs/algorithm.md, "Any start, any goal"): config, frames, plans,
service."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from references.backup import reference_step
from references.optimum import optimum, replay
from solver.dp.build import build_table
from solver.dp.table import Table
from solver.model.errors import ConfigError, InputError
from solver.model.parse import parse_config
from solver.plan.controller import control_toward
from solver.plan.policy import control_at, reoptimised
from solver.plan.relative import (
    plan,
    rotation,
    rotation_candidates,
    rotations,
    to_table_frame,
    to_world,
)
from solver.plan.rollout import rollout
from solver.plan.strategy import polished
from tests.conftest import RELATIVE_TEMPLATE, assert_answers_while_held, coarse_relative_config

GOAL = (-0.87, -1.14)
START = (-0.9, -0.7, 3.0, 0.05)  # 0.44 m from GOAL, heading roughly at it


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> Table:
    cfg = coarse_relative_config("rel")
    return build_table(cfg, tmp_path_factory.mktemp("relative") / "rel.h5")


def _text(**replace: str) -> str:
    fields = dict(mode="exact", horizon_s=4.0, stages=4, range_m=0.5, half=0.6, nx=7, ny=6)
    text = RELATIVE_TEMPLATE.format(
        **fields, npsi=6, nphi=4, ntd=5, npd=4, solver="", dynamics="euler"
    )
    for old, new in replace.items():
        text = text.replace(old, new)
    return text


def test_config_has_its_goal_at_the_origin_and_a_periodic_heading() -> None:
    cfg = parse_config(_text(), "r")
    assert cfg.relative and cfg.goal == (0.0, 0.0) and cfg.range_m == 0.5
    psi = cfg.state_grid[2]
    assert psi.periodic and psi.n == 6 and psi.step == pytest.approx(2 * math.pi / 6)
    assert psi.values()[-1] == pytest.approx(math.pi - 2 * math.pi / 6)
    assert cfg.rotations == 2  # the default: two frames


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("[task]\n", "[task]\ngoal = [1.0, 1.0]\n", "task.goal: a relative table serves any goal"),
        ("[bounds]\n", "[bounds]\nx_m = [0.0, 1.0]\n", "bounds.x_m: a relative table has no"),
        (
            "x = [-0.6, 0.6,",
            "x = [-0.4, 0.6,",
            "grid.x: grid [-0.4, 0.6] must cover bounds.range_m",
        ),
        ("psi = [-3.141592653589793,", "psi = [-3.0,", "grid.psi: a periodic heading's grid"),
        ("range_m = 0.5\n", "", "bounds.range_m: missing"),
        ("[solver]\n", "[solver]\nrotations = 7\n", "solver.rotations: at most one per heading"),
    ],
)
def test_config_errors_name_the_key(old: str, new: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_config(_text(**{old: new}), "r")


def test_frames_invert_and_preserve_the_distance() -> None:
    for a in (0.0, 1.0, -2.5, math.pi):
        there = to_table_frame(START, GOAL, a)
        assert math.hypot(there[0], there[1]) == pytest.approx(math.dist(START[:2], GOAL))
        assert to_world(there, GOAL, a) == pytest.approx(START)


def test_plan_obeys_the_model_in_world_coordinates_and_reaches_the_goal(table: Table) -> None:
    path = plan(table, START, GOAL)
    assert path.reached and path.admissible and path.feasible
    assert path.start == dict(zip(["x", "y", "psi", "phi"], START, strict=True))
    assert path.goal == {"x": GOAL[0], "y": GOAL[1]}
    state = START
    for k, u in enumerate(zip(path.theta_dot, path.phi_dot, strict=True)):
        state = reference_step(table.cfg, *state, *u)
        assert state == pytest.approx(
            (path.x[k + 1], path.y[k + 1], path.psi[k + 1], path.phi[k + 1])
        )
    assert math.dist(state[:2], GOAL) == pytest.approx(path.terminal_error, abs=1e-12)
    assert path.terminal_error <= 1e-9  # the exact last stage


def test_moving_and_turning_the_world_moves_and_turns_the_plan(table: Table) -> None:
    """The model is invariant under translation and rotation (module docstring of
    ``solver.plan.relative``): the same pair moved and turned gets the same controls and cost."""
    base = plan(table, START, GOAL)
    b, shift = 0.9, (2.0, -1.0)
    c, s = math.cos(b), math.sin(b)

    def move(x: float, y: float) -> tuple[float, float]:
        return c * x - s * y + shift[0], s * x + c * y + shift[1]

    moved = plan(table, (*move(*START[:2]), START[2] + b, START[3]), move(*GOAL))
    assert moved.cost == pytest.approx(base.cost, rel=1e-9)
    assert moved.theta_dot == pytest.approx(base.theta_dot, abs=1e-9)
    assert moved.phi_dot == pytest.approx(base.phi_dot, abs=1e-9)
    for k in range(len(base.x)):
        assert (moved.x[k], moved.y[k]) == pytest.approx(move(base.x[k], base.y[k]), abs=1e-9)


def test_the_chosen_rotation_is_the_cheapest_reaching_candidate(table: Table) -> None:
    a, best = rotation(table, START, GOAL)
    costs = []
    for candidate in rotations(table, START):
        path = rollout(table, to_table_frame(START, GOAL, candidate))
        if path.reached and path.admissible:
            costs.append(path.cost)
    assert len(costs) >= 2 and best.cost == min(costs)
    assert a in rotations(table, START)


def test_frames_a_quarter_turn_apart_give_the_same_plan(table: Table) -> None:
    """On a square grid centred on the goal with a whole number of heading steps per quarter
    turn, a quarter turn maps the grid onto itself: the plans of two frames a quarter turn
    apart are the same (so the candidate frames are spread over a quarter turn, distinct)."""
    g = table.grid
    assert g.nx == g.ny and g.npsi % 4 == 0
    a = rotations(table, START)[0]
    plans = [
        rollout(table, to_table_frame(START, GOAL, a + q * math.pi / 2), improve=False)
        for q in range(4)
    ]
    for other in plans[1:]:
        assert other.theta_dot == pytest.approx(plans[0].theta_dot, abs=1e-9)
        assert other.cost == pytest.approx(plans[0].cost, rel=1e-9)
    frames = rotations(table, START)
    assert len(frames) == table.cfg.rotations
    offsets = sorted(math.remainder(f - frames[0], 2 * math.pi) % (2 * math.pi) for f in frames)
    assert offsets[-1] < math.pi / 2  # all within a quarter turn of the first


def test_plans_against_the_optimum_of_the_same_problem(table: Table) -> None:
    """Seeded pairs within range on the coarse test table: the served (polished) plan reaches
    every pair that the cold reference reaches, at its cost (signed gap within 0.1 %); the
    reference solves the goal's frame with no box, from cold guesses only."""
    rng = np.random.default_rng(3)
    reachable, reached, gaps = 0, 0, []
    for _ in range(5):
        goal = tuple(rng.uniform(-2.0, 2.0, 2))
        r, bearing = 0.5 * math.sqrt(rng.uniform()), rng.uniform(-math.pi, math.pi)
        start = (
            goal[0] + r * math.cos(bearing),
            goal[1] + r * math.sin(bearing),
            rng.uniform(-3, 3),
            0.0,
        )
        path = plan(table, start, goal)  # type: ignore[arg-type]
        frame_start = (start[0] - goal[0], start[1] - goal[1], start[2], start[3])
        best = optimum(table.cfg, frame_start, guesses=16)
        reachable += best.feasible
        if best.feasible and path.good:
            reached += 1
            gaps.append(path.cost / best.cost - 1)
    assert reachable >= 4 and reached == reachable
    assert max(gaps) < 1e-3, gaps  # a negative gap: the reference missed the optimum


def test_request_errors_name_the_field(table: Table) -> None:
    far = (GOAL[0] + 0.7, GOAL[1], 0.0, 0.0)
    with pytest.raises(InputError, match="0.7 m from the goal, beyond the table's range of 0.6 m"):
        plan(table, far, GOAL)
    with pytest.raises(InputError, match="relative table: give the goal") as missing:
        plan(table, START)
    assert missing.value.field == "goal"
    with pytest.raises(InputError, match="goal x must be a finite number"):
        control_toward(table, START, 0, "reoptimised", (math.nan, 0.0))
    with pytest.raises(InputError, match="stage=10 is out of range"):
        control_toward(table, START, 10, "reoptimised", GOAL)


def test_a_state_under_way_may_lie_beyond_the_range(table: Table) -> None:
    """The range bounds a start (within the recovery margin past it, brought back); later a
    path may swing wider, within the grid's extent."""
    wide = (GOAL[0] + 0.65, GOAL[1], 0.3, 0.0)  # range 0.6 m, margin 0.05 m, extent +-0.8 m
    start = control_toward(table, wide, 0, "reoptimised", GOAL)
    assert not start.feasible and [e.bound for e in start.excursions] == ["range 0.6 m"]
    with pytest.raises(InputError, match="beyond the table's range of 0.6 m and the recovery"):
        control_toward(table, (GOAL[0] + 0.7, *wide[1:]), 0, "reoptimised", GOAL)
    c = control_toward(table, wide, 2, "reoptimised", GOAL)
    assert c.stage == 2 and math.isfinite(c.theta_dot)
    _, path = rotation(table, wide, GOAL, 2)
    assert len(path.theta_dot) == table.cfg.stages - 2
    with pytest.raises(InputError, match="outside the admissible range"):
        control_toward(table, (GOAL[0] + 1.2, GOAL[1] + 1.2, 0.0, 0.0), 2, "nearest", GOAL)


def test_a_rescued_plan_gives_its_first_control(table: Table) -> None:
    """No frame's feedback rule reaches from here; the plan is rescued at stage 0, and the
    control toward the goal is the rescued plan's, not the rule's."""
    start = (-0.5, -0.87, 2.77, -0.43)
    path = plan(table, start, GOAL, refine=False)
    assert path.reached and path.admissible and path.deviates_at == 0
    c = control_toward(table, start, 0, "reoptimised", GOAL)
    assert (c.theta_dot, c.phi_dot) == (path.theta_dot[0], path.phi_dot[0])
    assert c.feasible and c.cost_to_go == path.cost
    a, _ = rotation(table, start, GOAL)
    rule = control_at(table, to_table_frame(start, GOAL, a), 0, "reoptimised")
    assert (rule.theta_dot, rule.phi_dot) != (c.theta_dot, c.phi_dot)


def test_rollout_candidates_improve_plans_dearer_than_the_estimate(table: Table) -> None:
    """With ``rollout_candidates``, a plan the feedback rule completes at a higher cost than the
    table's estimate at its start is replaced by a cheaper rollout where one exists: never
    dearer, the same up to where it deviates; a plan within the estimate is left alone."""
    improving = dataclasses.replace(table, cfg=dataclasses.replace(table.cfg, rollout_candidates=4))
    rng = np.random.default_rng(3)
    cheaper = 0
    for _ in range(12):
        r, bearing = 0.55 * math.sqrt(rng.uniform()), rng.uniform(-math.pi, math.pi)
        start = (r * math.cos(bearing), r * math.sin(bearing), rng.uniform(-3, 3), 0.0)
        rule = rollout(improving, start, improve=False)
        path = rollout(improving, start)
        if not (rule.reached and rule.admissible):
            continue
        assert path.reached and path.admissible and path.cost <= rule.cost
        if rule.cost <= reoptimised(improving, 0, start).cost:
            assert path == rule
        if path.deviates_at is not None:
            k = path.deviates_at
            assert path.theta_dot[:k] == rule.theta_dot[:k] and path.phi_dot[:k] == rule.phi_dot[:k]
            cheaper += path.cost < rule.cost
        else:
            assert path == rule
    assert cheaper >= 3


# ----------------------------------------------------------------------------- service


@pytest.fixture(scope="module")
def client(table: Table, tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    directory: Path = tmp_path_factory.mktemp("served_relative")
    assert table.path is not None
    (directory / "rel.h5").write_bytes(table.path.read_bytes())
    settings = Settings(tables_dir=directory, max_relative_batch=3, reload_interval_s=0)
    with TestClient(create_app(settings)) as client:
        yield client


def test_service_plans_from_world_start_to_world_goal(client: TestClient, table: Table) -> None:
    meta = client.get("/v1/tables/rel").json()
    assert meta["kind"] == "relative" and meta["range_m"] == 0.6
    assert meta["state_grid"]["psi"]["periodic"] is True
    body = {
        "start": dict(zip(["x", "y", "psi", "phi"], START, strict=True)),
        "goal": {"x": GOAL[0], "y": GOAL[1]},
    }
    answer = client.post("/v1/tables/rel/path", json=body)
    assert answer.status_code == 200
    path, direct = answer.json(), plan(table, START, GOAL)
    assert path["x"] == pytest.approx(direct.x) and path["y"] == pytest.approx(direct.y)
    assert path["reached"] is True and path["goal"] == {"x": GOAL[0], "y": GOAL[1]}
    assert (path["x"][-1], path["y"][-1]) == pytest.approx(GOAL, abs=1e-9)


def test_service_controls_toward_a_goal(client: TestClient, table: Table) -> None:
    x, y, psi, phi = START
    query = f"x={x}&y={y}&psi={psi}&phi={phi}&stage=0&goal_x={GOAL[0]}&goal_y={GOAL[1]}"
    got = client.get(f"/v1/tables/rel/control?{query}").json()
    direct = control_toward(table, START, 0, "reoptimised", GOAL)
    assert got["theta_dot"] == pytest.approx(direct.theta_dot)
    assert got["phi_dot"] == pytest.approx(direct.phi_dot)
    # the first control of the table's plan from here
    assert got["theta_dot"] == pytest.approx(plan(table, START, GOAL, refine=False).theta_dot[0])
    batch = {"states": [list(START)] * 2, "goal": {"x": GOAL[0], "y": GOAL[1]}}
    columns = client.post("/v1/tables/rel/controls", json=batch).json()
    assert columns["theta_dot"] == pytest.approx([direct.theta_dot] * 2)


def test_service_errors_for_relative_requests(client: TestClient) -> None:
    start = {"x": GOAL[0] + 0.7, "y": GOAL[1], "psi": 0.0, "phi": 0.0}
    far = client.post(
        "/v1/tables/rel/path", json={"start": start, "goal": {"x": GOAL[0], "y": GOAL[1]}}
    )
    assert far.status_code == 422
    assert far.json()["detail"][0]["loc"] == ["body", "start", "x"]
    assert "beyond the table's range of 0.6 m" in far.json()["detail"][0]["msg"]
    no_goal = client.post("/v1/tables/rel/path", json={"start": start})
    assert no_goal.status_code == 422 and no_goal.json()["detail"][0]["loc"] == ["body", "goal"]
    half = client.get("/v1/tables/rel/control?x=0&y=0&psi=0&phi=0&goal_x=1")
    assert half.status_code == 422 and half.json()["detail"][0]["loc"] == ["query", "goal_y"]
    no_goal_query = client.get("/v1/tables/rel/control?x=0&y=0&psi=0&phi=0")
    assert no_goal_query.status_code == 422
    assert no_goal_query.json()["detail"][0]["loc"] == ["query", "goal_x"]
    too_many = {"states": [list(START)] * 4, "goal": {"x": GOAL[0], "y": GOAL[1]}}
    big = client.post("/v1/tables/rel/controls", json=too_many)
    assert big.status_code == 413 and "batch limit of 3" in big.json()["detail"][0]["msg"]


_GOAL = {"x": GOAL[0], "y": GOAL[1]}
_START = dict(zip(["x", "y", "psi", "phi"], START, strict=True))


@pytest.mark.parametrize(
    ("target", "method", "url", "body"),
    [
        (
            "app.routes.controls.control_toward",
            "GET",
            "/v1/tables/rel/control?x=0&y=0&psi=0&phi=0&goal_x=0&goal_y=0",
            None,
        ),
        ("app.routes.paths.plan", "POST", "/v1/tables/rel/path", {"start": _START, "goal": _GOAL}),
        (
            "app.routes.controls.control_batch",
            "POST",
            "/v1/tables/rel/controls",
            {"states": [list(START)], "goal": _GOAL},
        ),
    ],
)
def test_planning_runs_off_the_event_loop(
    client: TestClient,
    monkeypatch: pytest.MonkeyPatch,
    target: str,
    method: str,
    url: str,
    body: dict | None,  # type: ignore[type-arg]
) -> None:
    """While a request plans (held here until released), the service answers others."""
    assert_answers_while_held(client, monkeypatch, target, method, url, body)


@pytest.mark.parametrize("method", ["reoptimised", "refined"])
def test_following_the_controls_does_as_well_as_the_plan(table: Table, method: str) -> None:
    """A client that asks for the control at every stage re-plans each time (README): it
    reaches the goal, at the polished plan's cost (``refined``: the optimum, whatever stage it
    is asked at) or near the table's plan from the start (``reoptimised``: each stage's plan is
    chosen among the frames of that stage's state, so the plan from the start is not
    necessarily among them; 1.7 % dearer here)."""
    planned = plan(table, START, GOAL, refine=method == "refined")
    state, cost = START, 0.0
    for k in range(table.cfg.stages):
        c = control_toward(table, state, k, method, GOAL)
        state = reference_step(table.cfg, *state, c.theta_dot, c.phi_dot)
        cost += table.cfg.dt_s * (c.theta_dot**2 + table.cfg.phi_dot_weight * c.phi_dot**2)
    assert math.dist(state[:2], GOAL) <= table.cfg.goal_tolerance_m
    if method == "refined":
        assert planned.refined and cost == pytest.approx(planned.cost, rel=1e-6)
    else:
        assert cost <= 1.05 * planned.cost


@pytest.mark.parametrize("psi", [-1e19, 1e300, 4e15])
def test_any_finite_heading_is_wrapped_before_any_index(client: TestClient, psi: float) -> None:
    """The heading is periodic on a relative table: a huge one is planned and controlled
    exactly as its value in [-pi, pi], before any node index is computed from it."""
    wrapped = math.remainder(psi, 2 * math.pi)
    for mode in ("grid", "closed_loop"):
        answers = [
            client.post(
                "/v1/tables/rel/path",
                json={"start": {**_START, "psi": heading}, "goal": _GOAL, "mode": mode},
            )
            for heading in (psi, wrapped)
        ]
        assert [a.status_code for a in answers] == [200, 200]
        assert answers[0].json()["theta_dot"] == answers[1].json()["theta_dot"]
        assert answers[0].json()["psi"][1:] == answers[1].json()["psi"][1:]
    for method in ("nearest", "reoptimised"):
        query = {"x": START[0], "y": START[1], "phi": START[3], "goal_x": GOAL[0]}
        query |= {"goal_y": GOAL[1], "method": method, "stage": 2}
        controls = [
            client.get("/v1/tables/rel/control", params={**query, "psi": repr(heading)})
            for heading in (psi, wrapped)
        ]
        assert [c.status_code for c in controls] == [200, 200]
        assert controls[0].json()["theta_dot"] == controls[1].json()["theta_dot"]


def test_a_polish_never_answers_worse_than_the_tables_path(table: Table) -> None:
    """Where no polish of the rule's paths passes and none of them reaches, but the table's own
    answer (rescued by rollouts) does, the served path is that answer polished: refined,
    reaching the goal on the reference's own model with every bound held, no dearer than the
    rescued path it polished (the rescue's first path that reaches, ``reach_only``), whose cost
    it reports as ``table_cost``."""
    start, goal = (0.261, -0.26, 1.652, -0.035), (0.0, 0.0)
    rule = polished(table, rotation_candidates(table, start, goal, improve=False)[1])
    assert not rule.refined and not rule.good  # the case at hand
    rescued = rotation_candidates(table, start, goal, reach_only=True)[1][0]
    served = plan(table, start, goal)
    assert rescued.good and served.refined and served.good and served.feasible
    assert served.cost <= rescued.cost and served.table_cost == rescued.cost
    assert rescued.cost > plan(table, start, goal, refine=False).cost  # the rescue went on there
    goal_frame = (start[0] - goal[0], start[1] - goal[1], start[2], start[3])
    error, over = replay(table.cfg, goal_frame, np.column_stack([served.theta_dot, served.phi_dot]))
    assert error <= 1e-3 and over == 0.0
