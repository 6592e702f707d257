"""The spherical robot's model over one stage (paper eq. 2, 10-11), stage cost (eq. 19) and
exact last stage.

State ``(x, y, psi, phi)``, control ``(theta_dot, phi_dot)`` held over a stage of ``dt = T/N``.
The continuous kinematics (eq. 2):

    x_dot   = rho*(-theta_dot*cos(phi)*sin(psi) + phi_dot*cos(psi))
    y_dot   = rho*( theta_dot*cos(phi)*cos(psi) + phi_dot*sin(psi))
    psi_dot = -theta_dot*sin(phi)
    phi_dot = phi_dot

A table's ``dynamics`` chooses the stage map:

- ``euler`` (the paper's, eq. 10-11): one forward-Euler step, ``s' = s + dt*s_dot(s, u)``;
- ``zoh`` (zero-order hold): the exact flow of eq. 2 with the control held. ``phi`` is linear
  in time, ``psi`` a closed-form integral (``psi(t) = psi - theta_dot*t*sin(phi + phi_dot*t/2)
  *sinc(phi_dot*t/2)``), and ``x``, ``y`` integrals of smooth functions that a Gauss-Legendre
  rule of ``ZOH_NODES`` nodes on each of ``zoh_pieces`` pieces of the stage evaluates
  within ~1e-11 m (``tests/test_model.py`` holds it to an ODE integrator within 1e-9 m).

Both are independent of ``x``, ``y`` and turn with ``psi``: the kernel's plane shifts and the
relative tables' frames hold for either.

Stage cost ``L = dt*(theta_dot^2 + w*phi_dot^2)`` with ``w = (gear_pendulum/gear_shaft)^2``
(eq. 14-15, 19); motor speeds ``omega = gear * rate`` (eq. 13), so the energy is
``gear_shaft^2 * J``.

Every function here is compiled by numba and shared by the backup kernel, the control search,
all rollouts and the polish: this is the one implementation of the dynamics. An Euler stage
is the sum of one share per control (``shaft_share``, ``pendulum_share``), from which the
search scores a whole control grid and the backup's closed form evaluates its landings.
``step`` is analytic in its arguments and has no branch on their values: a complex step
differentiates it exactly (the tests' check of ``held_tangent``, the derivative the polish
uses, ``solver.nlp.shooting``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from solver.model.config import BOUND_TOLERANCE, Config
from solver.model.room import NO_OBSTACLES, near, obstacle_depth


class Problem(NamedTuple):
    """The model's numbers in a form numba compiles (floats, and the room's obstacles as an
    array of rows, ``solver.model.room``)."""

    dt_s: float
    radius_m: float
    phi_dot_weight: float
    goal_x_m: float
    goal_y_m: float
    x_lo: float
    x_hi: float
    y_lo: float
    y_hi: float
    psi_lo: float
    psi_hi: float
    phi_lo: float
    phi_hi: float
    theta_dot_lo: float
    theta_dot_hi: float
    phi_dot_lo: float
    phi_dot_hi: float
    terminal_penalty: float
    psi_periodic: bool  # the heading is not bounded (relative tables, periodic rooms)
    zoh: bool  # the zero-order hold's exact flow, else forward Euler
    zoh_pieces: int  # the stage's pieces, each integrated by ZOH_NODES Gauss-Legendre nodes
    obstacles: np.ndarray  # (n, 5): a room's obstacles (solver.model.room), none outside a room
    clearance_m: float  # what a stage's segment keeps from every obstacle's outline
    arc_pieces: int  # a workspace zoh stage's arc is checked on this many chords (else 1)
    arc_sag_m: float  # how far the arc may stray from its chords (``arc_margins``)
    arc_box_m: float  # the margin inside the box at the arc's points between the stage's ends


def problem_of(cfg: Config) -> Problem:
    """The config's model numbers (``Problem``)."""
    (x, y, psi, phi), (td, pd) = cfg.state_bounds, cfg.control_bounds
    fastest = max(abs(td.lo), abs(td.hi)) + max(abs(pd.lo), abs(pd.hi))
    return Problem(
        dt_s=cfg.dt_s,
        radius_m=cfg.radius_m,
        phi_dot_weight=cfg.phi_dot_weight,
        goal_x_m=cfg.goal[0],
        goal_y_m=cfg.goal[1],
        x_lo=x.lo,
        x_hi=x.hi,
        y_lo=y.lo,
        y_hi=y.hi,
        psi_lo=psi.lo,
        psi_hi=psi.hi,
        phi_lo=phi.lo,
        phi_hi=phi.hi,
        theta_dot_lo=td.lo,
        theta_dot_hi=td.hi,
        phi_dot_lo=pd.lo,
        phi_dot_hi=pd.hi,
        terminal_penalty=cfg.terminal_penalty,
        psi_periodic=cfg.periodic_heading,
        zoh=cfg.dynamics == "zoh",
        zoh_pieces=zoh_pieces(cfg.dt_s, fastest),
        obstacles=obstacle_rows(cfg),
        clearance_m=cfg.room.clearance_m if cfg.room else 0.0,
        **arc_margins(cfg)._asdict(),
    )


# A workspace zoh stage's arc is checked on chords short enough that its margins (below) stay
# under ARC_MARGIN_M.
ARC_MARGIN_M = 0.005


class ArcMargins(NamedTuple):
    """``Problem``'s arc fields (``arc_margins``)."""

    arc_pieces: int
    arc_sag_m: float
    arc_box_m: float


def arc_margins(cfg: Config) -> ArcMargins:
    """How a workspace zoh stage's arc is checked against the box, the heading's bounds and
    the obstacles (``arc_violation``): on ``arc_pieces`` chords between points of the exact
    flow, each piece of ``h = dt/arc_pieces``, with rigorous margins for what lies between.

    Under the hold the contact point's velocity is ``rho R(psi) (phi_dot, theta_dot cos(phi))``
    (eq. 2) with ``psi' = -theta_dot sin(phi)`` and ``phi' = phi_dot``, so its acceleration is
    at most ``a = rho theta_dot_max sin(phi_max) (hypot(theta_dot_max, phi_dot_max) +
    phi_dot_max)``. The point at time ``t`` of a piece then lies within ``t (h - t) a / 2`` of
    its chord's point at ``t`` (linear interpolation's error), at most ``h^2 a / 8`` from the
    chord (``arc_sag_m``: the clearance is held from the chords by that much more); a convex box
    holds the piece where its ends' margins inside it add up to ``h^2 a / 2``, so the stage's
    ends keep the box as they are and the points between keep ``arc_box_m = h^2 a / 2``. (A
    bounded heading is held exactly: ``turn_violation``.) Euler stages (straight) and relative
    tables (no box, no obstacles) take one piece and no margins."""
    if cfg.dynamics != "zoh" or cfg.relative:
        return ArcMargins(1, 0.0, 0.0)
    (td, pd), phi = cfg.control_bounds, cfg.state_bounds[3]
    td_max, pd_max = max(abs(td.lo), abs(td.hi)), max(abs(pd.lo), abs(pd.hi))
    sin_phi = math.sin(min(max(abs(phi.lo), abs(phi.hi)), math.pi / 2))
    a = cfg.radius_m * td_max * sin_phi * (math.hypot(td_max, pd_max) + pd_max)
    pieces = max(1, math.ceil(cfg.dt_s * math.sqrt(a / (2.0 * ARC_MARGIN_M))))
    h = cfg.dt_s / pieces
    return ArcMargins(pieces, h * h * a / 8.0, h * h * a / 2.0)


def obstacle_rows(cfg: Config) -> np.ndarray:
    """The config's obstacles as ``Problem.obstacles`` rows (``solver.model.room``), (n, 5)."""
    if cfg.room is None or not cfg.room.obstacles:
        return NO_OBSTACLES
    return np.array([o.row for o in cfg.room.obstacles])


# The zero-order hold's quadrature: ZOH_NODES Gauss-Legendre nodes (as fractions of a piece)
# and weights on each piece of a stage, the pieces short enough that neither angle turns by
# more than ZOH_SPAN_RAD over one (both rates at their bounds): then the rule's error is below
# 1e-11 m per metre of path (tests/test_model.py), and the heading's sinc polynomial is exact
# to rounding (|phi_dot*t/2| <= ZOH_SPAN_RAD/2).
ZOH_NODES = 6
ZOH_SPAN_RAD = 2.5
_LEGENDRE_X, _LEGENDRE_W = np.polynomial.legendre.leggauss(ZOH_NODES)
ZOH_FRACTIONS = np.append((_LEGENDRE_X + 1.0) / 2.0, 1.0)  # and the piece's end
ZOH_WEIGHTS = _LEGENDRE_W / 2.0
# sin(u)/u = sum_k (-1)^k u^(2k) / (2k+1)!, to k = 10: below 2e-18 for |u| <= 1.25
SINC_COEFFICIENTS = np.array([(-1.0) ** k / math.factorial(2 * k + 1) for k in range(11)])


def zoh_pieces(dt_s: float, fastest_rad_s: float) -> int:
    """The pieces a zoh stage of ``dt_s`` is integrated in, given the largest ``|theta_dot| +
    |phi_dot|`` its controls reach (``ZOH_SPAN_RAD`` per piece at most)."""
    return max(1, math.ceil(dt_s * fastest_rad_s / ZOH_SPAN_RAD))


@numba.njit(cache=True, inline="always")
def step(x, y, psi, phi, theta_dot, phi_dot, p):
    """One stage of the table's dynamics (module docstring): the next state. The same source
    runs compiled on floats and on complex numbers (the tests' complex steps, against
    ``held_tangent``) and, from Python, on CasADi expressions (``benchmarks/polish.py``):
    numpy's sin and cos, no branch on the values, calls only to this module's functions of
    that kind."""
    if not p.zoh:  # eq. 10-11: the sum of the two controls' shares
        s_psi = np.sin(psi)
        c_psi = np.cos(psi)
        dx_td, dy_td, dpsi = shaft_share(theta_dot, s_psi, c_psi, np.sin(phi), np.cos(phi), p)
        dx_pd, dy_pd, dphi = pendulum_share(phi_dot, s_psi, c_psi, p)
        return x + (dx_td + dx_pd), y + (dy_td + dy_pd), psi + dpsi, phi + dphi
    return held(x, y, psi, phi, theta_dot, phi_dot, p.dt_s, p.zoh_pieces, p.radius_m)


@numba.njit(cache=True)
def held(x, y, psi, phi, theta_dot, phi_dot, duration, pieces, radius_m):
    """The zero-order hold's exact flow of eq. 2 over ``duration`` (module docstring), in
    ``pieces`` pieces of ``ZOH_NODES`` Gauss-Legendre nodes each."""
    # on a piece of length h from (psi_m, phi_m),
    # psi(t) = psi_m - theta_dot*t*sin(phi_m + phi_dot*t/2)*sinc(phi_dot*t/2), t in [0, h],
    # at the quadrature's nodes and at the piece's end
    h = duration / pieces
    x1, y1, psi1, phi1 = x, y, psi, phi
    for _ in range(pieces):
        dx = 0.0
        dy = 0.0
        psi_t, phi_t = psi1, phi1
        for i in range(ZOH_FRACTIONS.size):
            t = ZOH_FRACTIONS[i] * h
            u = 0.5 * phi_dot * t
            sinc = SINC_COEFFICIENTS[-1]  # Horner in u^2: no branch at u = 0
            for k in range(SINC_COEFFICIENTS.size - 2, -1, -1):
                sinc = sinc * (u * u) + SINC_COEFFICIENTS[k]
            psi_t = psi1 - theta_dot * t * np.sin(phi1 + u) * sinc
            phi_t = phi1 + phi_dot * t
            if i < ZOH_NODES:  # a node of the rule (the last point is the piece's end)
                speed = theta_dot * np.cos(phi_t)
                c_psi = np.cos(psi_t)
                s_psi = np.sin(psi_t)
                dx = dx + ZOH_WEIGHTS[i] * (-speed * s_psi + phi_dot * c_psi)
                dy = dy + ZOH_WEIGHTS[i] * (speed * c_psi + phi_dot * s_psi)
        x1 = x1 + radius_m * h * dx
        y1 = y1 + radius_m * h * dy
        psi1, phi1 = psi_t, phi_t
    return x1, y1, psi1, phi1


@numba.njit(cache=True)
def held_tangent(x, y, psi, phi, theta_dot, phi_dot, duration, pieces, radius_m, d):
    """``held`` and its derivatives by forward mode, by hand: ``d`` (4 x 4), on entry the
    derivatives of the start (x, y, psi, phi) along w = (psi_0, phi_0, theta_dot, phi_dot),
    is carried to the end in place. The same quadrature, term by term; the polish's Jacobians
    and arcs (``solver.nlp.shooting``), ~10x cheaper than a complex step per direction
    (tests/test_model.py holds the two to 1e-12)."""
    h = duration / pieces
    x1, y1, psi1, phi1 = x, y, psi, phi
    d_psi = np.empty(4)
    d_phi = np.empty(4)
    d_dx = np.empty(4)
    d_dy = np.empty(4)
    n = SINC_COEFFICIENTS.size
    for _ in range(pieces):
        dx = 0.0
        dy = 0.0
        d_dx[:] = 0.0
        d_dy[:] = 0.0
        psi_t, phi_t = psi1, phi1
        for i in range(ZOH_FRACTIONS.size):
            t = ZOH_FRACTIONS[i] * h
            u = 0.5 * phi_dot * t
            v = u * u
            sinc = SINC_COEFFICIENTS[n - 1]  # and its derivative in v = u^2, both by Horner
            d_sinc = 0.0
            for k in range(n - 2, -1, -1):
                d_sinc = d_sinc * v + sinc
                sinc = sinc * v + SINC_COEFFICIENTS[k]
            d_sinc_du = 2.0 * u * d_sinc
            s_a, c_a = np.sin(phi1 + u), np.cos(phi1 + u)
            psi_t = psi1 - theta_dot * t * s_a * sinc
            phi_t = phi1 + phi_dot * t
            for j in range(4):  # w_2 = theta_dot, w_3 = phi_dot; u moves with phi_dot alone
                du = 0.5 * t if j == 3 else 0.0
                d_a = d[3, j] + du
                d_psi[j] = d[2, j] - t * (
                    (s_a * sinc if j == 2 else 0.0)
                    + theta_dot * (c_a * d_a * sinc + s_a * d_sinc_du * du)
                )
                d_phi[j] = d[3, j] + (t if j == 3 else 0.0)
            if i < ZOH_NODES:
                s_phi, c_phi = np.sin(phi_t), np.cos(phi_t)
                speed = theta_dot * c_phi
                c_psi = np.cos(psi_t)
                s_psi = np.sin(psi_t)
                weight = ZOH_WEIGHTS[i]
                dx = dx + weight * (-speed * s_psi + phi_dot * c_psi)
                dy = dy + weight * (speed * c_psi + phi_dot * s_psi)
                for j in range(4):
                    d_speed = (c_phi if j == 2 else 0.0) - theta_dot * s_phi * d_phi[j]
                    d_pd = 1.0 if j == 3 else 0.0
                    d_dx[j] += weight * (
                        -d_speed * s_psi
                        + d_pd * c_psi
                        - (speed * c_psi + phi_dot * s_psi) * d_psi[j]
                    )
                    d_dy[j] += weight * (
                        d_speed * c_psi
                        + d_pd * s_psi
                        + (phi_dot * c_psi - speed * s_psi) * d_psi[j]
                    )
        x1 = x1 + radius_m * h * dx
        y1 = y1 + radius_m * h * dy
        psi1, phi1 = psi_t, phi_t
        for j in range(4):
            d[0, j] += radius_m * h * d_dx[j]
            d[1, j] += radius_m * h * d_dy[j]
            d[2, j] = d_psi[j]
            d[3, j] = d_phi[j]
    return x1, y1, psi1, phi1


@numba.njit(cache=True, inline="always")
def shaft_share(theta_dot, s_psi, c_psi, s_phi, c_phi, p):
    """theta_dot's share of an Euler stage (eq. 10-11) from angles given by their sines and
    cosines: ``(dx, dy, dpsi)``. The stage moves the state by the sum of this and
    ``pendulum_share``: the next heading depends on theta_dot alone, the displacement is a
    sum of one term per control (the search scores whole control grids from these shares)."""
    rdt = p.radius_m * p.dt_s
    return (
        -rdt * theta_dot * c_phi * s_psi,
        rdt * theta_dot * c_phi * c_psi,
        -p.dt_s * theta_dot * s_phi,
    )


@numba.njit(cache=True, inline="always")
def pendulum_share(phi_dot, s_psi, c_psi, p):
    """phi_dot's share of an Euler stage (eq. 10-11): ``(dx, dy, dphi)``."""
    rdt = p.radius_m * p.dt_s
    return rdt * phi_dot * c_psi, rdt * phi_dot * s_psi, p.dt_s * phi_dot


@numba.njit(cache=True, inline="always")
def stage_cost(theta_dot, phi_dot, p):
    """Eq. 19, one term: dt*(theta_dot^2 + w*phi_dot^2)."""
    return p.dt_s * (theta_dot * theta_dot + p.phi_dot_weight * phi_dot * phi_dot)


@numba.njit(cache=True, inline="always")
def violation(value, lo, hi):
    """Signed distance outside [lo, hi] in units of its width, less ``BOUND_TOLERANCE`` (the
    fraction of a width within which bounds hold, ``solver.model.config``):
    <= 0 inside, > 0 outside."""
    return max(lo - value, value - hi) / (hi - lo) - BOUND_TOLERANCE


@numba.njit(cache=True, inline="always")
def angle_violation(psi, phi, p):
    v_phi = violation(phi, p.phi_lo, p.phi_hi)
    return v_phi if p.psi_periodic else max(violation(psi, p.psi_lo, p.psi_hi), v_phi)


@numba.njit(cache=True, inline="always")
def position_violation(x, y, p):
    return max(violation(x, p.x_lo, p.x_hi), violation(y, p.y_lo, p.y_hi))


@numba.njit(cache=True, inline="always")
def clearance_violation(x, y, x1, y1, p):
    """How far the stage's segment from (x, y) to (x1, y1) comes inside the clearance of the
    room's obstacles near it (``solver.model.room.near``), in units of the box's larger width, less
    ``BOUND_TOLERANCE``: <= 0 clear; -inf where no obstacle is near."""
    depth = -math.inf
    for i in range(p.obstacles.shape[0]):
        obstacle = p.obstacles[i]
        if near(obstacle, p.clearance_m, x, y, x1, y1):
            depth = max(depth, obstacle_depth(obstacle, p.clearance_m, x, y, x1, y1))
    return depth * (1.0 / max(p.x_hi - p.x_lo, p.y_hi - p.y_lo)) - BOUND_TOLERANCE


@numba.njit(cache=True, inline="always")
def moved_violation(x, y, x1, y1, p):
    """The violation of a stage that moves the contact point from (x, y) to (x1, y1): the
    box at (x1, y1) and the obstacles along the segment."""
    return max(position_violation(x1, y1, p), clearance_violation(x, y, x1, y1, p))


@numba.njit(cache=True, inline="always")
def stage_violation(x, y, psi, phi, theta_dot, phi_dot, x1, y1, p):
    """The violation of the stage from (x, y, psi, phi) under (theta_dot, phi_dot) that ends
    at (x1, y1): the box at the end and the obstacles along the way, on the segment
    (``moved_violation``) or, with arc pieces, along the whole arc (``arc_violation``):
    ``chord_violation`` and, with arc pieces, ``along``."""
    v = chord_violation(x, y, x1, y1, p)
    if p.arc_pieces == 1:
        return v
    return max(v, along(x, y, psi, phi, theta_dot, phi_dot, p))


@numba.njit(cache=True, inline="always")
def chord_violation(x, y, x1, y1, p):
    """``stage_violation`` less the arc (the cheap part, no flow): the segment's
    (``moved_violation``) without arc pieces, else the box at the end alone; never above it."""
    if p.arc_pieces == 1:
        return moved_violation(x, y, x1, y1, p)
    return position_violation(x1, y1, p)


@numba.njit(cache=True)
def along(x, y, psi, phi, theta_dot, phi_dot, p):
    """``arc_violation`` and ``turn_violation`` of the stage's arc from (x, y, psi, phi) under
    (theta_dot, phi_dot)."""
    points = np.empty((p.arc_pieces + 1, 3))
    arc_points(x, y, psi, phi, theta_dot, phi_dot, p, points)
    return max(arc_violation(points, p), turn_violation(psi, phi, theta_dot, phi_dot, p))


@numba.njit(cache=True, inline="always")
def turn_violation(psi, phi, theta_dot, phi_dot, p):
    """A bounded heading's violation within a zoh stage: psi_dot = -theta_dot*sin(phi) keeps
    its sign unless phi crosses 0, at t* = -phi/phi_dot, where psi turns back; its value there
    (the closed form of the module docstring) is the stage's extreme beyond its ends'. -inf
    where the heading is periodic or phi does not cross 0 within the stage."""
    if p.psi_periodic or phi_dot == 0.0:
        return -math.inf
    t = -phi / phi_dot
    if not 0.0 < t < p.dt_s:
        return -math.inf
    u = 0.5 * phi_dot * t
    sinc = SINC_COEFFICIENTS[-1]
    for k in range(SINC_COEFFICIENTS.size - 2, -1, -1):
        sinc = sinc * (u * u) + SINC_COEFFICIENTS[k]
    return violation(psi - theta_dot * t * math.sin(phi + u) * sinc, p.psi_lo, p.psi_hi)


@numba.njit(cache=True)
def arc_points(x, y, psi, phi, theta_dot, phi_dot, p, out):
    """The stage's arc (``arc_margins``): ``out[i]`` = (x, y, psi) after i of its
    ``arc_pieces`` pieces (the exact flow, ``held``), i = 0 .. arc_pieces."""
    m = p.arc_pieces
    h = p.dt_s / m
    sub = max(1, -(-p.zoh_pieces // m))
    out[0, 0], out[0, 1], out[0, 2] = x, y, psi
    for i in range(1, m + 1):
        x, y, psi, phi = held(x, y, psi, phi, theta_dot, phi_dot, h, sub, p.radius_m)
        out[i, 0], out[i, 1], out[i, 2] = x, y, psi


@numba.njit(cache=True)
def arc_tangents(x, y, psi, phi, theta_dot, phi_dot, p, out, d_out):
    """``arc_points`` into ``out`` and, into ``d_out`` (arc_pieces + 1, 2, 4), each point's
    d(x, y)/dw, w = (psi, phi, theta_dot, phi_dot) of the stage (``held_tangent``)."""
    m = p.arc_pieces
    h = p.dt_s / m
    sub = max(1, -(-p.zoh_pieces // m))
    d = np.zeros((4, 4))
    d[2, 0] = d[3, 1] = 1.0
    out[0, 0], out[0, 1], out[0, 2] = x, y, psi
    d_out[0] = 0.0
    for i in range(1, m + 1):
        x, y, psi, phi = held_tangent(x, y, psi, phi, theta_dot, phi_dot, h, sub, p.radius_m, d)
        out[i, 0], out[i, 1], out[i, 2] = x, y, psi
        d_out[i] = d[:2]


@numba.njit(cache=True, inline="always")
def inside_violation(value, lo, hi, margin):
    """``violation`` of [lo + margin, hi - margin], in units of the width of [lo, hi]."""
    return max(lo + margin - value, value - hi + margin) / (hi - lo) - BOUND_TOLERANCE


@numba.njit(cache=True)
def arc_violation(points, p):
    """The violation along an arc (``arc_points``, rigorous by ``arc_margins``): its points
    between the ends ``arc_box_m`` inside the box, and each chord's clearance from the
    obstacles near it with ``arc_sag_m`` more; in units of widths, less ``BOUND_TOLERANCE``
    (the ends in the box are the caller's: states, or the goal)."""
    v = -math.inf
    for i in range(1, points.shape[0] - 1):
        v = max(v, inside_violation(points[i, 0], p.x_lo, p.x_hi, p.arc_box_m))
        v = max(v, inside_violation(points[i, 1], p.y_lo, p.y_hi, p.arc_box_m))
    return max(v, arc_clearance(points, 0.0, 0.0, p))


@numba.njit(cache=True)
def arc_clearance(points, x, y, p):
    """How far the arc ``points`` moved by (x, y) comes inside the obstacles' clearance, its
    chords' depths (``solver.model.room.obstacle_depth``) plus ``arc_sag_m``, in units of the box's
    larger width, less ``BOUND_TOLERANCE``: <= 0 clear; -inf where no obstacle is near."""
    depth = -math.inf
    reach = p.clearance_m + p.arc_sag_m
    for o in range(p.obstacles.shape[0]):
        obstacle = p.obstacles[o]
        for i in range(points.shape[0] - 1):
            ax, ay = x + points[i, 0], y + points[i, 1]
            bx, by = x + points[i + 1, 0], y + points[i + 1, 1]
            if near(obstacle, reach, ax, ay, bx, by):
                chord = obstacle_depth(obstacle, p.clearance_m, ax, ay, bx, by)
                depth = max(depth, chord + p.arc_sag_m)
    return depth * (1.0 / max(p.x_hi - p.x_lo, p.y_hi - p.y_lo)) - BOUND_TOLERANCE


@numba.njit(cache=True, nogil=True)
def replay(start, controls, p):
    """The states (n + 1, 4) from ``start`` under ``controls`` (n, 2) by ``step``: one call
    for a whole plan (a call per stage from Python costs more than the stage)."""
    states = np.empty((controls.shape[0] + 1, 4))
    states[0] = start[0], start[1], start[2], start[3]
    for k in range(controls.shape[0]):
        s = states[k]
        states[k + 1] = step(s[0], s[1], s[2], s[3], controls[k, 0], controls[k, 1], p)
    return states


@numba.njit(cache=True, nogil=True)
def admissible(states, controls, p):
    """Whether every state (rows of ``states``) and control (rows of ``controls``) is in
    bounds and every stage (``stage_violation``: the segment between consecutive states, or
    the arc) keeps the box and, in a room, clear of the obstacles."""
    for k in range(states.shape[0]):
        s = states[k]
        if position_violation(s[0], s[1], p) > 0.0 or angle_violation(s[2], s[3], p) > 0.0:
            return False
        if k and k <= controls.shape[0]:
            a, u = states[k - 1], controls[k - 1]
            if stage_violation(a[0], a[1], a[2], a[3], u[0], u[1], s[0], s[1], p) > 0.0:
                return False
        elif k and clearance_violation(states[k - 1, 0], states[k - 1, 1], s[0], s[1], p) > 0.0:
            return False
    for k in range(controls.shape[0]):
        if control_violation(controls[k, 0], controls[k, 1], p) > 0.0:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def plan_cost(controls, p):
    """J of a plan's controls (n, 2): the sum of eq. 19's terms in stage order."""
    cost = 0.0
    for k in range(controls.shape[0]):
        cost += stage_cost(controls[k, 0], controls[k, 1], p)
    return cost


@numba.njit(cache=True, inline="always")
def control_violation(theta_dot, phi_dot, p):
    return max(
        violation(theta_dot, p.theta_dot_lo, p.theta_dot_hi),
        violation(phi_dot, p.phi_dot_lo, p.phi_dot_hi),
    )


@numba.njit(cache=True)
def exact_last_control(x, y, psi, phi, p):
    """The control that lands the last stage exactly on the goal (docs/algorithm.md, "exact
    mode"), and whether it was found: ``(theta_dot, phi_dot, landed)``.

    Under ``euler`` the displacement is linear in the control, ``[dx, dy] = rho*dt*M(psi, phi)
    *u`` with ``M = [[-cos(phi)*sin(psi), cos(psi)], [cos(phi)*cos(psi), sin(psi)]]`` and
    ``det M = -cos(phi)``, so ``u = M^-1 [dx, dy] / (rho*dt)``. Under ``zoh`` it is not:
    Newton's method on the landing error (``_land``) from that closed form, taken
    ``MIDPOINT_PASSES`` times at the angles it gives at the stage's mid-point.
    """
    rdt = p.radius_m * p.dt_s
    dx = (p.goal_x_m - x) / rdt
    dy = (p.goal_y_m - y) / rdt
    theta_dot, phi_dot = euler_landing(dx, dy, math.sin(psi), math.cos(psi), math.cos(phi))
    if not p.zoh:
        return theta_dot, phi_dot, True
    for _ in range(MIDPOINT_PASSES):  # the same at the stage's mid-point angles: a closer start
        psi_mid = psi - 0.5 * p.dt_s * theta_dot * math.sin(phi + 0.25 * p.dt_s * phi_dot)
        phi_mid = phi + 0.5 * p.dt_s * phi_dot
        theta_dot, phi_dot = euler_landing(
            dx, dy, math.sin(psi_mid), math.cos(psi_mid), math.cos(phi_mid)
        )
    return _land(x, y, psi, phi, theta_dot, phi_dot, p)


@numba.njit(cache=True, inline="always")
def euler_landing(dx, dy, s_psi, c_psi, c_phi):
    """``M(psi, phi)^-1 [dx, dy]`` (``exact_last_control``), from the angles' sines and
    cosines: the control whose shares (``shaft_share`` + ``pendulum_share``) displace the
    state by ``rho*dt*[dx, dy]``."""
    return (-s_psi * dx + c_psi * dy) / c_phi, c_psi * dx + s_psi * dy


# Newton's method for the zoh landing (``_land``): its start's mid-point passes, the landing
# error it stops at (m), its iteration limit, the halvings its step may take before it is
# given up, and the control violation (in widths) beyond which it gives up the landing as
# inadmissible (a feasible landing's Euler start is within 0.16 of a width on relative.toml).
MIDPOINT_PASSES = 2
LANDING_TOLERANCE = 1e-12
LANDING_ITERATIONS = 30
LANDING_HALVINGS = 30
HOPELESS = 0.5
# A zoh landing's violation at most, and that of one Newton's method did not find: beyond a
# quarter of a width the root it lands on depends on the path it took (there may be several).
UNLANDED = 0.25
# The forward difference of the landing's Jacobian (rad/s): its error, ~1e-7 relative, only
# slows Newton's quadratic convergence to a rate of ~1e-7 per iteration.
JACOBIAN_STEP = 1e-7


@numba.njit(cache=True)
def _land(x, y, psi, phi, theta_dot, phi_dot, p):
    """Newton's method on ``step``'s landing error (goal - position after the stage) in
    ``(theta_dot, phi_dot)`` from the given control: the 2 x 2 Jacobian by forward
    differences of ``step``, each step halved until the error's norm decreases.
    ``(theta_dot, phi_dot, landed)``; ``landed`` is False where it stalls, runs out or
    wanders ``HOPELESS`` widths outside the control bounds."""
    ex, ey = _landing_error(x, y, psi, phi, theta_dot, phi_dot, p)
    error = math.hypot(ex, ey)
    for _ in range(LANDING_ITERATIONS):
        if control_violation(theta_dot, phi_dot, p) > HOPELESS:
            return theta_dot, phi_dot, False
        if error <= LANDING_TOLERANCE:
            return theta_dot, phi_dot, True
        ex_td, ey_td = _landing_error(x, y, psi, phi, theta_dot + JACOBIAN_STEP, phi_dot, p)
        ex_pd, ey_pd = _landing_error(x, y, psi, phi, theta_dot, phi_dot + JACOBIAN_STEP, p)
        a, b = (ex - ex_td) / JACOBIAN_STEP, (ex - ex_pd) / JACOBIAN_STEP  # d position / d u
        c, d = (ey - ey_td) / JACOBIAN_STEP, (ey - ey_pd) / JACOBIAN_STEP
        det = a * d - b * c
        if det == 0.0 or not math.isfinite(det):
            return theta_dot, phi_dot, False
        d_td = (d * ex - b * ey) / det  # J d = error: the step that cancels it to first order
        d_pd = (a * ey - c * ex) / det
        t = 1.0
        for _ in range(LANDING_HALVINGS):
            ex1, ey1 = _landing_error(x, y, psi, phi, theta_dot + t * d_td, phi_dot + t * d_pd, p)
            if math.hypot(ex1, ey1) < error:
                break
            t *= 0.5
        else:
            return theta_dot, phi_dot, False
        theta_dot, phi_dot = theta_dot + t * d_td, phi_dot + t * d_pd
        ex, ey, error = ex1, ey1, math.hypot(ex1, ey1)
    hopeful = control_violation(theta_dot, phi_dot, p) <= HOPELESS
    return theta_dot, phi_dot, error <= LANDING_TOLERANCE and hopeful


@numba.njit(cache=True, inline="always")
def _landing_error(x, y, psi, phi, theta_dot, phi_dot, p):
    x1, y1, _, _ = step(x, y, psi, phi, theta_dot, phi_dot, p)
    return p.goal_x_m - x1, p.goal_y_m - y1


@numba.njit(cache=True)
def last_stage(x, y, psi, phi, p):
    """Exact last stage: (theta_dot, phi_dot, cost, V) with V the level-set value
    (docs/algorithm.md, "exact mode").

    V is the largest normalised violation of the control bounds, of the landing angles'
    bounds and of the obstacles' clearance along the segment to the goal (with arc pieces,
    ``arc_violation`` along the arc; under ``zoh``, at
    most ``UNLANDED``, and that where Newton's method found no landing: the same wherever a
    landing is found); V <= 0 means the goal is reached exactly by an admissible control.
    """
    if not p.zoh:
        s_psi, c_psi, s_phi, c_phi = math.sin(psi), math.cos(psi), math.sin(phi), math.cos(phi)
        return euler_last_stage(x, y, psi, phi, s_psi, c_psi, s_phi, c_phi, p)
    theta_dot, phi_dot, landed = exact_last_control(x, y, psi, phi, p)
    _, _, psi1, phi1 = step(x, y, psi, phi, theta_dot, phi_dot, p)
    v = max(control_violation(theta_dot, phi_dot, p), angle_violation(psi1, phi1, p))
    if p.arc_pieces > 1:
        v = max(v, along(x, y, psi, phi, theta_dot, phi_dot, p))
    else:
        v = max(v, clearance_violation(x, y, p.goal_x_m, p.goal_y_m, p))
    v = min(v, UNLANDED) if landed else UNLANDED  # zoh: where Newton's method found no landing
    return theta_dot, phi_dot, stage_cost(theta_dot, phi_dot, p), v


@numba.njit(cache=True)
def euler_last_stage(x, y, psi, phi, s_psi, c_psi, s_phi, c_phi, p):
    """``last_stage`` under Euler, the angles' sines and cosines given (a search scores many
    states that share them: ``solver.plan.scoring``): the closed-form landing
    (``euler_landing``), its next angles by the shares of eq. 10-11. Called, not inlined, like
    ``last_stage``: the searches compile ~30 s sooner on a fresh cache (benchmarks/compile.py)."""
    rdt = p.radius_m * p.dt_s
    dx, dy = (p.goal_x_m - x) / rdt, (p.goal_y_m - y) / rdt
    theta_dot, phi_dot = euler_landing(dx, dy, s_psi, c_psi, c_phi)
    psi1 = psi + shaft_share(theta_dot, s_psi, c_psi, s_phi, c_phi, p)[2]
    phi1 = phi + pendulum_share(phi_dot, s_psi, c_psi, p)[2]
    v = max(control_violation(theta_dot, phi_dot, p), angle_violation(psi1, phi1, p))
    v = max(v, clearance_violation(x, y, p.goal_x_m, p.goal_y_m, p))
    return theta_dot, phi_dot, stage_cost(theta_dot, phi_dot, p), v


@numba.njit(cache=True, inline="always")
def terminal_penalty(x, y, p):
    """Paper mode's terminal cost: weight * squared distance to the goal."""
    dx = x - p.goal_x_m
    dy = y - p.goal_y_m
    return p.terminal_penalty * (dx * dx + dy * dy)
