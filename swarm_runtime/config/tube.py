"""The tube service's typed configuration: local hulls, update triggers, elastic reconstruction.

Defaults follow the paper where it gives a number (1.5 m deformation threshold in simulation) and
are otherwise chosen and documented in docs/REPRODUCTION.md.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from swarm_runtime.config.constraints import (
    NonNegative,
    NonNegativeInt,
    Positive,
    check_fields,
)


class HullConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    r_fov: Positive = 3.0  # field of view radius H_i (m)
    max_vertices: Annotated[int, msgspec.Meta(ge=3)] = 8  # N_v: vertices of the simplified hull
    section_spacing: Positive = 0.25  # spacing of sampled cross-sections (m of arc length)
    subgoal_lookahead: Positive = 2.0  # sub-goal distance ahead along the centreline (m)
    subgoal_tolerance: Positive = 0.5  # advance the sub-goal when closer than this (m)
    t_max: Positive = 1.0  # time trigger: rebuild a hull older than this (s)
    look_behind: NonNegative = 1.0  # hull extent behind the agent along the tube (m)
    goal_inset: NonNegative = 0.05  # keep the sub-goal this far inside the effective boundary (m)
    block_standoff: NonNegative = 0.5  # hold this far before a blocked section (m of arc length)
    # Not in the paper: agents held short of a blocked stretch queue in rows this many r'_min
    # apart (tube_service.core.queue_starts), not packed at r'_min against the stretch: a packed
    # queue has no room to give when a neighbour's plan or the stretch itself moves. 0: packed.
    queue_spacing: float = 1.5
    # Look-ahead shrink iterations when the hull leaves the tube.
    bisection_steps: NonNegativeInt = 6
    rebuild_shift: Positive = 0.02  # obstacle trigger: the tube near the agent moved this much (m)
    # Not in the paper: a hull is chosen to hold where the agent would stop braking at this
    # deceleration (the planner's a_max; paper 2 m/s^2), not only where it is.
    brake_decel: Positive = 2.0
    # Not in the paper: hulls are built in the part of the elastic tube that stays admissible
    # over this many tube updates ahead (the wall's motion towards its target), so that an agent
    # at a moving wall starts following it a hull and a plan before the wall reaches it.
    wall_lookahead_steps: NonNegativeInt = 2
    # Not in the paper, off by default: where the walls move, a hull that moves with them over
    # that look-ahead (tube_service.hull.drifting_hull), checked against the tube predicted then.
    # On, generated moving-obstacle scenarios keep agents closer to the tube and away from
    # obstacles, but paper-dynamic-12 under APT latency leaves the tube (docs/REPRODUCTION.md).
    drift: bool = False
    # Not in the paper: a hull cannot be cut clear of an obstacle's keep-out region (footprint
    # over elastic.predict_horizon, plus r'/2) that holds the agent; such a hull carries the
    # obstacle's path over this many seconds (the plan's horizon and more), and the planner
    # keeps clear of it at every step of the plan (planner.obstacle_rows). 0: none sent.
    obstacle_paths: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 4.0  # s

    def __post_init__(self) -> None:
        check_fields(self)
        # Two ranges, which one msgspec constraint cannot say.
        if self.queue_spacing != 0 and not 1.0 <= self.queue_spacing <= 10.0:
            raise ValueError("queue_spacing must be 0 (packed) or in [1, 10] (times r'_min)")


class ElasticConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    # delta_safe: obstacle-to-nominal-tube distance that deforms (m).
    deform_threshold: Positive = 1.5
    gamma: Positive = 1.0  # potential gain
    zeta: Positive = 0.05  # singularity guard in U = gamma / (d~ + zeta)
    v_shift: Positive = 0.6  # max waypoint speed (m/s): no jumps
    smoothing_half_width: NonNegativeInt = 3  # m: Gaussian kernel over 2m+1 waypoints
    smoothing_sigma: Positive = 1.5  # kernel standard deviation (in waypoints)
    restore_rate: Positive = 1.0  # spring back towards nominal (1/s)
    waypoint_spacing: Positive = 0.25  # resampled centreline spacing (m)
    # m^2: lateral displacement per unit potential force (gentle bend).
    compliance: NonNegative = 0.05
    clearance_margin: NonNegative = 0.05  # m: extra over r'_min/2 kept between footprint and tube
    max_offset: Positive = 2.0  # m: bound on the lateral shift of the centreline from nominal
    max_slope: Positive = 0.5  # lateral shift per m of tube: keeps the bend wider than R_tube
    predict_horizon: NonNegative = 1.0  # s: obstacles are also cleared at their predicted position
    snap_tolerance: Positive = 1e-3  # m: a relaxing waypoint closer than this to nominal snaps back
    # Not in the paper, off by default (None): a wall changes its speed by at most this
    # (m/s^2), so that an agent at a wall that starts, stops or turns can follow it; measured
    # with drifting hulls (docs/REPRODUCTION.md), 1.0 = half the agents' a_max.
    wall_accel: Positive | None = None
    # Not in the paper: a wall moves over an agent only as far as the agent makes room
    # (tube_service.elastic.ElasticTube._yielding), keeping this far (m) from where the agent is
    # measured: its true centre is some localisation noise (planner.sigma) away, so "eps" (the
    # planner's uncertainty margin, as its tube rows keep) leaves the truth inside with the
    # planner's confidence. False: walls move whoever is there, as the paper's.
    yield_to_agents: bool = True
    yield_margin: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] | Literal["eps"] = "eps"

    def __post_init__(self) -> None:
        check_fields(self)  # the bounds are on the fields; none spans several fields

    def yield_distance(self, eps: float | None = None) -> float:
        """The yield margin in metres: "eps" is the agents' uncertainty margin `eps` (None: the
        default planner's)."""
        if self.yield_margin != "eps":
            return float(self.yield_margin)
        if eps is None:
            from swarm_runtime.config.planner import PlannerConfig

            eps = PlannerConfig().eps
        return float(eps)


class TubeConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    hull: HullConfig = msgspec.field(default_factory=HullConfig)
    elastic: ElasticConfig = msgspec.field(default_factory=ElasticConfig)
    # Not in the paper, whose exit goals are fixed: "by_arrival" hands the exit slots out in
    # order of arrival (tube_service.exits), "fixed" keeps each agent's own slot.
    exits: Literal["by_arrival", "fixed"] = "by_arrival"
    # Not in the paper, whose swarm all flies one way: "two-way" keeps each direction to the
    # right half of the tube wherever someone comes the other way (tube_service.lanes).
    traffic: Literal["one-way", "two-way"] = "one-way"
    # m of arc length before the nearest exit row: early enough that the swarm can still sort
    # itself laterally before the rows (measured: docs/REPRODUCTION.md).
    exit_claim_distance: NonNegative = 3.0
    # An agent measured this close to its slot keeps it (m): more than the world's arrival
    # tolerance (0.15 m, on true positions) plus the measurement noise.
    exit_park_distance: Positive = 0.3
    # Under the wall clock the service runs on its own timer, so the hull an agent plans with is
    # up to one period old (under the sim clock it is always fresh): updates twice per planning
    # step keep hulls at moving walls fresher, for twice the service's CPU and no change in the
    # state-to-command latency (measured: docs/BENCHMARKS.md, "Multi-process runtime" and
    # "MAVLink").
    wall_updates_per_step: Annotated[int, msgspec.Meta(ge=1)] = 2

    def __post_init__(self) -> None:
        check_fields(self)  # the bounds are on the fields; none spans several fields
