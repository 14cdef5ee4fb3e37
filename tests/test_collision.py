"""Collision half-spaces and risk-aware activation."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.collision import (
    fallback_normals,
    halfspaces,
    held_directions,
    risk_activation,
    scaled_distance,
)

R = 0.4
THETA_Z = 2.0


def satisfy(c: np.ndarray, rhs: float, p: np.ndarray, extra: float) -> np.ndarray:
    """Move p onto (or beyond, by `extra`) the feasible side of c' p >= rhs, if it is not there."""
    gap = rhs - c @ p
    if gap > 0:
        p = p + (gap + extra) * c / (c @ c)
    return p


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), spread=st.floats(0.01, 3.0))
def test_halves_add_up_to_the_whole_separation(seed: int, spread: float) -> None:
    rng = np.random.default_rng(seed)
    K = 4
    bar_i = rng.uniform(-1, 1, size=(K, 3))
    bar_j = bar_i + rng.normal(scale=spread, size=(K, 3))
    coop = np.array([True])
    margin = np.zeros(1)
    c_i, rhs_i = halfspaces(bar_i, bar_j[None], R, THETA_Z, coop, margin, fallback_normals(0, [1]))
    c_j, rhs_j = halfspaces(bar_j, bar_i[None], R, THETA_Z, coop, margin, fallback_normals(1, [0]))
    for k in range(K):
        # Any pair of points satisfying their own halves, arbitrarily deep inside them.
        p_i = satisfy(c_i[0, k], rhs_i[0, k], rng.uniform(-3, 3, 3), rng.uniform(0, 0.3))
        p_j = satisfy(c_j[0, k], rhs_j[0, k], rng.uniform(-3, 3, 3), rng.uniform(0, 0.3))
        assert c_i[0, k] @ p_i >= rhs_i[0, k] - 1e-12
        assert scaled_distance(p_i, p_j, THETA_Z) >= R - 1e-9


def test_coincident_apts_still_separate() -> None:
    bar = np.zeros((3, 3))
    coop, margin = np.array([True]), np.zeros(1)
    c_i, rhs_i = halfspaces(bar, bar[None], R, THETA_Z, coop, margin, fallback_normals(0, [1]))
    c_j, rhs_j = halfspaces(bar, bar[None], R, THETA_Z, coop, margin, fallback_normals(1, [0]))
    np.testing.assert_allclose(c_i, -c_j)
    p_i = satisfy(c_i[0, 0], rhs_i[0, 0], np.zeros(3), 0.0)
    p_j = satisfy(c_j[0, 0], rhs_j[0, 0], np.zeros(3), 0.0)
    assert scaled_distance(p_i, p_j, THETA_Z) >= R - 1e-12


def test_non_cooperative_neighbour_gets_the_whole_separation() -> None:
    bar_i = np.array([[0.0, 0.0, 1.0]])
    bar_j = np.array([[0.3, 0.0, 1.0]])  # an obstacle that will not move aside
    for margin in (0.0, 0.1):
        c, rhs = halfspaces(
            bar_i,
            bar_j[None],
            R,
            THETA_Z,
            np.array([False]),
            np.array([margin]),
            fallback_normals(0, [9]),
        )
        p_i = satisfy(c[0, 0], rhs[0, 0], bar_i[0], 0.0)
        # Against the neighbour where it is predicted to be, i alone keeps r'_min (+ margin).
        assert scaled_distance(p_i, bar_j[0], THETA_Z) >= R + margin - 1e-12
        _, rhs2 = halfspaces(
            bar_i,
            bar_j[None],
            R,
            THETA_Z,
            np.array([True]),
            np.array([margin]),
            fallback_normals(0, [9]),
        )
        assert rhs[0, 0] > rhs2[0, 0]  # stricter than the cooperative half


def test_vertical_scaling_lets_agents_pass_closer_vertically() -> None:
    a, b = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.6])
    assert np.isclose(scaled_distance(a, b, THETA_Z), 0.3)
    assert np.isclose(scaled_distance(a, b + np.array([0.6, 0, -0.6]), THETA_Z), 0.6)


def test_risk_activation_matches_the_definition() -> None:
    rng = np.random.default_rng(4)
    K, N = 15, 40
    own = np.cumsum(rng.normal(scale=0.1, size=(K, 3)), axis=0)
    others = own[None] + rng.normal(scale=0.6, size=(N, K, 3))
    thr = np.full(N, R)
    act = risk_activation(own, others, thr, THETA_Z)
    for j in range(N):
        d = [np.linalg.norm((own[k] - others[j, k]) * [1, 1, 1 / THETA_Z]) for k in range(K)]
        inside = [k for k in range(K) if d[k] <= R]
        assert act.active[j] == bool(inside)
        assert act.k_risk[j] == (inside[0] if inside else K)
        assert np.isclose(act.min_distance[j], min(d))


def test_activation_threshold_is_inclusive_and_margin_widens_it() -> None:
    own = np.zeros((2, 3))
    others = np.array([[[2.0, 0, 0], [R, 0, 0]], [[2.0, 0, 0], [R + 0.05, 0, 0]]])
    act = risk_activation(own, others, np.array([R, R]), THETA_Z)
    assert act.active.tolist() == [True, False] and act.k_risk[0] == 1
    act = risk_activation(own, others, np.array([R, R]) + 0.06, THETA_Z)
    assert act.active.tolist() == [True, True]


# --------------------------------------------------------------------------------- held normals


def crossing_pair(K: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Two APTs that pass through each other laterally (plans made before they met)."""
    y = np.linspace(0.3, -0.3, K)
    x = np.linspace(0.2, 2.0, K)
    own = np.column_stack([x, y, np.ones(K)])
    other = np.column_stack([x, -y, np.ones(K)])
    return own, other


def test_per_step_normals_flip_where_apts_cross_and_held_ones_do_not() -> None:
    own, other = crossing_pair()
    now_i, now_j = np.array([0.0, 0.3, 1.0]), np.array([0.0, -0.3, 1.0])
    coop, margin, fb = np.array([True]), np.zeros(1), fallback_normals(0, [1])
    c_step, _ = halfspaces(own, other[None], R, THETA_Z, coop, margin, fb)
    assert c_step[0, 0, 1] > 0 > c_step[0, -1, 1]  # the paper's: i asked to swap sides
    d = held_directions(own, other[None], now_i, now_j[None], R, THETA_Z)
    c_held, _ = halfspaces(own, other[None], R, THETA_Z, coop, margin, fb, d)
    assert np.all(c_held[0, :, 1] > 0)  # one side for the whole horizon
    # Steps before the first overlap keep the paper's direction.
    first = int(np.argmax(scaled_distance(own, other, THETA_Z) < R))
    np.testing.assert_allclose(c_held[0, :first], c_step[0, :first])


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), twist=st.floats(-0.5, 0.5))
def test_held_directions_are_antisymmetric(seed: int, twist: float) -> None:
    rng = np.random.default_rng(seed)
    K = 6
    a, b = rng.uniform(-1, 1, (K, 3)), rng.uniform(-1, 1, (K, 3))
    na, nb = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
    d_ab = held_directions(a, b[None], na, nb[None], R, THETA_Z, twist)
    d_ba = held_directions(b, a[None], nb, na[None], R, THETA_Z, twist)
    np.testing.assert_allclose(d_ab, -d_ba, atol=1e-12)
    # So the two halves still add up to the whole separation along the shared normal.
    coop, margin = np.array([True]), np.zeros(1)
    c_i, rhs_i = halfspaces(a, b[None], R, THETA_Z, coop, margin, fallback_normals(0, [1]), d_ab)
    c_j, rhs_j = halfspaces(b, a[None], R, THETA_Z, coop, margin, fallback_normals(1, [0]), d_ba)
    np.testing.assert_allclose(c_i, -c_j, atol=1e-12)
    np.testing.assert_allclose(rhs_i + rhs_j, R, atol=1e-9)
