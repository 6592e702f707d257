"""A plain vectorised-NumPy backup: the independent reference for ``solver.dp.backup``.

It writes the recursion of ``solver.dp.backup`` (paper eq. 3-4, 10-11, 19; docs/algorithm.md)
again from the equations, over all nodes and controls of a stage at once, with none of the kernel's
structure (no plane blending, no numba, no shared dynamics code), so that tests can compare
the two on tiny grids and benchmarks can measure the kernel against it. Not used by builds.

Under ``zoh`` dynamics its stage is classical Runge-Kutta on eq. 2 (``RK4_STEPS`` steps; the
model's is a closed form and Gauss-Legendre quadrature), its landing Newton's method on that
with a central-difference Jacobian, and stage N-2 interpolates stage N-1 as the kernel does.
A workspace zoh table's stages are judged along their arcs (``reference_arc``): the rule and its
margins are ``solver.model.dynamics.arc_margins``'s, the arc's points RK4's here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from solver.model.config import Bounds, Config
from solver.model.dynamics import BOUND_TOLERANCE, ArcMargins, arc_margins

Arrays = dict[str, np.ndarray]

RK4_STEPS = 64  # per zoh stage: an error below 1e-10 m on the test grids
NEWTON_ITERATIONS = 40
NEWTON_DIFFERENCE = 1e-6
NEWTON_STEP = 0.5  # rad/s: the largest change of either rate per Newton step
UNLANDED = 0.25  # a zoh landing's violation at most, and that where none is found


def reference_solve(cfg: Config) -> Arrays:
    """All stages, arrays shaped (N, npsi, nphi, nx, ny) like ``solver.dp.table.StageArrays``,
    and ``q`` (N, npsi, nphi, nx, ny, ntd*npd): the cost of each grid control (td-major),
    inf where it is infeasible (stage N-1 of exact mode: all inf, its control is continuous)."""
    x, y, psi, phi = (np.array(a.values()) for a in cfg.state_grid)
    td, pd = (np.array(a.values()) for a in cfg.control_grid)
    # nodes as (psi, phi, x, y) grids, controls flattened on a trailing axis (td-major)
    PSI, PHI, X, Y = np.meshgrid(psi, phi, x, y, indexing="ij")
    TD, PD = (a.reshape(-1) for a in np.meshgrid(td, pd, indexing="ij"))
    n, shape = cfg.stages, PSI.shape
    margins = arc_margins(cfg)
    out = {k: np.empty((n, *shape)) for k in ("cost_to_go", "feasibility", "theta_dot", "phi_dot")}
    out["q"] = np.full((n, *shape, TD.size), np.inf)

    if cfg.mode == "exact":
        td_last, pd_last, cost_last, v_last = reference_last_stage(cfg, X, Y, PSI, PHI)
        out["feasibility"][n - 1] = v_last
        out["cost_to_go"][n - 1] = np.where(v_last <= 0, cost_last, np.inf)
        out["theta_dot"][n - 1], out["phi_dot"][n - 1] = td_last, pd_last
        stages = range(n - 2, -1, -1)
    else:
        stages = range(n - 1, -1, -1)

    for k in stages:
        x1, y1, psi1, phi1 = reference_step(
            cfg, X[..., None], Y[..., None], PSI[..., None], PHI[..., None], TD, PD
        )
        bounded = zip((x1, y1, psi1, phi1), cfg.state_bounds, strict=True)
        if cfg.periodic_heading:  # the heading is not bounded
            bounded = zip((x1, y1, phi1), cfg.state_bounds[:2] + cfg.state_bounds[3:], strict=True)
        v_bound = np.maximum.reduce([_violation(v, b) for v, b in bounded])
        if margins.arc_pieces > 1:
            along = reference_arc(cfg, margins, X[..., None], Y[..., None], PSI[..., None],
                                  PHI[..., None], TD, PD)  # fmt: skip
            v_bound = np.maximum(v_bound, along)
        else:
            v_bound = np.maximum(
                v_bound, reference_clearance(cfg, X[..., None], Y[..., None], x1, y1)
            )
        if cfg.mode == "exact" and k == n - 2 and cfg.dynamics == "euler":
            _, _, cost_next, v_next = reference_last_stage(cfg, x1, y1, psi1, phi1)
        elif k == n - 1:  # paper mode: grid-sampled terminal penalty, no terminal constraint
            penalty = cfg.terminal_penalty * ((X - cfg.goal[0]) ** 2 + (Y - cfg.goal[1]) ** 2)
            v_next, cost_next = _interpolate(cfg, -np.ones(shape), penalty, x1, y1, psi1, phi1)
        else:
            v_next, cost_next = _interpolate(
                cfg, out["feasibility"][k + 1], out["cost_to_go"][k + 1], x1, y1, psi1, phi1
            )
        v = np.maximum(v_bound, v_next)
        total = cfg.dt_s * (TD**2 + cfg.phi_dot_weight * PD**2) + cost_next
        total = np.where(v <= 0, total, np.inf)
        out["q"][k] = total
        best = np.argmin(total, axis=-1)
        least = np.argmin(v, axis=-1)
        v_min = np.min(v, axis=-1)
        choice = np.where(v_min <= 0, best, least)
        out["feasibility"][k] = v_min
        out["cost_to_go"][k] = np.where(v_min <= 0, np.min(total, axis=-1), np.inf)
        out["theta_dot"][k], out["phi_dot"][k] = TD[choice], PD[choice]
    return out


def reference_step(cfg: Config, x: Any, y: Any, psi: Any, phi: Any, td: Any, pd: Any) -> Any:
    """Eq. 10-11 in NumPy, or under ``zoh`` eq. 2 integrated over the stage by RK4."""
    if cfg.dynamics == "euler":
        return _moved(cfg, cfg.dt_s, (x, y, psi, phi), _rates(cfg, (x, y, psi, phi), td, pd))
    return _rk4(cfg, (x, y, psi, phi), td, pd, cfg.dt_s, RK4_STEPS)


def _rk4(cfg: Config, state: Any, td: Any, pd: Any, duration: float, steps: int) -> Any:
    """Eq. 2 from ``state`` over ``duration`` by ``steps`` classical Runge-Kutta steps."""
    h = duration / steps
    for _ in range(steps):
        k1 = _rates(cfg, state, td, pd)
        k2 = _rates(cfg, _moved(cfg, h / 2, state, k1), td, pd)
        k3 = _rates(cfg, _moved(cfg, h / 2, state, k2), td, pd)
        k4 = _rates(cfg, _moved(cfg, h, state, k3), td, pd)
        state = tuple(
            s + h / 6 * (a + 2 * b + 2 * c + d)
            for s, a, b, c, d in zip(state, k1, k2, k3, k4, strict=True)
        )
    return state


def _rates(cfg: Config, state: Any, td: Any, pd: Any) -> Any:
    """Eq. 2: the state's time derivative."""
    _, _, psi, phi = state
    return (
        cfg.radius_m * (-td * np.cos(phi) * np.sin(psi) + pd * np.cos(psi)),
        cfg.radius_m * (td * np.cos(phi) * np.cos(psi) + pd * np.sin(psi)),
        -td * np.sin(phi),
        pd + 0 * phi,
    )


def _moved(cfg: Config, h: float, state: Any, rates: Any) -> Any:
    return tuple(s + h * r for s, r in zip(state, rates, strict=True))


def reference_last_stage(cfg: Config, x: Any, y: Any, psi: Any, phi: Any) -> Any:
    """The exact last control by solving the 2x2 system numerically (under ``zoh``, then
    Newton's method on the RK4 stage); (td, pd, cost, V)."""
    rdt = cfg.radius_m * cfg.dt_s
    m = np.stack(
        [
            np.stack([-np.cos(phi) * np.sin(psi), np.cos(psi)], axis=-1),
            np.stack([np.cos(phi) * np.cos(psi), np.sin(psi)], axis=-1),
        ],
        axis=-2,
    )
    rhs = np.stack([cfg.goal[0] - x, cfg.goal[1] - y], axis=-1)[..., None] / rdt
    u = np.linalg.solve(m, rhs)[..., 0]
    td, pd = u[..., 0], u[..., 1]
    landed = np.ones(np.shape(td), bool)
    if cfg.dynamics == "zoh":
        for _ in range(2):  # the same system at the stage's mid-point angles: a closer start
            psi_mid = psi - cfg.dt_s / 2 * td * np.sin(phi + cfg.dt_s / 4 * pd)
            phi_mid = phi + cfg.dt_s / 2 * pd
            c, s = np.cos(psi_mid), np.sin(psi_mid)
            dx, dy = rhs[..., 0, 0], rhs[..., 1, 0]
            td, pd = (-s * dx + c * dy) / np.cos(phi_mid), c * dx + s * dy
        td, pd, landed = _newton_landing(cfg, x, y, psi, phi, td, pd)
    _, _, psi1, phi1 = reference_step(cfg, x, y, psi, phi, td, pd)
    violations = [
        _violation(td, cfg.control_bounds[0]),
        _violation(pd, cfg.control_bounds[1]),
        _violation(phi1, cfg.state_bounds[3]),
    ]
    if not cfg.periodic_heading:
        violations.append(_violation(psi1, cfg.state_bounds[2]))
    margins = arc_margins(cfg)
    if margins.arc_pieces > 1:
        violations.append(reference_arc(cfg, margins, x, y, psi, phi, td, pd))
    else:
        violations.append(reference_clearance(cfg, x, y, *np.broadcast_arrays(*cfg.goal, x)[:2]))
    v = np.maximum.reduce(violations)
    if cfg.dynamics == "zoh":
        v = np.where(landed, np.minimum(v, UNLANDED), UNLANDED)
    return td, pd, cfg.dt_s * (td**2 + cfg.phi_dot_weight * pd**2), v


def _newton_landing(cfg: Config, x: Any, y: Any, psi: Any, phi: Any, td: Any, pd: Any) -> Any:
    """Newton's method on the RK4 stage's landing error, every node at once, each step cut to
    ``NEWTON_STEP``: (td, pd, landed), landed where the error is below 1e-9 m."""
    x, y, psi, phi, td, pd = np.broadcast_arrays(x, y, psi, phi, td, pd)
    td, pd = td.astype(float), pd.astype(float)

    def error(a: Any, b: Any) -> Any:
        x1, y1, _, _ = reference_step(cfg, x, y, psi, phi, a, b)
        return np.stack([x1 - cfg.goal[0], y1 - cfg.goal[1]], axis=-1)

    h = NEWTON_DIFFERENCE
    with np.errstate(all="ignore"):
        for _ in range(NEWTON_ITERATIONS):
            jacobian = np.stack(
                [(error(td + h, pd) - error(td - h, pd)) / (2 * h),
                 (error(td, pd + h) - error(td, pd - h)) / (2 * h)], axis=-1,
            )  # fmt: skip
            ok = np.abs(np.linalg.det(jacobian)) > 1e-12
            jacobian[~ok] = np.eye(2)
            delta = np.linalg.solve(jacobian, error(td, pd)[..., None])[..., 0]
            delta *= np.minimum(1.0, NEWTON_STEP / np.abs(delta).max(axis=-1))[..., None]
            td, pd = td - np.where(ok, delta[..., 0], 0), pd - np.where(ok, delta[..., 1], 0)
        landed = np.linalg.norm(error(td, pd), axis=-1) <= 1e-9
    return td, pd, landed & np.isfinite(td) & np.isfinite(pd)


def reference_arc(
    cfg: Config, margins: ArcMargins, x: Any, y: Any, psi: Any, phi: Any, td: Any, pd: Any
) -> Any:
    """The violation along a workspace zoh stage's arc, as ``solver.model.dynamics.arc_violation``
    defines it with the margins of ``arc_margins`` (the rule's constants), its points by RK4
    here: the points between the ends that far inside the box, a bounded heading's extreme
    where phi crosses 0 inside its bounds, each chord's clearance (``reference_depth``) with
    the sag more; the stage's end in the box is the caller's."""
    m = margins.arc_pieces
    steps = -(-RK4_STEPS // m)
    state = (x, y, psi, phi)
    points = [state]
    for _ in range(m):
        state = _rk4(cfg, state, td, pd, cfg.dt_s / m, steps)
        points.append(state)
    bx, by, bpsi, _ = cfg.state_bounds
    worst = [np.full(np.shape(points[-1][0]), -np.inf)]
    for px, py, _, _ in points[1:-1]:
        worst += [_inside(px, bx, margins.arc_box_m), _inside(py, by, margins.arc_box_m)]
    if not cfg.periodic_heading:  # where phi crosses 0 the heading turns back: its extreme
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(pd != 0, -phi / np.where(pd != 0, pd, 1.0), -1.0)
        turning = (t > 0) & (t < cfg.dt_s)
        t = np.where(turning, t, 0.0)
        half = pd * t / 2  # psi(t) = psi - td*t*sin(phi + pd*t/2)*sinc(pd*t/2), integrated here
        extreme = psi - td * t * np.sin(phi + half) * np.sinc(half / np.pi)
        worst.append(np.where(turning, _violation(extreme, bpsi), -np.inf))
    if cfg.room is not None and cfg.room.obstacles:
        scale = max(b.width for b in cfg.state_bounds[:2])
        for (ax, ay, _, _), (qx, qy, _, _) in zip(points, points[1:], strict=False):
            depth = reference_depth(cfg, ax, ay, qx, qy) + margins.arc_sag_m
            worst.append(depth / scale - BOUND_TOLERANCE)
    return np.maximum.reduce(np.broadcast_arrays(*worst))


def _inside(value: Any, bounds: Bounds, margin: float) -> Any:
    lo, hi = bounds.lo + margin, bounds.hi - margin
    return np.maximum(lo - value, value - hi) / bounds.width - BOUND_TOLERANCE


def reference_clearance(cfg: Config, x: Any, y: Any, x1: Any, y1: Any) -> Any:
    """The room's clearance violation of the segments from (x, y) to (x1, y1), as
    ``solver.model.dynamics.clearance_violation`` defines it: ``reference_depth`` in units of the
    box's larger width, less the bounds' tolerance."""
    scale = max(b.width for b in cfg.state_bounds[:2])
    return reference_depth(cfg, x, y, x1, y1) * (1.0 / scale) - BOUND_TOLERANCE


def reference_depth(cfg: Config, x: Any, y: Any, x1: Any, y1: Any) -> Any:
    """How far (m) the segments from (x, y) to (x1, y1) come inside the room's clearance
    zones, as ``solver.model.room.obstacle_depth`` defines it, written again: a disc's depth from
    the point-segment distance to its centre; a rectangle's as the clearance less the least
    distance from the segment to the rectangle's four edges (segment-segment distances by
    orientation tests), the clearance where an end point lies inside; each obstacle's only
    where the box around the segment meets the box around its clearance zone, -inf where
    none does."""
    x, y, x1, y1 = np.broadcast_arrays(x, y, x1, y1)
    if cfg.room is None or not cfg.room.obstacles:
        return np.full(x.shape, -np.inf)
    c = cfg.room.clearance_m
    depths = []
    for obstacle in cfg.room.obstacles:
        a, b, d, e = obstacle.numbers
        if obstacle.shape == "disc":
            box = (a - d - c, b - d - c, a + d + c, b + d + c)
        else:
            box = (a - c, b - c, d + c, e + c)
        boxed = (
            (np.minimum(x, x1) <= box[2])
            & (np.maximum(x, x1) >= box[0])
            & (np.minimum(y, y1) <= box[3])
            & (np.maximum(y, y1) >= box[1])
        )
        if obstacle.shape == "disc":
            depths.append(np.where(boxed, d + c - _point_to_segments(a, b, x, y, x1, y1), -np.inf))
            continue
        corners = ((a, b), (d, b), (d, e), (a, e))
        distance = np.min(
            [
                _segments_to_segment(x, y, x1, y1, *corners[i], *corners[(i + 1) % 4])
                for i in range(4)
            ],
            axis=0,
        )
        inside = (a <= x) & (x <= d) & (b <= y) & (y <= e)
        depths.append(np.where(boxed, c - np.where(inside, 0.0, distance), -np.inf))
    return np.max(depths, axis=0)


def _point_to_segments(px: Any, py: Any, ax: Any, ay: Any, bx: Any, by: Any) -> Any:
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(length2 > 0, ((px - ax) * dx + (py - ay) * dy) / length2, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.hypot(px - (ax + t * dx), py - (ay + t * dy))


def _segments_to_segment(
    ax: Any, ay: Any, bx: Any, by: Any, cx: float, cy: float, dx: float, dy: float
) -> Any:
    """Distances from the segments a-b to the segment c-d: 0 where they cross (the end points
    of each on opposite sides of the other's line, or on it), else the least distance from an
    end point to the other segment (which is also 0 where collinear segments overlap)."""

    def side(px: Any, py: Any, qx: Any, qy: Any, rx: Any, ry: Any) -> Any:
        return np.sign((qx - px) * (ry - py) - (qy - py) * (rx - px))

    c_side, d_side = side(ax, ay, bx, by, cx, cy), side(ax, ay, bx, by, dx, dy)
    collinear = (c_side == 0) & (d_side == 0)
    crossing = (
        (c_side * d_side <= 0)
        & (side(cx, cy, dx, dy, ax, ay) * side(cx, cy, dx, dy, bx, by) <= 0)
        & ~collinear
    )
    ends = np.min(
        [
            _point_to_segments(ax, ay, cx, cy, dx, dy),
            _point_to_segments(bx, by, cx, cy, dx, dy),
            _point_to_segments(cx, cy, ax, ay, bx, by),
            _point_to_segments(dx, dy, ax, ay, bx, by),
        ],
        axis=0,
    )
    return np.where(crossing, 0.0, ends)


def _violation(value: np.ndarray, bounds: Bounds) -> np.ndarray:
    return np.maximum(bounds.lo - value, value - bounds.hi) / bounds.width - BOUND_TOLERANCE


def _interpolate(
    cfg: Config, v_grid: Any, cost_grid: Any, x: Any, y: Any, psi: Any, phi: Any
) -> Any:
    """V multilinearly, cost from the feasible corners only (weights renormalised); a periodic
    axis is read at the value's angle modulo its period, the node after the last being node 0."""
    nearest = cfg.lookup == "nearest"
    corners = []
    for value, axis in zip((psi, phi, x, y), (2, 3, 0, 1), strict=True):
        a = cfg.state_grid[axis]
        if a.periodic:
            t = np.mod((value - a.lo) / a.step, a.n)
            i0 = np.minimum(np.floor(t).astype(int), a.n - 1)
        else:
            t = np.clip((value - a.lo) / a.step, 0, a.n - 1)
            i0 = np.minimum(np.floor(t).astype(int), a.n - 2)
        w = t - i0
        if nearest:
            w = (w >= 0.5).astype(float)
        corners.append((i0, w, a.n if a.periodic else 0))
    v_sum = np.zeros(x.shape)
    num = np.zeros(x.shape)
    den = np.zeros(x.shape)
    for bits in np.ndindex(2, 2, 2, 2):
        weight = np.ones(x.shape)
        index = []
        for bit, (i0, w, period) in zip(bits, corners, strict=True):
            weight = weight * (w if bit else 1 - w)
            index.append((i0 + bit) % period if period else i0 + bit)
        v_c = v_grid[tuple(index)]
        feasible = v_c <= 0
        v_sum += weight * v_c
        num += np.where(feasible, weight * np.where(feasible, cost_grid[tuple(index)], 0), 0)
        den += np.where(feasible, weight, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cost = np.where(den > 0, num / den, np.inf)
    return v_sum, cost
