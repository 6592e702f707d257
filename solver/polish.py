"""Polish: the table's plan made locally optimal by a nonlinear program (SPEC §3.4).

The table's path is a point in the right basin (which side of the box, when to swing the
pendulum, when to turn). From its controls, the same discrete problem is solved locally:

    minimise    J = sum_k dt*(theta_dot_k^2 + w*phi_dot_k^2)               (eq. 19)
    subject to  s_{k+1} = f(s_k, u_k)                                       (eq. 10-11)
                every state bound of the table at stages 1..N (box and heading on a workspace
                table, the grid's extent on a relative one; the pendulum's angle on both),
                the control bounds, and the last position equal to the goal

over the continuous controls (single shooting: the states are expressions of the controls,
``solver.model.symbolic_step``). CasADi differentiates it exactly (gradient, Jacobian and the
Lagrangian's Hessian) and an SQP (``_Program._sqp``: exact Hessian, qpOASES on each step's
QP, an l1-merit line search) solves it from the plan, in ~3-6 iterations. The SQP needs
consistent linearised constraints; where it fails, from a start the table deems feasible and
from the restarts IPOPT (an interior-point method, with a feasibility restoration) solves it
instead, and from a start the table calls unreachable the elastic SQP (``_Program._sqp``).
``benchmarks/polish.py`` compares the SQP, IPOPT, SLSQP and CasADi's own SQP on the same
plans. The program is built once per (problem, horizon), with the start as a parameter.

``polished`` turns a closed-loop ``Path`` into the polished one: the result is re-simulated by
``solver.model.step`` and re-checked exactly (goal within tolerance, every state and control in
bounds); a polish that does not converge or fails that check leaves the table's path, with
``refined: false`` and the reason.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import io
import os
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from solver.model import Problem, symbolic_step
from solver.policy import reoptimised
from solver.rollout import Path, State, alternatives, simulated
from solver.table import Table

# The SQP's tolerance on the KKT conditions (stationarity relative to the gradient) and on the
# constraints (m, rad); its iteration limit (from a table's plan it converges in ~3-6); the
# shortest step its line search tries; the merit values its non-monotone line search recalls.
TOLERANCE = 1e-9
MAX_ITERATIONS = 30
MIN_STEP = 1e-6
MERIT_MEMORY = 4
ARMIJO = 1e-4
# The elastic SQP (``_Program._sqp``): the slack's price, and the relative decrease of the
# violation below which a step is taken as none (a point of least violation).
ELASTIC_PENALTY = 100.0
STATIONARY = 1e-6
QP_OPTIONS: dict[str, Any] = {"printLevel": "none", "error_on_fail": False}
# IPOPT (interior point, MUMPS), where the SQP fails from a restart (``polished``): slower from a
# plan, surer from a point far from feasible; its barrier parameter starts small.
IPOPT_OPTIONS: dict[str, Any] = {
    "print_time": False,
    "error_on_fail": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": TOLERANCE,
    "ipopt.constr_viol_tol": TOLERANCE,
    "ipopt.max_iter": 60,
    "ipopt.mu_init": 1e-3,
    "ipopt.bound_relax_factor": 0.0,  # states exactly in bounds, not 1e-8 past
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
}
IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
# Restarts (``polished``): a polished plan dearer than the table's estimate at its start by
# more than SUSPECT is restarted from ALTERNATIVES other first controls and PERTURBED
# perturbations of the table's controls (noise of PERTURBATION_SCALES of each range), then
# from the best one's manoeuvres moved one stage earlier.
SUSPECT = 0.05
ALTERNATIVES = 16
PERTURBED = 16
PERTURBATION_SCALES = (0.1, 0.25)
PERTURBATION_SEED = 20261216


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


class _Program:
    """The nonlinear program of one (problem, horizon), built once: the functions an SQP
    iteration evaluates (cost, constraints, their derivatives, the Lagrangian's Hessian) with
    the start as a parameter, and the QP's sparsity."""

    def __init__(self, p: Problem, n: int) -> None:
        import casadi as ca

        z, start = ca.SX.sym("u", 2 * n), ca.SX.sym("start", 4)
        state: Any = tuple(start[i] for i in range(4))
        bounded = [0, 1, 3] if p.psi_periodic else [0, 1, 2, 3]
        lo = (p.x_lo, p.y_lo, p.psi_lo, p.phi_lo)
        hi = (p.x_hi, p.y_hi, p.psi_hi, p.phi_hi)
        cost: Any = 0
        rows: list[Any] = []
        lbg: list[float] = []
        ubg: list[float] = []
        for k in range(n):
            td, pd = z[2 * k], z[2 * k + 1]
            state = symbolic_step(state[0], state[1], state[2], state[3], td, pd, p)
            cost += p.dt_s * (td * td + p.phi_dot_weight * pd * pd)
            rows += [state[a] for a in bounded]
            lbg += [lo[a] for a in bounded]
            ubg += [hi[a] for a in bounded]
        rows += [state[0] - p.goal_x_m, state[1] - p.goal_y_m]
        self.lbg = np.array([*lbg, 0.0, 0.0])
        self.ubg = np.array([*ubg, 0.0, 0.0])
        g = ca.vertcat(*rows)
        self.lbx = np.tile([p.theta_dot_lo, p.phi_dot_lo], n)
        self.ubx = np.tile([p.theta_dot_hi, p.phi_dot_hi], n)
        self.nlp = {"x": z, "p": start, "f": cost, "g": g}
        jacobian = ca.jacobian(g, z)
        lam_g, lam_x = ca.SX.sym("lam_g", g.shape[0]), ca.SX.sym("lam_x", 2 * n)
        hessian, _ = ca.hessian(cost + ca.dot(lam_g, g), z)
        gradient = ca.gradient(cost, z)
        stationarity = gradient + ca.mtimes(jacobian.T, lam_g) + lam_x
        kkt = ca.mmax(ca.fabs(stationarity)) / (1 + ca.mmax(ca.fabs(gradient)))
        self.constraints = ca.Function("constraints", [z, start], [g, jacobian])
        self.iterate = ca.Function(
            "iterate", [z, start, lam_g, lam_x], [cost, gradient, g, jacobian, hessian, kkt]
        )
        self.qp_shape = {"h": hessian.sparsity(), "a": jacobian.sparsity()}
        m, column = g.shape[0], ca.Sparsity.dense(g.shape[0], 1)
        self.elastic_shape = {
            "h": ca.diagcat(hessian.sparsity(), ca.Sparsity(1, 1)),
            "a": ca.vertcat(
                ca.horzcat(jacobian.sparsity(), column), ca.horzcat(jacobian.sparsity(), column)
            ),
        }
        self.slack_columns = (ca.DM.ones(m, 1), -ca.DM.ones(m, 1))
        self.ipopt = ca.nlpsol("polish_ipopt", "ipopt", self.nlp, IPOPT_OPTIONS)
        self.lock = threading.Lock()  # one IPOPT application: one solve at a time

    def solve(self, start: State, controls: np.ndarray, fallback: bool) -> Polished:
        """The SQP from ``controls`` (``_sqp``); where it fails and ``fallback``, IPOPT. Without
        ``fallback``, the elastic SQP where the plain one fails."""
        with self.lock:
            result = self._sqp(start, controls)
            if not result.converged and not fallback:
                result = self._sqp(start, controls, elastic=True)
            if not result.converged and fallback:
                result = self._ipopt(start, controls)
        return result

    def _sqp(self, start: State, controls: np.ndarray, elastic: bool = False) -> Polished:
        """SQP from ``controls``: at each iterate, the QP of the Lagrangian's exact Hessian and
        the linearised constraints (qpOASES, an active-set method, hot-started along this
        solve's iterations); a step along its solution cut back (halving) until the l1 merit
        f + mu*|violation|_1 is below the highest of its last MERIT_MEMORY values by the
        Armijo margin; mu above 1.1 times the largest multiplier, so that the merit is exact.
        It fails where a QP does (linearised constraints inconsistent: far from feasible).

        ``elastic``: each QP's constraints relaxed by one slack priced at ELASTIC_PENALTY
        (``_elastic``: feasible from any point) and the l-infinity merit f + mu*max(violation)
        (mu above 1.1 times the multipliers' sum); it stops at a point of least violation."""
        z = np.clip(np.asarray(controls, dtype=np.float64).reshape(-1), self.lbx, self.ubx)
        lam_g, lam_x = np.zeros(len(self.lbg)), np.zeros(len(z))
        qp = _qp_solver(self.elastic_shape if elastic else self.qp_shape)
        penalty = ELASTIC_PENALTY if elastic else 1.0
        measure = np.max if elastic else np.sum
        recalled: list[float] = []
        at = self._at(z, start, lam_g, lam_x)
        for iteration in range(MAX_ITERATIONS + 1):
            f, gradient, g, jacobian, hessian, kkt, excess = at
            violation = float(np.max(excess))
            if violation <= TOLERANCE and kkt <= TOLERANCE:
                return Polished(z.reshape(-1, 2), f, True, iteration, kkt, violation, "converged")
            if iteration == MAX_ITERATIONS:
                break
            if elastic:
                step = self._elastic(qp, hessian, gradient, jacobian, z, g, penalty)
                if step is not None and step[3] >= (1.0 - STATIONARY) * violation > 0.0:
                    status = "a least violation: no step reduces it"
                    return Polished(z.reshape(-1, 2), f, False, iteration, kkt, violation, status)
            else:
                step = self._plain(qp, hessian, gradient, jacobian, z, g)
            if step is None:
                status = "the QP failed"
                return Polished(z.reshape(-1, 2), f, False, iteration, kkt, violation, status)
            d, qp_lam_g, qp_lam_x, _ = step
            dual = np.sum if elastic else np.max  # the dual norm of the merit's
            penalty = max(penalty, 1.1 * float(dual(np.abs(qp_lam_g))))
            merit = f + penalty * float(measure(excess))
            slope = min(float(gradient @ d) - penalty * float(measure(excess)), 0.0)
            recalled = [*recalled[-(MERIT_MEMORY - 1) :], merit]
            t = 1.0
            while True:
                trial = np.clip(z + t * d, self.lbx, self.ubx)
                trial_lam_g = lam_g + t * (qp_lam_g - lam_g)
                trial_lam_x = lam_x + t * (qp_lam_x - lam_x)
                at = self._at(trial, start, trial_lam_g, trial_lam_x)
                if at[0] + penalty * float(measure(at[6])) <= max(recalled) + ARMIJO * t * slope:
                    break
                t *= 0.5
                if t < MIN_STEP:
                    status = "the line search failed"
                    return Polished(z.reshape(-1, 2), f, False, iteration, kkt, violation, status)
            z, lam_g, lam_x = trial, trial_lam_g, trial_lam_x
        status = "the iteration limit was reached"
        return Polished(z.reshape(-1, 2), f, False, MAX_ITERATIONS, kkt, violation, status)

    def _at(
        self, z: np.ndarray, start: State, lam_g: np.ndarray, lam_x: np.ndarray
    ) -> tuple[Any, ...]:
        """At ``z`` with multipliers ``lam_g``, ``lam_x``: the cost, its gradient, the
        constraints, their Jacobian and the Lagrangian's Hessian (CasADi matrices, for the
        QP), the KKT residual and each constraint's excess over its bounds."""
        f, gradient, g, jacobian, hessian, kkt = self.iterate(z, start, lam_g, lam_x)
        g = np.array(g.nonzeros())
        excess = np.maximum(self.lbg - g, 0.0) + np.maximum(g - self.ubg, 0.0)
        return float(f), np.array(gradient.nonzeros()), g, jacobian, hessian, float(kkt), excess

    def _plain(
        self, qp: Any, h: Any, q: np.ndarray, a: Any, z: np.ndarray, g: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
        """The step's QP (min 1/2 d'hd + q'd, lbx - z <= d <= ubx - z, lbg - g <= a d <=
        ubg - g) by ``qp``: the step, its multipliers and no slack; None where it fails."""
        with _stdout_silenced():  # qpOASES prints its errors to stdout, whatever its options
            found = qp(
                h=h, g=q, a=a, lbx=self.lbx - z, ubx=self.ubx - z, lba=self.lbg - g,
                uba=self.ubg - g,
            )  # fmt: skip
        if not qp.stats()["success"]:
            return None
        x, lam_a, lam_x = (np.array(found[k].nonzeros()) for k in ("x", "lam_a", "lam_x"))
        return x, lam_a, lam_x, 0.0

    def _elastic(
        self, qp: Any, h: Any, q: np.ndarray, a: Any, z: np.ndarray, g: np.ndarray, penalty: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
        """The step's QP with its linearised constraints relaxed by one slack s >= 0 priced at
        ``penalty`` (lbg - g <= a d + s, a d - s <= ubg - g): feasible from any point, its step
        a descent direction of the l-infinity merit. The step, its multipliers and the slack
        (the violation it leaves, to first order); None where qpOASES fails."""
        import casadi as ca

        n, m = len(z), len(g)
        lower, upper = (ca.horzcat(a, column) for column in self.slack_columns)
        with _stdout_silenced():  # qpOASES prints its errors to stdout, whatever its options
            found = qp(
                h=ca.diagcat(h, ca.DM(1, 1)), g=np.append(q, penalty), a=ca.vertcat(lower, upper),
                lbx=np.append(self.lbx - z, 0.0), ubx=np.append(self.ubx - z, np.inf),
                lba=np.concatenate([self.lbg - g, np.full(m, -np.inf)]),
                uba=np.concatenate([np.full(m, np.inf), self.ubg - g]),
            )  # fmt: skip
        if not qp.stats()["success"]:
            return None
        x, lam_a, lam_x = (np.array(found[k].nonzeros()) for k in ("x", "lam_a", "lam_x"))
        return x[:n], lam_a[:m] + lam_a[m:], lam_x[:n], float(x[n])

    def _ipopt(self, start: State, controls: np.ndarray) -> Polished:
        """IPOPT from ``controls``: its feasibility restoration gets far from feasible points."""
        z0 = np.clip(np.asarray(controls, dtype=np.float64).reshape(-1), self.lbx, self.ubx)
        found = self.ipopt(x0=z0, p=start, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        stats = self.ipopt.stats()
        z = np.clip(np.array(found["x"].nonzeros()), self.lbx, self.ubx)
        g = np.array(found["g"].nonzeros())
        violation = float(max(0.0, np.max(self.lbg - g), np.max(g - self.ubg)))
        kkt = float(self.iterate(z, start, found["lam_g"], found["lam_x"])[5])
        converged = stats["return_status"] in IPOPT_SUCCESS and violation <= 10 * TOLERANCE
        status = f"IPOPT: {stats['return_status']}"
        return Polished(
            z.reshape(-1, 2), float(found["f"]), converged, int(stats["iter_count"]), kkt,
            violation, status,
        )  # fmt: skip


def _qp_solver(shape: dict[str, Any]) -> Any:
    """A new qpOASES QP solver (CasADi's ``conic``) of ``shape``: one per solve, since CasADi
    hot-starts qpOASES from the QP it solved last, a failed one or another solve's (an answer
    would depend on the ones before it)."""
    import casadi as ca

    with _stdout_silenced():  # qpOASES prints its licence to stdout for every solver it makes
        return ca.conic("step", "qpoases", shape, QP_OPTIONS)


@contextlib.contextmanager
def _stdout_silenced() -> Iterator[None]:
    """The process's stdout, Python's ``sys.stdout`` and file descriptor 1 (where C libraries
    print), sent nowhere, one thread at a time; the service writes nothing there (its logs go
    to stderr)."""
    with _SILENCE, contextlib.redirect_stdout(io.StringIO()):  # CasADi prints through Python
        _LIBC.fflush(None)
        saved = os.dup(1)
        try:
            os.dup2(_NULL, 1)
            yield
        finally:
            _LIBC.fflush(None)  # what C's stdio buffered meanwhile goes to the null device too
            os.dup2(saved, 1)
            os.close(saved)


_SILENCE = threading.Lock()
_NULL = os.open(os.devnull, os.O_WRONLY)
_LIBC = ctypes.CDLL(None)


@functools.cache
def _program(p: Problem, n: int) -> _Program:
    return _Program(p, n)


def polish(p: Problem, start: State, controls: np.ndarray, fallback: bool = False) -> Polished:
    """The discrete problem from ``start`` over ``len(controls)`` stages solved locally from
    ``controls`` (module docstring), in the table's frame: its goal, its bounds; by the SQP,
    and where it fails and ``fallback``, by IPOPT."""
    return _program(p, len(controls)).solve(start, controls, fallback)


def polished(table: Table, candidates: list[Path]) -> Path:
    """The cheapest of ``candidates`` (closed loops from one start in ``table``'s frame, the
    table's answer first) polished (module docstring) that converges and passes the exact
    re-check, with the first's cost as ``table_cost``; else the first, with the reason. Either
    way ``feasible`` is what the answer shows: it reaches the goal with every state and control
    in bounds.

    Where the table deems the start feasible but the best polished plan costs more than
    ``SUSPECT`` above the table's estimate there (or none passes), the interpolated cost-to-go
    broke its promise and the plan may sit in the wrong basin: the polish restarts from
    ``ALTERNATIVES`` other first controls followed by the rule (``solver.rollout.alternatives``)
    and ``PERTURBED`` seeded perturbations of the table's controls, then from the best plan's
    manoeuvres moved one stage earlier (``_earlier``), and keeps the cheapest."""
    first = candidates[0]
    kept = replace(first, table_cost=first.cost, feasible=first.good)  # the verdict: as shown
    stage = table.cfg.stages - len(first.theta_dot)
    start = (first.x[0], first.y[0], first.psi[0], first.phi[0])
    _, _, estimate, v = reoptimised(table, stage, start)
    seeds = _distinct([_controls(path) for path in candidates])
    best, optimality, note = _best(table, first, seeds, fallback=v <= 0.0)
    if optimality is not None:
        kept = replace(kept, optimality=optimality)
    if v <= 0.0 and (best is None or best.cost > (1 + SUSPECT) * estimate):
        restarts = [_controls(path) for path in alternatives(table, first, ALTERNATIVES)]
        restarts += _perturbed(table.problem, _controls(first))
        again, _, _ = _best(table, first, _distinct(restarts, seeds), fallback=True)
        if again is not None and (best is None or again.cost < best.cost):
            best = again
        if best is not None:
            earlier, _, _ = _best(table, first, _distinct(_earlier(_controls(best))), fallback=True)
            if earlier is not None and earlier.cost < best.cost:
                best = earlier
    if best is None:
        return replace(kept, refined=False, refine_note=note)
    if first.good and best.cost > first.cost:
        return replace(kept, refine_note="the polished plan costs more than the table's")
    return best


def _controls(path: Path) -> np.ndarray:
    return np.column_stack([path.theta_dot, path.phi_dot])


def _distinct(seeds: list[np.ndarray], tried: Sequence[np.ndarray] = ()) -> list[np.ndarray]:
    """``seeds`` less repeats and those in ``tried``, in order."""
    kept: list[np.ndarray] = []
    for u in seeds:
        if not any(np.array_equal(u, other) for other in [*tried, *kept]):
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
    table: Table, first: Path, seeds: list[np.ndarray], fallback: bool
) -> tuple[Path | None, dict[str, Any] | None, str]:
    """The cheapest polish from ``seeds`` (controls from ``first``'s start) that converges and
    passes the exact re-check, as a refined path; the first seed's optimality; the reason the
    last one failed, for an answer with none."""
    start = (first.x[0], first.y[0], first.psi[0], first.phi[0])
    best, optimality, note = None, None, "the polish did not converge"
    for i, seed in enumerate(seeds):
        result = polish(table.problem, start, seed, fallback)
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
        candidate = simulated(table, first, [(float(a), float(b)) for a, b in result.controls])
        if not candidate.good:
            note = "the polished plan failed the exact re-check"
        elif best is None or candidate.cost < best.cost:
            best = replace(
                candidate, refined=True, feasible=True, table_cost=first.cost, optimality=report
            )
    return best, optimality, note
