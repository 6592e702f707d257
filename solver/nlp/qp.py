"""A small dense strictly convex QP, by Goldfarb and Idnani's dual active-set method
(Math. Programming 27, 1983): the polish's step (``solver.nlp.sqp``), its linear algebra by
``solver.nlp.linalg``.

    minimise    1/2 d'Hd + q'd
    subject to  lower_i <= a_i'd <= upper_i   (an equality where lower_i = upper_i; +-inf: none)
                lo_j <= d_j <= hi_j

The method starts at the unconstrained minimum and adds the most violated constraint (a row's
side or a bound) at a time, dropping those whose multiplier would turn negative: it needs no
feasible point to start from, and every iterate is dual feasible. H is factorised once
(Cholesky); the QR factors of the active normals in its metric are updated at each change: a
Gram-Schmidt column where a constraint joins, Givens rotations where one leaves (an elastic
QP's solution is a vertex of some 40 active constraints, reached after ~30 of them left on the
way). A row's two sides share one product a_i'd per pass, over its leading nonzeros only (the
shooting Jacobian's row of stage k has none past stage k's controls), a bound costs one
comparison, and a normal is taken to H's metric only when it first joins. The rows are
scanned in two tiers: those within FAR of a side at d = 0 (in units of d along their normal)
each pass, the rest only where no near row or bound is violated, each one found violated then
joining the near tier; the solution is the same, as the QP ends only where no row at all is
violated (of a room's ~2,900 clearance and box rows a step meets a few).
"""

from __future__ import annotations

import numba
import numpy as np

from solver.nlp.linalg import cholesky, dot, lower_solve, lower_transposed_solve

SOLVED, INFEASIBLE, NOT_CONVEX, STEP_LIMIT = 0, 1, 2, 3
# a constraint within this (in units of its normal's length) of its bound holds; a direction
# this short (relative) is none: the new normal depends on the active ones
FEASIBILITY = 1e-12
DEPENDENT = 1e-12
# a row whose sides are both farther than this from d = 0 (along its normal, in d's units) is
# scanned only where every nearer constraint holds (its value: docs/benchmarks.md, "Polish
# solver")
FAR = 1e-3


@numba.njit(cache=True, nogil=True)
def _orthogonal_part(basis, count, w, before, r, c):
    """``w`` (``before``: its squared length) less its projection on the first ``count``
    orthonormal rows of ``basis``, into ``r``, and the projection's coefficients, into ``c``
    (Gram-Schmidt; a second pass where the first cancelled more than half of ``w``'s length,
    "twice is enough"). In place: it runs at every step of the QP's inner loop."""
    n = w.size
    for i in range(n):
        r[i] = w[i]
    for j in range(count):
        c[j] = 0.0
    for _ in range(2):
        for j in range(count):
            cj = 0.0
            for i in range(n):
                cj += basis[j, i] * r[i]
            c[j] += cj
            for i in range(n):
                r[i] -= cj * basis[j, i]
        after = dot(r, r)
        if after > 0.25 * before:
            break
        before = after


@numba.njit(cache=True, nogil=True)
def _dropped(basis, upper, count, k):
    """The QR factors (``basis`` rows, ``upper``) of the first ``count`` active normals
    rewritten for them less the k-th: ``upper``'s columns after k move left, and Givens
    rotations of rows k.., of ``upper`` and ``basis`` alike, clear its subdiagonal."""
    n = basis.shape[1]
    for j in range(k, count - 1):
        for i in range(j + 2):
            upper[i, j] = upper[i, j + 1]
    for i in range(count):
        upper[i, count - 1] = 0.0
    for i in range(k, count - 1):
        a, b = upper[i, i], upper[i + 1, i]
        r = np.hypot(a, b)
        c, s = a / r, b / r
        for j in range(i, count - 1):
            top, bottom = upper[i, j], upper[i + 1, j]
            upper[i, j], upper[i + 1, j] = c * top + s * bottom, c * bottom - s * top
        for j in range(n):
            top, bottom = basis[i, j], basis[i + 1, j]
            basis[i, j], basis[i + 1, j] = c * top + s * bottom, c * bottom - s * top
        upper[i + 1, i] = 0.0


@numba.njit(cache=True, nogil=True)
def _row_dot(a, i, extent, d):
    """a_i'd over row i's leading ``extent[i]`` columns (the rest are zeros)."""
    total = 0.0
    for j in range(extent[i]):
        total += a[i, j] * d[j]
    return total


@numba.njit(cache=True, nogil=True)
def solve_qp(h, q, a, lower, upper, lo, hi, far=FAR):
    """The QP of the module docstring (``a`` m x n, its rows the a_i): the minimiser, the rows'
    and the bounds' multipliers ``lam`` and ``mu`` (at the solution H d + q + a'lam + mu = 0:
    positive where an upper side holds, negative where a lower side does) and the status
    (``SOLVED``, ``INFEASIBLE``, ``NOT_CONVEX``: H not positive definite, ``STEP_LIMIT``).
    ``far``: the near tier's reach (module docstring; inf: every row scanned each pass)."""
    n, m = q.size, lower.size
    lam, mu = np.zeros(m), np.zeros(n)
    factor, convex = cholesky(h)
    if not convex:
        return np.zeros(n), lam, mu, NOT_CONVEX
    d = np.empty(n)
    lower_transposed_solve(factor, -lower_solve(factor, q), d)
    extent = np.zeros(m, np.int64)
    length = np.empty(m)
    equalities = np.empty(m, np.int64)
    near = np.empty(m, np.int64)  # the inequality rows scanned each pass ...
    distant = np.empty(m, np.int64)  # ... and those scanned only where all of those hold
    e = near_count = distant_count = 0
    for i in range(m):
        total = 0.0
        for j in range(n):
            value = a[i, j]
            if value != 0.0:
                extent[i] = j + 1
                total += value * value
        length[i] = max(np.sqrt(total), 1e-300)
        if lower[i] == upper[i]:
            equalities[e] = i
            e += 1
        elif lower[i] > -far * length[i] or upper[i] < far * length[i]:
            near[near_count] = i
            near_count += 1
        else:
            distant[distant_count] = i
            distant_count += 1
    # constraint c < m is row c, c >= m the bound on d_(c-m); its normal +-a_c (+-e_j), the sign
    # +1 on a lower side; factor^-1 of its unsigned normal, made when it first joins
    scaled = np.empty((m + n, n))
    is_scaled = np.zeros(m + n, np.bool_)
    active = np.empty(n + 1, np.int64)
    side = np.empty(n + 1)
    multiplier = np.zeros(n + 1)
    basis = np.zeros((n + 1, n))
    upper_r = np.zeros((n + 1, n + 1))
    count = placed = 0
    is_active = np.zeros(m + n, np.bool_)
    w, residual, direction = np.empty(n), np.empty(n), np.empty(n)  # the inner loop's work
    c, rate = np.empty(n + 1), np.empty(n + 1)
    for _ in range(10 * (3 * n + 2 * m)):
        p, sign = -1, 1.0  # the next constraint: an equality not yet active, else the most violated
        if placed < e:
            p = equalities[placed]
            placed += 1
            if _row_dot(a, p, extent, d) > lower[p]:
                sign = -1.0
        else:
            worst = -FEASIBILITY
            for r in range(near_count):
                i = near[r]
                if is_active[i]:
                    continue
                value = _row_dot(a, i, extent, d)
                s = (value - lower[i]) / length[i]
                if s < worst:
                    worst, p, sign = s, i, 1.0
                s = (upper[i] - value) / length[i]
                if s < worst:
                    worst, p, sign = s, i, -1.0
            for j in range(n):
                if is_active[m + j]:
                    continue
                if d[j] - lo[j] < worst:
                    worst, p, sign = d[j] - lo[j], m + j, 1.0
                if hi[j] - d[j] < worst:
                    worst, p, sign = hi[j] - d[j], m + j, -1.0
            if p < 0:  # every near constraint holds: the far rows, each violated one made near
                kept = 0
                for r in range(distant_count):
                    i = distant[r]
                    value = _row_dot(a, i, extent, d)
                    below = (value - lower[i]) / length[i]
                    above = (upper[i] - value) / length[i]
                    if min(below, above) < -FEASIBILITY:
                        near[near_count] = i
                        near_count += 1
                        if below < worst:
                            worst, p, sign = below, i, 1.0
                        if above < worst:
                            worst, p, sign = above, i, -1.0
                    else:
                        distant[kept] = i
                        kept += 1
                distant_count = kept
        if p < 0:
            for j in range(count):
                if active[j] < m:
                    lam[active[j]] = -side[j] * multiplier[j]
                else:
                    mu[active[j] - m] = -side[j] * multiplier[j]
            return d, lam, mu, SOLVED
        if not is_scaled[p]:
            if p < m:
                scaled[p] = lower_solve(factor, a[p])
            else:
                unit = np.zeros(n)
                unit[p - m] = 1.0
                scaled[p] = lower_solve(factor, unit)
            is_scaled[p] = True
        for i in range(n):
            w[i] = sign * scaled[p, i]
        w_length = dot(w, w)
        entering = 0.0
        while True:  # steps toward p's bound, dropping constraints on the way
            _orthogonal_part(basis, count, w, w_length, residual, c)
            for i in range(count):  # the active multipliers' rate: upper_r^-1 c
                rate[i] = c[i]
            for i in range(count - 1, -1, -1):
                total = c[i]
                for k in range(i + 1, count):
                    total -= upper_r[i, k] * rate[k]
                rate[i] = total / upper_r[i, i]
            full = np.inf
            z_dot = dot(residual, residual)  # z'n_p, z = factor^-T residual
            if z_dot > DEPENDENT * w_length:
                if p < m:  # n_p'd - b_p
                    value = _row_dot(a, p, extent, d)
                    excess = value - lower[p] if sign > 0.0 else upper[p] - value
                else:
                    excess = d[p - m] - lo[p - m] if sign > 0.0 else hi[p - m] - d[p - m]
                full = -excess / z_dot
            partial, k = np.inf, -1
            for j in range(count):
                droppable = active[j] >= m or lower[active[j]] != upper[active[j]]
                if droppable and rate[j] > 0.0:
                    ratio = multiplier[j] / rate[j]
                    if ratio < partial:
                        partial, k = ratio, j
            t = min(full, partial)
            if t == np.inf:
                return d, lam, mu, INFEASIBLE
            if full < np.inf:
                lower_transposed_solve(factor, residual, direction)
                for i in range(n):
                    d[i] += t * direction[i]
            for j in range(count):
                multiplier[j] -= t * rate[j]
            entering += t
            if full <= partial:  # p joins the active set
                norm = np.sqrt(z_dot)
                for i in range(count):
                    upper_r[i, count] = c[i]
                upper_r[count, count] = norm
                for i in range(n):
                    basis[count, i] = residual[i] / norm
                active[count] = p
                side[count] = sign
                multiplier[count] = entering
                is_active[p] = True
                count += 1
                break
            is_active[active[k]] = False  # k leaves it
            for j in range(k, count - 1):
                active[j] = active[j + 1]
                side[j] = side[j + 1]
                multiplier[j] = multiplier[j + 1]
            _dropped(basis, upper_r, count, k)
            count -= 1
    return d, lam, mu, STEP_LIMIT
