"""A workspace zoh stage's arc (solver.model.dynamics.arc_margins, arc_violation): the bound holds
against dense sampling of an independent integrator of eq. 2, and a stage whose chord is clear
but whose arc is not is refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solver.model.dynamics import (
    admissible,
    arc_points,
    moved_violation,
    problem_of,
    stage_violation,
    step,
)
from tests.conftest import dop853_stage, room_config

SAMPLES = 400


@pytest.fixture(scope="module")
def cfg():  # type: ignore[no-untyped-def]
    return room_config("room_zoh", stages=6, horizon_s=9.0, dynamics="zoh")


def _dense(cfg, state, td: float, pd: float) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The stage's trajectory at SAMPLES + 1 times, by DOP853 (apart from solver.model.dynamics)."""
    return dop853_stage(cfg, state, td, pd, SAMPLES)  # type: ignore[no-any-return]


def _least_clearance(cfg, xy: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    """The least distance (m) from the points to any obstacle's outline, less the clearance."""
    least = math.inf
    for o in cfg.room.obstacles:
        if o.shape == "disc":
            cx, cy, r, _ = o.numbers
            d = np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) - r
        else:
            x0, y0, x1, y1 = o.numbers
            ex = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - x1), 0.0)
            ey = np.maximum(np.maximum(y0 - xy[:, 1], xy[:, 1] - y1), 0.0)
            d = np.hypot(ex, ey)
        least = min(least, float(d.min()) - cfg.room.clearance_m)
    return least


def _random_stage(cfg, rng):  # type: ignore[no-untyped-def]
    (bx, by, _, bphi), (btd, bpd) = cfg.state_bounds, cfg.control_bounds
    state = np.array([rng.uniform(bx.lo, bx.hi), rng.uniform(by.lo, by.hi),
                      rng.uniform(-math.pi, math.pi), rng.uniform(bphi.lo, bphi.hi)])  # fmt: skip
    return state, rng.uniform(btd.lo, btd.hi), rng.uniform(bpd.lo, bpd.hi)


def test_every_point_of_the_arc_is_within_the_margins_of_its_chords(cfg) -> None:  # type: ignore[no-untyped-def]
    """Each piece's densely sampled trajectory lies within ``arc_sag_m`` of its chord, the
    point at time t of a piece of h within ``t (h - t) / h^2 * arc_box_m`` of the chord's
    point at t (what lets a piece's ends share the box's margin), and the arc's points are
    the trajectory's (1e-9 m)."""
    p = problem_of(cfg)
    assert p.arc_pieces > 1 and 0 < p.arc_sag_m <= p.arc_box_m <= 0.005
    rng = np.random.default_rng(1)
    m = p.arc_pieces
    h = cfg.dt_s / m
    worst = worst_at_time = 0.0
    for _ in range(40):
        state, td, pd = _random_stage(cfg, rng)
        points = np.empty((m + 1, 3))
        arc_points(*state, td, pd, p, points)
        dense = _dense(cfg, state, td, pd)
        assert np.abs(points[-1, :2] - dense[-1, :2]).max() < 1e-9
        t = np.linspace(0.0, cfg.dt_s, SAMPLES + 1)
        piece = np.minimum((t / (cfg.dt_s / m)).astype(int), m - 1)
        a, b = points[piece, :2], points[piece + 1, :2]
        ab = b - a
        length2 = np.maximum(np.sum(ab * ab, 1), 1e-300)
        lam = np.clip(np.sum((dense[:, :2] - a) * ab, 1) / length2, 0, 1)
        distance = np.hypot(*(dense[:, :2] - a - lam[:, None] * ab).T)
        worst = max(worst, float(distance.max() / p.arc_sag_m))
        into = t - piece * h  # the time into the piece
        at_time = np.hypot(*(dense[:, :2] - a - (into / h)[:, None] * ab).T)
        bound = into * (h - into) / h**2 * p.arc_box_m
        assert np.all(at_time <= bound + 1e-9)
        inner = bound > 1e-3 * p.arc_box_m  # away from the piece's ends, where both are ~0
        worst_at_time = max(worst_at_time, float((at_time[inner] / bound[inner]).max()))
    assert worst <= 1.0 and worst_at_time <= 1.0
    assert worst > 0.05 and worst_at_time > 0.05  # the bounds are not vacuous: tight to 20x


def test_a_stage_clear_on_its_chord_but_not_on_its_arc_is_refused(cfg) -> None:  # type: ignore[no-untyped-def]
    """Over random stages in the room: every stage the arc check passes keeps the clearance
    along its densely sampled trajectory (sound), and some whose straight chord is clear but
    whose arc enters a clearance zone are refused, by the stage check and by ``admissible``."""
    p = problem_of(cfg)
    rng = np.random.default_rng(2)
    refused_on_arc = 0
    for _ in range(3000):
        state, td, pd = _random_stage(cfg, rng)
        x1, y1, psi1, phi1 = step(*state, td, pd, p)
        if abs(phi1) > cfg.state_bounds[3].hi:
            continue
        v = stage_violation(*state, td, pd, x1, y1, p)
        dense = _dense(cfg, state, td, pd)
        clearance = _least_clearance(cfg, dense[:, :2])
        if v <= 0.0:
            assert clearance >= -1e-9
        chord_clear = moved_violation(state[0], state[1], x1, y1, p) <= 0.0
        if chord_clear and clearance < -1e-3 and _least_clearance(cfg, state[None, :2]) > 0:
            assert v > 0.0
            states = np.array([state, [x1, y1, psi1, phi1]])
            assert not admissible(states, np.array([[td, pd]]), p)
            refused_on_arc += 1
    assert refused_on_arc >= 3


def test_the_polish_rows_of_an_arc_have_their_derivatives(cfg) -> None:  # type: ignore[no-untyped-def]
    """The polish's program on a zoh room (``solver.nlp.shooting``: per stage the arc's points
    and each chord's gaps to each obstacle): g's Jacobian against central
    differences of g, and the Lagrangian's Hessian against central differences of its gradient,
    at seeded controls and multipliers on every row."""
    from solver.nlp.shooting import constraints, derivatives, evaluate

    p = problem_of(cfg)
    rng = np.random.default_rng(4)
    (btd, bpd) = cfg.control_bounds
    z = np.column_stack([rng.uniform(btd.lo, btd.hi, cfg.stages),
                         rng.uniform(bpd.lo, bpd.hi, cfg.stages) * 0.5]).ravel()  # fmt: skip
    start = np.array([0.3, 0.8, -math.pi / 2, 0.0])
    g, jac = constraints(z, start, p)
    lam = rng.normal(size=g.size)
    h = 1e-6
    numeric = np.empty_like(jac)
    second = np.empty((z.size, z.size))

    def lagrangian_gradient(w: np.ndarray) -> np.ndarray:
        _, gradient, _, jacobian, _ = derivatives(w, start, lam, p)
        return gradient + jacobian.T @ lam

    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = h
        numeric[:, j] = (evaluate(z + e, start, p)[1] - evaluate(z - e, start, p)[1]) / (2 * h)
        second[:, j] = (lagrangian_gradient(z + e) - lagrangian_gradient(z - e)) / (2 * h)
    assert jac == pytest.approx(numeric, abs=1e-5 * (1 + np.abs(jac).max()))
    hessian = derivatives(z, start, lam, p)[4]
    assert hessian == pytest.approx(second, abs=1e-3 * (1 + np.abs(hessian).max()))


def test_the_references_sag_bound_holds_between_its_samples(cfg) -> None:  # type: ignore[no-untyped-def]
    """``references.optimum.sample_sag_m``: between two consecutive samples of the reference's
    fine program the densely sampled trajectory (DOP853) of a stage that keeps the pendulum's
    bound stays that close to their chord."""
    from references.optimum import PROGRAM_RK4_STEPS, PROGRAM_SAMPLE_EVERY, sample_sag_m

    bound = sample_sag_m(cfg)
    pieces = PROGRAM_RK4_STEPS // PROGRAM_SAMPLE_EVERY
    assert SAMPLES % pieces == 0
    per = SAMPLES // pieces  # dense samples between two of the program's
    rng = np.random.default_rng(26)
    worst = 0.0
    phi = cfg.state_bounds[3]
    for _ in range(200):
        state, td, pd = _random_stage(cfg, rng)
        trajectory = _dense(cfg, state, td, pd)
        if not phi.contains(trajectory[-1, 3]):
            continue  # (phi moves linearly: it keeps its bound along a stage that ends in it)
        xy = trajectory[:, :2]
        for i in range(pieces):
            a, b, inner = xy[i * per], xy[(i + 1) * per], xy[i * per : (i + 1) * per + 1]
            chord = (b - a) / max(float(np.hypot(*(b - a))), 1e-15)
            off = np.abs((inner[:, 0] - a[0]) * chord[1] - (inner[:, 1] - a[1]) * chord[0])
            worst = max(worst, float(off.max()))
    assert 0.0 < worst <= bound


def test_the_reference_accepts_an_arc_that_curves_round_an_obstacle(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """In a zoh room each run of a stage's samples has its own separating line: from this start
    the served path's arcs curve round the cabinet, and the reference finds an optimum within
    0.2 % of its cost (one line for the whole stage refused those arcs and found 13.45 against
    the served 12.55; a run's line keeps the hull of its chords, a little inside the arc, clear),
    both plans clear along the trajectory by the reference's own replay."""
    from references.optimum import optimum, replay
    from solver.dp.build import build_table
    from solver.dp.table import open_table
    from solver.plan.relative import plan

    room = room_config(dynamics="zoh")
    build_table(room, tmp_path / "room.h5")
    start = (0.2, 0.2, 0.0, 0.0)
    served = plan(open_table(tmp_path / "room.h5"), start)
    assert served.good
    best = optimum(room, start, guesses=8)
    assert best.feasible and best.cost <= served.cost * (1 + 2e-3)
    error, over = replay(room, start, best.controls)
    assert error <= 1e-7 and over <= 1e-7
    error, over = replay(room, start, np.column_stack([served.theta_dot, served.phi_dot]))
    assert error <= 1e-7 and over <= 1e-7
