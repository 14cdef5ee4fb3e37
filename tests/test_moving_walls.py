"""Tube keeping while the walls move: the look-ahead never ignores a wall's move, walls change
speed no faster than agents can follow, a blocked stretch covers where the obstacle is going,
and a hull that drifts with the walls is checked against the tube now and then and is planned
with step by step.

Each test uses an obstacle that the generated battery found to push agents out of the tube
(tests/scenarios/s-tube-crossing-obstacle.toml flies the whole case: tests/test_obstacle_flight).
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.config.tube import ElasticConfig, HullConfig
from swarm_runtime.convert import hull_from_msg, hull_to_msg
from swarm_runtime.geometry import HullConstraint
from swarm_runtime.messages import decode, encode
from swarm_runtime.obstacles import Obstacle
from tube_service.elastic import ElasticTube
from tube_service.hull import AgentTask, HullManager
from tube_service.tube import Tube

BAND = (0.9, 1.1)
H = 0.2
LOOKAHEAD = 2 * H


def _s_tube() -> Tube:
    """The new user's S-tube (tests/scenarios/s-tube-crossing-obstacle.toml)."""
    pts = [[0.0, 0.0], [5.0, 0.0], [9.0, 3.0], [12.0, 3.0], [16.0, 0.0], [21.0, 0.0]]
    return Tube.polyline(np.array(pts), np.array([1.1, 1.1, 0.8, 0.8, 1.1, 1.1]), BAND, 0.4)


def _crossing() -> Obstacle:
    """0.3 m obstacle across the second bend at 0.4 m/s: it pushes the tube one way, crosses
    its centreline, and the tube turns over to the other side."""
    path = np.array([[15.5, 3.5], [15.5, -3.5]])
    return Obstacle(0, "circle", (0.3, 0.3), 2.0, path=path, speed=0.4, t_start=0.0)


def _fly(el: ElasticTube, obstacles: list[Obstacle], seconds: float, t0: float = 0.0):
    for k in range(round(seconds / H)):
        yield t0 + k * H, el.step(t0 + k * H, H, obstacles)


def test_the_look_ahead_never_ignores_a_wall_that_moves() -> None:
    """While the tube turns over, the look-ahead tube is inside the tube of now and leaves out
    most of what the walls sweep over the look-ahead (its sections follow the nominal normals,
    the bent tube's tilt: not all); it is never the tube of now while a wall moves."""
    el = ElasticTube(_s_tube(), ElasticConfig())
    moving, swept_area, kept_area = 0, 0.0, 0.0
    for _ in _fly(el, [_crossing()], 24.0):
        ahead = el.ahead(LOOKAHEAD)
        motion = el.motion(LOOKAHEAD)
        assert el.tube.covers(ahead.polygon(True))
        if motion is None or float(np.max(np.abs(motion.velocities))) < 0.05:
            continue
        moving += 1
        assert ahead is not el.tube
        swept = el.tube.polygon(True).difference(motion.later.polygon(True).buffer(1e-6))
        swept_area += swept.area
        kept_area += ahead.polygon(True).intersection(swept).area
    assert moving > 20 and el.ahead_fallbacks == 0
    assert kept_area < 0.25 * swept_area, (kept_area, swept_area)


def test_walls_change_speed_no_faster_than_wall_accel() -> None:
    """With wall_accel set (off by default), the obstacle pushes and stops: every centreline
    point's speed changes by at most wall_accel per second, and never exceeds v_shift."""
    cfg = ElasticConfig(wall_accel=1.0)
    stops = Obstacle(0, "circle", (0.35, 0.35), 2.0, path=np.array([[10.0, 3.5], [10.0, 0.3]]),
                     speed=0.45)  # fmt: skip
    el = ElasticTube(Tube.straight((0.0, 0.0), (20.0, 0.0), 1.0, BAND, 0.4), cfg)
    before = np.zeros(el.nominal.n)
    peak = 0.0
    for _, _res in _fly(el, [stops], 16.0):
        assert np.all(np.abs(el.velocity) <= cfg.v_shift + 1e-9)
        assert np.all(np.abs(el.velocity - before) <= cfg.wall_accel * H + 1e-9)
        peak = max(peak, float(np.max(np.abs(el.velocity))))
        before = el.velocity.copy()
    assert peak > 0.3  # the tube did move, and fast


def test_a_blocked_stretch_covers_where_the_obstacle_is_going() -> None:
    """An obstacle coming along the tube towards the agents: the stretch is blocked as far as
    it will be within predict_horizon, so an agent holding before it is not overtaken."""
    cfg = ElasticConfig()
    nominal = Tube.straight((0.0, 0.0), (20.0, 0.0), 0.8, BAND, 0.4)
    # on the centreline, coming back down the tube at 0.5 m/s: no bend clears it
    ob = Obstacle(0, "circle", (0.4, 0.4), 2.0, path=np.array([[14.0, 0.0], [4.0, 0.0]]),
                  speed=0.5)  # fmt: skip
    el = ElasticTube(nominal, cfg)
    res = el.step(0.0, H, [ob])
    (lo, hi), *_ = res.blocked
    body = 0.4 + 0.5 * nominal.r_safe
    ahead = 0.5 * cfg.predict_horizon
    assert lo <= 14.0 - body - ahead + 0.3  # where it will be, give or take a section
    assert hi >= 14.0 + body - 0.3


def test_a_drifting_hull_is_in_the_tube_now_and_moved_in_the_tube_then() -> None:
    """Agents across the tube as it turns over: where a drifting hull is sent, it lies in the
    tube now and, moved by drift * drift_for, in the tube the elastic model predicts then; its
    sub-goal is in it. Still hulls are in the look-ahead tube."""
    el = ElasticTube(_s_tube(), ElasticConfig())
    cfg = HullConfig()
    drifting = 0
    for t, _res in _fly(el, [_crossing()], 24.0):
        motion = el.motion(LOOKAHEAD)
        ahead = el.ahead(LOOKAHEAD)
        for lateral in (-0.5, 0.0, 0.5):
            s = 17.0
            p_xy = el.tube.point_at(s) + lateral * el.tube.normal_at(s)
            slot = np.array([20.5, 0.0, 1.0])
            mgr = HullManager(0, AgentTask(0.0, slot), cfg)
            hull, _ = mgr.update(t, np.array([*p_xy, 1.0]), ahead, False, (), None, motion)
            region = shapely.Polygon(hull.vertices)
            if not np.any(hull.drift):
                assert ahead.covers(region) or hull.outside
                continue
            drifting += 1
            assert hull.drift_for == pytest.approx(LOOKAHEAD)
            assert motion is not None and el.tube.covers(region)
            moved = shapely.Polygon(hull.vertices + hull.drift * hull.drift_for)
            assert motion.later.covers(moved)
    assert drifting > 10


def test_the_planner_keeps_each_step_in_the_hull_where_it_has_drifted() -> None:
    """A hull drifting +y at 0.5 m/s for 0.4 s: the plan's points at t + kh lie in the hull
    moved by 0.5 min(kh, 0.4), and the plan follows it (the still hull would hold it back)."""
    from agents.planner import PlanInput, Planner

    box_a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    box_b = np.array([3.0, 1.0, 0.0, 0.3])  # x in [-1, 3], y in [-0.3, 0]: the agent at the top
    drift = np.array([0.0, 0.5])
    hull = HullConstraint(A=box_a, b=box_b, z_min=0.5, z_max=1.5,
                          subgoal=np.array([2.0, -0.1, 1.0]), stamp=0.0,
                          vertices=np.array([[-1, -0.3], [3, -0.3], [3, 0], [-1, 0]], float),
                          drift=drift, drift_for=0.4)  # fmt: skip
    planner = Planner(0, PlannerConfig(tube_margin=0.0, announce_first_step=False))
    state = np.array([0.0, -0.05, 1.0, 0.0, 0.0, 0.0])
    out = planner.step(PlanInput(t=0.0, state=state, hull=hull, neighbours=[], u_prev=np.zeros(3)))
    assert out.diag.rung == 1, out.diag.status
    times = 0.2 * np.arange(1, out.positions.shape[0] + 1)
    for k, p in enumerate(out.positions):
        shift = drift * min(times[k], 0.4)
        assert np.all(box_a @ (p[:2] - shift) <= box_b + 2e-3), (k, p)
    assert out.positions[-1][1] > 0.05  # it went up with the hull, past the still hull's top


def test_drift_is_on_the_wire_and_checked() -> None:
    hull = HullConstraint(A=np.eye(2), b=np.ones(2), z_min=0.5, z_max=1.5,
                          subgoal=np.zeros(3), stamp=2.0, drift=np.array([0.3, -0.2]),
                          drift_for=0.4)  # fmt: skip
    msg = hull_to_msg(hull, 0, 2_000_000_000, 1)
    back = hull_from_msg(decode(type(msg), encode(msg)))
    assert np.array_equal(back.drift, hull.drift) and back.drift_for == 0.4
    assert np.allclose(back.shift_at(2.1), [0.03, -0.02])
    assert np.allclose(back.shift_at(9.0), [0.12, -0.08])
    assert np.array_equal(back.shift_at(1.0), [0.0, 0.0])


def test_a_hull_is_cut_clear_of_where_an_obstacle_will_be() -> None:
    """A hull reaching into an obstacle's keep-out (its footprint over the prediction horizon,
    plus r'/2) is cut along the region's tangent facing the agent: nothing of it is left in the
    region, drifted or not, the agent is still in it, and the hull says blocked."""
    from tube_service.hull_cuts import clear_of

    verts = np.array([[0.0, -1.0], [4.0, -1.0], [4.0, 1.0], [0.0, 1.0]])
    a = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    hull = HullConstraint(A=a, b=np.array([1.0, 4.0, 1.0, 0.0]), z_min=0.5, z_max=1.5,
                          subgoal=np.array([3.0, 0.0, 1.0]), vertices=verts,
                          drift=np.array([0.0, 0.3]), drift_for=0.4)  # fmt: skip
    ob = Obstacle(0, "circle", (0.3, 0.3), 2.0, path=np.array([[3.0, 2.0], [3.0, -2.0]]), speed=0.5)
    region = shapely.convex_hull(shapely.union(ob.footprint(0.0), ob.footprint(1.0))).buffer(0.2)
    agent = np.array([1.0, 0.0])
    cut = clear_of(hull, agent, [region], max_vertices=8)
    poly = shapely.Polygon(cut.vertices)
    assert poly.intersection(region).area < 1e-9 and poly.area > 1.0
    moved = shapely.Polygon(cut.vertices + cut.drift * cut.drift_for)
    assert moved.intersection(region).area < 1e-9
    assert cut.contains(agent) and cut.blocked and np.array_equal(cut.drift, hull.drift)
    assert np.all(cut.A @ cut.vertices.T <= cut.b[:, None] + 1e-9)
    far = shapely.Point(10.0, 10.0).buffer(0.5)  # nowhere near: the hull is untouched
    assert clear_of(hull, agent, [far], max_vertices=8) is hull


def test_a_twisted_quadrangle_does_not_crash_the_blocked_stretch() -> None:
    """tests/scenarios/gen-crossing-122.toml with the wall-acceleration bound: the tube deforms
    until one of its quadrangles twists (self-intersects), and GEOS raised a TopologyException
    inside the blocked-stretch test, which ended the flight (the battery's one crash)."""
    from pathlib import Path

    from swarm_runtime.config.scenario import resolve
    from swarm_runtime.world import obstacles_from_scenario
    from tube_service.layout import build_layout

    path = Path(__file__).parent / "scenarios" / "gen-crossing-122.toml"
    s = resolve(path, ["tube.elastic.wall_accel=1.0"])
    el = ElasticTube(build_layout(s).tube, s.tube.elastic)
    obstacles = obstacles_from_scenario(s)
    h = s.planner.h
    for k in range(round(s.run.duration / h)):
        el.step(k * h, h, obstacles)
    assert el.tube.polygon(True).is_valid
