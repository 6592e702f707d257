"""Rooms (docs/algorithm.md, "Rooms"): the segment distances against dense sampling, the two
clearance implementations against each other, the room's config and its errors, and paths
that would cut a corner between stage points refused."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import pytest

import references.optimum
from references.backup import _point_to_segments, reference_clearance
from references.optimum import _trajectory, initial_guesses, local_optimum, optimum
from solver.dp.build import build_table
from solver.dp.table import Table
from solver.model.config import Config
from solver.model.dynamics import Problem, clearance_violation, problem_of, step
from solver.model.errors import ConfigError, InputError
from solver.model.parse import parse_config
from solver.model.room import (
    obstacle_depth,
    point_segment_distance,
    segment_rectangle_distance,
)
from solver.nlp.shooting import derivatives
from solver.plan.rollout import Path as Plan
from solver.plan.rollout import rollout, simulated
from tests.conftest import room_config, room_text, uvicorn_serving

SAMPLES = 20001  # points per segment: a sampled distance is within length / 20000 of the truth


def _sampled(ax: float, ay: float, bx: float, by: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, 1.0, SAMPLES)
    return ax + t * (bx - ax), ay + t * (by - ay)


def _random_segment(rng: np.random.Generator) -> tuple[float, float, float, float]:
    ax, ay = rng.uniform(-0.3, 1.3, 2)
    length = rng.choice([0.0, rng.uniform(0.0, 0.05), rng.uniform(0.0, 1.5)])
    angle = rng.uniform(-math.pi, math.pi)
    return ax, ay, ax + length * math.cos(angle), ay + length * math.sin(angle)


def test_segment_distances_match_dense_sampling() -> None:
    rng = np.random.default_rng(7)
    meeting = 0
    for _ in range(400):
        ax, ay, bx, by = _random_segment(rng)
        px, py = _sampled(ax, ay, bx, by)
        tolerance = math.hypot(bx - ax, by - ay) / (SAMPLES - 1) + 1e-12
        cx, cy = rng.uniform(0.0, 1.0, 2)
        sampled = np.hypot(px - cx, py - cy).min()
        exact = point_segment_distance(cx, cy, ax, ay, bx, by)
        assert exact <= sampled + 1e-12 and sampled - exact <= tolerance
        x0, y0 = rng.uniform(0.0, 1.0, 2)
        x1, y1 = x0 + rng.uniform(0.01, 0.6), y0 + rng.uniform(0.01, 0.6)
        outside = np.hypot(
            np.maximum.reduce([x0 - px, 0 * px, px - x1]),
            np.maximum.reduce([y0 - py, 0 * py, py - y1]),
        )
        sampled = outside.min()
        exact = segment_rectangle_distance(ax, ay, bx, by, x0, y0, x1, y1)
        meeting += exact == 0.0
        assert exact <= sampled + 1e-12 and sampled - exact <= tolerance
    assert meeting >= 20  # segments that cross the rectangle are among the cases


def test_obstacle_depth_is_clearance_less_outline_distance() -> None:
    """Outside a disc its depth is the clearance less the distance to the outline; a segment
    through the rectangle has the whole clearance as its depth."""
    disc = np.array([0.0, 1.0, 1.0, 0.25, 0.0])
    assert obstacle_depth(disc, 0.1, 1.0, 1.5, 2.0, 1.5) == pytest.approx(0.1 - 0.25)
    rectangle = np.array([1.0, 0.0, 0.0, 1.0, 1.0])
    assert obstacle_depth(rectangle, 0.1, -1.0, 0.5, 2.0, 0.5) == 0.1
    assert obstacle_depth(rectangle, 0.1, 1.05, 1.05, 1.05, 1.05) == pytest.approx(
        0.1 - math.hypot(0.05, 0.05)
    )


def test_clearance_violation_equals_the_independent_reference() -> None:
    """``solver.model.dynamics.clearance_violation`` (numba: Liang-Barsky and corner distances) and
    ``references.backup.reference_clearance`` (NumPy: edge-by-edge segment distances) agree
    on random segments over the small room, near its obstacles and far from them."""
    cfg = room_config()
    p = problem_of(cfg)
    rng = np.random.default_rng(3)
    a = rng.uniform([0.1, 0.1], [1.3, 0.9], (3000, 2))
    b = a + rng.normal(0.0, 0.3, (3000, 2))
    ours = np.array([clearance_violation(*s, *e, p) for s, e in zip(a, b, strict=True)])
    theirs = reference_clearance(cfg, a[:, 0], a[:, 1], b[:, 0], b[:, 1])
    assert np.array_equal(np.isinf(ours), np.isinf(theirs))
    finite = np.isfinite(ours)
    assert np.allclose(ours[finite], theirs[finite], rtol=0, atol=1e-12)
    assert (ours > 0).sum() >= 300 and (ours[finite] <= 0).sum() >= 200 and (~finite).sum() > 0


def test_room_config_derives_the_box_and_names_the_obstacles() -> None:
    cfg = room_config()
    assert cfg.room is not None and cfg.periodic_heading
    assert [(b.lo, b.hi) for b in cfg.state_bounds[:2]] == [
        pytest.approx((0.1, 1.3)),
        pytest.approx((0.1, 0.9)),
    ]
    assert [o.name for o in cfg.room.obstacles] == ["pillar", "cabinet"]
    with pytest.raises(InputError, match="within 0.1 m of obstacle 'pillar'"):
        cfg.check_state((0.55, 0.33, 0.0, 0.0))
    with pytest.raises(InputError, match="x=1.35 is outside"):
        cfg.check_state((1.35, 0.8, 0.0, 0.0))
    cfg.check_state((0.2, 0.8, 7.0, 0.0))  # any heading: it is periodic


def _room_text(**changes: str) -> str:
    text = room_text()
    for old, new in changes.items():
        assert old in text
        text = text.replace(old, new)
    return text


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("clearance_m = 0.1", "clearance_m = -0.1", "room.clearance_m: must be > 0"),
        ("clearance_m = 0.1", "clearance_m = 0", "room.clearance_m: must be > 0"),
        ("goal = [1.2, 0.35]", "goal = [0.6, 0.5]", r"room.discs\[0\]: obstacle 'pillar' covers"),
        ("y_m = [0.0, 0.45]", "y_m = [0.0, 0.45]\nheight = 1", "unknown key room.rectangles"),
        ("radius_m = 0.12", "radius_m = 0", r"room.discs\[0\].radius_m: must be > 0"),
        ('psi_rad = "periodic"', 'psi_rad = "periodic"\nx_m = [0, 1]', "bounds.x_m: a room's box"),
        ("psi = [-3.14", "psi = [-3.0", "grid.psi: a periodic heading's grid"),
        ("x_m = [0.0, 1.4]", "x_m = [0.0, 0.2]", "room.x_m: the room is 0.2 m wide"),
        ("radius_m = 0.12", "radius_m = 3.0", "covers the goal"),
    ],
)
def test_room_config_errors_name_their_key(old: str, new: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config(_room_text(**{old: new}), name="room")


def test_a_grid_with_no_free_node_is_refused() -> None:
    text = _room_text(
        **{"x = [0.1, 1.3, 13]": "x = [0.5, 0.6, 2]", "y = [0.1, 0.9, 9]": "y = [0.45, 0.55, 2]"}
    )
    with pytest.raises(ConfigError, match="grid: no node of the x-y grid is clear"):
        parse_config(text, name="room")


@pytest.fixture(scope="module")
def room_table(tmp_path_factory: pytest.TempPathFactory) -> Table:
    cfg = room_config(
        "room_small", stages=6, horizon_s=9.0, nx=25, ny=17, npsi=16, nphi=5, ntd=9, npd=9
    )
    return build_table(cfg, tmp_path_factory.mktemp("tables") / "room_small.h5")


def _segments_clear(table: Table, path: Plan | SimpleNamespace) -> bool:
    """Every stage's segment clear of every obstacle by dense sampling (an independent check)."""
    room = table.cfg.room
    assert room is not None
    points = list(zip(path.x, path.y, strict=True))
    for (ax, ay), (bx, by) in zip(points, points[1:], strict=False):
        px, py = _sampled(ax, ay, bx, by)
        for o in room.obstacles:
            if o.shape == "disc":
                cx, cy, r, _ = o.numbers
                if (np.hypot(px - cx, py - cy) - r).min() < room.clearance_m - 1e-6:
                    return False
            else:
                x0, y0, x1, y1 = o.numbers
                d = np.hypot(np.maximum.reduce([x0 - px, 0 * px, px - x1]),
                             np.maximum.reduce([y0 - py, 0 * py, py - y1]))  # fmt: skip
                if d.min() < room.clearance_m - 1e-6:
                    return False
    return True


def test_closed_loop_paths_keep_their_segments_clear(room_table: Table) -> None:
    """From starts spread over the room, every path the table calls reached keeps each
    stage's whole segment clear of the obstacles (dense sampling). (This coarse table calls
    about one start in six reachable.)"""
    rng = np.random.default_rng(11)
    reached = 0
    tried = 0
    while tried < 60:
        start = (
            *rng.uniform([0.1, 0.1], [1.3, 0.9]),
            *rng.uniform([-math.pi, -0.5], [math.pi, 0.5]),
        )
        if room_table.cfg.room.blocking(start[0], start[1]) is not None:  # type: ignore[union-attr]
            continue
        tried += 1
        path = rollout(room_table, start)
        if path.good:
            reached += 1
            assert _segments_clear(room_table, path)
    assert reached >= 8


def test_a_path_cutting_a_corner_between_stage_points_is_refused(room_table: Table) -> None:
    """Two stages whose stage points are clear of the pillar but whose first segment runs
    through it: the re-simulated path is not admissible, whatever its end points."""
    cfg = room_table.cfg
    p = room_table.problem
    start = (0.31, 0.7, -math.pi / 2, 0.0)  # heading +x (psi = -pi/2), the pillar's zone ahead
    controls = [(p.theta_dot_hi, 0.0)] + [(0.0, 0.0)] * (cfg.stages - 1)
    path = simulated(room_table, rollout(room_table, start), controls)
    x1, y1 = path.x[1], path.y[1]
    assert x1 == pytest.approx(0.31 + p.radius_m * p.dt_s * p.theta_dot_hi) and y1 == 0.7
    assert all(cfg.room.blocking(x, y) is None for x, y in zip(path.x, path.y, strict=True))  # type: ignore[union-attr]
    assert not path.admissible and not path.good
    assert not _segments_clear(room_table, path)


def _room_rows(p: Problem, cfg: Config, start: tuple[float, ...], z: np.ndarray) -> np.ndarray:
    """The polish's constraint rows in a room from ``solver.model.dynamics.step`` and the
    reference's distances (``references.backup``): x, y, phi per stage, the last position less the
    goal, then per segment its squared distance to each disc's centre, and for each rectangle the
    squared distance from its end point to the rectangle and from each corner to it."""
    room = cfg.room
    assert room is not None
    states, rows = [start], []
    for k in range(len(z) // 2):
        states.append(step(*states[-1], z[2 * k], z[2 * k + 1], p))
        rows += [states[-1][0], states[-1][1], states[-1][3]]
    rows += [states[-1][0] - p.goal_x_m, states[-1][1] - p.goal_y_m]
    for a, b in zip(states, states[1:], strict=False):
        for o in room.obstacles:
            u, v, w, t = o.numbers
            if o.shape == "disc":
                rows.append(float(_point_to_segments(u, v, a[0], a[1], b[0], b[1])) ** 2)
                continue
            rows.append(max(u - b[0], 0.0, b[0] - w) ** 2 + max(v - b[1], 0.0, b[1] - t) ** 2)
            for cx, cy in ((u, v), (w, v), (u, t), (w, t)):
                rows.append(float(_point_to_segments(cx, cy, a[0], a[1], b[0], b[1])) ** 2)
    return np.array(rows)


def _gradient(
    p: Problem, cfg: Config, start: tuple[float, ...], z: np.ndarray, lam: np.ndarray
) -> np.ndarray:
    """The gradient of J + lam'g by central differences of ``_room_rows``."""
    h = 1e-6
    weights = np.tile([p.dt_s, p.dt_s * p.phi_dot_weight], cfg.stages)
    out = 2.0 * weights * z
    for i in range(z.size):
        e = np.zeros_like(z)
        e[i] = h
        out[i] += (
            lam @ (_room_rows(p, cfg, start, z + e) - _room_rows(p, cfg, start, z - e)) / (2 * h)
        )
    return out


def test_room_derivatives_agree_with_finite_differences(room_table: Table) -> None:
    """In a room the program's gap rows are the reference's squared distances; their Jacobian
    agrees with central differences, and the Lagrangian's Hessian with central differences of
    its gradient, at plans whose segments pass near the obstacles."""
    cfg, p = room_table.cfg, room_table.problem
    n = cfg.stages
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(6):
        start = (0.3, 0.45, rng.uniform(-np.pi, np.pi), 0.1)
        z = np.column_stack([rng.uniform(0.3, 1.5, n), rng.uniform(-0.7, 0.7, n)]).ravel()
        values = _room_rows(p, cfg, start, z)
        gaps = values[3 * n + 2 :]
        lam = rng.normal(size=values.size)
        _, _, g, jacobian, hessian = derivatives(z, np.array(start), lam, p)
        assert g == pytest.approx(values, abs=1e-12)
        h = 1e-6
        for j in range(z.size):
            e = np.zeros_like(z)
            e[j] = h
            column = (_room_rows(p, cfg, start, z + e) - _room_rows(p, cfg, start, z - e)) / (2 * h)
            assert jacobian[:, j] == pytest.approx(column, abs=1e-7)

        for j in range(z.size):
            e = np.zeros_like(z)
            e[j] = 1e-4
            second = (
                _gradient(p, cfg, start, z + e, lam) - _gradient(p, cfg, start, z - e, lam)
            ) / 2e-4
            assert hessian[:, j] == pytest.approx(second, abs=1e-3 * (1 + np.abs(hessian).max()))
        checked += int(np.sum(gaps < 0.3**2))
    assert checked >= 5  # segments within 0.3 m of an obstacle


def test_the_service_serves_a_room(room_table: Table, tmp_path: Path) -> None:
    """A real uvicorn process: the table's description holds the room; a path is polished
    round the obstacles with every segment clear; a start within an obstacle's clearance or
    outside the room is a 422 naming the obstacle or the bound; a control request's state is
    one beyond the recovery margin or inside an obstacle's outline (tests/test_controller.py
    for those within it)."""
    assert room_table.path is not None
    (tmp_path / "room.h5").write_bytes(room_table.path.read_bytes())
    with uvicorn_serving(tmp_path) as url:
        meta = httpx.get(f"{url}/v1/tables/room").json()
        assert meta["room"]["clearance_m"] == 0.1 and meta["room"]["x_m"] == [0.0, 1.4]
        assert [o["name"] for o in meta["room"]["obstacles"]] == ["pillar", "cabinet"]
        assert meta["room"]["obstacles"][1] == {
            "name": "cabinet", "shape": "rectangle", "x_m": [0.85, 1.0], "y_m": [0.0, 0.45]
        }  # fmt: skip
        start = {"x": 0.3, "y": 0.8, "psi": -math.pi / 2, "phi": 0.0}
        response = httpx.post(f"{url}/v1/tables/room/path", json={"start": start}, timeout=60)
        assert response.status_code == 200
        body = response.json()
        assert body["reached"] and body["refined"] and body["feasible"]
        path = SimpleNamespace(x=body["x"], y=body["y"])
        assert _segments_clear(room_table, path)
        inside = {**start, "x": 0.55, "y": 0.3}
        response = httpx.post(f"{url}/v1/tables/room/path", json={"start": inside})
        assert response.status_code == 422
        detail = response.json()["detail"][0]
        assert detail["loc"] == ["body", "start", "x"] and "obstacle 'pillar'" in detail["msg"]
        response = httpx.get(
            f"{url}/v1/tables/room/control", params={**start, "x": 1.33}, timeout=60
        )
        body = response.json()  # within the recovery margin: the control that brings it back
        assert response.status_code == 200 and body["feasible"] is False
        assert [v["field"] for v in body["violations"]] == ["x"]
        assert body["violations"][0]["excess"] == pytest.approx(0.03, abs=1e-5)
        response = httpx.get(f"{url}/v1/tables/room/control", params=start)
        assert response.status_code == 200 and response.json()["violations"] == []
        response = httpx.get(f"{url}/v1/tables/room/control", params={**start, "x": 1.36})
        assert response.status_code == 422
        assert "outside" in (msg := response.json()["detail"][0]["msg"]) and "margin" in msg
        response = httpx.get(f"{url}/v1/tables/room/control", params={**start, "x": 0.9, "y": 0.3})
        assert response.status_code == 422
        assert "outline of obstacle 'cabinet'" in response.json()["detail"][0]["msg"]


def test_the_room_figure_draws_a_dozen_starts(room_table: Table, tmp_path: Path) -> None:
    """``python -m solver figure ROOM.h5``: a PNG and one line per start, each start clear of
    the obstacles (this coarse table reaches few of them: the served room's figures are the
    benchmark's)."""
    from solver.figure import render_room_figure

    lines = render_room_figure(room_table, tmp_path / "room.png")
    assert (tmp_path / "room.png").stat().st_size > 20_000
    starts = [line for line in lines if line.startswith("start (")]
    assert len(starts) == 12 and lines[-1] == f"figure written to {tmp_path / 'room.png'}"
    for line in starts:
        x, y = (float(v) for v in line[len("start (") :].split(", psi")[0].split(", "))
        assert room_table.cfg.room.blocking(x, y) is None  # type: ignore[union-attr]
    assert any("reached in bounds True" in line for line in starts)


def test_the_references_grown_solve_keeps_every_segment_clear(
    room_table: Table, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The accuracy reference's continuation (``references.optimum``, ``grown``: the obstacles
    grown from points to their size, each solve from the last one's solution) ends on plans
    that reach the goal with every segment clear of the obstacles by dense sampling, from
    starts with the pillar or the cabinet in the way; stopped at points (scale 0), its plan
    from the straight line reaches the goal through a clearance zone."""
    cfg = room_table.cfg
    for start in [(0.3, 0.8, -2.0, 0.0), (0.6, 0.8, -2.5, 0.0)]:  # the pillar, the cabinet
        best = optimum(cfg, start, guesses=4, grown=True)
        assert best.feasible
        states = _trajectory(cfg, start, best.controls)
        assert _segments_clear(room_table, SimpleNamespace(x=states[:, 0], y=states[:, 1]))
        assert np.hypot(*(states[-1, :2] - np.array(cfg.goal))) < 1e-6
    monkeypatch.setattr(references.optimum, "GROWTH", (0.0,))
    start = (0.3, 0.8, -2.0, 0.0)
    straight = initial_guesses(cfg, start, 4, 0)[3]
    shrunk = local_optimum(cfg, start, straight, grown=True)
    states = _trajectory(cfg, start, shrunk.controls)
    assert np.hypot(*(states[-1, :2] - np.array(cfg.goal))) < 1e-6
    assert not _segments_clear(room_table, SimpleNamespace(x=states[:, 0], y=states[:, 1]))
    assert not shrunk.feasible  # the reference's replay refuses it too
