"""What every cell of the backup kernels shares (``solver.dp.backup``): the float32 lanes, the
narrowing that keeps a verdict, a cell's running choice (``Keeps``) and its write-out."""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

# PARALLEL_BODIES: numba (0.68) loses writes made through a NamedTuple's array fields inside
# a ``prange`` body, and NamedTuples of arrays built in one read out of bounds; so a parallel
# loop's body unpacks its arrays before the loop or calls a function that does the work.


# The interpolated stages compute in float32, the tables' type, one float32 lane per node along
# y, rows padded to a multiple of LANES. A float32 V within BORDER (relative to the largest
# |V| it was interpolated from; its rounding error is below 1e-6 of that) of 0 is settled in
# float64 by the float64 lookup, so every verdict V <= 0 is the float64 one.
LANES = 16
SCALAR = np.float32
TINY = np.float32(1e-45)  # the least positive float32: keeps a positive violation positive
BORDER = 1e-6


@numba.njit(cache=True, inline="always")
def narrow(value):
    """``value`` as float32, a positive value staying positive (so v <= 0 keeps its verdict)."""
    narrow = SCALAR(value)
    return TINY if value > 0.0 and narrow <= 0.0 else narrow


class Keeps(NamedTuple):
    """A cell's running choice per node (nx, nyv) float32: the least V seen and its control,
    the cheapest feasible total and its control (controls as grid indices, -1 for none)."""

    least_v: np.ndarray
    least_u: np.ndarray
    best_cost: np.ndarray
    best_u: np.ndarray


@numba.njit(cache=True, inline="always")
def write_cell(keeps, td_values, pd_values, row, iq, ny, out):
    """Store a cell's result at ``out``'s heading row ``row``: V, and the cheapest feasible
    control and its cost where V <= 0, else cost inf and the least-violating control (0, 0 if
    there is none)."""
    npd = pd_values.size
    for i in range(keeps.least_v.shape[0]):
        for j in range(ny):
            v = keeps.least_v[i, j]
            out.v[row, iq, i, j] = v
            if v <= 0.0:
                out.cost[row, iq, i, j] = keeps.best_cost[i, j]
                u = int(keeps.best_u[i, j])
            else:
                out.cost[row, iq, i, j] = math.inf
                u = int(keeps.least_u[i, j])
            out.theta_dot[row, iq, i, j] = td_values[u // npd] if u >= 0 else 0.0
            out.phi_dot[row, iq, i, j] = pd_values[u % npd] if u >= 0 else 0.0
