"""The spherical robot's discrete model (paper eq. 10-11), stage cost (eq. 19) and exact last stage.

State ``(x, y, psi, phi)``, control ``(theta_dot, phi_dot)``; forward Euler over ``dt = T/N``:

    x'   = x   + rho*dt*(-theta_dot*cos(phi)*sin(psi) + phi_dot*cos(psi))
    y'   = y   + rho*dt*( theta_dot*cos(phi)*cos(psi) + phi_dot*sin(psi))
    psi' = psi - dt*theta_dot*sin(phi)
    phi' = phi + dt*phi_dot

Stage cost ``L = dt*(theta_dot^2 + w*phi_dot^2)`` with ``w = (gear_pendulum/gear_shaft)^2``
(eq. 14-15, 19); motor speeds ``omega = gear * rate`` (eq. 13), so the energy is
``gear_shaft^2 * J``.

Every function here but ``symbolic_step`` is compiled by numba and shared by the backup kernel
and all rollouts: this is the one implementation of the dynamics (SPEC §7). ``symbolic_step``
is the same step on CasADi expressions, for the polish's exact derivatives; a test holds the
two together.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numba

from solver.config import Config


class Problem(NamedTuple):
    """The model's numbers in a form numba compiles (a tuple of floats)."""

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
    psi_periodic: bool  # a relative table: the heading is not bounded


def problem_of(cfg: Config) -> Problem:
    (x, y, psi, phi), (td, pd) = cfg.state_bounds, cfg.control_bounds
    return Problem(
        cfg.dt_s,
        cfg.radius_m,
        cfg.phi_dot_weight,
        cfg.goal[0],
        cfg.goal[1],
        x.lo,
        x.hi,
        y.lo,
        y.hi,
        psi.lo,
        psi.hi,
        phi.lo,
        phi.hi,
        td.lo,
        td.hi,
        pd.lo,
        pd.hi,
        cfg.terminal_penalty,
        cfg.relative,
    )


@numba.njit(cache=True, inline="always")
def step(x, y, psi, phi, theta_dot, phi_dot, p):
    """One forward-Euler stage of eq. 10-11: the next state."""
    rdt = p.radius_m * p.dt_s
    c_phi = math.cos(phi)
    s_psi = math.sin(psi)
    c_psi = math.cos(psi)
    x1 = x + rdt * (-theta_dot * c_phi * s_psi + phi_dot * c_psi)
    y1 = y + rdt * (theta_dot * c_phi * c_psi + phi_dot * s_psi)
    psi1 = psi - p.dt_s * theta_dot * math.sin(phi)
    phi1 = phi + p.dt_s * phi_dot
    return x1, y1, psi1, phi1


@numba.njit(cache=True, inline="always")
def stage_cost(theta_dot, phi_dot, p):
    """Eq. 19, one term: dt*(theta_dot^2 + w*phi_dot^2)."""
    return p.dt_s * (theta_dot * theta_dot + p.phi_dot_weight * phi_dot * phi_dot)


# Bounds hold to this fraction of their width: a state computed on a bound up to rounding
# (a node on the box's edge moved along it, say) stays feasible however the sum was ordered.
BOUND_TOLERANCE = 1e-6


@numba.njit(cache=True, inline="always")
def violation(value, lo, hi):
    """Signed distance outside [lo, hi] in units of its width, less ``BOUND_TOLERANCE``:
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
def control_violation(theta_dot, phi_dot, p):
    return max(
        violation(theta_dot, p.theta_dot_lo, p.theta_dot_hi),
        violation(phi_dot, p.phi_dot_lo, p.phi_dot_hi),
    )


@numba.njit(cache=True, inline="always")
def exact_last_control(x, y, psi, phi, p):
    """The control that lands the last stage exactly on the goal (SPEC §3.1).

    The displacement is linear in the control, ``[dx, dy] = rho*dt*M(psi, phi)*u`` with
    ``M = [[-cos(phi)*sin(psi), cos(psi)], [cos(phi)*cos(psi), sin(psi)]]`` and
    ``det M = -cos(phi)``, so ``u = M^-1 [dx, dy] / (rho*dt)``.
    """
    rdt = p.radius_m * p.dt_s
    dx = (p.goal_x_m - x) / rdt
    dy = (p.goal_y_m - y) / rdt
    s_psi = math.sin(psi)
    c_psi = math.cos(psi)
    theta_dot = (-s_psi * dx + c_psi * dy) / math.cos(phi)
    phi_dot = c_psi * dx + s_psi * dy
    return theta_dot, phi_dot


@numba.njit(cache=True, inline="always")
def last_stage(x, y, psi, phi, p):
    """Exact last stage: (theta_dot, phi_dot, cost, V) with V the level-set value (SPEC §3.2).

    V is the largest normalised violation of the control bounds and of the landing angles'
    bounds; V <= 0 means the goal is reached exactly by an admissible control.
    """
    theta_dot, phi_dot = exact_last_control(x, y, psi, phi, p)
    _, _, psi1, phi1 = step(x, y, psi, phi, theta_dot, phi_dot, p)
    v = max(control_violation(theta_dot, phi_dot, p), angle_violation(psi1, phi1, p))
    return theta_dot, phi_dot, stage_cost(theta_dot, phi_dot, p), v


@numba.njit(cache=True, inline="always")
def terminal_penalty(x, y, p):
    """Paper mode's terminal cost: weight * squared distance to the goal."""
    dx = x - p.goal_x_m
    dy = y - p.goal_y_m
    return p.terminal_penalty * (dx * dx + dy * dy)


def symbolic_step(
    x: Any, y: Any, psi: Any, phi: Any, theta_dot: Any, phi_dot: Any, p: Problem
) -> Any:
    """``step`` on CasADi expressions (eq. 10-11, the same lines with CasADi's cos and sin), so
    that the polish's optimiser differentiates the model exactly; ``tests/test_model.py``
    checks that the two agree to rounding."""
    from casadi import cos, sin

    rdt = p.radius_m * p.dt_s
    x1 = x + rdt * (-theta_dot * cos(phi) * sin(psi) + phi_dot * cos(psi))
    y1 = y + rdt * (theta_dot * cos(phi) * cos(psi) + phi_dot * sin(psi))
    psi1 = psi - p.dt_s * theta_dot * sin(phi)
    phi1 = phi + p.dt_s * phi_dot
    return x1, y1, psi1, phi1
