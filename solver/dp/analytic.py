"""The exact last stages (``solver.dp.backup``): stage N-1 in closed form at every node, and
stage N-2 scored against that closed form at the true next state (exact mode, Euler)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from solver.dp.cell import Keeps, write_cell
from solver.model.dynamics import (
    angle_violation,
    clearance_violation,
    control_violation,
    euler_landing,
    last_stage,
    pendulum_share,
    shaft_share,
    stage_cost,
    step,
    violation,
)


@numba.njit(cache=True, parallel=True, nogil=True)
def last_stage_nodes(g, p, first_psi, out):
    """Exact stage N-1 at every node of the heading rows ``first_psi ..`` that ``out`` holds
    (``solver.model.dynamics.last_stage``)."""
    out_v, out_cost, out_td, out_pd = out  # (see ``PARALLEL_BODIES`` in ``solver.dp.cell``)
    for row in numba.prange(out_v.shape[0]):
        ip = first_psi + row
        psi = g.psi0 + ip * g.hpsi
        for iq in range(g.nphi):
            phi = g.phi0 + iq * g.hphi
            for ix in range(g.nx):
                x = g.x0 + ix * g.hx
                for iy in range(g.ny):
                    y = g.y0 + iy * g.hy
                    td, pd, cost, v = last_stage(x, y, psi, phi, p)
                    out_v[row, iq, ix, iy] = v
                    out_cost[row, iq, ix, iy] = cost if v <= 0.0 else math.inf
                    out_td[row, iq, ix, iy] = td
                    out_pd[row, iq, ix, iy] = pd


class Landing(NamedTuple):
    """Stage N-2's next state for one control (``_accumulate_analytic``): the next angles and
    their sines and cosines; per output row (x) its violation and the landing's x distance,
    per column (y) the same for y (distances in units of rho*dt); the rows' x and the
    columns' y, and the control's displacement (dx, dy)."""

    psi1: float
    phi1: float
    s_psi: float
    c_psi: float
    s_phi: float
    c_phi: float
    row_v: np.ndarray
    to_goal_x: np.ndarray
    column_v: np.ndarray
    to_goal_y: np.ndarray
    x: np.ndarray
    y: np.ndarray
    dx: float
    dy: float


@numba.njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def backup_analytic(g, p, td_values, pd_values, first_psi, out):
    """Stage N-2 of exact mode: the next stage is the exact last stage, evaluated in closed
    form (``solver.model.dynamics.last_stage``) at the true next state. The trigonometry of the next
    angles is the same over the x-y plane and taken out of the node loops; the arithmetic is
    ``last_stage``'s, operation for operation; at the heading rows ``first_psi ..`` that
    ``out`` holds."""
    for cell in numba.prange(out.v.shape[0] * g.nphi):
        row, iq = cell // g.nphi, cell % g.nphi
        _analytic_cell(first_psi + row, iq, g, p, td_values, pd_values, out, row)


@numba.njit(cache=True, error_model="numpy")
def _analytic_cell(ip, iq, g, p, td_values, pd_values, out, row):
    """``backup_analytic`` at cell (psi node ip, phi node iq), written to ``out``'s heading
    row ``row`` (``PARALLEL_BODIES``, ``solver.dp.cell``)."""
    nx, ny = g.nx, g.ny
    npd = pd_values.size
    rdt = p.radius_m * p.dt_s
    psi = g.psi0 + ip * g.hpsi
    phi = g.phi0 + iq * g.hphi
    column_v = np.empty(ny)
    to_goal_y = np.empty(ny)
    row_v = np.empty(nx)
    to_goal_x = np.empty(nx)
    v_row = np.empty(ny)
    total_row = np.empty(ny)
    x_nodes = g.x0 + g.hx * np.arange(nx)
    y_nodes = g.y0 + g.hy * np.arange(ny)
    keeps = Keeps(
        least_v=np.full((nx, ny), math.inf),
        least_u=np.full((nx, ny), -1.0),
        best_cost=np.full((nx, ny), math.inf),
        best_u=np.full((nx, ny), -1.0),
    )
    for itd in range(td_values.size):
        td = td_values[itd]
        for ipd in range(npd):
            pd = pd_values[ipd]
            u = float(itd * npd + ipd)
            dx, dy, psi1, phi1 = step(0.0, 0.0, psi, phi, td, pd, p)
            cost_here = stage_cost(td, pd, p)
            v_angles = angle_violation(psi1, phi1, p)
            for j in range(ny):
                y1 = g.y0 + j * g.hy + dy
                column_v[j] = violation(y1, p.y_lo, p.y_hi)
                to_goal_y[j] = (p.goal_y_m - y1) / rdt
            for i in range(nx):
                x1 = g.x0 + i * g.hx + dx
                row_v[i] = max(v_angles, violation(x1, p.x_lo, p.x_hi))
                to_goal_x[i] = (p.goal_x_m - x1) / rdt
            landing = Landing(
                psi1=psi1,
                phi1=phi1,
                s_psi=math.sin(psi1),
                c_psi=math.cos(psi1),
                s_phi=math.sin(phi1),
                c_phi=math.cos(phi1),
                row_v=row_v,
                to_goal_x=to_goal_x,
                column_v=column_v,
                to_goal_y=to_goal_y,
                x=x_nodes,
                y=y_nodes,
                dx=dx,
                dy=dy,
            )
            _accumulate_analytic(p, landing, cost_here, u, keeps, v_row, total_row)
    write_cell(keeps, td_values, pd_values, row, iq, ny, out)


@numba.njit(cache=True, error_model="numpy", fastmath={"arcp", "contract"})
def _accumulate_analytic(p, landing, cost_here, u, keeps, v_row, total_row):
    """One control at every node of a cell, the next stage in closed form: per row, V and
    the cost (``solver.model.dynamics.last_stage``'s arithmetic: ``euler_landing`` and the shares of
    eq. 10-11, with the next angles' trigonometry given), then the least-violating keep,
    then, in a row with a feasible node, the cheapest keep; three loops, each vectorised.
    In a room, V is raised by the obstacles' clearance violation along both segments, the
    node's to the next state and that one's to the goal."""
    psi1, phi1, s_psi, c_psi, s_phi, c_phi, row_v, to_goal_x, vy, to_goal_y = landing[:10]
    least_v, least_u, best_cost, best_u = keeps
    for i in range(least_v.shape[0]):
        v_x = row_v[i]
        gx = to_goal_x[i]
        for j in range(least_v.shape[1]):
            td2, pd2 = euler_landing(gx, to_goal_y[j], s_psi, c_psi, c_phi)
            psi2 = psi1 + shaft_share(td2, s_psi, c_psi, s_phi, c_phi, p)[2]
            phi2 = phi1 + pendulum_share(pd2, s_psi, c_psi, p)[2]
            v_tail = max(control_violation(td2, pd2, p), angle_violation(psi2, phi2, p))
            v_row[j] = max(max(v_x, vy[j]), v_tail)
            total_row[j] = cost_here + stage_cost(td2, pd2, p)
        if p.obstacles.shape[0]:
            x = landing.x[i]
            x1 = x + landing.dx
            for j in range(least_v.shape[1]):
                y = landing.y[j]
                y1 = y + landing.dy
                v_room = max(
                    clearance_violation(x, y, x1, y1, p),
                    clearance_violation(x1, y1, p.goal_x_m, p.goal_y_m, p),
                )
                v_row[j] = max(v_row[j], v_room)
        feasible = False
        for j in range(least_v.shape[1]):
            v = v_row[j]
            bv = least_v[i, j]
            less = v < bv
            least_u[i, j] = u if less else least_u[i, j]
            least_v[i, j] = v if less else bv
            feasible |= v <= 0.0
        if not feasible:
            continue
        for j in range(least_v.shape[1]):
            total = total_row[j]
            bc = best_cost[i, j]
            take = (v_row[j] <= 0.0) & (total < bc)
            best_u[i, j] = u if take else best_u[i, j]
            best_cost[i, j] = total if take else bc
