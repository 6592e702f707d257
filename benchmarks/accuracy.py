"""Accuracy of a table's closed loop against the nonlinear-program optimum (SPEC §6).

    python benchmarks/accuracy.py [tables/default.h5] [--starts 200] [--seed 0]
    python benchmarks/accuracy.py tables/relative.h5

Prints, for the paper's start (0, 0, 0, 0) (to the goal (1, 1) on a relative table): terminal
error and cost gap; for seeded random admissible starts (uniform in the state bounds; on a
relative table, (start, goal) pairs: goal uniform in [-3, 3]^2, start uniform in the disc of
the table's range around it, any heading): how many the optimiser reaches, how many of those
the closed loop reaches within 1 mm with every state and control in bounds, the median and
90th-percentile cost gap (also over the paths that follow the feedback rule throughout, with no
rollout rescue or improvement), and how often the table's verdict (``feasible``) agrees with
the optimiser's; and the time per plan (the service's path), in this process, over the first
100 cases. A relative pair's optimum is that of the same problem in the goal's frame: no
box, periodic heading (``solver.optimum``), warm-started from the service's plan.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from solver.optimum import optimum
from solver.relative import plan, to_table_frame
from solver.table import open_table

GUESSES = 8
PLAN_TIMED = 100  # the cases whose plans are timed


def _evaluate(args: tuple[str, tuple[float, ...], tuple[float, float] | None]) -> dict[str, float]:
    file, start, goal = args
    table = _table(file)
    path = plan(table, start, goal)  # type: ignore[arg-type]
    warm = [np.column_stack([path.theta_dot, path.phi_dot])] if path.reached else []
    frame_start = start if goal is None else to_table_frame(start, goal, 0.0)  # type: ignore[arg-type]
    best = optimum(table.cfg, frame_start, guesses=GUESSES, warm_starts=warm)
    return {
        "optimum_feasible": best.feasible,
        "optimum_cost": best.cost,
        "reached": path.terminal_error <= 1e-3 and path.admissible,
        "error_m": path.terminal_error,
        "cost": path.cost,
        "verdict": path.feasible,
        "deviates": path.deviates_at is not None,
        "start": start,
    }


_CACHE: dict[str, object] = {}


def _table(file: str):  # type: ignore[no-untyped-def]
    if file not in _CACHE:
        _CACHE[file] = open_table(file)
    return _CACHE[file]


def _random_case(cfg, rng):  # type: ignore[no-untyped-def]
    """A random admissible start (and, for a relative table, a goal), module docstring."""
    if not cfg.relative:
        return tuple(float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds), None
    goal = tuple(float(v) for v in rng.uniform(-3.0, 3.0, 2))
    r, bearing = cfg.range_m * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
    phi = cfg.state_bounds[3]
    start = (
        goal[0] + float(r * np.cos(bearing)),
        goal[1] + float(r * np.sin(bearing)),
        float(rng.uniform(-np.pi, np.pi)),
        float(rng.uniform(phi.lo, phi.hi)),
    )
    return start, goal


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
        f"refine {cfg.rollout_refine}" + (f", rotations {cfg.rotations}" if cfg.relative else "")
    )

    paper = _evaluate((args.table, (0.0, 0.0, 0.0, 0.0), (1.0, 1.0) if cfg.relative else None))
    gap = paper["cost"] / paper["optimum_cost"] - 1
    print(
        f"paper start (0, 0, 0, 0): terminal error {paper['error_m'] * 1e3:.4f} mm, "
        f"cost {paper['cost']:.4f} vs optimum {paper['optimum_cost']:.4f} (gap {gap:+.2%})"
    )

    rng = np.random.default_rng(args.seed)
    cases = [_random_case(cfg, rng) for _ in range(args.starts)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(_evaluate, [(args.table, *c) for c in cases], chunksize=4))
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
    ruled = np.array([r["cost"] / r["optimum_cost"] - 1 for r in reached if not r["deviates"]])
    if ruled.size:
        print(
            f"  of those, {len(reached) - ruled.size} left the feedback rule (rollouts: rescued "
            f"or improved); the {ruled.size} that follow it throughout: gap median / p90 "
            f"{np.median(ruled):.2%} / {np.percentile(ruled, 90):.2%}"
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
    times_ms = []
    for start, goal in cases[:PLAN_TIMED]:
        started = time.perf_counter()
        plan(table, start, goal)  # type: ignore[arg-type]
        times_ms.append((time.perf_counter() - started) * 1e3)
    print(
        f"  time per plan ({len(times_ms)} cases, one process): median "
        f"{np.median(times_ms):.1f} ms, p90 {np.percentile(times_ms, 90):.1f} ms"
    )


if __name__ == "__main__":
    main()
