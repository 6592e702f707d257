"""What the QP's two-tier row scan buys (``solver.nlp.qp.FAR``; docs/benchmarks.md, "Polish
solver").

    python benchmarks/qp.py [tables/room.h5] [--cases 20] [--seed 100] [--far 1e-3 ...]

For seeded random starts of a workspace table, the step QPs at the table's plan and at its
polished plan (the Lagrangian's Hessian, raised along the diagonal until positive definite;
the linearised constraints of ``solver.nlp.shooting``) are solved by ``solver.nlp.qp.solve_qp``
with each ``far`` and with ``far`` infinite (every row scanned each pass, the baseline), each
alternated in the same run. Prints per ``far``: the median time against the baseline's, the
ratio's median and p90, and the largest difference of the answers (relative).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from accuracy import _random_case  # type: ignore[import-not-found]

from solver.dp.table import open_table
from solver.nlp.linalg import cholesky
from solver.nlp.polish import polish
from solver.nlp.qp import FAR, SOLVED, solve_qp
from solver.nlp.shooting import bounds, derivatives
from solver.plan.rollout import rollout
from solver.plan.strategy import controls_of

REPEATS = 5


def _step_qps(table_file: str, cases: int, seed: int) -> list[tuple[np.ndarray, ...]]:
    """The step QPs' arguments (module docstring)."""
    table = open_table(table_file)
    p = table.problem
    rng = np.random.default_rng(seed)
    qps = []
    for _ in range(cases):
        start, _goal = _random_case(table.cfg, rng)
        u = controls_of(rollout(table, start, improve=False))
        lbg, ubg, lbx, ubx = bounds(p, len(u))
        for z in (u.reshape(-1), polish(p, start, u).controls.reshape(-1)):
            z = np.ascontiguousarray(z, dtype=np.float64)
            _, gradient, g, jacobian, hessian = derivatives(
                z, np.asarray(start, float), np.zeros(lbg.size), p
            )
            shift = 1e-2 * max(np.abs(np.diag(hessian)).max(), 1.0)
            while not cholesky(hessian)[1]:
                hessian = hessian + shift * np.eye(z.size)
                shift *= 10.0
            qps.append((hessian, gradient, jacobian, lbg - g, ubg - g, lbx - z, ubx - z))
    return qps


def _seconds(qp: tuple[np.ndarray, ...], far: float) -> float:
    began = time.perf_counter()
    for _ in range(REPEATS):
        solve_qp(*qp, far)
    return (time.perf_counter() - began) / REPEATS


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/room.h5")
    parser.add_argument("--cases", type=int, default=20)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--far", type=float, action="append", default=[])
    args = parser.parse_args()
    qps = _step_qps(args.table, args.cases, args.seed)
    rows = qps[0][2].shape[0]
    print(f"table {args.table}: {len(qps)} step QPs of {rows} rows (seed {args.seed})")
    for far in args.far or [FAR]:
        base, tiered, worst = [], [], 0.0
        for qp in qps:
            one, two = solve_qp(*qp, np.inf), solve_qp(*qp, far)
            if one[3] == two[3] == SOLVED:
                worst = max(
                    worst, float(np.abs(one[0] - two[0]).max() / (1 + np.abs(one[0]).max()))
                )
            base.append(_seconds(qp, np.inf))
            tiered.append(_seconds(qp, far))
        ratio = np.array(tiered) / np.array(base)
        print(
            f"far {far:g}: median {np.median(tiered) * 1e3:.3f} ms against one tier's "
            f"{np.median(base) * 1e3:.3f} ms; ratio median {np.median(ratio):.2f}, p90 "
            f"{np.percentile(ratio, 90):.2f}; answers differ by at most {worst:.1e}",
            flush=True,
        )


if __name__ == "__main__":
    main()
