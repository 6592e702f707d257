"""The polish (solver/nlp/polish.py): exact derivatives, polished paths that hold every bound and
reach when replayed by an independent model, detours made optimal, failures that fall back."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from references.optimum import local_optimum, optimum, replay
from solver.dp.build import build_table
from solver.dp.table import Table, open_table
from solver.model.dynamics import Problem, step
from solver.nlp.polish import Polished, polish
from solver.nlp.shooting import bounds, derivatives, evaluate
from solver.nlp.sqp import (
    CONVERGED,
    ELASTIC,
    ITERATIONS_PER_STAGE,
    JOIN_RADIUS,
    JOINED,
    LEAST_VIOLATION,
    PLAIN,
    STATUS,
)
from solver.nlp.sqp import _sqp as compiled_sqp
from solver.plan.controller import control_toward
from solver.plan.policy import reoptimised
from solver.plan.relative import plan
from solver.plan.rollout import State, rollout
from solver.plan.strategy import controls_of
from tests.conftest import DETOUR_START, coarse_relative_config, small_config


def _sqp(p: Problem, start: State, controls: np.ndarray, elastic: bool = False) -> Polished:
    """The SQP alone (``solver.nlp.sqp``: plain or elastic), without the restoration and fallback
    that ``polish`` adds."""
    limits = bounds(p, len(controls))
    z, cost, status, iterations, kkt, violation = compiled_sqp(
        np.ravel(controls).astype(float),
        np.array(start, float),
        p,
        limits,
        elastic,
        np.empty(0),
        ITERATIONS_PER_STAGE,
    )
    return Polished(
        z.reshape(-1, 2), cost, status == CONVERGED, iterations, kkt, violation, STATUS[status]
    )


def _numeric_constraints(p: Problem, start: tuple[float, ...], z: np.ndarray) -> np.ndarray:
    """The polish's constraint rows computed by ``solver.model.dynamics.step`` alone: the bounded
    state
    components at stages 1..N, then the last position less the goal."""
    state, rows = start, []
    for k in range(len(z) // 2):
        state = step(*state, z[2 * k], z[2 * k + 1], p)
        rows += [state[0], state[1], state[2], state[3]]
    rows += [state[0] - p.goal_x_m, state[1] - p.goal_y_m]
    return np.array(rows)


def _lagrangian_gradient(
    p: Problem, start: tuple[float, ...], z: np.ndarray, lam: np.ndarray
) -> np.ndarray:
    """The gradient of J + lam'g by central differences of ``_numeric_constraints``."""
    h = 1e-6
    weights = np.tile([p.dt_s, p.dt_s * p.phi_dot_weight], len(z) // 2)
    gradient = 2.0 * weights * z
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = h
        difference = _numeric_constraints(p, start, z + e) - _numeric_constraints(p, start, z - e)
        gradient[j] += lam @ difference / (2 * h)
    return gradient


@pytest.mark.parametrize("dynamics", ["euler", "zoh"])
def test_derivatives_agree_with_finite_differences(small_exact_table: Table, dynamics: str) -> None:
    """The program's cost and constraints are the numeric model's; their gradient and Jacobian
    (by hand under Euler, complex steps under the zero-order hold) agree with central
    differences of it, and the Lagrangian's Hessian with
    central differences of its gradient (itself by central differences of the model)."""
    cfg = small_exact_table.cfg
    p = small_exact_table.problem._replace(zoh=dynamics == "zoh")
    rng = np.random.default_rng(3)
    start = np.array([0.2, 0.3, 0.4, -0.1])
    z = np.column_stack(
        [rng.uniform(0, 1.5, cfg.stages), rng.uniform(-0.7, 0.7, cfg.stages)]
    ).ravel()
    lam = rng.normal(size=4 * cfg.stages + 2)
    cost, gradient, values, jacobian, hessian = derivatives(z, start, lam, p)
    numeric = _numeric_constraints(p, tuple(start), z)
    assert values == pytest.approx(numeric, abs=1e-13)
    assert cost == pytest.approx(evaluate(z, start, p)[0], rel=1e-15)
    h = 1e-6
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = h
        column = (
            _numeric_constraints(p, tuple(start), z + e)
            - _numeric_constraints(p, tuple(start), z - e)
        ) / (2 * h)
        assert jacobian[:, j] == pytest.approx(column, abs=1e-8)
        second = (
            _lagrangian_gradient(p, tuple(start), z + 1e3 * e, lam)
            - _lagrangian_gradient(p, tuple(start), z - 1e3 * e, lam)
        ) / (2e3 * h)
        assert hessian[:, j] == pytest.approx(second, abs=1e-4 * (1 + np.abs(hessian).max()))
    weights = np.tile([p.dt_s, p.dt_s * p.phi_dot_weight], cfg.stages)
    assert gradient == pytest.approx(2.0 * weights * z, rel=1e-15)


def test_polish_reaches_the_paper_optimum(small_exact_table: Table) -> None:
    """From the coarse table's path at the paper's start, the polish lands on the goal and on
    the cold reference's optimum, with a KKT point's residuals."""
    path = rollout(small_exact_table, (0.0, 0.0, 0.0, 0.0), improve=False)
    result = polish(
        small_exact_table.problem,
        (0.0, 0.0, 0.0, 0.0),
        np.column_stack([path.theta_dot, path.phi_dot]),
    )
    assert result.converged and result.iterations > 0
    assert result.kkt_residual < 1e-6 and result.max_violation < 1e-8
    best = optimum(small_exact_table.cfg, (0.0, 0.0, 0.0, 0.0), guesses=16)
    assert result.cost == pytest.approx(best.cost, rel=1e-6)
    assert result.cost < path.cost


def test_polished_detour_is_optimal_and_replays_in_bounds(small_exact_table: Table) -> None:
    """A start whose table path is a detour (> 5 % over the cold reference) is polished to
    within 1 % of it, and the polished controls, replayed by the reference's own model, reach
    the goal within 1 mm with every state and control in bounds."""
    cfg = small_exact_table.cfg
    table_path = plan(small_exact_table, DETOUR_START, refine=False)
    served = plan(small_exact_table, DETOUR_START)
    best = optimum(cfg, DETOUR_START, guesses=16)
    assert best.feasible and table_path.good
    assert table_path.cost > 1.05 * best.cost  # the detour this test is about
    assert served.refined and served.good and served.feasible
    assert served.table_cost == pytest.approx(table_path.cost)
    assert served.cost <= 1.01 * best.cost
    error, over = replay(cfg, DETOUR_START, np.column_stack([served.theta_dot, served.phi_dot]))
    assert error <= 1e-3 and over == 0.0
    assert served.optimality is not None and served.optimality["converged"]


def test_a_failed_polish_falls_back_to_the_table_path(small_exact_table: Table) -> None:
    """From a start that cannot reach the goal in time, the polish does not converge: the
    answer is the table's path, ``refined`` false, with the reason."""
    start = (0.0, 0.95, -1.5, 0.5)  # the far corner, heading away from the goal
    assert not optimum(small_exact_table.cfg, start, guesses=16).feasible
    served = plan(small_exact_table, start)
    table_path = plan(small_exact_table, start, refine=False)
    assert not served.refined and not served.feasible
    assert served.refine_note is not None and "did not converge" in served.refine_note
    assert served.theta_dot == table_path.theta_dot and served.cost == table_path.cost


def test_the_elastic_sqp_runs_as_asked(small_exact_table: Table) -> None:
    """``polish``'s ``elastic``: from a plan that cannot be made feasible, ``PLAIN`` (the
    default) stops with the plain SQP's failure (never a point of least violation, the elastic
    SQP's end), ``ELASTIC`` with the elastic SQP's own result from the plan."""
    p = small_exact_table.problem
    start = (0.0, 0.95, -1.5, 0.5)  # no plan reaches from here (the test above)
    plan_controls = controls_of(rollout(small_exact_table, start, improve=False))
    elastic = _sqp(p, start, plan_controls, elastic=True)
    plain = polish(p, start, plan_controls)
    assert not plain.converged and plain.status != STATUS[LEAST_VIOLATION]
    again = polish(p, start, plan_controls, PLAIN)
    assert again.status == plain.status and again.iterations == plain.iterations
    result = polish(p, start, plan_controls, ELASTIC)
    assert result.status == elastic.status == STATUS[LEAST_VIOLATION]
    np.testing.assert_array_equal(result.controls, elastic.controls)


def test_a_polish_stops_where_it_joins_a_known_optimum(small_exact_table: Table) -> None:
    """Given the optimum it would reach as ``known``, a polish from the table's plan stops,
    not converged, within JOIN_RADIUS of it and in fewer iterations; a polish whose optimum is
    elsewhere is not stopped by it."""
    p = small_exact_table.problem
    start = (0.0, 0.0, 0.0, 0.0)
    seed = controls_of(rollout(small_exact_table, start, improve=False))
    alone = polish(p, start, seed, PLAIN)
    assert alone.converged and alone.iterations >= 2
    joined = polish(p, start, seed, known=alone.controls)
    assert joined.status == STATUS[JOINED] and not joined.converged
    assert 0 < joined.iterations < alone.iterations
    assert np.max(np.abs(joined.controls - alone.controls)) < JOIN_RADIUS
    other = (0.3, 0.2, 0.5, 0.1)
    elsewhere = polish(p, other, controls_of(rollout(small_exact_table, other, improve=False)))
    not_stopped = polish(p, other, controls_of(rollout(small_exact_table, other, improve=False)),
                         PLAIN, known=alone.controls)  # fmt: skip
    assert not_stopped.converged and not_stopped.cost == elsewhere.cost


def test_refined_control_is_the_first_of_the_polished_plan(small_exact_table: Table) -> None:
    """``method=refined`` at a later stage is the first control of the polished plan over the
    remaining stages from that state: its cost is the cold reference's optimum of that shorter
    problem, and the plan it starts, polished again from the next state, costs the rest."""
    cfg = small_exact_table.cfg
    state, stage = (0.5, 0.4, 0.3, 0.1), 4
    control = control_toward(small_exact_table, state, stage, "refined")
    shorter = replace(cfg, stages=cfg.stages - stage, horizon_s=cfg.dt_s * (cfg.stages - stage))
    best = optimum(shorter, state, guesses=16)
    assert control.feasible and best.feasible
    assert control.cost_to_go == pytest.approx(best.cost, rel=1e-4)
    after = step(*state, control.theta_dot, control.phi_dot, small_exact_table.problem)
    rest = control_toward(small_exact_table, tuple(float(v) for v in after), stage + 1, "refined")
    first_cost = cfg.dt_s * (control.theta_dot**2 + cfg.phi_dot_weight * control.phi_dot**2)
    assert rest.cost_to_go == pytest.approx(control.cost_to_go - first_cost, rel=1e-4)


def test_the_verdict_is_what_the_answer_shows(small_exact_table: Table) -> None:
    """Over seeded random starts, a served path says ``feasible`` exactly when it reaches the
    goal with every state and control in bounds, polished or not; some are either."""
    cfg = small_exact_table.cfg
    rng = np.random.default_rng(12)
    verdicts = []
    for _ in range(30):
        start = tuple(float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds)
        served = plan(small_exact_table, start)
        assert served.feasible == served.good
        verdicts.append(served.feasible)
    assert 0 < sum(verdicts) < len(verdicts)


def test_ipopt_cannot_improve_the_sqp_locally(small_exact_table: Table) -> None:
    """From table plans the SQP converges to a KKT point that IPOPT (an interior-point method,
    on the reference's multiple-shooting program with its own model: ``references.optimum``),
    started there, cannot improve: the SQP does not stop short of a local optimum."""
    p = small_exact_table.problem
    for start in [(0.0, 0.0, 0.0, 0.0), (0.3, 0.2, 0.5, 0.1), (0.6, 0.1, 1.0, -0.3)]:
        path = rollout(small_exact_table, start, improve=False)
        assert path.good
        sqp = _sqp(p, start, np.column_stack([path.theta_dot, path.phi_dot]))
        assert sqp.converged and sqp.max_violation < 1e-9 and sqp.kkt_residual < 1e-9
        ipopt = local_optimum(small_exact_table.cfg, start, sqp.controls)
        assert ipopt.feasible
        # the reference's state bounds are wider by the model's tolerance (1e-6 of a width)
        assert ipopt.cost == pytest.approx(sqp.cost, rel=1e-5)
        assert ipopt.controls == pytest.approx(sqp.controls, abs=1e-3)


def test_the_elastic_sqp_finds_a_plan_where_the_first_qp_is_infeasible(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """On a coarse table that calls this start unreachable (wrongly), the plain SQP cannot step
    from the rule's path (its first QP is infeasible); the elastic SQP (``polish`` with
    ``ELASTIC``, the strategy's ``feasibility`` stage) can, to a plan that reaches the goal with
    every state and control in bounds on the reference's own model."""
    file = tmp_path_factory.mktemp("coarse") / "coarse.h5"
    build_table(small_config("coarse", horizon_s=8.0), file)
    table = open_table(file)
    start = (0.2, 0.3, -0.2, 0.1)
    assert reoptimised(table, 0, start).v > 0.0  # unreachable, says the table
    rule = rollout(table, start, improve=False)
    u = np.column_stack([rule.theta_dot, rule.phi_dot])
    assert _sqp(table.problem, start, u).status == "the QP failed" and not rule.good
    found = polish(table.problem, start, u, ELASTIC)
    assert found.converged
    error, over = replay(table.cfg, start, found.controls)
    assert error <= 1e-3 and over == 0.0


def test_zoh_plans_land_on_the_continuous_model(tmp_path_factory: pytest.TempPathFactory) -> None:
    """On a coarse relative table of each dynamics, served plans between random positions:
    under ``zoh`` their controls, held over each stage on eq. 2 (the reference's RK4, no code
    shared with the model), land within 1e-6 m with phi in bounds, and the one from the paper's
    start costs what the cold zoh reference does; the Euler table's plans miss by centimetres."""
    folder = tmp_path_factory.mktemp("dynamics")
    rng = np.random.default_rng(4)
    cases = []
    for _ in range(6):
        goal = tuple(rng.uniform(-1, 1, 2))
        r, bearing = 0.6 * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
        start = (goal[0] + r * np.cos(bearing), goal[1] + r * np.sin(bearing),
                 rng.uniform(-np.pi, np.pi), rng.uniform(-0.5, 0.5))  # fmt: skip
        cases.append((start, goal))
    misses = {}
    for dynamics in ("euler", "zoh"):
        table = build_table(
            coarse_relative_config(f"coarse_{dynamics}", dynamics), folder / f"{dynamics}.h5"
        )
        misses[dynamics] = []
        for start, goal in cases:
            served = plan(table, start, goal)
            if not served.feasible:
                continue
            in_frame = (start[0] - goal[0], start[1] - goal[1], start[2], start[3])
            controls = np.column_stack([served.theta_dot, served.phi_dot])
            error, over = replay(table.cfg, in_frame, controls)  # under the table's dynamics
            assert error <= 1e-6 and over == 0.0
            zoh = replace(table.cfg, dynamics="zoh")  # the continuous model, either table
            misses[dynamics].append(replay(zoh, in_frame, controls)[0])
    assert len(misses["zoh"]) >= 4 and max(misses["zoh"]) <= 1e-6
    assert len(misses["euler"]) >= 4 and np.median(misses["euler"]) >= 0.01
    start, goal = (0.0, 0.0, 0.0, 0.0), (0.4, 0.3)
    served = plan(table, start, goal)
    best = optimum(table.cfg, (-0.4, -0.3, 0.0, 0.0), guesses=16)
    assert served.refined and best.feasible
    assert served.cost == pytest.approx(best.cost, rel=1e-4)
