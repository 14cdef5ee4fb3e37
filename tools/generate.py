"""Scenario generator: seeded families of tubes, swarms and obstacles nobody tuned for.

`generate(family, seed)` returns a scenario tree (what a TOML file parses to) that resolves and
lays out; `swarm scenarios generate` writes it as TOML and `python -m tools.bench battery` flies
many of them. Every draw comes from one `numpy.random.Generator` seeded by (family, seed), so a
family and a seed name one scenario on every machine.

The families (docs/SCENARIOS.md, "Generated scenarios"):

- `curved`: lines and arcs (centreline radius 2.5-6 m), S-bends and single turns;
- `bottleneck`: a neck of tube radius 0.7-0.9 m between wider stretches;
- `altitude`: altitude bands from 0.2 to 1 m thick at different heights;
- `crossing`: one to three obstacles crossing the tube at 0.2-0.5 m/s, 45-90 degrees to it,
  each timed to meet the swarm;
- `stopping`: an obstacle that enters the tube and stops inside it;
- `opposite`: two obstacles from opposite sides at about the same place;
- `mixed`: any tube, band and obstacles of the above together;
- `two-way`: a straight or curved tube under `traffic = "two-way"`, a third to two thirds of
  the agents starting at its end and flying to its start, and half the time one obstacle
  crossing.

Every scenario has 8-32 agents. The generator only makes scenarios a swarm can fly: the tubes
neither fold nor cross themselves, obstacles keep clear of the start and exit grids, and the
obstacles that stop all stop on one side, leaving the tube room to bend around them. Whatever
such a scenario does to the swarm is the swarm's failure, not the scenario's.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

from swarm_runtime.config.scenario import Scenario, ScenarioError, from_tree, tree_to_toml
from tube_service.layout import Layout, build_layout
from tube_service.tube import Tube

FAMILIES = (
    "curved", "bottleneck", "altitude", "crossing", "stopping", "opposite", "mixed", "two-way",
)  # fmt: skip
AGENTS = (8, 32)
BEND_RADIUS = (2.5, 6.0)  # centreline radius of an arc (m)
TUBE_RADIUS = (0.9, 1.3)  # radius of the wide stretches (m)
NECK_RADIUS = (0.7, 0.9)
OBSTACLE_SPEED = (0.2, 0.5)  # m/s
CROSSING_ANGLE = (45.0, 90.0)  # degrees between an obstacle's path and the tube
OBSTACLE_SIZE = (0.2, 0.4)  # m: circle radius, or an ellipse's semi-axes
SWARM_SPEED = 0.7  # m/s: roughly how fast the swarm's head moves, to time obstacles
GRID_CLEARANCE = 1.0  # m: an obstacle's body keeps this far from every start and exit slot
SPACING = 0.55  # start and exit grid spacing (the built-in default)
ATTEMPTS = 200  # draws before a family gives up (never reached in practice)


class GenerationError(RuntimeError):
    """A family could not draw a valid scenario for this seed (a generator bug)."""


@dataclass(frozen=True)
class _Tube:
    """What the obstacle draws need of the tube: geometry tree and the laid-out scenario."""

    tree: dict[str, Any]
    scenario: Scenario
    layout: Layout


def family_rng(family: str, seed: int) -> np.random.Generator:
    """The generator of one (family, seed): stable across machines and Python versions."""
    return np.random.default_rng([zlib.crc32(family.encode()), seed])


def generate(family: str, seed: int) -> dict[str, Any]:
    """A scenario tree of `family` for `seed` that resolves and lays out."""
    if family not in FAMILIES:
        raise GenerationError(f"unknown family {family!r}: expected one of {', '.join(FAMILIES)}")
    rng = family_rng(family, seed)
    for _ in range(ATTEMPTS):
        tree = {"name": f"gen-{family}-{seed}", **_draw(family, rng)}
        try:
            tube = _laid_out(tree)
            if family == "two-way":
                tube = _laid_out(_both_ways(tree, tube.layout, rng))
        except ScenarioError:
            continue  # a tube that folds or a swarm that does not fit: draw again
        obstacles = _draw_obstacles(family, rng, tube)
        if obstacles is None:
            continue
        tree["obstacles"] = obstacles
        tree["run"] = {"seed": seed, "duration": _duration(tube.layout, bool(obstacles))}
        from_tree(tree["name"], tree)  # the whole tree, obstacles included, validates
        return tree
    raise GenerationError(f"family {family} found no valid scenario for seed {seed}")


def generate_toml(family: str, seed: int) -> str:
    tree = generate(family, seed)
    header = (
        f"# Generated: swarm scenarios generate --family {family} --seed {seed}\n"
        f"# {tree['description']}\n"
    )
    return header + tree_to_toml(tree)


# --- tubes ---------------------------------------------------------------------------------------


def _draw(family: str, rng: np.random.Generator) -> dict[str, Any]:
    with_obstacles = ["straight", "curved"]
    shapes = {"curved": ["curved"], "bottleneck": ["bottleneck"], "crossing": with_obstacles,
              "stopping": with_obstacles, "opposite": with_obstacles,
              "two-way": with_obstacles}  # fmt: skip
    shape = str(rng.choice(shapes.get(family, ["straight", "curved", "bottleneck"])))
    agents = int(rng.integers(AGENTS[0], AGENTS[1] + 1))
    radius = _uniform(rng, TUBE_RADIUS)
    band = _band(rng) if family in ("altitude", "mixed") else (0.9, 1.1)
    grid = _grid_length(agents, radius)
    lead_in = grid + _uniform(rng, (1.0, 3.0))
    lead_out = grid + _uniform(rng, (1.0, 3.0))
    if shape == "curved":
        middle, what = _bends(rng, radius)
    elif shape == "bottleneck":
        middle, what = _neck(rng, radius)
    else:
        middle, what = [{"kind": "line", "length": _uniform(rng, (4.0, 10.0))}], "a straight tube"
    segments = [{"kind": "line", "length": lead_in}, *middle, {"kind": "line", "length": lead_out}]
    for seg in segments:
        seg.setdefault("tube_radius", radius)
    heading = _uniform(rng, (-math.pi, math.pi))
    return {
        "description": (
            f"{agents} agents, {what}, tube radius {radius:.2f} m, band "
            f"{band[0]:.2f}-{band[1]:.2f} m"
        ),
        "geometry": {
            "kind": "segments",
            "start": [0.0, 0.0],
            "heading": round(heading, 4),
            "radius": round(radius, 3),
            "segments": [_rounded(s) for s in segments],
            "z_min": band[0],
            "z_max": band[1],
        },
        "swarm": {"agents": agents, "spacing": SPACING},
    }


def _bends(rng: np.random.Generator, radius: float) -> tuple[list[dict[str, Any]], str]:
    """One or two arcs with a line between: a turn, an S-bend, or a U-turn short of folding."""
    count = int(rng.integers(1, 3))
    sign = float(rng.choice([-1.0, 1.0]))
    arcs: list[dict[str, Any]] = []
    turned = 0.0
    for k in range(count):
        # the second arc of an S turns back; two the same way stay under 180 degrees in total
        same_way = k > 0 and rng.random() < 0.3
        sign = sign if same_way else (-sign if k > 0 else sign)
        limit = 180.0 - turned if same_way else 120.0
        angle = _uniform(rng, (30.0, max(31.0, limit)))
        turned = turned + angle if same_way or k == 0 else angle
        bend = _uniform(rng, (max(BEND_RADIUS[0], radius + 1.0), BEND_RADIUS[1]))
        if k > 0:
            arcs.append({"kind": "line", "length": _uniform(rng, (0.0, 3.0)) + 0.5})
        arcs.append({"kind": "arc", "radius": bend, "angle": sign * angle})
    radii = ", ".join(f"{a['radius']:.1f} m" for a in arcs if a["kind"] == "arc")
    return arcs, f"{count} bend(s) of centreline radius {radii}"


def _neck(rng: np.random.Generator, radius: float) -> tuple[list[dict[str, Any]], str]:
    """Narrowing to a neck, the neck, widening again: radius linear along each stretch."""
    neck = _uniform(rng, NECK_RADIUS)
    taper = _uniform(rng, (1.5, 3.0))
    middle = [
        {"kind": "line", "length": taper, "tube_radius": neck},
        {"kind": "line", "length": _uniform(rng, (1.0, 4.0)), "tube_radius": neck},
        {"kind": "line", "length": taper, "tube_radius": radius},
    ]
    if rng.random() < 0.5:  # a neck in a bend
        bend = _uniform(rng, (max(BEND_RADIUS[0], radius + 1.0), BEND_RADIUS[1]))
        arc = {"kind": "arc", "radius": bend, "angle": _uniform(rng, (-90.0, 90.0)),
               "tube_radius": neck}  # fmt: skip
        middle[1] = arc
    return middle, f"a {neck:.2f} m neck"


def _band(rng: np.random.Generator) -> tuple[float, float]:
    thickness = _uniform(rng, (0.2, 1.0))
    floor = _uniform(rng, (0.5, 2.0))
    return round(floor, 2), round(floor + thickness, 2)


def _grid_length(agents: int, radius: float) -> float:
    """Arc length a grid of `agents` slots takes at tube radius `radius` (as layout lays it)."""
    half = radius - 0.2 - 0.05  # effective radius (r'_min / 2 = 0.2) less the slot margin
    per_row = math.floor(2.0 * half / SPACING) + 1
    return math.ceil(agents / per_row) * SPACING + 0.3


def _both_ways(tree: dict[str, Any], layout: Layout, rng: np.random.Generator) -> dict[str, Any]:
    """The tree with part of the swarm flying from the tube's end to its start.

    The layout pairs its start rows, front row first, with its exit rows, deepest first; the
    agents that come back take the pairs from the back: the exit rows nearest the middle are
    their front rows and the start rows nearest the entrance their deepest, so neither swarm
    has to overtake within itself."""
    n = len(layout.starts)
    back = int(rng.integers(n // 3, n - n // 3 + 1))
    agents = []
    for i in range(n):
        start, exit_slot = layout.starts[i], layout.tasks[i].exit_slot
        if i >= n - back:
            start, exit_slot = exit_slot, start
        agents.append({"id": i, "start": _point(start), "exit": _point(exit_slot)})
    tree["agents"] = agents
    tree["tube"] = {"traffic": "two-way"}
    tree["description"] += f", {back} of them coming back (two-way traffic)"
    return tree


def _point(p: np.ndarray) -> list[float]:
    return [round(float(v), 4) for v in p]


def _laid_out(tree: dict[str, Any]) -> _Tube:
    scenario = from_tree(tree["name"], tree)
    layout = build_layout(scenario)
    if not layout.tube.polygon(effective=False).is_valid:
        raise ScenarioError("the tube crosses itself")
    return _Tube(tree=tree, scenario=scenario, layout=layout)


# --- obstacles -----------------------------------------------------------------------------------


def _draw_obstacles(
    family: str, rng: np.random.Generator, tube: _Tube
) -> list[dict[str, Any]] | None:
    kinds: list[str]
    if family == "crossing":
        kinds = ["crossing"] * int(rng.integers(1, 4))
    elif family == "stopping":
        kinds = ["stopping"]
    elif family == "opposite":
        kinds = ["opposite"]
    elif family == "two-way":
        kinds = ["crossing"] if rng.random() < 0.5 else []
    elif family == "mixed":
        pick = int(rng.integers(0, 4))
        kinds = [str(rng.choice(["crossing", "stopping", "opposite"])) for _ in range(pick)]
        kinds = kinds[:1] if "opposite" in kinds else kinds
    else:
        kinds = []
    obstacles: list[dict[str, Any]] = []
    stop_side: list[float] = []  # the side the first obstacle that stops came from
    for kind in kinds:
        drawn = (
            _opposite_pair(rng, tube) if kind == "opposite" else [_one(kind, rng, tube, stop_side)]
        )
        if any(o is None for o in drawn):
            return None
        obstacles.extend(o for o in drawn if o is not None)
    for i, o in enumerate(obstacles):
        o["id"] = i
    return obstacles


def _one(
    kind: str, rng: np.random.Generator, tube: _Tube, stop_side: list[float]
) -> dict[str, Any] | None:
    """One obstacle of `kind`. Obstacles that stop all come from one side (`stop_side` holds
    it once drawn): two stopped from opposite sides near one station can close the tube, which
    cannot bend both ways (a 0.37 m gap between two bodies, where an agent needs r'_min)."""
    s = _meeting_place(rng, tube.layout)
    side = float(rng.choice([-1.0, 1.0]))
    if kind == "stopping":
        if not stop_side:
            stop_side.append(side)
        return _stopping(rng, tube, s, stop_side[0])
    return _crossing(rng, tube, s, side)


def _opposite_pair(rng: np.random.Generator, tube: _Tube) -> list[dict[str, Any] | None]:
    s = _meeting_place(rng, tube.layout)
    first = _crossing(rng, tube, s, 1.0, through=False)
    second = _crossing(rng, tube, s + _uniform(rng, (-1.0, 1.0)), -1.0, through=False)
    return [first, second]


def _meeting_place(rng: np.random.Generator, layout: Layout) -> float:
    """An arc length between the start grid's head and the exit grid's tail."""
    t = layout.tube
    head = max(t.project(p[:2]) for p in layout.starts.values())
    tail = min(t.project(task.exit_slot[:2]) for task in layout.tasks.values())
    return _uniform(rng, (head + 1.5, max(head + 1.6, tail - 1.5)))


def _crossing(
    rng: np.random.Generator, tube: _Tube, s: float, side: float, through: bool = True
) -> dict[str, Any] | None:
    """An obstacle from `side` of the tube across it at arc length s, there when the swarm is:
    through it and out of the other side, or (not `through`) in to the centreline and back."""
    t = tube.layout.tube
    shape, size = _body(rng)
    speed = _uniform(rng, OBSTACLE_SPEED)
    angle = math.radians(_uniform(rng, CROSSING_ANGLE)) * float(rng.choice([-1.0, 1.0]))
    centre, tangent, normal = t.point_at(s), t.tangent_at(s), t.normal_at(s)
    # direction of travel: towards the tube from `side`, `angle` off the tube's direction
    direction = -side * (math.sin(abs(angle)) * normal) + math.cos(angle) * tangent
    reach = _radius(t, s) + tube.scenario.tube.elastic.deform_threshold + max(size) + 0.5
    t_meet = _meeting_time(rng, tube.layout, s)
    near = (_radius(t, s) + max(size) + 0.3) / math.sin(abs(angle))  # just outside the tube
    if speed * t_meet < near:
        return None  # too slow to be there in time from outside the tube: draw again
    approach = _approach(speed, t_meet, near, reach)
    start = centre - direction * approach
    if through:
        path = [start, centre + direction * reach]
    else:
        depth = _uniform(rng, (0.3, 0.9)) * _radius(t, s)  # how far in it comes
        turn = centre - direction * (_radius(t, s) - depth) / math.sin(abs(angle))
        path = [start, turn, start]
    obstacle = _obstacle(shape, size, path, speed, t_meet - approach / speed, t.z_max + 1.0)
    return obstacle if _clear_of_grids(obstacle, tube.layout) else None


def _stopping(
    rng: np.random.Generator, tube: _Tube, s: float, side: float
) -> dict[str, Any] | None:
    """An obstacle that comes in from `side` and stops with its centre inside the tube, off the
    centreline (so the elastic tube has a side to bend to), and stays."""
    t = tube.layout.tube
    shape, size = _body(rng)
    speed = _uniform(rng, OBSTACLE_SPEED)
    centre, normal = t.point_at(s), t.normal_at(s)
    radius = _radius(t, s)
    stop = centre + side * normal * _uniform(rng, (0.25, 0.8)) * radius
    reach = radius + tube.scenario.tube.elastic.deform_threshold + max(size) + 0.5
    t_meet = _meeting_time(rng, tube.layout, s)
    if speed * t_meet < radius + max(size) + 0.3:
        return None
    approach = _approach(speed, t_meet, radius + max(size) + 0.3, reach)
    start = centre + side * normal * approach
    obstacle = _obstacle(
        shape, size, [start, stop], speed, t_meet - approach / speed, t.z_max + 1.0
    )
    return obstacle if _clear_of_grids(obstacle, tube.layout) else None


def _approach(speed: float, t_meet: float, near: float, far: float) -> float:
    """How far from the tube's centreline an obstacle starts so as to get there at t_meet: from
    outside the deformation zone (`far`) if it has the time, else from where it has (at least
    `near`, outside the tube: the callers draw again when even that is too far)."""
    return float(np.clip(speed * t_meet, near, max(near, far)))


def _meeting_time(rng: np.random.Generator, layout: Layout, s: float) -> float:
    head = max(layout.tube.project(p[:2]) for p in layout.starts.values())
    return max(0.0, (s - head) / SWARM_SPEED) * _uniform(rng, (0.6, 1.4))


def _body(rng: np.random.Generator) -> tuple[str, tuple[float, float]]:
    if rng.random() < 0.5:
        r = _uniform(rng, OBSTACLE_SIZE)
        return "circle", (r, r)
    a, b = sorted((_uniform(rng, OBSTACLE_SIZE), _uniform(rng, OBSTACLE_SIZE)), reverse=True)
    return "ellipse", (a, b)


def _obstacle(
    shape: str,
    size: tuple[float, float],
    path: list[np.ndarray],
    speed: float,
    t_start: float,
    height: float,
) -> dict[str, Any]:
    return {
        "id": 0,
        "shape": shape,
        "size": [round(v, 3) for v in size],
        "height": height,
        "path": [[round(float(v), 3) for v in p] for p in path],
        "speed": round(speed, 3),
        "t_start": round(max(t_start, 0.0), 2),
    }


def _clear_of_grids(obstacle: dict[str, Any], layout: Layout) -> bool:
    """The obstacle's whole path keeps GRID_CLEARANCE from every start and exit slot."""
    line = shapely.LineString(obstacle["path"])
    slots = [p[:2] for p in layout.starts.values()] + [
        task.exit_slot[:2] for task in layout.tasks.values()
    ]
    room = max(obstacle["size"]) + GRID_CLEARANCE
    return all(line.distance(shapely.Point(p)) > room for p in slots)


# --- helpers -------------------------------------------------------------------------------------


def _duration(layout: Layout, obstacles: bool) -> float:
    """Time enough for the slowest agent with waits for obstacles; a run ends when all arrive."""
    return float(math.ceil(40.0 + 3.0 * layout.tube.length + (30.0 if obstacles else 0.0)))


def _radius(tube: Tube, s: float) -> float:
    """The nominal tube radius at arc length s."""
    return float(tube.effective_radius_at(s)) + 0.5 * tube.r_safe


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _rounded(segment: dict[str, Any]) -> dict[str, Any]:
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in segment.items()}
