"""Local hulls: convex, inside the effective tube, holding the agent; sub-goals and triggers."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from swarm_runtime.config.tube import HullConfig
from tube_service.hull import AgentTask, HullManager, build_hull, simplify
from tube_service.tube import Tube, TubeGeometryError

BAND = (0.5, 2.5)
CFG = HullConfig()
TOL = 1e-6


def _check_hull(tube: Tube, hull, p: np.ndarray, cfg: HullConfig = CFG) -> shapely.Polygon:
    """The invariants every hull must satisfy (checked independently with shapely)."""
    v = hull.vertices
    assert 3 <= v.shape[0] <= cfg.max_vertices
    poly = shapely.Polygon(v)
    assert poly.is_valid and poly.area > 0
    assert poly.convex_hull.area == pytest.approx(poly.area, rel=1e-9, abs=1e-12)  # convex
    assert tube.polygon(effective=True).buffer(TOL).covers(poly)  # inside the effective tube
    assert np.allclose(np.linalg.norm(hull.A, axis=1), 1.0)
    assert np.all(hull.A @ v.T <= hull.b[:, None] + 1e-9)  # half-spaces describe the polygon
    dist = np.hypot(*(v - p[:2]).T)
    assert np.all(dist <= cfg.r_fov + 1e-9) or hull.outside  # inside the field of view
    assert hull.z_min == tube.z_min and hull.z_max == tube.z_max
    return poly


@st.composite
def tubes(draw) -> Tube:
    n = draw(st.integers(3, 6))
    heading = draw(st.floats(-math.pi, math.pi))
    pts = [np.zeros(2)]
    for _ in range(n):
        heading += draw(st.floats(-0.5, 0.5))  # bounded turning per segment
        length = draw(st.floats(1.5, 3.0))
        pts.append(pts[-1] + length * np.array([math.cos(heading), math.sin(heading)]))
    radii = [draw(st.floats(0.5, 1.4)) for _ in pts]
    try:
        return Tube.polyline(np.array(pts), radii, BAND, 0.4)
    except TubeGeometryError:
        assume(False)
        raise


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    tube=tubes(),
    u=st.floats(0.0, 1.0),
    lam=st.floats(0.01, 0.99),
    lane=st.floats(-1.0, 1.0),
    ahead=st.floats(0.0, 4.0),
)
def test_random_tubes_hull_invariants(tube: Tube, u: float, lam: float, lane: float, ahead: float):
    right, left = tube.chain_section(np.array([u * (tube.n - 1)]))
    p_xy = right[0] + lam * (left[0] - right[0])
    p = np.array([*p_xy, 1.2])
    task = AgentTask(lane, np.array([*tube.centreline[-1], 1.5]))
    s_goal = min(tube.project(p_xy) + ahead, tube.length)
    hull = build_hull(tube, p, task, s_goal, CFG, 3.0)
    _check_hull(tube, hull, p)
    assert hull.contains(p) and not hull.outside
    assert hull.tube_version == tube.version and hull.stamp == 3.0
    if not hull.is_final:
        assert tube.polygon().buffer(TOL).covers(shapely.Point(hull.subgoal[:2]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tube=tubes(), u=st.floats(0.0, 1.0), out=st.floats(0.05, 6.0), side=st.sampled_from([-1, 1]))
def test_agent_outside_gets_nearest_valid_region(tube: Tube, u: float, out: float, side: int):
    s = u * tube.length
    c, n = tube.point_at(s), tube.normal_at(s)
    p_xy = c + side * (float(tube.effective_radius_at(s)) + out) * n
    assume(not tube.contains(p_xy))
    task = AgentTask(0.0, np.array([*tube.centreline[-1], 1.5]))
    hull = build_hull(tube, np.array([*p_xy, 1.0]), task, tube.length, CFG, 0.0)
    assert hull.outside
    poly = _check_hull(tube, hull, p_xy)
    # the nearest valid region: about as close to the agent as the tube itself is
    assert poly.distance(shapely.Point(p_xy)) <= tube.polygon().distance(shapely.Point(p_xy)) + 0.1


def test_arc_hull_reaches_the_subgoal() -> None:
    tube = Tube.arc((0.0, 0.0), 3.0, 0.0, math.pi, 1.0, BAND, 0.4)
    task = AgentTask(0.3, np.array([*tube.centreline[-1], 1.5]))
    inside = 0
    for s in np.linspace(0.0, tube.length - 3.0, 20):
        p = np.array([*(tube.point_at(s) + 0.3 * tube.normal_at(s)), 1.0])
        hull = build_hull(tube, p, task, s + CFG.subgoal_lookahead, CFG, 0.0)
        _check_hull(tube, hull, p)
        inside += hull.contains(hull.subgoal[:2])
        # the hull reaches well ahead along the bend, not just the agent's own quadrangle
        assert max(tube.project(v) for v in hull.vertices) - s > 2.0
    assert inside == 20


def test_subgoal_lane_and_final_exit_slot() -> None:
    tube = Tube.straight((0.0, 0.0), (10.0, 0.0), 1.0, BAND, 0.4)
    slot = np.array([10.0, 0.5, 1.4])
    hull = build_hull(tube, np.array([2.0, 0.0, 1.0]), AgentTask(0.4, slot), 4.0, CFG, 0.0)
    assert np.allclose(hull.subgoal, [4.0, 0.4, 1.4]) and not hull.is_final
    wide = build_hull(tube, np.array([2.0, 0.0, 1.0]), AgentTask(5.0, slot), 4.0, CFG, 0.0)
    assert wide.subgoal[1] == pytest.approx(0.8 - CFG.goal_inset)  # lane clipped inside
    final = build_hull(tube, np.array([9.0, 0.0, 1.0]), AgentTask(0.4, slot), 10.0, CFG, 0.0)
    assert final.is_final and np.array_equal(final.subgoal, slot)


def test_blocked_section_caps_hull_and_subgoal() -> None:
    tube = Tube.straight((0.0, 0.0), (10.0, 0.0), 1.0, BAND, 0.4)
    task = AgentTask(0.0, np.array([10.0, 0.0, 1.5]))
    hull = build_hull(tube, np.array([2.0, 0.0, 1.0]), task, 4.0, CFG, 0.0, blocked=((3.5, 5.0),))
    assert hull.blocked
    assert hull.subgoal[0] == pytest.approx(3.5 - CFG.block_standoff)
    assert np.max(hull.vertices[:, 0]) <= 3.5 + 1e-9
    free = build_hull(tube, np.array([2.0, 0.0, 1.0]), task, 4.0, CFG, 0.0, blocked=((9.0, 9.5),))
    assert not free.blocked


def test_a_stretch_blocked_within_braking_distance_caps_the_hull_where_the_agent_can_stop() -> None:
    """At 1 m/s an agent needs 0.25 m to stop (brake_decel 2): a stretch that appears 0.1 m ahead
    of it, or grows back over it, caps its hull at its stopping point, not short of it; its
    sub-goal still holds before the stretch, so it brakes and backs out."""
    tube = Tube.straight((0.0, 0.0), (10.0, 0.0), 1.0, BAND, 0.4)
    task = AgentTask(0.0, np.array([10.0, 0.0, 1.5]))
    p, stop = np.array([3.4, 0.0, 1.0]), np.array([3.85, 0.0])
    for blocked in (((3.5, 5.0),), ((3.0, 5.0),)):  # ahead, and grown back over the agent
        hull = build_hull(tube, p, task, 5.0, CFG, 0.0, blocked=blocked, stop=stop)
        assert hull.blocked
        assert np.all(hull.A @ stop <= hull.b + 1e-9), blocked  # it can stop inside
        assert np.max(hull.vertices[:, 0]) <= 3.85 + CFG.section_spacing + 1e-9, blocked
        assert hull.subgoal[0] <= blocked[0][1] and hull.subgoal[0] < p[0] + 0.1, blocked
        _check_hull(tube, hull, p)
    # a stretch it can stop short of still caps the hull where the stretch begins
    hull = build_hull(tube, p, task, 5.0, CFG, 0.0, blocked=((4.5, 5.0),), stop=stop)
    assert np.max(hull.vertices[:, 0]) <= 4.5 + 1e-9


def test_an_agent_a_stretch_grew_over_leaves_it_away_from_the_obstacle() -> None:
    """Inside a blocked stretch, in its back half: with the obstacle behind it (two obstacles
    crossing side by side, the stretch of the one ahead grown back over it) it flies on out up to
    the next stretch; with the obstacle ahead it brakes and backs out; with none known it backs
    out, as from a stretch that grew back over it."""
    tube = Tube.straight((0.0, 0.0), (12.0, 0.0), 1.0, BAND, 0.4)
    task = AgentTask(0.0, np.array([12.0, 0.0, 1.5]))
    p, blocked = np.array([3.4, 0.0, 1.0]), ((3.0, 5.0), (7.0, 8.0))
    on = build_hull(tube, p, task, 5.4, CFG, 0.0, blocked, threats=[np.array([3.2, 0.9])])
    assert on.blocked and on.subgoal[0] == pytest.approx(5.4)
    assert 5.4 < np.max(on.vertices[:, 0]) <= 7.0 + 1e-9  # on out, short of the next stretch
    _check_hull(tube, on, p)
    for threats in ([np.array([4.5, -0.9])], []):
        back = build_hull(tube, p, task, 5.4, CFG, 0.0, blocked, threats=threats)
        assert back.subgoal[0] < p[0] and np.max(back.vertices[:, 0]) <= p[0] + CFG.section_spacing
        _check_hull(tube, back, p)


def test_few_vertices_still_hold_the_agent() -> None:
    tube = Tube.arc((0.0, 0.0), 2.0, 0.0, math.pi, 1.0, BAND, 0.4)
    cfg = HullConfig(max_vertices=3)
    task = AgentTask(0.0, np.array([*tube.centreline[-1], 1.5]))
    for s in np.linspace(0.0, tube.length, 15):
        for lat in (-0.75, 0.0, 0.75):
            p = np.array([*(tube.point_at(s) + lat * tube.normal_at(s)), 1.0])
            hull = build_hull(tube, p, task, min(s + 2.0, tube.length), cfg, 0.0)
            _check_hull(tube, hull, p, cfg)
            assert hull.contains(p)


@settings(max_examples=100, deadline=None)
@given(
    k=st.integers(4, 30),
    seed=st.integers(0, 10_000),
    m=st.integers(3, 8),
    fx=st.floats(-0.9, 0.9),
    fy=st.floats(-0.9, 0.9),
)
def test_simplify_shrinks_and_keeps_point(k: int, seed: int, m: int, fx: float, fy: float):
    rng = np.random.default_rng(seed)
    th = np.sort(rng.uniform(0.0, 2 * math.pi, k))
    verts = np.column_stack([2.0 * np.cos(th), np.sin(th)])
    poly = shapely.Polygon(verts).convex_hull
    assume(poly.area > 0.1)
    keep = np.array([fx * 1.4, fy * 0.7])
    assume(poly.contains(shapely.Point(keep)))
    ring = np.asarray(poly.exterior.coords)[:-1]
    out = simplify(ring[::-1] if not shapely.is_ccw(poly.exterior) else ring, m, [keep])
    small = shapely.Polygon(out)
    assert len(out) <= max(m, 3)
    assert poly.buffer(1e-9).covers(small)
    assert small.buffer(1e-9).covers(shapely.Point(keep))


def _walk(tube: Tube, task: AgentTask, speed: float, h: float, t_end: float):
    mgr = HullManager(1, task, CFG)
    s, out = 0.2, []
    for k in range(round(t_end / h)):
        t = k * h
        p = np.array([*(tube.point_at(s) + task.lane * tube.normal_at(s)), 1.5])
        hull, trig = mgr.update(t, p, tube, False)
        _check_hull(tube, hull, p) if trig else None
        out.append((t, s, hull, trig, mgr.goal_station))
        s = min(s + speed * h, tube.length)
    return out


def test_subgoal_advances_monotonically_to_exit_slot() -> None:
    tube = Tube.s_bend((0.0, 0.0), 12.0, 2.0, 1.0, BAND, 0.4)
    slot = np.array([*tube.centreline[-1], 1.5])
    log = _walk(tube, AgentTask(-0.3, slot), 0.5, 0.2, 40.0)
    stations = [g for *_, g in log]
    assert all(b >= a for a, b in itertools.pairwise(stations))
    goals = [tube.project(hull.subgoal[:2]) for _, _, hull, trig, _ in log if trig]
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(goals))
    triggers = [trig for *_, trig, _ in log if trig]
    assert triggers[0] == "init" and triggers.count("task") >= 5
    last = log[-1][2]
    assert last.is_final and np.array_equal(last.subgoal, slot)


def test_time_and_obstacle_triggers() -> None:
    tube = Tube.straight((0.0, 0.0), (10.0, 0.0), 1.0, BAND, 0.4)
    mgr = HullManager(0, AgentTask(0.0, np.array([10.0, 0.0, 1.5])), CFG)
    p = np.array([2.0, 0.0, 1.0])
    seen = [mgr.update(round(k * 0.2, 10), p, tube, False)[1] for k in range(12)]
    assert seen[0] == "init"
    assert seen[5] == "time" and seen[10] == "time"  # older than t_max = 1 s
    assert all(s is None for i, s in enumerate(seen) if i not in (0, 5, 10))
    assert mgr.update(2.6, p, tube, True)[1] == "obstacle"
    hull, trig = mgr.update(2.8, np.array([3.6, 0.0, 1.0]), tube, False)  # near the sub-goal
    assert trig == "task" and hull.subgoal[0] > 4.0


def test_inner_corner_hull_holds_the_way_ahead_and_the_stopping_point() -> None:
    """On the inner wall just before a corner, the hull is a wall-aligned region, not a diagonal
    sliver: it holds the agent, its stopping point and real area; the invariants still hold."""
    tube = Tube.polyline(
        np.array([[0.0, 0.65], [3.15, 0.65], [3.15, 3.15], [0.2, 3.15]]), 0.65, (0.9, 1.2), 0.4
    )
    p = np.array([2.72, 2.5, 1.05])  # east leg, on the inner wall 0.2 m before the left turn
    stop = np.array([2.75, 2.7])  # flying north
    task = AgentTask(0.0, np.array([0.45, 3.15, 1.05]))
    s_goal = tube.project(p[:2]) + CFG.subgoal_lookahead
    hull = build_hull(tube, p, task, s_goal, CFG, 0.0, stop=stop)
    poly = _check_hull(tube, hull, p)
    assert poly.buffer(1e-9).covers(shapely.Point(stop))
    assert poly.area > 1.0  # the chord-parallel cut alone left a sliver of about 0.13 m^2


def test_a_hull_round_a_bend_with_a_dented_outer_wall_holds_the_subgoal() -> None:
    """tests/scenarios/gen-bottleneck-197.toml, agent 8 at the start of the neck's left arc: the
    outer wall has a 1.6 cm dent where the line meets the arc. A supporting line of the whole
    outer wall is a chord of the arc and cut the hull down to a sliver 0.63 m short of the
    sub-goal; the agent stopped at its edge for good (the QP was optimal there)."""
    from pathlib import Path

    from swarm_runtime.config.scenario import resolve
    from tube_service.layout import build_layout

    scenario = resolve(Path(__file__).parent / "scenarios" / "gen-bottleneck-197.toml")
    layout = build_layout(scenario)
    tube, task = layout.tube, layout.tasks[8]
    p = np.array([2.11, 6.54, 0.99])
    hull = build_hull(tube, p, task, 7.14, scenario.tube.hull, 41.8)
    poly = _check_hull(tube, hull, p, scenario.tube.hull)
    assert not hull.is_final
    assert poly.buffer(1e-9).covers(shapely.Point(hull.subgoal[:2]))


def test_an_agent_stalled_at_its_hulls_edge_gets_a_sub_goal_it_can_reach() -> None:
    """Before an inner corner the sub-goal 2 m ahead is round the corner, outside the hull; an
    agent that stays where it is for STALL_TIME (the QP optimal at the hull's edge nearest the
    sub-goal) gets one pulled back along the tube until its hull holds it."""
    from tube_service.hull import STALL_TIME

    tube = Tube.polyline(
        np.array([[0.0, 0.65], [3.15, 0.65], [3.15, 3.15], [0.2, 3.15]]), 0.65, (0.9, 1.2), 0.4
    )
    p = np.array([2.8, 1.9, 1.05])
    mgr = HullManager(0, AgentTask(-0.3, np.array([0.45, 3.15, 1.05])), CFG)
    hull, trig = mgr.update(0.0, p, tube, False)
    assert trig == "init" and not hull.contains(hull.subgoal[:2])
    at = p + np.array([0.02, 0.0, 0.0])  # it stays (within STALL_DISTANCE)
    t, triggers = 0.0, {}
    while t < STALL_TIME + CFG.t_max and "stalled" not in triggers.values():
        t = round(t + 0.2, 6)
        hull, triggers[t] = mgr.update(t, at, tube, False)
    stalled_at = [k for k, v in triggers.items() if v == "stalled"]
    assert stalled_at and stalled_at[0] >= STALL_TIME - 1e-9  # not before it stayed that long
    assert "time" in triggers.values()  # ordinary rebuilds before it
    assert hull.contains(hull.subgoal[:2])
    assert tube.project(hull.subgoal[:2]) > tube.project(at[:2])  # still ahead of it
    _check_hull(tube, hull, at)
