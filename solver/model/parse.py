"""A table's TOML config read and validated into a ``solver.model.config.Config``: every error
names the offending key (``SCHEMA``: the keys each table may hold)."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tomli_w

from solver.model.config import (
    CONTROL_AXES,
    CONTROL_BOUND_KEYS,
    DYNAMICS,
    KINDS,
    LOOKUPS,
    MODES,
    RECOVERY_MARGIN_M,
    RECOVERY_MARGIN_RAD,
    STATE_AXES,
    STATE_BOUND_KEYS,
    Axis,
    Bounds,
    Config,
    Obstacle,
    Room,
)
from solver.model.errors import ConfigError

# A grid may overshoot a bound by rounding (the paper writes pi/2 as 1.57).
_GRID_SLACK = 1e-9

SCHEMA: dict[str, set[str]] = {
    "": {"kind", "mode", "dynamics", "robot", "task", "bounds", "grid", "solver", "room"},
    "robot": {"radius_m", "gear_shaft", "gear_pendulum"},
    "task": {"horizon_s", "stages", "goal", "goal_tolerance_m"},
    "bounds": set(
        STATE_BOUND_KEYS
        + CONTROL_BOUND_KEYS
        + ("range_m", "recovery_margin_m", "recovery_margin_rad")
    ),
    "grid": set(STATE_AXES + CONTROL_AXES),
    "solver": {"lookup", "terminal_penalty", "rollout_refine", "rotations", "rollout_candidates"},
    "room": {"x_m", "y_m", "clearance_m", "discs", "rectangles"},
}
_OBSTACLE_KEYS = {"discs": {"name", "centre_m", "radius_m"}, "rectangles": {"name", "x_m", "y_m"}}
_REQUIRED_TABLES = ("robot", "task", "bounds", "grid")


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML config; the table's name is the file's stem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror}") from exc
    try:
        return parse_config(text, name=path.stem)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def parse_description(description: Mapping[str, Any], name: str, max_work: float) -> Config:
    """A config sent as data (a TOML file read by ``tomllib`` and sent as JSON, say), validated
    as ``parse_config`` validates its TOML text, which it becomes (``source_toml``); past
    ``max_work`` states x controls x stages a ``ConfigError`` before anything costly."""
    _check_values(description, "")
    return parse_config(tomli_w.dumps(dict(description)), name, max_work)


def _check_values(value: Any, label: str) -> None:
    """``ConfigError`` naming a key whose value has no TOML form (a JSON null)."""
    if value is None:
        raise ConfigError(f"{label or 'the config'}: null is not a value (omit the key)")
    if isinstance(value, Mapping):
        for key, item in value.items():
            _check_values(item, f"{label}.{key}" if label else str(key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _check_values(item, f"{label}[{i}]")


def parse_config(text: str, name: str, max_work: float | None = None) -> Config:
    """A config's TOML ``text`` validated into a ``Config`` named ``name``: ``ConfigError``
    naming the key at fault, and past ``max_work`` states x controls x stages (None: no
    limit) one naming the grid, before the checks that walk it."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"invalid TOML: {exc}") from exc
    _check_keys(raw)

    kind = _choice(raw, "kind", KINDS, default="workspace")
    mode = _choice(raw, "mode", MODES, default="exact")
    dynamics = _choice(raw, "dynamics", DYNAMICS, default="euler")
    robot, task, bounds, grid = (raw[t] for t in _REQUIRED_TABLES)
    solver = raw.get("solver", {})

    radius_m = _positive(robot, "robot.radius_m")
    gear_shaft = _positive(robot, "robot.gear_shaft")
    gear_pendulum = _positive(robot, "robot.gear_pendulum")
    horizon_s = _positive(task, "task.horizon_s")
    stages = _integer(task, "task.stages", minimum=1)
    goal_tolerance_m = _positive(task, "task.goal_tolerance_m", default=1e-3)
    control_bounds = tuple(_bounds(bounds, f"bounds.{k}") for k in CONTROL_BOUND_KEYS)
    control_grid = tuple(
        _axis(grid, f"grid.{a}", b, min_points=1)
        for a, b in zip(CONTROL_AXES, control_bounds, strict=True)
    )
    if math.prod(a.n for a in control_grid) > MAX_CONTROLS:
        raise ConfigError(
            f"grid.theta_dot, grid.phi_dot: {control_grid[0].n} x {control_grid[1].n} controls; "
            f"a table holds at most {MAX_CONTROLS:,}"
        )
    room = None
    if kind == "relative":
        if "room" in raw:
            raise ConfigError("room: only a workspace table has a room; a relative one has no box")
        goal, range_m, state_bounds, state_grid = _relative_states(task, bounds, grid)
        _check_work(state_grid, control_grid, stages, max_work)
    else:
        if "room" in raw:
            room = _room(raw["room"], radius_m, bounds)
            bounds = _room_box(room, bounds)
        goal, range_m, state_bounds, state_grid = _workspace_states(task, bounds, grid)
        _check_work(state_grid, control_grid, stages, max_work)
        if room is not None:
            _check_room(room, goal, state_grid)
    recovery_margin_m = _positive(bounds, "bounds.recovery_margin_m", RECOVERY_MARGIN_M)
    recovery_margin_rad = _positive(bounds, "bounds.recovery_margin_rad", RECOVERY_MARGIN_RAD)
    if mode == "exact" and stages < 2:
        raise ConfigError("task.stages: exact mode needs at least 2 stages")

    lookup = _choice(solver, "lookup", LOOKUPS, default="linear", label="solver.lookup")
    if mode == "exact" and lookup != "linear":
        raise ConfigError(
            "solver.lookup: exact mode interpolates linearly; 'nearest' is paper mode"
        )
    terminal_penalty = _positive(solver, "solver.terminal_penalty", default=1000.0)
    if mode == "exact" and "terminal_penalty" in solver:
        raise ConfigError("solver.terminal_penalty: only paper mode uses a terminal penalty")
    rollout_refine = _integer(solver, "solver.rollout_refine", minimum=1, default=1)
    rollout_candidates = _integer(solver, "solver.rollout_candidates", minimum=0, default=0)
    # two frames: on a square grid, a quarter turn apart repeat (solver.plan.relative.rotations)
    default_rotations = min(2, state_grid[2].n) if kind == "relative" else 1
    rotations = _integer(solver, "solver.rotations", minimum=1, default=default_rotations)
    if kind != "relative" and rotations != 1:
        raise ConfigError("solver.rotations: only a relative table plans in rotated frames")
    if rotations > state_grid[2].n:
        raise ConfigError(
            f"solver.rotations: at most one per heading node ({state_grid[2].n}), got {rotations}"
        )

    return Config(
        name=name,
        kind=kind,
        mode=mode,
        radius_m=radius_m,
        gear_shaft=gear_shaft,
        gear_pendulum=gear_pendulum,
        horizon_s=horizon_s,
        stages=stages,
        goal=goal,
        goal_tolerance_m=goal_tolerance_m,
        state_bounds=state_bounds,  # type: ignore[arg-type]
        control_bounds=control_bounds,  # type: ignore[arg-type]
        state_grid=state_grid,  # type: ignore[arg-type]
        control_grid=control_grid,  # type: ignore[arg-type]
        lookup=lookup,
        terminal_penalty=terminal_penalty,
        rollout_refine=rollout_refine,
        source_toml=text,
        range_m=range_m,
        rotations=rotations,
        rollout_candidates=rollout_candidates,
        dynamics=dynamics,
        room=room,
        recovery_margin_m=recovery_margin_m,
        recovery_margin_rad=recovery_margin_rad,
    )


_States = tuple[tuple[float, float], float | None, tuple[Bounds, ...], tuple[Axis, ...]]


def _workspace_states(
    task: dict[str, Any], bounds: dict[str, Any], grid: dict[str, Any]
) -> _States:
    """Goal, state bounds and state grid of a workspace table: a fixed goal in a box."""
    if "range_m" in bounds:
        raise ConfigError("bounds.range_m: only a relative table has a range; this one has a box")
    goal = _pair(task, "task.goal")
    if bounds.get("psi_rad") == "periodic":
        box = tuple(_bounds(bounds, f"bounds.{k}") for k in ("x_m", "y_m"))
        phi_bounds = _bounds(bounds, "bounds.phi_rad")
        state_bounds = (*box, Bounds(-math.pi, math.pi), phi_bounds)
        state_grid = (
            *(_axis(grid, f"grid.{a}", b, min_points=2) for a, b in zip("xy", box, strict=True)),
            _periodic_heading(grid),
            _axis(grid, "grid.phi", phi_bounds, min_points=2),
        )
    else:
        state_bounds = tuple(_bounds(bounds, f"bounds.{k}") for k in STATE_BOUND_KEYS)
        state_grid = tuple(
            _axis(grid, f"grid.{a}", b, min_points=2)
            for a, b in zip(STATE_AXES, state_bounds, strict=True)
        )
    for label, value, b in (("x", goal[0], state_bounds[0]), ("y", goal[1], state_bounds[1])):
        if not b.contains(value):
            raise ConfigError(
                f"task.goal: {label}={value:g} is outside bounds [{b.lo:g}, {b.hi:g}]"
            )
    return goal, None, state_bounds, state_grid


def _relative_states(task: dict[str, Any], bounds: dict[str, Any], grid: dict[str, Any]) -> _States:
    """Goal, state bounds and state grid of a relative table (``Config``'s docstring): the goal
    is the origin, x and y are bounded by their grid, which must cover ``range_m`` either side,
    and psi is periodic on [-pi, pi)."""
    if "goal" in task:
        raise ConfigError(
            "task.goal: a relative table serves any goal; clients give it with each request"
        )
    for key in STATE_BOUND_KEYS[:3]:
        if key in bounds:
            raise ConfigError(
                f"bounds.{key}: a relative table has no workspace box and a periodic heading; "
                "bound the start-goal distance with bounds.range_m"
            )
    range_m = _positive(bounds, "bounds.range_m")
    unbounded = Bounds(-math.inf, math.inf)
    x_axis, y_axis = (_axis(grid, f"grid.{a}", unbounded, min_points=2) for a in ("x", "y"))
    for label, a in (("grid.x", x_axis), ("grid.y", y_axis)):
        if a.lo > -range_m or a.hi < range_m:
            raise ConfigError(
                f"{label}: grid [{a.lo:g}, {a.hi:g}] must cover bounds.range_m={range_m:g} "
                "on both sides of the goal"
            )
    heading = Bounds(-math.pi, math.pi)
    phi_bounds = _bounds(bounds, "bounds.phi_rad")
    phi = _axis(grid, "grid.phi", phi_bounds, min_points=2)
    state_bounds = (Bounds(x_axis.lo, x_axis.hi), Bounds(y_axis.lo, y_axis.hi), heading, phi_bounds)
    state_grid = (x_axis, y_axis, _periodic_heading(grid), phi)
    return (0.0, 0.0), range_m, state_bounds, state_grid


def _periodic_heading(grid: dict[str, Any]) -> Axis:
    """A periodic heading's grid: ``[-pi, pi, n]``, n nodes on [-pi, pi)."""
    psi = _axis(grid, "grid.psi", Bounds(-math.pi, math.pi), min_points=3)
    if abs(psi.lo + math.pi) > _GRID_SLACK or abs(psi.hi - math.pi) > _GRID_SLACK:
        raise ConfigError(
            f"grid.psi: a periodic heading's grid must be [-pi, pi, n] (n nodes on "
            f"[-pi, pi)), got [{psi.lo:g}, {psi.hi:g}]"
        )
    return Axis(-math.pi, math.pi, psi.n, periodic=True)


def _room(raw: Any, radius_m: float, bounds: dict[str, Any]) -> Room:
    """A room from its TOML table (``Room``): walls, clearance (default: the sphere's radius)
    and obstacles, each named by its key where it is wrong."""
    if not isinstance(raw, dict):
        raise ConfigError(f"room: must be a table, got {type(raw).__name__}")
    for key in ("x_m", "y_m"):
        if key in bounds:
            raise ConfigError(
                f"bounds.{key}: a room's box is its walls (room.{key}) less room.clearance_m"
            )
    walls = (_bounds(raw, "room.x_m"), _bounds(raw, "room.y_m"))
    clearance = _number(raw, "room.clearance_m", default=radius_m)
    if clearance <= 0:
        raise ConfigError(
            f"room.clearance_m: must be > 0 (a sphere keeps its radius from a wall), got "
            f"{clearance:g}"
        )
    for wall, label in zip(walls, ("room.x_m", "room.y_m"), strict=True):
        if wall.width <= 2 * clearance:
            raise ConfigError(
                f"{label}: the room is {wall.width:g} m wide, no more than twice the clearance "
                f"({clearance:g} m)"
            )
    obstacles = []
    for shape, key in (("disc", "discs"), ("rectangle", "rectangles")):
        entries = raw.get(key, [])
        if not isinstance(entries, list):
            raise ConfigError(f"room.{key}: must be an array of tables, got {entries!r}")
        for i, entry in enumerate(entries):
            obstacles.append(_obstacle(entry, shape, f"room.{key}[{i}]", _OBSTACLE_KEYS[key]))
    return Room(walls=walls, clearance_m=clearance, obstacles=tuple(obstacles))


def _obstacle(entry: Any, shape: str, label: str, allowed: set[str]) -> Obstacle:
    if not isinstance(entry, dict):
        raise ConfigError(f"{label}: must be a table, got {entry!r}")
    for key in entry:
        if key not in allowed:
            raise ConfigError(f"unknown key {label}.{key} (allowed: {', '.join(sorted(allowed))})")
    name = entry.get("name", label)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{label}.name: must be a non-empty string, got {name!r}")
    if shape == "disc":
        cx, cy = _pair(entry, f"{label}.centre_m")
        numbers = (cx, cy, _positive(entry, f"{label}.radius_m"), 0.0)
    else:
        x, y = _bounds(entry, f"{label}.x_m"), _bounds(entry, f"{label}.y_m")
        numbers = (x.lo, y.lo, x.hi, y.hi)
    return Obstacle(name=name, shape=shape, numbers=numbers)


def _room_box(room: Room, bounds: dict[str, Any]) -> dict[str, Any]:
    """``bounds`` with the room's box: its walls less the clearance."""
    c = room.clearance_m
    x, y = room.walls
    return {**bounds, "x_m": [x.lo + c, x.hi - c], "y_m": [y.lo + c, y.hi - c]}


# A table stores a control as its index in the control grid, a uint16 (solver.dp.table).
MAX_CONTROLS = 65_535


def _check_work(
    state_grid: tuple[Axis, ...], control_grid: tuple[Axis, ...], stages: int, most: float | None
) -> None:
    """``ConfigError`` for a table of more than ``most`` states x controls x stages."""
    states = math.prod(a.n for a in state_grid)
    controls = math.prod(a.n for a in control_grid)
    if most is not None and states * controls * stages > most:
        raise ConfigError(
            f"grid: this table has {states:,} states x {controls:,} controls x {stages} stages "
            f"= {states * controls * stages:.3g}; the most allowed here is {most:.3g}"
        )


def _check_room(room: Room, goal: tuple[float, float], state_grid: tuple[Axis, ...]) -> None:
    """The goal clear of every obstacle, and some node of the x-y grid clear of them all."""
    for i, obstacle in enumerate(room.obstacles):
        if obstacle.depth(goal[0], goal[1], room.clearance_m) > 0.0:
            raise ConfigError(
                f"{_obstacle_label(room, i)}: obstacle {obstacle.name!r} covers the goal "
                f"({goal[0]:g}, {goal[1]:g}) within its clearance of {room.clearance_m:g} m"
            )
    xs, ys = (axis.values() for axis in state_grid[:2])
    if all(room.blocking(x, y) is not None for x in xs for y in ys):
        raise ConfigError("grid: no node of the x-y grid is clear of the room's obstacles")


def _obstacle_label(room: Room, i: int) -> str:
    discs = sum(o.shape == "disc" for o in room.obstacles)
    return f"room.discs[{i}]" if i < discs else f"room.rectangles[{i - discs}]"


def _check_keys(raw: dict[str, Any]) -> None:
    for key in raw:
        if key not in SCHEMA[""]:
            raise ConfigError(f"unknown key {key!r} (allowed: {', '.join(sorted(SCHEMA['']))})")
    for table in _REQUIRED_TABLES:
        if table not in raw:
            raise ConfigError(f"missing table [{table}]")
    for table, allowed in SCHEMA.items():
        if not table or table not in raw:
            continue
        if not isinstance(raw[table], dict):
            raise ConfigError(f"{table}: must be a table, got {type(raw[table]).__name__}")
        for key in raw[table]:
            if key not in allowed:
                raise ConfigError(
                    f"unknown key {table}.{key} (allowed: {', '.join(sorted(allowed))})"
                )


def _leaf(label: str) -> str:
    return label.rsplit(".", 1)[-1]


def _number(table: dict[str, Any], label: str, default: float | None = None) -> float:
    key = _leaf(label)
    if key not in table:
        if default is None:
            raise ConfigError(f"{label}: missing")
        return default
    return _as_number(table[key], label)


def _as_number(value: Any, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{label}: must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{label}: must be finite, got {value!r}")
    return float(value)


def _positive(table: dict[str, Any], label: str, default: float | None = None) -> float:
    value = _number(table, label, default)
    if value <= 0:
        raise ConfigError(f"{label}: must be > 0, got {value:g}")
    return value


def _integer(table: dict[str, Any], label: str, minimum: int, default: int | None = None) -> int:
    key = _leaf(label)
    if key not in table:
        if default is None:
            raise ConfigError(f"{label}: missing")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{label}: must be an integer, got {value!r}")
    if value < minimum:
        raise ConfigError(f"{label}: must be >= {minimum}, got {value}")
    return value


def _list(table: dict[str, Any], label: str, length: int, shape: str) -> list[Any]:
    value = table.get(_leaf(label))
    if value is None:
        raise ConfigError(f"{label}: missing")
    if not isinstance(value, list) or len(value) != length:
        raise ConfigError(f"{label}: must be {shape}, got {value!r}")
    return value


def _pair(table: dict[str, Any], label: str) -> tuple[float, float]:
    value = _list(table, label, 2, "a list of two numbers")
    return _as_number(value[0], f"{label}[0]"), _as_number(value[1], f"{label}[1]")


def _bounds(table: dict[str, Any], label: str) -> Bounds:
    lo, hi = _pair(table, label)
    if lo >= hi:
        raise ConfigError(f"{label}: lo={lo:g} must be < hi={hi:g}")
    return Bounds(lo, hi)


def _axis(table: dict[str, Any], label: str, bounds: Bounds, min_points: int) -> Axis:
    value = _list(table, label, 3, "[lo, hi, n]")
    lo = _as_number(value[0], f"{label}[0] (lo)")
    hi = _as_number(value[1], f"{label}[1] (hi)")
    n = value[2]
    if isinstance(n, bool) or not isinstance(n, int):
        raise ConfigError(f"{label}[2] (n): must be an integer, got {n!r}")
    if n < min_points:
        raise ConfigError(f"{label}: the grid needs at least {min_points} points, got n={n}")
    if lo > hi or (n > 1 and lo == hi):
        raise ConfigError(f"{label}: lo={lo:g} must be < hi={hi:g}")
    if lo < bounds.lo - _GRID_SLACK or hi > bounds.hi + _GRID_SLACK:
        raise ConfigError(
            f"{label}: grid [{lo:g}, {hi:g}] leaves the bounds [{bounds.lo:g}, {bounds.hi:g}]"
        )
    return Axis(lo, hi, n)


def _choice(
    table: dict[str, Any], key: str, allowed: tuple[str, ...], default: str, label: str = ""
) -> str:
    label = label or key
    value = table.get(key, default)
    if value not in allowed:
        raise ConfigError(f"{label}: must be one of {', '.join(allowed)}, got {value!r}")
    return str(value)
