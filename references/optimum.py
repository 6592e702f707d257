"""The true optimum of the discrete problem, by a nonlinear program: the accuracy yardstick.

Decision variables: the N controls, continuous within their bounds. Objective: eq. 19.
Constraints: every state after stage 0 inside the state bounds, and the last position exactly
on the goal. For a relative table only phi is bounded: no box, a periodic heading (its goal is
the origin of the frame the start is given in). In a room, every stage's segment keeps the
clearance from every obstacle, written as a separating line (apart from ``solver.model.room``'s
distances, which it checks): per stage and obstacle a unit normal n (an angle) with the
segment's end points at least the clearance beyond the obstacle's support in n (a disc:
n'(p - c) >= r + clearance; a rectangle: n'p >= h + clearance with n'corner <= h at its four
corners), which two convex sets satisfy exactly when they are that far apart;
``routed_guesses`` start it round each side of every obstacle, so that it sees every way round;
with ``grown``, each guess is solved with the obstacles shrunk to points first and grown back
to their size in ``GROWTH`` steps, each from the last one's solution (a continuation: a
manoeuvre in a tight space found where there is room, then squeezed into it).
Under ``zoh`` dynamics the stage is eq. 2 integrated by classical Runge-Kutta steps (the
model's is a closed form and a quadrature); on a workspace table the box and a room's
separating lines then hold at samples of the trajectory within each stage too, the stage's
points split into ``SEPARATING_LINES`` runs of consecutive points with a line each per
obstacle (the run's chords' convex hull apart from it: one line for a whole stage would refuse
an arc that curves round an obstacle, which the product accepts), both with ``sample_sag_m``
more (what the trajectory may stray from a chord between samples), and ``replay`` checks the
trajectory at every one of its RK4 steps.
Under ``zoh`` a guess is solved on a coarse program first (``SCREEN_RK4_STEPS``) and, where
IPOPT solves it, finished on the fine one from its solution (a continuation in the step).
Solved as a multiple-shooting program (the states are variables too, the model an equality
per stage) by IPOPT, from cold initial
guesses only (constant, straight to the goal, seeded random; never from a plan under test),
each result replayed by this module's own model and the best feasible kept. The model is
written out again here, apart from ``solver.model.dynamics``, which it checks. Used by the tests and
the accuracy benchmark, never by builds or the service.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numba
import numpy as np

from references.backup import reference_depth
from solver.model.config import Config
from solver.model.dynamics import BOUND_TOLERANCE

FEASIBILITY_TOLERANCE = 1e-7
# Under ``zoh`` dynamics: RK4 steps per stage in the program (its error ~1e-9 m per stage) and
# in ``replay`` (~1e-11 m), in place of the model's closed form and quadrature.
PROGRAM_RK4_STEPS = 32
PROGRAM_SAMPLE_EVERY = 2  # zoh workspace tables: 15 samples within each stage
REPLAY_RK4_STEPS = 128
# Under ``zoh``, each guess is solved first on a coarse program (this many RK4 steps a stage,
# the samples at each: its error ~1e-5 m a stage) and only a coarse solution IPOPT calls
# solved is finished on the fine program, from it.
SCREEN_RK4_STEPS = 4
# Under ``zoh`` in a room: the separating lines per stage and obstacle, each for a run of the
# stage's points (its ends and samples; 16 chords on the fine program, 4 on the coarse one).
SEPARATING_LINES = 4
# How far beyond an obstacle's clearance zone a routed guess passes (m).
ROUTE_MARGIN_M = 0.1
# The obstacles' scales (their clearance zones' sizes about their centres) in turn of a grown
# solve (``optimum``'s ``grown``).
GROWTH = (0.0, 0.25, 0.5, 0.75, 1.0)


@dataclass(frozen=True)
class Optimum:
    feasible: bool
    cost: float
    controls: np.ndarray  # (N, 2): theta_dot, phi_dot
    tries: int


def _trajectory(cfg: Config, start: Sequence[float], u: np.ndarray) -> np.ndarray:
    """States (N+1, 4) under controls u (N, 2): eq. 10-11 (``euler``) or eq. 2 integrated by
    ``REPLAY_RK4_STEPS`` classical Runge-Kutta steps per stage (``zoh``), written out again
    here."""
    return _propagate(
        np.asarray(start, dtype=np.float64), np.ascontiguousarray(u, dtype=np.float64),
        cfg.radius_m, cfg.dt_s, REPLAY_RK4_STEPS if cfg.dynamics == "zoh" else 0,
    )  # fmt: skip


@numba.njit(cache=True)
def _propagate(start, u, rho, dt_s, rk4_steps):
    """Forward Euler where ``rk4_steps`` is 0, else that many RK4 steps per stage."""
    n = u.shape[0]
    states = np.empty((n + 1, 4))
    if rk4_steps:
        return _dense(start, u, rho, dt_s, rk4_steps)[::rk4_steps].copy()
    states[0] = start
    for k in range(n):
        states[k + 1] = states[k] + dt_s * _rates(states[k], u[k, 0], u[k, 1], rho)
    return states


@numba.njit(cache=True)
def _dense(start, u, rho, dt_s, rk4_steps):
    """Every state of ``_propagate``'s RK4 steps: (n * rk4_steps + 1, 4)."""
    n = u.shape[0]
    out = np.empty((n * rk4_steps + 1, 4))
    out[0] = start
    s = start.copy()
    h = dt_s / rk4_steps
    for k in range(n):
        td, pd = u[k, 0], u[k, 1]
        for i in range(rk4_steps):
            k1 = _rates(s, td, pd, rho)
            k2 = _rates(s + 0.5 * h * k1, td, pd, rho)
            k3 = _rates(s + 0.5 * h * k2, td, pd, rho)
            k4 = _rates(s + h * k3, td, pd, rho)
            s = s + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            out[k * rk4_steps + i + 1] = s
    return out


@numba.njit(cache=True)
def _rates(s, td, pd, rho):
    """Eq. 2: the state's time derivative."""
    cf, sf, cp, sp = np.cos(s[3]), np.sin(s[3]), np.cos(s[2]), np.sin(s[2])
    return np.array([rho * (-td * cf * sp + pd * cp), rho * (td * cf * cp + pd * sp), -td * sf, pd])


def replay(cfg: Config, start: Sequence[float], controls: np.ndarray) -> tuple[float, float]:
    """A plan checked by this module's own model: the distance (m) from its last position to
    the goal, and its largest bound violation (m or rad; the states' bounds as the optimum's,
    the controls' too, a room's clearance along every segment by ``references.backup``'s
    distances; a workspace table on ``zoh``: the box and the clearance along the trajectory,
    at each of ``REPLAY_RK4_STEPS`` steps a stage and the chords between them), 0 when every
    state and control is inside."""
    u = np.asarray(controls, dtype=np.float64).reshape(-1, 2)
    states = _trajectory(cfg, start, u)
    lo, hi, bounded = _state_bounds(cfg)
    s = states[1:, bounded]
    (td_b, pd_b) = cfg.control_bounds
    over = [
        np.max(lo - s), np.max(s - hi),
        np.max(td_b.lo - u[:, 0]), np.max(u[:, 0] - td_b.hi),
        np.max(pd_b.lo - u[:, 1]), np.max(u[:, 1] - pd_b.hi),
    ]  # fmt: skip
    path = states
    if cfg.dynamics == "zoh" and not cfg.relative:  # the whole arc: every RK4 step's state
        path = _dense(np.asarray(start, np.float64), u, cfg.radius_m, cfg.dt_s, REPLAY_RK4_STEPS)
        xy = path[1:, :2]
        over += [np.max(lo[:2] - xy), np.max(xy - hi[:2])]
    if cfg.room is not None and cfg.room.obstacles:
        depth = reference_depth(cfg, path[:-1, 0], path[:-1, 1], path[1:, 0], path[1:, 1])
        scale = max(b.width for b in cfg.state_bounds[:2])  # the model's tolerance, as above
        over.append(float(np.max(depth)) - BOUND_TOLERANCE * scale)
    error = float(np.hypot(*(states[-1, :2] - np.array(cfg.goal))))
    return error, float(max(0.0, *over))


def _state_bounds(cfg: Config) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The bounded state axes (a relative table: only phi) and their bounds, widened by the
    model's tolerance (``solver.model.dynamics.violation``)."""
    bounded = [3] if cfg.relative else [0, 1, 3] if cfg.periodic_heading else [0, 1, 2, 3]
    b = [cfg.state_bounds[i] for i in bounded]
    lo = np.array([v.lo - BOUND_TOLERANCE * v.width for v in b])
    hi = np.array([v.hi + BOUND_TOLERANCE * v.width for v in b])
    return lo, hi, bounded


def initial_guesses(cfg: Config, start: Sequence[float], count: int, seed: int) -> list[np.ndarray]:
    """``count`` cold initial guesses (N, 2), none from any plan: three constant rates, the
    straight line to the goal (each stage the control that covers an equal share of what is
    left, by the inverse of the displacement's matrix), and seeded uniform random ones."""
    n = cfg.stages
    td_b, pd_b = cfg.control_bounds
    guesses = [np.tile([td, 0.0], (n, 1)) for td in np.linspace(td_b.lo, td_b.hi, 4)[1:]]
    straight = np.zeros((n, 2))
    state: Any = np.asarray(start, dtype=np.float64)
    rdt = cfg.radius_m * cfg.dt_s
    for k in range(n):
        x, y, psi, phi = state
        dx, dy = (cfg.goal[0] - x) / (rdt * (n - k)), (cfg.goal[1] - y) / (rdt * (n - k))
        td = (-np.sin(psi) * dx + np.cos(psi) * dy) / np.cos(phi)
        pd = np.cos(psi) * dx + np.sin(psi) * dy
        straight[k] = np.clip(td, td_b.lo, td_b.hi), np.clip(pd, pd_b.lo, pd_b.hi)
        state = _trajectory(cfg, state, straight[k : k + 1])[-1]
    guesses.append(straight)
    rng = np.random.default_rng(seed)
    while len(guesses) < count:
        guesses.append(
            np.column_stack([rng.uniform(td_b.lo, td_b.hi, n), rng.uniform(pd_b.lo, pd_b.hi, n)])
        )
    return guesses[:count]


def routed_guesses(cfg: Config, start: Sequence[float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cold guesses round each side of every obstacle of a room: for each obstacle, each of
    four points beside its clearance zone (a disc's four compass points ``ROUTE_MARGIN_M``
    beyond it, a rectangle's four corners as far out diagonally) that lies in the box and
    clear of every zone, the polyline start - point - goal, its N + 1 positions evenly spaced
    along it, the heading along it, phi 0, and the controls that roll each piece straight
    (dynamically inconsistent: the program's defects start nonzero); and the same route
    followed from the start's own heading by pure pursuit (``_pursuit``: consistent). Each is
    (controls (N, 2), states (N + 1, 4)); none from any plan."""
    room = cfg.room
    if room is None:
        return []
    n, rdt = cfg.stages, cfg.radius_m * cfg.dt_s
    (x_b, y_b), (td_b, _) = cfg.state_bounds[:2], cfg.control_bounds
    out = []
    for obstacle in room.obstacles:
        a, b, c, d = obstacle.numbers
        if obstacle.shape == "disc":
            reach = c + room.clearance_m + ROUTE_MARGIN_M
            points = [(a + reach * u, b + reach * v) for u, v in ((1, 0), (0, 1), (-1, 0), (0, -1))]
        else:
            out_m = (room.clearance_m + ROUTE_MARGIN_M) / np.sqrt(2.0)
            points = [(x, y) for x in (a - out_m, c + out_m) for y in (b - out_m, d + out_m)]
        for px, py in points:
            if not (x_b.contains(px) and y_b.contains(py)) or room.blocking(px, py) is not None:
                continue
            corners = np.array([start[:2], (px, py), cfg.goal])
            lengths = np.hypot(*np.diff(corners, axis=0).T)
            along = np.linspace(0.0, lengths.sum(), n + 1)
            xy = np.column_stack(
                [
                    np.interp(along, np.concatenate([[0], np.cumsum(lengths)]), corners[:, i])
                    for i in (0, 1)
                ]
            )
            moves = np.diff(xy, axis=0)
            psi = np.arctan2(-moves[:, 0], moves[:, 1])  # rolling along (-sin psi, cos psi)
            states = np.column_stack([xy, np.append(psi, psi[-1]), np.zeros(n + 1)])
            states[0] = start
            td = np.clip(np.hypot(*moves.T) / rdt, td_b.lo, td_b.hi)
            out.append((np.column_stack([td, np.zeros(n)]), states))
            pursued = _pursuit(cfg, start, corners[1:], lengths.sum())
            out.append((pursued, _trajectory(cfg, start, pursued)))
    return out


def _pursuit(
    cfg: Config, start: Sequence[float], waypoints: np.ndarray, length: float
) -> np.ndarray:
    """Controls (N, 2) that follow ``waypoints`` from ``start`` with this module's Euler model:
    at each stage the speed that covers the route's ``length`` evenly, and the pendulum's rate
    that brings phi toward the angle whose turn (eq. 10: dpsi = -dt*theta_dot*sin(phi)) heads
    at the current waypoint (the next once within a stage's roll of it)."""
    n, dt, rdt = cfg.stages, cfg.dt_s, cfg.radius_m * cfg.dt_s
    (td_b, pd_b), phi_b = cfg.control_bounds, cfg.state_bounds[3]
    td = float(np.clip(length / (rdt * n), max(td_b.lo, 0.1 * td_b.hi), td_b.hi))
    state: Any = np.asarray(start, dtype=np.float64)
    controls = np.zeros((n, 2))
    target = 0
    for k in range(n):
        x, y, psi, phi = state
        while target < len(waypoints) - 1 and np.hypot(*(waypoints[target] - (x, y))) < rdt * td:
            target += 1
        wx, wy = waypoints[target]
        turn = (np.arctan2(-(wx - x), wy - y) - psi + np.pi) % (2 * np.pi) - np.pi
        wanted = float(np.clip(np.arcsin(np.clip(-turn / (dt * td), -1, 1)), phi_b.lo, phi_b.hi))
        controls[k] = td, float(np.clip((wanted - phi) / dt, pd_b.lo, pd_b.hi))
        state = _trajectory(cfg, state, controls[k : k + 1])[-1]
    return controls


def optimum(
    cfg: Config,
    start: Sequence[float],
    guesses: int = 16,
    seed: int = 0,
    max_iterations: int = 500,
    routed: bool = True,
    grown: bool = False,
) -> Optimum:
    """Best feasible solution of the nonlinear program from ``start`` (module docstring), from
    ``guesses`` cold initial guesses (``initial_guesses``) and, in a room where ``routed``,
    the ``routed_guesses`` too, each checked by ``replay``; in a room where ``grown``, each
    solved by growing the obstacles (``GROWTH``)."""
    best: Optimum | None = None
    tries: list[tuple[np.ndarray, np.ndarray | None]] = [
        (u0, None) for u0 in initial_guesses(cfg, start, guesses, seed)
    ]
    if routed:
        tries += routed_guesses(cfg, start)
    for u0, states in tries:
        found = local_optimum(cfg, start, u0, max_iterations, states, grown)
        if found.feasible and (best is None or found.cost < best.cost):
            best = replace(found, tries=len(tries))
    if best is None:
        return Optimum(False, float("inf"), np.zeros((cfg.stages, 2)), len(tries))
    return best


def local_optimum(
    cfg: Config,
    start: Sequence[float],
    u0: np.ndarray,
    max_iterations: int = 500,
    states: np.ndarray | None = None,
    grown: bool = False,
) -> Optimum:
    """IPOPT's solution of the program from the one initial guess ``u0`` (N, 2) (and the
    states ``states`` (N + 1, 4), else those ``u0`` gives), checked by ``replay``: a local
    optimum, for tests of another solver's local convergence from the same point (a
    benchmark's reference is ``optimum``, from cold guesses only). ``grown``: solved at each
    obstacle scale of ``GROWTH`` in turn, each from the last one's solution. Under ``zoh``
    each solve is on the coarse program and the last one, where IPOPT solved it, finished on
    the fine program (module docstring)."""
    fine = _multiple_shooting(cfg, max_iterations, PROGRAM_RK4_STEPS, PROGRAM_SAMPLE_EVERY)
    coarse = cfg.dynamics == "zoh"
    program = _multiple_shooting(cfg, max_iterations, SCREEN_RK4_STEPS, 1) if coarse else fine
    n = cfg.stages
    if states is None:
        states = _trajectory(cfg, start, u0)
    z = np.concatenate([u0.ravel(), states[1:].ravel(), _separations(cfg, states)])
    for scale in GROWTH if grown and cfg.room is not None else (1.0,):
        z, solved = _solved(program, z, [*start, scale])
    if coarse and solved:
        z, _ = _solved(fine, z, [*start, 1.0])
    lbx, ubx = fine[1], fine[2]
    u = np.clip(z[: 2 * n].reshape(n, 2), lbx[: 2 * n].reshape(n, 2), ubx[: 2 * n].reshape(n, 2))
    error, over = replay(cfg, start, u)
    cost = float(cfg.dt_s * np.sum(u[:, 0] ** 2 + cfg.phi_dot_weight * u[:, 1] ** 2))
    feasible = error <= FEASIBILITY_TOLERANCE and over <= FEASIBILITY_TOLERANCE
    return Optimum(feasible, cost if feasible else float("inf"), u, 1)


def _solved(
    program: tuple[Any, ...], z: np.ndarray, parameters: list[float]
) -> tuple[np.ndarray, bool]:
    """IPOPT's solution of one of ``_multiple_shooting``'s programs from ``z``, and whether
    IPOPT reports it solved."""
    solver, lbx, ubx, lbg, ubg = program
    found = solver(x0=z, p=parameters, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    return np.asarray(found["x"]).ravel(), bool(solver.stats()["success"])


def sample_sag_m(cfg: Config) -> float:
    """How far the trajectory may stray from the chord between two of the fine program's
    consecutive samples (a ``zoh`` workspace table; 0 otherwise): the linear interpolation's
    error, tau^2/8 times the largest acceleration, over tau = dt * PROGRAM_SAMPLE_EVERY /
    PROGRAM_RK4_STEPS. By eq. 2 the velocity is rho R(psi) (phi_dot, theta_dot cos(phi)) with
    the controls held, so its rate of change is at most rho (|psi'| |(phi_dot, theta_dot cos
    phi)| + |theta_dot sin(phi) phi_dot|), psi' = -theta_dot sin(phi), |phi| within its bounds
    along the stage (it moves linearly between the stage's ends)."""
    if cfg.dynamics != "zoh" or cfg.relative:
        return 0.0
    (td_b, pd_b), phi_b = cfg.control_bounds, cfg.state_bounds[3]
    td, pd = max(abs(td_b.lo), abs(td_b.hi)), max(abs(pd_b.lo), abs(pd_b.hi))
    turning = td * np.sin(min(max(abs(phi_b.lo), abs(phi_b.hi)), np.pi / 2))
    acceleration = cfg.radius_m * turning * (np.hypot(td, pd) + pd)
    tau = cfg.dt_s * PROGRAM_SAMPLE_EVERY / PROGRAM_RK4_STEPS
    return float(tau**2 * acceleration / 8)


def _lines(cfg: Config) -> int:
    """Separating lines per stage and obstacle: ``SEPARATING_LINES`` where a stage has samples
    within it (``zoh``), else one for its segment."""
    return SEPARATING_LINES if cfg.dynamics == "zoh" else 1


def _separations(cfg: Config, states: np.ndarray) -> np.ndarray:
    """The separating lines' initial values for the states (N + 1, 4): per stage, obstacle and
    line (``_lines``) the angle of the normal from the obstacle's centre to the point of the
    segment at the middle of the line's share of it, and for a rectangle its support h in that
    normal."""
    out: list[float] = []
    lines = _lines(cfg)
    for k in range(cfg.stages) if cfg.room else ():
        for o in cfg.room.obstacles:  # type: ignore[union-attr]
            a, b, c, d = o.numbers
            centre = (a, b) if o.shape == "disc" else ((a + c) / 2, (b + d) / 2)
            for i in range(lines):
                mid = states[k, :2] + (i + 0.5) / lines * (states[k + 1, :2] - states[k, :2])
                angle = float(np.arctan2(mid[1] - centre[1], mid[0] - centre[0]))
                out.append(angle)
                if o.shape == "rectangle":
                    normal = np.array([np.cos(angle), np.sin(angle)])
                    out.append(max(normal @ (x, y) for x in (a, c) for y in (b, d)))
    return np.array(out)


@functools.cache
def _multiple_shooting(
    cfg: Config, max_iterations: int, rk4_steps: int, sample_every: int
) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """IPOPT on the multiple-shooting program: the N controls and the N states after the start
    are the variables (and in a room each stage's separating lines, ``_separations``' order),
    the model (written out here with CasADi) an equality per stage, every bound a variable
    bound, the last position fixed on the goal, each separation an inequality (module
    docstring); its parameters the start and the obstacles' scale (1: as they are; a disc's
    radius and a rectangle's half-sides, their clearance too, times it). Under ``zoh`` a stage
    is ``rk4_steps`` RK4 steps with samples every ``sample_every``. Returns the solver and the
    bounds of the variables and of the constraints."""
    import casadi as ca

    n = cfg.stages
    dt, w = cfg.dt_s, cfg.phi_dot_weight
    u, s, start = ca.SX.sym("u", n, 2), ca.SX.sym("s", n, 4), ca.SX.sym("start", 4)
    scale = ca.SX.sym("scale")
    cost: Any = 0
    defects = []
    separations: list[Any] = []
    separating: list[Any] = []
    inside: list[Any] = []
    room = cfg.room
    sag = sample_sag_m(cfg)  # between samples: the clearance and the box held by that more
    clearance = (room.clearance_m if room else 0.0) * scale + sag
    lines = _lines(cfg)
    previous = start.T
    for k in range(n):
        td, pd = u[k, 0], u[k, 1]
        samples: list[Any] = []
        if cfg.dynamics == "euler":
            following = previous + dt * _symbolic_rates(cfg, previous, td, pd)
        else:
            following, samples = _rk4_stage(cfg, previous, td, pd, rk4_steps, sample_every)
        defects.append((s[k, :] - following).T)
        if not cfg.relative:  # zoh: the box at the trajectory's samples within the stage
            for p in samples:
                inside.extend([p[0], p[1]])
        cost += dt * (td**2 + w * pd**2)
        points = (previous, *samples, s[k, :])  # zoh: the trajectory's samples too
        for o in room.obstacles if room else ():
            for i, run in enumerate(_runs(points, lines)):
                line, rows = _separation(o, run, f"{k}_{o.name}_{i}", scale, clearance)
                separating.extend(line)
                separations.extend(rows)
        previous = s[k, :]
    variables = ca.vertcat(ca.reshape(u.T, -1, 1), ca.reshape(s.T, -1, 1), *separating)
    constraints = ca.vertcat(*defects, *separations, *inside)
    solver = ca.nlpsol(
        "reference", "ipopt",
        {"x": variables, "p": ca.vertcat(start, scale), "f": cost, "g": constraints},
        {
            "print_time": False, "error_on_fail": False, "ipopt.print_level": 0,
            "ipopt.sb": "yes", "ipopt.tol": 1e-10, "ipopt.max_iter": max_iterations,
        },
    )  # fmt: skip
    td_b, pd_b = cfg.control_bounds
    lo_s = np.full((n, 4), -np.inf)
    hi_s = np.full((n, 4), np.inf)
    lo, hi, bounded = _state_bounds(cfg)
    lo_s[:, bounded], hi_s[:, bounded] = lo, hi
    lo_s[-1, :2] = hi_s[-1, :2] = cfg.goal
    free = np.full(len(separating), np.inf)
    lbx = np.concatenate([np.tile([td_b.lo, pd_b.lo], n), lo_s.ravel(), -free])
    ubx = np.concatenate([np.tile([td_b.hi, pd_b.hi], n), hi_s.ravel(), free])
    lbg = np.concatenate(
        [np.zeros(4 * n + len(separations)), np.tile(lo[:2] + sag, len(inside) // 2)]
    )
    far = np.full(len(separations), np.inf)
    ubg = np.concatenate([np.zeros(4 * n), far, np.tile(hi[:2] - sag, len(inside) // 2)])
    return solver, lbx, ubx, lbg, ubg


def _runs(points: Sequence[Any], lines: int) -> list[Sequence[Any]]:
    """``points`` split into ``lines`` runs of consecutive points, each sharing its last point
    with the next run's first (every chord in one run)."""
    chords = len(points) - 1
    ends = [round(i * chords / lines) for i in range(lines + 1)]
    return [points[ends[i] : ends[i + 1] + 1] for i in range(lines)]


def _separation(
    obstacle: Any, points: Sequence[Any], name: str, scale: Any, clearance: Any
) -> tuple[list[Any], list[Any]]:
    """One separating line between ``points`` and ``obstacle`` (module docstring): its
    variables (the normal's angle; a rectangle's support h too) and its rows, each >= 0: a
    disc's n'(p - centre) - r - clearance at each point; a rectangle's n'p - h - clearance at
    each point and h - n'corner at its four corners (scaled about its centre)."""
    import casadi as ca

    angle = ca.SX.sym(f"angle_{name}")
    normal = (ca.cos(angle), ca.sin(angle))
    a, b, c, d = obstacle.numbers
    if obstacle.shape == "disc":
        return [angle], [
            normal[0] * (p[0] - a) + normal[1] * (p[1] - b) - c * scale - clearance for p in points
        ]
    support = ca.SX.sym(f"support_{name}")
    rows = [normal[0] * p[0] + normal[1] * p[1] - support - clearance for p in points]
    centre = ((a + c) / 2, (b + d) / 2)
    for x in (a, c):
        for y in (b, d):
            corner = [m + (v - m) * scale for v, m in zip((x, y), centre, strict=True)]
            rows.append(support - normal[0] * corner[0] - normal[1] * corner[1])
    return [angle, support], rows


def _rk4_stage(
    cfg: Config, state: Any, td: Any, pd: Any, steps: int, every: int
) -> tuple[Any, list[Any]]:
    """Eq. 2 over one stage by ``steps`` RK4 steps, on CasADi expressions: the stage's end,
    and its states every ``every`` steps before the end (where a workspace table's box and a
    room's clearance are held along the trajectory)."""
    h = cfg.dt_s / steps
    samples = []
    for i in range(1, steps + 1):
        k1 = _symbolic_rates(cfg, state, td, pd)
        k2 = _symbolic_rates(cfg, state + h / 2 * k1, td, pd)
        k3 = _symbolic_rates(cfg, state + h / 2 * k2, td, pd)
        k4 = _symbolic_rates(cfg, state + h * k3, td, pd)
        state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if i % every == 0 and i < steps:
            samples.append(state)
    return state, samples


def _symbolic_rates(cfg: Config, state: Any, td: Any, pd: Any) -> Any:
    """Eq. 2, the state's time derivative, on a CasADi row (x, y, psi, phi)."""
    import casadi as ca

    psi, phi = state[2], state[3]
    return ca.horzcat(
        cfg.radius_m * (pd * ca.cos(psi) - td * ca.cos(phi) * ca.sin(psi)),
        cfg.radius_m * (pd * ca.sin(psi) + td * ca.cos(phi) * ca.cos(psi)),
        -td * ca.sin(phi),
        pd,
    )
