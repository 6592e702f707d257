"""Accuracy of a table's closed loop against the nonlinear-program optimum (SPEC §6).

    python benchmarks/accuracy.py [tables/default.h5] [--starts 200] [--seed 0]

Prints, for the paper's start (0, 0, 0, 0): terminal error and cost gap; for seeded random
admissible starts (uniform in the state bounds): how many the optimiser reaches, how many of
those the closed loop reaches within 1 mm, the median and 90th-percentile cost gap, and how
often the table's verdict (``feasible``) agrees with the optimiser's.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from solver.optimum import optimum
from solver.rollout import rollout
from solver.table import open_table

GUESSES = 8


def _evaluate(args: tuple[str, tuple[float, ...]]) -> dict[str, float]:
    file, start = args
    table = _table(file)
    path = rollout(table, start)
    warm = [np.column_stack([path.theta_dot, path.phi_dot])] if path.reached else []
    best = optimum(table.cfg, start, guesses=GUESSES, warm_starts=warm)
    return {
        "optimum_feasible": best.feasible,
        "optimum_cost": best.cost,
        "reached": path.terminal_error <= 1e-3 and path.admissible,
        "error_m": path.terminal_error,
        "cost": path.cost,
        "verdict": path.feasible,
        "start": start,
    }


_CACHE: dict[str, object] = {}


def _table(file: str):  # type: ignore[no-untyped-def]
    if file not in _CACHE:
        _CACHE[file] = open_table(file)
    return _CACHE[file]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/default.h5")
    parser.add_argument("--starts", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--worst", type=int, default=0, help="list the N largest cost gaps")
    args = parser.parse_args()
    table = open_table(args.table)
    cfg = table.cfg
    print(
        f"table {args.table}: state grid {cfg.state_shape}, controls {cfg.control_shape}, "
        f"refine {cfg.rollout_refine}"
    )

    paper = _evaluate((args.table, (0.0, 0.0, 0.0, 0.0)))
    gap = paper["cost"] / paper["optimum_cost"] - 1
    print(
        f"paper start (0, 0, 0, 0): terminal error {paper['error_m'] * 1e3:.4f} mm, "
        f"cost {paper['cost']:.4f} vs optimum {paper['optimum_cost']:.4f} (gap {gap:+.2%})"
    )

    rng = np.random.default_rng(args.seed)
    starts = [
        tuple(float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds) for _ in range(args.starts)
    ]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(_evaluate, [(args.table, s) for s in starts], chunksize=4))
    seconds = time.perf_counter() - t0

    feasible = [r for r in rows if r["optimum_feasible"]]
    reached = [r for r in feasible if r["reached"]]
    gaps = np.array([r["cost"] / r["optimum_cost"] - 1 for r in reached])
    agree = sum(bool(r["verdict"]) == bool(r["optimum_feasible"]) for r in rows)
    false_pos = sum(bool(r["verdict"]) and not r["optimum_feasible"] for r in rows)
    false_neg = sum(not r["verdict"] and bool(r["optimum_feasible"]) for r in rows)
    print(f"{len(rows)} random starts (seed {args.seed}), {seconds:.0f} s:")
    print(f"  optimiser reaches          {len(feasible)}")
    share = len(reached) / max(len(feasible), 1)
    print(f"  closed loop within 1 mm, in bounds {len(reached)} of those ({share:.1%})")
    if gaps.size:
        print(
            f"  cost gap median / p90 / max {np.median(gaps):.2%} / "
            f"{np.percentile(gaps, 90):.2%} / {gaps.max():.2%}"
        )
    for r in sorted(reached, key=lambda r: r["optimum_cost"] / r["cost"])[: args.worst]:
        print(
            f"    start {tuple(round(v, 3) for v in r['start'])}: cost {r['cost']:.3f}, "
            f"optimum {r['optimum_cost']:.3f} ({r['cost'] / r['optimum_cost'] - 1:+.1%})"
        )
    for r in rows:
        if bool(r["verdict"]) != bool(r["optimum_feasible"]) and args.worst:
            print(
                f"    verdict {r['verdict']} vs optimiser {r['optimum_feasible']} at "
                f"{tuple(round(v, 3) for v in r['start'])}, error {r['error_m']:.4f} m"
            )
    print(
        f"  verdict agrees             {agree}/{len(rows)} ({agree / len(rows):.1%}); "
        f"table feasible but optimiser not: {false_pos}, optimiser feasible but table not: "
        f"{false_neg}"
    )


if __name__ == "__main__":
    main()
