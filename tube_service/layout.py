"""From a scenario to the tube service's inputs: the nominal tube, agent start slots and tasks.

Start slots are a grid across the tube's entrance and exit slots a grid across its far end, rows
`spacing` apart along the tube and columns `spacing` apart across it, each inside the effective
tube. Agents that start at the front of the grid get the exit rows farthest along, so that the
swarm does not have to overtake itself to reach its slots. With `swarm.exit_beyond` > 0 the tube
gets a straight stretch past its end and the exit rows are placed in it, the nearest row
`exit_beyond` past the end of the geometry. `[[agents]]` tables override single agents' start and
exit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec
import numpy as np

from swarm_runtime.config.scenario import (
    AgentSpec,
    GeometrySpec,
    Scenario,
    ScenarioError,
    SegmentSpec,
    SwarmSpec,
)
from tube_service.direction import travels_from_end
from tube_service.hull import AgentTask
from tube_service.tube import Tube, TubeGeometryError

EDGE_MARGIN_M = 0.05  # slots keep this far inside the effective boundary


@dataclass(frozen=True)
class Layout:
    tube: Tube
    starts: dict[int, np.ndarray]  # (3,) per agent
    tasks: dict[int, AgentTask]


def build_tube(geometry: GeometrySpec, r_safe: float) -> Tube:
    """The nominal tube of a scenario; a degenerate shape is a ScenarioError."""
    band = (geometry.z_min, geometry.z_max)
    g = geometry
    try:
        profile = tuple(g.radii) if g.radii else g.radius  # arc, s_bend: (start, end) or one
        if g.kind == "straight" and g.radii:  # one radius per end
            ends = np.array([g.start, g.end], dtype=float)
            return Tube.polyline(ends, np.asarray(g.radii), band, r_safe, spacing=g.spacing)
        if g.kind == "straight":
            return Tube.straight(g.start, g.end, g.radius, band, r_safe, spacing=g.spacing)
        if g.kind == "arc":
            return Tube.arc(
                g.centre, g.arc_radius, g.angle_start, g.angle_end, profile, band, r_safe,
                spacing=g.spacing,
            )  # fmt: skip
        if g.kind == "s_bend":
            return Tube.s_bend(
                g.start, g.length, g.amplitude, profile, band, r_safe, heading=g.heading,
                spacing=g.spacing,
            )  # fmt: skip
        if g.kind == "segments":
            return _segments_tube(g, r_safe)
        radii = list(g.radii) if g.radii else [g.radius] * len(g.waypoints)
        return Tube.polyline(
            np.asarray(g.waypoints), np.asarray(radii), band, r_safe, spacing=g.spacing,
            corner_radius=g.corner_radius,
        )  # fmt: skip
    except TubeGeometryError as exc:
        raise ScenarioError(f"geometry: {exc}") from exc


# --- segments: a centreline of lines and arcs ------------------------------------------------


def _segment_end_radii(g: GeometrySpec) -> list[float]:
    """Tube radius at the start and at every segment's end: `radius`, then each tube_radius (a
    segment without one keeps the radius it starts with)."""
    ends = [g.radius]
    for seg in g.segments:
        ends.append(seg.tube_radius if seg.tube_radius is not None else ends[-1])
    return ends


def _check_arcs_do_not_fold(g: GeometrySpec, ends: list[float], r_safe: float) -> None:
    """An arc no wider than the tube folds its inner wall over itself: name the segment."""
    for i, seg in enumerate(g.segments):
        if seg.kind != "arc":
            continue
        # The radius is linear along the arc, so its largest effective value is at an end.
        inner = max(max(r - 0.5 * r_safe, 0.5 * r_safe) for r in ends[i : i + 2])
        if not float(seg.radius or 0.0) > inner:
            raise ScenarioError(
                f"geometry.segments[{i}]: arc radius {seg.radius:g} m is not larger than the "
                f"tube's effective radius on it ({inner:.2f} m, tube radius - r'_min/2): the "
                "tube would fold on the inside of the bend; use a larger radius or a smaller "
                "tube_radius"
            )


def _segment_points(
    seg: SegmentSpec, p: np.ndarray, heading: float, spacing: float
) -> tuple[np.ndarray, float]:
    """Points (k + 1, 2) along one segment from p at `heading`, at most `spacing` apart, and the
    heading at its end. Arcs are sampled on the circle itself, so the curvature is exact."""
    count = max(1, math.ceil(seg.arc_length / spacing - 1e-9))
    f = np.linspace(0.0, 1.0, count + 1)
    if seg.kind == "line":
        direction = np.array([math.cos(heading), math.sin(heading)])
        return p + f[:, None] * float(seg.length or 0.0) * direction, heading
    turn = math.radians(float(seg.angle or 0.0))
    side = math.copysign(1.0, turn)  # +1: the centre is on the left
    radius = float(seg.radius or 0.0)
    centre = p + side * radius * np.array([-math.sin(heading), math.cos(heading)])
    phi = heading - side * math.pi / 2.0 + f * turn  # angle of the point seen from the centre
    return centre + radius * np.column_stack([np.cos(phi), np.sin(phi)]), heading + turn


def _segments_tube(g: GeometrySpec, r_safe: float) -> Tube:
    """Lines and arcs joined end to end, each starting in the direction the previous one ends
    in (tangent-continuous by construction); the radius is linear in arc length per segment."""
    ends = _segment_end_radii(g)
    _check_arcs_do_not_fold(g, ends, r_safe)
    p, heading = np.asarray(g.start, dtype=float), float(g.heading)
    pieces, joints = [p[None, :]], [0]
    for seg in g.segments:
        pts, heading = _segment_points(seg, p, heading, g.spacing)
        pieces.append(pts[1:])  # the first point is the previous segment's last
        joints.append(joints[-1] + len(pts) - 1)
        p = pts[-1]
    centreline = np.concatenate(pieces)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centreline, axis=0), axis=1))])
    radii = np.interp(cum, cum[joints], ends)
    return Tube(centreline, radii, g.z_min, g.z_max, r_safe)


# --- exit slots past the end ------------------------------------------------------------------


def _exit_stretch(tube: Tube, sw: SwarmSpec) -> Tube:
    """The tube with a straight stretch past its end, along its final direction and of its
    final radius, long enough for the exit rows to start `exit_beyond` past the old end.

    The hull an agent plans in is cut from the tube, so a slot outside it could not be reached:
    the tube is extended instead, and the exits are placed in the extension.
    """
    per_row = _row_count(float(tube.effective_radius_at(tube.length)), sw.spacing)
    rows = math.ceil(sw.agents / per_row)
    extra = sw.exit_beyond + (rows - 1) * sw.spacing + sw.exit_margin
    spacing = float(np.max(np.diff(tube.cum_length)))  # no coarser than the tube's own
    count = max(1, math.ceil(extra / spacing - 1e-9))
    steps = np.linspace(0.0, extra, count + 1)[1:]
    stretch = tube.centreline[-1] + steps[:, None] * tube.tangents[-1]
    radii = np.concatenate([tube.radii, np.full(count, tube.radii[-1])])
    centreline = np.concatenate([tube.centreline, stretch])
    return Tube(centreline, radii, tube.z_min, tube.z_max, tube.r_safe)


def _row_count(effective_radius: float, spacing: float) -> int:
    """Slots in a row across a tube of this effective radius, EDGE_MARGIN_M inside its walls."""
    half = effective_radius - EDGE_MARGIN_M
    return int(np.floor(2.0 * max(half, 0.0) / spacing)) + 1


def _row_slots(tube: Tube, s: float, spacing: float, altitude: float) -> list[np.ndarray]:
    """Slots across the tube at arc length s, centred, inside the effective radius."""
    count = _row_count(float(tube.effective_radius_at(s)), spacing)
    offsets = (np.arange(count) - (count - 1) / 2.0) * spacing
    centre, normal = tube.point_at(s), tube.normal_at(s)
    return [np.array([*(centre + o * normal), altitude]) for o in offsets]


def _rows(
    tube: Tube, n: int, s0: float, step: float, spacing: float, alt: float
) -> list[list[np.ndarray]]:
    """Rows of slots from arc length s0, moving by `step` per row, until n slots are placed."""
    rows: list[list[np.ndarray]] = []
    s = s0
    while sum(len(r) for r in rows) < n:
        if not 0.0 <= s <= tube.length:
            raise ScenarioError(
                f"swarm: {n} agents do not fit in the tube at spacing {spacing} m; "
                "use fewer agents, a smaller swarm.spacing or a longer tube"
            )
        rows.append(_row_slots(tube, s, spacing, alt))
        s += step
    return rows


def _flatten(rows: list[list[np.ndarray]], n: int) -> list[np.ndarray]:
    return [slot for row in rows for slot in row][:n]


def lateral_offset(tube: Tube, p: np.ndarray) -> float:
    s = tube.project(p[:2])
    return float(np.dot(p[:2] - tube.point_at(s), tube.normal_at(s)))


def build_layout(scenario: Scenario) -> Layout:
    tube = build_tube(scenario.geometry, scenario.planner.r_safe)
    sw = scenario.swarm
    if sw.exit_beyond > 0:
        tube = _exit_stretch(tube, sw)
    altitude = sw.altitude if sw.altitude is not None else 0.5 * (tube.z_min + tube.z_max)
    n = sw.agents
    # Start rows fill from the entrance forwards; taken front row first (each row in its lateral
    # order), they pair with the exit rows filled from the far end backwards, so that nobody has
    # to overtake or cross a neighbour to reach its slot.
    starts = _flatten(_rows(tube, n, sw.start_s, sw.spacing, sw.spacing, altitude)[::-1], n)
    exits = _flatten(
        _rows(tube, n, tube.length - sw.exit_margin, -sw.spacing, sw.spacing, altitude), n
    )
    start_of = {i: starts[i] for i in range(n)}
    exit_of = {i: exits[i] for i in range(n)}
    for spec in scenario.agents:
        if spec.start is not None:
            start_of[spec.id] = np.array(spec.start, dtype=float)
        if spec.exit is not None:
            exit_of[spec.id] = np.array(spec.exit, dtype=float)
    _check_lanes(tube, scenario)
    _check_slots(tube, start_of, "start", scenario.planner.r_safe)
    _check_slots(tube, exit_of, "exit", scenario.planner.r_safe)
    tasks = {
        i: AgentTask(
            lane=lateral_offset(tube, exit_of[i]),
            exit_slot=exit_of[i],
            from_end=travels_from_end(tube, start_of[i][:2], exit_of[i][:2]),
        )
        for i in exit_of
    }
    return Layout(tube=tube, starts=start_of, tasks=tasks)


def _check_lanes(tube: Tube, scenario: Scenario) -> None:
    """Two-way traffic needs a lane at least r'_min / 2 wide each way (tube_service.lanes)."""
    r = scenario.planner.r_safe
    if scenario.tube.traffic == "two-way" and float(np.min(tube.radii)) < 2.0 * r - 1e-9:
        i = int(np.argmin(tube.radii))
        raise ScenarioError(
            f'tube.traffic = "two-way": the tube radius is {tube.radii[i]:.3g} m at waypoint '
            f"{i}, less than 2 r'_min = {2.0 * r:.3g} m, the least that holds two lanes; "
            'widen the tube or use traffic = "one-way"'
        )


def _check_slots(tube: Tube, slots: dict[int, np.ndarray], what: str, r_safe: float) -> None:
    for i, p in slots.items():
        if not tube.contains(p[:2]) or not tube.z_min <= p[2] <= tube.z_max:
            raise ScenarioError(
                f"agents[{i}].{what}: {p.round(3).tolist()} is outside the tube (x-y within its "
                f"effective radius, radius - r'_min/2; z from {tube.z_min} to {tube.z_max} m)"
            )
    ids = sorted(slots)
    for a in ids:
        for b in ids:
            if a < b and np.linalg.norm(slots[a][:2] - slots[b][:2]) < r_safe:
                raise ScenarioError(
                    f"agents[{a}].{what} and agents[{b}].{what} are closer than r'_min = {r_safe} m"
                )


def explicit_scenario(scenario: Scenario) -> Scenario:
    """The scenario with every agent's start and exit written out, as every process reads it.

    The layout needs the tube geometry, which only the tube service knows; writing it into the
    scenario once (the launcher does, and records it) lets the world and the agents use it
    without importing the tube.
    """
    layout = build_layout(scenario)
    agents = [
        AgentSpec(
            id=i,
            start=tuple(float(v) for v in layout.starts[i]),  # type: ignore[arg-type]
            exit=tuple(float(v) for v in layout.tasks[i].exit_slot),  # type: ignore[arg-type]
        )
        for i in sorted(layout.starts)
    ]
    return msgspec.structs.replace(scenario, agents=agents)
