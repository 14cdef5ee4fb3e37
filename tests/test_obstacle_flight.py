"""Obstacle contact counts in the verdict; agents never fly on into a blocked stretch, and no
hull reaches into where an obstacle will be.

One-process flights (tools.simulate): an obstacle on an agent's start is an obstacle collision
and a failed run; in the new user's S-tube (tests/scenarios/) an obstacle crossing the second
bend at 0.4 m/s grows its blocked stretch back over the agents holding before it, and they brake
or back out instead of entering it.
"""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pytest
import shapely
import shapely.affinity

from swarm_runtime.config.scenario import ObstacleSpec, resolve
from tools.report import metrics_table
from tools.simulate import SwarmSimulation, simulate
from tube_service.layout import explicit_scenario
from tube_service.runner import TubeOutput

SCENARIOS = Path(__file__).parent / "scenarios"
MOVING_WALLS = ["tube.hull.drift=true", "tube.elastic.wall_accel=1.0"]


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
    # with the moving-wall options on (off by default: docs/REPRODUCTION.md); by default the
    # same flight keeps every agent in the tube too (the walls yield to the agents)
    # 50 s: half as long again as the flight takes where every agent arrives (32.8-33.2 s)
    s = resolve(SCENARIOS / "s-tube-crossing-obstacle.toml", [*MOVING_WALLS, "run.duration=50"])
    m = simulate(s).metrics
    assert m.obstacle_collisions == 0, m.min_obstacle_distance_m
    # the blocked stretch is the footprint plus r'_min / 2: an agent that never enters it keeps
    # that far from the obstacle (before the fix: 0.125 m, flying on as the stretch grew back)
    assert m.min_obstacle_distance_m is not None
    assert m.min_obstacle_distance_m >= 0.5 * m.r_safe_m
    # the walls reshape around the crossing obstacle and the agents stay in
    assert m.collisions == 0 and m.tube_violations == 0, m.min_boundary_clearance_m
    if m.arrived < m.agents:  # safety above is asserted; arrival is the open deadlock
        pytest.xfail(
            f"{m.holding_why}: short of its slot beside a parked neighbour whose linearised "
            "separation blocks the way round (no deadlock resolution yet)"
        )


@pytest.mark.slow
def test_every_hull_keeps_out_of_where_the_obstacles_will_be() -> None:
    """A generated scenario (two obstacles crossing an S-shaped tube, 8 agents): every hull the
    tube service sends keeps the obstacles' footprints plus r_min / 2 out, at its stamp and,
    drifted, at the end of its drift; the flight has no obstacle contact."""
    sim = SwarmSimulation(resolve(SCENARIOS / "gen-crossing-13.toml"))
    half = 0.5 * sim.scenario.planner.r_min
    tube_step, checked = sim._tube_step, []

    def checking(t_ns: int) -> TubeOutput:
        out = tube_step(t_ns)
        for i, hull in out.hulls.items():
            poly = shapely.Polygon(hull.vertices)
            for tau in (0.0, hull.drift_for):
                region = shapely.affinity.translate(poly, *(np.asarray(hull.drift) * tau))
                for ob in sim.world.obstacles:
                    keep = ob.footprint(t_ns * 1e-9 + tau).buffer(half)
                    assert region.intersection(keep).area < 1e-6, (t_ns, i, tau)
                    checked.append(i)
        return out

    sim._tube_step = checking  # type: ignore[method-assign]
    while not sim.done and sim.snapshot.t < sim.scenario.run.duration - 1e-9:
        sim.step()
    m = sim.finish()
    assert len(checked) > 1000 and m.obstacle_collisions == 0, m.min_obstacle_distance_m
