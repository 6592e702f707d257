"""A stage whose next stage is interpolated (paper eq. 3-4 on the grid; ``solver.dp.backup``):
the kernel that blends the next stage's planes per heading row and scores every control at
every node of a cell."""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from solver.dp.arcs import Arc, arc_clearance_row, clearance_row, extent_violation, trace_arc
from solver.dp.cell import BORDER, LANES, SCALAR, Keeps, narrow, write_cell
from solver.model.dynamics import (
    angle_violation,
    arc_clearance,
    clearance_violation,
    stage_cost,
    step,
    violation,
)
from solver.model.grid import locate, locate_psi, multilinear


@numba.njit(cache=True)
def _y_padding(g, p, td_values, pd_values):
    """Columns of edge values that a y row may need on either side, so that a row read at any
    control's y shift stays inside the padded row (a bound on |dy| / hy, plus margin)."""
    td_max = max(abs(td_values.min()), abs(td_values.max()))
    pd_max = max(abs(pd_values.min()), abs(pd_values.max()))
    return int(p.radius_m * p.dt_s * (td_max + pd_max) / g.hy) + 2


class Layout(NamedTuple):
    """Where the blended next stage lies in ``q`` (``_blend_psi``): a third of ``volume``
    floats per array, ``plane`` per phi' plane, ``nyp`` per row, of which ``pad`` columns of
    padding before the row; ``left`` and ``right`` edge columns filled for this theta_dot."""

    volume: int
    plane: int
    nyp: int
    pad: int
    left: int
    right: int


class Successor(NamedTuple):
    """Where a control moves a cell's nodes: the next angles' cell, heading nodes jp0, jp1
    (weight wp on jp1), pendulum nodes jq, jq + 1 (weight wq on jq + 1), and the contact
    point's displacement (dx, dy)."""

    jp0: int
    jp1: int
    wp: float
    jq: int
    wq: float
    dx: float
    dy: float


class Rows(NamedTuple):
    """Per output row i (x) of a cell, for one control: the first source row's offset in
    ``q``, the 8 weights, the row's own violation (x and the angles), the tolerance within
    which its float32 V is settled in float64, the next x's cell (i0, weight a), and the
    row's own x."""

    start: np.ndarray
    weights: np.ndarray
    v: np.ndarray
    tol: np.ndarray
    i0: np.ndarray
    a: np.ndarray
    x: np.ndarray


class Columns(NamedTuple):
    """Per output column j (y), for one control: the next y's violation and cell (iy0, wy),
    and the column's own y."""

    v: np.ndarray
    iy0: np.ndarray
    wy: np.ndarray
    y: np.ndarray


@numba.njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def backup_interpolated(next_stage, g, p, td_values, pd_values, nearest, first_psi, out):
    """A stage whose next stage is interpolated (module docstring), at the heading rows
    ``first_psi ..`` that ``out`` holds.

    Per cell (psi, phi) and heading rate theta_dot, the next heading psi' is fixed: the two
    psi' neighbour planes of V, feasibility and masked cost are blended once, for every phi'
    plane, into y-padded float32 rows (``q``). Per phi_dot, the x-y shift is then the same at
    every node, so each output row is a weighted sum of 8 contiguous source rows (2 phi'
    planes x 2 x rows x 2 y offsets) with weights constant along y (``_accumulate``). Where
    one y offset and weight would not reproduce the per-node lookup, ``_accumulate_general``
    reads node by node.
    """
    nx, ny, nphi = g.nx, g.ny, g.nphi
    v_next = next_stage.v
    pad = _y_padding(g, p, td_values, pd_values)
    nyv = -(-ny // LANES) * LANES
    nyp = pad + nyv + pad + 1
    plane = nx * nyp
    volume = nphi * plane
    row_max = np.empty((g.npsi, nphi, nx))  # the largest |V| of each row, without temporaries
    for jp in range(g.npsi):
        for jq in range(nphi):
            for i in range(nx):
                largest = 0.0
                for j in range(ny):
                    largest = max(largest, abs(v_next[jp, jq, i, j]))
                row_max[jp, jq, i] = largest
    layout = Layout(volume=volume, plane=plane, nyp=nyp, pad=pad, left=0, right=0)
    for cell in numba.prange(out.v.shape[0] * nphi):
        _interpolated_cell(
            first_psi + cell // nphi, cell % nphi, next_stage, row_max, layout, g, p, td_values,
            pd_values, nearest, out, cell // nphi,
        )  # fmt: skip


@numba.njit(cache=True, error_model="numpy")
def _interpolated_cell(
    ip, iq, next_stage, row_max, layout, g, p, td_values, pd_values, nearest, out, row
):
    """``backup_interpolated`` at cell (psi node ip, phi node iq): every control at every
    node of the x-y plane, written to ``out``'s heading row ``row`` (a function of its own:
    ``PARALLEL_BODIES``, ``solver.dp.cell``)."""
    nx, ny, nphi = g.nx, g.ny, g.nphi
    npd = pd_values.size
    v_next = next_stage.v
    volume, plane, nyp, pad = layout.volume, layout.plane, layout.nyp, layout.pad
    nyv = -(-ny // LANES) * LANES
    psi = g.psi0 + ip * g.hpsi
    phi = g.phi0 + iq * g.hphi
    q = np.zeros(3 * volume, SCALAR)
    jq_of = np.empty(npd, np.int64)
    wq_of = np.empty(npd)
    for ipd in range(npd):
        _, _, _, phi1 = step(0.0, 0.0, psi, phi, td_values[0], pd_values[ipd], p)
        jq_of[ipd], wq_of[ipd] = locate(phi1, g.phi0, g.hphi, nphi, nearest)
    q_lo, q_hi = jq_of.min(), jq_of.max() + 1
    columns = Columns(
        v=np.full(nyv, np.inf, SCALAR),  # the padding lanes are never feasible
        iy0=np.empty(ny, np.int64),
        wy=np.empty(ny),
        y=g.y0 + g.hy * np.arange(ny),
    )
    rows = Rows(
        start=np.empty(nx, np.int64),
        weights=np.empty((nx, 8), SCALAR),
        v=np.empty(nx, SCALAR),
        tol=np.empty(nx, SCALAR),
        i0=np.empty(nx, np.int64),
        a=np.empty(nx),
        x=g.x0 + g.hx * np.arange(nx),
    )
    keeps = Keeps(
        least_v=np.full((nx, nyv), np.inf, SCALAR),
        least_u=np.full((nx, nyv), -1.0, SCALAR),
        best_cost=np.full((nx, nyv), np.inf, SCALAR),
        best_u=np.full((nx, nyv), -1.0, SCALAR),
    )
    blended = np.full((nphi, nx), -1.0, SCALAR)  # zoh: the control whose rows q holds
    arc = Arc(
        points=np.zeros((p.arc_pieces + 1, 3)),
        inverse_length2=np.zeros(p.arc_pieces),
        extent=np.zeros(6),
    )
    v_row = np.empty(nyv, SCALAR)
    for itd in range(td_values.size):
        td = td_values[itd]
        _, _, psi1, _ = step(0.0, 0.0, psi, phi, td, pd_values[0], p)
        jp0, jp1, wp = locate_psi(psi1, g, nearest)  # psi' of every phi_dot under Euler
        # the edge columns this theta_dot's y shifts read
        oy_lo, oy_hi = 0, -1
        for ipd in range(npd):
            _, dy, _, _ = step(0.0, 0.0, psi, phi, td, pd_values[ipd], p)
            oy = int(math.floor(dy / g.hy))
            oy_lo, oy_hi = min(oy_lo, oy), max(oy_hi, oy)
        left = min(-oy_lo, pad)
        right = min(oy_hi + 1, nyp - pad - ny)
        layout = Layout(volume=volume, plane=plane, nyp=nyp, pad=pad, left=left, right=right)
        if not p.zoh:
            _blend(next_stage, jp0, jp1, wp, q_lo, q_hi, layout, q)
        for ipd in range(npd):
            pd = pd_values[ipd]
            dx, dy, psi1, phi1 = step(0.0, 0.0, psi, phi, td, pd, p)
            v_angles = angle_violation(psi1, phi1, p)
            if p.arc_pieces > 1:
                v_angles = max(v_angles, trace_arc(psi, phi, td, pd, p, arc))
            jq, wq = jq_of[ipd], wq_of[ipd]
            if p.zoh:  # this control's psi', for the two phi' planes it reads: V's
                # rows now, the others' as ``_accumulate`` needs them (``blended``)
                jp0, jp1, wp = locate_psi(psi1, g, nearest)
                _blend_psi(v_next, jp0, jp1, wp, jq, jq + 1, layout, q, 0)
            at = Successor(jp0=jp0, jp1=jp1, wp=wp, jq=jq, wq=wq, dx=dx, dy=dy)
            # the y shift as one offset and weight for the whole row, checked against
            # the per-node lookup (clamped at the edges, where the padding repeats them)
            s = dy / g.hy
            oy = int(math.floor(s))
            b = s - oy
            if nearest:
                b = 1.0 if b >= 0.5 else 0.0
            uniform = -left <= oy < min(right, pad)
            for j in range(ny):
                y1 = g.y0 + j * g.hy + dy
                columns.v[j] = narrow(
                    violation(y1, p.y_lo, p.y_hi) if p.arc_pieces == 1
                    else extent_violation(g.y0 + j * g.hy, arc.extent[2:4], y1, p.y_lo, p.y_hi, p)
                )  # fmt: skip
                columns.iy0[j], columns.wy[j] = locate(y1, g.y0, g.hy, ny, nearest)
                shifted = min(max(j + oy + b, 0.0), ny - 1.0)
                if abs(shifted - (columns.iy0[j] + columns.wy[j])) > 1e-9:
                    uniform = False
            w0 = (1.0 - wq) * (1.0 - b)
            w1 = (1.0 - wq) * b
            w2 = wq * (1.0 - b)
            w3 = wq * b
            for i in range(nx):
                x1 = g.x0 + i * g.hx + dx
                v_x = (
                    violation(x1, p.x_lo, p.x_hi) if p.arc_pieces == 1
                    else extent_violation(g.x0 + i * g.hx, arc.extent[0:2], x1, p.x_lo, p.x_hi, p)
                )  # fmt: skip
                rows.v[i] = narrow(max(v_angles, v_x))
                i0, a = locate(x1, g.x0, g.hx, nx, nearest)
                rows.i0[i], rows.a[i] = i0, a
                rows.start[i] = jq * plane + i0 * nyp + pad
                a0 = 1.0 - a
                weights = (a0 * w0, a0 * w1, a0 * w2, a0 * w3, a * w0, a * w1, a * w2, a * w3)
                for k in range(8):
                    rows.weights[i, k] = weights[k]
                largest = 0.0
                for jp in (jp0, jp1):
                    for c in range(2):
                        for r in range(2):
                            largest = max(largest, row_max[jp, jq + c, i0 + r])
                rows.tol[i] = BORDER * largest
            cost_here = stage_cost(td, pd, p)
            u = SCALAR(itd * npd + ipd)
            if uniform:
                _accumulate(
                    q, layout, rows, oy, columns, SCALAR(cost_here), u, keeps, v_row,
                    next_stage, at, blended, arc, p,
                )  # fmt: skip
            else:
                _accumulate_general(next_stage, at, rows, columns, cost_here, u, keeps, arc, p)
    write_cell(keeps, td_values, pd_values, row, iq, ny, out)


@numba.njit(cache=True, inline="always")
def _blend(next_stage, jp0, jp1, wp, q_lo, q_hi, layout, q):
    """``_blend_psi`` of the next stage's three arrays into their thirds of ``q``."""
    volume = layout.volume
    _blend_psi(next_stage.v, jp0, jp1, wp, q_lo, q_hi, layout, q, 0)
    _blend_psi(next_stage.feasible, jp0, jp1, wp, q_lo, q_hi, layout, q, volume)
    _blend_psi(next_stage.masked_cost, jp0, jp1, wp, q_lo, q_hi, layout, q, 2 * volume)


@numba.njit(cache=True, fastmath={"contract"})
def _blend_psi(array, jp0, jp1, wp, q_lo, q_hi, layout, q, offset):
    """q[offset + (jq*nx + i)*nyp + pad + j] = ``array`` (one of the next stage's) at heading
    psi' (between nodes jp0 and jp1, weight wp on jp1), phi' node jq, node (i, j), for jq in
    [q_lo, q_hi], in float32; each row extended with its edge values by ``layout.left`` and
    ``layout.right`` columns."""
    for jq in range(q_lo, q_hi + 1):
        for i in range(array.shape[2]):
            _blend_row(array, jp0, jp1, wp, jq, i, layout, q, offset)


@numba.njit(cache=True, fastmath={"contract"}, inline="always")
def _blend_row(array, jp0, jp1, wp, jq, i, layout, q, offset):
    """Row (jq, i) of ``_blend_psi``."""
    nx, ny = array.shape[2], array.shape[3]
    w0 = SCALAR(1.0 - wp)
    w1 = SCALAR(wp)
    start = np.uint64(offset + (jq * nx + i) * layout.nyp + layout.pad)
    row0 = array[jp0, jq, i]
    row1 = array[jp1, jq, i]
    for j in range(ny):
        q[start + np.uint64(j)] = w0 * row0[j] + w1 * row1[j]
    first = q[start]
    before = start - np.uint64(layout.left)
    for k in range(layout.left):
        q[before + np.uint64(k)] = first
    last = q[start + np.uint64(ny - 1)]
    end = start + np.uint64(ny)
    for k in range(layout.right):
        q[end + np.uint64(k)] = last


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")
def _accumulate(
    q, layout, rows, oy, columns, cost_here, u, keeps, v_row, next_stage, at, blended, arc, p
):  # fmt: skip
    """One control at every node of a cell: output row i is read from rows i0, i0 + 1 of
    phi' planes jq, jq + 1 (from ``rows.start[i]``, shifted by ``oy`` columns) with the 8
    weights ``rows.weights[i]``.

    A first pass per row computes V (``_settle`` redoes in float64 any within ``rows.tol``
    of 0), a second keeps the least-violating control; only a row with a feasible node takes
    the third, the feasible weight and the masked cost, and keeps the cheapest feasible
    control. In a room, the first pass's V is raised by the obstacles' clearance violation
    along each node's segment (``clearance_row``). Under ``zoh`` the rows that third pass
    reads are blended into ``q`` here, once per control (``blended[jq, i] == u``: the control
    whose rows q holds).
    Unsigned offsets: no negative-index wrap-around in the loops."""
    least_v, least_u, best_cost, best_u = keeps
    one = np.uint64(1)
    u_plane = np.uint64(layout.plane)
    u_row = np.uint64(layout.nyp)
    u_volume = np.uint64(layout.volume)
    inf = SCALAR(np.inf)
    nan = SCALAR(np.nan)
    vy = columns.v
    for i in range(least_v.shape[0]):
        w = rows.weights
        k0, k1, k2, k3 = w[i, 0], w[i, 1], w[i, 2], w[i, 3]
        k4, k5, k6, k7 = w[i, 4], w[i, 5], w[i, 6], w[i, 7]
        v_x = rows.v[i]
        tol = rows.tol[i]
        r0 = np.uint64(rows.start[i] + oy)
        r1 = r0 + u_row
        r2 = r0 + u_plane
        r3 = r2 + u_row
        unsure = False
        for j in range(least_v.shape[1]):
            c0 = np.uint64(j) + r0
            c1 = np.uint64(j) + r1
            c2 = np.uint64(j) + r2
            c3 = np.uint64(j) + r3
            v_tail = (
                k0 * q[c0] + k1 * q[c0 + one] + k2 * q[c2] + k3 * q[c2 + one]
                + k4 * q[c1] + k5 * q[c1 + one] + k6 * q[c3] + k7 * q[c3 + one]
            )  # fmt: skip
            v_bound = max(v_x, vy[j])
            close = (abs(v_tail) <= tol) & (v_bound <= 0.0)
            v_row[j] = nan if close else max(v_bound, v_tail)
            unsure |= close
        if unsure:
            _settle(next_stage.v, at, rows.i0[i], rows.a[i], columns, v_x, v_row)
        if p.obstacles.shape[0] and p.arc_pieces > 1:
            arc_clearance_row(p, rows.x[i], columns.y, arc, v_row)
        elif p.obstacles.shape[0]:
            clearance_row(p, rows.x[i], columns.y, at.dx, at.dy, v_row)
        # (a loop of its own: with fewer arrays in each, each is vectorised)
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
        if p.zoh:
            for plane_q in (at.jq, at.jq + 1):
                for r in (rows.i0[i], rows.i0[i] + 1):
                    if blended[plane_q, r] != u:
                        blended[plane_q, r] = u
                        _blend_row(next_stage.feasible, at.jp0, at.jp1, at.wp, plane_q, r,
                                   layout, q, layout.volume)  # fmt: skip
                        _blend_row(next_stage.masked_cost, at.jp0, at.jp1, at.wp, plane_q, r,
                                   layout, q, 2 * layout.volume)  # fmt: skip
        f0 = r0 + u_volume
        f1 = r1 + u_volume
        f2 = r2 + u_volume
        f3 = r3 + u_volume
        m0 = f0 + u_volume
        m1 = f1 + u_volume
        m2 = f2 + u_volume
        m3 = f3 + u_volume
        for j in range(least_v.shape[1]):
            a0 = np.uint64(j) + f0
            a1 = np.uint64(j) + f1
            a2 = np.uint64(j) + f2
            a3 = np.uint64(j) + f3
            b0 = np.uint64(j) + m0
            b1 = np.uint64(j) + m1
            b2 = np.uint64(j) + m2
            b3 = np.uint64(j) + m3
            den = (
                k0 * q[a0] + k1 * q[a0 + one] + k2 * q[a2] + k3 * q[a2 + one]
                + k4 * q[a1] + k5 * q[a1 + one] + k6 * q[a3] + k7 * q[a3 + one]
            )  # fmt: skip
            num = (
                k0 * q[b0] + k1 * q[b0 + one] + k2 * q[b2] + k3 * q[b2 + one]
                + k4 * q[b1] + k5 * q[b1 + one] + k6 * q[b3] + k7 * q[b3 + one]
            )  # fmt: skip
            total = cost_here + (num / den if den > 0.0 else inf)
            bc = best_cost[i, j]
            take = (v_row[j] <= 0.0) & (total < bc)
            best_u[i, j] = u if take else best_u[i, j]
            best_cost[i, j] = total if take else bc


@numba.njit(cache=True)
def _settle(v_next, at, i0, a, columns, v_x, v_row):
    """V again, by the float64 lookup (``solver.model.grid.multilinear``), at the nodes of a row
    whose float32 V was too close to 0 to trust its sign (``v_row`` NaN there)."""
    for j in range(columns.iy0.size):
        if v_row[j] != v_row[j]:
            v_tail = multilinear(
                v_next, at.jp0, at.jp1, at.wp, at.jq, at.wq, i0, a, columns.iy0[j], columns.wy[j]
            )
            v_row[j] = max(max(v_x, columns.v[j]), narrow(v_tail))


@numba.njit(cache=True)
def _accumulate_general(next_stage, at, rows, columns, cost_here, u, keeps, arc, p):
    """``_accumulate`` by the float64 lookup node by node, at the per-node y lookups
    (``columns.iy0``, ``columns.wy``): the fallback where one y offset and weight per row
    would not do."""
    jp0, jp1, wp, jq, wq, _, _ = at
    for i in range(keeps.least_v.shape[0]):
        i0, a = rows.i0[i], rows.a[i]
        for j in range(columns.iy0.size):
            j0, b = columns.iy0[j], columns.wy[j]
            v_tail = multilinear(next_stage.v, jp0, jp1, wp, jq, wq, i0, a, j0, b)
            den = multilinear(next_stage.feasible, jp0, jp1, wp, jq, wq, i0, a, j0, b)
            num = multilinear(next_stage.masked_cost, jp0, jp1, wp, jq, wq, i0, a, j0, b)
            v = max(max(rows.v[i], columns.v[j]), narrow(v_tail))
            x, y = rows.x[i], columns.y[j]
            if p.arc_pieces > 1:
                v = max(v, narrow(arc_clearance(arc.points, x, y, p)))
            else:
                v = max(v, narrow(clearance_violation(x, y, x + at.dx, y + at.dy, p)))
            if v < keeps.least_v[i, j]:
                keeps.least_v[i, j] = v
                keeps.least_u[i, j] = u
            if v <= 0.0:
                total = SCALAR(cost_here + (num / den if den > 0.0 else math.inf))
                if total < keeps.best_cost[i, j]:
                    keeps.best_cost[i, j] = total
                    keeps.best_u[i, j] = u
