"""The polish's nonlinear program by single shooting, with exact derivatives from
``solver.model.dynamics.step`` itself (docs/algorithm.md, "Polish").

The variables are a plan's N controls ``z = (theta_dot_0, phi_dot_0, theta_dot_1, ...)``;
the states are functions of them, ``s_{k+1} = step(s_k, u_k)`` from the start ``s_0``:

    J(z)  = sum_k dt*(theta_dot_k^2 + w*phi_dot_k^2)                        (eq. 19)
    g(z)  = (the bounded components of s_1, ..., s_N; x_N - goal_x, y_N - goal_y;
             in a room, each stage's segment's gap to each obstacle; on arcs, the arc's
             points and each chord's gaps)

The rows of g per stage are (x, y, psi, phi) on a workspace table and (x, y, phi) where the
heading is periodic; in a room, after the terminal rows, per stage k and obstacle o its
``gap_rows``: the gaps of the segment from (x_k, y_k) to (x_{k+1}, y_{k+1})
(``solver.model.room.segment_gap``, squared distances, their gradients hand-derived) at least
``gap_bound``. A workspace zoh table's stage is its arc (``solver.model.dynamics.arc_points``, the
rigorous margins of ``solver.model.dynamics.arc_margins``): per stage the (x, y) of each point
between its ends ``arc_box_m`` inside the box, then per chord the obstacles' gap rows with
``arc_sag_m`` more clearance, a row each (so each is smooth: a row of the extreme over the
points or chords has a kink wherever the extreme moves, and the SQP then crawls).
``bounds`` gives the limits. ``derivatives`` returns J's gradient,
g's Jacobian and the Hessian of the Lagrangian J + lam'g (``constraints``: g and its
Jacobian alone):

- first derivatives of a stage by hand: under Euler (eq. 10-11, ``_euler_jacobian``) and under
  the zero-order hold by forward mode through its quadrature
  (``solver.model.dynamics.held_tangent``, the arcs' points by ``arc_tangents``; equal to
  complex steps of ``step`` to 1e-12, tests/test_model.py); the Jacobian by forward
  sensitivities ``S_{k+1} = A_k S_k + B_k``;
- the Hessian by the second-order adjoint: ``sum_k W_k' (d^2/dw^2 mu_{k+1}'step)(w_k) W_k``
  with ``w_k = (psi_k, phi_k, theta_dot_k, phi_dot_k)`` (the step is affine in x and y),
  ``W_k`` its sensitivity and ``mu`` the adjoint (the Lagrangian's weight on each state);
  each stage's 4 x 4 block by hand under Euler (``_euler_hessian``) and by forward
  differences of those first derivatives under the zero-order hold (~1e-8 relative); a
  room's gap rows add their weighted gradients to ``mu`` and ``P' (lam d^2 gap) P`` with P
  the sensitivity of the segment's end points, d^2 gap by forward differences of its
  gradient.
"""

from __future__ import annotations

import numba
import numpy as np

from solver.model.dynamics import arc_points, arc_tangents, held_tangent, step
from solver.model.room import gap_bound, gap_rows, segment_gap
from solver.nlp.linalg import matmul

# the forward difference's step, relative to max(1, |w_j|): eps^(1/2), where its truncation
# and rounding errors meet (~1e-8 relative)
SECOND_STEP = 1.5e-8


@numba.njit(cache=True, nogil=True)
def bounds(p, n):
    """The limits of g (``lbg``, ``ubg``: the terminal rows equal 0) and of z (``lbx``,
    ``ubx``) for ``n`` stages."""
    lo = (p.x_lo, p.y_lo, p.psi_lo, p.phi_lo)
    hi = (p.x_hi, p.y_hi, p.psi_hi, p.phi_hi)
    rows = _rows(p)
    per = 3 if p.psi_periodic else 4
    per_room = _gaps_per_stage(p)
    room = n * per + 2  # the first gap row
    lbg = np.empty(room + n * per_room)
    ubg = np.empty(lbg.size)
    for k in range(n):
        for r in range(per):
            lbg[k * per + r] = lo[rows[r]]
            ubg[k * per + r] = hi[rows[r]]
        i = room + k * per_room
        for _ in range(1, p.arc_pieces):  # the arc's points between the stage's ends
            lbg[i], ubg[i] = p.x_lo + p.arc_box_m, p.x_hi - p.arc_box_m
            lbg[i + 1], ubg[i + 1] = p.y_lo + p.arc_box_m, p.y_hi - p.arc_box_m
            i += 2
        for _ in range(p.arc_pieces):  # each chord (the segment without arc pieces)
            for o in range(p.obstacles.shape[0]):
                for _ in range(gap_rows(p.obstacles[o])):
                    lbg[i] = gap_bound(p.obstacles[o], p.clearance_m + p.arc_sag_m)
                    ubg[i] = np.inf
                    i += 1
    lbg[n * per] = ubg[n * per] = lbg[n * per + 1] = ubg[n * per + 1] = 0.0
    lbx = np.empty(2 * n)
    ubx = np.empty(2 * n)
    for k in range(n):
        lbx[2 * k], lbx[2 * k + 1] = p.theta_dot_lo, p.phi_dot_lo
        ubx[2 * k], ubx[2 * k + 1] = p.theta_dot_hi, p.phi_dot_hi
    return lbg, ubg, lbx, ubx


@numba.njit(cache=True, inline="always")
def _rows(p):
    return (0, 1, 3, 3) if p.psi_periodic else (0, 1, 2, 3)


@numba.njit(cache=True, nogil=True)
def evaluate(z, start, p):
    """J(z) and g(z) (module docstring)."""
    n = z.size // 2
    rows = _rows(p)
    per = 3 if p.psi_periodic else 4
    per_room = _gaps_per_stage(p)
    room = n * per + 2  # the first gap row
    g = np.empty(room + n * per_room)
    x, y, psi, phi = start[0], start[1], start[2], start[3]
    cost = 0.0
    for k in range(n):
        td, pd = z[2 * k], z[2 * k + 1]
        cost += p.dt_s * (td * td + p.phi_dot_weight * pd * pd)
        x0, y0, psi0, phi0 = x, y, psi, phi
        x, y, psi, phi = step(x, y, psi, phi, td, pd, p)
        s = (x, y, psi, phi)
        for r in range(per):
            g[k * per + r] = s[rows[r]]
        i = room + k * per_room
        if p.arc_pieces > 1:
            points = np.empty((p.arc_pieces + 1, 3))
            arc_points(x0, y0, psi0, phi0, td, pd, p, points)
            _arc_rows(p, points, g, i)
            continue
        for o in range(p.obstacles.shape[0]):
            for r in range(gap_rows(p.obstacles[o])):
                g[i] = segment_gap(p.obstacles[o], r, x0, y0, x, y)[0]
                i += 1
    g[n * per] = x - p.goal_x_m
    g[n * per + 1] = y - p.goal_y_m
    return cost, g


@numba.njit(cache=True, nogil=True)
def _stage_jacobian(x, y, w, p):
    """d step / d(psi, phi, theta_dot, phi_dot) at (x, y, w): 4 x 4 (``_euler_jacobian`` under
    Euler, the hold's forward derivatives ``held_tangent`` under the zero-order hold)."""
    if not p.zoh:
        return _euler_jacobian(w, p)
    jac = np.zeros((4, 4))
    jac[2, 0] = jac[3, 1] = 1.0
    held_tangent(x, y, w[0], w[1], w[2], w[3], p.dt_s, p.zoh_pieces, p.radius_m, jac)
    return jac


@numba.njit(cache=True, nogil=True)
def _stage_hessian(x, y, w, mu, jac, p):
    """d^2 (mu'step) / d(psi, phi, theta_dot, phi_dot)^2 at (x, y, w), 4 x 4: column j by a
    forward difference along w_j of the stage's Jacobian (``jac`` at w) weighted by ``mu``;
    ``_euler_hessian`` under Euler."""
    if not p.zoh:
        return _euler_hessian(w, mu, p)
    hess = np.empty((4, 4))
    for j in range(4):
        delta = SECOND_STEP * max(1.0, abs(w[j]))
        moved = w.copy()
        moved[j] += delta
        moved_jac = _stage_jacobian(x, y, moved, p)
        for i in range(4):
            value = 0.0
            for c in range(4):
                value += mu[c] * (moved_jac[c, i] - jac[c, i])
            hess[i, j] = value / delta
    return 0.5 * (hess + hess.T)


@numba.njit(cache=True, nogil=True)
def _euler_jacobian(w, p):
    """d step / d(psi, phi, theta_dot, phi_dot) of an Euler stage (eq. 10-11), by hand:
    x' = x + R(-td cos(phi) sin(psi) + pd cos(psi)), y' = y + R(td cos(phi) cos(psi)
    + pd sin(psi)), psi' = psi - dt td sin(phi), phi' = phi + dt pd, R = rho dt."""
    psi, phi, td, pd = w[0], w[1], w[2], w[3]
    r, dt = p.radius_m * p.dt_s, p.dt_s
    s_psi, c_psi, s_phi, c_phi = np.sin(psi), np.cos(psi), np.sin(phi), np.cos(phi)
    jac = np.zeros((4, 4))
    jac[0, 0] = -r * (td * c_phi * c_psi + pd * s_psi)
    jac[0, 1] = r * td * s_phi * s_psi
    jac[0, 2] = -r * c_phi * s_psi
    jac[0, 3] = r * c_psi
    jac[1, 0] = r * (pd * c_psi - td * c_phi * s_psi)
    jac[1, 1] = -r * td * s_phi * c_psi
    jac[1, 2] = r * c_phi * c_psi
    jac[1, 3] = r * s_psi
    jac[2, 0] = 1.0
    jac[2, 1] = -dt * td * c_phi
    jac[2, 2] = -dt * s_phi
    jac[3, 1] = 1.0
    jac[3, 3] = dt
    return jac


@numba.njit(cache=True, nogil=True)
def _euler_hessian(w, mu, p):
    """d^2 (mu'step) / d(psi, phi, theta_dot, phi_dot)^2 of an Euler stage (``_euler_jacobian``'s
    step), by hand: phi' is linear, and x', y', psi' are linear in each control."""
    psi, phi, td, pd = w[0], w[1], w[2], w[3]
    r, dt = p.radius_m * p.dt_s, p.dt_s
    s_psi, c_psi, s_phi, c_phi = np.sin(psi), np.cos(psi), np.sin(phi), np.cos(phi)
    mx, my, mp = r * mu[0], r * mu[1], dt * mu[2]
    hess = np.zeros((4, 4))
    hess[0, 0] = mx * (td * c_phi * s_psi - pd * c_psi) - my * (td * c_phi * c_psi + pd * s_psi)
    hess[0, 1] = td * s_phi * (mx * c_psi + my * s_psi)
    hess[0, 2] = -c_phi * (mx * c_psi + my * s_psi)
    hess[0, 3] = my * c_psi - mx * s_psi
    hess[1, 1] = td * c_phi * (mx * s_psi - my * c_psi) + mp * td * s_phi
    hess[1, 2] = s_phi * (mx * s_psi - my * c_psi) - mp * c_phi
    for i in range(4):
        for j in range(i):
            hess[i, j] = hess[j, i]
    return hess


@numba.njit(cache=True, nogil=True)
def _forward(z, start, p):
    """The forward pass at controls ``z`` from ``start``: J, its gradient, g, g's Jacobian, and
    for the Hessian the states, each stage's Jacobian and the states' sensitivities."""
    n = z.size // 2
    rows = _rows(p)
    per = 3 if p.psi_periodic else 4
    per_room = _gaps_per_stage(p)
    room = n * per + 2  # the first gap row
    m = room + n * per_room
    states = np.empty((n + 1, 4))
    states[0] = start[:4]
    sens = np.zeros((n + 1, 4, 2 * n))  # d s_k / d z
    jacobians = np.empty((n, 4, 4))
    arcs = np.empty((n if p.arc_pieces > 1 else 0, p.arc_pieces + 1, 3))
    arc_sens = np.zeros((arcs.shape[0], p.arc_pieces + 1, 2, 2 * n))  # d (x, y) / d z
    g = np.empty(m)
    jac = np.zeros((m, 2 * n))
    gradient = np.empty(2 * n)
    cost = 0.0
    for k in range(n):
        td, pd = z[2 * k], z[2 * k + 1]
        cost += p.dt_s * (td * td + p.phi_dot_weight * pd * pd)
        gradient[2 * k] = 2.0 * p.dt_s * td
        gradient[2 * k + 1] = 2.0 * p.dt_s * p.phi_dot_weight * pd
        s = states[k]
        w = np.array([s[2], s[3], td, pd])
        a = _stage_jacobian(s[0], s[1], w, p)
        jacobians[k] = a
        states[k + 1] = step(s[0], s[1], s[2], s[3], td, pd, p)
        for c in range(4):  # x and y carry over; every component moves with psi and phi
            for j in range(2 * k):  # (s_k depends on the controls before stage k only)
                carried = sens[k, c, j] if c < 2 else 0.0
                sens[k + 1, c, j] = carried + a[c, 0] * sens[k, 2, j] + a[c, 1] * sens[k, 3, j]
            sens[k + 1, c, 2 * k] = a[c, 2]
            sens[k + 1, c, 2 * k + 1] = a[c, 3]
        for r in range(per):
            g[k * per + r] = states[k + 1, rows[r]]
            jac[k * per + r] = sens[k + 1, rows[r]]
        i = room + k * per_room
        if p.arc_pieces > 1:
            _arc_sensitivities(p, s, td, pd, k, sens[k], arcs[k], arc_sens[k])
            _arc_rows(p, arcs[k], g, i)
            _arc_jacobian(p, arcs[k], arc_sens[k], jac, i, 2 * k + 2)
            continue
        for o in range(p.obstacles.shape[0]):
            for r in range(gap_rows(p.obstacles[o])):
                g[i], da_x, da_y, db_x, db_y = segment_gap(
                    p.obstacles[o], r, s[0], s[1], states[k + 1, 0], states[k + 1, 1]
                )
                _gap_jacobian_row(jac[i], da_x, da_y, db_x, db_y, sens[k], sens[k + 1], 2 * k + 2)
                i += 1
    g[n * per] = states[n, 0] - p.goal_x_m
    g[n * per + 1] = states[n, 1] - p.goal_y_m
    jac[n * per] = sens[n, 0]
    jac[n * per + 1] = sens[n, 1]
    return cost, gradient, g, jac, states, jacobians, sens, arc_sens


@numba.njit(cache=True, inline="always")
def _gaps_per_stage(p):
    """The room's rows per stage: with arc pieces the (x, y) of each of the arc's points
    between the stage's ends; then per chord (the segment, without arc pieces) each
    obstacle's ``gap_rows``."""
    return 2 * (p.arc_pieces - 1) + p.arc_pieces * _gaps_per_chord(p)


@numba.njit(cache=True, inline="always")
def _arc_rows(p, points, g, i):
    """g's rows of a stage's arc from row ``i`` (``solver.model.dynamics.arc_violation``'s
    constraints, one row each, so each is smooth): the (x, y) of its points between the ends, then
    per chord each obstacle's gaps."""
    m = p.arc_pieces
    for c in range(1, m):
        g[i], g[i + 1] = points[c, 0], points[c, 1]
        i += 2
    for c in range(m):
        a, b = points[c], points[c + 1]
        for o in range(p.obstacles.shape[0]):
            for r in range(gap_rows(p.obstacles[o])):
                g[i] = segment_gap(p.obstacles[o], r, a[0], a[1], b[0], b[1])[0]
                i += 1


@numba.njit(cache=True)
def _arc_sensitivities(p, s, td, pd, k, sens_k, points, out):
    """A stage's arc from state ``s`` (``solver.model.dynamics.arc_points``) into ``points``, and
    each point's d(x, y)/dz into ``out`` (m + 1, 2, 2n): the start's sensitivity ``sens_k`` moved
    along by the points' derivatives in (psi, phi, theta_dot, phi_dot) (``arc_tangents``)."""
    d_points = np.empty((points.shape[0], 2, 4))
    arc_tangents(s[0], s[1], s[2], s[3], td, pd, p, points, d_points)
    for i in range(points.shape[0]):
        for c in range(2):
            out[i, c] += sens_k[c]
            for j in range(2 * k):
                out[i, c, j] += d_points[i, c, 0] * sens_k[2, j] + d_points[i, c, 1] * sens_k[3, j]
            out[i, c, 2 * k] += d_points[i, c, 2]
            out[i, c, 2 * k + 1] += d_points[i, c, 3]


@numba.njit(cache=True)
def _arc_jacobian(p, points, sens, jac, i, columns):
    """g's Jacobian rows of a stage's arc from row ``i`` (``_arc_rows``), by the points'
    sensitivities ``sens``; nonzero in the first ``columns`` only (the stage's controls and
    those before)."""
    m = p.arc_pieces
    for c in range(1, m):
        jac[i, :columns] = sens[c, 0, :columns]
        jac[i + 1, :columns] = sens[c, 1, :columns]
        i += 2
    for c in range(m):
        a, b = points[c], points[c + 1]
        for o in range(p.obstacles.shape[0]):
            for r in range(gap_rows(p.obstacles[o])):
                _, da_x, da_y, db_x, db_y = segment_gap(p.obstacles[o], r, a[0], a[1], b[0], b[1])
                _gap_jacobian_row(jac[i], da_x, da_y, db_x, db_y, sens[c], sens[c + 1], columns)
                i += 1


@numba.njit(cache=True, inline="always")
def _gap_jacobian_row(row, da_x, da_y, db_x, db_y, sens_a, sens_b, columns):
    """A gap row's Jacobian ``row`` from its gradient in the segment's ends a and b and their
    sensitivities ``sens_a``, ``sens_b`` (x, y first): a loop over the first ``columns``, the
    rest zero, with no temporary arrays (a room has ~2,900 rows)."""
    for j in range(columns):
        row[j] = da_x * sens_a[0, j] + da_y * sens_a[1, j]
        row[j] += db_x * sens_b[0, j] + db_y * sens_b[1, j]


@numba.njit(cache=True, nogil=True)
def _add_gap_curvature(hessian, obstacle, row, lam, a, b, sens_a, sens_b):
    """hessian += P' (lam d^2 gap) P for the gap of the segment from a to b (positions first),
    P the 4 x 2n sensitivity of (a_x, a_y, b_x, b_y), d^2 gap by forward differences of its
    gradient (``SECOND_STEP``)."""
    ends = np.array([a[0], a[1], b[0], b[1]])
    _, g0, g1, g2, g3 = segment_gap(obstacle, row, ends[0], ends[1], ends[2], ends[3])
    base = np.array([g0, g1, g2, g3])
    curvature = np.empty((4, 4))
    for j in range(4):
        moved = ends.copy()
        delta = SECOND_STEP * max(1.0, abs(ends[j]))
        moved[j] += delta
        _, h0, h1, h2, h3 = segment_gap(obstacle, row, moved[0], moved[1], moved[2], moved[3])
        curvature[:, j] = (np.array([h0, h1, h2, h3]) - base) * (lam / delta)
    curvature = 0.5 * (curvature + curvature.T)
    sensitivity = np.empty((4, sens_a.shape[1]))
    sensitivity[0] = sens_a[0]
    sensitivity[1] = sens_a[1]
    sensitivity[2] = sens_b[0]
    sensitivity[3] = sens_b[1]
    hessian += matmul(sensitivity.T, matmul(curvature, sensitivity))


@numba.njit(cache=True, inline="always")
def _gaps_per_chord(p):
    """The obstacles' gap rows of one chord (or segment)."""
    rows = 0
    for o in range(p.obstacles.shape[0]):
        rows += gap_rows(p.obstacles[o])
    return rows


@numba.njit(cache=True, nogil=True)
def _chord_adjoint(p, a, b, lam_g, i, sens_a, sens_b, hessian, curvature):
    """The gradients in the ends a and b of the chord a-b's gap rows (from row ``i``) weighted
    by their multipliers, and with ``curvature`` their own curvature added to ``hessian``
    (``_add_gap_curvature``, the ends' sensitivities ``sens_a``, ``sens_b``)."""
    at_a, at_b = np.zeros(2), np.zeros(2)
    for o in range(p.obstacles.shape[0]):
        for r in range(gap_rows(p.obstacles[o])):
            lam = lam_g[i]
            i += 1
            if lam == 0.0:
                continue
            _, da_x, da_y, db_x, db_y = segment_gap(p.obstacles[o], r, a[0], a[1], b[0], b[1])
            at_a[0] += lam * da_x
            at_a[1] += lam * da_y
            at_b[0] += lam * db_x
            at_b[1] += lam * db_y
            if curvature:
                _add_gap_curvature(hessian, p.obstacles[o], r, lam, a, b, sens_a, sens_b)
    return at_a, at_b


@numba.njit(cache=True)
def _arc_adjoint(p, s, td, pd, lam_g, i, sens, hessian):
    """What a stage's arc rows (from row ``i``, ``_arc_rows``) at their multipliers add to the
    Lagrangian's derivatives through the arc's points P_c(s, w), w = (psi, phi, theta_dot,
    phi_dot) of the stage: their weight on the stage's start s (``mu``'s four components)
    and the Hessian in w of sum_c omega_c'P_c with omega_c the rows' weighted gradients at the
    points (forward differences of ``arc_tangents``, as ``_stage_hessian``); the gaps' own
    curvature is added to ``hessian`` (``_add_gap_curvature``, the points' sensitivities
    ``sens``)."""
    m = p.arc_pieces
    points = np.empty((m + 1, 3))
    arc_points(s[0], s[1], s[2], s[3], td, pd, p, points)
    omega = np.zeros((m + 1, 2))
    for c in range(1, m):
        omega[c, 0] += lam_g[i]
        omega[c, 1] += lam_g[i + 1]
        i += 2
    curvature = m > 0  # always: a comparison, as ``derivatives`` passes (a literal True would
    # compile ``_chord_adjoint`` a second time)
    for c in range(m):
        at_a, at_b = _chord_adjoint(
            p, points[c], points[c + 1], lam_g, i, sens[c], sens[c + 1], hessian, curvature
        )
        omega[c] += at_a
        omega[c + 1] += at_b
        i += _gaps_per_chord(p)
    weights = np.zeros(4)
    block = np.zeros((4, 4))
    if not np.any(omega != 0.0):
        return weights, block
    w = np.array([s[2], s[3], td, pd])
    gradient = _weighted_point_gradient(p, s, w, omega)
    weights[0], weights[1] = np.sum(omega[:, 0]), np.sum(omega[:, 1])
    weights[2], weights[3] = gradient[0], gradient[1]
    for j in range(4):
        delta = SECOND_STEP * max(1.0, abs(w[j]))
        moved = w.copy()
        moved[j] += delta
        block[:, j] = (_weighted_point_gradient(p, s, moved, omega) - gradient) / delta
    return weights, 0.5 * (block + block.T)


@numba.njit(cache=True)
def _weighted_point_gradient(p, s, w, omega):
    """d/dw of sum_c omega_c'P_c (``_arc_adjoint``) at w (``arc_tangents``)."""
    points = np.empty((p.arc_pieces + 1, 3))
    d_points = np.empty((p.arc_pieces + 1, 2, 4))
    arc_tangents(s[0], s[1], w[0], w[1], w[2], w[3], p, points, d_points)
    out = np.zeros(4)
    for c in range(points.shape[0]):
        for j in range(4):
            out[j] += omega[c, 0] * d_points[c, 0, j] + omega[c, 1] * d_points[c, 1, j]
    return out


@numba.njit(cache=True, nogil=True)
def constraints(z, start, p):
    """g(z) and g's Jacobian, without the Hessian (the feasibility restoration's need)."""
    _, _, g, jac, _, _, _, _ = _forward(z, start, p)
    return g, jac


@numba.njit(cache=True, nogil=True)
def derivatives(z, start, lam_g, p):
    """At controls ``z`` from ``start``, with multipliers ``lam_g`` on g: J, its gradient, g,
    g's Jacobian (rows of g by z) and the Hessian of J + lam_g'g (module docstring)."""
    n = z.size // 2
    rows = _rows(p)
    per = 3 if p.psi_periodic else 4
    per_room = _gaps_per_stage(p)
    room = n * per + 2  # the first gap row
    cost, gradient, g, jac, states, jacobians, sens, arc_sens = _forward(z, start, p)
    hessian = np.zeros((2 * n, 2 * n))
    for k in range(n):
        hessian[2 * k, 2 * k] = 2.0 * p.dt_s
        hessian[2 * k + 1, 2 * k + 1] = 2.0 * p.dt_s * p.phi_dot_weight
    arc_weights = np.zeros((n, 4))
    arc_blocks = np.zeros((n, 4, 4))
    for k in range(n if p.arc_pieces > 1 else 0):
        arc_weights[k], arc_blocks[k] = _arc_adjoint(
            p, states[k], z[2 * k], z[2 * k + 1], lam_g, room + k * per_room, arc_sens[k], hessian
        )
    mu = np.zeros(4)  # the Lagrangian's weight on s_{k+1}, from the last stage back
    for k in range(n - 1, -1, -1):
        if k < n - 1:  # carried back through stage k+1: mu <- A_{k+1}' mu
            a = jacobians[k + 1]
            back = np.array([mu[0], mu[1], 0.0, 0.0])
            for c in range(4):
                back[2] += a[c, 0] * mu[c]
                back[3] += a[c, 1] * mu[c]
            mu = back
        for r in range(per):
            mu[rows[r]] += lam_g[k * per + r]
        if k == n - 1:
            mu[0] += lam_g[n * per]
            mu[1] += lam_g[n * per + 1]
        if p.arc_pieces > 1 and k + 1 < n:  # the arcs' rows (``_arc_adjoint``)
            mu += arc_weights[k + 1]
        for j in (k, k + 1):  # the gaps of the segments that s_{k+1} ends and starts
            if j == n or p.arc_pieces > 1:
                continue
            at_a, at_b = _chord_adjoint(
                p, states[j], states[j + 1], lam_g, room + j * per_room, sens[j], sens[j + 1],
                hessian, j == k,
            )  # fmt: skip
            mu[:2] += at_b if j == k else at_a
        s = states[k]
        w = np.array([s[2], s[3], z[2 * k], z[2 * k + 1]])
        block = _stage_hessian(s[0], s[1], w, mu, jacobians[k], p)
        if p.arc_pieces > 1:
            block += arc_blocks[k]
        columns = 2 * k + 2  # w_k depends on the controls up to stage k's only
        sensitivity = np.zeros((4, columns))  # d w_k / d z
        sensitivity[0] = sens[k, 2, :columns]
        sensitivity[1] = sens[k, 3, :columns]
        sensitivity[2, 2 * k] = 1.0
        sensitivity[3, 2 * k + 1] = 1.0
        hessian[:columns, :columns] += matmul(sensitivity.T, matmul(block, sensitivity))
    return cost, gradient, g, jac, hessian
