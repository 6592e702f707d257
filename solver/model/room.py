"""A room's obstacles: the clearance the contact point keeps from them (docs/algorithm.md,
"Rooms").

Under forward Euler (eq. 10-11) the contact point moves on a straight segment within a stage,
so the constraint is on every segment, not only on the stage points: the distance from the
segment to each obstacle's outline is at least the clearance. The distances are exact:

- a disc (centre c, radius r): the segment's distance to c, less r; the violation
  ``r + clearance - dist(c, segment)`` goes on growing inside the disc;
- an axis-aligned rectangle: 0 where the segment meets it (clipped by its slabs, Liang and
  Barsky), else the least of its end points' distances to the rectangle and the corners'
  distances to the segment (two disjoint convex polygons are closest at a vertex of one);
  the violation ``clearance - distance`` is the clearance wherever the segment meets it.

A table's obstacles are the rows of ``Problem.obstacles`` (``obstacle_rows``): ``DISC, cx, cy,
r, 0`` or ``RECTANGLE, x0, y0, x1, y1``. Everything here is compiled by numba and shared by the
backup kernel, the control search, the rollouts and the polish's re-check.
"""

from __future__ import annotations

import math

import numba
import numpy as np

DISC = 0.0
RECTANGLE = 1.0
NO_OBSTACLES = np.zeros((0, 5))


@numba.njit(cache=True, inline="always")
def point_segment_distance(px, py, ax, ay, bx, by):
    """The distance from point p to the segment from a to b."""
    dx = bx - ax
    dy = by - ay
    length2 = dx * dx + dy * dy
    return math.sqrt(_point_segment_square(px, py, ax, ay, dx, dy, _reciprocal(length2)))


@numba.njit(cache=True, inline="always")
def _reciprocal(length2):
    return 1.0 / length2 if length2 > 0.0 else 0.0


@numba.njit(cache=True, inline="always")
def _point_segment_square(px, py, ax, ay, dx, dy, inverse_length2):
    """The squared distance from p to the segment from a along (dx, dy), given
    1 / (dx^2 + dy^2) (0 for a point)."""
    t = min(max(((px - ax) * dx + (py - ay) * dy) * inverse_length2, 0.0), 1.0)
    ex = px - ax - t * dx
    ey = py - ay - t * dy
    return ex * ex + ey * ey


@numba.njit(cache=True, inline="always")
def _point_rectangle_square(px, py, x0, y0, x1, y1):
    ex = max(x0 - px, 0.0, px - x1)
    ey = max(y0 - py, 0.0, py - y1)
    return ex * ex + ey * ey


@numba.njit(cache=True, inline="always")
def segment_meets_rectangle(ax, ay, bx, by, x0, y0, x1, y1):
    """Whether the segment from a to b meets the rectangle (Liang-Barsky clipping)."""
    t_in = 0.0
    t_out = 1.0
    for start, delta, lo, hi in ((ax, bx - ax, x0, x1), (ay, by - ay, y0, y1)):
        if delta == 0.0:
            if start < lo or start > hi:
                return False
        else:
            t_lo = (lo - start) / delta
            t_hi = (hi - start) / delta
            t_in = max(t_in, min(t_lo, t_hi))
            t_out = min(t_out, max(t_lo, t_hi))
            if t_in > t_out:
                return False
    return True


@numba.njit(cache=True, inline="always")
def segment_rectangle_distance(ax, ay, bx, by, x0, y0, x1, y1):
    """The distance from the segment a-b to the rectangle [x0, x1] x [y0, y1] (module
    docstring)."""
    dx = bx - ax
    dy = by - ay
    return _rectangle_distance_along(ax, ay, dx, dy, _reciprocal(dx * dx + dy * dy), x0, y0, x1, y1)


@numba.njit(cache=True)
def _rectangle_distance_along(ax, ay, dx, dy, inverse_length2, x0, y0, x1, y1):
    """``segment_rectangle_distance`` of the segment from a along (dx, dy)."""
    bx = ax + dx
    by = ay + dy
    if segment_meets_rectangle(ax, ay, bx, by, x0, y0, x1, y1):
        return 0.0
    d2 = min(
        _point_rectangle_square(ax, ay, x0, y0, x1, y1),
        _point_rectangle_square(bx, by, x0, y0, x1, y1),
    )
    for cx, cy in ((x0, y0), (x1, y0), (x0, y1), (x1, y1)):
        d2 = min(d2, _point_segment_square(cx, cy, ax, ay, dx, dy, inverse_length2))
    return math.sqrt(d2)


@numba.njit(cache=True, inline="always")
def obstacle_depth(obstacle, clearance, ax, ay, bx, by):
    """How far (m) the segment a-b comes inside ``obstacle``'s clearance zone (<= 0: clear)."""
    dx = bx - ax
    dy = by - ay
    return depth_along(obstacle, clearance, ax, ay, dx, dy, _reciprocal(dx * dx + dy * dy))


@numba.njit(cache=True, inline="always")
def depth_along(obstacle, clearance, ax, ay, dx, dy, inverse_length2):
    """``obstacle_depth`` of the segment from a along (dx, dy), given 1 / (dx^2 + dy^2) (0
    for a point): a kernel moving many nodes by one control computes that once."""
    if obstacle[0] == DISC:
        square = _point_segment_square(obstacle[1], obstacle[2], ax, ay, dx, dy, inverse_length2)
        return obstacle[3] + clearance - math.sqrt(square)
    distance = _rectangle_distance_along(
        ax, ay, dx, dy, inverse_length2, obstacle[1], obstacle[2], obstacle[3], obstacle[4]
    )
    return clearance - distance


@numba.njit(cache=True, inline="always")
def near(obstacle, clearance, ax, ay, bx, by):
    """Whether the box around the segment a-b meets ``reach_box``: only then does the
    obstacle's depth enter a violation (elsewhere the segment is clear, and ``-inf`` stands
    for it, so that the kernel need not visit the nodes far from every obstacle)."""
    x0, y0, x1, y1 = reach_box(obstacle, clearance)
    return min(ax, bx) <= x1 and max(ax, bx) >= x0 and min(ay, by) <= y1 and max(ay, by) >= y0


@numba.njit(cache=True, inline="always")
def reach_box(obstacle, clearance):
    """The box ``(x0, y0, x1, y1)`` around ``obstacle``'s clearance zone."""
    if obstacle[0] == DISC:
        r = obstacle[3] + clearance
        return obstacle[1] - r, obstacle[2] - r, obstacle[1] + r, obstacle[2] + r
    return (
        obstacle[1] - clearance,
        obstacle[2] - clearance,
        obstacle[3] + clearance,
        obstacle[4] + clearance,
    )


# ------------------------------------------------------------------ the polish's constraints


@numba.njit(cache=True, inline="always")
def _point_segment_gap(px, py, ax, ay, bx, by):
    """The squared distance D from point p to the segment a-b, and D's gradient in
    (ax, ay, bx, by): with q = a + t*(b - a) the closest point and e = p - q,
    dD/da = -2*e*(1 - t), dD/db = -2*e*t (t stays optimal, clamped or not)."""
    dx = bx - ax
    dy = by - ay
    length2 = dx * dx + dy * dy
    t = 0.0
    if length2 > 0.0:
        t = min(max(((px - ax) * dx + (py - ay) * dy) / length2, 0.0), 1.0)
    ex = px - ax - t * dx
    ey = py - ay - t * dy
    s = 1.0 - t
    return ex * ex + ey * ey, -2.0 * ex * s, -2.0 * ey * s, -2.0 * ex * t, -2.0 * ey * t


@numba.njit(cache=True, inline="always")
def gap_rows(obstacle):
    """The polish's constraint rows per stage for ``obstacle`` (``segment_gap``)."""
    return 1 if obstacle[0] == DISC else 5


@numba.njit(cache=True, inline="always")
def segment_gap(obstacle, row, ax, ay, bx, by):
    """Row ``row`` of the polish's measure of the segment a-b's distance to ``obstacle``, each
    kept at least ``gap_bound`` and each continuously differentiable, and its gradient in
    (ax, ay, bx, by): for a disc the squared distance from its centre to the segment; for a
    rectangle (row 0) the squared distance from the segment's end b to the rectangle (the
    stage's end point: the start's is given) and (rows 1-4) from each corner to the segment.
    Together they hold the segment that far from the rectangle unless it cuts straight through
    it past every corner, which the exact re-check refuses (one row of the least distance would
    be the least of these, with a kink wherever two tie, as along a face)."""
    if obstacle[0] == DISC:
        return _point_segment_gap(obstacle[1], obstacle[2], ax, ay, bx, by)
    x0, y0, x1, y1 = obstacle[1], obstacle[2], obstacle[3], obstacle[4]
    if row == 0:
        ex = bx - min(max(bx, x0), x1)
        ey = by - min(max(by, y0), y1)
        return ex * ex + ey * ey, 0.0, 0.0, 2.0 * ex, 2.0 * ey
    cx = x0 if row == 1 or row == 3 else x1
    cy = y0 if row <= 2 else y1
    return _point_segment_gap(cx, cy, ax, ay, bx, by)


@numba.njit(cache=True, inline="always")
def gap_bound(obstacle, clearance):
    """The least ``segment_gap`` a clear segment keeps: (r + clearance)^2 for a disc,
    clearance^2 for a rectangle."""
    if obstacle[0] == DISC:
        return (obstacle[3] + clearance) ** 2
    return clearance * clearance
