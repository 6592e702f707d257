"""A small dense strictly convex QP, by Goldfarb and Idnani's dual active-set method
(Math. Programming 27, 1983): the polish's step (``solver.nlp.sqp``); and the little dense linear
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
def _lower_transposed_solve(factor, b, x):
    """x = factor^-T b (factor lower triangular), into ``x``."""
    for i in range(b.size):
        x[i] = b[i]
    for i in range(x.size - 1, -1, -1):
        total = x[i]
        for k in range(i + 1, x.size):
            total -= factor[k, i] * x[k]
        x[i] = total / factor[i, i]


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
def _tridiagonal(h):
    """Householder reflections that take the symmetric ``h`` to tridiagonal form, h = Q T Q':
    T's diagonal, its subdiagonal (``off[i]`` couples i and i + 1) and Q. Reflection k,
    P = I - beta v v' with v = x - sigma e_1 on the column's part x below the diagonal
    (sigma = -sign(x_1)|x|, no cancellation), is applied as a rank-2 update of the trailing
    block (Golub and Van Loan, Matrix Computations, 4th ed., sec. 8.3.1)."""
    n = h.shape[0]
    a = h.copy()
    q = np.eye(n)
    for k in range(n - 2):
        below = 0.0
        for i in range(k + 2, n):
            below += a[i, k] * a[i, k]
        if below == 0.0:
            continue
        x0 = a[k + 1, k]
        norm = np.sqrt(below + x0 * x0)
        sigma = -norm if x0 >= 0.0 else norm
        v = a[k + 1 :, k].copy()
        v[0] -= sigma
        beta = 2.0 / dot(v, v)
        m = v.size
        p = np.zeros(m)
        for i in range(m):
            for j in range(m):
                p[i] += a[k + 1 + i, k + 1 + j] * v[j]
            p[i] *= beta
        half = 0.5 * beta * dot(v, p)
        for i in range(m):
            p[i] -= half * v[i]  # w = p - (beta v'p / 2) v
        for i in range(m):
            for j in range(m):
                a[k + 1 + i, k + 1 + j] -= v[i] * p[j] + p[i] * v[j]
        a[k + 1, k] = a[k, k + 1] = sigma
        for i in range(k + 2, n):
            a[i, k] = a[k, i] = 0.0
        for r in range(n):  # Q <- Q P
            total = 0.0
            for j in range(m):
                total += q[r, k + 1 + j] * v[j]
            total *= beta
            for j in range(m):
                q[r, k + 1 + j] -= total * v[j]
    diagonal = np.empty(n)
    off = np.zeros(n)
    for i in range(n):
        diagonal[i] = a[i, i]
        if i + 1 < n:
            off[i] = a[i + 1, i]
    return diagonal, off, q


@numba.njit(cache=True, nogil=True)
def symmetric_eigen(h):
    """The eigenvalues (ascending) and eigenvectors (columns) of the symmetric ``h``: its
    tridiagonal form (``_tridiagonal``), then implicit symmetric QR steps with Wilkinson's
    shift on the trailing unreduced block, each a chase of Givens rotations accumulated into
    the eigenvectors, until every subdiagonal element is below the rounding of its two
    neighbours (Golub and Van Loan, sec. 8.3.3-8.3.5)."""
    n = h.shape[0]
    d, off, q = _tridiagonal(h)
    eps = 2.0 * np.finfo(np.float64).eps
    hi = n - 1
    for _ in range(30 * n):
        while hi > 0 and abs(off[hi - 1]) <= eps * (abs(d[hi - 1]) + abs(d[hi])):
            off[hi - 1] = 0.0
            hi -= 1
        if hi == 0:
            break
        lo = hi - 1
        while lo > 0 and abs(off[lo - 1]) > eps * (abs(d[lo - 1]) + abs(d[lo])):
            lo -= 1
        delta = 0.5 * (d[hi - 1] - d[hi])
        b = off[hi - 1]
        root = np.sqrt(delta * delta + b * b)
        shift = d[hi] - b * b / (delta + (root if delta >= 0.0 else -root))
        x, z = d[lo] - shift, off[lo]
        for k in range(lo, hi):
            r = np.hypot(x, z)
            c, s = x / r, z / r  # P = [[c, s], [-s, c]] on (k, k+1): P (x, z)' = (r, 0)'
            if k > lo:
                off[k - 1] = r
            a, bk, e = d[k], off[k], d[k + 1]
            d[k] = c * c * a + 2.0 * c * s * bk + s * s * e
            d[k + 1] = s * s * a - 2.0 * c * s * bk + c * c * e
            off[k] = c * s * (e - a) + (c * c - s * s) * bk
            if k + 1 < hi:
                x, z = off[k], s * off[k + 1]  # the bulge at (k + 2, k)
                off[k + 1] *= c
            for i in range(n):  # Q <- Q P'
                left, right = q[i, k], q[i, k + 1]
                q[i, k], q[i, k + 1] = c * left + s * right, c * right - s * left
    order = np.argsort(d)
    return d[order].copy(), q[:, order].copy()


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
    d = np.empty(n)
    _lower_transposed_solve(factor, -_lower_solve(factor, q), d)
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
                _lower_transposed_solve(factor, residual, direction)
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
