"""The double-integrator model and its condensed prediction matrices."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.model import double_integrator, prediction_matrices, rollout


def test_double_integrator_is_exact_for_constant_acceleration() -> None:
    A, B = double_integrator(0.3)
    x = np.array([1.0, -2.0, 0.5, 0.2, 0.1, -0.4])
    a = np.array([0.5, -1.0, 2.0])
    nxt = A @ x + B @ a
    # p + v h + a h^2 / 2, v + a h: the closed-form motion under constant acceleration.
    np.testing.assert_allclose(nxt[:3], x[:3] + 0.3 * x[3:] + 0.5 * 0.09 * a, atol=1e-15)
    np.testing.assert_allclose(nxt[3:], x[3:] + 0.3 * a, atol=1e-15)


@settings(max_examples=60, deadline=None)
@given(
    h=st.floats(0.01, 1.0),
    K=st.integers(1, 30),
    seed=st.integers(0, 2**31 - 1),
)
def test_prediction_matches_rollout(h: float, K: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    x0 = rng.normal(size=6)
    U = rng.normal(size=3 * K)
    pred = prediction_matrices(h, K)
    assert pred.A_pos.shape == (3 * K, 6) and pred.B_pos.shape == (3 * K, 3 * K)
    assert pred.K == K
    P, V = rollout(x0, U, h)
    np.testing.assert_allclose(
        (pred.A_pos @ x0 + pred.B_pos @ U).reshape(K, 3), P, atol=1e-12, rtol=0
    )
    np.testing.assert_allclose(
        (pred.A_vel @ x0 + pred.B_vel @ U).reshape(K, 3), V, atol=1e-12, rtol=0
    )


def test_prediction_is_causal() -> None:
    pred = prediction_matrices(0.2, 6)
    # Block (k, m) is zero for m >= k: an input never moves an earlier position.
    for k in range(6):
        assert np.all(pred.B_pos[3 * k : 3 * k + 3, 3 * (k + 1) :] == 0)
        assert np.all(pred.B_vel[3 * k : 3 * k + 3, 3 * (k + 1) :] == 0)
