"""Where the polish's tail goes: its restarts, stage by stage (docs/benchmarks.md, "Where the
figures fall short").

    python benchmarks/restarts.py [tables/default.h5] [--cases 500] [--seed 0]

For seeded random admissible starts of a workspace table (the accuracy benchmark's), the
table's closed loop is polished as the service polishes it: ``solver.plan.strategy.polished``
itself, its observer timing every polish (``Attempt``) in each stage of
``solver.plan.strategy.STRATEGY``. A start restarts where the rule's stage broke the table's
promise (``broke_promise``). Prints how many starts restart, the median time a restart takes as
served (the polishes spread over the cores) and the median polish time of each stage (summed
over the cores: CPU time, not wall time), the alternatives' closed loops timed alone, how many
restarts lower the cost by more than 0.1 %, change nothing or find no plan, and, for looser
triggers, how many starts would restart and how many gains would be lost.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from accuracy import _random_case  # type: ignore[import-not-found]

from solver.dp.table import open_table
from solver.plan.policy import reoptimised
from solver.plan.rollout import alternatives, rollout
from solver.plan.strategy import ALTERNATIVES, STRATEGY, SUSPECT, Attempt, broke_promise, polished


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/default.h5")
    parser.add_argument("--cases", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    table = open_table(args.table)
    rng = np.random.default_rng(args.seed)
    starts = [_random_case(table.cfg, rng)[0] for _ in range(args.cases)]
    polished(table, [rollout(table, starts[0], improve=False)])  # compile outside the timings
    names = [stage.name for stage in STRATEGY]
    restarts = []
    for start in starts:
        first = rollout(table, start, improve=False)
        attempts: list[Attempt] = []
        began = time.perf_counter()
        polished(table, [first], observe=attempts.append)
        served_ms = (time.perf_counter() - began) * 1e3
        here = reoptimised(table, 0, start)
        estimate, v = here.cost, here.v
        rule = _best(attempts, "rule")
        if not broke_promise(v, estimate, None if rule == np.inf else rule):
            continue  # the rule's stage kept the table's promise: no restart
        began = time.perf_counter()
        alternatives(table, first, ALTERNATIVES)
        loops_ms = (time.perf_counter() - began) * 1e3
        restarts.append(
            {"estimate": estimate, "loops_ms": loops_ms, "served": served_ms, "attempts": attempts}
        )

    n = len(restarts)
    print(
        f"{args.table}: {args.cases} random starts (seed {args.seed}); {n} restart "
        f"({n / args.cases:.1%})"
    )
    if not n:
        return
    served = [r["served"] for r in restarts]
    print(
        f"  a restart as served (the polishes spread over {os.cpu_count()} cores): "
        f"median {np.median(served):.1f} ms, fastest {min(served):.1f} ms"
    )
    loops = np.median([r["loops_ms"] for r in restarts])
    parts = [f"the alternatives' closed loops alone {loops:.1f} ms"]
    for name in names:
        ms = [sum(a.seconds for a in r["attempts"] if a.stage == name) * 1e3 for r in restarts]
        ran = sum(any(a.stage == name for a in r["attempts"]) for r in restarts)
        parts.append(f"{name} {np.median(ms):.1f} ms ({ran} ran it)")
    print(f"  polish time per stage, median over the restarts: {', '.join(parts)}")
    rule = np.array([_best(r["attempts"], "rule") for r in restarts])
    full = np.array([_best(r["attempts"]) for r in restarts])
    none = ~np.isfinite(full)
    gained = np.isfinite(full) & (~np.isfinite(rule) | (rule > full * 1.001))
    print(
        f"  lowered the cost by more than 0.1 %: {int(gained.sum())}; changed nothing: "
        f"{int((~gained & ~none).sum())}; found no plan: {int(none.sum())}"
    )
    ratio = np.array([b / r["estimate"] for b, r in zip(rule, restarts, strict=True)])
    for looser in (0.10, 0.15, 0.20):
        kept = ratio > 1 + looser  # inf (no converged rule polish) always restarts
        lost = ~kept & gained
        worst = max((float(rule[i] / full[i] - 1) for i in np.flatnonzero(lost)), default=0.0)
        print(
            f"  trigger {looser:.0%} instead of {SUSPECT:.0%}: {int(kept.sum())} restarts "
            f"({kept.sum() / args.cases:.1%}), {int(lost.sum())} gains lost (up to {worst:.1%})"
        )


def _best(attempts: list[Attempt], stage: str | None = None) -> float:
    """The cheapest re-checked plan's cost among ``attempts`` (of ``stage`` only, if given)."""
    costs = [a.plan.cost for a in attempts if a.plan is not None and stage in (None, a.stage)]
    return min(costs, default=np.inf)


if __name__ == "__main__":
    main()
