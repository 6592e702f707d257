"""The true optimum of the discrete problem, by a nonlinear program: the yardstick of SPEC §3.

Decision variables: the N controls, continuous within their bounds. Objective: eq. 19.
Constraints: every state after stage 0 inside the state bounds, and the last position exactly
on the goal. Solved by SciPy's SLSQP from several initial guesses (seeded random ones, a few
constant ones, and any warm starts the caller gives), best feasible kept. Needs SciPy (a dev
dependency); used by the tests and the accuracy benchmark, never by builds or the service.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from solver.config import Config
from solver.reference import reference_step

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
    """States (N+1, 4) under controls u (N, 2), by the NumPy reference of eq. 10-11, and their
    sensitivities d state_k / d u, shape (N+1, 4, 2N), by forward propagation."""
    n, rdt, dt_s = cfg.stages, cfg.radius_m * cfg.dt_s, cfg.dt_s
    states = np.empty((n + 1, 4))
    sens = np.zeros((n + 1, 4, 2 * n))
    states[0] = start
    for k in range(n):
        x, y, psi, phi = states[k]
        td, pd = u[k]
        states[k + 1] = reference_step(cfg, x, y, psi, phi, td, pd)
        cf, sf, cp, sp = np.cos(phi), np.sin(phi), np.cos(psi), np.sin(psi)
        d_state = np.array(
            [
                [1, 0, rdt * (-td * cf * cp - pd * sp), rdt * td * sf * sp],
                [0, 1, rdt * (-td * cf * sp + pd * cp), -rdt * td * sf * cp],
                [0, 0, 1, -dt_s * td * cf],
                [0, 0, 0, 1],
            ]
        )
        d_control = np.array(
            [[-rdt * cf * sp, rdt * cp], [rdt * cf * cp, rdt * sp], [-dt_s * sf, 0], [0, dt_s]]
        )
        sens[k + 1] = d_state @ sens[k]
        sens[k + 1][:, 2 * k : 2 * k + 2] += d_control
    return states, sens


def optimum(
    cfg: Config,
    start: Sequence[float],
    guesses: int = 8,
    seed: int = 0,
    warm_starts: Sequence[np.ndarray] = (),
) -> Optimum:
    """Best feasible solution of the nonlinear program from ``start`` (module docstring)."""
    from scipy.optimize import minimize

    n = cfg.stages
    (td_b, pd_b) = cfg.control_bounds
    lo = np.array([b.lo for b in cfg.state_bounds])
    hi = np.array([b.hi for b in cfg.state_bounds])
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
        s = trajectory(z)[0][1:]
        return np.concatenate([(s - lo).ravel(), (hi - s).ravel()])

    def inside_jac(z: np.ndarray) -> np.ndarray:
        d = trajectory(z)[1][1:].reshape(-1, 2 * n)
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
    for z0 in initial:
        result = minimize(
            objective,
            np.clip(z0, [b[0] for b in bounds], [b[1] for b in bounds]),
            jac=gradient,
            method="SLSQP",
            bounds=bounds,
            constraints=constraints,
            options={"maxiter": 300, "ftol": 1e-12},
        )
        z = result.x
        violation = max(np.abs(terminal(z)).max(), max(0.0, -inside(z).min()))
        if violation <= FEASIBILITY_TOLERANCE and (best is None or objective(z) < best.cost):
            best = Optimum(True, objective(z), z.reshape(n, 2), len(initial))
    if best is None:
        return Optimum(False, float("inf"), np.zeros((n, 2)), len(initial))
    return best
