"""The configs' bounds are msgspec constraints on their fields, checked on decoding (the error
names the field's path) and, by `check_fields`, on structs built in code."""

from __future__ import annotations

import math

import msgspec
import pytest

from swarm_runtime.config.agent import AgentConfig
from swarm_runtime.config.faults import LinkFault, Partition
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.config.scenario import GeometrySpec, ObstacleSpec, SwarmSpec
from swarm_runtime.config.tube import ElasticConfig, HullConfig, TubeConfig


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: PlannerConfig(h=0.0), "h must be in (0, 10]"),
        (lambda: PlannerConfig(K=1), "K must be in [2, 200]"),
        (lambda: PlannerConfig(theta_u=(1.0, 1.0, -1.0)), "theta_u[2] must be > 0"),
        (lambda: PlannerConfig(r_min_prime=0.0), "r_min_prime must be > 0"),
        (lambda: PlannerConfig(stale_collision_price=0.5), "stale_collision_price must be >= 1"),
        (lambda: PlannerConfig(state_filter_gain=math.nan), "state_filter_gain must be in (0, 1]"),
        (lambda: HullConfig(max_vertices=2), "max_vertices must be >= 3"),
        (
            lambda: HullConfig(queue_spacing=0.5),
            "queue_spacing must be 0 (packed) or in [1, 10] (times r'_min)",
        ),
        (lambda: ElasticConfig(wall_accel=0.0), "wall_accel must be > 0"),
        (lambda: TubeConfig(wall_updates_per_step=0), "wall_updates_per_step must be >= 1"),
        (lambda: AgentConfig(lead_window=0), "lead_window must be in [1, 1000]"),
        (lambda: LinkFault(kinds=[""]), "kinds[0] must not be empty"),
        (lambda: LinkFault(links=[]), "links must have at least 1 item"),
        (lambda: Partition(groups=[["a"], []]), "groups[1] must have at least 1 item"),
        (lambda: SwarmSpec(agents=0), "agents must be >= 1"),
        (
            lambda: GeometrySpec(radii=[1.0, 0.0], waypoints=[(0, 0), (1, 0)]),
            "radii[1] must be > 0",
        ),
        (lambda: ObstacleSpec(id=0, path=[(0.0, 0.0)], size=(0.3, 0.0)), "size[1] must be > 0"),
    ],
)
def test_structs_built_in_code_keep_their_fields_bounds(build: object, message: str) -> None:
    with pytest.raises(ValueError) as err:
        build()  # type: ignore[operator]
    assert str(err.value) == message


def test_the_defaults_and_the_other_member_of_a_union_pass() -> None:
    PlannerConfig(r_min_prime="derived", tube_margin="eps")
    TubeConfig()
    AgentConfig()
    with pytest.raises(msgspec.ValidationError, match=r">= 2 - at `\$.K`"):
        msgspec.convert({"K": 1}, PlannerConfig)
