"""Obstacle contact counts in the verdict; agents never fly on into a blocked stretch.

One-process flights (tools.simulate): an obstacle on an agent's start is an obstacle collision
and a failed run; in the new user's S-tube (tests/scenarios/) an obstacle crossing the second
bend at 0.4 m/s grows its blocked stretch back over the agents holding before it, and they brake
or back out instead of entering it.
"""

from __future__ import annotations

from pathlib import Path

import msgspec
import pytest

from swarm_runtime.config.scenario import ObstacleSpec, resolve
from tools.report import metrics_table
from tools.simulate import simulate
from tube_service.layout import explicit_scenario

SCENARIOS = Path(__file__).parent / "scenarios"


def test_an_obstacle_on_an_agents_start_fails_the_verdict() -> None:
    s = explicit_scenario(resolve("corridor-swap-2", ["run.duration=0.6"]))
    start = s.agents[0].start
    assert start is not None
    on_it = ObstacleSpec(id=0, shape="circle", size=(0.3, 0.3), path=[(start[0], start[1])])
    m = simulate(msgspec.structs.replace(s, obstacles=[on_it])).metrics
    assert m.min_obstacle_distance_m is not None and m.min_obstacle_distance_m < 0
    assert m.obstacle_collisions > 0
    assert not m.success and "obstacle collisions" in m.failed
    verdict = list(metrics_table(m).columns[1].cells)[-1]
    assert "obstacle collisions" in str(verdict)


@pytest.mark.slow
def test_agents_back_out_of_a_stretch_an_obstacle_blocks_behind_them() -> None:
    s = resolve(SCENARIOS / "s-tube-crossing-obstacle.toml")
    m = simulate(s).metrics
    assert m.obstacle_collisions == 0, m.min_obstacle_distance_m
    # the blocked stretch is the footprint plus r'_min / 2: an agent that never enters it keeps
    # that far from the obstacle (before the fix: 0.125 m, flying on as the stretch grew back)
    assert m.min_obstacle_distance_m is not None
    assert m.min_obstacle_distance_m >= 0.5 * m.r_safe_m
    assert m.collisions == 0 and m.arrived == m.agents
