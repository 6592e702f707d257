"""Table configuration: a frozen, validated description of the robot, the task and the grids.

Built from TOML by ``solver.model.parse`` and passed explicitly; every error names the
offending key.
The quantities are those of the paper's section IV (docs/algorithm.md): sphere radius rho,
horizon T, N stages, gear ratios of eq. 13, the state and control bounds, and the quantization.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from solver.model.errors import InputError
from solver.model.room import DISC, RECTANGLE, obstacle_depth

MODES = ("paper", "exact")
DYNAMICS = ("euler", "zoh")  # solver.model.dynamics: forward Euler (eq. 10-11), the zero-order hold
KINDS = ("workspace", "relative")
LOOKUPS = ("nearest", "linear")
STATE_AXES = ("x", "y", "psi", "phi")
State = tuple[float, float, float, float]  # (x, y, psi, phi): a state of the robot
CONTROL_AXES = ("theta_dot", "phi_dot")

# Bounds are given under these keys, units in the name.
STATE_BOUND_KEYS = ("x_m", "y_m", "psi_rad", "phi_rad")
CONTROL_BOUND_KEYS = ("theta_dot_rad_s", "phi_dot_rad_s")

# Bounds hold to this fraction of their width: a state computed on a bound up to rounding
# (a node on the box's edge moved along it, say) stays feasible however the sum was ordered
# (``solver.model.dynamics.violation``; a request's state is judged by the same rule).
BOUND_TOLERANCE = 1e-6
# How far outside the admissible region a control request's state may lie and still be
# answered with the control that brings it back (docs/http-api.md): what sensor noise and model
# mismatch produce (``bounds.recovery_margin_m``, ``bounds.recovery_margin_rad``).
RECOVERY_MARGIN_M = 0.05
RECOVERY_MARGIN_RAD = 0.05


@dataclass(frozen=True)
class Axis:
    """A uniform grid ``lo, lo + step, ..., hi`` of ``n`` points."""

    lo: float
    hi: float
    n: int
    periodic: bool = False  # n nodes on [lo, hi), hi identified with lo (a relative heading)

    @property
    def step(self) -> float:
        if self.periodic:
            return (self.hi - self.lo) / self.n
        return (self.hi - self.lo) / (self.n - 1) if self.n > 1 else 0.0

    def values(self) -> list[float]:
        return [self.lo + i * self.step for i in range(self.n)] if self.n > 1 else [self.lo]


@dataclass(frozen=True)
class Bounds:
    lo: float
    hi: float

    @property
    def width(self) -> float:
        return self.hi - self.lo

    def contains(self, value: float) -> bool:
        return self.lo <= value <= self.hi

    def excess(self, value: float) -> float:
        """How far ``value`` lies outside the bounds (<= 0 inside), less ``BOUND_TOLERANCE``
        of the width: > 0 only where the model's ``violation`` is."""
        return max(self.lo - value, value - self.hi) - BOUND_TOLERANCE * self.width


@dataclass(frozen=True)
class Obstacle:
    """A room's obstacle by its physical outline (``solver.model.room``): a disc, ``numbers`` =
    ``(cx, cy, r, 0)``, or an axis-aligned rectangle, ``(x0, y0, x1, y1)``."""

    name: str
    shape: str  # "disc" or "rectangle"
    numbers: tuple[float, float, float, float]

    def depth(self, x: float, y: float, clearance: float) -> float:
        """How far (m) the point (x, y) lies inside the obstacle's clearance zone (<= 0:
        clear)."""
        return float(obstacle_depth(self.row, clearance, x, y, x, y))

    @cached_property
    def row(self) -> np.ndarray:
        """The obstacle as a row of ``Problem.obstacles`` (``solver.model.room``)."""
        return np.array([DISC if self.shape == "disc" else RECTANGLE, *self.numbers])


@dataclass(frozen=True)
class Room:
    """A workspace table's room (docs/algorithm.md, "Rooms"): its walls, the obstacles, and the
    clearance the contact point keeps from every wall and obstacle outline, within a stage's
    whole segment. The state box is the walls less the clearance."""

    walls: tuple[Bounds, Bounds]
    clearance_m: float
    obstacles: tuple[Obstacle, ...]

    def blocking(self, x: float, y: float) -> Obstacle | None:
        """The first obstacle whose clearance zone holds the point (x, y), if any."""
        for obstacle in self.obstacles:
            if obstacle.depth(x, y, self.clearance_m) > 0.0:
                return obstacle
        return None

    def deepest(self, x: float, y: float) -> tuple[Obstacle, float] | None:
        """The obstacle whose clearance zone the point (x, y) lies deepest in, and how deep
        (m, beyond ``BOUND_TOLERANCE`` of the walls' larger width: the model's rule), if any."""
        slack = BOUND_TOLERANCE * max(w.width for w in self.walls)
        found = max(
            ((o, o.depth(x, y, self.clearance_m) - slack) for o in self.obstacles),
            key=lambda pair: pair[1],
            default=None,
        )
        return found if found is not None and found[1] > 0.0 else None


@dataclass(frozen=True)
class Config:
    """Everything a table is built from. ``name`` is the config file's stem (docs/http-api.md).

    A ``relative`` table (docs/algorithm.md, "Any start, any goal") lives in the goal's frame:
    its goal is the origin, x and y are positions relative to it, bounded only by the grid's
    extent, which covers a disc of radius ``range_m``; its heading axis is periodic on
    [-pi, pi).
    """

    name: str
    kind: str
    mode: str
    radius_m: float
    gear_shaft: float
    gear_pendulum: float
    horizon_s: float
    stages: int
    goal: tuple[float, float]
    goal_tolerance_m: float
    state_bounds: tuple[Bounds, Bounds, Bounds, Bounds]
    control_bounds: tuple[Bounds, Bounds]
    state_grid: tuple[Axis, Axis, Axis, Axis]
    control_grid: tuple[Axis, Axis]
    lookup: str
    terminal_penalty: float
    rollout_refine: int
    source_toml: str
    range_m: float | None = None  # relative tables: the largest start-goal distance served
    rotations: int = 1  # relative tables: frames tried per request (solver.plan.relative)
    rollout_candidates: int = 0  # closed loop: controls simulated per stage (solver.plan.rollout)
    dynamics: str = "euler"  # the stage map (solver.model.dynamics): "euler" (eq. 10-11) or "zoh"
    room: Room | None = None  # workspace tables: walls, obstacles and clearance (solver.model.room)
    recovery_margin_m: float = RECOVERY_MARGIN_M  # a control request's state beyond the box
    recovery_margin_rad: float = RECOVERY_MARGIN_RAD  # ... and beyond an angle's bound

    @property
    def dt_s(self) -> float:
        return self.horizon_s / self.stages

    @property
    def phi_dot_weight(self) -> float:
        """Weight of phi_dot^2 in J (eq. 14-15): (gear_pendulum / gear_shaft)^2."""
        return (self.gear_pendulum / self.gear_shaft) ** 2

    @property
    def state_shape(self) -> tuple[int, int, int, int]:
        nx, ny, npsi, nphi = (a.n for a in self.state_grid)
        return nx, ny, npsi, nphi

    @property
    def control_shape(self) -> tuple[int, int]:
        return self.control_grid[0].n, self.control_grid[1].n

    @property
    def relative(self) -> bool:
        return self.kind == "relative"

    @property
    def periodic_heading(self) -> bool:
        """Whether psi is unbounded, its grid periodic on [-pi, pi) (relative tables, and
        workspace tables with ``bounds.psi_rad = "periodic"``)."""
        return self.state_grid[2].periodic

    def check_stage(self, stage: int) -> None:
        """Raise ``InputError`` for a stage outside [0, N-1]."""
        if not 0 <= stage <= self.stages - 1:
            raise InputError("stage", f"stage={stage} is out of range [0, {self.stages - 1}]")

    def check_state(
        self, state: tuple[float, float, float, float], stage: int = 0, recover: bool = False
    ) -> tuple[Excursion, ...]:
        """Raise ``InputError`` naming the first state component outside its bound (by the
        model's rule, ``Bounds.excess``). A relative table's state is in its frame, any
        heading: at stage 0 (a start) within ``range_m`` of the goal; later (a path under way
        may swing wider) within the grid's extent.

        With ``recover`` (a control request: docs/http-api.md), a state outside the box, an
        angle's bound, a relative table's range or an obstacle's clearance zone by at most the
        recovery margin
        (``recovery_margin_m``, ``recovery_margin_rad``; a clearance zone up to the obstacle's
        outline) is not refused: its excursions are returned, each naming the field, the
        bound and the excess. Without ``recover`` none is (and the result is empty)."""
        excursions = []
        for name, value, bounds in zip(STATE_AXES, state, self.state_bounds, strict=True):
            check_finite(name, value)
            if name == "psi" and self.periodic_heading:
                continue
            if self.relative and name in ("x", "y") and stage == 0:
                continue
            excess = bounds.excess(value)
            if excess <= 0.0:
                continue
            margin = self.recovery_margin_m if name in ("x", "y") else self.recovery_margin_rad
            if not recover or excess > margin or self.relative and name in ("x", "y"):
                raise InputError(
                    name,
                    f"{name}={value:g} is outside the admissible range "
                    f"[{bounds.lo:g}, {bounds.hi:g}]"
                    + (f" by more than the recovery margin of {margin:g}" if recover else ""),
                )
            side = bounds.lo if value < bounds.lo else bounds.hi
            excursions.append(Excursion(name, f"{name} bound {side:g}", excess))
        room = self.room
        if room is not None and (deepest := room.deepest(state[0], state[1])) is not None:
            obstacle, depth = deepest
            inside = obstacle.depth(state[0], state[1], 0.0) >= 0.0  # on or inside the outline
            if not recover or inside:
                where = (
                    "inside the outline of"
                    if inside and recover
                    else (f"within {room.clearance_m:g} m of")
                )
                raise InputError(
                    "x", f"the position ({state[0]:g}, {state[1]:g}) is {where} obstacle "
                    f"{obstacle.name!r}",
                )  # fmt: skip
            excursions.append(Excursion("x", f"clearance of {obstacle.name!r}", depth))
        if self.relative and stage == 0:  # with ``recover``, the range is widened by the margin
            distance = math.hypot(state[0], state[1])
            reach = self.range_m + (self.recovery_margin_m if recover else 0.0)  # type: ignore[operator]
            if distance > reach * (1 + 1e-12):
                raise InputError(
                    "x",
                    f"the position is {distance:g} m from the goal, beyond the table's range "
                    f"of {self.range_m:g} m"
                    + (
                        f" and the recovery margin of {self.recovery_margin_m:g} m"
                        if recover
                        else ""
                    ),
                )
            range_m = self.range_m or math.inf
            if distance > range_m * (1 + 1e-12):  # within the margin (beyond it: raised above)
                excursions.append(Excursion("x", f"range {range_m:g} m", distance - range_m))
        return tuple(excursions)


@dataclass(frozen=True)
class Excursion:
    """How a state lies outside the admissible region: the state ``field`` concerned, the
    ``bound`` it crosses (a bound's value, or an obstacle's clearance) and by how much
    (``excess``, m or rad)."""

    field: str
    bound: str
    excess: float


def check_finite(name: str, value: float) -> None:
    """Raise ``InputError`` naming ``name`` unless ``value`` is a finite number."""
    if not math.isfinite(value):
        raise InputError(name, f"{name} must be a finite number, got {value!r}")
