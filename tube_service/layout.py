"""From a scenario to the tube service's inputs: the nominal tube, agent start slots and tasks.

Start slots are a grid across the tube's entrance and exit slots a grid across its far end, rows
`spacing` apart along the tube and columns `spacing` apart across it, each inside the effective
tube. Agents that start at the front of the grid get the exit rows farthest along, so that the
swarm does not have to overtake itself to reach its slots. `[[agents]]` tables override single
agents' start and exit.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgspec
import numpy as np

from swarm_runtime.config.scenario import AgentSpec, GeometrySpec, Scenario, ScenarioError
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
                g.start, g.length, g.amplitude, profile, band, r_safe, spacing=g.spacing
            )
        radii = list(g.radii) if g.radii else [g.radius] * len(g.waypoints)
        return Tube.polyline(
            np.asarray(g.waypoints), np.asarray(radii), band, r_safe, spacing=g.spacing
        )
    except TubeGeometryError as exc:
        raise ScenarioError(f"geometry: {exc}") from exc


def _row_slots(tube: Tube, s: float, spacing: float, altitude: float) -> list[np.ndarray]:
    """Slots across the tube at arc length s, centred, inside the effective radius."""
    half = float(tube.effective_radius_at(s)) - EDGE_MARGIN_M
    count = int(np.floor(2.0 * max(half, 0.0) / spacing)) + 1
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
    _check_slots(tube, start_of, "start", scenario.planner.r_safe)
    _check_slots(tube, exit_of, "exit", scenario.planner.r_safe)
    tasks = {
        i: AgentTask(lane=lateral_offset(tube, exit_of[i]), exit_slot=exit_of[i]) for i in exit_of
    }
    return Layout(tube=tube, starts=start_of, tasks=tasks)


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
