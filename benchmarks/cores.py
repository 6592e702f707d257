"""``solver.plan.cores.each`` against ``concurrent.futures`` (docs/benchmarks.md, "Polish
solver"): the restarts as served, with the polishes and closed loops spread over the cores.

    python benchmarks/cores.py [tables/default.h5] [--cases 500] [--seed 0] [--repeats 3]

For the seeded random starts of a workspace table (the accuracy benchmark's) whose polish
restarts, times ``solver.plan.strategy.polished`` with the product's ``each`` (the caller and a
helper thread per further core take the next item until none is left) and with the same calls
through a ``ThreadPoolExecutor`` of one thread per core, ``pool.map`` (the caller waits; each
item is handed off), alternating the two start by start, ``--repeats`` times. Prints the median
time of each, their ratio, and whether every plan was the same.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np
from accuracy import _random_case  # type: ignore[import-not-found]

import solver.plan.rollout
import solver.plan.strategy
from solver.dp.table import open_table
from solver.plan.cores import CORES, each
from solver.plan.rollout import rollout
from solver.plan.strategy import Attempt, polished

T = TypeVar("T")
R = TypeVar("R")
_POOL = ThreadPoolExecutor(max_workers=CORES)


def pool_each(
    function: Callable[[T], R], items: Sequence[T], deadline: float | None = None
) -> list[R | None]:
    """``each`` by ``concurrent.futures``: the same results, in order, the same deadline."""

    def one(item: T) -> R | None:
        if deadline is not None and time.monotonic() >= deadline:
            return None
        return function(item)

    return list(_POOL.map(one, items))


def _use(implementation: Callable[..., list]) -> None:  # type: ignore[type-arg]
    solver.plan.strategy.each = implementation  # type: ignore[assignment]
    solver.plan.rollout.each = implementation  # type: ignore[assignment]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/default.h5")
    parser.add_argument("--cases", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    table = open_table(args.table)
    rng = np.random.default_rng(args.seed)
    starts = [_random_case(table.cfg, rng)[0] for _ in range(args.cases)]
    firsts = [rollout(table, start, improve=False) for start in starts]
    restarting = []
    for first in firsts:
        attempts: list[Attempt] = []
        polished(table, [first], observe=attempts.append)
        if any(a.stage == "restart" for a in attempts):
            restarting.append(first)
    times: dict[str, list[float]] = {"each": [], "concurrent.futures": []}
    same = True
    for _ in range(args.repeats):
        for first in restarting:
            costs = []
            for name, implementation in (("each", each), ("concurrent.futures", pool_each)):
                _use(implementation)
                began = time.perf_counter()
                path = polished(table, [first])
                times[name].append((time.perf_counter() - began) * 1e3)
                costs.append(path.cost)
            same = same and costs[0] == costs[1]
    _use(each)
    ours, theirs = (statistics.median(times[k]) for k in ("each", "concurrent.futures"))
    print(
        f"{args.table}: {len(restarting)} of {args.cases} starts restart (seed {args.seed}), "
        f"{args.repeats} repeats, {os.cpu_count()} cores; a restart as served, median: "
        f"each {ours:.1f} ms, concurrent.futures {theirs:.1f} ms: ratio {theirs / ours:.2f}; "
        f"the same plans: {same}"
    )


if __name__ == "__main__":
    main()
