"""The re-optimised control's search (``solver.plan.policy.reoptimise``): how often and how fast.

    python benchmarks/search.py [tables/default.h5 ...] [--states 1000] [--seed 0]

For each table, over seeded random admissible states at random stages (each stage the search
runs at: all but an exact table's last; on a relative table, states in its grid's extent)
that have a feasible grid control, prints:
- how often the grid control that the search picks (``reoptimise`` with ``refine = 1``: the
  seeded local search of ``descend``, or the whole grid where it applies) is the whole grid's
  own minimum (``scores``), and the median and largest excess cost where it is not;
- the median time per call from Python of the search alone, of the whole-grid scoring
  (``scores``: the grid part of the search before the local one), their ratio, and of the
  full search with the table's ``rollout_refine`` (the control endpoint's and the closed
  loop's), at the state of ``benchmarks/service.py`` and over the random states; at that
  state, the part of a call that is numba's dispatch of the arguments (a kernel that does
  nothing with them).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

from solver.dp.table import Table, TableView, open_table
from solver.plan.policy import reoptimise
from solver.plan.scoring import scores

SERVICE_STATE = (0.31, 0.22, 0.1, 0.05)  # benchmarks/service.py's control request, stage 0
REPEATS = 200


def _median_us(function: Callable[..., Any], *args: Any) -> float:
    function(*args)
    times = []
    for _ in range(REPEATS):
        started = time.perf_counter()
        function(*args)
        times.append(time.perf_counter() - started)
    return statistics.median(times) * 1e6


def _random_state(table: Table, rng: np.random.Generator) -> tuple[float, float, float, float]:
    cfg = table.cfg
    if not cfg.relative:
        return tuple(float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds)  # type: ignore[return-value]
    x, y, _, _ = cfg.state_grid
    phi = cfg.state_bounds[3]
    return (
        float(rng.uniform(x.lo, x.hi)),
        float(rng.uniform(y.lo, y.hi)),
        float(rng.uniform(-np.pi, np.pi)),
        float(rng.uniform(phi.lo, phi.hi)),
    )


def _search(t: TableView, stage: int, state: tuple[float, ...]) -> Any:
    return reoptimise(t, stage, *state)


def _scores(t: TableView, stage: int, state: tuple[float, ...]) -> Any:
    return scores(t, stage, *state)


@numba.njit(nogil=True)
def _nothing(t, k, x, y, psi, phi):  # type: ignore[no-untyped-def]
    """A kernel that does nothing with the search's arguments: numba's dispatch alone."""
    return k


def _dispatch(t: TableView, stage: int, state: tuple[float, ...]) -> Any:
    return _nothing(t, stage, *state)


def measure(table: Table, states: int, rng: np.random.Generator) -> None:
    cfg = table.cfg
    searched = cfg.stages - 1 if cfg.mode == "exact" else cfg.stages
    td_values, pd_values = table.controls
    grid_only, refined = table.view._replace(refine=1), table.view
    minimal, excess, local_us, grid_us, refined_us = 0, [], [], [], []
    found = 0
    while found < states:
        stage, state = int(rng.integers(0, searched)), _random_state(table, rng)
        _, total = _scores(refined, stage, state)
        if not np.isfinite(total).any():
            continue
        found += 1
        td, pd, cost, _ = _search(grid_only, stage, state)
        best = float(total.min())
        a, b = np.flatnonzero(td_values == td)[0], np.flatnonzero(pd_values == pd)[0]
        assert cost == total[a, b], "the search's cost is not the grid's score of its control"
        if cost == best:
            minimal += 1
        else:
            excess.append(cost / best - 1.0)
        if found <= 100:  # timing: the first 100 states
            local_us.append(_median_us(_search, grid_only, stage, state))
            grid_us.append(_median_us(_scores, refined, stage, state))
            refined_us.append(_median_us(_search, refined, stage, state))
    print(
        f"  {states} random states with a feasible grid control: the search picks the grid's "
        f"minimum at {minimal / states:.1%}"
        + (
            f"; elsewhere {statistics.median(excess):.2%} dearer (median), {max(excess):.1%} "
            "at most"
            if excess
            else ""
        )
    )
    local, grid = statistics.median(local_us), statistics.median(grid_us)
    print(
        f"  per call over 100 of them (median): search {local:.1f} us, whole-grid scoring "
        f"{grid:.1f} us (x{grid / local:.1f}); with refine {cfg.rollout_refine} "
        f"{statistics.median(refined_us):.1f} us"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument(
        "tables",
        nargs="*",
        default=["tables/default.h5", "tables/relative.h5", "tables/paper.h5"],
    )
    parser.add_argument("--states", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for file in args.tables:
        table = open_table(file)
        cfg = table.cfg
        print(
            f"{file}: {cfg.mode}, lookup {cfg.lookup}, controls {tuple(cfg.control_shape)}, "
            f"refine {cfg.rollout_refine}"
        )
        if not cfg.relative:
            t = table.view
            search = _median_us(_search, t._replace(refine=1), 0, SERVICE_STATE)
            grid = _median_us(_scores, t, 0, SERVICE_STATE)
            refined = _median_us(_search, t, 0, SERVICE_STATE)
            dispatch = _median_us(_dispatch, t, 0, SERVICE_STATE)
            print(
                f"  at {SERVICE_STATE}, stage 0: search {search:.1f} us, whole-grid scoring "
                f"{grid:.1f} us (x{grid / search:.1f}); with refine {cfg.rollout_refine} "
                f"{refined:.1f} us; of a call, numba's dispatch of the arguments {dispatch:.1f} us"
            )
        measure(table, args.states, np.random.default_rng(args.seed))


if __name__ == "__main__":
    main()
