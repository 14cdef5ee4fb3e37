"""The QP backends behind agents/qp.py: one problem allocated once, then updated in place."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from agents.qp import QPSettings, SoftRows, make_solver

SETTINGS = QPSettings(eps_abs=1e-8, eps_rel=1e-8, max_iter=20000)


def _problem(seed: int, n: int = 6, m: int = 10):
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(n, n))
    P = L @ L.T + n * np.eye(n)  # a dense, non-diagonal cost: DAQP's R is not the identity
    q = rng.normal(size=n) * 5
    A = rng.normal(size=(m, n))
    A[rng.random((m, n)) < 0.3] = 0.0
    u = rng.random(m) * 0.5
    l = np.full(m, -np.inf)
    return P, q, A, l, u


def _solve(backend, P, q, A, l, u, soft=None):
    A_csc = sp.csc_matrix(A)
    s = make_solver(backend, sp.csc_matrix(np.triu(P)), q, A_csc, l, u, SETTINGS, soft)
    return s, s.solve()


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_an_updated_problem_solves_as_a_new_one(backend: str) -> None:
    """New costs, bounds and some rows' values, written into the allocated problem (DAQP redoes
    only the rows that changed): the same solution as a problem set up from scratch."""
    P, q, A, l, u = _problem(0)
    solver, first = _solve(backend, P, q, A, l, u)
    assert first.ok
    _, q2, _, _, u2 = _problem(1)
    A_new = A.copy()
    A_new[[1, 4, 7]] *= -1.5  # three rows change, the sparsity does not
    Ax = sp.csc_matrix(A_new).data  # same pattern, so the same CSC order
    assert Ax.size == sp.csc_matrix(A).nnz
    solver.update(q=q2, l=l, u=u2, Ax=Ax, A_dense=A_new if backend == "daqp" else None)
    got = solver.solve()
    _, fresh = _solve(backend, P, q2, A_new, l, u2)
    assert got.ok and fresh.ok
    np.testing.assert_allclose(got.x, fresh.x, atol=1e-6)
    assert np.all(A_new @ got.x <= u2 + 1e-6)
    # Unchanged rows, new costs only: still the fresh problem's answer.
    solver.update(q=q, l=l, u=u2)
    _, again = _solve(backend, P, q, A_new, l, u2)
    np.testing.assert_allclose(solver.solve().x, again.x, atol=1e-6)


def test_daqp_soft_rows_price_their_violation() -> None:
    """An infeasible pair of rows, both soft: the violation is shared by their prices."""
    P = np.eye(2)
    q = np.zeros(2)
    A = np.array([[1.0, 0.0], [-1.0, 0.0]])
    l = np.array([1.0, 0.0])  # x >= 1 and -x >= 0: no x does both
    u = np.full(2, np.inf)
    soft = SoftRows(np.array([0, 1]), np.array([True, True]), np.array([1e4, 3e4]))
    _, res = _solve("daqp", P, q, A, l, u, soft)
    assert res.ok
    assert res.x[0] == pytest.approx(0.0, abs=1e-3)  # the dearer row holds, the cheaper gives
