"""The Foxglove scene of a run: tube, hulls, agents, APTs and obstacles as a `foxglove.SceneUpdate`.

Pure (no Zenoh, no tube_service): `SceneBuilder` keeps the newest message of every kind it is fed
and `scene(t_ns)` turns them into one SceneUpdate dict in Foxglove's JSON encoding, so that a log
opened in Foxglove's 3D panel shows the flight. The recorder calls it every `SCENE_PERIOD_NS` of
run time and writes the result on `swarm/<run>/scene` (topic `/scene`) with schema name
`SCENE_SCHEMA_NAME`.

What is drawn (frame "world", z up):

- the tube: the wall (radius R) and the effective boundary (R_tube = max(R - r'_min/2, r'_min/2),
  where agent centres may be) of the current, possibly deformed, tube as line strips, the
  effective region as a translucent floor of triangles at z_min, and the nominal (first seen,
  undeformed) wall in grey;
- each agent's local hull as a line loop of its vertices at the middle of its altitude band, an
  entity of its own (`hull/<i>`, to toggle apart from the agents);
- each agent (entity `agent/<i>`) as its safety ellipsoid: a sphere of diameter r'_min
  horizontally and theta_z * r'_min vertically (two agents touch exactly when their ellipsoidal
  distance is r'_min), in its own colour (`agent_color`: 36 distinct, none near the obstacles'
  red), with its id as a label above it and its APT as a line strip;
- obstacles as cylinders (circle, ellipse) or cubes (box) of their footprint and height,
  extrapolated at their reported velocity to the scene time.

Every update first deletes all entities older than itself, so a scene is complete on its own (an
agent or obstacle that stops reporting disappears) and seeking in Foxglove shows the right one.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence
from typing import Any

import msgspec
import numpy as np

from swarm_runtime.geometry import (
    TubeGeometryError,
    boundary_chains,
    effective_radii,
    waypoint_frames,
)
from swarm_runtime.messages import AgentState, AptMsg, HullMsg, Message, ObstacleMsg, TubeState

SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
SCENE_PERIOD_NS = 200_000_000  # 5 Hz of run time
FRAME_ID = "world"
FLOOR_ALPHA = 0.12

Json = dict[str, Any]
Color = tuple[float, float, float, float]

WALL: Color = (0.15, 0.35, 0.85, 1.0)
EFFECTIVE: Color = (0.15, 0.35, 0.85, 0.55)
NOMINAL: Color = (0.55, 0.55, 0.55, 0.6)
HULL: Color = (0.1, 0.65, 0.3, 0.9)
OBSTACLE: Color = (0.85, 0.2, 0.15, 0.75)
AGENT_ALPHA = 0.85
# 36 agent colours: 12 hues kept off the obstacles' red (hue 0.10-0.90 of the circle), at three
# lightnesses; consecutive ids are 5 hues apart, so neighbours in a formation differ at a glance.
_HUES = tuple(0.10 + k * 0.80 / 11 for k in range(12))
_LEVELS = ((0.45, 0.85), (0.30, 0.90), (0.68, 0.80))  # (lightness, saturation)
_PALETTE: tuple[Color, ...] = tuple(
    (*colorsys.hls_to_rgb(_HUES[i * 5 % 12], *_LEVELS[i // 12]), AGENT_ALPHA) for i in range(36)
)
LABEL: Color = (1.0, 1.0, 1.0, 1.0)


def agent_color(i: int) -> Color:
    """Agent i's colour in the scene and the figures: distinct for 36 agents, none near the
    obstacles' red."""
    return _PALETTE[i % len(_PALETTE)]


# -- geometry (the tube core's frames and effective radii, swarm_runtime.geometry) -----------


def boundaries(m: TubeState) -> dict[str, tuple[np.ndarray, np.ndarray]] | None:
    """The wall (radius R) and the effective boundary (R_tube) of a tube state, as (left, right)
    polylines (n, 2); None for a centreline that is no tube (fewer than two waypoints, coincident
    ones or a reversal: the tube core refuses it, so it is not drawn either)."""
    c = np.asarray(m.centreline, dtype=float).reshape(-1, 2)
    radii = np.asarray(m.radii, dtype=float)
    if len(c) < 2:
        return None
    try:
        _, normals, _ = waypoint_frames(c)
    except TubeGeometryError:
        return None
    return {
        "wall": boundary_chains(c, normals, radii),
        "effective": boundary_chains(c, normals, effective_radii(radii, m.r_safe)),
    }


# -- Foxglove JSON helpers --------------------------------------------------------------------


def _time(t_ns: int) -> Json:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _color(c: Color) -> Json:
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> Json:
    return {
        "position": {"x": x, "y": y, "z": z},
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
    }


def _points(xy: np.ndarray, z: float | np.ndarray) -> list[Json]:
    xyz = np.column_stack([xy, np.broadcast_to(z, (len(xy),))]) if len(xy) else xy
    return [{"x": p[0], "y": p[1], "z": p[2]} for p in np.asarray(xyz).tolist()]


LINE_STRIP, LINE_LOOP = 0, 1


def _label(text: str, p: Sequence[float], height: float) -> Json:
    """An id label just above an agent, facing the camera at a fixed size on screen."""
    return {
        "pose": _pose(p[0], p[1], p[2] + 0.5 * height + 0.05),
        "billboard": True,
        "font_size": 14.0,
        "scale_invariant": True,
        "color": _color(LABEL),
        "text": text,
    }


def _line(kind: int, points: list[Json], color: Color, thickness: float = 0.02) -> Json:
    return {
        "type": kind,
        "pose": _pose(),
        "thickness": thickness,
        "scale_invariant": False,
        "points": points,
        "color": _color(color),
        "colors": [],
        "indices": [],
    }


def _entity(t_ns: int, eid: str, **primitives: list[Json]) -> Json:
    entity: Json = {
        "timestamp": _time(t_ns),
        "frame_id": FRAME_ID,
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},  # kept until the next update deletes it
        "frame_locked": False,
        "metadata": [],
    }
    for name in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts"):
        entity[name] = primitives.get(name, [])
    entity["models"] = []
    return entity


def _floor(left: np.ndarray, right: np.ndarray, z: float, color: Color) -> Json:
    """The region between two boundary polylines as a triangle list (two per quadrangle)."""
    a, b, c, d = left[:-1], right[:-1], right[1:], left[1:]
    tri = np.stack([a, b, c, a, c, d], axis=1).reshape(-1, 2)
    return {"pose": _pose(), "points": _points(tri, z), "color": _color(color), "colors": [],
            "indices": []}  # fmt: skip


# -- the builder ------------------------------------------------------------------------------


class SceneBuilder:
    """Keeps the newest tube state, agent states, hulls, APTs and obstacles; draws them.

    `r_safe` is r'_min and `theta_z` the vertical scale of the safety ellipsoid (PlannerConfig).
    Feed it decoded messages with the key kind they came on ("truth" wins over "state" for the
    agent's position); `scene(t_ns)` is a pure function of what was fed.
    """

    def __init__(self, r_safe: float, theta_z: float) -> None:
        self.r_safe = float(r_safe)
        self.theta_z = float(theta_z)
        self.tube: TubeState | None = None
        self.nominal: TubeState | None = None  # the first tube state: the undeformed tube
        self.truth: dict[int, AgentState] = {}
        self.state: dict[int, AgentState] = {}
        self.hulls: dict[int, HullMsg] = {}
        self.apts: dict[int, AptMsg] = {}
        self.obstacles: dict[int, ObstacleMsg] = {}
        # The tube's primitives, cached with the (tube, nominal) messages they were drawn from.
        self._walls: tuple[TubeState, TubeState, list[dict[str, list[Json]]]] | None = None

    def feed(self, kind: str, msg: Message) -> None:
        """Take one message that came on a key of `kind` (keys.ParsedKey.kind)."""
        if isinstance(msg, TubeState):
            if self.nominal is None or msg.version < self.nominal.version:
                self.nominal = msg
            if self.tube is None or (msg.stamp_ns, msg.seq) >= (self.tube.stamp_ns, self.tube.seq):
                self.tube = msg
        elif isinstance(msg, AgentState):
            store = self.truth if kind == "truth" else self.state
            _keep_newest(store, msg.agent_id, msg)
        elif isinstance(msg, HullMsg):
            _keep_newest(self.hulls, msg.agent_id, msg)
        elif isinstance(msg, AptMsg):
            _keep_newest(self.apts, msg.agent_id, msg)
        elif isinstance(msg, ObstacleMsg):
            _keep_newest(self.obstacles, msg.obstacle_id, msg)

    def scene(self, t_ns: int, shown_ns: int | None = None) -> Json:
        """The SceneUpdate at run time t_ns (a dict ready for JSON), its timestamps `shown_ns`
        (the scene message's log time, on the log's axis; default t_ns)."""
        entities = [*self._tube_entities(t_ns), *self._agent_entities(t_ns)]
        entities += [self._obstacle(t_ns, o) for _, o in sorted(self.obstacles.items())]
        stamp = _time(t_ns if shown_ns is None else shown_ns)
        for entity in entities:
            entity["timestamp"] = stamp
        deletions = [{"timestamp": stamp, "type": 1, "id": ""}]  # ALL older than this scene
        return {"deletions": deletions, "entities": entities}

    def encode(self, t_ns: int, shown_ns: int | None = None) -> bytes:
        return msgspec.json.encode(self.scene(t_ns, shown_ns))

    # -- entities ------------------------------------------------------------------------------

    def _tube_entities(self, t_ns: int) -> list[Json]:
        if self.tube is None:
            return []
        nominal = self.nominal or self.tube
        w = self._walls
        if w is None or w[0] is not self.tube or w[1] is not nominal:  # only when it changed
            w = self._walls = (self.tube, nominal, self._tube_primitives(self.tube, nominal))
        tube, nom = w[2]
        return [_entity(t_ns, "tube", **tube), _entity(t_ns, "tube/nominal", **nom)]

    def _tube_primitives(self, tube: TubeState, nominal: TubeState) -> list[dict[str, list[Json]]]:
        drawn: dict[str, list[Json]] = {"lines": [], "triangles": []}
        walls, z = boundaries(tube), 0.5 * (tube.z_min + tube.z_max)
        if walls is not None:
            lines = [_line(LINE_STRIP, _points(side, z), WALL, 0.03) for side in walls["wall"]]
            lines += [_line(LINE_STRIP, _points(s, z), EFFECTIVE) for s in walls["effective"]]
            floor = _floor(*walls["effective"], tube.z_min, (*EFFECTIVE[:3], FLOOR_ALPHA))
            drawn = {"lines": lines, "triangles": [floor]}
        nominal_walls, nz = boundaries(nominal), 0.5 * (nominal.z_min + nominal.z_max)
        sides = nominal_walls["wall"] if nominal_walls is not None else ()
        nom = [_line(LINE_STRIP, _points(s, nz), NOMINAL, 0.015) for s in sides]
        return [drawn, {"lines": nom}]

    def _agent_entities(self, t_ns: int) -> list[Json]:
        out = []
        for i in sorted(set(self.truth) | set(self.state) | set(self.hulls) | set(self.apts)):
            prims: dict[str, list[Json]] = {"spheres": [], "lines": []}
            pos = self.truth.get(i) or self.state.get(i)
            if pos is not None:
                d = self.r_safe
                prims["spheres"].append({
                    "pose": _pose(*pos.p),
                    "size": {"x": d, "y": d, "z": self.theta_z * d},
                    "color": _color(agent_color(i)),
                })  # fmt: skip
                prims["texts"] = [_label(str(i), pos.p, self.theta_z * d)]
            apt = self.apts.get(i)
            if apt is not None and apt.points:
                pts = [{"x": p[0], "y": p[1], "z": p[2]} for p in apt.points]
                prims["lines"].append(_line(LINE_STRIP, pts, agent_color(i), 0.015))
            out.append(_entity(t_ns, f"agent/{i}", **prims))
            hull = self.hulls.get(i)
            if hull is not None and hull.vertices:  # its own entity: toggled apart from agents
                z = 0.5 * (hull.z_min + hull.z_max)
                loop = _points(np.asarray(hull.vertices, dtype=float), z)
                out.append(_entity(t_ns, f"hull/{i}", lines=[_line(LINE_LOOP, loop, HULL, 0.02)]))
        return out

    def _obstacle(self, t_ns: int, o: ObstacleMsg) -> Json:
        dt = max(t_ns - o.stamp_ns, 0) * 1e-9
        x, y = o.position[0] + o.velocity[0] * dt, o.position[1] + o.velocity[1] * dt
        prim = {
            "pose": _pose(x, y, 0.5 * o.height, o.heading),
            "size": {"x": 2 * o.size[0], "y": 2 * o.size[1], "z": o.height},
            "color": _color(OBSTACLE),
        }
        if o.shape == "box":
            return _entity(t_ns, f"obstacle/{o.obstacle_id}", cubes=[prim])
        prim.update(bottom_scale=1.0, top_scale=1.0)
        return _entity(t_ns, f"obstacle/{o.obstacle_id}", cylinders=[prim])


def _keep_newest(store: dict[int, Any], key: int, msg: Message) -> None:
    old = store.get(key)
    if old is None or (msg.stamp_ns, msg.seq) >= (old.stamp_ns, old.seq):
        store[key] = msg


class SceneClock:
    """When to draw: one scene per `period_ns` of run time, by message stamps.

    `due(stamp_ns)` returns the scene times (multiples of the period) that a message stamped
    `stamp_ns` closes: every boundary strictly before the stamp, so the scene at T contains every
    message stamped <= T that arrived before the first message stamped later. A jump in stamps
    (a quiet bus) gives at most one scene, at the last boundary passed, not a burst.
    """

    def __init__(self, period_ns: int = SCENE_PERIOD_NS) -> None:
        if period_ns <= 0:
            raise ValueError("period_ns must be > 0")
        self.period_ns = period_ns
        self.next_ns = 0
        self.last_ns: int | None = None

    def due(self, stamp_ns: int) -> int | None:
        if stamp_ns <= self.next_ns:
            return None
        t = ((stamp_ns - 1) // self.period_ns) * self.period_ns  # last boundary < stamp
        self.next_ns = t + self.period_ns
        self.last_ns = t
        return t


# -- the JSON schema (Foxglove's foxglove.SceneUpdate, the fields written here) ---------------


def _obj(props: dict[str, Json], title: str | None = None) -> Json:
    out: Json = {"type": "object", "properties": props, "required": sorted(props)}
    if title:
        out["title"] = title
    return out


def _array(items: Json) -> Json:
    return {"type": "array", "items": items}


def scene_schema() -> Json:
    """JSON Schema of foxglove.SceneUpdate for the primitives this module writes (arrows and
    models are declared as arrays and always written empty)."""
    num, integer = {"type": "number"}, {"type": "integer"}
    vec3 = _obj({"x": num, "y": num, "z": num}, "foxglove.Vector3")
    point3 = _obj({"x": num, "y": num, "z": num}, "foxglove.Point3")
    quat = _obj({"x": num, "y": num, "z": num, "w": num}, "foxglove.Quaternion")
    pose = _obj({"position": vec3, "orientation": quat}, "foxglove.Pose")
    color = _obj({"r": num, "g": num, "b": num, "a": num}, "foxglove.Color")
    time_ = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": integer}, "time")
    duration = _obj({"sec": integer, "nsec": integer}, "duration")
    shaped = {"pose": pose, "size": vec3, "color": color}
    line = _obj(
        {"type": {"type": "integer", "enum": [0, 1, 2]}, "pose": pose, "thickness": num,
         "scale_invariant": {"type": "boolean"}, "points": _array(point3), "color": color,
         "colors": _array(color), "indices": _array(integer)},
        "foxglove.LinePrimitive",
    )  # fmt: skip
    triangles = _obj(
        {"pose": pose, "points": _array(point3), "color": color, "colors": _array(color),
         "indices": _array(integer)},
        "foxglove.TriangleListPrimitive",
    )  # fmt: skip
    cylinder = _obj({**shaped, "bottom_scale": num, "top_scale": num}, "foxglove.CylinderPrimitive")
    text = _obj(
        {"pose": pose, "billboard": {"type": "boolean"}, "font_size": num,
         "scale_invariant": {"type": "boolean"}, "color": color, "text": {"type": "string"}},
        "foxglove.TextPrimitive",
    )  # fmt: skip
    entity = _obj(
        {
            "timestamp": time_, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": duration, "frame_locked": {"type": "boolean"},
            "metadata": _array(_obj({"key": {"type": "string"}, "value": {"type": "string"}})),
            "arrows": _array({"type": "object"}), "texts": _array(text),
            "models": _array({"type": "object"}),
            "cubes": _array(_obj(shaped, "foxglove.CubePrimitive")),
            "spheres": _array(_obj(shaped, "foxglove.SpherePrimitive")),
            "cylinders": _array(cylinder), "lines": _array(line), "triangles": _array(triangles),
        },
        "foxglove.SceneEntity",
    )  # fmt: skip
    deletion = _obj(
        {"timestamp": time_, "type": {"type": "integer", "enum": [0, 1]}, "id": {"type": "string"}},
        "foxglove.SceneEntityDeletion",
    )
    schema = _obj({"deletions": _array(deletion), "entities": _array(entity)})
    schema["title"] = SCENE_SCHEMA_NAME
    schema["description"] = "An update to the entities displayed in a 3D scene"
    return schema
