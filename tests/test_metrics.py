"""Metrics: the ellipsoidal distance, collision and violation counts, Table 2 fields."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.metrics import MetricsAccumulator, pair_distances, pairwise_min


def test_ellipsoidal_distance_scales_vertical_by_theta_z() -> None:
    pts = np.array([[0.0, 0, 0], [0, 0, 0.8]])
    assert pairwise_min(pts, theta_z=2.0) == pytest.approx(0.4)
    pts = np.array([[0.0, 0, 0], [0.3, 0.4, 0], [5, 5, 5]])
    assert pairwise_min(pts, 2.0) == pytest.approx(0.5)
    assert pair_distances(pts, 2.0).shape == (3,)
    assert pairwise_min(pts[:1], 2.0) == float("inf")


def test_accumulator_counts_and_summarises() -> None:
    acc = MetricsAccumulator("x", 0, "risk", [0, 1], r_min=0.2, r_safe=0.4, theta_z=2.0)
    far = {0: np.zeros(6), 1: np.array([0.5, 0, 0, 0, 0, 0])}
    near = {0: np.zeros(6), 1: np.array([0.1, 0, 0, 0, 0, 0])}
    acc.record_truth(far, {0: 0.3, 1: 0.2})
    acc.record_truth(near, {0: -0.01, 1: 0.2}, obstacle_distance=0.7)
    acc.record_solve(1.0, 0.5, 1, 10)
    acc.record_solve(3.0, 2.0, 2, 20)
    m = acc.finish({0: 4.0}, t_end=10.0)
    assert m.d_min_m == pytest.approx(0.1)
    assert m.collisions == 1 and m.tube_violations == 1
    assert m.min_boundary_clearance_m == pytest.approx(-0.01)
    assert m.min_obstacle_distance_m == pytest.approx(0.7)
    assert m.solve_mean_ms == pytest.approx(2.0) and m.solve_max_ms == pytest.approx(3.0)
    assert m.fallbacks == {"2": 1, "3": 0}
    assert m.arrived == 1 and m.t_finish_s is None and m.holding == [1]
    assert m.s_margin_pct == pytest.approx(100 * (0.1 - 0.4) / 0.4)
    assert not m.success


def test_holding_agents_are_named_with_the_reason() -> None:
    acc = MetricsAccumulator("x", 0, "risk", [0, 1, 2, 3], r_min=0.2, r_safe=0.4, theta_z=2.0)
    truth = {
        0: np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]),  # stopped next to 1: boxed in
        1: np.array([0.42, 0.0, 1.0, 0.0, 0.0, 0.0]),  # silent: it stopped planning
        2: np.array([5.0, 0.0, 1.0, 0.3, 0.0, 0.0]),  # still flying
        3: np.array([9.0, 0.0, 1.0, 0.0, 0.0, 0.0]),  # arrived
    }
    for step in range(10):
        acc.record_truth(truth, dict.fromkeys(truth, 0.1))
        planned = {i: truth[i][:3] for i in (0, 2, 3)}
        if step < 3:
            planned[1] = truth[1][:3]
        acc.record_plans(planned, t=0.2 * step)
    m = acc.finish({3: 8.0}, t_end=1.8)
    assert m.holding == [0, 1, 2]
    assert m.holding_why["0"].startswith("stopped, boxed in by agents 1 (nearest")
    assert m.holding_why["1"].startswith("no plan in its last 1.4 s")
    assert m.holding_why["2"] == "still flying at 0.30 m/s"
    assert "3" not in m.holding_why
    # what their newest hulls said: the cause, not only the symptom
    acc.record_hull(0, blocked=False, is_final=True, subgoal=np.array([0.0, 0.47, 1.0]))
    acc.record_hull(2, blocked=True, is_final=False, subgoal=np.array([4.5, 0.0, 1.0]))
    m = acc.finish({3: 8.0}, t_end=1.8)
    assert m.holding_why["0"].endswith("; 0.47 m short of its slot")
    assert m.holding_why["2"] == (
        "still flying at 0.30 m/s; holding before a stretch an obstacle blocks"
    )
    acc.record_hull(0, blocked=False, is_final=False, subgoal=np.array([0.59, 0.0, 1.0]))
    m = acc.finish({3: 8.0}, t_end=1.8)
    assert m.holding_why["0"].endswith("; its sub-goal 0.59 m away, its slot beyond")
    acc.record_hull(0, False, False, np.array([0.59, 0.0, 1.0]), waiting=True)
    m = acc.finish({3: 8.0}, t_end=1.8)
    assert m.holding_why["0"].endswith("; waiting short of its exit row for the rows beyond")


def test_announcements_are_neither_solves_nor_plans() -> None:
    """A first step's announcement (rung 0) is the agent's measured position: it is not timed
    as a solve, and the planned separation is taken between plans made with the neighbours'."""
    acc = MetricsAccumulator("x", 0, "risk", [0, 1, 2], r_min=0.2, r_safe=0.4, theta_z=2.0)
    acc.record_solve(0.01, 0.0, 0, 0)
    acc.record_solve(1.0, 0.5, 1, 10)
    close = {0: np.zeros(3), 1: np.array([0.3, 0, 0]), 2: np.array([2.0, 0, 0])}
    acc.record_plans(close, t=0.0, announced={1})
    acc.record_plans({0: np.zeros(3)}, t=0.2, announced={1})
    m = acc.finish({0: 1.0, 1: 1.0, 2: 1.0}, t_end=1.0)
    assert m.solve_mean_ms == pytest.approx(1.0) and m.fallbacks == {"2": 0, "3": 0}
    assert m.d_min_planned_m == pytest.approx(2.0)
    acc.record_plans(close, t=0.4)
    assert acc.finish({}, t_end=1.0).d_min_planned_m == pytest.approx(0.3)


def test_truth_clearances_are_truth_clearance_of_every_point_to_the_bit() -> None:
    """The batched clearance (`swarm analyze`, the safety channel) is the metric's definition."""
    from swarm_runtime.config.scenario import resolve
    from swarm_runtime.metrics import truth_clearance, truth_clearances
    from tube_service.layout import build_layout

    tube = build_layout(resolve("paper-static-10")).tube
    rng = np.random.default_rng(3)
    lo, hi = tube.centreline.min(axis=0) - 1.0, tube.centreline.max(axis=0) + 1.0
    xy = rng.uniform(lo, hi, size=(300, 2))
    points = np.column_stack([xy, rng.uniform(tube.z_min - 0.3, tube.z_max + 0.3, size=300)])
    batched = truth_clearances(tube, points)
    assert batched.tolist() == [truth_clearance(tube, p) for p in points]
    assert (batched < 0).any() and (batched > 0).any()  # inside and outside both tried
    assert truth_clearances(tube, np.zeros((0, 3))).shape == (0,)


def test_deadlocks_are_counted_from_the_levels_the_agents_report() -> None:
    acc = MetricsAccumulator("x", 0, "risk", [0, 1], r_min=0.2, r_safe=0.4, theta_z=2.0)
    # agent 0: in deadlock from 1.0 s to 2.0 s, then from 3.0 s to the end; agent 1: never
    levels = {0.0: 0, 0.5: 0, 1.0: 1, 1.5: 2, 2.0: 0, 2.5: 0, 3.0: 1, 3.5: 1}
    for t, level in levels.items():
        acc.record_deadlock(0, t, level)
        acc.record_deadlock(1, t, 0)
    m = acc.finish({}, t_end=3.5)
    assert (m.deadlocks, m.deadlocks_resolved) == (2, 1)
    assert m.deadlock_s == pytest.approx(1.0 + 0.5)
