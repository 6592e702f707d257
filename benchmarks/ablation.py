"""What each stage and constant of the polish strategy buys (docs/benchmarks.md, "The polish
strategy, stage by stage").

    python benchmarks/ablation.py [tables/default.h5] [--cases 1500] [--seed 0]
        [--variant without:restart] [--variant SUSPECT=0.1] ... [--planning-time SECONDS]

For the accuracy benchmark's seeded cases (``accuracy._random_case``) the served path
(``solver.plan.relative.plan``, polished by ``solver.plan.strategy.STRATEGY``) is planned under
the strategy as it is and under each variant: ``without:STAGE`` drops a stage of ``STRATEGY``
(``without:A,B`` two), ``without:restoration`` the solver's feasibility restoration where a QP
fails, in every polish (``solver.nlp.sqp.optimise``); ``NAME=VALUE`` sets one of
``solver.plan.strategy.CONSTANTS`` for the run (a tuple's as ``0.1,0.25``). Without
``--variant``: every stage dropped in turn; ``--variant none``: the strategy as it is alone.
Prints per variant, paired with the strategy as it is on the same cases: the plans reached
(within 1 mm, in bounds: ``Path.good``), the cases it reaches that the variant does not and the
reverse, the plans dearer and cheaper by over 0.01 % (the largest change of each), and the time
per plan (p50 / p90 / p99, and the ratio of the medians). Where the reference's optima for these
cases are cached (``benchmarks/optima/``, written by ``accuracy.py``) the signed gap over the
reference too: median, p90, p99 and the share above 1 %. A stage or constant that changes no
plan on the tuning seed does not pay: docs/benchmarks.md states which seed tunes and which
reports.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator
from contextlib import contextmanager
from functools import partial
from typing import Any

import numpy as np
from accuracy import (  # type: ignore[import-not-found]
    _goal_frame,
    _optima_cached,
    _random_case,
)

from solver.dp.table import open_table
from solver.plan import relative, strategy
from solver.plan.relative import plan

CHANGED = 1e-4  # a plan dearer or cheaper by more than this (relative) changed
WARM_UP = 20  # cases planned before the timings


@contextmanager
def variant(name: str) -> Iterator[None]:
    """The strategy with ``name`` applied (module docstring), restored afterwards."""
    declared, polish = strategy.STRATEGY, strategy.polish
    saved = {c: getattr(strategy, c) for c in strategy.CONSTANTS}
    try:
        if name == "without:restoration":  # the solver's layers: every polish without it
            strategy.polish = partial(polish, restore=False)
        elif name.startswith("without:"):
            dropped = name.split(":", 1)[1].split(",")
            for stage in dropped:
                if stage not in {s.name for s in declared}:
                    raise SystemExit(f"no stage {stage!r} in STRATEGY")
            strategy.STRATEGY = tuple(s for s in declared if s.name not in dropped)
        elif name != "as it is":
            constant, value = name.split("=", 1)
            if constant not in strategy.CONSTANTS:
                raise SystemExit(f"{constant!r} is not one of {strategy.CONSTANTS}")
            old = saved[constant]
            new = tuple(float(v) for v in value.split(",")) if isinstance(old, tuple) else value
            setattr(strategy, constant, type(old)(new))
            strategy.STRATEGY = strategy.declared_stages()
        yield
    finally:
        for c, v in saved.items():
            setattr(strategy, c, v)
        strategy.STRATEGY, strategy.polish = declared, polish


def _served(table: Any, cases: list[Any]) -> list[dict[str, Any]]:
    out = []
    for start, goal in cases:
        began = time.perf_counter()
        path = plan(table, start, goal)
        out.append(
            {"ms": (time.perf_counter() - began) * 1e3, "good": path.good, "cost": path.cost}
        )
    return out


def _report(name: str, rows: list[dict[str, Any]], base: list[dict[str, Any]], refs: Any) -> None:
    reached = sum(r["good"] for r in rows)
    lost = sum(b["good"] and not r["good"] for r, b in zip(rows, base, strict=True))
    won = sum(r["good"] and not b["good"] for r, b in zip(rows, base, strict=True))
    pairs = [(r, b) for r, b in zip(rows, base, strict=True) if r["good"] and b["good"]]
    change = np.array([r["cost"] / b["cost"] - 1 for r, b in pairs])
    dearer, cheaper = change[change > CHANGED], change[change < -CHANGED]
    ms = np.array([r["ms"] for r in rows])
    p = np.percentile(ms, [50, 90, 99])
    ratio = p[0] / np.median([b["ms"] for b in base])
    line = (
        f"{name:22s} reached {reached:5d} (lost {lost}, gained {won}); dearer {dearer.size}"
        f" (max {dearer.max() if dearer.size else 0:+.2%}), cheaper {cheaper.size}"
        f" (max {cheaper.min() if cheaper.size else 0:+.2%}); time p50 {p[0]:.1f} p90 {p[1]:.1f}"
        f" p99 {p[2]:.1f} ms (x{ratio:.2f})"
    )
    if refs is not None:
        gaps = np.array(
            [
                r["cost"] / ref["cost"] - 1
                for r, ref in zip(rows, refs, strict=True)
                if ref["feasible"] and r["good"]
            ]
        )
        q = np.percentile(gaps, [50, 90, 99])
        line += (
            f"; gap median {q[0]:+.3%} p90 {q[1]:+.2%} p99 {q[2]:+.2%},"
            f" above 1 % {np.mean(gaps > 0.01):.1%}"
        )
    print(line, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/default.h5")
    parser.add_argument("--cases", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--variant", action="append", default=[], help="none: the strategy as it is alone"
    )
    parser.add_argument(
        "--planning-time",
        type=float,
        help="seconds after which no restart begins (default: the service's PLANNING_TIME_S; "
        "a long one compares the plans without the deadline's dependence on the machine's load)",
    )
    args = parser.parse_args()
    if args.planning_time is not None:
        relative.PLANNING_TIME_S = args.planning_time
    table = open_table(args.table)
    cfg = table.cfg
    rng = np.random.default_rng(args.seed)
    cases = [_random_case(cfg, rng) for _ in range(args.cases)]
    refs = _optima_cached(cfg, [_goal_frame(s, g) for s, g in cases], args.seed)
    names = args.variant or [f"without:{s.name}" for s in strategy.STRATEGY]
    names = [n for n in names if n != "none"]
    print(
        f"table {args.table}: {args.cases} cases (seed {args.seed}), planning time "
        f"{relative.PLANNING_TIME_S:g} s; reference optima "
        f"{'cached' if refs is not None else 'not cached: paired figures only'}"
    )
    _served(table, cases[:WARM_UP])  # compiled, and the table's pages read, outside the timings
    base = _served(table, cases)
    _report("as it is", base, base, refs)
    for name in names:
        with variant(name):
            _report(name, _served(table, cases), base, refs)


if __name__ == "__main__":
    main()
