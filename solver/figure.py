"""The paper's Fig. 1-3, redrawn from the paper table: the grid ("approximated") path, the
open-loop ("exact") path from (0, 0, 0), and both overlaid; from a relative table, the
closed-loop paths to one goal from starts around it; from a room, the paths to its goal from
starts spread over it. Needs the ``plot`` extra."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from solver.dp.table import Table
from solver.plan.relative import plan
from solver.plan.rollout import rollout

PAPER_START = (0.0, 0.0, 0.0, 0.0)
PAPER_GRID_END = (0.9919, 1.0012)
PAPER_OPEN_LOOP_END = (0.9158, 0.9220)


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ValueError("the figure needs matplotlib: pip install 'sphere-dp[plot]'") from exc
    return plt


def render_paper_figure(table: Table, out: Path) -> list[str]:
    """Write the figure to ``out`` (PNG) and return the lines comparing the end points."""
    plt = _pyplot()

    grid = rollout(table, PAPER_START, "grid")
    open_loop = rollout(table, PAPER_START, "open_loop")
    closed_loop = rollout(table, PAPER_START, "closed_loop")
    (x_lo, x_hi), (y_lo, y_hi) = ((b.lo, b.hi) for b in table.cfg.state_bounds[:2])
    goal = table.cfg.goal

    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.6), constrained_layout=True)
    panels = (
        ("Fig. 1: grid (approximated) path", [(grid, "tab:blue", "grid")]),
        ("Fig. 2: open-loop (exact) path", [(open_loop, "tab:red", "open loop")]),
        (
            "Fig. 3: comparison (+ closed loop)",
            [
                (grid, "tab:blue", "grid"),
                (open_loop, "tab:red", "open loop"),
                (closed_loop, "tab:green", "closed loop"),
            ],
        ),
    )
    for ax, (title, paths) in zip(axes, panels, strict=True):
        for path, colour, label in paths:
            ax.plot(
                path.x,
                path.y,
                "o-",
                color=colour,
                ms=3.5,
                lw=1.4,
                label=f"{label}: ends ({path.x[-1]:.4f}, {path.y[-1]:.4f})",
            )
        ax.plot(*goal, marker="*", color="k", ms=12, ls="none", label="goal")
        ax.add_patch(plt.Rectangle((x_lo, y_lo), x_hi - x_lo, y_hi - y_lo, fill=False, ls="--"))
        ax.set(title=title, xlabel="x [m]", ylabel="y [m]", aspect="equal")
        ax.set_xlim(x_lo - 0.1, x_hi + 0.35)
        ax.set_ylim(y_lo - 0.1, y_hi + 0.35)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"table {table.cfg.name!r} ({table.cfg.mode} mode), start (0, 0, 0)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return [
        f"grid path ends at      ({grid.x[-1]:.4f}, {grid.y[-1]:.4f}); "
        f"paper: ({PAPER_GRID_END[0]}, {PAPER_GRID_END[1]})",
        f"open-loop path ends at ({open_loop.x[-1]:.4f}, {open_loop.y[-1]:.4f}); "
        f"paper: ({PAPER_OPEN_LOOP_END[0]}, {PAPER_OPEN_LOOP_END[1]})",
        f"closed-loop path ends at ({closed_loop.x[-1]:.4f}, {closed_loop.y[-1]:.4f}), "
        f"terminal error {closed_loop.terminal_error * 1e3:.2f} mm",
        f"figure written to {out}",
    ]


RELATIVE_GOAL = (2.0, 1.0)


def _saved(
    plt: Any, fig: Any, ax: Any, goal: tuple[float, float], title: str, out: Path, lines: list[str]
) -> list[str]:
    """The goal's star and the axes' labels drawn, the figure written to ``out``: ``lines``
    and a last one saying where."""
    ax.plot(*goal, marker="*", color="k", ms=14, ls="none")
    ax.set(title=title, xlabel="x [m]", ylabel="y [m]", aspect="equal")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return [*lines, f"figure written to {out}"]


def _draw_path(ax: Any, path: Any, x: float, y: float, psi: float) -> bool:
    """A served path on ``ax``, green if it reached the goal in bounds (returned), red if not,
    with an arrow at its start (x, y) along the heading psi (rolling along (-sin psi, cos
    psi))."""
    good = bool(path.reached and path.admissible)
    ax.plot(path.x, path.y, "o-", ms=2.5, lw=1.2, color="tab:green" if good else "tab:red")
    ax.annotate(
        "",
        xy=(x - 0.15 * math.sin(psi), y + 0.15 * math.cos(psi)),
        xytext=(x, y),
        arrowprops={"arrowstyle": "->", "color": "k"},
    )
    return good


def render_relative_figure(table: Table, out: Path, starts: int = 12) -> list[str]:
    """Closed-loop paths to ``RELATIVE_GOAL`` (world coordinates) from ``starts`` starts around
    it, at 0.4, 0.7 and 0.95 of the table's range in turn, heading at the goal, across it or
    away from it; write the PNG to ``out`` and return one line per path."""
    plt = _pyplot()
    assert table.cfg.range_m is not None
    gx, gy = RELATIVE_GOAL
    fig, ax = plt.subplots(figsize=(6.4, 6.4), constrained_layout=True)
    ax.add_patch(plt.Circle(RELATIVE_GOAL, table.cfg.range_m, fill=False, ls="--", color="grey"))
    lines = []
    for i in range(starts):
        bearing = 2 * math.pi * i / starts
        r = table.cfg.range_m * (0.4, 0.7, 0.95)[i % 3]
        x, y = gx + r * math.cos(bearing), gy + r * math.sin(bearing)
        # heading psi rolls the robot along (-sin psi, cos psi): at the goal, across or away
        at_goal = math.atan2(-(gx - x), gy - y)
        psi = at_goal + (0.0, math.pi / 2, 3 * math.pi / 4, -math.pi / 4)[i % 4]
        path = plan(table, (x, y, psi, 0.0), RELATIVE_GOAL)
        good = _draw_path(ax, path, x, y, psi)
        lines.append(
            f"start ({x:.3f}, {y:.3f}, psi {psi:.3f}): reached {good}, "
            f"terminal error {path.terminal_error * 1e3:.3f} mm, cost {path.cost:.3f}"
        )
    title = f"table {table.cfg.name!r}: {starts} starts to the goal {RELATIVE_GOAL}"
    return _saved(plt, fig, ax, (gx, gy), title, out, lines)


def render_room_figure(table: Table, out: Path, starts: int = 12) -> list[str]:
    """A room (docs/algorithm.md, "Rooms"): its walls, obstacles and clearance zones, and the
    served (polished) paths to the goal from ``starts`` starts spread over the room (a 4 x 3
    lattice of the box, each moved to the nearest clear point of a finer one; headings turning
    a quarter turn from one start to the next), each coloured by whether it reached the goal
    with every state, control and segment in bounds; write the PNG to ``out`` and return one
    line per path."""
    plt = _pyplot()
    room = table.cfg.room
    assert room is not None
    (x_lo, x_hi), (y_lo, y_hi) = ((b.lo, b.hi) for b in table.cfg.state_bounds[:2])
    (wx, wy), c = room.walls, room.clearance_m
    fig, ax = plt.subplots(figsize=(9.0, 6.4), constrained_layout=True)
    ax.add_patch(plt.Rectangle((wx.lo, wy.lo), wx.width, wy.width, fill=False, lw=2.5))
    ax.add_patch(plt.Rectangle((x_lo, y_lo), x_hi - x_lo, y_hi - y_lo, fill=False, ls="--"))
    for o in room.obstacles:
        a, b, r, d = o.numbers
        if o.shape == "disc":
            ax.add_patch(plt.Circle((a, b), r, color="dimgrey"))
            ax.add_patch(plt.Circle((a, b), r + c, fill=False, ls="--", color="dimgrey"))
        else:
            ax.add_patch(plt.Rectangle((a, b), r - a, d - b, color="dimgrey"))
            ax.add_patch(
                plt.Rectangle((a - c, b - c), r - a + 2 * c, d - b + 2 * c, fill=False, ls="--")
            )
        centre = ((a + r) / 2, (b + d) / 2) if o.shape == "rectangle" else (a, b)
        ax.annotate(o.name, centre, ha="center", va="center", color="white", fontsize=8)
    lines = []
    for i in range(starts):
        x = x_lo + (x_hi - x_lo) * (i % 4 + 0.5) / 4
        y = y_lo + (y_hi - y_lo) * (i // 4 + 0.5) / max(1, math.ceil(starts / 4))
        x, y = _clear_point(table, x, y)
        psi = -math.pi + (math.pi / 2) * (i % 4)
        path = plan(table, (x, y, psi, 0.0), None)
        good = _draw_path(ax, path, x, y, psi)
        lines.append(
            f"start ({x:.3f}, {y:.3f}, psi {psi:.3f}): reached in bounds {good}, "
            f"refined {path.refined}, cost {path.cost:.3f}"
        )
    title = (
        f"table {table.cfg.name!r}: {starts} starts to the goal {table.cfg.goal} "
        "(green: reached in bounds)"
    )
    return _saved(plt, fig, ax, table.cfg.goal, title, out, lines)


def _clear_point(table: Table, x: float, y: float) -> tuple[float, float]:
    """(x, y) if the contact point there is clear of the room's obstacles, else the nearest
    clear point of a 0.05 m lattice of the box."""
    room = table.cfg.room
    assert room is not None
    if room.blocking(x, y) is None:
        return x, y
    (xb, yb) = table.cfg.state_bounds[:2]
    lattice = [
        (xb.lo + 0.05 * i, yb.lo + 0.05 * j)
        for i in range(int(xb.width / 0.05) + 1)
        for j in range(int(yb.width / 0.05) + 1)
    ]
    clear = [p for p in lattice if room.blocking(*p) is None]
    return min(clear, key=lambda p: math.hypot(p[0] - x, p[1] - y))
