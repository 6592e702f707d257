"""The polish's dense linear algebra (``solver.qp``) checked by NumPy's own: random strictly
convex QPs against their KKT conditions, the eigensolver against ``numpy.linalg.eigh``."""

from __future__ import annotations

import numpy as np
import pytest

from solver.qp import SOLVED, cholesky, solve_qp, symmetric_eigen


def _random_qp(rng: np.random.Generator, n: int, equalities: int, inequalities: int):
    """A strictly convex QP with a feasible point; some rows dependent on others."""
    m = rng.normal(size=(n, n))
    h = m @ m.T + 0.1 * np.eye(n)
    q = 3.0 * rng.normal(size=n)
    normals = rng.normal(size=(equalities + inequalities, n))
    if inequalities > 4:
        normals[equalities + 1] = 2.0 * normals[equalities]  # parallel
        normals[equalities + 3] = normals[equalities] - normals[equalities + 2]  # dependent
    feasible = rng.normal(size=n)
    slack = np.abs(rng.normal(size=equalities + inequalities))
    slack[:equalities] = 0.0
    return h, q, normals, normals @ feasible - slack


@pytest.mark.parametrize("seed", range(4))
def test_random_qps_meet_their_kkt_conditions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(250):
        n = int(rng.integers(2, 45))
        equalities, inequalities = int(rng.integers(0, 3)), int(rng.integers(0, 3 * n + 20))
        h, q, normals, b = _random_qp(rng, n, equalities, inequalities)
        d, u, status = solve_qp(h, q, normals, b, equalities)
        assert status == SOLVED
        residual = normals @ d - b
        scale = 1.0 + np.abs(q).max() + np.abs(u).max(initial=0.0)
        assert np.abs(h @ d + q - normals.T @ u).max() < 1e-8 * scale  # stationarity
        assert np.abs(residual[:equalities]).max(initial=0.0) < 1e-9
        assert residual[equalities:].min(initial=0.0) > -1e-9  # primal feasibility
        assert u[equalities:].min(initial=0.0) >= 0.0  # dual feasibility
        assert np.abs(u[equalities:] * residual[equalities:]).max(initial=0.0) < 1e-8 * scale


def test_an_inconsistent_qp_is_reported_infeasible() -> None:
    h, q = np.eye(3), np.zeros(3)
    normals = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])  # x >= 1 and x <= -1
    assert solve_qp(h, q, normals, np.array([1.0, 1.0]), 0)[2] != SOLVED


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
