"""A room's clearance in the backup kernels: along a stage's segment (Euler) or its arc's chords
(zoh, with the rigorous margins of ``solver.model.dynamics.arc_margins``), and the box between
an arc's ends."""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from solver.dp.cell import narrow
from solver.model.dynamics import (
    BOUND_TOLERANCE,
    arc_points,
    inside_violation,
    turn_violation,
    violation,
)
from solver.model.room import depth_along, near, point_segment_distance, reach_box


@numba.njit(cache=True)
def clearance_row(p, x, y, dx, dy, v_row):
    """Raise ``v_row[j]`` to the obstacles' clearance violation of the segment from node
    (x, y[j]) by (dx, dy) (``solver.model.dynamics.clearance_violation``): at the nodes whose
    segment is ``near`` an obstacle, found among the row's nodes in the y range where it may be."""
    ny = y.size
    hy = y[1] - y[0] if ny > 1 else 1.0
    per_width = 1.0 / max(p.x_hi - p.x_lo, p.y_hi - p.y_lo)
    inverse_length2 = 1.0 / (dx * dx + dy * dy) if dx * dx + dy * dy > 0.0 else 0.0
    for o in range(p.obstacles.shape[0]):
        obstacle = p.obstacles[o]
        x0, y0, x1, y1 = reach_box(obstacle, p.clearance_m)
        if min(x, x + dx) > x1 or max(x, x + dx) < x0:  # (``near``'s test in x)
            continue
        # the segment's y extent [y + min(dy, 0), y + max(dy, 0)] meets [y0, y1] (``near``'s
        # test in y) in this range of the row's nodes, with a node's margin either side
        j_lo = max(0, int(math.floor((y0 - max(dy, 0.0) - y[0]) / hy)) - 1)
        j_hi = min(ny - 1, int(math.ceil((y1 - min(dy, 0.0) - y[0]) / hy)) + 1)
        for j in range(j_lo, j_hi + 1):
            if min(y[j], y[j] + dy) > y1 or max(y[j], y[j] + dy) < y0:
                continue
            depth = depth_along(obstacle, p.clearance_m, x, y[j], dx, dy, inverse_length2)
            v = narrow(depth * per_width - BOUND_TOLERANCE)
            if v > v_row[j]:
                v_row[j] = v


class Arc(NamedTuple):
    """A workspace zoh stage's arc for one control from a cell
    (``solver.model.dynamics.arc_points``, from the origin): its points (m + 1, 3), each chord's 1 /
    length^2 (m), and its extent (``trace_arc``): the least and largest x and y of the points
    between the ends, the largest distance of any point from the chord between the ends plus the
    arc's sag, and 0."""

    points: np.ndarray
    inverse_length2: np.ndarray
    extent: np.ndarray


@numba.njit(cache=True)
def trace_arc(psi, phi, td, pd, p, arc):
    """Fill ``arc`` for control (td, pd) from the cell's angles; return the violation of a
    bounded heading within the stage (``solver.model.dynamics.turn_violation``)."""
    points = arc.points
    arc_points(0.0, 0.0, psi, phi, td, pd, p, points)
    m = points.shape[0] - 1
    ex, ey = points[m, 0], points[m, 1]
    extent = arc.extent
    extent[0], extent[1], extent[2], extent[3] = np.inf, -np.inf, np.inf, -np.inf
    spread = 0.0
    for k in range(m + 1):
        if 0 < k < m:
            extent[0], extent[1] = min(extent[0], points[k, 0]), max(extent[1], points[k, 0])
            extent[2], extent[3] = min(extent[2], points[k, 1]), max(extent[3], points[k, 1])
        if k < m:
            dx, dy = points[k + 1, 0] - points[k, 0], points[k + 1, 1] - points[k, 1]
            arc.inverse_length2[k] = 1.0 / (dx * dx + dy * dy) if dx * dx + dy * dy > 0 else 0.0
        spread = max(spread, point_segment_distance(points[k, 0], points[k, 1], 0.0, 0.0, ex, ey))
    extent[4] = spread + p.arc_sag_m
    return turn_violation(psi, phi, td, pd, p)


@numba.njit(cache=True, inline="always")
def extent_violation(node, extent, end, lo, hi, p):
    """The violation of [lo, hi] along an arc from ``node`` (one coordinate): its points
    between the ends ``arc_box_m`` inside (their least and largest offsets ``extent``), its
    ``end`` as it is (``solver.model.dynamics.arc_violation``'s, in units of the width)."""
    v = violation(end, lo, hi)
    v = max(v, inside_violation(node + extent[0], lo, hi, p.arc_box_m))
    return max(v, inside_violation(node + extent[1], lo, hi, p.arc_box_m))


@numba.njit(cache=True)
def arc_clearance_row(p, x, y, arc, v_row):
    """``clearance_row`` along the arcs from node (x, y[j])
    (``solver.model.dynamics.arc_clearance``): at the nodes whose arc's box meets an obstacle's
    zone, where the chord between the arc's ends bounds its depth above (by ``arc.extent[4]``: every
    point of the arc is that close to
    it) by more than ``v_row[j]``, the arc's chords one by one."""
    points = arc.points
    m = points.shape[0] - 1
    ny = y.size
    hy = y[1] - y[0] if ny > 1 else 1.0
    per_width = 1.0 / max(p.x_hi - p.x_lo, p.y_hi - p.y_lo)
    ex, ey = points[m, 0], points[m, 1]
    inverse = 1.0 / (ex * ex + ey * ey) if ex * ex + ey * ey > 0.0 else 0.0
    reach = p.clearance_m + p.arc_sag_m
    ox_lo, ox_hi = min(0.0, ex, arc.extent[0]), max(0.0, ex, arc.extent[1])
    oy_lo, oy_hi = min(0.0, ey, arc.extent[2]), max(0.0, ey, arc.extent[3])
    for o in range(p.obstacles.shape[0]):
        obstacle = p.obstacles[o]
        x0, y0, x1, y1 = reach_box(obstacle, reach)
        if x + ox_lo > x1 or x + ox_hi < x0:
            continue
        j_lo = max(0, int(math.floor((y0 - oy_hi - y[0]) / hy)) - 1)
        j_hi = min(ny - 1, int(math.ceil((y1 - oy_lo - y[0]) / hy)) + 1)
        for j in range(j_lo, j_hi + 1):
            if y[j] + oy_lo > y1 or y[j] + oy_hi < y0:
                continue
            bound = depth_along(obstacle, p.clearance_m, x, y[j], ex, ey, inverse)
            if narrow((bound + arc.extent[4]) * per_width - BOUND_TOLERANCE) <= v_row[j]:
                continue  # the arc cannot raise it
            depth = -math.inf
            for k in range(m):
                ax, ay = x + points[k, 0], y[j] + points[k, 1]
                dx, dy = points[k + 1, 0] - points[k, 0], points[k + 1, 1] - points[k, 1]
                if near(obstacle, reach, ax, ay, ax + dx, ay + dy):
                    chord = depth_along(
                        obstacle, p.clearance_m, ax, ay, dx, dy, arc.inverse_length2[k]
                    )
                    depth = max(depth, chord + p.arc_sag_m)
            v = narrow(depth * per_width - BOUND_TOLERANCE)
            if v > v_row[j]:
                v_row[j] = v
