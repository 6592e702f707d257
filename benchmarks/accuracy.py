"""Accuracy of the served paths against an independent, cold reference optimum (docs/benchmarks.md).

    python benchmarks/accuracy.py [tables/default.h5] [--cases 1500] [--seed 0]
    python benchmarks/accuracy.py tables/relative.h5
    python benchmarks/accuracy.py tables/room.h5 --cases 200

Cases: seeded random admissible starts (uniform in the state bounds); on a relative table,
(start, goal) pairs: goal uniform in [-3, 3]^2, start uniform in the disc of the table's range
around it, any heading, phi uniform in its bounds; in a room, starts uniform in the box with
the contact point clear of every obstacle, any heading. For each, the service's path (``plan``:
polished) and the table's path (``refine=False``), both replayed by the reference's own model
(``references.optimum.replay``), against the reference optimum (``references.optimum``: IPOPT on a
multiple-shooting program with its own model, from 16 cold guesses, never from a plan; a
relative pair's optimum in the goal's frame, no box, periodic heading; in a room, with the
guesses routed round each side of every obstacle too, ``references.optimum.routed_guesses``,
where none of those reaches, from ``RESCUE_GUESSES`` more cold guesses (another seed), and
from the same cold and routed guesses each solved by growing the obstacles from points
(``references.optimum.GROWTH``); and without the routed ones as well, to count the starts a cold
multi-start alone fails on or solves worse than the served path). Gaps are signed: a
negative gap means the reference missed the optimum.

The reference's optima are cached in ``benchmarks/optima/`` (one JSON file per problem, a
table config's contents less its comments, grids and planner options, per seed and guess
count; deleted to rebuild), so reruns take a minute. Prints the paper start's terminal error
and gap; how many cases the reference reaches and how many of those each path reaches within
1 mm with every state and control in bounds; the gap's median, p90, p95, p99, max and the
shares above 1 % and 5 %; verdict agreement over all cases and how many verdicts
the polish changed; and the time per plan in this process (the table path, the served path
and, on a workspace table, the polish of the rule's path alone). 1,500 cases by default: on
500 the p99 and the time's p90, which sit on a tail of ~1 start in 10, move with the seed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from solver.dp.table import open_table
from solver.model.config import Config
from solver.plan.relative import plan
from solver.plan.rollout import rollout
from solver.plan.strategy import polished

sys.path.insert(0, str(FilePath(__file__).resolve().parents[1]))  # references/: not installed
from references.optimum import optimum, replay  # noqa: E402

GUESSES = 16
ROOM_GUESSES = 48  # a room's paths are long and turn: more cold guesses (and the routed ones)
# A room start none of those reaches gets this many more cold guesses (seeded apart): 160 found
# plans at 3 of 8 starts the served path reaches in bounds on the reference's own model.
RESCUE_GUESSES = 160
CACHE = FilePath(__file__).parent / "optima"
REACHED_M = 1e-3
# A config's sections that the reference never reads: the table's grids and its planner's options.
NOT_THE_PROBLEM = ("grid", "solver")


def _random_case(cfg: Config, rng: np.random.Generator) -> tuple[tuple[float, ...], Any]:
    """A random admissible start (and, for a relative table, a goal), module docstring."""
    if cfg.room is not None:
        while True:
            x, y = (float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds[:2])
            if cfg.room.blocking(x, y) is None:
                break
        phi = cfg.state_bounds[3]
        return (x, y, float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(phi.lo, phi.hi))), None
    if not cfg.relative:
        return tuple(float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds), None
    goal = tuple(float(v) for v in rng.uniform(-3.0, 3.0, 2))
    r, bearing = cfg.range_m * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)  # type: ignore[operator]
    phi = cfg.state_bounds[3]
    start = (
        goal[0] + float(r * np.cos(bearing)),
        goal[1] + float(r * np.sin(bearing)),
        float(rng.uniform(-np.pi, np.pi)),
        float(rng.uniform(phi.lo, phi.hi)),
    )
    return start, goal


def _goal_frame(start: tuple[float, ...], goal: Any) -> tuple[float, ...]:
    """A case's start in the frame the reference solves it in: a relative pair's start less
    its goal (the model does not depend on the position), a workspace start as it is."""
    if goal is None:
        return start
    return (start[0] - goal[0], start[1] - goal[1], start[2], start[3])


def _reference(args: tuple[str, tuple[float, ...], int]) -> dict[str, Any]:
    file, start, guesses = args
    cfg = open_table(file).cfg
    guesses = ROOM_GUESSES if cfg.room is not None else guesses
    if cfg.room is None:
        best = optimum(cfg, start, guesses=guesses)
        return {"feasible": best.feasible, "cost": best.cost if best.feasible else None}
    cold = optimum(cfg, start, guesses=guesses, routed=False)  # the cold multi-start alone
    best = min(cold, optimum(cfg, start, guesses=0), key=lambda o: o.cost)  # and the routed
    found = {
        "feasible": best.feasible, "cost": best.cost if best.feasible else None,
        "cold_feasible": cold.feasible, "cold_cost": cold.cost if cold.feasible else None,
    }  # fmt: skip
    if not best.feasible:
        found |= _rescued(cfg, start)
    return _grown(cfg, start, found)


def _grown(cfg: Config, start: tuple[float, ...], found: dict[str, Any]) -> dict[str, Any]:
    """A room start's reference ``found`` and the same cold and routed guesses each solved by
    growing the obstacles from points (``references.optimum.GROWTH``): the cheaper of the two, and
    the grown solve's cost as ``grown_cost`` (``ungrown_cost``: ``found``'s)."""
    grown = optimum(cfg, start, guesses=ROOM_GUESSES, grown=True)
    before = {"grown_cost": grown.cost if grown.feasible else None, "ungrown_cost": found["cost"]}
    if grown.feasible and (not found["feasible"] or grown.cost < found["cost"]):
        found = found | {"feasible": True, "cost": grown.cost}
    return found | before


def _rescued(cfg: Config, start: tuple[float, ...]) -> dict[str, Any]:
    """A room start that no guess of the reference reaches: ``RESCUE_GUESSES`` more cold ones
    (seed 1; the routed ones were tried)."""
    more = optimum(cfg, start, guesses=RESCUE_GUESSES, seed=1, routed=False)
    return {"feasible": more.feasible, "cost": more.cost if more.feasible else None}


def _cache(cfg: Config, starts: list[tuple[float, ...]], seed: int) -> tuple[FilePath, list[str]]:
    """The cache file of ``cfg``'s optima for ``seed`` and each start's key in it: named by the
    problem the reference solves (the config less its comments and the ``NOT_THE_PROBLEM``
    sections), so that tables of one problem on other grids share it."""
    described = tomllib.loads(cfg.source_toml)
    problem = json.dumps(
        {k: v for k, v in described.items() if k not in NOT_THE_PROBLEM}, sort_keys=True
    )
    digest = hashlib.sha256(problem.encode()).hexdigest()[:12]
    guesses, routed = (
        (ROOM_GUESSES, f"-routed-rescue{RESCUE_GUESSES}-grown")
        if cfg.room is not None
        else (GUESSES, "")
    )
    path = CACHE / f"{cfg.name}-{digest}-seed{seed}-guesses{guesses}{routed}.json"
    return path, [json.dumps([round(v, 12) for v in s]) for s in starts]


def _optima_cached(cfg: Config, starts: list[tuple[float, ...]], seed: int) -> list[Any] | None:
    """The reference's optimum at each start from the cache, None unless it has them all."""
    path, keys = _cache(cfg, starts, seed)
    cached = json.loads(path.read_text()) if path.exists() else {}
    return [cached[k] for k in keys] if all(k in cached for k in keys) else None


def _optima(file: str, cfg: Config, starts: list[tuple[float, ...]], seed: int, workers: int):  # type: ignore[no-untyped-def]
    """The reference's optimum at each start in its frame, from the cache where it has it."""
    path, keys = _cache(cfg, starts, seed)
    cached = json.loads(path.read_text()) if path.exists() else {}
    missing = [(k, s) for k, s in zip(keys, starts, strict=True) if k not in cached]
    if missing:
        print(f"  reference: {len(missing)} optima to compute ({workers} processes) ...")
        CACHE.mkdir(exist_ok=True)
        with ProcessPoolExecutor(workers) as pool:
            futures = {pool.submit(_reference, (file, s, GUESSES)): k for k, s in missing}
            for done, future in enumerate(as_completed(futures), 1):
                cached[futures[future]] = future.result()
                # Written as each optimum comes, in any order: an interrupted run resumes.
                temporary = path.with_suffix(".part")
                temporary.write_text(json.dumps(cached, indent=0, sort_keys=True))
                temporary.replace(path)
                print(f"  reference: {done} of {len(missing)} computed", flush=True)
    return [cached[k] for k in keys]


def gap_figures(rows: list[dict[str, Any]], label: str) -> dict[str, Any]:
    """One kind of path's figures over ``rows`` (``measured``): the starts the reference
    reaches (``of``), how many of them the path reaches (``reached``), the signed gaps of those
    (``gaps``) and the verdict's agreement with the reference over all rows (``verdict``)."""
    feasible = [r for r in rows if r["ref"]["feasible"]]
    good = [r for r in feasible if r[label]["good"]]
    agree = sum(r[label]["verdict"] == r["ref"]["feasible"] for r in rows)
    return {
        "of": len(feasible),
        "reached": len(good),
        "gaps": np.array([r[label]["cost"] / r["ref"]["cost"] - 1 for r in good]),
        "verdict": agree / max(len(rows), 1),
    }


def _gaps(rows: list[dict[str, Any]], label: str) -> None:
    """The reached share and the signed gap's distribution of one kind of path."""
    figures = gap_figures(rows, label)
    reached, of, gaps = figures["reached"], figures["of"], figures["gaps"]
    print(
        f"  {label:6s}: reached within 1 mm and in bounds {reached}/{of} "
        f"({reached / max(of, 1):.1%})"
    )
    if gaps.size:
        p = np.percentile(gaps, [50, 90, 95, 99])
        print(
            f"          gap median {p[0]:+.3%}, p90 {p[1]:+.2%}, p95 {p[2]:+.2%}, "
            f"p99 {p[3]:+.2%}, max {gaps.max():+.1%}; above 1 % {np.mean(gaps > 0.01):.1%}, "
            f"above 5 % {np.mean(gaps > 0.05):.1%}; below -0.01 % (reference missed) "
            f"{int(np.sum(gaps < -1e-4))}, min {gaps.min():+.3%}"
        )


def _cold(rows: list[dict[str, Any]]) -> None:
    """A room: what a cold multi-start optimiser without the routed guesses gets wrong."""
    feasible = [r for r in rows if r["ref"]["feasible"]]
    missed = sum(not r["ref"]["cold_feasible"] for r in feasible)
    worse = [
        r for r in feasible
        if r["ref"]["cold_feasible"] and r["served"]["good"]
        and r["ref"]["cold_cost"] > 1.01 * r["served"]["cost"]
    ]  # fmt: skip
    print(
        f"  cold multi-start ({ROOM_GUESSES} guesses, none routed): no plan at {missed} of the "
        f"{len(feasible)} starts the routed reference reaches; at {len(worse)} more its best "
        f"costs over 1 % more than the served path"
    )


def _growth(rows: list[dict[str, Any]]) -> None:
    """A room: what growing the obstacles added to the reference."""
    refs = [r["ref"] for r in rows]
    grown = [r for r in refs if r["grown_cost"] is not None]
    alone = sum(r["ungrown_cost"] is None for r in grown)
    cheaper = sum(
        r["ungrown_cost"] is not None and r["grown_cost"] < r["ungrown_cost"] * (1 - 1e-4)
        for r in grown
    )
    print(
        f"  grown solve (the obstacles grown from points, from the same guesses): a plan at "
        f"{len(grown)} starts; the only one at {alone}, over 0.01 % cheaper at {cheaper} more"
    )


def _judged(table: Any, start: tuple[float, ...], goal: Any, path: Any) -> dict[str, Any]:
    """A path replayed by the reference's model: reached within 1 mm, every bound held."""
    controls = np.column_stack([path.theta_dot, path.phi_dot])
    error, over = replay(table.cfg, _goal_frame(start, goal), controls)
    good = error <= REACHED_M and over == 0.0
    return {"good": good, "cost": path.cost, "verdict": path.feasible, "error_m": error}


def measured(
    table: Any, cases: list[Any], refs: list[Any]
) -> tuple[list[dict[str, Any]], list[float], list[float], list[float]]:
    """Each case's served path (``plan``: polished) and table path (``refine=False``) judged by
    the reference's model against its optimum ``refs``, as rows; and the milliseconds per plan
    of the table path, the served path and, on a workspace table, the polish of the rule's path
    alone (the first case planned once before, outside the timings)."""
    cfg = table.cfg
    plan(table, *cases[0])  # compile and build the polish's program outside the timings
    rows, table_ms, served_ms, polish_ms = [], [], [], []
    for (start, goal), ref in zip(cases, refs, strict=True):
        t0 = time.perf_counter()
        rule = plan(table, start, goal, refine=False)
        t1 = time.perf_counter()
        served = plan(table, start, goal)  # what the service answers
        t2 = time.perf_counter()
        table_ms.append((t1 - t0) * 1e3)
        served_ms.append((t2 - t1) * 1e3)
        if not cfg.relative:  # the polish of the rule's path alone, timed on its own
            candidates = [rollout(table, start, improve=False)]
            t3 = time.perf_counter()
            polished(table, candidates)
            polish_ms.append((time.perf_counter() - t3) * 1e3)
        rows.append(
            {
                "start": start,
                "goal": goal,
                "ref": ref,
                "served": _judged(table, start, goal, served),
                "table": _judged(table, start, goal, rule),
                "note": served.refine_note,
            }
        )
    return rows, table_ms, served_ms, polish_ms


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/default.h5")
    parser.add_argument("--cases", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--worst", type=int, default=0, help="list the N largest gaps")
    parser.add_argument(
        "--rotations", type=int, help="a relative table's frames per request (default: its own)"
    )
    parser.add_argument(
        "--references-only", action="store_true", help="compute and cache the optima, then stop"
    )
    args = parser.parse_args()
    table = open_table(args.table)
    if args.rotations is not None:
        table = replace(table, cfg=replace(table.cfg, rotations=args.rotations))
    cfg = table.cfg
    print(
        f"table {args.table}: state grid {cfg.state_shape}, controls {cfg.control_shape}, "
        f"{cfg.rotations} frame(s) per request, reference: IPOPT, multiple shooting, "
        + (
            f"{ROOM_GUESSES} cold guesses and the routed ones ({RESCUE_GUESSES} more where none "
            "reaches), each also solved by growing the obstacles"
            if cfg.room is not None
            else f"{GUESSES} cold guesses"
        )
    )

    rng = np.random.default_rng(args.seed)
    paper = ((0.0, 0.0, 0.0, 0.0), (1.0, 1.0) if cfg.relative else None)
    if cfg.room is not None:  # no paper start in a room: the first case is only timed
        paper = _random_case(cfg, np.random.default_rng(args.seed + 1))
    cases = [paper] + [_random_case(cfg, rng) for _ in range(args.cases)]
    refs = _optima(args.table, cfg, [_goal_frame(s, g) for s, g in cases], args.seed, args.workers)
    if args.references_only:
        return
    rows, table_ms, served_ms, polish_ms = measured(table, cases, refs)
    first, rows = rows[0], rows[1:]
    if cfg.room is None:
        gap = first["served"]["cost"] / first["ref"]["cost"] - 1
        error = first["served"]["error_m"]
        print(
            f"paper start (0, 0, 0, 0): terminal error {error:.2e} m, cost "
            f"{first['served']['cost']:.6f} vs reference {first['ref']['cost']:.6f} "
            f"(gap {gap:+.4%})"
        )
    reachable = sum(r["ref"]["feasible"] for r in rows)
    print(f"{len(rows)} random cases (seed {args.seed}); the reference reaches {reachable}:")
    _gaps(rows, "served")
    _gaps(rows, "table")
    if cfg.room is not None:
        _cold(rows)
        _growth(rows)
    for label in ("served", "table"):
        agree = sum(r[label]["verdict"] == r["ref"]["feasible"] for r in rows)
        fp = sum(r[label]["verdict"] and not r["ref"]["feasible"] for r in rows)
        shown = sum(
            r[label]["verdict"] and r[label]["good"] and not r["ref"]["feasible"] for r in rows
        )
        fn = sum(not r[label]["verdict"] and r["ref"]["feasible"] for r in rows)
        print(
            f"  {label:6s}: verdict agrees {agree}/{len(rows)} ({agree / len(rows):.1%}); "
            f"false feasible {fp} ({shown} of them reached in bounds on the reference's own "
            f"model: the reference missed), false unreachable {fn}"
        )
    up = sum(r["served"]["verdict"] and not r["table"]["verdict"] for r in rows)
    down = sum(not r["served"]["verdict"] and r["table"]["verdict"] for r in rows)
    print(f"  verdicts the polish changed: {up} to feasible, {down} to unreachable")
    notes: dict[str, int] = {}
    for r in rows:
        if r["note"]:
            notes[r["note"].split(" (")[0]] = notes.get(r["note"].split(" (")[0], 0) + 1
    print(f"  polish not kept: {sum(notes.values())} ({notes})")
    timed = [("table path", table_ms[1:]), ("served path (polished)", served_ms[1:])]
    if polish_ms:
        timed.append(("polish of the rule's path alone", polish_ms[1:]))
    for label, times in timed:
        p50, p90, p99 = np.percentile(times, [50, 90, 99])
        print(f"  time, {label}: p50 {p50:.1f} ms, p90 {p90:.1f} ms, p99 {p99:.1f} ms")
    worst = sorted(
        (r for r in rows if r["ref"]["feasible"] and r["served"]["good"]),
        key=lambda r: r["ref"]["cost"] / r["served"]["cost"],
    )
    for r in worst[: args.worst] + worst[::-1][: args.worst]:  # the largest gaps, then the least
        print(
            f"    {tuple(round(v, 3) for v in r['start'])} goal {r['goal']}: served "
            f"{r['served']['cost']:.4f}, table {r['table']['cost']:.4f} "
            f"({'reached' if r['table']['good'] else 'not reached'}), reference "
            f"{r['ref']['cost']:.4f}"
        )


if __name__ == "__main__":
    main()
