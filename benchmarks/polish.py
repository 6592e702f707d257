"""Which solver polishes: the product's SQP (``solver.nlp.polish``), IPOPT (CasADi's, an interior
point method with exact derivatives of its own) and SciPy's SLSQP (with the product's
derivatives) on the same plans and the same program.

    python benchmarks/polish.py [tables/default.h5] [--cases 100] [--seed 1]

For seeded random admissible starts of a workspace table, the table's path (the feedback
rule's closed loop, as the service polishes it) is polished by each solver. Prints, per solver
over the starts the table deems feasible: the share that converged to a point within 1e-8 of
every constraint, the median and p90 time per polish, the median iterations, and the cost
against the best of them at the same start (median and p90 excess, and how often it is within
1e-6 of the best). IPOPT's program is CasADi's own expressions of ``solver.model.dynamics.step``'s
Python source and that of the compiled functions it calls (numpy's sin and cos on CasADi
symbols), differentiated by CasADi.
"""

from __future__ import annotations

import argparse
import contextlib
import time
import types
from collections.abc import Callable
from typing import Any

import numpy as np

import solver.model.dynamics
from solver.dp.table import open_table
from solver.model.dynamics import Problem
from solver.nlp.polish import polish
from solver.nlp.shooting import bounds, derivatives, evaluate
from solver.plan.rollout import rollout

FEASIBLE = 1e-8
IPOPT_OPTIONS = {
    "print_time": False, "error_on_fail": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
    "ipopt.tol": 1e-9, "ipopt.constr_viol_tol": 1e-9, "ipopt.max_iter": 100,
    "ipopt.mu_init": 1e-3, "ipopt.bound_relax_factor": 0.0,
    "ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
}  # fmt: skip


def _python_step() -> Callable[..., Any]:
    """``solver.model.dynamics.step`` as plain Python: the source of each compiled function of the
    module, calling one another's plain versions (so that CasADi's symbols flow through)."""
    namespace = dict(vars(solver.model.dynamics))
    for name, value in vars(solver.model.dynamics).items():
        if hasattr(value, "py_func"):  # a numba dispatcher
            namespace[name] = types.FunctionType(value.py_func.__code__, namespace, name)
    return namespace["step"]  # type: ignore[no-any-return]


def _ipopt(p: Problem, n: int) -> Any:
    """IPOPT on the polish's program, built by CasADi from ``step``'s Python source."""
    import casadi as ca

    with contextlib.suppress(AttributeError):  # numpy's sin and cos on CasADi symbols
        ca.GlobalOptions.setNumpyMode(-1)
    z, start = ca.SX.sym("u", 2 * n), ca.SX.sym("start", 4)
    step = _python_step()
    state: Any = tuple(start[i] for i in range(4))
    rows: list[Any] = []
    cost: Any = 0
    for k in range(n):
        td, pd = z[2 * k], z[2 * k + 1]
        state = step(*state, td, pd, p)
        cost += p.dt_s * (td * td + p.phi_dot_weight * pd * pd)
        rows += [state[a] for a in ((0, 1, 3) if p.psi_periodic else (0, 1, 2, 3))]
    rows += [state[0] - p.goal_x_m, state[1] - p.goal_y_m]
    program = {"x": z, "p": start, "f": cost, "g": ca.vertcat(*rows)}
    return ca.nlpsol("polish_ipopt", "ipopt", program, IPOPT_OPTIONS)


def _violation(g: np.ndarray, lbg: np.ndarray, ubg: np.ndarray) -> float:
    return max(0.0, float(np.max(lbg - g)), float(np.max(g - ubg)))


def main() -> None:
    from scipy.optimize import minimize

    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/default.h5")
    parser.add_argument("--cases", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    table = open_table(args.table)
    cfg, p = table.cfg, table.problem
    lbg, ubg, lbx, ubx = bounds(p, cfg.stages)
    ipopt = _ipopt(p, cfg.stages)
    no_multipliers = np.zeros(len(lbg))

    def ours(start: np.ndarray, u: np.ndarray) -> tuple[bool, float, int]:
        r = polish(p, tuple(start), u)
        return r.converged, r.cost, r.iterations

    def interior(start: np.ndarray, u: np.ndarray) -> tuple[bool, float, int]:
        found = ipopt(x0=np.clip(u.ravel(), lbx, ubx), p=start, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = ipopt.stats()
        g = np.asarray(found["g"]).ravel()
        converged = stats["success"] and _violation(g, lbg, ubg) <= FEASIBLE
        return converged, float(found["f"]), int(stats["iter_count"])

    def slsqp(start: np.ndarray, u: np.ndarray) -> tuple[bool, float, int]:
        equal = lbg == ubg

        def jacobian(z: np.ndarray) -> np.ndarray:
            return derivatives(z, start, no_multipliers, p)[3]

        result = minimize(
            lambda z: evaluate(z, start, p)[0], np.clip(u.ravel(), lbx, ubx),
            jac=lambda z: derivatives(z, start, no_multipliers, p)[1], method="SLSQP",
            bounds=list(zip(lbx, ubx, strict=True)),
            constraints=[
                {"type": "eq", "fun": lambda z: evaluate(z, start, p)[1][equal],
                 "jac": lambda z: jacobian(z)[equal]},
                {"type": "ineq",
                 "fun": lambda z: np.concatenate([evaluate(z, start, p)[1][~equal] - lbg[~equal],
                                                  ubg[~equal] - evaluate(z, start, p)[1][~equal]]),
                 "jac": lambda z: np.vstack([jacobian(z)[~equal], -jacobian(z)[~equal]])},
            ],
            options={"maxiter": 100, "ftol": 1e-10},
        )  # fmt: skip
        g = evaluate(result.x, start, p)[1]
        converged = bool(result.success) and _violation(g, lbg, ubg) <= FEASIBLE
        return converged, float(result.fun), int(result.nit)

    solvers = {"SQP (ours)": ours, "IPOPT": interior, "SLSQP": slsqp}
    rng = np.random.default_rng(args.seed)
    plans = []
    while len(plans) < args.cases:
        start = tuple(float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds)
        path = rollout(table, start, improve=False)
        if path.feasible:
            plans.append((np.array(start), np.column_stack([path.theta_dot, path.phi_dot])))
    results: dict[str, list[tuple[bool, float, int, float]]] = {name: [] for name in solvers}
    for name, solve in solvers.items():
        solve(*plans[0])  # warm-up
        for start, u in plans:
            t0 = time.perf_counter()
            converged, cost, iterations = solve(start, u)
            results[name].append((converged, cost, iterations, time.perf_counter() - t0))
    best = [
        min((r[i][1] for r in results.values() if r[i][0]), default=np.nan)
        for i in range(len(plans))
    ]
    print(f"table {args.table}: {len(plans)} feasible random starts (seed {args.seed})")
    for name, rows in results.items():
        ok = [i for i, r in enumerate(rows) if r[0]]
        ms = np.array([r[3] for r in rows]) * 1e3
        excess = np.array([rows[i][1] / best[i] - 1 for i in ok])
        print(
            f"  {name:10s} converged {len(ok)}/{len(rows)}; time p50 {np.median(ms):.2f} ms, "
            f"p90 {np.percentile(ms, 90):.2f} ms; iterations p50 "
            f"{np.median([r[2] for r in rows]):.0f}; cost over the best: median "
            f"{np.median(excess):+.4%}, p90 {np.percentile(excess, 90):+.3%}, at the best "
            f"{np.mean(excess <= 1e-6):.0%}"
        )


if __name__ == "__main__":
    main()
