"""Which solver polishes: the product's SQP, IPOPT (its fallback), SciPy's SLSQP and CasADi's
own SQP (``sqpmethod``, with qpOASES and with qrqp) on the same plans, the same program and
the same exact derivatives.

    python benchmarks/polish.py [tables/default.h5] [--cases 100] [--seed 1]

For seeded random admissible starts of a workspace table, the table's path (the feedback
rule's closed loop, as the service polishes it) is polished by each solver. Prints, per solver
over the starts the table deems feasible: the share that converged to a point within 1e-8 of every
constraint, the median and p90 time per polish, the median iterations, and the cost against
the best of them at the same start (median and p90 excess, and how often it is within 1e-6 of
the best). Each solver runs over all the plans in turn, as the service calls it: CasADi's
``sqpmethod`` keeps qpOASES's state from one call to the next, a failed one's included.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from solver.polish import _program, _stdout_silenced
from solver.rollout import rollout
from solver.table import open_table

FEASIBLE = 1e-8


def _slsqp(
    program: Any, weights: np.ndarray, start: tuple[float, ...], u0: np.ndarray
) -> tuple[bool, float, int]:
    from scipy.optimize import minimize

    lbg, ubg = np.asarray(program.lbg), np.asarray(program.ubg)
    eq = lbg == ubg

    def constraints(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g, jac = program.constraints(z, start)
        return np.asarray(g).ravel(), np.asarray(jac)

    def inequality(z: np.ndarray) -> np.ndarray:
        g = constraints(z)[0][~eq]
        return np.concatenate([g - lbg[~eq], ubg[~eq] - g])

    def inequality_jac(z: np.ndarray) -> np.ndarray:
        jac = constraints(z)[1][~eq]
        return np.vstack([jac, -jac])

    result = minimize(
        lambda z: float(weights @ (z * z)), np.clip(u0.ravel(), program.lbx, program.ubx),
        jac=lambda z: 2 * weights * z, method="SLSQP",
        bounds=list(zip(program.lbx, program.ubx, strict=True)),
        constraints=[
            {"type": "eq", "fun": lambda z: constraints(z)[0][eq] - lbg[eq],
             "jac": lambda z: constraints(z)[1][eq]},
            {"type": "ineq", "fun": inequality, "jac": inequality_jac},
        ],
        options={"maxiter": 100, "ftol": 1e-10},
    )  # fmt: skip
    g = constraints(result.x)[0]
    violation = max(0.0, float(np.max(lbg - g)), float(np.max(g - ubg)))
    return bool(result.success) and violation <= FEASIBLE, float(result.fun), int(result.nit)


def _sqp(solver: Any, program: Any, start: tuple[float, ...], u0: np.ndarray):  # type: ignore[no-untyped-def]
    with _stdout_silenced():  # qpOASES prints its errors
        found = solver(
            x0=np.clip(u0.ravel(), program.lbx, program.ubx), p=start, lbx=program.lbx,
            ubx=program.ubx, lbg=program.lbg, ubg=program.ubg,
        )  # fmt: skip
    g = np.asarray(found["g"]).ravel()
    violation = max(0.0, float(np.max(np.asarray(program.lbg) - g)), float(np.max(g - program.ubg)))
    stats = solver.stats()
    converged = stats["success"] and violation <= FEASIBLE
    return converged, float(found["f"]), int(stats["iter_count"])


def main() -> None:
    import casadi as ca

    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/default.h5")
    parser.add_argument("--cases", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    table = open_table(args.table)
    cfg = table.cfg
    program = _program(table.problem, cfg.stages)
    p = table.problem
    weights = np.tile([p.dt_s, p.dt_s * p.phi_dot_weight], cfg.stages)  # J = weights . z^2
    common = {"print_time": False, "print_header": False, "print_iteration": False,
              "print_status": False, "error_on_fail": False, "max_iter": 100}  # fmt: skip
    with _stdout_silenced():
        casadi_qpoases = ca.nlpsol(
            "sqp", "sqpmethod", program.nlp,
            {**common, "qpsol": "qpoases",
             "qpsol_options": {"printLevel": "none", "error_on_fail": False}},
        )  # fmt: skip
    casadi_qrqp = ca.nlpsol(
        "sqp", "sqpmethod", program.nlp,
        {**common, "qpsol": "qrqp",
         "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False}},
    )  # fmt: skip

    def result(r: Any) -> tuple[bool, float, int]:
        return r.converged, r.cost, r.iterations

    solvers = {
        "SQP (ours)": lambda s, u: result(program._sqp(s, u)),
        "IPOPT": lambda s, u: result(program._ipopt(s, u)),
        "SLSQP": lambda s, u: _slsqp(program, weights, s, u),
        "sqpmethod+qpOASES": lambda s, u: _sqp(casadi_qpoases, program, s, u),
        "sqpmethod+qrqp": lambda s, u: _sqp(casadi_qrqp, program, s, u),
    }
    rng = np.random.default_rng(args.seed)
    plans = []
    while len(plans) < args.cases:
        start = tuple(float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds)
        path = rollout(table, start, improve=False)
        if path.feasible:
            plans.append((start, np.column_stack([path.theta_dot, path.phi_dot])))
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
            f"  {name:17s} converged {len(ok)}/{len(rows)}; time p50 {np.median(ms):.2f} ms, "
            f"p90 {np.percentile(ms, 90):.2f} ms; iterations p50 "
            f"{np.median([r[2] for r in rows]):.0f}; cost over the best: median "
            f"{np.median(excess):+.4%}, p90 {np.percentile(excess, 90):+.3%}, at the best "
            f"{np.mean(excess <= 1e-6):.0%}"
        )


if __name__ == "__main__":
    main()
