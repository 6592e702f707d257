"""Where served paths land on the robot: their controls held over each stage on the continuous
model (eq. 2), the fidelity of a table's dynamics.

    python benchmarks/fidelity.py [tables/default.h5] [--cases 200] [--seed 0]
    python benchmarks/fidelity.py tables/relative.h5

Cases as in ``benchmarks/accuracy.py`` (random admissible starts; on a relative table (start,
goal) pairs). Each served path (``plan``: polished) that the service calls feasible is driven
from its start through eq. 2 by SciPy's DOP853 (rtol 1e-12), an integrator that shares no code
with the model or with the reference optimum, each stage's control held (a motor controller's
velocity set-point). Prints the table's dynamics, the paper start's landing (goal (1, 1) on a
relative table), the terminal error's median / p90 / max, the share within 1 mm, and the share
within 1 mm with every bound of the table held along the whole trajectory (sampled
``SAMPLES`` times per stage, not only at the stage points).

    python benchmarks/fidelity.py --figure docs/fidelity.png

draws the paper start's plans to (1, 1) from ``tables/default.h5`` (Euler) and
``tables/relative.h5``, both driven through eq. 2, with their end points.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np
from accuracy import REACHED_M, _random_case  # type: ignore[import-not-found]
from scipy.integrate import solve_ivp

from solver.dp.table import open_table
from solver.model.config import Config
from solver.plan.relative import plan

SAMPLES = 64
TOLERANCE = 1e-6  # of a bound's width, as the model's (solver.model.dynamics.BOUND_TOLERANCE)


def continuous(cfg: Config, start: tuple[float, ...], controls: np.ndarray) -> np.ndarray:
    """States along eq. 2 from ``start``, each control held for ``dt``: (N * SAMPLES + 1, 4)."""

    def rates(_: float, s: np.ndarray, td: float, pd: float) -> list[float]:
        c_phi = math.cos(s[3])
        return [
            cfg.radius_m * (-td * c_phi * math.sin(s[2]) + pd * math.cos(s[2])),
            cfg.radius_m * (td * c_phi * math.cos(s[2]) + pd * math.sin(s[2])),
            -td * math.sin(s[3]),
            pd,
        ]

    states, here = [np.asarray(start, dtype=float)], np.asarray(start, dtype=float)
    times = np.linspace(0.0, cfg.dt_s, SAMPLES + 1)
    for td, pd in controls:
        solution = solve_ivp(
            rates, (0.0, cfg.dt_s), here, args=(td, pd), method="DOP853", rtol=1e-12,
            atol=1e-12, t_eval=times,
        )  # fmt: skip
        states.extend(solution.y.T[1:])
        here = solution.y[:, -1]
    return np.array(states)


def _outside(cfg: Config, states: np.ndarray, goal: Any) -> float:
    """The largest excess over the table's state bounds along ``states`` (units of each bound's
    width; 0 inside): phi on every table, the box and the heading on a workspace table."""
    axes = [3] if cfg.relative else [0, 1, 2, 3]
    worst = 0.0
    for a in axes:
        b = cfg.state_bounds[a]
        excess = np.maximum(b.lo - states[:, a], states[:, a] - b.hi) / b.width
        worst = max(worst, float(excess.max()) - TOLERANCE)
    return max(worst, 0.0)


def landing(table: Any, start: tuple[float, ...], goal: Any) -> tuple[bool, float, float]:
    """The served path from ``start`` on eq. 2: (called feasible, terminal error m, excess)."""
    path = plan(table, start, goal)
    states = continuous(table.cfg, start, np.column_stack([path.theta_dot, path.phi_dot]))
    target = goal if goal is not None else table.cfg.goal
    error = float(math.hypot(states[-1, 0] - target[0], states[-1, 1] - target[1]))
    return path.feasible, error, _outside(table.cfg, states, goal)


def figure(out: str) -> None:
    """The paper start's plans from the default and relative tables on eq. 2 (docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 5.6), constrained_layout=True)
    start = (0.0, 0.0, 0.0, 0.0)
    for file, colour in (("tables/default.h5", "tab:red"), ("tables/relative.h5", "tab:green")):
        table = open_table(file)
        goal = (1.0, 1.0) if table.cfg.relative else None
        path = plan(table, start, goal)
        states = continuous(table.cfg, start, np.column_stack([path.theta_dot, path.phi_dot]))
        end = states[-1]
        miss = math.hypot(end[0] - 1.0, end[1] - 1.0) * 1e3
        name = table.cfg.name
        label = f"{name} ({table.cfg.dynamics}): ends ({end[0]:.4f}, {end[1]:.4f}), {miss:.1f} mm"
        ax.plot(states[:, 0], states[:, 1], color=colour, lw=1.6, label=label)
        stages = f"{name}: the plan's stage points"
        ax.plot(path.x, path.y, "o", color=colour, ms=3.5, mfc="none", label=stages)
        ax.plot(end[0], end[1], "x", color=colour, ms=9, mew=2)
    ax.plot(1.0, 1.0, marker="*", color="k", ms=12, ls="none", label="goal (1, 1)")
    ax.add_patch(plt.Rectangle((0.0, 0.0), 1.0, 1.0, fill=False, ls="--"))
    ax.set(
        title="paper start (0, 0, 0, 0): plans driven through eq. 2, each control held",
        xlabel="x [m]", ylabel="y [m]", aspect="equal",
    )  # fmt: skip
    ax.legend(fontsize=7, loc="upper left")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"figure written to {out}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table", nargs="?", default="tables/default.h5")
    parser.add_argument("--cases", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--figure", help="draw the paper start's plans to this PNG instead")
    args = parser.parse_args()
    if args.figure:
        figure(args.figure)
        return
    table = open_table(args.table)
    cfg = table.cfg
    paper_goal = (1.0, 1.0) if cfg.relative else None
    _, error, _ = landing(table, (0.0, 0.0, 0.0, 0.0), paper_goal)
    print(
        f"table {args.table}: dynamics {cfg.dynamics}, dt {cfg.dt_s:g} s; paper start "
        f"(0, 0, 0, 0) to (1, 1) on eq. 2: terminal error {error:.2e} m"
    )
    rng = np.random.default_rng(args.seed)
    rows = [landing(table, *_random_case(cfg, rng)) for _ in range(args.cases)]
    served = [(e, x) for feasible, e, x in rows if feasible]
    errors = np.array([e for e, _ in served])
    within = sum(e <= REACHED_M for e, _ in served)
    held = sum(e <= REACHED_M and x == 0.0 for e, x in served)
    p50, p90 = np.percentile(errors, [50, 90])
    print(
        f"{args.cases} random cases (seed {args.seed}), {len(served)} served as feasible; on "
        f"eq. 2: terminal error median {p50:.2e} m, p90 {p90:.2e} m, max {errors.max():.2e} m; "
        f"within 1 mm {within}/{len(served)} ({within / len(served):.1%}); within 1 mm "
        f"with every bound held along the trajectory {held}/{len(served)} "
        f"({held / len(served):.1%})"
    )


if __name__ == "__main__":
    main()
