"""Backward recursion of dynamic programming over the quantized states and controls.

For every stage k = N-1, ..., 0, every node s and every control u of the grid (paper eq. 3-4):

    s'        = f(s, u)                                   (eq. 10-11, ``solver.model.step``)
    v(s, u)   = max(bound violation of s', V_{k+1}(s'))   (level-set feasibility, SPEC §3.2)
    V_k(s)    = min_u v(s, u)
    J_k(s)    = min over u with v(s, u) <= 0 of  L(u) + J_{k+1}(s')     (eq. 3-4, 19)

``V_{k+1}`` is interpolated multilinearly and ``J_{k+1}`` from feasible nodes only
(``solver.grid``). The two modes differ only at the end of the horizon:

- ``paper``: ``J_N`` is the terminal penalty at the nodes, ``V_N = -1`` (no terminal
  constraint), next-state lookup nearest-node or linear as configured;
- ``exact``: stage N-1 is solved in closed form at every node (``solver.model.last_stage``),
  and stage N-2 evaluates that closed form at the true next state instead of interpolating it.

The model does not depend on x and y, so for one (psi, phi, u) the next state's offset and the
(psi', phi') interpolation weights are the same over the whole x-y plane: the kernel first
blends the four (psi', phi') neighbour planes of the next stage, then reads that blended plane
at the shifted x-y positions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numba
import numpy as np

from solver.config import Config
from solver.grid import Grid, control_values, grid_of, locate, locate_psi
from solver.model import (
    Problem,
    angle_violation,
    last_stage,
    problem_of,
    stage_cost,
    step,
    violation,
)
from solver.table import TABLE_DTYPE, StageArrays

ProgressCallback = Callable[[int, int], None]


def solve(cfg: Config, out: StageArrays, progress: ProgressCallback | None = None) -> float:
    """Fill ``out`` by backward recursion; return the wall time of the backup in seconds.

    The kernels are compiled (or loaded from numba's cache) first, outside the timing.
    ``progress(done, total)`` is called after each stage.
    """
    compile_kernels(cfg)
    g, p = grid_of(cfg), problem_of(cfg)
    td, pd = control_values(cfg)
    out = StageArrays(
        *(np.asarray(a) for a in (out.cost_to_go, out.feasibility, out.theta_dot, out.phi_dot))
    )
    n = cfg.stages
    nearest = cfg.lookup == "nearest"
    start = time.perf_counter()
    if cfg.mode == "exact":
        _last_stage_nodes(
            g,
            p,
            out.feasibility[n - 1],
            out.cost_to_go[n - 1],
            out.theta_dot[n - 1],
            out.phi_dot[n - 1],
        )
        first_interpolated = n - 3
        if progress:
            progress(1, n)
        blank = np.zeros((1, 1, 1, 1), TABLE_DTYPE)
        backup_stage(
            blank,
            blank,
            blank,
            g,
            p,
            td,
            pd,
            False,
            True,
            out.feasibility[n - 2],
            out.cost_to_go[n - 2],
            out.theta_dot[n - 2],
            out.phi_dot[n - 2],
        )
        if progress:
            progress(2, n)
    else:
        first_interpolated = n - 1
    for k in range(first_interpolated, -1, -1):
        if k == n - 1:  # paper mode's terminal penalty
            v_next, cost_next = _terminal_arrays(cfg, g, p)
        else:
            v_next, cost_next = out.feasibility[k + 1], out.cost_to_go[k + 1]
        feasible_next = (v_next <= 0).astype(TABLE_DTYPE)
        masked_cost_next = np.where(v_next <= 0, cost_next, 0).astype(TABLE_DTYPE)
        backup_stage(
            v_next,
            feasible_next,
            masked_cost_next,
            g,
            p,
            td,
            pd,
            nearest,
            False,
            out.feasibility[k],
            out.cost_to_go[k],
            out.theta_dot[k],
            out.phi_dot[k],
        )
        if progress:
            progress(n - k, n)
    return time.perf_counter() - start


def compile_kernels(cfg: Config) -> float:
    """Compile the kernels for ``cfg``'s argument types by a call on a 2x2x2x2 grid (from
    numba's on-disk cache when it is current); return the seconds it took."""
    start = time.perf_counter()
    tiny = np.zeros((2, 2, 2, 2), TABLE_DTYPE)
    g, p = Grid(0.0, 1.0, 2, 0.0, 1.0, 2, 0.0, 1.0, 2, 0.0, 1.0, 2, False), problem_of(cfg)
    td, pd = control_values(cfg)
    _last_stage_nodes(g, p, tiny, tiny, tiny, tiny)
    for analytic_next in (False, True):
        _backup_stage(tiny, tiny, tiny, g, p, td, pd, False, analytic_next, tiny, tiny, tiny, tiny)
    return time.perf_counter() - start


def _terminal_arrays(cfg: Config, g: Grid, p: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Paper mode's stage N: V = -1 everywhere, J = terminal penalty at the nodes."""
    x = g.x0 + g.hx * np.arange(g.nx)
    y = g.y0 + g.hy * np.arange(g.ny)
    plane = p.terminal_penalty * ((x[:, None] - p.goal_x_m) ** 2 + (y[None, :] - p.goal_y_m) ** 2)
    cost = np.ascontiguousarray(
        np.broadcast_to(plane, (g.npsi, g.nphi, g.nx, g.ny)), dtype=TABLE_DTYPE
    )
    return np.full_like(cost, -1.0), cost


def backup_stage(
    v_next: np.ndarray,
    feasible_next: np.ndarray,
    masked_cost_next: np.ndarray,
    g: Grid,
    p: Problem,
    td_values: np.ndarray,
    pd_values: np.ndarray,
    nearest: bool,
    analytic_next: bool,
    out_v: np.ndarray,
    out_cost: np.ndarray,
    out_td: np.ndarray,
    out_pd: np.ndarray,
) -> None:
    """One stage of the backward recursion (``_backup_stage``), after checking the arrays:
    float32, C-contiguous, stage-shaped ``(npsi, nphi, nx, ny)`` (controls float64)."""
    shape = (g.npsi, g.nphi, g.nx, g.ny)
    named = {
        "v_next": v_next,
        "feasible_next": feasible_next,
        "masked_cost_next": masked_cost_next,
        "out_v": out_v,
        "out_cost": out_cost,
        "out_td": out_td,
        "out_pd": out_pd,
    }
    for name, array in named.items():
        if array.dtype != TABLE_DTYPE or not array.flags.c_contiguous:
            raise TypeError(f"{name} must be a C-contiguous float32 array")
        if (name.startswith("out") or not analytic_next) and array.shape != shape:
            raise ValueError(f"{name} has shape {array.shape}, expected {shape}")
    for name, array in {"td_values": td_values, "pd_values": pd_values}.items():
        if array.dtype != np.float64 or array.ndim != 1:
            raise TypeError(f"{name} must be a 1-D float64 array")
    _backup_stage(
        v_next,
        feasible_next,
        masked_cost_next,
        g,
        p,
        td_values,
        pd_values,
        bool(nearest),
        bool(analytic_next),
        out_v,
        out_cost,
        out_td,
        out_pd,
    )


@numba.njit(cache=True, parallel=True)
def _last_stage_nodes(g, p, out_v, out_cost, out_td, out_pd):
    """Exact stage N-1 at every node (``solver.model.last_stage``)."""
    for ip in numba.prange(g.npsi):
        psi = g.psi0 + ip * g.hpsi
        for iq in range(g.nphi):
            phi = g.phi0 + iq * g.hphi
            for ix in range(g.nx):
                x = g.x0 + ix * g.hx
                for iy in range(g.ny):
                    y = g.y0 + iy * g.hy
                    td, pd, cost, v = last_stage(x, y, psi, phi, p)
                    out_v[ip, iq, ix, iy] = v
                    out_cost[ip, iq, ix, iy] = cost if v <= 0.0 else math.inf
                    out_td[ip, iq, ix, iy] = td
                    out_pd[ip, iq, ix, iy] = pd


@numba.njit(cache=True, parallel=True)
def _backup_stage(
    v_next,
    feasible_next,
    masked_cost_next,
    g,
    p,
    td_values,
    pd_values,
    nearest,
    analytic_next,
    out_v,
    out_cost,
    out_td,
    out_pd,
):
    """Body of one stage of the backward recursion (module docstring), all nodes in parallel.

    ``analytic_next``: the next stage is the exact last stage, evaluated in closed form at the
    true next state (``v_next`` and friends are then unused).
    """
    nx, ny = g.nx, g.ny
    for cell in numba.prange(g.npsi * g.nphi):
        ip = cell // g.nphi
        iq = cell % g.nphi
        psi = g.psi0 + ip * g.hpsi
        phi = g.phi0 + iq * g.hphi
        blend_v = np.empty((nx, ny))
        blend_f = np.empty((nx, ny))
        blend_c = np.empty((nx, ny))
        ix0 = np.empty(nx, np.int64)
        wx = np.empty(nx)
        vx = np.empty(nx)
        iy0 = np.empty(ny, np.int64)
        wy = np.empty(ny)
        vy = np.empty(ny)
        best_cost = np.full((nx, ny), math.inf)
        best_v = np.full((nx, ny), math.inf)
        best_td = np.zeros((nx, ny))
        best_pd = np.zeros((nx, ny))
        least_td = np.zeros((nx, ny))
        least_pd = np.zeros((nx, ny))
        for itd in range(td_values.size):
            td = td_values[itd]
            for ipd in range(pd_values.size):
                pd = pd_values[ipd]
                dx, dy, psi1, phi1 = step(0.0, 0.0, psi, phi, td, pd, p)
                cost_here = stage_cost(td, pd, p)
                v_angles = angle_violation(psi1, phi1, p)
                for i in range(nx):
                    x1 = g.x0 + i * g.hx + dx
                    vx[i] = violation(x1, p.x_lo, p.x_hi)
                    ix0[i], wx[i] = locate(x1, g.x0, g.hx, nx, nearest)
                for j in range(ny):
                    y1 = g.y0 + j * g.hy + dy
                    vy[j] = violation(y1, p.y_lo, p.y_hi)
                    iy0[j], wy[j] = locate(y1, g.y0, g.hy, ny, nearest)
                if not analytic_next:
                    jp0, jp1, wp = locate_psi(psi1, g, nearest)
                    jq, wq = locate(phi1, g.phi0, g.hphi, g.nphi, nearest)
                    _blend_planes(v_next, jp0, jp1, jq, wp, wq, blend_v)
                    _blend_planes(feasible_next, jp0, jp1, jq, wp, wq, blend_f)
                    _blend_planes(masked_cost_next, jp0, jp1, jq, wp, wq, blend_c)
                for i in range(nx):
                    i0 = ix0[i]
                    a = wx[i]
                    for j in range(ny):
                        v_bound = max(v_angles, vx[i], vy[j])
                        if analytic_next:
                            x1 = g.x0 + i * g.hx + dx
                            y1 = g.y0 + j * g.hy + dy
                            _, _, cost_next, v_tail = last_stage(x1, y1, psi1, phi1, p)
                        else:
                            j0 = iy0[j]
                            b = wy[j]
                            v_tail = _bilinear(blend_v, i0, j0, a, b)
                            den = _bilinear(blend_f, i0, j0, a, b)
                            num = _bilinear(blend_c, i0, j0, a, b)
                            cost_next = num / den if den > 0.0 else math.inf
                        v = max(v_bound, v_tail)
                        if v < best_v[i, j]:
                            best_v[i, j] = v
                            least_td[i, j] = td
                            least_pd[i, j] = pd
                        if v <= 0.0:
                            total = cost_here + cost_next
                            if total < best_cost[i, j]:
                                best_cost[i, j] = total
                                best_td[i, j] = td
                                best_pd[i, j] = pd
        for i in range(nx):
            for j in range(ny):
                out_v[ip, iq, i, j] = best_v[i, j]
                if best_v[i, j] <= 0.0:
                    out_cost[ip, iq, i, j] = best_cost[i, j]
                    out_td[ip, iq, i, j] = best_td[i, j]
                    out_pd[ip, iq, i, j] = best_pd[i, j]
                else:
                    out_cost[ip, iq, i, j] = math.inf
                    out_td[ip, iq, i, j] = least_td[i, j]
                    out_pd[ip, iq, i, j] = least_pd[i, j]


@numba.njit(cache=True, inline="always")
def _blend_planes(next_stage, jp0, jp1, jq, wp, wq, out):
    """out[x, y] = next_stage at (psi', phi') between heading nodes jp0, jp1 (weight wp on
    jp1) and pendulum nodes jq, jq+1, bilinearly."""
    w00 = (1.0 - wp) * (1.0 - wq)
    w01 = (1.0 - wp) * wq
    w10 = wp * (1.0 - wq)
    w11 = wp * wq
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = (
                w00 * next_stage[jp0, jq, i, j]
                + w01 * next_stage[jp0, jq + 1, i, j]
                + w10 * next_stage[jp1, jq, i, j]
                + w11 * next_stage[jp1, jq + 1, i, j]
            )


@numba.njit(cache=True, inline="always")
def _bilinear(plane, i0, j0, a, b):
    """plane at fractional position (i0 + a, j0 + b)."""
    return (1.0 - a) * ((1.0 - b) * plane[i0, j0] + b * plane[i0, j0 + 1]) + a * (
        (1.0 - b) * plane[i0 + 1, j0] + b * plane[i0 + 1, j0 + 1]
    )
