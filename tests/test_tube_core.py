"""TubeServiceCore: elastic tube plus per-agent hulls, stepped like the service does."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from swarm_runtime.config.tube import ElasticConfig, TubeConfig
from swarm_runtime.obstacles import Obstacle
from tube_service.core import TubeServiceCore, queue_starts
from tube_service.hull import AgentTask
from tube_service.tube import Tube, paper_dynamic_tube

H = 0.2


def _agents(tube: Tube, n: int) -> tuple[np.ndarray, dict[int, AgentTask]]:
    lanes = (-0.4, 0.0, 0.4)
    s = np.linspace(0.5, tube.length - 4.0, n)
    end = tube.centreline[-1]
    return s, {i: AgentTask(lanes[i % 3], np.array([*end, 1.5])) for i in range(n)}


def test_paper_scenario_hulls_follow_the_deforming_tube() -> None:
    nominal, obstacles = paper_dynamic_tube()
    s, tasks = _agents(nominal, 12)
    core = TubeServiceCore(nominal, tasks, TubeConfig())
    seen: dict[str, int] = {}
    for k in range(round(40.0 / H)):
        t = k * H
        tube = core.tube
        pos = {
            i: np.array([*(tube.point_at(s[i]) + task.lane * tube.normal_at(s[i])), 1.5])
            for i, task in tasks.items()
        }
        up = core.step(t, H, pos, obstacles)
        assert set(up.hulls) == set(tasks)
        if k == 0:
            assert up.triggers == dict.fromkeys(tasks, "init")
        eff = up.tube.polygon(True).buffer(1e-6)
        for aid, why in up.triggers.items():
            hull = up.hulls[aid]
            seen[why] = seen.get(why, 0) + 1
            assert hull.stamp == t and hull.tube_version == up.tube.version
            assert eff.covers(shapely.Polygon(hull.vertices))
            assert hull.contains(pos[aid]) or hull.outside
        # a hull not rebuilt this step is at most `rebuild_shift` off the current tube
        for aid, hull in up.hulls.items():
            if aid not in up.triggers:
                out = shapely.Polygon(hull.vertices).difference(up.tube.polygon(True))
                assert out.area < 0.05 * shapely.Polygon(hull.vertices).area
        s = np.minimum(s + 0.3 * H, up.tube.length - 0.1)
    assert seen.get("obstacle", 0) > 0 and seen.get("task", 0) > 0 and seen.get("time", 0) > 0
    assert not up.blocked


def test_agent_without_task_gets_a_default_one() -> None:
    tube = Tube.straight((0.0, 0.0), (10.0, 0.0), 1.0, (0.5, 2.5), 0.4)
    core = TubeServiceCore(tube, {}, TubeConfig())
    up = core.step(0.0, H, {7: np.array([1.0, 0.2, 1.0])}, [])
    assert up.triggers == {7: "init"} and core.default_tasks == 1
    assert up.hulls[7].contains(np.array([1.0, 0.2, 1.0]))
    assert not up.changed and up.tube is tube


def test_stationary_agents_rebuild_on_time_only() -> None:
    tube = Tube.straight((0.0, 0.0), (10.0, 0.0), 1.0, (0.5, 2.5), 0.4)
    core = TubeServiceCore(tube, {0: AgentTask(0.0, np.array([10.0, 0.0, 1.5]))}, TubeConfig())
    whys = [
        core.step(round(k * H, 9), H, {0: np.array([1.0, 0.0, 1.0])}, []).triggers
        for k in range(11)
    ]
    assert [w.get(0) for w in whys if w] == ["init", "time", "time"]


def test_walls_are_looked_ahead_by_planning_steps_when_updates_come_faster() -> None:
    """Under the wall clock the service may update twice a step (wall_updates_per_step): the
    walls' look-ahead stays `wall_lookahead_steps` planning steps, not as many updates."""
    nominal, obstacles = paper_dynamic_tube()
    _, tasks = _agents(nominal, 3)
    asked: dict[str, list[float]] = {"fast": [], "lockstep": []}
    for name, planning_step in (("fast", H), ("lockstep", None)):
        core = TubeServiceCore(nominal, tasks, TubeConfig(), planning_step=planning_step)
        real = core.elastic.ahead
        core.elastic.ahead = lambda s, real=real, name=name: asked[name].append(s) or real(s)
        pos = {i: np.array([*nominal.point_at(1.0 + i), 1.5]) for i in tasks}
        for k in range(4):
            core.step(k * H / 2, H / 2, pos, obstacles)
    lookahead = TubeConfig().hull.wall_lookahead_steps
    assert set(asked["fast"]) == {lookahead * H}
    assert set(asked["lockstep"]) == {lookahead * H / 2}


def test_a_blocked_stretch_growing_back_over_an_agent_stops_it_and_backs_it_out() -> None:
    """A blocked stretch can grow backwards past a holding agent (13.30 -> 13.02 with the
    agent at 13.09): a hull capped only by a stretch starting ahead would lose its cap. Here a
    wall across the whole tube comes towards an agent that stays put: while the stretch starts
    ahead the hull ends at it, and once it reaches over the agent the hull ends at the agent's
    own section and the sub-goal lies behind it, out of the stretch, while the agent is in its
    back half; in the front half (the wall has mostly passed it) it may fly on out forwards."""
    tube = Tube.straight((0.0, 0.0), (12.0, 0.0), 1.0, (0.5, 2.5), 0.4)
    task = AgentTask(0.0, np.array([12.0, 0.0, 1.5]))
    rigid = ElasticConfig(max_offset=1e-3)  # the wall spans the tube: nothing to bend around
    core = TubeServiceCore(tube, {0: task}, TubeConfig(elastic=rigid))
    wall = Obstacle(0, "box", (0.3, 2.0), 2.0, path=np.array([[8.5, 0.0]]), velocity=(-0.4, 0.0))
    p = np.array([6.0, 0.0, 1.5])
    seen = {"ahead": 0, "over": 0}
    for k in range(round(8.0 / H)):
        up = core.step(round(k * H, 9), H, {0: p}, [wall])
        hull = up.hulls[0]
        reach = max(float(v[0]) for v in hull.vertices)  # straight tube along x: s = x
        over = [b for b in up.blocked if b[0] <= p[0] <= 0.5 * (b[0] + b[1])]  # its back half
        ahead = [b for b in up.blocked if b[0] > p[0]]
        if over:
            seen["over"] += 1
            assert hull.blocked and reach <= p[0] + 0.02, (k, up.blocked, reach)
            back = max(over[0][0] - 0.5, p[0] - 1.0)  # block_standoff 0.5, look_behind 1.0
            assert hull.subgoal[0] == pytest.approx(back, abs=0.02), (k, up.blocked)
        elif ahead:
            seen["ahead"] += 1
            assert reach <= min(b[0] for b in ahead) + 0.02, (k, up.blocked, reach)
        assert hull.contains(p)
    assert seen["ahead"] > 0 and seen["over"] > 0


def test_agents_queue_in_rows_with_room_before_a_blocked_stretch() -> None:
    # effective width 2 x 0.8 m: three abreast at 0.6 m, rows 0.6 m apart back from the stretch
    tube = Tube.straight((0.0, 0.0), (30.0, 0.0), 1.0, (0.5, 2.5), 0.4)
    blocked = ((20.0, 21.0), (25.0, 26.0))
    far = {aid: 5.0 + 0.1 * aid for aid in range(9)}  # nine agents far back, aid 8 nearest
    starts = queue_starts(tube, {**far, 30: 20.5, 31: 23.0}, blocked, 0.6, 0.5)
    rows = {aid: starts[aid][0][0] for aid in far}
    assert [rows[a] for a in (8, 7, 6)] == [20.0, 20.0, 20.0]
    assert [rows[a] for a in (5, 4, 3)] == pytest.approx([19.4] * 3)
    assert [rows[a] for a in (2, 1, 0)] == pytest.approx([18.8] * 3)
    assert all(starts[a][1] == (25.0, 26.0) for a in far)  # the stretches beyond are unchanged
    assert 30 not in starts  # inside a stretch: it leaves by the nearer edge as before
    assert starts[31] == ((20.0, 21.0), (25.0, 26.0))  # the first in the next queue: as it was
    # one already past its row holds where it is, with block_standoff to brake in
    close = queue_starts(tube, {0: 19.9, 1: 19.8, 2: 19.7, 3: 19.6}, blocked, 0.6, 0.5)
    assert close[3][0][0] == pytest.approx(20.0)  # 19.6 + 0.5, no further than the stretch
    close = queue_starts(tube, {0: 19.9, 1: 19.8, 2: 19.7, 3: 19.2}, blocked, 0.6, 0.5)
    assert close[3][0][0] == pytest.approx(19.7)
    assert queue_starts(tube, far, blocked, 0.0, 0.5) == {}  # spacing 0: packed, as the paper


def _wall_coming(yield_to_agents: bool, y: float = 0.7) -> list[bool]:
    """An agent standing at the wall an obstacle pushes the tube towards: per update, whether
    its hull holds it."""
    tube = Tube.straight((0.0, 0.0), (24.0, 0.0), 1.0, (0.5, 2.5), 0.4)
    ob = Obstacle(0, "circle", (0.4, 0.4), 3.0, path=np.array([[12.0, 6.0]]), velocity=(0.0, -0.3))
    tasks = {0: AgentTask(0.0, np.array([24.0, y, 1.5]))}
    cfg = TubeConfig(elastic=ElasticConfig(yield_to_agents=yield_to_agents))
    core = TubeServiceCore(tube, tasks, cfg)
    p = np.array([12.0, y, 1.5])
    held = []
    for k in range(round(20.0 / H)):
        up = core.step(k * H, H, {0: p}, [ob])
        held.append(up.hulls[0].contains(p[:2]) and not up.hulls[0].outside)
    return held


def test_an_agent_the_wall_waits_for_keeps_a_hull_that_holds_it() -> None:
    # walls that do not yield: the look-ahead tube leaves the agent outside its hull
    assert not all(_wall_coming(False))
    # walls that yield: the hull is built as far ahead as still holds the agent
    assert all(_wall_coming(True))
