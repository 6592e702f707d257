"""Where the polish's tail goes: its restarts, seed by seed (docs/benchmarks.md, "Where the
figures fall short").

    python benchmarks/restarts.py [tables/default.h5] [--cases 500] [--seed 0]

For seeded random admissible starts of a workspace table (the accuracy benchmark's), the
table's closed loop is polished as the service polishes it (``solver.polish.polished``'s
steps, seeds and elastic SQP policy, each polish timed, one at a time): a start restarts
where ``solver.polish.broke_promise`` says (the shifted manoeuvres, which the service repeats
while they gain and, without obstacles, runs for every plan, are timed here as one round from
the restart's best). Prints how many starts restart, the median time a
restart takes and its parts (the alternatives' closed loops and the polishes from each kind of
seed), its time as served (``polished``: the loops and polishes spread over the cores), how
many restarts lower the cost by more than 0.1 %, change nothing or find no plan, and, for
looser triggers, how many starts would restart and how many gains would be lost.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
from accuracy import _random_case  # type: ignore[import-not-found]

from solver.model import Problem
from solver.policy import reoptimised
from solver.polish import (
    ALTERNATIVES,
    SUSPECT,
    Polished,
    _controls,
    _earlier,
    _perturbed,
    broke_promise,
    grown_polish,
    polish,
    polished,
    restart_elastic,
)
from solver.rollout import Path, State, alternatives, rollout, simulated
from solver.sqp import ELASTIC, LAST_RESORT, PLAIN
from solver.table import Table, open_table

KINDS = ("rule", "alternative", "perturbed", "elastic", "grown", "earlier")


def _polishes(
    table: Table,
    first: Path,
    seeds: list[np.ndarray],
    kind: str,
    polish_one: Callable[[Problem, State, np.ndarray], Polished] = polish,
) -> list[dict[str, Any]]:
    """Each seed polished by ``polish_one`` (``solver.polish.polish`` or ``grown_polish``) and
    re-checked as the service does: kind, time, cost (None unless it converges and reaches in
    bounds), controls."""
    start = (first.x[0], first.y[0], first.psi[0], first.phi[0])
    out = []
    for seed in seeds:
        began = time.perf_counter()
        result = polish_one(table.problem, start, seed)
        ms = (time.perf_counter() - began) * 1e3
        cost = None
        if result.converged:
            path = simulated(table, first, [(float(a), float(b)) for a, b in result.controls])
            cost = path.cost if path.good else None
        out.append({"kind": kind, "ms": ms, "cost": cost, "controls": result.controls})
    return out


def _best(polishes: list[dict[str, Any]], kinds: tuple[str, ...] = KINDS) -> float:
    costs = [p["cost"] for p in polishes if p["cost"] is not None and p["kind"] in kinds]
    return min(costs, default=np.inf)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/default.h5")
    parser.add_argument("--cases", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    table = open_table(args.table)
    rng = np.random.default_rng(args.seed)
    starts = [_random_case(table.cfg, rng)[0] for _ in range(args.cases)]
    polished_once = rollout(table, starts[0], improve=False)
    polish(table.problem, starts[0], _controls(polished_once))  # compile outside the timings
    restarts = []
    for start in starts:
        first = rollout(table, start, improve=False)
        _, _, estimate, v = reoptimised(table, 0, start)
        done = _polishes(table, first, [_controls(first)], "rule")
        rule = _best(done)
        if not broke_promise(v, estimate, None if rule == np.inf else rule):
            continue
        began = time.perf_counter()
        others = alternatives(table, first, ALTERNATIVES)
        loops_ms = (time.perf_counter() - began) * 1e3
        elastic = restart_elastic(table.problem)
        known = None if rule == np.inf else min(done, key=lambda p: p["cost"])["controls"]
        restart = partial(polish, elastic=elastic, known=known)
        perturbed = _perturbed(table.problem, _controls(first))
        done += _polishes(table, first, others, "alternative", restart)
        done += _polishes(table, first, perturbed, "perturbed", restart)
        if elastic == PLAIN and all(p["cost"] is None for p in done):
            done += _polishes(table, first, perturbed, "elastic", partial(polish, elastic=ELASTIC))
        if elastic == LAST_RESORT:  # a room: the rule's and the alternatives' seeds, grown
            seeds = [_controls(first), *others]
            done += _polishes(table, first, seeds, "grown", grown_polish)
        found = [p for p in done if p["cost"] is not None]
        if found:
            best = min(found, key=lambda p: p["cost"])
            restart = partial(polish, elastic=elastic, known=best["controls"])
            done += _polishes(table, first, _earlier(best["controls"]), "earlier", restart)
        began = time.perf_counter()
        polished(table, [first])  # as served: the closed loops and polishes on every core
        served_ms = (time.perf_counter() - began) * 1e3
        restarts.append(
            {"estimate": estimate, "loops_ms": loops_ms, "polishes": done, "served_ms": served_ms}
        )

    n = len(restarts)
    print(
        f"{args.table}: {args.cases} random starts (seed {args.seed}); {n} restart "
        f"({n / args.cases:.1%})"
    )
    if not n:
        return
    total = [r["loops_ms"] + sum(p["ms"] for p in r["polishes"]) for r in restarts]
    parts = [f"closed loops {np.median([r['loops_ms'] for r in restarts]):.1f} ms"]
    for kind in KINDS:
        ms = [sum(p["ms"] for p in r["polishes"] if p["kind"] == kind) for r in restarts]
        parts.append(f"{kind} polishes {np.median(ms):.1f} ms")
    print(f"  a restart, median: {np.median(total):.1f} ms ({', '.join(parts)})")
    served = [r["served_ms"] for r in restarts]
    print(
        f"  as served (the closed loops and polishes spread over {os.cpu_count()} cores): "
        f"median {np.median(served):.1f} ms, fastest {min(served):.1f} ms"
    )
    rule = np.array([_best(r["polishes"], ("rule",)) for r in restarts])
    full = np.array([_best(r["polishes"]) for r in restarts])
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


if __name__ == "__main__":
    main()
