"""Polish: the table's plan made locally optimal by a nonlinear program (docs/algorithm.md,
"Polish").

The table's path is a point in the right basin (which side of the box, when to swing the
pendulum, when to turn). From its controls, the same discrete problem is solved locally:

    minimise    J = sum_k dt*(theta_dot_k^2 + w*phi_dot_k^2)               (eq. 19)
    subject to  s_{k+1} = step(s_k, u_k)                                    (eq. 10-11 or 2)
                every state bound of the table at stages 1..N (box and heading on a workspace
                table, the grid's extent on a relative one; the pendulum's angle on both),
                in a room each stage's segment clear of the obstacles (``solver.room``),
                the control bounds, and the last position equal to the goal

over the continuous controls (single shooting, ``solver.shooting``: exact derivatives of
``solver.model.step`` itself), by ``solver.sqp``: an SQP with the Lagrangian's exact Hessian
and each step's QP by ``solver.qp``, ~3-6 iterations from a table's plan; where its
linearised constraints are inconsistent (far from feasible), a feasibility restoration and
the elastic SQP. It is one compiled call that releases the GIL. ``benchmarks/polish.py``
compares it with IPOPT and SciPy's SLSQP on the same plans.

``polished`` turns a closed-loop ``Path`` into the polished one: the result is re-simulated by
``solver.model.step`` and re-checked exactly (goal within tolerance, every state and control in
bounds); a polish that does not converge or fails that check leaves the table's path, with
``refined: false`` and the reason.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from typing import Any

import numpy as np

from solver.cores import each
from solver.model import Problem
from solver.policy import reoptimised
from solver.rollout import Path, State, alternatives, simulated
from solver.room import DISC
from solver.shooting import bounds
from solver.sqp import (
    CONVERGED,
    ELASTIC,
    LAST_RESORT,
    PLAIN,
    QUICK_STATIONARY,
    STATIONARY,
    STATUS,
    solve,
)
from solver.table import Table

# Restarts (``polished``): a polished plan dearer than the table's estimate at its start by
# more than SUSPECT is restarted from ALTERNATIVES other first controls and PERTURBED
# perturbations of the table's controls (noise of PERTURBATION_SCALES of each range); every
# plan (in a room, every restarted one) then from its manoeuvres moved one stage earlier,
# while that gains.
SUSPECT = 0.05
ALTERNATIVES = 16
# At most SHIFT_ROUNDS rounds of shifted manoeuvres (1,500 default starts: 951 ran one, 22
# two, 4 three, the last of each finding no gain).
SHIFT_ROUNDS = 4
# Where no polish passes at a start the table deems feasible or unreachable by less than
# NEAR_MISS (its level set's units, m or rad), the table path's own manoeuvres are shifted
# (``_shifted``; a wider gate makes more unreachable starts pay for rounds that reach none).
NEAR_MISS = 0.002
PERTURBED = 16
PERTURBATION_SCALES = (0.1, 0.25)
PERTURBATION_SEED = 20261216
# A room's restart also polishes each seed with the obstacles grown from points: these scales
# first (``grown_polish``).
GROWTH = (0.0, 0.25, 0.5, 0.75)
PAST_DEADLINE = "the request's planning time was spent"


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


def grown_polish(
    p: Problem, start: State, controls: np.ndarray, deadline: float | None = None
) -> Polished:
    """``polish`` with a room's obstacles (and their clearance) first shrunk about their
    centres to each scale of ``GROWTH`` in turn, each polish from the last one's controls,
    then as they are: a continuation that finds a manoeuvre where there is room and squeezes
    it into the room as it is. It stops, not converged, where a step would begin past
    ``deadline`` (``time.monotonic()``)."""
    for scale in GROWTH:
        if _past(deadline):
            break
        controls = polish(_shrunk(p, scale), start, controls).controls
    if _past(deadline):
        return Polished(controls, math.inf, False, 0, math.inf, math.inf, PAST_DEADLINE)
    return polish(p, start, controls)


def _past(deadline: float | None) -> bool:
    return deadline is not None and time.monotonic() >= deadline


def _shrunk(p: Problem, scale: float) -> Problem:
    """``p`` with each obstacle's clearance zone scaled about its centre by ``scale``."""
    rows = p.obstacles.copy()
    for row in rows:
        if row[0] == DISC:
            row[3] *= scale
            continue
        for lo, hi in ((1, 3), (2, 4)):
            centre = (row[lo] + row[hi]) / 2
            row[lo] = centre + (row[lo] - centre) * scale
            row[hi] = centre + (row[hi] - centre) * scale
    return p._replace(obstacles=rows, clearance_m=p.clearance_m * scale)


def polish(
    p: Problem,
    start: State,
    controls: np.ndarray,
    elastic: int = LAST_RESORT,
    known: np.ndarray | None = None,
    stationary: float = STATIONARY,
) -> Polished:
    """The discrete problem from ``start`` over ``len(controls)`` stages solved locally from
    ``controls`` (module docstring), in the table's frame (its goal, its bounds), by
    ``solver.sqp.solve`` (``elastic``: how it uses the elastic SQP, as there; it stops, not
    converged, where it comes close to the ``known`` optimum's controls; its elastic SQP at a
    point of least violation by ``stationary``)."""
    z0 = np.asarray(controls, dtype=np.float64).reshape(-1)
    limits = bounds(p, len(controls))
    joined = np.empty(0) if known is None else np.asarray(known, dtype=np.float64).reshape(-1)
    z, cost, status, iterations, kkt, violation = solve(
        z0, np.asarray(start, float), p, limits, elastic, joined, stationary
    )
    return Polished(
        z.reshape(-1, 2), float(cost), status == CONVERGED, int(iterations), float(kkt),
        float(violation), STATUS[status],
    )  # fmt: skip


def polished(table: Table, candidates: list[Path], deadline: float | None = None) -> Path:
    """The cheapest of ``candidates`` (closed loops from one start in ``table``'s frame, the
    table's answer first) polished (module docstring) that converges and passes the exact
    re-check, with the first's cost as ``table_cost``; else the first, with the reason. Either
    way ``feasible`` is what the answer shows: it reaches the goal with every state and control
    in bounds.

    Where the table deems the start feasible but the best polished plan costs more than
    ``SUSPECT`` above the table's estimate there (or none passes), the interpolated cost-to-go
    broke its promise and the plan may sit in the wrong basin: the polish restarts from
    ``ALTERNATIVES`` other first controls followed by the rule (``solver.rollout.alternatives``)
    and ``PERTURBED`` seeded perturbations of the table's controls, and keeps the cheapest.
    Every plan, restarted or not, is then polished again from its manoeuvres moved one stage
    earlier (``_earlier``), while that makes it cheaper (at most ``SHIFT_ROUNDS`` rounds: a
    polish moves a manoeuvre within its stage, never across); in a room, where a polish costs
    ~10x more, a restarted plan only. Where no polish passes and the table deems the start
    feasible or unreachable by less than ``NEAR_MISS``, the table path's own manoeuvres are
    shifted. Each of these polishes stops where it comes within ``solver.sqp.JOIN_RADIUS`` of
    the best plan so far (it would end there: the same plans for less CPU). Without
    obstacles a restart's polishes go without the elastic SQP (``solver.sqp.PLAIN``), and only
    where none of them gives a plan either, the elastic SQP alone from the perturbed seeds (a
    feasibility search): on the 55 restarts of 500 default starts that kept every plan and
    gain at ~20 % less time. In a room (its clearance rows' linearisations often inconsistent)
    that lost gains: there every polish keeps the elastic SQP as its last resort, and the
    candidates' and the alternatives' seeds are polished again with the obstacles grown from
    points (``grown_polish``), which finds ways through gaps the seeds' own polishes squeeze
    shut (the perturbed seeds are not grown: little gain for much more time; the figures in
    docs/benchmarks.md). The restarts and shifts begin no polish past ``deadline``
    (``time.monotonic()``; None: none): the answer is the best plan by then."""
    first = candidates[0]
    kept = replace(first, table_cost=first.cost, feasible=first.good)  # the verdict: as shown
    stage = table.cfg.stages - len(first.theta_dot)
    start = (first.x[0], first.y[0], first.psi[0], first.phi[0])
    _, _, estimate, v = reoptimised(table, stage, start)
    seeds = _distinct([_controls(path) for path in candidates])
    best, optimality, note = _best(
        table, first, seeds, partial(polish, stationary=QUICK_STATIONARY)
    )
    if optimality is not None:
        kept = replace(kept, optimality=optimality)
    restarted = broke_promise(v, estimate, None if best is None else best.cost)
    if restarted:
        others = _distinct(alternatives(table, first, ALTERNATIVES), seeds)
        perturbed = _distinct(_perturbed(table.problem, _controls(first)), seeds + others)
        elastic = restart_elastic(table.problem)
        restart = partial(polish, elastic=elastic, known=_known(best))
        again, _, _ = _best(table, first, others + perturbed, restart, deadline)
        if again is None and best is None and elastic == PLAIN:
            feasibility = partial(polish, elastic=ELASTIC)
            again, _, _ = _best(table, first, perturbed, feasibility, deadline)
        if again is not None and (best is None or again.cost < best.cost):
            best = again
        if elastic == LAST_RESORT:  # a room: the rule's and the alternatives' seeds, grown
            grow = partial(grown_polish, deadline=deadline)
            grown, _, _ = _best(table, first, seeds + others, grow, deadline)
            if grown is not None and (best is None or grown.cost < best.cost):
                best = grown
    # where nothing passed, the table path's manoeuvres if the table (nearly) calls the start
    # reachable; else the best plan's, in a room a restarted one's only
    obstacles = table.problem.obstacles.shape[0] > 0
    if (v <= NEAR_MISS) if best is None else (restarted or not obstacles):
        best = _shifted(table, first, best, None if best is None else deadline)  # (a search)
    if best is None:
        return replace(kept, refined=False, refine_note=note)
    if first.good and best.cost > first.cost:
        return replace(kept, refine_note="the polished plan costs more than the table's")
    return best


def _shifted(table: Table, first: Path, best: Path | None, deadline: float | None) -> Path | None:
    """``best`` polished again from its manoeuvres moved one stage earlier (``_earlier``),
    round after round while that makes it cheaper (at most ``SHIFT_ROUNDS``), each polish
    stopping where it joins ``best``; where ``best`` is None (no polish passed), the first
    round shifts the table's own path (``first``) and polishes by the plain SQP, which gives up
    early where it fails (200 room starts: 15-30 ms where nothing passes, 80-190 ms with the
    elastic SQP's last resort)."""
    for _ in range(SHIFT_ROUNDS):
        elastic = PLAIN if best is None else restart_elastic(table.problem)
        shifted = partial(polish, elastic=elastic, known=_known(best))
        seeds = _distinct(_earlier(_controls(first if best is None else best)))
        earlier, _, _ = _best(table, first, seeds, shifted, deadline)
        if earlier is None or (best is not None and earlier.cost >= best.cost):
            break
        best = earlier
    return best


def restart_elastic(p: Problem) -> int:
    """How a restart's polishes use the elastic SQP (``polished``): as the last resort in a
    room, not at all without obstacles."""
    return LAST_RESORT if p.obstacles.shape[0] else PLAIN


def broke_promise(v: float, estimate: float, cost: float | None) -> bool:
    """Whether ``polished`` restarts: the table deems the start feasible (``v <= 0`` there)
    but the best polished plan's ``cost`` (None where none passed) is more than ``SUSPECT``
    above the table's ``estimate``, or there is none."""
    return v <= 0.0 and (cost is None or cost > (1 + SUSPECT) * estimate)


def _controls(path: Path) -> np.ndarray:
    return np.column_stack([path.theta_dot, path.phi_dot])


def _known(best: Path | None) -> np.ndarray | None:
    """The controls a restart's polishes stop near (``polish``'s ``known``): the best plan's
    so far, where there is one; a polish that would end there cannot improve on it."""
    return None if best is None else _controls(best)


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


def _earlier(controls: np.ndarray) -> list[np.ndarray]:
    """``controls`` with each stage's control in turn deleted and the last one repeated: the
    same manoeuvres from that stage on, one stage earlier (a polish moves a manoeuvre within
    its stage, never across stages)."""
    return [
        np.vstack([np.delete(controls, j, axis=0), controls[-1:]]) for j in range(len(controls) - 1)
    ]


def _best(
    table: Table,
    first: Path,
    seeds: list[np.ndarray],
    polish_one: Callable[[Problem, State, np.ndarray], Polished],
    deadline: float | None = None,
) -> tuple[Path | None, dict[str, Any] | None, str]:
    """The cheapest polish by ``polish_one`` (``polish`` or ``grown_polish``) from ``seeds``
    (controls from ``first``'s start; those not begun by ``deadline`` skipped) that converges
    and passes the exact re-check, as a refined path; the first seed's optimality; the reason
    the last one failed, for an answer with none."""
    start = (first.x[0], first.y[0], first.psi[0], first.phi[0])
    best, optimality, note = None, None, "the polish did not converge"
    polishes = each(lambda seed: polish_one(table.problem, start, seed), seeds, deadline)
    for i, result in enumerate(polishes):
        if result is None:  # past the deadline
            continue
        report = {
            "converged": result.converged,
            "iterations": result.iterations,
            "kkt_residual": result.kkt_residual,
            "max_violation": result.max_violation,
        }
        if i == 0:
            optimality = report
        if not result.converged:
            note = f"the polish did not converge ({result.status})"
            continue
        if best is not None and result.cost >= best.cost:  # it cannot be kept: not re-checked
            continue
        candidate = simulated(table, first, [(float(a), float(b)) for a, b in result.controls])
        if not candidate.good:
            note = "the polished plan failed the exact re-check"
        elif best is None or candidate.cost < best.cost:
            best = replace(
                candidate, refined=True, feasible=True, table_cost=first.cost, optimality=report
            )
    return best, optimality, note
