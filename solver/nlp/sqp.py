"""The polish's solver, compiled: an SQP on the single-shooting program of ``solver.nlp.shooting``
(docs/algorithm.md, "Polish"), one numba call per polish that releases the GIL.

``optimise`` runs the SQP (``_sqp``) from a plan's controls; where a step's QP is inconsistent
(far from feasible) it restores feasibility (``_restored``) and runs it again from there. The
elastic SQP (each QP's violated rows relaxed by priced slacks) is a mode of its own: a search
for any feasible plan.

Each iterate's QP has the Lagrangian's exact Hessian, made positive definite where it is not
(``_step``), the linearised constraints and the control bounds (``solver.nlp.qp``); the step is cut
back (halving) until the l1 merit f + mu*|violation|_1 falls below the highest of its last
MERIT_MEMORY iterates' (at today's mu) by the Armijo margin, mu above 1.1 times the largest
multiplier (an exact penalty) and, in the plain SQP, lowered halfway to that each iteration
(Powell's rule).
"""

from __future__ import annotations

import numba
import numpy as np

from solver.nlp.linalg import cholesky, dot, gram, matmul, matvec, symmetric_eigen
from solver.nlp.qp import SOLVED, solve_qp
from solver.nlp.shooting import constraints, derivatives, evaluate

# The tolerance on the KKT conditions (stationarity relative to the gradient) and on the
# constraints (m, rad); the iteration limit per stage of the plan, unless the caller sets
# another (from a table's plan it converges in ~3-6 iterations over 10 stages, ~11 over a
# room's 20, between obstacles; the strategy gives its first polish more); the
# shortest step of the line search; the merit values its non-monotone test recalls.
TOLERANCE = 1e-9
ITERATIONS_PER_STAGE = 3
MIN_STEP = 1e-6
MERIT_MEMORY = 4
ARMIJO = 1e-4
# The elastic SQP: the slacks' first price, and the relative decrease of the violation below
# which a step is taken as none (a point of least violation).
ELASTIC_PENALTY = 100.0
STATIONARY = 1e-2
# The feasibility restoration (``_restored``): its iteration limit, its proximity weight and
# the least relative decrease of the violation per step before it gives up.
RESTORATION_ITERATIONS = 30
PROXIMITY = 1e-3
RESTORATION_PROGRESS = 1e-2
# A QP's Hessian made positive definite (``_step``): the largest augmentation tried (relative
# to its scale); the fraction of its largest eigenvalue below which eigenvalues are raised to
# it; constraints within NEAR of a bound count as active there.
AUGMENTATION_LIMIT = 1e6
CURVATURE = 1e-4
NEAR = 1e-8
# An iterate within JOIN_RADIUS (each control, rad/s) of a ``known`` optimum stops: it would
# end there (docs/algorithm.md, "The polish strategy": how rarely it would not).
JOIN_RADIUS = 1e-2

# How ``optimise`` solves: the SQP (restored where a QP fails), or the elastic SQP alone.
PLAIN, ELASTIC = range(2)
CONVERGED, QP_FAILED, LINE_SEARCH_FAILED, ITERATION_LIMIT, LEAST_VIOLATION, JOINED = range(6)
STATUS = (
    "converged",
    "the QP failed",
    "the line search failed",
    "the iteration limit was reached",
    "a least violation: no step reduces it",
    "it joined a known optimum",
)


@numba.njit(cache=True, nogil=True)
def _excess(g, lbg, ubg):
    """Each constraint's excess over its bounds (0 within them)."""
    out = np.zeros(g.size)
    for i in range(g.size):
        out[i] = max(lbg[i] - g[i], 0.0) + max(g[i] - ubg[i], 0.0)
    return out


@numba.njit(cache=True, nogil=True)
def _clip(z, lo, hi):
    out = np.empty(z.size)
    for i in range(z.size):
        out[i] = min(max(z[i], lo[i]), hi[i])
    return out


@numba.njit(cache=True, nogil=True)
def _qp(h, q, a, z, g, limits, penalty, elastic):
    """The step's QP, ``h`` positive definite: min 1/2 d'hd + q'd, lbx - z <= d <= ubx - z,
    lbg - g <= a d <= ubg - g (``limits`` = (lbg, ubg, lbx, ubx)); ``elastic``: relaxed
    (``_elastic_qp``), else as it is (``_plain_qp``).

    Whether it was solved; the step; the multipliers of the constraints and of the bounds (at
    the solution h d + q + a'lam_g + lam_x = 0); the slacks' sum (the l1 violation left to first
    order, 0 unless elastic); the largest multiplier of a row without slack (the least exact
    penalty)."""
    if elastic:
        return _elastic_qp(h, q, a, z, g, limits, penalty)
    return _plain_qp(h, q, a, z, g, limits)


@numba.njit(cache=True, nogil=True)
def _plain_qp(h, q, a, z, g, limits):
    """``_qp`` as it is."""
    lbg, ubg, lbx, ubx = limits
    n, m = z.size, g.size
    d, lam_g, lam_x, status = solve_qp(h, q, a, lbg - g, ubg - g, lbx - z, ubx - z)
    if status != SOLVED:
        return False, d, np.zeros(m), np.zeros(n), 0.0, 0.0
    return True, d, lam_g, lam_x, 0.0, np.max(np.abs(lam_g)) if m else 0.0


@numba.njit(cache=True, nogil=True)
def _elastic_qp(h, q, a, z, g, limits, penalty):
    """``_qp`` relaxed: the rows violated at z and the equalities relaxed by a slack each,
    s_i >= 0 priced at ``penalty`` (a_i d + s_i >= lbg_i - g_i, a_i d - s_i <= ubg_i - g_i; the
    other rows hold at d = 0): feasible from any point, its step a descent direction of the l1
    merit."""
    lbg, ubg, lbx, ubx = limits
    n, m = z.size, g.size
    slack_of = np.full(m, -1)  # each soft row's slack column; its upper side a row of its own
    k = 0
    for i in range(m):
        if lbg[i] == ubg[i] or g[i] < lbg[i] or g[i] > ubg[i]:
            slack_of[i] = n + k
            k += 1
    width = n + k
    hk = np.zeros((width, width))
    hk[:n, :n] = h
    qk = np.empty(width)
    qk[:n] = q
    curvature = CURVATURE * max(np.max(np.abs(np.diag(h))), 1.0)
    for j in range(n, width):
        hk[j, j] = curvature
        qk[j] = penalty
    ak = np.zeros((m + k, width))
    lower, upper = lbg - g, ubg - g
    lower_k, upper_k = np.empty(m + k), np.empty(m + k)
    for i in range(m):
        ak[i, :n] = a[i]
        lower_k[i], upper_k[i] = lower[i], upper[i]
        c = slack_of[i]
        if c >= 0:  # a_i d + s_i >= lower_i here, a_i d - s_i <= upper_i in row m + (c - n)
            ak[i, c] = 1.0
            upper_k[i] = np.inf
            ak[m + c - n, :n] = a[i]
            ak[m + c - n, c] = -1.0
            lower_k[m + c - n], upper_k[m + c - n] = -np.inf, upper[i]
    lo, hi = np.zeros(width), np.full(width, np.inf)
    lo[:n], hi[:n] = lbx - z, ubx - z
    d, lam, mu, status = solve_qp(hk, qk, ak, lower_k, upper_k, lo, hi)
    lam_g = np.zeros(m)
    if status != SOLVED:
        return False, d[:n].copy(), lam_g, np.zeros(n), 0.0, 0.0
    price, slack = 0.0, 0.0
    for i in range(m):
        c = slack_of[i]
        lam_g[i] = lam[i] + (lam[m + c - n] if c >= 0 else 0.0)
        if c >= 0:
            slack += d[c]
        if c < 0 or d[c] <= 0.0:  # a row whose slack is used is priced at the penalty
            price = max(price, abs(lam_g[i]))
    return True, d[:n].copy(), lam_g, mu[:n].copy(), slack, price


@numba.njit(cache=True, nogil=True)
def _augmentation(h, active):
    """The least rho of the ladder scale*10^k (k = -2, ..., log10 AUGMENTATION_LIMIT) for
    which h + rho*active'active is positive definite; -1 if none is."""
    scale = max(np.max(np.abs(np.diag(h))), 1.0)
    outer = gram(active)
    rho = 1e-2 * scale
    while rho <= AUGMENTATION_LIMIT * scale:
        if cholesky(h + rho * outer)[1]:
            return rho
        rho *= 10.0
    return -1.0


@numba.njit(cache=True, nogil=True)
def _active_normals(a, rows, bound):
    """The normals of the rows and bounds taken as active, as rows."""
    n = a.shape[1]
    out = np.zeros((np.sum(rows) + np.sum(bound), n))
    r = 0
    for i in range(a.shape[0]):
        if rows[i]:
            out[r] = a[i]
            r += 1
    for j in range(n):
        if bound[j]:
            out[r, j] = 1.0
            r += 1
    return out


@numba.njit(cache=True, nogil=True)
def _step(h, q, a, z, g, guess_rows, guess_bound, limits, penalty, elastic):
    """The step's QP (``_qp``) with the Lagrangian's Hessian ``h`` made positive definite
    where it is not. First by adding rho*A'A over a set S of constraints taken as active
    (equalities, those on or past a bound, and the rows and bounds active in the last step's
    QP, ``guess_*``), rho the least of a ladder that makes it so: where S is active the QP is
    unchanged, so near a solution that meets the second-order conditions the step is still
    Newton's. Members of S its solution leaves inactive are dropped and it is solved again
    (twice at most); the multipliers are corrected back to ``h``'s. Where no rho up to
    AUGMENTATION_LIMIT does, the QP is solved with ``h``'s eigenvalues below CURVATURE of the
    largest raised to it (not flipped: along negative curvature the step is then long and the
    line search cuts it, where a flipped one crept, taking more iterations),
    the constraints active there join S, and the augmentation is tried again; else the raised
    step it is."""
    if cholesky(h)[1]:
        return _qp(h, q, a, z, g, limits, penalty, elastic)
    lbg, ubg, lbx, ubx = limits
    equal = lbg == ubg
    rows = equal | guess_rows | (g <= lbg + NEAR) | (g >= ubg - NEAR)
    bound = guess_bound | (z <= lbx + NEAR) | (z >= ubx - NEAR)
    raised = (False, z, g, z, 0.0, 0.0)
    for attempt in range(3):
        active = _active_normals(a, rows, bound)
        rho = _augmentation(h, active)
        if rho < 0.0:
            if raised[0]:
                return raised
            eigenvalues, vectors = symmetric_eigen(h)
            floor = CURVATURE * max(np.max(np.abs(eigenvalues)), 1.0)
            modified = matmul(vectors * np.maximum(eigenvalues, floor), vectors.T)
            raised = _qp(modified, q, a, z, g, limits, penalty, elastic)
            if not raised[0]:
                return raised
            rows = rows | (raised[2] != 0.0)
            bound = bound | (raised[3] != 0.0)
            continue
        found = _qp(h + rho * gram(active), q, a, z, g, limits, penalty, elastic)
        solved, d, lam_g, lam_x, slack, price = found
        if not solved:
            return found
        kept_rows = rows & ((lam_g != 0.0) | equal)
        kept_bound = bound & (lam_x != 0.0)
        if attempt < 2 and (np.any(kept_rows != rows) or np.any(kept_bound != bound)):
            rows, bound = kept_rows, kept_bound
            continue
        for i in range(a.shape[0]):
            if kept_rows[i]:
                lam_g[i] += rho * dot(a[i], d)
        for j in range(z.size):
            if kept_bound[j]:
                lam_x[j] += rho * d[j]
        return True, d, lam_g, lam_x, slack, price
    return raised


@numba.njit(cache=True, nogil=True)
def _sqp(z0, start, p, limits, elastic, known, iterations_per_stage):
    """The SQP (module docstring) from controls ``z0``: the controls it ended at, their cost,
    the status, the iterations, the KKT residual and the largest constraint violation.
    ``elastic``: the QPs' violated rows relaxed (``_qp``), priced from ELASTIC_PENALTY; it
    stops at a point of least violation (no step reduces it by STATIONARY of it). It
    stops too within JOIN_RADIUS of the ``known`` controls (none where empty): JOINED; and
    after ``iterations_per_stage`` iterations per stage of the plan: ITERATION_LIMIT."""
    lbg, ubg, lbx, ubx = limits
    z = _clip(z0, lbx, ubx)
    m = lbg.size
    lam_g, lam_x = np.zeros(m), np.zeros(z.size)
    guess_rows, guess_bound = np.zeros(m, np.bool_), np.zeros(z.size, np.bool_)
    penalty = ELASTIC_PENALTY if elastic else 1.0
    recalled_cost = np.full(MERIT_MEMORY, -np.inf)  # the last iterates' costs and violations
    recalled_violation = np.zeros(MERIT_MEMORY)
    f, gradient, g, jacobian, hessian = derivatives(z, start, lam_g, p)
    kkt, violation = np.inf, np.inf
    limit = iterations_per_stage * (z0.size // 2)
    for iteration in range(limit + 1):
        excess = _excess(g, lbg, ubg)
        violation = np.max(excess)
        total = np.sum(excess)
        stationarity = gradient + matvec(jacobian.T, lam_g) + lam_x
        kkt = np.max(np.abs(stationarity)) / (1.0 + np.max(np.abs(gradient)))
        if violation <= TOLERANCE and kkt <= TOLERANCE:
            return z, f, CONVERGED, iteration, kkt, violation
        if known.size and np.max(np.abs(z - known)) < JOIN_RADIUS:
            return z, f, JOINED, iteration, kkt, violation
        if iteration == limit:
            break
        solved, d, qp_lam_g, qp_lam_x, slack, price = _step(
            hessian, gradient, jacobian, z, g, guess_rows, guess_bound, limits, penalty, elastic
        )
        if not solved:
            return z, f, QP_FAILED, iteration, kkt, violation
        guess_rows, guess_bound = qp_lam_g != 0.0, qp_lam_x != 0.0
        if elastic and slack >= (1.0 - STATIONARY) * total > 0.0:
            return z, f, LEAST_VIOLATION, iteration, kkt, violation
        # the penalty follows the multipliers down as well as up (halfway, Powell's rule; the
        # elastic SQP's only up): one that early, far from feasible, multipliers raised would
        # make the line search cut every later step for a violation of 1e-6
        penalty = max(1.1 * price, 0.5 * (penalty + 1.1 * price) if not elastic else penalty)
        recalled_cost[iteration % MERIT_MEMORY] = f
        recalled_violation[iteration % MERIT_MEMORY] = total
        reference = np.max(recalled_cost + penalty * recalled_violation)
        # the merit's first-order change along d: the linearised constraints hold at d, less
        # the slacks (elastic)
        slope = min(dot(gradient, d) - penalty * (total - slack), 0.0)
        t = 1.0
        while True:
            trial = _clip(z + t * d, lbx, ubx)
            f_trial, g_trial = evaluate(trial, start, p)
            merit = f_trial + penalty * np.sum(_excess(g_trial, lbg, ubg))
            if merit <= reference + ARMIJO * t * slope:
                break
            t *= 0.5
            if t < MIN_STEP:
                return z, f, LINE_SEARCH_FAILED, iteration, kkt, violation
        z = trial
        lam_g = lam_g + t * (qp_lam_g - lam_g)
        lam_x = lam_x + t * (qp_lam_x - lam_x)
        f, gradient, g, jacobian, hessian = derivatives(z, start, lam_g, p)
    return z, f, ITERATION_LIMIT, limit, kkt, violation


@numba.njit(cache=True, nogil=True)
def _restored(z0, start, p, limits):
    """Controls near ``z0`` at which every constraint holds (within TOLERANCE), and whether
    they were found: Gauss-Newton steps on the violated constraints' distances to their bounds
    (their squares summed, plus a proximity term), the satisfied ones kept satisfied to first
    order and the controls in bounds, each step halved until the l1 violation falls; it gives
    up where a step reduces it by less than RESTORATION_PROGRESS."""
    lbg, ubg, lbx, ubx = limits
    z = _clip(z0, lbx, ubx)
    m, n = lbg.size, z.size
    g = evaluate(z, start, p)[1]
    for _ in range(RESTORATION_ITERATIONS):
        excess = _excess(g, lbg, ubg)
        if np.max(excess) <= TOLERANCE:
            return z, True
        jacobian = constraints(z, start, p)[1]
        violated = excess > 0.0
        count = np.sum(violated)
        a = np.empty((count, n))
        distance = np.empty(count)
        kept = np.empty((m - count, n))
        kept_g = np.empty(m - count)
        kept_lbg = np.empty(m - count)
        kept_ubg = np.empty(m - count)
        v, s = 0, 0
        for i in range(m):
            if violated[i]:
                a[v] = jacobian[i]
                distance[v] = g[i] - (lbg[i] if g[i] < lbg[i] else ubg[i])
                v += 1
            else:
                kept[s] = jacobian[i]
                kept_g[s], kept_lbg[s], kept_ubg[s] = g[i], lbg[i], ubg[i]
                s += 1
        h = gram(a) + PROXIMITY * np.eye(n)
        found = _plain_qp(h, matvec(a.T, distance), kept, z, kept_g, (kept_lbg, kept_ubg, lbx, ubx))
        if not found[0]:
            return z, False
        d, t, total = found[1], 1.0, np.sum(excess)
        while True:
            trial = _clip(z + t * d, lbx, ubx)
            g_trial = evaluate(trial, start, p)[1]
            if np.sum(_excess(g_trial, lbg, ubg)) <= (1.0 - ARMIJO * t) * total:
                break
            t *= 0.5
            if t < MIN_STEP:
                return z, False
        if np.sum(_excess(g_trial, lbg, ubg)) > (1.0 - RESTORATION_PROGRESS) * total:
            return trial, False  # stalled: a local least violation
        z, g = trial, g_trial
    return z, False


@numba.njit(cache=True, nogil=True)
def optimise(z0, start, p, limits, elastic, known, restore, iterations_per_stage):
    """The polish from controls ``z0`` (module docstring): the SQP and, where a QP fails, the
    SQP again from a restored feasible point (unless ``restore`` is False); ``elastic``
    ELASTIC: the elastic SQP alone, to a point of least violation. Each stops where it joins
    the ``known`` optimum's controls (``_sqp``; none where empty) or after
    ``iterations_per_stage`` iterations per stage. The controls, cost, status,
    iterations, KKT residual and violation of the last one run."""
    # the SQP's ``elastic`` flag a comparison, never a literal True or False: numba compiles a
    # function once per literal it is called with, and the SQP is the largest code here
    only = elastic == ELASTIC
    result = _sqp(z0, start, p, limits, only, known, iterations_per_stage)
    if only or result[2] != QP_FAILED or not restore:
        return result
    restored, found = _restored(z0, start, p, limits)
    return _sqp(restored, start, p, limits, only, known, iterations_per_stage) if found else result
