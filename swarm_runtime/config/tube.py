"""The tube service's typed configuration: local hulls, update triggers, elastic reconstruction.

Defaults follow the paper where it gives a number (1.5 m deformation threshold in simulation) and
are otherwise chosen and documented in docs/REPRODUCTION.md.
"""

from __future__ import annotations

import msgspec


class HullConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    r_fov: float = 3.0  # field of view radius H_i (m)
    max_vertices: int = 8  # N_v: vertices of the simplified hull
    section_spacing: float = 0.25  # spacing of sampled cross-sections (m of arc length)
    subgoal_lookahead: float = 2.0  # sub-goal distance ahead along the centreline (m)
    subgoal_tolerance: float = 0.5  # advance the sub-goal when closer than this (m)
    t_max: float = 1.0  # time trigger: rebuild a hull older than this (s)

    def __post_init__(self) -> None:
        if self.r_fov <= 0 or self.section_spacing <= 0 or self.subgoal_lookahead <= 0:
            raise ValueError("r_fov, section_spacing and subgoal_lookahead must be > 0")
        if self.max_vertices < 3:
            raise ValueError("max_vertices must be >= 3")
        if self.t_max <= 0 or self.subgoal_tolerance <= 0:
            raise ValueError("t_max and subgoal_tolerance must be > 0")


class ElasticConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    deform_threshold: float = 1.5  # delta_safe: obstacle-to-nominal-tube distance that deforms (m)
    gamma: float = 1.0  # potential gain
    zeta: float = 0.05  # singularity guard in U = gamma / (d~ + zeta)
    v_shift: float = 0.6  # max waypoint speed (m/s): no jumps
    smoothing_half_width: int = 3  # m: Gaussian kernel over 2m+1 waypoints
    smoothing_sigma: float = 1.5  # kernel standard deviation (in waypoints)
    restore_rate: float = 1.0  # spring back towards nominal (1/s)
    waypoint_spacing: float = 0.25  # resampled centreline spacing (m)

    def __post_init__(self) -> None:
        if self.deform_threshold <= 0 or self.gamma <= 0 or self.zeta <= 0:
            raise ValueError("deform_threshold, gamma and zeta must be > 0")
        if self.v_shift <= 0 or self.restore_rate <= 0 or self.waypoint_spacing <= 0:
            raise ValueError("v_shift, restore_rate and waypoint_spacing must be > 0")
        if self.smoothing_half_width < 0 or self.smoothing_sigma <= 0:
            raise ValueError("smoothing_half_width >= 0 and smoothing_sigma > 0 required")


class TubeConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    hull: HullConfig = msgspec.field(default_factory=HullConfig)
    elastic: ElasticConfig = msgspec.field(default_factory=ElasticConfig)
