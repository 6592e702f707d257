"""The true optimum of the discrete problem, by a nonlinear program: the yardstick of SPEC §3.

Decision variables: the N controls, continuous within their bounds. Objective: eq. 19.
Constraints: every state after stage 0 inside the state bounds, and the last position exactly
on the goal. For a relative table only phi is bounded: no box, a periodic heading (its goal is
the origin of the frame the start is given in). Solved by SciPy's SLSQP from several initial
guesses (seeded random ones, a few constant ones, and any warm starts the caller gives), best
feasible kept. Needs SciPy (a dev dependency); used by the tests and the accuracy benchmark,
never by builds or the service.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from solver.config import Config
from solver.model import BOUND_TOLERANCE

FEASIBILITY_TOLERANCE = 1e-7


@dataclass(frozen=True)
class Optimum:
    feasible: bool
    cost: float
    controls: np.ndarray  # (N, 2): theta_dot, phi_dot
    tries: int


def _trajectory(
    cfg: Config, start: Sequence[float], u: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """States (N+1, 4) under controls u (N, 2) and their sensitivities d state_k / d u,
    shape (N+1, 4, 2N), by forward propagation of eq. 10-11 written out again here."""
    return _propagate(
        np.asarray(start, dtype=np.float64), np.ascontiguousarray(u, dtype=np.float64),
        cfg.radius_m * cfg.dt_s, cfg.dt_s,
    )  # fmt: skip


@numba.njit(cache=True)
def _propagate(start, u, rdt, dt_s):
    n = u.shape[0]
    states = np.empty((n + 1, 4))
    sens = np.zeros((n + 1, 4, 2 * n))
    states[0] = start
    for k in range(n):
        x, y, psi, phi = states[k]
        td, pd = u[k, 0], u[k, 1]
        cf, sf, cp, sp = np.cos(phi), np.sin(phi), np.cos(psi), np.sin(psi)
        states[k + 1, 0] = x + rdt * (-td * cf * sp + pd * cp)
        states[k + 1, 1] = y + rdt * (td * cf * cp + pd * sp)
        states[k + 1, 2] = psi - dt_s * td * sf
        states[k + 1, 3] = phi + dt_s * pd
        # d f / d (x, y, psi, phi) applied to the sensitivities so far
        d_x_psi, d_x_phi = rdt * (-td * cf * cp - pd * sp), rdt * td * sf * sp
        d_y_psi, d_y_phi = rdt * (-td * cf * sp + pd * cp), -rdt * td * sf * cp
        d_psi_phi = -dt_s * td * cf
        for j in range(2 * k):
            s_psi, s_phi = sens[k, 2, j], sens[k, 3, j]
            sens[k + 1, 0, j] = sens[k, 0, j] + d_x_psi * s_psi + d_x_phi * s_phi
            sens[k + 1, 1, j] = sens[k, 1, j] + d_y_psi * s_psi + d_y_phi * s_phi
            sens[k + 1, 2, j] = s_psi + d_psi_phi * s_phi
            sens[k + 1, 3, j] = s_phi
        # d f / d (theta_dot, phi_dot) of this stage
        sens[k + 1, 0, 2 * k], sens[k + 1, 0, 2 * k + 1] = -rdt * cf * sp, rdt * cp
        sens[k + 1, 1, 2 * k], sens[k + 1, 1, 2 * k + 1] = rdt * cf * cp, rdt * sp
        sens[k + 1, 2, 2 * k] = -dt_s * sf
        sens[k + 1, 3, 2 * k + 1] = dt_s
    return states, sens


def optimum(
    cfg: Config,
    start: Sequence[float],
    guesses: int = 8,
    seed: int = 0,
    warm_starts: Sequence[np.ndarray] = (),
    max_iterations: int = 300,
) -> Optimum:
    """Best feasible solution of the nonlinear program from ``start`` (module docstring)."""
    from scipy.optimize import minimize

    n = cfg.stages
    (td_b, pd_b) = cfg.control_bounds
    # the model's bounds hold to BOUND_TOLERANCE of their width (solver.model.violation)
    bounded = [3] if cfg.relative else [0, 1, 2, 3]
    lo = np.array(
        [cfg.state_bounds[i].lo - BOUND_TOLERANCE * cfg.state_bounds[i].width for i in bounded]
    )
    hi = np.array(
        [cfg.state_bounds[i].hi + BOUND_TOLERANCE * cfg.state_bounds[i].width for i in bounded]
    )
    goal = np.array(cfg.goal)
    w = cfg.phi_dot_weight

    def objective(z: np.ndarray) -> float:
        u = z.reshape(n, 2)
        return float(cfg.dt_s * np.sum(u[:, 0] ** 2 + w * u[:, 1] ** 2))

    def gradient(z: np.ndarray) -> np.ndarray:
        u = z.reshape(n, 2)
        return (2 * cfg.dt_s * np.stack([u[:, 0], w * u[:, 1]], axis=1)).reshape(-1)

    memo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def trajectory(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = z.tobytes()
        if key not in memo:
            memo.clear()
            memo[key] = _trajectory(cfg, start, z.reshape(n, 2))
        return memo[key]

    def terminal(z: np.ndarray) -> np.ndarray:
        return trajectory(z)[0][-1, :2] - goal

    def terminal_jac(z: np.ndarray) -> np.ndarray:
        return trajectory(z)[1][-1, :2]

    def inside(z: np.ndarray) -> np.ndarray:
        s = trajectory(z)[0][1:, bounded]
        return np.concatenate([(s - lo).ravel(), (hi - s).ravel()])

    def inside_jac(z: np.ndarray) -> np.ndarray:
        d = trajectory(z)[1][1:, bounded].reshape(-1, 2 * n)
        return np.concatenate([d, -d])

    rng = np.random.default_rng(seed)
    initial = [np.asarray(u, dtype=float).reshape(-1) for u in warm_starts]
    for td in np.linspace(td_b.lo, td_b.hi, 4)[1:]:
        initial.append(np.tile([td, 0.0], n))
    while len(initial) < guesses + len(warm_starts):
        initial.append(
            np.column_stack(
                [rng.uniform(td_b.lo, td_b.hi, n), rng.uniform(pd_b.lo, pd_b.hi, n)]
            ).reshape(-1)
        )
    bounds = [(td_b.lo, td_b.hi), (pd_b.lo, pd_b.hi)] * n
    constraints = [
        {"type": "eq", "fun": terminal, "jac": terminal_jac},
        {"type": "ineq", "fun": inside, "jac": inside_jac},
    ]

    best: Optimum | None = None

    def keep(z: np.ndarray) -> None:
        nonlocal best
        violation = max(np.abs(terminal(z)).max(), max(0.0, -inside(z).min()))
        if violation <= FEASIBILITY_TOLERANCE and (best is None or objective(z) < best.cost):
            best = Optimum(True, objective(z), z.reshape(n, 2), len(initial))

    lower, upper = [b[0] for b in bounds], [b[1] for b in bounds]
    for index, z0 in enumerate(initial):
        z0 = np.clip(z0, lower, upper)
        if index < len(warm_starts):  # a feasible warm start is a solution in its own right
            keep(z0)
        result = minimize(
            objective, z0, jac=gradient, method="SLSQP", bounds=bounds, constraints=constraints,
            options={"maxiter": max_iterations, "ftol": 1e-12},
        )  # fmt: skip
        keep(result.x)
    if best is None:
        return Optimum(False, float("inf"), np.zeros((n, 2)), len(initial))
    return best
