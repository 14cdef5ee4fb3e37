"""Two-way traffic (`[tube] traffic = "two-way"`): each direction keeps to its right half.

Two crowds meeting head-on in a tube jam: every agent's way runs through the other crowd, and
nothing in the MPC says which side a pair passes on (deadlock resolution turns a pair, it does
not sort two crowds). The lane rule keeps the crowds from meeting at all. An agent with
someone coming the other way ahead of it builds its hull in its *lane*, the right half of the
tube as it travels: the effective cross-section [-W, W] for centres split with a gap of
r'_min in the middle, so the lane is [-W, -r'_min / 2] in the agent's own frame (lateral
offsets along the left normal, tube_service.direction), a tube of its own (`lane_tube`) that
bends and deforms with the tube. Agents in opposite lanes are at least r'_min apart whatever
either does, so the two directions never constrain each other. Where nobody comes the other
way (the agents going the other way are behind or parked at their exits) the whole section is
used: the exit rows span it.

A lane is at least r'_min / 2 wide for centres when W >= 1.5 r'_min, a tube radius of at least
2 r'_min; layout checks that (tube_service.layout).
"""

from __future__ import annotations

import numpy as np

from tube_service.tube import Tube, TubeGeometryError

_NARROWER = (0.0, 5e-4, 2e-3, 1e-2)  # m: how much narrower a lane is tried, in turn


def lane_bounds(tube: Tube) -> tuple[np.ndarray, np.ndarray]:
    """Per waypoint, the lane's centre offset (negative: right of the centreline) and its
    half-width for agent centres."""
    w, gap = tube.effective_radii, 0.5 * tube.r_safe
    return -0.5 * (w + gap), 0.5 * (w - gap)


def lane_tube(tube: Tube) -> Tube | None:
    """The right half of `tube` (as it is travelled) as a tube of its own, or None where it
    cannot be made (a lane narrower than r'_min / 2, or one that would fold or leave the tube)."""
    offset, half = lane_bounds(tube)
    r = tube.r_safe
    centreline = tube.centreline + offset[:, None] * tube.normals
    # In a bend the lane's own waypoint normals differ from the tube's a little, and its outer
    # wall pokes out of the tube by up to a few tenths of a millimetre: narrowed until inside.
    for narrower in _NARROWER:
        if np.any(half - narrower < 0.5 * r - 1e-9):  # Tube keeps r'/2 of width: too wide
            return None
        try:
            lane = Tube(centreline, half - narrower + 0.5 * r, tube.z_min, tube.z_max, r,
                        tube.version)  # fmt: skip
        except TubeGeometryError:
            return None
        if tube.covers(lane.polygon(True)):
            return lane
    return None


def lane_blocked(
    blocked: tuple[tuple[float, float], ...], tube: Tube, lane: Tube
) -> tuple[tuple[float, float], ...]:
    """Blocked arc-length intervals of `tube` on its lane (same stations, other arc lengths)."""

    def on_lane(s: float) -> float:
        return lane.s_at_station(tube.station(s))

    return tuple((on_lane(a), on_lane(b)) for a, b in blocked)


def oncoming(
    progress: dict[int, float], from_end: frozenset[int], moving: set[int], margin: float
) -> set[int]:
    """The agents with someone coming the other way ahead of them: `progress` is arc length on
    the tube, `moving` the agents not parked at their exits, `margin` how far behind an agent
    one coming the other way still counts (level is ahead)."""
    coming_back = [progress[b] for b in moving if b in from_end and b in progress]
    going_on = [progress[b] for b in moving if b not in from_end and b in progress]
    furthest_back = max(coming_back, default=-np.inf)  # the last one coming back has to pass
    nearest_on = min(going_on, default=np.inf)  # the last one going on has to pass
    return {
        a
        for a, s in progress.items()
        if (s > nearest_on - margin if a in from_end else s < furthest_back + margin)
    }
