"""Elastic reconstruction: the rules of docs/METHOD.md, "Elastic reconstruction", checked at every
update."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import shapely

from swarm_runtime.config import scenario as scenarios
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.config.tube import ElasticConfig
from swarm_runtime.obstacles import Obstacle
from tube_service.elastic import ElasticTube
from tube_service.layout import build_layout
from tube_service.tube import Tube, paper_dynamic_tube

SCENARIOS = Path(__file__).parent / "scenarios"
BAND = (0.5, 2.5)
H = 0.2


def _intrusion_covered(tube: Tube, ob: Obstacle, t: float, blocked) -> bool:
    """Footprint + r'/2 is out of the effective tube, or its overlap lies in blocked sections."""
    overlap = tube.polygon(True).intersection(ob.footprint(t).buffer(0.5 * tube.r_safe))
    if overlap.area <= 1e-8:
        return True
    s = [tube.project(c) for c in shapely.get_coordinates(overlap)]
    return all(any(a - 1e-6 <= x <= b + 1e-6 for a, b in blocked) for x in s)


def _run(nominal: Tube, obstacles, t_end: float, cfg: ElasticConfig | None = None):
    """Step the elastic tube and assert the per-update rules; return the per-step log."""
    cfg = cfg or ElasticConfig()
    el = ElasticTube(nominal, cfg)
    prev = el.tube
    log = []
    for k in range(round(t_end / H)):
        t = k * H
        res = el.step(t, H, obstacles)
        tube = res.tube
        c = tube.centreline
        assert np.array_equal(c[0], nominal.centreline[0])  # both ends fixed
        assert np.array_equal(c[-1], nominal.centreline[-1])
        assert np.array_equal(tube.radii, nominal.radii)  # R_tube unchanged
        assert np.array_equal(tube.effective_radii, nominal.effective_radii)
        move = np.hypot(*(c - prev.centreline).T)
        assert move.max() <= cfg.v_shift * H + 1e-12  # no jumps
        assert res.max_shift == pytest.approx(move.max(), abs=1e-12)
        assert res.changed == (tube is not prev)
        assert tube.version == prev.version + (1 if res.changed else 0)
        for ob in obstacles:
            assert _intrusion_covered(tube, ob, t, res.blocked)
        log.append((t, res))
        prev = tube
    return el, log


def test_obstacle_crossing_the_tube() -> None:
    nominal = Tube.straight((0.0, 0.0), (24.0, 0.0), 1.0, BAND, 0.4)
    ob = Obstacle(0, "circle", (0.4, 0.4), 3.0, path=np.array([[12.0, 6.0]]), velocity=(0.0, -0.3))
    el, log = _run(nominal, [ob], 70.0)
    offsets_seen = max(np.abs(res.tube.centreline[:, 1]).max() for _, res in log)
    assert offsets_seen > 1.0  # it did bend out of the way
    # waypoints away from the obstacle's path stay exactly nominal at every update
    far = np.abs(nominal.centreline[:, 0] - 12.0) > 9.0
    for _, res in log:
        assert np.array_equal(res.tube.centreline[far], nominal.centreline[far])
    # the tube never folds and the obstacle passes through it only while it is reported blocked
    assert any(res.blocked for _, res in log)
    # afterwards: exactly nominal again, within bounded time of the obstacle leaving
    t_gone = next(t for t, _ in log if ob.position_at(t)[1] < -(1.0 + 1.5 + 0.4))
    back = next(
        t
        for t, res in log
        if t > t_gone and np.array_equal(res.tube.centreline, nominal.centreline)
    )
    assert back - t_gone < 15.0
    assert all(not res.changed for t, res in log if t > back)
    assert el.fold_rejections == 0


def test_ellipse_crossing_a_curved_tube() -> None:
    nominal = Tube.arc((0.0, 0.0), 8.0, -0.8, 0.8, 1.0, BAND, 0.4)
    ob = Obstacle(
        1,
        "ellipse",
        (0.6, 0.35),
        3.0,
        heading=0.4,
        path=np.array([[12.0, 0.5]]),
        velocity=(-0.3, 0.0),
    )
    _, log = _run(nominal, [ob], 80.0)
    assert np.array_equal(log[-1][1].tube.centreline, nominal.centreline)


def test_paper_scenario_is_cleared_without_blocking() -> None:
    nominal, obstacles = paper_dynamic_tube()
    el, log = _run(nominal, obstacles, 60.0)
    assert all(not res.blocked for _, res in log)  # the geometry allows: the push is enough
    assert max(np.abs(el.nominal.centreline - res.tube.centreline).max() for _, res in log) > 0.5
    assert np.array_equal(log[-1][1].tube.centreline, nominal.centreline)


def test_deformation_starts_at_the_threshold() -> None:
    nominal = Tube.straight((0.0, 0.0), (12.0, 0.0), 1.0, BAND, 0.4)
    cfg = ElasticConfig(deform_threshold=1.5, predict_horizon=0.0)

    def bent(gap: float) -> bool:
        # a still circle whose edge is `gap` from the nominal tube wall (R = 1)
        ob = Obstacle(0, "circle", (0.3, 0.3), 3.0, path=np.array([[6.0, 1.0 + 0.3 + gap]]))
        return ElasticTube(nominal, cfg).step(0.0, H, [ob]).changed

    assert not bent(1.6)
    assert bent(1.4)


def test_obstacle_below_the_band_is_ignored() -> None:
    nominal = Tube.straight((0.0, 0.0), (12.0, 0.0), 1.0, BAND, 0.4)
    low = Obstacle(0, "box", (0.5, 0.5), 0.4, path=np.array([[6.0, 0.0]]))
    res = ElasticTube(nominal, ElasticConfig()).step(0.0, H, [low])
    assert not res.changed and not res.blocked


def test_blocked_when_no_deformation_can_clear() -> None:
    nominal = Tube.straight((0.0, 0.0), (12.0, 0.0), 1.0, BAND, 0.4)
    wall = Obstacle(0, "box", (0.5, 4.0), 3.0, path=np.array([[6.0, 0.0]]))  # wider than max_offset
    _, log = _run(nominal, [wall], 6.0)
    blocked = log[-1][1].blocked
    assert blocked and blocked[0][0] < 6.0 < blocked[-1][1]
    at_end = Obstacle(1, "circle", (0.3, 0.3), 3.0, path=np.array([[0.0, 0.3]]))  # fixed end
    _, log = _run(nominal, [at_end], 6.0)
    assert log[-1][1].blocked and log[-1][1].blocked[0][0] == 0.0


def test_fast_obstacle_respects_v_shift_and_reports_lag() -> None:
    nominal = Tube.straight((0.0, 0.0), (16.0, 0.0), 1.0, BAND, 0.4)
    fast = Obstacle(0, "circle", (0.3, 0.3), 3.0, path=np.array([[8.0, 4.0]]), velocity=(0.0, -2.0))
    _, log = _run(nominal, [fast], 10.0, ElasticConfig(predict_horizon=0.0))
    assert any(res.blocked for _, res in log)


def test_relaxation_is_monotone_and_bounded() -> None:
    nominal = Tube.straight((0.0, 0.0), (12.0, 0.0), 1.0, BAND, 0.4)
    cfg = ElasticConfig()
    el = ElasticTube(nominal, cfg)
    ob = Obstacle(0, "circle", (0.4, 0.4), 3.0, path=np.array([[6.0, 1.0]]))
    for k in range(30):
        el.step(k * H, H, [ob])
    peak = np.abs(el.offset).max()
    assert peak > 0.4  # centreline pushed to y <= 1.0 - (0.4 + 0.8 + 0.2 + 0.05)
    mags = []
    for k in range(30, 130):
        el.step(k * H, H, [])
        mags.append(np.abs(el.offset).max())
    assert all(b <= a for a, b in itertools.pairwise(mags))
    assert mags[-1] == 0.0 and np.array_equal(el.tube.centreline, nominal.centreline)
    # exponential spring plus snap: back within log(peak / snap) / rate (+ one step)
    t_back = H * (1 + next(i for i, m in enumerate(mags) if m == 0.0))
    assert t_back <= np.log(peak / cfg.snap_tolerance) / cfg.restore_rate + 2 * H


def test_look_ahead_tube_is_what_stays_admissible() -> None:
    """`ahead(T)` lies inside the tube of now and misses much less of the tube T later than the
    tube of now does (the target is extrapolated at its last rate, so a change of that rate is
    not foreseen), and is the current tube while nothing moves."""
    nominal = Tube.straight((0.0, 0.0), (24.0, 0.0), 1.0, BAND, 0.4)
    ob = Obstacle(0, "circle", (0.4, 0.4), 3.0, path=np.array([[12.0, 4.0]]), velocity=(0.0, -0.3))
    el = ElasticTube(nominal, ElasticConfig())
    lookahead = 2 * H
    assert el.ahead(lookahead) is el.tube  # before any update nothing moves
    shrank, miss_ahead, miss_now = 0, 0.0, 0.0
    for k in range(round(14.0 / H)):
        el.step(k * H, H, [ob])
        ahead = el.ahead(lookahead)
        assert el.tube.covers(ahead.polygon(True))
        steps = round(lookahead / H)
        later = ElasticTube(nominal, ElasticConfig())  # replay to T later, exactly
        for j in range(k + 1 + steps):
            later.step(j * H, H, [ob])
        there = later.tube.polygon(True).buffer(1e-6)
        a = ahead.polygon(True).difference(there).area
        b = el.tube.polygon(True).difference(there).area
        assert a <= b + 1e-9
        miss_ahead, miss_now = miss_ahead + a, miss_now + b
        if ahead is not el.tube:
            shrank += 1
            assert ahead.polygon(True).area < el.tube.polygon(True).area
    assert shrank > 0 and el.ahead_fallbacks < shrank
    assert miss_ahead < 0.6 * miss_now  # about half: without look-ahead it would be all
    assert el.ahead(0.0) is el.tube


def _crossing_at_agents(occupants: np.ndarray | None):
    """The tube of test_obstacle_crossing_the_tube with agents standing at the wall it moves
    towards; each update's tube and the agents' clearance in it."""
    nominal = Tube.straight((0.0, 0.0), (24.0, 0.0), 1.0, BAND, 0.4)
    ob = Obstacle(0, "circle", (0.4, 0.4), 3.0, path=np.array([[12.0, 6.0]]), velocity=(0.0, -0.3))
    el = ElasticTube(nominal, ElasticConfig())
    clearances, log = [], []
    for k in range(round(20.0 / H)):
        res = el.step(k * H, H, [ob], occupants)
        assert _intrusion_covered(res.tube, ob, k * H, res.blocked)
        if occupants is not None:
            clearances.append(res.tube.clearances(occupants))
        log.append(res)
    return el, log, np.array(clearances)


def test_walls_do_not_pass_over_agents_that_cannot_make_room() -> None:
    # a row of agents 0.1 m inside the wall the crossing obstacle pushes the tube towards
    row = np.column_stack([np.linspace(10.0, 14.0, 9), np.full(9, -0.7)])
    _, free_log, _ = _crossing_at_agents(None)
    assert min(r.tube.clearances(row).min() for r in free_log) < -0.3  # it would pass over them
    _, log, clear = _crossing_at_agents(row)
    assert clear.min() >= -1e-9  # inside at every update
    assert max(np.abs(r.tube.centreline[:, 1]).max() for r in log) > 0.1  # still bending
    assert any(r.blocked for r in log)  # the obstacle it no longer dodges there is reported


def test_walls_follow_agents_that_make_room() -> None:
    nominal = Tube.straight((0.0, 0.0), (24.0, 0.0), 1.0, BAND, 0.4)
    ob = Obstacle(0, "circle", (0.4, 0.4), 3.0, path=np.array([[12.0, 1.9]]))  # standing still
    free = ElasticTube(nominal, ElasticConfig())
    held = ElasticTube(nominal, ElasticConfig())
    agent = np.array([[12.0, -0.7]])
    for k in range(round(10.0 / H)):
        free.step(k * H, H, [ob])
        res = held.step(k * H, H, [ob], agent)
        assert res.tube.clearances(agent).min() >= -1e-9
        # the agent keeps 0.1 m inside, as its look-ahead hulls make it
        c = float(res.tube.clearances(agent)[0])
        agent = agent + np.array([0.0, max(0.0, 0.1 - c)])
    assert np.allclose(held.offset, free.offset, atol=1e-6)  # same tube, a little later


# The offsets a generated run (gen-stopping-67: 32 agents, an obstacle that stops 0.5 m inside a
# straight tube) reached at t = 20 s: the deformation round the stopped obstacle, eased where the
# walls yielded to queued agents, bent more sharply than its target (waypoints 34-69 of 96).
_EASED_OFFSETS = [
    0.0026, 0.015, 0.0489, 0.1136, 0.2081, 0.252, 0.2641, 0.2988, 0.3641, 0.4587, 0.5726,
    0.6427, 0.6805, 0.6613, 0.6565, 0.6509, 0.6284, 0.6016, 0.5723, 0.5589, 0.5556, 0.5481,
    0.5362, 0.5233, 0.5129, 0.4493, 0.4082, 0.4448, 0.4744, 0.4211, 0.3234, 0.2306, 0.1417,
    0.065, 0.0216, 0.0042,
]  # fmt: skip


def test_a_deformation_whose_next_move_would_fold_goes_on_straight_to_its_target() -> None:
    """The rate-limited move from that shape folds the tube at every update; refused each time,
    the tube stood half-deformed for good, the stretch stayed blocked and 17 agents waited
    before it until the run ended. The same distance straight towards the target does not fold:
    the tube reaches its target and the stretch opens."""
    nominal = build_layout(scenarios.resolve(SCENARIOS / "gen-stopping-67.toml")).tube
    ob = Obstacle(0, "ellipse", (0.26, 0.25), 2.1, path=np.array([[-1.85, -12.705]]))
    el = ElasticTube(nominal, cfg := ElasticConfig())
    offsets = np.zeros(el.offset.size)
    offsets[34 : 34 + len(_EASED_OFFSETS)] = _EASED_OFFSETS
    el.offset, el.tube = offsets, el._shifted(offsets)
    blocked_at_first = None
    for k in range(60):
        prev = el.tube.centreline
        res = el.step(20.0 + k * H, H, [ob])
        assert np.hypot(*(res.tube.centreline - prev).T).max() <= cfg.v_shift * H + 1e-12
        blocked_at_first = res.blocked if blocked_at_first is None else blocked_at_first
        assert _intrusion_covered(res.tube, ob, 20.0 + k * H, res.blocked)
    assert blocked_at_first  # the half-deformed tube blocks the stretch
    assert np.max(np.abs(el.offset - el.target)) < 1e-3
    assert not res.blocked  # deformed round the obstacle, the tube is open again
    assert el.fold_rejections == 0


def _closest_wall(cfg: ElasticConfig, eps: float | None) -> float:
    """Agents measured still at y = 0.30-0.50 in a tube an obstacle pushes towards them, each
    alone: the least clearance the walls leave to where one is measured."""
    return min(_closest_wall_to(cfg, eps, y) for y in np.linspace(0.3, 0.5, 5))


def _closest_wall_to(cfg: ElasticConfig, eps: float | None, y: float) -> float:
    nominal = Tube.straight((0.0, 0.0), (24.0, 0.0), 1.0, BAND, 0.4)
    ob = Obstacle(0, "circle", (0.4, 0.4), 3.0, path=np.array([[12.0, 6.0]]), velocity=(0.0, -0.3))
    el = ElasticTube(nominal, cfg, eps)
    at = np.array([[12.0, y]])
    start = float(el.tube.clearances(at)[0])
    least = start
    for k in range(round(20.0 / H)):
        el.step(k * H, H, [ob], at)
        least = min(least, float(el.tube.clearances(at)[0]))
    assert least < start  # the wall came as near as it was let
    return least


def test_walls_keep_the_agents_uncertainty_margin_from_where_they_are_measured() -> None:
    """A wall stops short of a measured position by the planner's uncertainty margin eps (3
    sigma, as the tube rows keep): a true centre one localisation error away along the wall's
    normal is then still inside with the planner's confidence. 5 cm (1.7 sigma) let a wall
    moving at v_shift over a waiting agent whose measurement erred by 7 cm (gen-crossing-94)."""
    eps = PlannerConfig().eps
    assert eps - 1e-9 <= _closest_wall(ElasticConfig(), None) < eps + 0.02
    assert 0.15 - 1e-9 <= _closest_wall(ElasticConfig(), 0.15) < 0.15 + 0.02
    assert 0.05 - 1e-9 <= _closest_wall(ElasticConfig(yield_margin=0.05), 0.15) < eps
