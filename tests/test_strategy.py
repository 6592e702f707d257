"""The polish strategy (solver/plan/strategy.py): its stages as declared, the restarts that leave
a wrong basin, the planning time, the shifted manoeuvres."""

from __future__ import annotations

import numpy as np
import pytest

import solver.plan.relative
import solver.plan.strategy
from references.optimum import optimum, replay
from solver.dp.table import Table
from solver.model.dynamics import step
from solver.nlp.polish import polish
from solver.nlp.sqp import (
    ELASTIC,
    PLAIN,
)
from solver.plan.policy import closed_loop, reoptimised
from solver.plan.relative import plan
from solver.plan.rollout import State, alternatives, rollout
from solver.plan.strategy import (
    PERTURBED,
    RULE_ITERATIONS_PER_STAGE,
    STRATEGY,
    SUSPECT,
    Attempt,
    broke_promise,
    controls_of,
    polished,
)


@pytest.mark.parametrize(
    "start",
    [
        (0.81, 0.66, 0.35, -0.32),  # the rule's path polished alone: 35 % above the optimum
        (0.87, 0.74, -0.94, -0.43),  # the rule's path polished alone: no plan that converges
    ],
)
def test_restarts_leave_the_wrong_basin(small_exact_table: Table, start: State) -> None:
    """Where the rule's path polished alone is dearer than the table's estimate by more than
    ``SUSPECT`` (or fails), the restarts find the cold reference's optimum (within 1 %), replayed
    in bounds by its own model; the alternatives' plans are the rule's closed loops after
    another first control each."""
    table, cfg = small_exact_table, small_exact_table.cfg
    rule = rollout(table, start, improve=False)
    alone = polish(table.problem, start, np.column_stack([rule.theta_dot, rule.phi_dot]))
    best = optimum(cfg, start, guesses=16)
    assert best.feasible
    assert not alone.converged or alone.cost > (1 + SUSPECT) * best.cost  # the case at hand
    served = plan(table, start)
    assert served.refined and served.good and served.cost <= 1.01 * best.cost
    error, over = replay(cfg, start, np.column_stack([served.theta_dot, served.phi_dot]))
    assert error <= 1e-3 and over == 0.0
    others = alternatives(table, rule, 4)
    firsts = {(u[0, 0], u[0, 1]) for u in others}
    assert len(firsts) == 4 and (rule.theta_dot[0], rule.phi_dot[0]) not in firsts
    assert all(u.shape == (cfg.stages, 2) for u in others)
    for u in others:  # after its first control, the rule's closed loop from where it leads
        after = step(*start, u[0, 0], u[0, 1], table.problem)
        assert np.array_equal(u[1:], closed_loop(table.view, 1, *after)[1])


def test_no_restart_begins_past_the_planning_time(
    small_exact_table: Table, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A start whose polish restarts (the test below) with no planning time left
    (``solver.plan.relative.PLANNING_TIME_S``): only the table's own plans are polished, and the
    answer is still a checked one (the first polish's plan, or the table's path with its
    reason)."""
    start = (0.81, 0.66, 0.35, -0.32)
    calls: list[int] = []
    original = solver.plan.strategy.polish

    def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(solver.plan.strategy, "polish", counted)
    unbounded = plan(small_exact_table, start)
    restarted = len(calls)
    calls.clear()
    monkeypatch.setattr(solver.plan.relative, "PLANNING_TIME_S", 0.0)
    cut = plan(small_exact_table, start)
    assert len(calls) == 1 < restarted  # the rule's path alone (a workspace table's one seed)
    assert cut.feasible == (cut.refined or cut.good) and cut.cost >= unbounded.cost - 1e-9


@pytest.mark.parametrize("start", [(0.81, 0.66, 0.35, -0.32), (0.87, 0.74, -0.94, -0.43)])
def test_a_restart_polishes_without_the_elastic_sqp(small_exact_table: Table, start: State) -> None:
    """``polished`` on a table without obstacles, as its observer sees it: the table's plan
    polished by the plain SQP, the restart's seeds and the earlier manoeuvres too (stopping at
    the best plan so far), and the elastic SQP alone from the perturbed seeds only where
    nothing else gave a plan."""
    attempts: list[Attempt] = []
    first = rollout(small_exact_table, start, improve=False)
    polished(small_exact_table, [first], observe=attempts.append)
    stages = list(dict.fromkeys(a.stage for a in attempts))  # in the order they ran
    assert stages[:2] == ["rule", "restart"]  # these starts restart
    of = {name: [a for a in attempts if a.stage == name] for name in stages}
    rule_polisher = of["rule"][0].polisher  # the plain SQP, to the rule's iteration limit
    assert rule_polisher.func is polish
    assert rule_polisher.keywords == {"iterations_per_stage": RULE_ITERATIONS_PER_STAGE}
    for attempt in attempts[len(of["rule"]) :]:
        assert attempt.polisher.func is polish
        options = attempt.polisher.keywords
        assert options.get("elastic", PLAIN) == (
            ELASTIC if attempt.stage == "feasibility" else PLAIN
        )
    rule_plans = [a.plan for a in of["rule"] if a.plan is not None]
    known = of["restart"][0].polisher.keywords["known"]  # the best plan's so far
    assert (known is None) == (not rule_plans)
    if rule_plans:
        np.testing.assert_array_equal(known, controls_of(min(rule_plans, key=lambda p: p.cost)))
    nothing = not any(a.plan is not None for a in of["rule"] + of["restart"])
    assert ("feasibility" in stages) == nothing
    if nothing:
        assert len(of["feasibility"]) == PERTURBED and stages[2] == "feasibility"


@pytest.mark.parametrize("start", [(0.0, 0.0, 0.0, 0.0), (0.81, 0.66, 0.35, -0.32)])
def test_each_stage_runs_where_its_condition_holds(small_exact_table: Table, start: State) -> None:
    """The stages run in their declared order, and the restart exactly where the rule's best
    plan breaks the table's promise (``broke_promise``) at the start."""
    attempts: list[Attempt] = []
    polished(
        small_exact_table,
        [rollout(small_exact_table, start, improve=False)],
        observe=attempts.append,
    )
    ran = list(dict.fromkeys(a.stage for a in attempts))
    order = [stage.name for stage in STRATEGY]
    assert ran == sorted(ran, key=order.index) and ran[0] == "rule"
    rule = [a.plan.cost for a in attempts if a.stage == "rule" and a.plan is not None]
    here = reoptimised(small_exact_table, 0, start)
    assert ("restart" in ran) == broke_promise(here.v, here.cost, min(rule, default=None))
    passed = any(a.plan is not None for a in attempts if a.stage != "earlier")
    assert ("earlier" in ran) == (passed or here.v <= 0.0)  # without obstacles: every plan
