"""Traffic both ways through one tube: agents that travel from the tube's end, exit slots handed
out per end, and the lanes of `[tube] traffic = "two-way"` (tube_service.direction, lanes)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from swarm_runtime.config.scenario import ScenarioError, resolve
from swarm_runtime.config.tube import TubeConfig
from tools.simulate import SwarmSimulation, simulate
from tube_service.core import TubeServiceCore
from tube_service.hull import AgentTask
from tube_service.lanes import lane_tube, oncoming
from tube_service.layout import build_layout
from tube_service.tube import Tube

H = 0.2
TUBE = Tube.straight((0.0, 0.0), (12.0, 0.0), 1.2, (0.5, 1.5), 0.4)


def test_a_reversed_tube_runs_from_the_end() -> None:
    bent = Tube.polyline(np.array([[0.0, 0.0], [4.0, 0.0], [7.0, 3.0]]), 1.0, (0.5, 1.5), 0.4)
    rev = bent.reversed()
    p = np.array([5.2, 1.0])
    assert rev.project(p) == pytest.approx(bent.length - bent.project(p))
    assert rev.length == pytest.approx(bent.length)
    assert np.allclose(rev.normal_at(1.0), -bent.normal_at(bent.length - 1.0))
    assert rev.polygon(True).symmetric_difference(bent.polygon(True)).area < 1e-9


def test_a_lane_is_the_right_half_as_travelled_with_a_gap_of_r_safe() -> None:
    lane = lane_tube(TUBE)
    assert lane is not None
    inside = shapely.Polygon(TUBE.polygon(True))
    assert inside.buffer(1e-6).covers(lane.polygon(True))
    ys = np.asarray(lane.polygon(True).exterior.coords)[:, 1]
    # effective half-width 1.0: the lane for centres is y in [-1.0, -0.2] going +x
    assert ys.min() == pytest.approx(-1.0) and ys.max() == pytest.approx(-0.2)
    back = lane_tube(TUBE.reversed())
    assert back is not None
    ys = np.asarray(back.polygon(True).exterior.coords)[:, 1]
    assert ys.min() == pytest.approx(0.2) and ys.max() == pytest.approx(1.0)


def test_only_agents_with_someone_coming_the_other_way_ahead_keep_to_their_lane() -> None:
    from_end = frozenset({10, 11})
    progress = {0: 2.0, 1: 9.5, 10: 5.0, 11: 9.0}
    moving = set(progress)
    # 1 has passed both coming back; 0 has them ahead, and they have 0 ahead
    assert oncoming(progress, from_end, moving, 0.4) == {0, 10, 11}
    # the ones parked at their exits come no more
    assert oncoming(progress, from_end, {0, 1}, 0.4) == {10, 11}


def test_the_tube_service_keeps_an_agent_coming_back_to_its_lane_and_its_own_end() -> None:
    """Agent 1 flies from the tube's end to its start, agent 0 the other way: each gets a
    sub-goal on its way, a hull in its own right half while the other is ahead, and the whole
    section once they have passed."""
    tasks = {
        0: AgentTask(0.0, np.array([11.5, 0.0, 1.0])),
        1: AgentTask(0.0, np.array([0.5, 0.0, 1.0]), from_end=True),
    }
    core = TubeServiceCore(TUBE, tasks, TubeConfig(traffic="two-way"), planning_step=H)
    pos = {0: np.array([1.0, -0.6, 1.0]), 1: np.array([11.0, 0.6, 1.0])}
    up = core.step(0.0, H, pos, [])
    for aid, sign in ((0, 1.0), (1, -1.0)):
        hull = up.hulls[aid]
        assert sign * (hull.subgoal[0] - pos[aid][0]) > 0.5  # ahead on its own way
        ys = hull.vertices[:, 1]
        assert np.all(sign * ys <= -0.2 + 1e-6), (aid, ys)  # its right half, the gap kept
    passed = {0: np.array([8.0, -0.6, 1.0]), 1: np.array([4.0, 0.6, 1.0])}
    later = core.step(H, H, passed, [])
    for aid in (0, 1):
        ys = later.hulls[aid].vertices[:, 1]
        assert ys.max() > 0.5 and ys.min() < -0.5  # the whole section again


def test_exit_slots_are_handed_out_only_at_the_end_an_agent_travels_to() -> None:
    """Two agents swap ends: by arrival, each may be given only a slot at its own exit's end,
    so a run that ends with both at a slot has them crossed (a pooled hand-out gave each the
    slot beside its start: 'success' with nobody crossing)."""
    tasks = {
        0: AgentTask(-0.3, np.array([11.5, -0.3, 1.0])),
        1: AgentTask(0.3, np.array([0.5, 0.3, 1.0]), from_end=True),
    }
    core = TubeServiceCore(TUBE, tasks, TubeConfig(), planning_step=H)
    for k in range(5):
        up = core.step(k * H, H, {0: np.array([0.5, 0.3, 1.0]), 1: np.array([11.5, -0.3, 1.0])}, [])
        assert up.exits[0][0] > 6.0 and up.exits[1][0] < 6.0


def test_two_way_traffic_needs_a_tube_that_holds_two_lanes() -> None:
    with pytest.raises(ScenarioError, match="two lanes"):
        build_layout(resolve("corridor-swap-2", ['tube.traffic="two-way"', "geometry.radius=0.7"]))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["swap-ends-16", "head-on-corridor-12"])
def test_two_swarms_swap_ends_in_their_lanes(name: str) -> None:
    """The two crowds keep to their lanes: all arrive, each at the other end from its start,
    with 0 collisions, 0 tube violations and every pair planned r'_min apart."""
    flown: list[SwarmSimulation] = []

    def keep(sim: SwarmSimulation) -> None:  # the simulation, for its world's exit slots
        if not flown:
            flown.append(sim)

    result = simulate(resolve(name), on_step=keep)
    m, sim = result.metrics, flown[0]
    starts = {a.id: float(a.start[0]) for a in result.scenario.agents}  # type: ignore[index]
    assert m.arrived == m.agents, m
    assert m.collisions == 0 and m.tube_violations == 0, m
    assert m.planned_separation_violations == 0 and m.d_min_planned_m >= m.r_safe_m, m
    middle = 0.5 * TUBE.length if name == "swap-ends-16" else 5.0
    for i, slot in sim.world.exit_slots.items():
        assert (slot[0] - middle) * (starts[i] - middle) < 0, (i, slot, starts[i])


@pytest.mark.slow
def test_eight_agents_swap_to_the_opposite_points_of_a_square() -> None:
    m = simulate(resolve("square-swap-8")).metrics
    assert m.arrived == m.agents and m.collisions == 0 and m.tube_violations == 0, m
    assert m.planned_separation_violations == 0, m
