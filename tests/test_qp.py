"""The polish's QP and linear algebra (``solver.nlp.qp``, ``solver.nlp.linalg``) checked by
NumPy's own: random strictly convex QPs against their KKT conditions, the eigensolver against
``numpy.linalg.eigh``."""

from __future__ import annotations

import numpy as np
import pytest

from solver.nlp.linalg import cholesky, symmetric_eigen
from solver.nlp.qp import FAR, SOLVED, solve_qp


def _random_qp(rng: np.random.Generator, n: int, equalities: int, rows: int):
    """A strictly convex QP with a feasible point: ``equalities`` rows first, then rows with
    one side, the other or both (some dependent on others, some bounds infinite), and bounds
    on some of the variables."""
    m = rng.normal(size=(n, n))
    h = m @ m.T + 0.1 * np.eye(n)
    q = 3.0 * rng.normal(size=n)
    a = rng.normal(size=(equalities + rows, n))
    a[:, rng.random(n) < 0.2] = 0.0  # columns a row does not reach (zeros past its extent)
    if rows > 4:
        a[equalities + 1] = 2.0 * a[equalities]  # parallel
        a[equalities + 3] = a[equalities] - a[equalities + 2]  # dependent
    feasible = rng.normal(size=n)
    value = a @ feasible
    lower = value - np.abs(rng.normal(size=value.size))
    upper = value + np.abs(rng.normal(size=value.size))
    lower[:equalities] = upper[:equalities] = value[:equalities]
    sides = rng.integers(0, 3, size=value.size)  # 0: lower only, 1: upper only, 2: both
    lower[equalities:][sides[equalities:] == 1] = -np.inf
    upper[equalities:][sides[equalities:] == 0] = np.inf
    lo = feasible - np.where(rng.random(n) < 0.5, np.abs(rng.normal(size=n)), np.inf)
    hi = feasible + np.where(rng.random(n) < 0.5, np.abs(rng.normal(size=n)), np.inf)
    return h, q, a, lower, upper, lo, hi


def _assert_kkt(h, q, a, lower, upper, lo, hi, equalities: int) -> np.ndarray:
    """``solve_qp``'s answer meets the QP's KKT conditions; its row multipliers."""
    d, lam, mu, status = solve_qp(h, q, a, lower, upper, lo, hi)
    assert status == SOLVED
    value = a @ d
    scale = 1.0 + np.abs(q).max() + np.abs(lam).max(initial=0.0) + np.abs(mu).max()
    assert np.abs(h @ d + q + a.T @ lam + mu).max() < 1e-8 * scale  # stationarity
    assert np.abs(value - lower)[:equalities].max(initial=0.0) < 1e-9
    assert (value - lower).min(initial=0.0) > -1e-9  # primal feasibility
    assert (upper - value).min(initial=0.0) > -1e-9
    assert (d - lo).min() > -1e-9 and (hi - d).min() > -1e-9
    # dual feasibility and complementarity: a negative multiplier on a lower side that
    # holds, a positive one on an upper side that holds, none elsewhere
    for multiplier, at, low, high in ((lam[equalities:], value[equalities:],
                                       lower[equalities:], upper[equalities:]),
                                      (mu, d, lo, hi)):  # fmt: skip
        gap = np.where(multiplier < 0.0, at - low, np.where(multiplier > 0.0, high - at, 0.0))
        assert np.abs(multiplier * gap).max(initial=0.0) < 1e-8 * scale
    return lam


@pytest.mark.parametrize("seed", range(4))
def test_random_qps_meet_their_kkt_conditions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(250):
        n = int(rng.integers(2, 45))
        equalities, rows = int(rng.integers(0, 3)), int(rng.integers(0, 2 * n + 20))
        h, q, a, lower, upper, lo, hi = _random_qp(rng, n, equalities, rows)
        _assert_kkt(h, q, a, lower, upper, lo, hi, equalities)


def test_rows_far_from_their_sides_are_held_where_the_step_reaches_them() -> None:
    """Rows farther than FAR from either side at d = 0 are scanned only where every nearer
    constraint holds: from a start that no row is near, a step pulled far away (a large q)
    meets some of them, and the answer still holds every row, at the same KKT point."""
    rng = np.random.default_rng(11)
    reached = 0
    for _ in range(100):
        n = int(rng.integers(2, 45))
        h, q, a, lower, upper, lo, hi = _random_qp(rng, n, 0, int(rng.integers(1, 4 * n)))
        length = np.linalg.norm(a, axis=1)
        # every side at least 2 FAR from d = 0 along its row's normal
        lower = np.minimum(lower, -2.0 * FAR * length)
        upper = np.maximum(upper, 2.0 * FAR * length)
        lam = _assert_kkt(h, 1e3 * q, a, lower, upper, lo, hi, 0)
        reached += np.any(lam != 0.0)
    assert reached > 50  # most steps were stopped by a row that started far


def test_an_inconsistent_qp_is_reported_infeasible() -> None:
    h, q = np.eye(3), np.zeros(3)
    a = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])  # x >= 1 and x <= -1
    ones, inf = np.array([1.0, 1.0]), np.full(2, np.inf)
    free = np.full(3, np.inf)
    assert solve_qp(h, q, a, ones, inf, -free, free)[3] != SOLVED
    # a row against a bound: x >= 1 with x <= 0
    row = np.array([[1.0, 0.0, 0.0]])
    hi = np.array([0.0, np.inf, np.inf])
    assert solve_qp(h, q, row, np.ones(1), np.full(1, np.inf), -free, hi)[3] != SOLVED


def test_cholesky_and_the_eigensolver_agree_with_numpy() -> None:
    rng = np.random.default_rng(7)
    for n in (1, 4, 20, 40):
        m = rng.normal(size=(n, n))
        symmetric = m + m.T
        values, vectors = symmetric_eigen(symmetric)
        assert values == pytest.approx(np.linalg.eigh(symmetric)[0], abs=1e-10 * n)
        assert np.abs(vectors @ np.diag(values) @ vectors.T - symmetric).max() < 1e-10 * n
        factor, definite = cholesky(m @ m.T + np.eye(n))
        assert definite
        assert factor == pytest.approx(np.linalg.cholesky(m @ m.T + np.eye(n)), abs=1e-9)
        assert not cholesky(symmetric - (np.abs(values).max() + 1.0) * np.eye(n))[1]
