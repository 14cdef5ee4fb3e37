"""The world core: exact plants, zero-order hold, seeded noise, arrival."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.world import World, exact_step


def _world(**kw: object) -> World:
    initial = {0: np.zeros(6), 1: np.array([1.0, 0, 1, 0, 0, 0])}
    exits = {0: np.array([5.0, 0, 0]), 1: np.array([1.0, 0, 1])}
    return World(initial=initial, exit_slots=exits, **kw)  # type: ignore[arg-type]


def test_exact_step_matches_fine_integration() -> None:
    rng = np.random.default_rng(1)
    x, u = rng.normal(size=6), rng.normal(size=3)
    fine = x.copy()
    for _ in range(10_000):
        fine = np.concatenate([fine[:3] + 1e-5 * fine[3:] + 0.5e-10 * u, fine[3:] + 1e-5 * u])
    np.testing.assert_allclose(exact_step(x, u, 0.1), fine, atol=1e-9)
    # Two half steps equal one whole step: any dt is exact.
    np.testing.assert_allclose(exact_step(exact_step(x, u, 0.05), u, 0.05), exact_step(x, u, 0.1))


def test_zero_order_hold_keeps_last_command_and_refuses_nan() -> None:
    w = _world()
    w.step(0.2, {0: np.array([1.0, 0, 0])})
    w.step(0.2, {0: np.array([np.nan, 0, 0])})  # refused: the last good command holds
    snap = w.step(0.2)
    np.testing.assert_allclose(snap.truth[0][3], 0.6)  # 3 steps of 1 m/s^2 for 0.2 s
    assert snap.t == pytest.approx(0.6)


def test_noise_is_seeded_per_agent_and_truth_is_clean() -> None:
    a, b = _world(sigma=0.03, seed=4), _world(sigma=0.03, seed=4)
    sa, sb = a.step(0.2), b.step(0.2)
    np.testing.assert_array_equal(sa.measured[0], sb.measured[0])
    assert not np.allclose(sa.measured[0][:3], sa.truth[0][:3])
    np.testing.assert_array_equal(sa.measured[0][3:], sa.truth[0][3:])
    c = _world(sigma=0.03, seed=5).step(0.2)
    assert not np.allclose(c.measured[0], sa.measured[0])
    # An agent's noise does not depend on the other agents.
    solo = World(
        initial={0: np.zeros(6)}, exit_slots={0: np.array([5.0, 0, 0])}, sigma=0.03, seed=4
    ).step(0.2)
    np.testing.assert_array_equal(solo.measured[0], sa.measured[0])


def test_arrival_is_detected_once_with_its_time() -> None:
    w = _world(arrival_tolerance=0.15)
    assert w.arrival_times == {1: 0.0}  # agent 1 starts on its exit slot
    for _ in range(40):
        snap = w.step(0.1, {0: np.array([1.0, 0, 0])})
        if 0 in snap.newly_arrived:
            break
    assert 0 in w.arrival_times
    assert abs(np.linalg.norm(snap.truth[0][:3] - np.array([5.0, 0, 0]))) <= 0.15
    assert w.step(0.1).newly_arrived == ()
