"""Uniform state grids and the lookups of a stage's arrays at an arbitrary state.

Arrays of one stage are laid out ``[psi, phi, x, y]`` (the x-y plane innermost and contiguous,
since the model does not depend on x and y). A relative table's heading axis is periodic:
``locate_psi`` wraps it, so the cell after the last node is the first. Lookups are multilinear
over the 16 surrounding nodes or, in the paper's nearest-node variant, snapped to the nearest
node. The cost-to-go is interpolated from feasible nodes only (docs/algorithm.md, "exact
mode"): weights of nodes whose feasibility value V > 0 are dropped and the rest renormalised,
so an unreachable neighbour never leaks a penalty.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from solver.model.config import Config


class Grid(NamedTuple):
    """Uniform state axes, origin and step per axis, in numba-friendly form."""

    x0: float
    hx: float
    nx: int
    y0: float
    hy: float
    ny: int
    psi0: float
    hpsi: float
    npsi: int
    phi0: float
    hphi: float
    nphi: int
    psi_periodic: bool


def grid_of(cfg: Config) -> Grid:
    x, y, psi, phi = cfg.state_grid
    return Grid(
        x.lo,
        x.step,
        x.n,
        y.lo,
        y.step,
        y.n,
        psi.lo,
        psi.step,
        psi.n,
        phi.lo,
        phi.step,
        phi.n,
        psi.periodic,
    )


def node_values(cfg: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The node coordinates of each state axis, as float64 arrays."""
    x, y, psi, phi = (np.array(a.values(), dtype=np.float64) for a in cfg.state_grid)
    return x, y, psi, phi


def control_values(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The control grid's values (theta_dot, phi_dot), as float64 arrays."""
    td, pd = (np.array(a.values(), dtype=np.float64) for a in cfg.control_grid)
    return td, pd


@numba.njit(cache=True, inline="always")
def locate(value, origin, step, n, nearest):
    """Cell index i0 in [0, n-2] and weight w in [0, 1] of ``value`` (clamped to the grid).

    The value lies at ``(1 - w)*node[i0] + w*node[i0 + 1]``; ``nearest`` rounds w to 0 or 1.
    """
    t = (value - origin) / step
    t = min(max(t, 0.0), n - 1.0)
    i0 = min(int(math.floor(t)), n - 2)
    w = t - i0
    if nearest:
        w = 1.0 if w >= 0.5 else 0.0
    return i0, w


@numba.njit(cache=True, inline="always")
def locate_psi(psi, g, nearest):
    """Nodes i0, i1 around heading ``psi`` and the weight w of i1: psi lies at
    ``(1 - w)*node[i0] + w*node[i1]``. On a periodic axis psi is first wrapped into
    [psi0, psi0 + npsi*hpsi) and the last node's neighbour is node 0; otherwise ``locate``."""
    if not g.psi_periodic:
        i0, w = locate(psi, g.psi0, g.hpsi, g.npsi, nearest)
        return i0, i0 + 1, w
    t = (psi - g.psi0) / g.hpsi
    t -= g.npsi * math.floor(t / g.npsi)
    i0 = min(int(math.floor(t)), g.npsi - 1)
    w = min(t - i0, 1.0)
    if nearest:
        w = 1.0 if w >= 0.5 else 0.0
    return i0, (i0 + 1) % g.npsi, w


def level_floor(feasibility: np.ndarray) -> np.ndarray:
    """A lower bound of ``interpolate``'s V in each x-y cell, per stage and heading node:
    (N, npsi, nx - 1, ny - 1), the least V over the pendulum axis at the cell's four nodes
    and those of the eight cells around it (a point rounded into a neighbouring cell is still
    covered). Interpolated weights are a convex combination, so V at any state whose heading
    nodes include ``ip`` and whose x-y point lies in the cell is at least
    ``min(floor[ip0], floor[ip1])`` there, up to the rounding of the weights' sum
    (``FLOOR_ROUNDING``). The whole-grid search prunes by it (``solver.plan.scoring.searched``)."""
    least = feasibility.min(axis=2)  # over phi: (N, npsi, nx, ny), exact in float32
    cells = np.minimum(
        np.minimum(least[..., :-1, :-1], least[..., 1:, :-1]),
        np.minimum(least[..., :-1, 1:], least[..., 1:, 1:]),
    )
    wide = cells.copy()
    wide[..., 1:, :] = np.minimum(wide[..., 1:, :], cells[..., :-1, :])
    wide[..., :-1, :] = np.minimum(wide[..., :-1, :], cells[..., 1:, :])
    floor = wide.copy()
    floor[..., 1:] = np.minimum(floor[..., 1:], wide[..., :-1])
    floor[..., :-1] = np.minimum(floor[..., :-1], wide[..., 1:])
    return np.ascontiguousarray(floor)


# ``interpolate``'s V can fall below its corners' least by the rounding of its 16 weights'
# sum (a few units in the last place): a floor is lowered by this fraction before it prunes.
FLOOR_ROUNDING = 1e-13


@numba.njit(cache=True, inline="always")
def excluded_by_floor(floor, ip0, ip1, x, y, g, least):
    """Whether V at (x, y) with heading nodes ip0, ip1 is surely no less than ``least`` and
    positive, by ``level_floor``'s ``floor`` (one stage's)."""
    cx = min(max(int((x - g.x0) * (1.0 / g.hx)), 0), g.nx - 2)
    cy = min(max(int((y - g.y0) * (1.0 / g.hy)), 0), g.ny - 2)
    bound = min(floor[ip0, cx, cy], floor[ip1, cx, cy]) * (1.0 - FLOOR_ROUNDING)
    return bound > 0.0 and bound >= least


@numba.njit(cache=True, nogil=True)
def lookup(value_v, cost, g, x, y, psi, phi, nearest):
    """(V, cost-to-go) of one stage at a state: V multilinear, cost from feasible nodes only.

    Returns cost = inf where no node with positive weight is feasible.
    """
    ip0, ip1, wp = locate_psi(psi, g, nearest)
    iq, wq = locate(phi, g.phi0, g.hphi, g.nphi, nearest)
    ix, wx = locate(x, g.x0, g.hx, g.nx, nearest)
    iy, wy = locate(y, g.y0, g.hy, g.ny, nearest)
    return interpolate(value_v, cost, ip0, ip1, wp, iq, wq, ix, wx, iy, wy)


@numba.njit(cache=True, nogil=True)
def nearest_node(g, x, y, psi, phi):
    """Indices (psi, phi, x, y) of the node nearest to the state."""
    ip0, ip1, wp = locate_psi(psi, g, True)
    iq, wq = locate(phi, g.phi0, g.hphi, g.nphi, True)
    ix, wx = locate(x, g.x0, g.hx, g.nx, True)
    iy, wy = locate(y, g.y0, g.hy, g.ny, True)
    return ip1 if wp else ip0, iq + int(wq), ix + int(wx), iy + int(wy)


@numba.njit(cache=True, inline="always")
def interpolate(value_v, cost, ip0, ip1, wp, iq, wq, ix, wx, iy, wy):
    """``lookup`` from located cells: heading nodes ip0, ip1 (weight wp on ip1), pendulum
    nodes iq, iq+1 (wq), x nodes ix, ix+1 (wx), y nodes iy, iy+1 (wy)."""
    v_sum = 0.0
    num = 0.0
    den = 0.0
    for a in range(2):
        fa = wp if a else 1.0 - wp
        ip = ip1 if a else ip0
        for b in range(2):
            fb = fa * (wq if b else 1.0 - wq)
            for c in range(2):
                fc = fb * (wx if c else 1.0 - wx)
                for d in range(2):
                    w = fc * (wy if d else 1.0 - wy)
                    if w == 0.0:
                        continue
                    v = value_v[ip, iq + b, ix + c, iy + d]
                    v_sum += w * v
                    if v <= 0.0:
                        num += w * cost[ip, iq + b, ix + c, iy + d]
                        den += w
    return v_sum, (num / den if den > 0.0 else math.inf)


@numba.njit(cache=True, inline="always")
def multilinear(array, ip0, ip1, wp, iq, wq, ix, wx, iy, wy):
    """``array`` (one stage) at located cells, as ``interpolate`` takes them, in float64 and
    without masking: the four (psi, phi) planes blended, then read bilinearly in x-y."""
    w00 = (1.0 - wp) * (1.0 - wq)
    w01 = (1.0 - wp) * wq
    w10 = wp * (1.0 - wq)
    w11 = wp * wq
    corners = np.empty(4)
    for c in range(4):
        i, j = ix + c // 2, iy + c % 2
        corners[c] = (
            w00 * array[ip0, iq, i, j]
            + w01 * array[ip0, iq + 1, i, j]
            + w10 * array[ip1, iq, i, j]
            + w11 * array[ip1, iq + 1, i, j]
        )
    return (1.0 - wx) * ((1.0 - wy) * corners[0] + wy * corners[1]) + wx * (
        (1.0 - wy) * corners[2] + wy * corners[3]
    )
