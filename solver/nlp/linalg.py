"""The little dense linear algebra the polish needs, as loops: numba's ``@``, ``np.dot`` and
``np.linalg`` call BLAS and LAPACK through SciPy, which the service does not install; for
matrices this small (tens of rows) loops are as fast. Cholesky and triangular solves (the QP),
products, and a symmetric eigendecomposition (the SQP's Hessian made positive definite)."""

from __future__ import annotations

import numba
import numpy as np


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
def lower_solve(factor, b):
    """factor^-1 b (factor lower triangular)."""
    x = b.copy()
    for i in range(x.size):
        total = x[i]
        for k in range(i):
            total -= factor[i, k] * x[k]
        x[i] = total / factor[i, i]
    return x


@numba.njit(cache=True, nogil=True)
def lower_transposed_solve(factor, b, x):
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
def tridiagonal(h):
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
    d, off, q = tridiagonal(h)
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
