"""A polish: a plan's controls made locally optimal by a nonlinear program (docs/algorithm.md,
"Polish").

The table's path is a point in the right basin (which side of the box, when to swing the
pendulum, when to turn). From its controls, the same discrete problem is solved locally:

    minimise    J = sum_k dt*(theta_dot_k^2 + w*phi_dot_k^2)               (eq. 19)
    subject to  s_{k+1} = step(s_k, u_k)                                    (eq. 10-11 or 2)
                every state bound of the table at stages 1..N (box and heading on a workspace
                table, the grid's extent on a relative one; the pendulum's angle on both),
                in a room each stage's segment clear of the obstacles (``solver.model.room``),
                the control bounds, and the last position equal to the goal

over the continuous controls (single shooting, ``solver.nlp.shooting``: exact derivatives of
``solver.model.dynamics.step`` itself), by ``solver.nlp.sqp``: an SQP with the Lagrangian's exact
Hessian and each step's QP by ``solver.nlp.qp``, ~3-6 iterations from a table's plan; where its
linearised constraints are inconsistent (far from feasible), a feasibility restoration; the
elastic SQP, which ends at a point of least violation, where any feasible plan is sought. It
is one compiled call that releases the GIL. ``benchmarks/polish.py`` compares it with IPOPT and
SciPy's SLSQP on the same plans.

``solver.plan.strategy`` decides which seeds are polished and how, and re-checks each result
exactly (re-simulated by ``solver.model.dynamics.step``: goal within tolerance, every state and
control in bounds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solver.model.config import State
from solver.model.dynamics import Problem
from solver.nlp.shooting import bounds
from solver.nlp.sqp import CONVERGED, ITERATIONS_PER_STAGE, PLAIN, STATUS, optimise


@dataclass(frozen=True)
class Polished:
    """A polish's result: the controls (n, 2) it ended at and how it got there."""

    controls: np.ndarray
    cost: float
    converged: bool
    iterations: int
    kkt_residual: float
    max_violation: float
    status: str


def polish(
    p: Problem,
    start: State,
    controls: np.ndarray,
    elastic: int = PLAIN,
    known: np.ndarray | None = None,
    restore: bool = True,
    iterations_per_stage: int = ITERATIONS_PER_STAGE,
) -> Polished:
    """The discrete problem from ``start`` over ``len(controls)`` stages solved locally from
    ``controls`` (module docstring), in the table's frame (its goal, its bounds), by
    ``solver.nlp.sqp.optimise`` (``elastic``: PLAIN or the elastic SQP alone, as there; it stops,
    not converged, where it comes close to the ``known`` optimum's controls; ``restore``:
    whether a failed QP restores feasibility first; ``iterations_per_stage``: the SQP's
    iteration limit per stage)."""
    z0 = np.asarray(controls, dtype=np.float64).reshape(-1)
    limits = bounds(p, len(controls))
    joined = np.empty(0) if known is None else np.asarray(known, dtype=np.float64).reshape(-1)
    z, cost, status, iterations, kkt, violation = optimise(
        z0, np.asarray(start, float), p, limits, elastic, joined, restore, iterations_per_stage
    )
    return Polished(
        z.reshape(-1, 2), float(cost), status == CONVERGED, int(iterations), float(kkt),
        float(violation), STATUS[status],
    )  # fmt: skip
