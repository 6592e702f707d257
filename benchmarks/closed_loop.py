"""A robot that drives itself by the service (docs/benchmarks.md, "Closed loop").

    python benchmarks/closed_loop.py tables/relative.h5 [--cases 200] [--seed 0]
    python benchmarks/closed_loop.py tables/room.h5 --method refined --starts served
    python benchmarks/closed_loop.py tables/relative.h5 --method refined --noise parts
    python benchmarks/closed_loop.py MARGINED.h5 --method refined --starts served \
        --limits tables/relative.h5

Starts the real server (``python -m app``, one worker) on a loopback port, serving the table,
and simulates robots on it: each robot measures its state, asks ``GET .../control`` at its
stage, holds the answer for the stage and asks again; no plan is fetched up front. The robot
moves by its own integrator of the continuous kinematics (eq. 2): classical Runge-Kutta with
``SUBSTEPS`` steps a stage, written here apart from ``solver.model.dynamics``, the states sampled
``SAMPLES`` times a stage for the bounds and the clearance (own distances to discs and
rectangles, apart from ``solver.model.room``).

Starts: the seeded cases of ``benchmarks/accuracy.py`` that its reference optimum (cached in
``benchmarks/optima``; computed where missing) reaches, the first ``--cases`` of them (with
``--starts served``, those whose served path reaches, for a table whose reference is not yet
cached: no cost over the reference then). With
noise, the robot measures its state with Gaussian errors (``SENSOR_M`` on x and y,
``SENSOR_RAD`` on the angles) and each rate it applies is the answer's scaled by
``1 + N(0, ACTUATION)``; the noise is seeded (``NOISE_SEED``), and with ``--noise-seeds K``
each noisy condition is run with K seeds, its arrivals summed over them (one seed's 200 runs
move the share within 1 cm by a few runs either way).

Prints, per condition: arrivals within 1 mm and 1 cm with every bound and clearance held
along the sampled trajectory (beyond ``TOLERANCE`` of a bound's width), stranded runs (any
answer other than 200, and the first such answers' messages), the worst excess over the box,
the heading's and the pendulum's bounds and into a clearance zone, the cost of the controls
applied over the start's polished plan (``POST .../path`` from the start, asked after all the
runs) and over the reference optimum, signed, and the latency at the client of the control
requests and of those path requests.

With ``--limits REAL.h5``, the served table is one built with margins inside the robot's real
limits (a pendulum bound, a clearance or a box narrower than REAL's, the same model otherwise):
the trajectory is checked against REAL's bounds and clearance, and the margin is priced, each
start's plan here (``POST .../path``) over its plan on REAL (``solver.plan.relative.plan``, in
process), signed.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import httpx
import numpy as np
from accuracy import _goal_frame, _optima, _random_case  # type: ignore[import-not-found]
from service import Server  # type: ignore[import-not-found]

from solver.dp.table import Table, open_table
from solver.model.config import Config
from solver.plan.relative import plan

SUBSTEPS = 256  # Runge-Kutta steps a stage: ~1e-10 m from the exact flow over 1.5 s stages
SAMPLES = 64  # states a stage checked against the bounds and the clearance
TOLERANCE = 1e-6  # of a bound's width, as the model's (solver.model.dynamics.BOUND_TOLERANCE)
SENSOR_M = 0.002
SENSOR_RAD = 0.002
ACTUATION = 0.02
NOISE_SEED = 35


def rates(s: np.ndarray, td: np.ndarray, pd: np.ndarray, rho: float) -> np.ndarray:
    """Eq. 2 for robots in rows of ``s`` (n, 4), each with its rates (theta_dot, phi_dot)."""
    psi, phi = s[:, 2], s[:, 3]
    speed = td * np.cos(phi)
    return np.column_stack(
        [
            rho * (-speed * np.sin(psi) + pd * np.cos(psi)),
            rho * (speed * np.cos(psi) + pd * np.sin(psi)),
            -td * np.sin(phi),
            pd,
        ]
    )


def stage(s: np.ndarray, td: np.ndarray, pd: np.ndarray, rho: float, dt: float) -> np.ndarray:
    """The robots' states over one stage, each holding its rates: (SAMPLES + 1, n, 4), the
    first the stage's start."""
    h = dt / SUBSTEPS
    out = [s]
    for i in range(1, SUBSTEPS + 1):
        k1 = rates(s, td, pd, rho)
        k2 = rates(s + 0.5 * h * k1, td, pd, rho)
        k3 = rates(s + 0.5 * h * k2, td, pd, rho)
        k4 = rates(s + h * k3, td, pd, rho)
        s = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if i % (SUBSTEPS // SAMPLES) == 0:
            out.append(s)
    return np.array(out)


def clearance_depth(cfg: Config, xy: np.ndarray) -> np.ndarray:
    """How far (m) each point of ``xy`` (..., 2) lies inside the clearance zone of the room's
    obstacles (the deepest; -inf without a room), from their outlines as the config gives them."""
    depth = np.full(xy.shape[:-1], -np.inf)
    if cfg.room is None:
        return depth
    c = cfg.room.clearance_m
    x, y = xy[..., 0], xy[..., 1]
    for o in cfg.room.obstacles:
        if o.shape == "disc":
            cx, cy, r, _ = o.numbers
            d = np.hypot(x - cx, y - cy) - r
        else:
            x0, y0, x1, y1 = o.numbers
            ex = np.maximum(np.maximum(x0 - x, x - x1), 0.0)
            ey = np.maximum(np.maximum(y0 - y, y - y1), 0.0)
            d = np.hypot(ex, ey)
        depth = np.maximum(depth, c - d)
    return depth


def excesses(cfg: Config, samples: np.ndarray) -> dict[str, np.ndarray]:
    """Per robot, the largest excess along ``samples`` (m, n, 4) over the box (m), the heading's
    and the pendulum's bounds (rad) and into a clearance zone (m); 0 within ``TOLERANCE``."""
    out = {}
    names = {"box": (0, 1), "heading": (2,), "pendulum": (3,)}
    for name, axes in names.items():
        worst = np.zeros(samples.shape[1])
        for a in axes:
            if cfg.relative and a < 3 or a == 2 and cfg.periodic_heading:
                continue
            b = cfg.state_bounds[a]
            excess = np.maximum(b.lo - samples[:, :, a], samples[:, :, a] - b.hi)
            worst = np.maximum(worst, np.where(excess > TOLERANCE * b.width, excess, 0.0).max(0))
        out[name] = worst
    depth = clearance_depth(cfg, samples[:, :, :2]).max(0)
    width = max(b.width for b in cfg.state_bounds[:2])
    out["clearance"] = np.where(depth > TOLERANCE * width, depth, 0.0)
    return out


class Noise(NamedTuple):
    """A run's noise: the sensor's, the actuation's, and that at the last stage too. Every
    run draws the same numbers (seeded), applied or not."""

    label: str
    sensor: bool = True
    actuation: bool = True
    last_stage: bool = True
    seed: int = NOISE_SEED


NOISE_FREE = Noise("noise-free", False, False, False)
NOISY = Noise(
    f"sensor noise {SENSOR_M * 1e3:g} mm / {SENSOR_RAD * 1e3:g} mrad, "
    f"actuation {ACTUATION * 100:g} %"
)
# the noise taken apart (``--noise parts``): where the terminal error comes from
PARTS = (
    Noise("sensor noise alone", actuation=False),
    Noise("actuation error alone", sensor=False),
    Noise("both, the last stage's actuation exact", last_stage=False),
)


class Fleet:
    """Robots from ``starts`` driven by ``client``'s control endpoint at ``method``, with or
    without noise (module docstring)."""

    def __init__(
        self,
        cfg: Config,
        client: httpx.Client,
        name: str,
        method: str,
        trace: int | None = None,
        limits: Config | None = None,
    ) -> None:
        self.cfg, self.client, self.name, self.method = cfg, client, name, method
        self.limits = limits or cfg  # whose bounds and clearance the trajectory is checked against
        self.trace = trace  # the robot whose stages are printed (``--trace``)
        self.latency_ms: list[float] = []

    def ask(self, state: np.ndarray, k: int, goal: Any) -> tuple[int, Any]:
        params: dict[str, Any] = dict(zip(("x", "y", "psi", "phi"), map(float, state), strict=True))
        params |= {"stage": k, "method": self.method}
        if goal is not None:
            params |= {"goal_x": goal[0], "goal_y": goal[1]}
        began = time.perf_counter()
        answer = self.client.get(f"/v1/tables/{self.name}/control", params=params)
        self.latency_ms.append((time.perf_counter() - began) * 1e3)
        body = answer.json()
        return answer.status_code, body

    def drive(self, starts: list[tuple[float, ...]], goals: list[Any], noise: Noise) -> dict:
        cfg = self.cfg
        n, w = len(starts), cfg.phi_dot_weight
        rng = np.random.default_rng(noise.seed)
        states = np.array(starts, dtype=float)
        stranded: dict[int, str] = {}
        cost = np.zeros(n)
        worst = {key: np.zeros(n) for key in ("box", "heading", "pendulum", "clearance")}
        recoveries = 0
        for k in range(cfg.stages):
            td, pd = np.zeros(n), np.zeros(n)
            for i in range(n):
                if i in stranded:
                    continue
                measured = states[i].copy()
                error = rng.normal(0.0, [SENSOR_M, SENSOR_M, SENSOR_RAD, SENSOR_RAD])
                if noise.sensor:
                    measured += error
                status, body = self.ask(measured, k, goals[i])
                if i == self.trace:
                    _trace(noise, k, states[i], measured, status, body)
                if status != 200:
                    stranded[i] = f"stage {k}: {status} {_message(body)}"
                    continue
                recoveries += not body["feasible"]
                td[i], pd[i] = body["theta_dot"], body["phi_dot"]
                cost[i] += cfg.dt_s * (td[i] ** 2 + w * pd[i] ** 2)
            scale_td, scale_pd = 1.0 + rng.normal(0.0, ACTUATION, (2, n))
            if noise.actuation and (noise.last_stage or k < cfg.stages - 1):
                td, pd = td * scale_td, pd * scale_pd
            moving = np.array([i not in stranded for i in range(n)])
            samples = stage(states[moving], td[moving], pd[moving], cfg.radius_m, cfg.dt_s)
            for key, value in excesses(self.limits, samples).items():
                worst[key][moving] = np.maximum(worst[key][moving], value)
            states[moving] = samples[-1]
        targets = np.array([g if g is not None else cfg.goal for g in goals], dtype=float)
        error = np.hypot(*(states[:, :2] - targets).T)
        clear = np.all([worst[key] == 0.0 for key in worst], axis=0)
        return {
            "stranded": stranded,
            "error": error,
            "clear": clear,
            "worst": worst,
            "cost": cost,
            "recoveries": recoveries,
        }


def _trace(
    noise: Noise, k: int, state: np.ndarray, measured: np.ndarray, status: int, body: Any
) -> None:
    """One stage of the traced robot: its state, what it measured, the answer."""
    numbers = " ".join(f"{v:+.4f}" for v in state)
    seen = " ".join(f"{v:+.4f}" for v in measured)
    if status != 200:
        answer = f"{status} {_message(body)}"
    else:
        answer = (f"theta_dot {body['theta_dot']:+.4f} phi_dot {body['phi_dot']:+.4f} "
                  f"feasible {body['feasible']} {body['violations'] or ''}")  # fmt: skip
    print(f"    [{noise.label}] stage {k}: at {numbers}, measured {seen}: {answer}", flush=True)


def _message(body: Any) -> str:
    try:
        return str(body["detail"][0]["msg"])
    except (KeyError, IndexError, TypeError):
        return str(body)[:200]


def _percentiles(values: list[float] | np.ndarray, unit: str, scale: float = 1.0) -> str:
    if len(values) == 0:
        return "none"
    p = np.percentile(np.asarray(values) * scale, [50, 90, 95, 99])
    top = float(np.max(values)) * scale
    return (
        f"median {p[0]:+.3f} / p90 {p[1]:+.3f} / p95 {p[2]:+.3f} / p99 {p[3]:+.3f} / "
        f"max {top:+.3f} {unit}"
    )


def _plans(
    client: httpx.Client, name: str, starts: list, goals: list
) -> tuple[list[float], list[float]]:
    """The polished plan's cost from each start (inf where it does not reach) and each
    request's latency (ms)."""
    costs, latency = [], []
    for start, goal in zip(starts, goals, strict=True):
        body: dict[str, Any] = {"start": dict(zip(("x", "y", "psi", "phi"), start, strict=True))}
        if goal is not None:
            body["goal"] = {"x": goal[0], "y": goal[1]}
        t0 = time.perf_counter()
        path = client.post(f"/v1/tables/{name}/path", json=body).json()
        latency.append((time.perf_counter() - t0) * 1e3)
        costs.append(path["cost"] if path.get("reached") and path.get("feasible") else math.inf)
    return costs, latency


def _arrivals(run: dict, n: int) -> tuple[int, int, int]:
    """A run's arrivals: within 1 mm with every bound held, within 1 cm, and within 1 cm with
    every bound held (a stranded robot arrives nowhere)."""
    stranded, error, clear = run["stranded"], run["error"], run["clear"]
    ok = np.array([i not in stranded for i in range(n)])
    return (
        int(np.sum(ok & clear & (error <= 1e-3))),
        int(np.sum(ok & (error <= 1e-2))),
        int(np.sum(ok & clear & (error <= 1e-2))),
    )


def _pooled(runs: dict, n: int) -> None:
    """Each noisy condition's arrivals summed over its noise seeds (``--noise-seeds``)."""
    kinds: dict[str, list[dict]] = {}  # by the condition's label less its seed, in run order
    for noise, run in runs.items():
        if noise != NOISE_FREE:
            kinds.setdefault(noise.label.split(", noise seed")[0], []).append(run)
    for label, group in kinds.items():
        counts = np.array([_arrivals(run, n) for run in group])
        total = len(group) * n
        print(f"  {label}, over {len(group)} noise seeds ({total} runs): within 1 cm "
              f"{counts[:, 1].sum()} ({100 * counts[:, 1].sum() / total:.1f} %; per seed "
              f"{', '.join(map(str, counts[:, 1]))}), of which {counts[:, 2].sum()} held every "
              f"bound ({100 * counts[:, 2].sum() / total:.1f} %)")  # fmt: skip


def report(label: str, run: dict, n: int, plan_cost: list[float], ref_cost: list[float]) -> None:
    stranded, error = run["stranded"], run["error"]
    ok = np.array([i not in stranded for i in range(n)])
    within_mm, within_cm, clear_cm = _arrivals(run, n)
    print(f"  {label}:")
    print(f"    arrived within 1 mm with every bound and clearance held: {within_mm} of {n} "
          f"({100 * within_mm / n:.1f} %); within 1 cm: {within_cm} ({100 * within_cm / n:.1f} "
          f"%), of which {clear_cm} held every bound ({100 * clear_cm / n:.1f} %)")  # fmt: skip
    print(f"    stranded (an answer other than 200): {len(stranded)}; answers feasible: false "
          f"(recovery) {run['recoveries']}")  # fmt: skip
    for i, why in list(stranded.items())[:3]:
        print(f"      e.g. start {i}: {why}")
    arrived = error[ok]
    if arrived.size:
        print(f"    terminal error: {_percentiles(arrived, 'mm', 1e3)}")
    for key, value in run["worst"].items():
        unit, scale = ("mm", 1e3) if key in ("box", "clearance") else ("mrad", 1e3)
        over = int(np.sum(value[ok] > 0))
        print(f"    worst excess over the {key}: {value[ok].max(initial=0) * scale:.3f} {unit} "
              f"({over} runs over it)")  # fmt: skip
    for name, reference in (("the start's plan", plan_cost), ("the reference optimum", ref_cost)):
        gaps = [
            100 * (c / r - 1) for i, (c, r) in enumerate(zip(run["cost"], reference, strict=True))
            if ok[i] and error[i] <= 1e-2 and math.isfinite(r) and r > 0
        ]  # fmt: skip
        print(f"    cost over {name} ({len(gaps)} arrived within 1 cm): {_percentiles(gaps, '%')}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table", help="a table file, e.g. tables/relative.h5")
    parser.add_argument("--cases", type=int, default=200, help="reachable starts driven")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", default=None, help="the control method (default: the API's)")
    parser.add_argument(
        "--noise", choices=("none", "noisy", "both", "parts", "sensor"), default="both",
        help="parts: the noise taken apart (sensor alone, actuation alone, no last-stage error)",
    )  # fmt: skip
    parser.add_argument(
        "--noise-seeds", type=int, default=1, metavar="K",
        help="run each noisy condition with K seeds of the noise, its arrivals summed",
    )  # fmt: skip
    parser.add_argument("--workers", type=int, default=2, help="processes for missing optima")
    parser.add_argument(
        "--starts", choices=("reference", "served"), default="reference",
        help="the cases driven: those the reference optimum reaches, or (where it has no cache "
        "yet) those whose served path reaches, without the reference's cost",
    )  # fmt: skip
    parser.add_argument("--trace", type=int, help="print this start's stages (its index)")
    parser.add_argument(
        "--limits", metavar="REAL", help="the robot's real limits, a table without the margins "
        "the served one keeps: the trajectory checked against them, the margin priced",
    )  # fmt: skip
    args = parser.parse_args()
    file = Path(args.table).resolve()
    table = open_table(file)
    cfg = table.cfg
    real = open_table(args.limits) if args.limits else table
    rng = np.random.default_rng(args.seed)
    pool: list[tuple[Any, Any]] = []
    reached: list[float | None] = []  # the reference's cost (served: 0) where it reaches
    while sum(r is not None for r in reached) < args.cases and len(pool) < 3 * args.cases:
        batch = [_random_case(cfg, rng) for _ in range(args.cases)]
        pool += batch
        if args.starts == "served":
            reached += [0.0 if plan(table, s, g).feasible else None for s, g in batch]
            continue
        frames = [_goal_frame(s, g) for s, g in pool]
        optima = _optima(str(file), cfg, frames, args.seed, args.workers)
        reached = [r["cost"] if r["feasible"] else None for r in optima]
    chosen = [i for i, r in enumerate(reached) if r is not None][: args.cases]
    ref_cost = [r if (r := reached[i]) is not None and args.starts == "reference" else math.nan
                for i in chosen]  # fmt: skip
    starts = [pool[i][0] for i in chosen]
    goals = [pool[i][1] for i in chosen]
    print(f"{cfg.name} ({cfg.dynamics}): {len(starts)} starts the "
          f"{'reference' if args.starts == 'reference' else 'served path'} reaches "
          f"(of the first {chosen[-1] + 1} cases, seed {args.seed}), method "
          f"{args.method or 'the default'}; eq. 2 by RK4, {SUBSTEPS} steps a stage, "
          f"{SAMPLES} samples a stage")  # fmt: skip
    if args.limits:
        print(f"  checked against the limits of {args.limits} (the robot's real ones), not the "
              "table's own")  # fmt: skip
    with tempfile.TemporaryDirectory() as directory:
        (Path(directory) / file.name).symlink_to(file)
        server = Server(Path(directory), ready_timeout_s=900.0)  # a cold numba cache: minutes
        try:
            client = httpx.Client(base_url=server.url, timeout=60)
            fleet = Fleet(cfg, client, cfg.name, args.method or "", args.trace, real.cfg)
            fleet.method = args.method or _default_method(client)
            conditions = {
                "none": [NOISE_FREE], "noisy": [NOISY], "both": [NOISE_FREE, NOISY], "parts": PARTS,
                "sensor": PARTS[:1]
            }[args.noise]  # fmt: skip
            conditions = [
                c if c == NOISE_FREE or args.noise_seeds == 1 else
                c._replace(label=f"{c.label}, noise seed {c.seed + j}", seed=c.seed + j)
                for c in conditions for j in range(1 if c == NOISE_FREE else args.noise_seeds)
            ]  # fmt: skip
            runs = {noise: fleet.drive(starts, goals, noise) for noise in conditions}
            latency = list(fleet.latency_ms)
            plan_cost, path_ms = _plans(client, cfg.name, starts, goals)
        finally:
            server.stop()
    for noise, run in runs.items():
        report(noise.label, run, len(starts), plan_cost, ref_cost)
    if args.noise_seeds > 1:
        _pooled(runs, len(starts))
    q = np.percentile(latency, [50, 90, 99])
    print(f"  control requests ({len(latency)}, method {fleet.method}): p50 {q[0]:.1f} / "
          f"p90 {q[1]:.1f} / p99 {q[2]:.1f} ms")  # fmt: skip
    q = np.percentile(path_ms, [50, 90, 99])
    print(f"  POST .../path from each start, after the runs ({len(path_ms)}): p50 {q[0]:.1f} / "
          f"p90 {q[1]:.1f} / p99 {q[2]:.1f} ms")  # fmt: skip
    if args.limits:
        _margin_price(real, args.limits, starts, goals, plan_cost)


def _margin_price(
    real: Table, name: str, starts: list, goals: list, plan_cost: list[float]
) -> None:
    """Each start's plan on the served table over its plan on ``real``, signed (``--limits``)."""
    price, lost = [], 0
    for start, goal, cost in zip(starts, goals, plan_cost, strict=True):
        free = plan(real, start, goal)
        if not free.feasible:
            continue
        if math.isfinite(cost):
            price.append(100 * (cost / free.cost - 1))
        else:
            lost += 1
    print(f"  the margin's price, the plan here over the start's plan on {name} ({len(price)} "
          f"reached by both; {lost} reached there only): {_percentiles(price, '%')}")  # fmt: skip


def _default_method(client: httpx.Client) -> str:
    """The method the control endpoint answers by when none is given."""
    schema = client.get("/openapi.json").json()
    for parameter in schema["paths"]["/v1/tables/{name}/control"]["get"]["parameters"]:
        if parameter["name"] == "method":
            return str(parameter["schema"].get("default", "reoptimised"))
    return "reoptimised"


if __name__ == "__main__":
    main()
