"""Controls to try beyond the table's own choice: the grid's controls ranked by their scores,
a finer patch around a control, and the controls that land the next state exactly on a bound.

``solver.plan.policy.reoptimise`` scores the patch and the bound landings after its grid search;
the rollouts (``solver.plan.rollout``) and the polish's restarts try the ranked ones.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from solver.dp.table import Table
from solver.model.config import State
from solver.model.dynamics import pendulum_share, shaft_share
from solver.plan.scoring import scores


@numba.njit(cache=True)
def patch(td0, pd0, td_values, pd_values, refine):
    """The refined patch around (td0, pd0): one grid step either way at ``1/refine`` of the
    grid step, within the control bounds, (td0, pd0) itself left out; as (td, pd) arrays."""
    td_lo, td_hi = td_values[0], td_values[-1]
    pd_lo, pd_hi = pd_values[0], pd_values[-1]
    h_td = (td_hi - td_lo) / max(td_values.size - 1, 1) / refine
    h_pd = (pd_hi - pd_lo) / max(pd_values.size - 1, 1) / refine
    out_td = np.empty((2 * refine - 1) ** 2)
    out_pd = np.empty((2 * refine - 1) ** 2)
    n = 0
    for i in range(-refine + 1, refine):
        td = td0 + i * h_td
        if td < td_lo or td > td_hi:
            continue
        for j in range(-refine + 1, refine):
            pd = pd0 + j * h_pd
            if pd < pd_lo or pd > pd_hi or (i == 0 and j == 0):
                continue
            out_td[n], out_pd[n] = td, pd
            n += 1
    return out_td[:n], out_pd[:n]


@numba.njit(cache=True)
def landing_controls(x, y, psi, phi, p, td_values, pd_values):
    """Controls that put the next state exactly on a bound (eq. 10-11 solved for one control,
    from ``solver.model.dynamics``'s shares): phi on each of its bounds (with each grid theta_dot);
    on a workspace table x or y on each side of the box (for each grid theta_dot, the phi_dot
    that does it) and psi on each of its bounds (for each grid phi_dot). Only those within
    the control bounds; as (td, pd) arrays.

    Optimal paths ride the bounds they press against (the pendulum's angle, the box's sides
    near a corner goal); a grid of controls lands on a bound by accident only. The box and
    heading controls solve Euler's step (eq. 10-11): under ``zoh`` they are candidates near the
    bound, scored like any other (phi is linear in time under both: its controls are exact)."""
    n_td, n_pd = td_values.size, pd_values.size
    out_td = np.empty(6 * n_td + 2 * n_pd)
    out_pd = np.empty(6 * n_td + 2 * n_pd)
    n = 0
    c_phi, s_phi, s_psi, c_psi = math.cos(phi), math.sin(phi), math.sin(psi), math.cos(psi)
    # each share is linear in its control: the share of a unit rate is its coefficient
    x_per_pd, y_per_pd, phi_per_pd = pendulum_share(1.0, s_psi, c_psi, p)
    _, _, psi_per_td = shaft_share(1.0, s_psi, c_psi, s_phi, c_phi, p)
    for bound in (p.phi_lo, p.phi_hi):
        pd = (bound - phi) / phi_per_pd
        if p.phi_dot_lo <= pd <= p.phi_dot_hi:
            for a in range(n_td):
                out_td[n], out_pd[n] = td_values[a], pd
                n += 1
    if not p.psi_periodic:
        for a in range(n_td):
            td = td_values[a]
            dx_td, dy_td, _ = shaft_share(td, s_psi, c_psi, s_phi, c_phi, p)
            for bound, along_x in (
                (p.x_lo, True),
                (p.x_hi, True),
                (p.y_lo, False),
                (p.y_hi, False),
            ):
                if along_x:  # x' = x + dx_td + pd*x_per_pd
                    if abs(c_psi) < 1e-12:
                        continue
                    pd = (bound - x - dx_td) / x_per_pd
                else:  # y' = y + dy_td + pd*y_per_pd
                    if abs(s_psi) < 1e-12:
                        continue
                    pd = (bound - y - dy_td) / y_per_pd
                if p.phi_dot_lo <= pd <= p.phi_dot_hi:
                    out_td[n], out_pd[n] = td, pd
                    n += 1
        if abs(s_phi) > 1e-12:
            for bound in (p.psi_lo, p.psi_hi):  # psi' = psi + td*psi_per_td
                td = (bound - psi) / psi_per_td
                if p.theta_dot_lo <= td <= p.theta_dot_hi:
                    for b in range(n_pd):
                        out_td[n], out_pd[n] = td, pd_values[b]
                        n += 1
    return out_td[:n], out_pd[:n]


def bound_controls(table: Table, state: State) -> list[tuple[float, float]]:
    """``landing_controls`` for a table: the controls that put the next state exactly on a
    bound."""
    td, pd = landing_controls(*state, table.problem, *table.controls)
    return [(float(a), float(b)) for a, b in zip(td, pd, strict=True)]


def ranked(table: Table, stage: int, state: State) -> list[tuple[float, float]]:
    """The table's feasible grid controls at the true state, cheapest total first (the whole
    grid's scores, ``solver.plan.scoring.scores``; equals in grid order)."""
    _, total = scores(table.view, stage, *state)
    order = np.argsort(total, axis=None, kind="stable")
    order = order[np.isfinite(total.flat[order])]
    td, pd = table.controls
    return [(float(td[i // pd.size]), float(pd[i % pd.size])) for i in order]
