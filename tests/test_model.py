"""The model against analytic cases (eq. 10-11, 13-15, 19) and, under ``zoh``, against a
general-purpose ODE integrator on eq. 2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solver.model.dynamics import (
    Problem,
    arc_points,
    arc_tangents,
    exact_last_control,
    held,
    held_tangent,
    last_stage,
    problem_of,
    stage_cost,
    step,
)
from tests.conftest import small_config

CFG = small_config(stages=10, horizon_s=10.0)
P = problem_of(CFG)
ZOH = problem_of(small_config(stages=10, horizon_s=10.0, dynamics="zoh"))
LONG_ZOH = problem_of(small_config(stages=2, horizon_s=5.0, dynamics="zoh"))  # 2.5 s stages


def continuous_flow(p: Problem, state: np.ndarray, control: np.ndarray) -> np.ndarray:
    """Eq. 2 with the control held for one stage, by SciPy's DOP853 at tight tolerances."""
    from scipy.integrate import solve_ivp

    td, pd = control

    def rates(_: float, s: np.ndarray) -> list[float]:
        c_phi = math.cos(s[3])
        return [
            p.radius_m * (-td * c_phi * math.sin(s[2]) + pd * math.cos(s[2])),
            p.radius_m * (td * c_phi * math.cos(s[2]) + pd * math.sin(s[2])),
            -td * math.sin(s[3]),
            pd,
        ]

    solution = solve_ivp(rates, (0.0, p.dt_s), state, method="DOP853", rtol=1e-13, atol=1e-14)
    return solution.y[:, -1]


def test_rolling_straight_ahead_moves_rho_theta_dt_along_heading() -> None:
    # phi = 0, phi_dot = 0: the sphere rolls along (-sin psi, cos psi) by rho*theta_dot*dt
    psi = 0.3
    x1, y1, psi1, phi1 = step(0.1, 0.2, psi, 0.0, 1.2, 0.0, P)
    assert (x1, y1) == pytest.approx(
        (0.1 - 0.2 * 1.2 * math.sin(psi), 0.2 + 0.2 * 1.2 * math.cos(psi))
    )
    assert (psi1, phi1) == (psi, 0.0)


def test_tilted_pendulum_turns_the_heading() -> None:
    x1, y1, psi1, phi1 = step(0.0, 0.0, 0.0, 0.4, 0.5, 0.25, P)
    assert psi1 == pytest.approx(-0.5 * math.sin(0.4))
    assert phi1 == pytest.approx(0.65)
    assert x1 == pytest.approx(0.2 * 0.25)  # phi_dot moves sideways, cos(psi) = 1
    assert y1 == pytest.approx(0.2 * 0.5 * math.cos(0.4))


def test_stage_cost_and_energy_follow_the_gears() -> None:
    td, pd = 0.7, -0.3
    cost = stage_cost(td, pd, P)
    assert cost == pytest.approx(1.0 * (td**2 + 4 * pd**2))
    energy = 1.0 * ((8 * td) ** 2 + (16 * pd) ** 2)  # eq. 12-14
    assert energy == pytest.approx(64 * cost)


@pytest.mark.parametrize("p", [ZOH, LONG_ZOH], ids=["1 s stages", "2.5 s stages"])
def test_the_zoh_step_is_the_continuous_flow(p: Problem) -> None:
    """The zero-order hold's closed form and quadrature against an ODE integrator on eq. 2:
    within 1e-9 m and rad, every rate up to its bounds, phi_dot = 0 included."""
    assert p.zoh_pieces == (1 if p.dt_s == 1.0 else 3)
    rng = np.random.default_rng(11)
    for i in range(40):
        state = rng.uniform([-1, -1, -3, -0.6], [2, 2, 3, 0.6])
        control = rng.uniform([0, -0.8], [1.6, 0.8]) if i else np.array([1.6, 0.0])
        expected = continuous_flow(p, state, control)
        assert step(*state, *control, p) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("p", [ZOH, LONG_ZOH], ids=["1 s", "2.5 s"])
def test_the_hold_s_forward_derivatives_are_its_complex_steps(p: Problem) -> None:
    """``held_tangent`` (forward mode by hand) and ``arc_tangents`` against complex steps of
    ``held`` and ``arc_points`` themselves, Im f(w + i*h*e_j)/h, exact to rounding: within
    1e-12 along each of w = (psi, phi, theta_dot, phi_dot), phi_dot = 0 included."""
    rng = np.random.default_rng(12)
    arc_p = p._replace(arc_pieces=5)
    for i in range(20):
        x, y, psi, phi = rng.uniform([-1, -1, -3, -0.6], [2, 2, 3, 0.6])
        td, pd = rng.uniform([0, -0.8], [1.6, 0.8]) if i else (1.2, 0.0)
        w = np.array([psi, phi, td, pd])
        d = np.zeros((4, 4))
        d[2, 0] = d[3, 1] = 1.0
        end = held_tangent(x, y, psi, phi, td, pd, p.dt_s, p.zoh_pieces, p.radius_m, d)
        assert end == held(x, y, psi, phi, td, pd, p.dt_s, p.zoh_pieces, p.radius_m)
        points = np.empty((arc_p.arc_pieces + 1, 3))
        d_points = np.empty((arc_p.arc_pieces + 1, 2, 4))
        arc_tangents(x, y, psi, phi, td, pd, arc_p, points, d_points)
        for j in range(4):
            moved = w + 1j * 1e-30 * np.eye(4)[j]
            stepped = held(x + 0j, y + 0j, *moved, p.dt_s, p.zoh_pieces, p.radius_m)
            assert d[:, j] == pytest.approx([c.imag / 1e-30 for c in stepped], abs=1e-12)
            arc = np.empty(points.shape, np.complex128)
            arc_points(x + 0j, y + 0j, *moved, arc_p, arc)
            assert d_points[:, :, j] == pytest.approx(arc[:, :2].imag / 1e-30, abs=1e-12)


@pytest.mark.parametrize("p", [P, ZOH], ids=["euler", "zoh"])
def test_exact_last_control_lands_on_the_goal(p: Problem) -> None:
    rng = np.random.default_rng(3)
    landed = 0
    for _ in range(100):
        x, y = rng.uniform(0.75, 1, 2)  # within a stage's reach of the goal
        psi, phi = rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.5)
        td, pd, found = exact_last_control(x, y, psi, phi, p)
        if not found:  # only under zoh, and only far outside the control bounds
            assert p.zoh and last_stage(x, y, psi, phi, p)[3] > 0
            continue
        landed += 1
        x1, y1, _, _ = step(x, y, psi, phi, td, pd, p)
        assert (x1, y1) == pytest.approx(CFG.goal, abs=1e-12)
        if p.zoh and last_stage(x, y, psi, phi, p)[3] <= 0:  # admissible: on eq. 2 too
            end = continuous_flow(p, np.array([x, y, psi, phi]), np.array([td, pd]))
            assert end[:2] == pytest.approx(CFG.goal, abs=1e-9)
    assert landed >= 60


def test_last_stage_feasibility_sign() -> None:
    # from 0.1 m straight behind the goal at psi = 0: roll forward slowly, admissible
    td, pd, cost, v = last_stage(1.0, 0.9, 0.0, 0.0, P)
    assert (td, pd) == pytest.approx((0.5, 0.0)) and cost == pytest.approx(0.25) and v < 0
    # from beyond the goal, facing away: the shaft would have to turn backwards, infeasible
    td, _, _, v = last_stage(1.0, 0.95, math.pi, 0.0, P)
    assert td < 0 and v > 0
    _, _, _, v = last_stage(1.0, 0.0, 0.0, 0.0, P)  # 1 m in one second: theta_dot = 5 > pi/2
    assert v == pytest.approx((5.0 - math.pi / 2) / (math.pi / 2))
