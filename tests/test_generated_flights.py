"""Generated scenarios the battery failed (`python -m tools.bench battery`), flown again: each
failure class the battery found keeps its scenario file in tests/scenarios and its flight here.
Flights of other classes live beside their mechanism's tests (test_obstacle_rows, test_exits)."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarm_runtime.config.scenario import resolve
from tools.simulate import simulate

SCENARIOS = Path(__file__).parent / "scenarios"

pytestmark = pytest.mark.slow


def test_a_squeezed_crossing_plans_every_pair_r_safe_apart() -> None:
    """gen-crossing-10 (16 agents, a 0.94 m tube with a 0.2 m altitude band, an ellipse crossing
    at 0.42 m/s): the crowd beside the obstacle is squeezed between the bending wall and each
    other and the slack rung decides who gives way. With only step 1's separation priced up, the
    shortfalls were left at step 2, flown on the next plan where no input can repair them: agents
    10 and 14 planned 0.357 m apart at t = 10.4 s
    (agents.planner.collision_rows.reach_price_factors)."""
    m = simulate(resolve(SCENARIOS / "gen-crossing-10.toml", ["run.duration=11.0"])).metrics
    assert m.planned_separation_violations == 0 and m.d_min_planned_m >= m.r_safe_m, m
    assert m.collisions == 0 and m.tube_violations == 0 and m.obstacle_collisions == 0, m


def test_exit_slots_ride_with_a_tube_bent_by_a_stopped_obstacle() -> None:
    """gen-stopping-158 (13 agents): an obstacle stops 2 m short of the exit rows and the elastic
    tube bends away from it; two slots fixed in the world were left 0.01 and 0.23 m outside the
    tube and one agent hovered at the wall for good (12 of 13 arrived). Riding with the tube,
    every slot stays inside and every agent arrives (tube_service.exits, ExitAssigner._ride)."""
    m = simulate(resolve(SCENARIOS / "gen-stopping-158.toml")).metrics
    assert m.arrived == m.agents, m
    assert m.collisions == 0 and m.tube_violations == 0 and m.obstacle_collisions == 0, m
    assert m.planned_separation_violations == 0, m


def test_a_stretch_blocked_within_braking_distance_is_no_wall_to_fly_into() -> None:
    """gen-crossing-171 (14 agents, an ellipse crossing at 0.38 m/s): a blocked stretch
    appeared within an agent's braking distance and its hull ended short of where it could
    stop; the slack QP gave way on the tube rows (an agent-step 5 mm outside). The hull now ends
    at the stopping point (tube_service.hull.build_hull)."""
    m = simulate(resolve(SCENARIOS / "gen-crossing-171.toml")).metrics
    assert m.tube_violations == 0 and m.min_boundary_clearance_m >= 0.0, m
    assert m.collisions == 0 and m.obstacle_collisions == 0 and m.arrived == m.agents, m
    assert m.planned_separation_violations == 0, m


def test_a_wall_stops_short_of_a_waiting_agent_by_its_uncertainty_margin() -> None:
    """gen-crossing-94 (26 agents, a 1.0 m tube with a 0.2 m band, a crossing obstacle): an
    agent waiting beside the obstacle, measured 7 cm from where it was, had a wall moving at
    v_shift stop 5 cm from its measurement: its true centre was 1.7 cm outside at t = 12.8 s.
    Walls now keep eps from where an agent is measured (ElasticConfig.yield_margin "eps")."""
    m = simulate(resolve(SCENARIOS / "gen-crossing-94.toml", ["run.duration=13.4"])).metrics
    assert m.tube_violations == 0 and m.min_boundary_clearance_m >= 0.0, m
    assert m.collisions == 0 and m.obstacle_collisions == 0, m
    assert m.planned_separation_violations == 0, m


def test_an_agent_between_two_crossing_obstacles_leaves_their_stretch_forwards() -> None:
    """gen-mixed-62 (30 agents, a 0.78 m neck, two obstacles crossing it side by side): the
    stretch the obstacles block split and joined round the lead agent, which was in the back
    half of one piece while both obstacles were behind it; backing out towards them it was
    caught against the wall, its QP infeasible for 4 s, up to 0.28 m outside the tube (or, as
    the walls gave, planned 0.394 m from a neighbour). It now leaves away from the nearest
    obstacle (tube_service.hull._backs_out)."""
    m = simulate(resolve(SCENARIOS / "gen-mixed-62.toml", ["run.duration=14.4"])).metrics
    assert m.tube_violations == 0 and m.min_boundary_clearance_m >= 0.0, m
    assert m.collisions == 0 and m.obstacle_collisions == 0, m
    assert m.planned_separation_violations == 0 and m.d_min_planned_m >= m.r_safe_m, m


@pytest.mark.parametrize(
    ("name", "duration"), [("gen-altitude-3000044", 3.0), ("gen-crossing-45", 18.5)]
)
def test_a_pair_whose_plans_move_fast_is_activated_in_time(name: str, duration: float) -> None:
    """gen-altitude-3000044 (30 agents, a band rising to 1.40-1.68 m) and gen-crossing-45 (18
    agents queued at a crossing obstacle): a pair tested against the fixed activation margin
    (0.2 m) became active when its plans, moving more than that per step (the start's first
    plans, a queue pushed against the wall), were already too close to part within a_max; the
    hard QP was infeasible and the slack plan gave way: agent 19 0.071 m outside the tube at
    t = 1.4 s, agents 11 and 13 planned 0.392 m apart at t = 17.6 s. The activation threshold
    grows, with PlannerConfig.activation_drift, by how far the pair's plans moved per step
    between their last two versions."""
    sets = [f"run.duration={duration}"]
    m = simulate(resolve(SCENARIOS / f"{name}.toml", sets)).metrics
    assert m.tube_violations == 0 and m.min_boundary_clearance_m >= 0.0, m
    assert m.planned_separation_violations == 0 and m.d_min_planned_m >= m.r_safe_m, m
    assert m.collisions == 0 and m.obstacle_collisions == 0, m
