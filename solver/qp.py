"""A small dense strictly convex QP, by Goldfarb and Idnani's dual active-set method
(Math. Programming 27, 1983): the polish's step (``solver.sqp``); and the little dense linear
algebra the polish needs, as loops (numba's ``@``, ``np.dot`` and ``np.linalg`` call BLAS and
LAPACK through SciPy, which the service does not install; for matrices this small loops are as
fast).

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
comparison, and a normal is taken to H's metric only when it first joins.
"""

from __future__ import annotations

import numba
import numpy as np

SOLVED, INFEASIBLE, NOT_CONVEX, STEP_LIMIT = 0, 1, 2, 3
# a constraint within this (in units of its normal's length) of its bound holds; a direction
# this short (relative) is none: the new normal depends on the active ones
FEASIBILITY = 1e-12
DEPENDENT = 1e-12


@numba.njit(cache=True, nogil=True)
def cholesky(h):
    """The lower Cholesky factor of ``h`` and whether it is positive definite."""
    n = h.shape[0]
    factor = np.zeros((n, n))
    for j in range(n):
        d = h[j, j]
        for k in range(j):
            d -= factor[j, k] * factor[j, k]
        if not d > 0.0:
            return factor, False
        factor[j, j] = np.sqrt(d)
        for i in range(j + 1, n):
            total = h[i, j]
            for k in range(j):
                total -= factor[i, k] * factor[j, k]
            factor[i, j] = total / factor[j, j]
    return factor, True


@numba.njit(cache=True, nogil=True)
def _lower_solve(factor, b):
    """factor^-1 b (factor lower triangular)."""
    x = b.copy()
    for i in range(x.size):
        total = x[i]
        for k in range(i):
            total -= factor[i, k] * x[k]
        x[i] = total / factor[i, i]
    return x


@numba.njit(cache=True, nogil=True)
def _lower_transposed_solve(factor, b):
    """factor^-T b (factor lower triangular)."""
    x = b.copy()
    for i in range(x.size - 1, -1, -1):
        total = x[i]
        for k in range(i + 1, x.size):
            total -= factor[k, i] * x[k]
        x[i] = total / factor[i, i]
    return x


@numba.njit(cache=True, nogil=True)
def dot(a, b):
    """a'b of two vectors."""
    total = 0.0
    for i in range(a.size):
        total += a[i] * b[i]
    return total


@numba.njit(cache=True, nogil=True)
def matvec(a, x):
    """a x."""
    out = np.zeros(a.shape[0])
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[i] += a[i, j] * x[j]
    return out


@numba.njit(cache=True, nogil=True)
def matmul(a, b):
    """a b."""
    out = np.zeros((a.shape[0], b.shape[1]))
    for i in range(a.shape[0]):
        for k in range(a.shape[1]):
            aik = a[i, k]
            if aik != 0.0:
                for j in range(b.shape[1]):
                    out[i, j] += aik * b[k, j]
    return out


@numba.njit(cache=True, nogil=True)
def gram(a):
    """a'a."""
    return matmul(a.T, a)


@numba.njit(cache=True, nogil=True)
def symmetric_eigen(h):
    """The eigenvalues (ascending) and eigenvectors (columns) of the symmetric ``h``, by
    cyclic Jacobi rotations until the off-diagonal part is below 1e-15 of the whole."""
    n = h.shape[0]
    a = h.copy()
    v = np.eye(n)
    scale = 0.0
    for i in range(n):
        for j in range(n):
            scale += a[i, j] * a[i, j]
    for _ in range(100):
        off = 0.0
        for i in range(n):
            for j in range(i + 1, n):
                off += a[i, j] * a[i, j]
        if off <= 1e-30 * scale:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                if a[p, q] == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * a[p, q])
                t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    akp, akq = a[k, p], a[k, q]
                    a[k, p], a[k, q] = c * akp - s * akq, s * akp + c * akq
                for k in range(n):
                    apk, aqk = a[p, k], a[q, k]
                    a[p, k], a[q, k] = c * apk - s * aqk, s * apk + c * aqk
                for k in range(n):
                    vkp, vkq = v[k, p], v[k, q]
                    v[k, p], v[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    values = np.diag(a).copy()
    order = np.argsort(values)
    return values[order], v[:, order].copy()


@numba.njit(cache=True, nogil=True)
def _orthogonal_part(basis, count, w):
    """``w`` less its projection on the first ``count`` orthonormal rows of ``basis``
    (Gram-Schmidt; a second pass where the first cancelled more than half of ``w``'s length,
    "twice is enough") and the projection's coefficients."""
    c = np.zeros(count)
    r = w.copy()
    n = w.size
    before = dot(w, w)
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
    return r, c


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
def solve_qp(h, q, a, lower, upper, lo, hi):
    """The QP of the module docstring (``a`` m x n, its rows the a_i): the minimiser, the rows'
    and the bounds' multipliers ``lam`` and ``mu`` (at the solution H d + q + a'lam + mu = 0:
    positive where an upper side holds, negative where a lower side does) and the status
    (``SOLVED``, ``INFEASIBLE``, ``NOT_CONVEX``: H not positive definite, ``STEP_LIMIT``)."""
    n, m = q.size, lower.size
    lam, mu = np.zeros(m), np.zeros(n)
    factor, convex = cholesky(h)
    if not convex:
        return np.zeros(n), lam, mu, NOT_CONVEX
    d = -_lower_transposed_solve(factor, _lower_solve(factor, q))
    extent = np.zeros(m, np.int64)
    length = np.empty(m)
    equalities = np.empty(m, np.int64)
    e = 0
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
    for _ in range(10 * (3 * n + 2 * m)):
        p, sign = -1, 1.0  # the next constraint: an equality not yet active, else the most violated
        if placed < e:
            p = equalities[placed]
            placed += 1
            if _row_dot(a, p, extent, d) > lower[p]:
                sign = -1.0
        else:
            worst = -FEASIBILITY
            for i in range(m):
                if is_active[i] or lower[i] == upper[i]:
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
        if p < 0:
            for j in range(count):
                if active[j] < m:
                    lam[active[j]] = -side[j] * multiplier[j]
                else:
                    mu[active[j] - m] = -side[j] * multiplier[j]
            return d, lam, mu, SOLVED
        if not is_scaled[p]:
            if p < m:
                scaled[p] = _lower_solve(factor, a[p])
            else:
                unit = np.zeros(n)
                unit[p - m] = 1.0
                scaled[p] = _lower_solve(factor, unit)
            is_scaled[p] = True
        w = sign * scaled[p]
        entering = 0.0
        while True:  # steps toward p's bound, dropping constraints on the way
            residual, c = _orthogonal_part(basis, count, w)
            rate = c.copy()  # the active multipliers' rate: upper_r^-1 c
            for i in range(count - 1, -1, -1):
                total = c[i]
                for k in range(i + 1, count):
                    total -= upper_r[i, k] * rate[k]
                rate[i] = total / upper_r[i, i]
            full = np.inf
            z_dot = dot(residual, residual)  # z'n_p, z = factor^-T residual
            if z_dot > DEPENDENT * dot(w, w):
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
                d = d + t * _lower_transposed_solve(factor, residual)
            for j in range(count):
                multiplier[j] -= t * rate[j]
            entering += t
            if full <= partial:  # p joins the active set
                norm = np.sqrt(z_dot)
                for i in range(count):
                    upper_r[i, count] = c[i]
                upper_r[count, count] = norm
                basis[count] = residual / norm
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
