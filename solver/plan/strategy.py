"""The polish strategy (docs/algorithm.md, "Polish"): the stages a table's plan passes through
on its way to a path request's answer, declared once (``STRATEGY``) and run by ``polished`` for
the service, the benchmarks and the tests alike.

Each ``PolishStage`` names where its seeds come from, how each seed is polished
(``solver.nlp.polish`` and its options), the condition that triggers it and its purpose. A
``Run`` holds what the stages share: the start, the table's verdict there, what each stage found
and the best plan so far. ``polished`` runs the stages in order, the seeds of a stage spread over
the cores, and keeps the cheapest plan that converges and passes the exact re-check; its
``observe`` callback sees every polish as an ``Attempt`` (``benchmarks/restarts.py`` times them
so).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property, partial
from typing import Any, NamedTuple

import numpy as np

from solver.dp.table import Table
from solver.model.dynamics import Problem
from solver.nlp.polish import Polished, polish
from solver.nlp.sqp import ELASTIC
from solver.plan.cores import each
from solver.plan.policy import reoptimised
from solver.plan.rollout import Path, State, alternatives, simulated

# A plan dearer than the table's estimate at its start by more than SUSPECT broke the table's
# promise: the restarts follow, from ALTERNATIVES other first controls and PERTURBED
# perturbations of the table's controls (Gaussian, PERTURBATION_SCALES of each range, seeded).
SUSPECT = 0.05
ALTERNATIVES = 16
PERTURBED = 16
PERTURBATION_SCALES = (0.1, 0.25)
PERTURBATION_SEED = 20261216
# At most SHIFT_ROUNDS rounds of manoeuvres moved a stage earlier, while a round gains.
SHIFT_ROUNDS = 2
# The first stage's polishes (the table's own plans) run to RULE_ITERATIONS_PER_STAGE SQP
# iterations per stage of the plan (the others to solver.nlp.sqp.ITERATIONS_PER_STAGE): in a
# room a polish near feasible crawls along the obstacles for 90-190 iterations where the
# default's 60 would stop it and hand the start to the shifts and the rescue.
RULE_ITERATIONS_PER_STAGE = 10

PolishOne = Callable[[Problem, State, np.ndarray], Polished]


@dataclass
class Run:
    """What the stages of one ``polished`` call share."""

    table: Table
    candidates: list[Path]  # closed loops from one start in the table's frame, its answer first
    deadline: float | None  # no polish of a stage that uses it begins past it
    estimate: float  # the table's cost-to-go at the start ...
    v: float  # ... and its level set there (<= 0: it deems the start feasible)
    found: dict[str, Path | None] = field(default_factory=dict)  # each stage's best, once run
    best: Path | None = None  # the cheapest plan so far that passed the re-check
    optimality: dict[str, Any] | None = None  # the first polish's report
    note: str = "the polish did not converge"  # why the table's own plans found none

    @property
    def first(self) -> Path:
        return self.candidates[0]

    @property
    def start(self) -> State:
        f = self.first
        return (f.x[0], f.y[0], f.psi[0], f.phi[0])

    @property
    def in_room(self) -> bool:
        return self.table.problem.obstacles.shape[0] > 0

    @property
    def restarted(self) -> bool:
        """Whether the table's own plans broke its promise (``broke_promise``)."""
        rule = self.found.get("rule")
        return broke_promise(self.v, self.estimate, None if rule is None else rule.cost)

    @cached_property
    def rule_seeds(self) -> list[np.ndarray]:
        return _distinct([controls_of(path) for path in self.candidates])

    @cached_property
    def alternative_seeds(self) -> list[np.ndarray]:
        return _distinct(alternatives(self.table, self.first, ALTERNATIVES), self.rule_seeds)

    @cached_property
    def perturbed_seeds(self) -> list[np.ndarray]:
        tried = self.rule_seeds + self.alternative_seeds
        return _distinct(_perturbed(self.table.problem, controls_of(self.first)), tried)


@dataclass(frozen=True)
class PolishStage:
    """One stage of the strategy: ``seeds(run)`` polished by ``polisher(run)`` (computed as the
    stage begins) where ``when(run)``; past ``deadline(run)`` no polish of it begins. A stage of
    several ``rounds`` runs again, from seeds of the new best plan, while a round lowers the
    cost. The stage that ``reports`` gives the answer its first polish's report and, where no
    plan passes, the reason."""

    name: str
    purpose: str
    when: Callable[[Run], bool]
    seeds: Callable[[Run], list[np.ndarray]]
    polisher: Callable[[Run], PolishOne]
    deadline: Callable[[Run], float | None] = lambda run: run.deadline
    rounds: int = 1
    reports: bool = False


class Attempt(NamedTuple):
    """One polish of a ``polished`` call, as ``observe`` sees it."""

    stage: str
    polisher: PolishOne  # as called: ``polish`` with the stage's options
    result: Polished
    seconds: float
    plan: Path | None  # re-checked: a converged result cheaper than its stage's best so far


def _restart_polisher(run: Run) -> PolishOne:
    """A restart's polish (and a shift's): stopping where it joins the best plan so far
    (``known``; none where no plan passed yet)."""
    return partial(polish, known=_known(run.best))


def _shift_seeds(run: Run) -> list[np.ndarray]:
    return _distinct(earlier(controls_of(run.first if run.best is None else run.best)))


def _shifts(run: Run) -> bool:
    """Where no polish passed: if the table deems the start reachable; else every plan's shift
    without obstacles, in a room (a polish ~10x dearer) a restarted one's only."""
    if run.best is None:
        return run.v <= 0.0
    return run.restarted or not run.in_room


def declared_stages() -> tuple[PolishStage, ...]:
    """The strategy's stages, in the order a request meets them, from the constants as they
    are (``STRATEGY``; ``benchmarks/ablation.py`` declares them again under a variant)."""
    return (
        PolishStage(
            "rule",
            "the table's own closed loops (its answer, then the rule's path) polished: the plan in "
            "the basin the table found",
            when=lambda run: True,
            seeds=lambda run: run.rule_seeds,
            polisher=lambda run: partial(polish, iterations_per_stage=RULE_ITERATIONS_PER_STAGE),
            deadline=lambda run: None,
            reports=True,
        ),
        PolishStage(
            "restart",
            "without obstacles, where that plan breaks the table's promise (or none passes at a "
            "start it deems feasible): other basins, from other first controls followed by the "
            "rule and from perturbations of the table's controls",
            when=lambda run: run.restarted and not run.in_room,
            seeds=lambda run: run.alternative_seeds + run.perturbed_seeds,
            polisher=_restart_polisher,
        ),
        PolishStage(
            "feasibility",
            "without obstacles, where the restarts found no plan either: the elastic SQP alone "
            "from the perturbed seeds, a search for any feasible plan",
            when=lambda run: run.restarted and not run.in_room and run.best is None,
            seeds=lambda run: run.perturbed_seeds,
            polisher=lambda run: partial(polish, elastic=ELASTIC),
        ),
        PolishStage(
            "earlier",
            "the best plan's manoeuvres (where none passed, the table path's) moved one stage "
            "earlier, round after round while that lowers the cost: a polish moves a manoeuvre "
            "within its stage, never across",
            when=_shifts,
            seeds=_shift_seeds,
            polisher=_restart_polisher,
            rounds=SHIFT_ROUNDS,
        ),
    )


STRATEGY = declared_stages()
# The constants that tune the strategy: each chosen on the tuning seed's starts, its figures
# reported on another seed's (docs/benchmarks.md, "The polish strategy, stage by stage").
CONSTANTS = (
    "SUSPECT",
    "ALTERNATIVES",
    "PERTURBED",
    "PERTURBATION_SCALES",
    "SHIFT_ROUNDS",
    "RULE_ITERATIONS_PER_STAGE",
)


def polished(
    table: Table,
    candidates: list[Path],
    deadline: float | None = None,
    observe: Callable[[Attempt], None] | None = None,
) -> Path:
    """The cheapest of ``candidates`` (closed loops from one start in ``table``'s frame, the
    table's answer first) polished by ``STRATEGY`` that converges and passes the exact
    re-check, with the first's cost as ``table_cost``; else the first, with the reason. Either
    way ``feasible`` is what the answer shows: it reaches the goal with every state and control
    in bounds; a polished plan dearer than a table path that reaches is not kept. No polish of
    a stage that uses ``deadline`` (``time.monotonic()``; None: none) begins past it."""
    first = candidates[0]
    start = (first.x[0], first.y[0], first.psi[0], first.phi[0])
    stage_k = table.cfg.stages - len(first.theta_dot)
    here = reoptimised(table, stage_k, start)
    run = Run(table, candidates, deadline, here.cost, here.v)
    for stage in STRATEGY:
        if stage.when(run):
            _run_stage(run, stage, observe)
    kept = replace(first, table_cost=first.cost, feasible=first.good)  # the verdict: as shown
    if run.optimality is not None:
        kept = replace(kept, optimality=run.optimality)
    if run.best is None:
        return replace(kept, refined=False, refine_note=run.note)
    if first.good and run.best.cost > first.cost:
        return replace(kept, refine_note="the polished plan costs more than the table's")
    return run.best


def _run_stage(run: Run, stage: PolishStage, observe: Callable[[Attempt], None] | None) -> None:
    """``stage``'s rounds: each polishes the stage's seeds and keeps a cheaper plan as the
    best; a later round only after one that lowered the cost."""
    deadline = stage.deadline(run)
    for _ in range(stage.rounds):
        found = _polish_seeds(run, stage, stage.polisher(run), stage.seeds(run), deadline, observe)
        run.found.setdefault(stage.name, found)
        if found is None or (run.best is not None and found.cost >= run.best.cost):
            break
        run.best = found


def _polish_seeds(
    run: Run,
    stage: PolishStage,
    polisher: PolishOne,
    seeds: list[np.ndarray],
    deadline: float | None,
    observe: Callable[[Attempt], None] | None,
) -> Path | None:
    """The cheapest polish by ``polisher`` from ``seeds`` (those not begun by ``deadline``
    skipped) that converges and passes the exact re-check, as a refined path. A stage that
    ``reports`` records the first seed's optimality and, where none passes, why the last one
    failed."""
    table, first, start = run.table, run.first, run.start

    def timed(seed: np.ndarray) -> tuple[Polished, float]:
        began = time.perf_counter()
        return polisher(table.problem, start, seed), time.perf_counter() - began

    best = None
    for i, outcome in enumerate(each(timed, seeds, deadline)):
        if outcome is None:  # past the deadline
            continue
        result, seconds = outcome
        checked = None
        report = {
            "converged": result.converged,
            "iterations": result.iterations,
            "kkt_residual": result.kkt_residual,
            "max_violation": result.max_violation,
        }
        if stage.reports and i == 0:
            run.optimality = report
        if not result.converged:
            if stage.reports:
                run.note = f"the polish did not converge ({result.status})"
        elif best is None or result.cost < best.cost:  # else it cannot be kept: not re-checked
            checked = simulated(table, first, [(float(a), float(b)) for a, b in result.controls])
            if not checked.good:
                if stage.reports:
                    run.note = "the polished plan failed the exact re-check"
                checked = None
            else:
                checked = replace(
                    checked, refined=True, feasible=True, table_cost=first.cost, optimality=report
                )
                best = checked
        if observe is not None:
            observe(Attempt(stage.name, polisher, result, seconds, checked))
    return best


def broke_promise(v: float, estimate: float, cost: float | None) -> bool:
    """Whether the restarts run: the table deems the start feasible (``v <= 0`` there) but the
    best polished plan's ``cost`` (None where none passed) is more than ``SUSPECT`` above the
    table's ``estimate``, or there is none."""
    return v <= 0.0 and (cost is None or cost > (1 + SUSPECT) * estimate)


def controls_of(path: Path) -> np.ndarray:
    """A path's controls, (n, 2)."""
    return np.column_stack([path.theta_dot, path.phi_dot])


def _known(best: Path | None) -> np.ndarray | None:
    """The controls a restart's polishes stop near (``polish``'s ``known``): the best plan's
    so far, where there is one; a polish that would end there cannot improve on it."""
    return None if best is None else controls_of(best)


def _distinct(seeds: list[np.ndarray], tried: Sequence[np.ndarray] = ()) -> list[np.ndarray]:
    """``seeds`` less repeats and those in ``tried``, in order (float64 controls, compared by
    their bytes)."""
    seen = {u.tobytes() for u in tried}
    kept: list[np.ndarray] = []
    for u in seeds:
        key = u.tobytes()
        if key not in seen:
            seen.add(key)
            kept.append(u)
    return kept


def _perturbed(p: Problem, controls: np.ndarray) -> list[np.ndarray]:
    """``PERTURBED`` restarts: ``controls`` plus Gaussian noise of ``PERTURBATION_SCALES`` of
    each control's range in turn, clipped to the bounds; seeded, so an answer is repeatable."""
    lo, hi = np.array([p.theta_dot_lo, p.phi_dot_lo]), np.array([p.theta_dot_hi, p.phi_dot_hi])
    rng = np.random.default_rng(PERTURBATION_SEED)
    scales = PERTURBATION_SCALES * (PERTURBED // len(PERTURBATION_SCALES) + 1)
    return [
        np.clip(controls + rng.normal(0.0, scale, controls.shape) * (hi - lo), lo, hi)
        for scale in scales[:PERTURBED]
    ]


def earlier(controls: np.ndarray) -> list[np.ndarray]:
    """``controls`` with each stage's control in turn deleted and the last one repeated: the
    same manoeuvres from that stage on, one stage earlier."""
    return [
        np.vstack([np.delete(controls, j, axis=0), controls[-1:]]) for j in range(len(controls) - 1)
    ]
