"""The Foxglove scene: builder content and geometry, its JSON schema, the 5 Hz scene clock, and the
recorder writing it into the log (checked against a rebuild from the recorded messages)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_runtime.geometry import TubeGeometryError, waypoint_frames
from swarm_runtime.keys import Keys
from swarm_runtime.messages import (
    AgentState,
    AptMsg,
    HullMsg,
    ObstacleMsg,
    TubeState,
    encode,
)
from swarm_runtime.recorder import Recording
from swarm_runtime.recording import LogWriter
from swarm_runtime.scene_builder import (
    OBSTACLE,
    SCENE_PERIOD_NS,
    SCENE_SCHEMA_NAME,
    SceneBuilder,
    SceneClock,
    agent_color,
    boundaries,
    scene_schema,
)
from tools.bench.analyze import write_synthetic_log
from tools.logs import open_log
from tools.scene_replay import frames, recorded_scenes, run_context, scenes
from tube_service.tube import Tube

R_SAFE, THETA_Z = 0.4, 2.0


def _tube(radius: float = 1.0, version: int = 0, stamp: int = 0, seq: int = 1) -> TubeState:
    xs = [0.0, 1.0, 2.0, 3.0]
    return TubeState(stamp_ns=stamp, seq=seq, version=version, centreline=[(x, 0.0) for x in xs],
                     radii=[radius] * 4, z_min=0.9, z_max=1.1, r_safe=R_SAFE)  # fmt: skip


def _state(i: int, p: tuple[float, float, float], stamp: int = 0) -> AgentState:
    return AgentState(stamp_ns=stamp, seq=1, agent_id=i, p=p, vel=(0.0, 0.0, 0.0))


def _entities(scene: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {e["id"]: e for e in scene["entities"]}


def _check(value: Any, schema: dict[str, Any], where: str = "$") -> None:
    """A small JSON Schema checker for the keywords scene_schema uses (no jsonschema installed)."""
    kind = schema.get("type")
    if kind == "object":
        assert isinstance(value, dict), where
        missing = set(schema.get("required", [])) - set(value)
        assert not missing, f"{where}: missing {sorted(missing)}"
        for name, sub in schema.get("properties", {}).items():
            if name in value:
                _check(value[name], sub, f"{where}.{name}")
    elif kind == "array":
        assert isinstance(value, list), where
        for i, item in enumerate(value):
            _check(item, schema["items"], f"{where}[{i}]")
    elif kind == "number":
        assert isinstance(value, (int, float)) and not isinstance(value, bool), where
        assert math.isfinite(value), where
    elif kind == "integer":
        assert isinstance(value, int) and not isinstance(value, bool), where
        assert value >= schema.get("minimum", value), where
    elif kind == "boolean":
        assert isinstance(value, bool), where
    elif kind == "string":
        assert isinstance(value, str), where
    if "enum" in schema:
        assert value in schema["enum"], where


def _full_builder() -> SceneBuilder:
    b = SceneBuilder(R_SAFE, THETA_Z)
    b.feed("tube_state", _tube())
    b.feed("truth", _state(0, (0.5, 0.2, 1.0)))
    b.feed("state", _state(0, (9.0, 9.0, 9.0)))  # measured: the true state wins
    b.feed("state", _state(1, (1.5, -0.2, 1.0)))  # only measured: used
    verts = [(2.0, -0.8), (2.0, 0.8), (0.0, 0.8), (0.0, -0.8)]
    b.feed("hull", HullMsg(stamp_ns=0, seq=1, agent_id=0, normals=[(1.0, 0.0)] * 4,
                           offsets=[1.0] * 4, z_min=0.9, z_max=1.1, subgoal=(2.0, 0.0, 1.0),
                           vertices=verts))  # fmt: skip
    b.feed("apt", AptMsg(stamp_ns=0, seq=1, agent_id=0, t0_ns=0, h=0.2,
                         points=[(0.6, 0.2, 1.0), (0.7, 0.2, 1.0)]))  # fmt: skip
    b.feed("obstacle", ObstacleMsg(stamp_ns=0, seq=1, obstacle_id=3, shape="ellipse",
                                   size=(0.3, 0.2), height=2.0, heading=0.5, position=(1.0, 2.0),
                                   velocity=(1.0, -0.5)))  # fmt: skip
    b.feed("obstacle", ObstacleMsg(stamp_ns=0, seq=1, obstacle_id=4, shape="box",
                                   size=(0.25, 0.1), height=1.5, heading=0.0,
                                   position=(5.0, 0.0)))  # fmt: skip
    return b


def test_scene_holds_every_kind_of_entity_with_the_right_geometry() -> None:
    scene = _full_builder().scene(1_500_000_000)
    ents = _entities(scene)
    assert set(ents) == {"tube", "tube/nominal", "agent/0", "agent/1", "hull/0", "obstacle/3",
                         "obstacle/4"}  # fmt: skip
    assert scene["deletions"] == [{"timestamp": {"sec": 1, "nsec": 500_000_000}, "type": 1,
                                   "id": ""}]  # fmt: skip
    for e in ents.values():
        assert e["timestamp"] == {"sec": 1, "nsec": 500_000_000}
        assert e["frame_id"] == "world" and e["frame_locked"] is False
    # The agent's safety ellipsoid: diameter r'_min across, theta_z r'_min high, at the truth.
    (sphere,) = ents["agent/0"]["spheres"]
    assert sphere["size"] == {"x": R_SAFE, "y": R_SAFE, "z": THETA_Z * R_SAFE}
    assert sphere["pose"]["position"] == {"x": 0.5, "y": 0.2, "z": 1.0}
    assert ents["agent/1"]["spheres"][0]["pose"]["position"]["x"] == 1.5
    (apt,) = ents["agent/0"]["lines"]
    assert apt["type"] == 0 and [p["x"] for p in apt["points"]] == [0.6, 0.7]
    (label,) = ents["agent/0"]["texts"]  # its id, above the ellipsoid, facing the camera
    assert label["text"] == "0" and label["billboard"] and label["scale_invariant"]
    assert label["pose"]["position"]["z"] > 1.0 + THETA_Z * R_SAFE / 2
    (hull,) = ents["hull/0"]["lines"]  # the hull: an entity of its own, to toggle
    assert hull["type"] == 1  # a loop: closed polygon of the hull's vertices
    assert [(p["x"], p["y"], p["z"]) for p in hull["points"]] == [
        (2.0, -0.8, 1.0), (2.0, 0.8, 1.0), (0.0, 0.8, 1.0), (0.0, -0.8, 1.0)]  # fmt: skip
    # Obstacles: a cylinder extrapolated 1.5 s at its velocity, a cube, both of footprint x height.
    (cyl,) = ents["obstacle/3"]["cylinders"]
    assert cyl["pose"]["position"] == pytest.approx({"x": 2.5, "y": 1.25, "z": 1.0})
    assert cyl["size"] == {"x": 0.6, "y": 0.4, "z": 2.0}
    assert cyl["pose"]["orientation"]["z"] == pytest.approx(math.sin(0.25))
    (cube,) = ents["obstacle/4"]["cubes"]
    assert cube["size"] == {"x": 0.5, "y": 0.2, "z": 1.5} and not ents["obstacle/4"]["cylinders"]


def test_tube_walls_and_effective_boundary_are_offset_by_their_radii() -> None:
    for radius in (1.0, 0.25):  # 0.25 < r'_min: R_tube = r'_min / 2 (the max() branch)
        b = SceneBuilder(R_SAFE, THETA_Z)
        b.feed("tube_state", _tube(radius))
        tube = _entities(b.scene(0))["tube"]
        wall_l, wall_r, eff_l, eff_r = tube["lines"]
        r_eff = max(radius - R_SAFE / 2, R_SAFE / 2)
        assert {p["y"] for p in wall_l["points"]} == {radius}
        assert {p["y"] for p in wall_r["points"]} == {-radius}
        assert [p["y"] for p in eff_l["points"]] == pytest.approx([r_eff] * 4)
        assert [p["y"] for p in eff_r["points"]] == pytest.approx([-r_eff] * 4)
        (floor,) = tube["triangles"]
        assert len(floor["points"]) == 3 * 2 * 3  # two triangles per quadrangle, 3 quadrangles
        assert {p["z"] for p in floor["points"]} == {0.9}


def test_nominal_tube_is_the_first_and_the_current_one_the_newest() -> None:
    b = SceneBuilder(R_SAFE, THETA_Z)
    b.feed("tube_state", _tube(1.0, version=0, stamp=0, seq=1))
    b.feed("tube_state", _tube(1.5, version=3, stamp=400, seq=3))
    b.feed("tube_state", _tube(1.2, version=2, stamp=200, seq=2))  # late: not the current one
    ents = _entities(b.scene(500))
    assert {p["y"] for p in ents["tube"]["lines"][0]["points"]} == {1.5}
    assert {p["y"] for p in ents["tube/nominal"]["lines"][0]["points"]} == {1.0}


def test_scene_validates_against_its_schema_and_names_foxglove_types() -> None:
    schema = scene_schema()
    scene = json.loads(_full_builder().encode(123))
    _check(scene, schema)
    assert schema["title"] == SCENE_SCHEMA_NAME == "foxglove.SceneUpdate"
    entity = schema["properties"]["entities"]["items"]
    assert entity["title"] == "foxglove.SceneEntity"
    for name in ("cubes", "spheres", "cylinders", "lines", "triangles"):
        assert name in entity["required"]
        assert entity["properties"][name]["items"].get("title", "").startswith("foxglove.")
    # The checker itself rejects what Foxglove would not read.
    bad = json.loads(_full_builder().encode(123))
    del bad["entities"][0]["frame_id"]
    with pytest.raises(AssertionError):
        _check(bad, schema)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=2, max_size=12), st.floats(0.3, 2.0))
def test_scene_walls_are_the_tube_cores_boundary_chains(ys: list[float], spacing: float) -> None:
    c = np.column_stack([np.arange(len(ys)) * spacing, np.asarray(ys) * 0.2])
    m = TubeState(stamp_ns=0, seq=1, version=0, centreline=[tuple(p) for p in c.tolist()],
                  radii=[1.0] * len(ys), z_min=0.9, z_max=1.1, r_safe=R_SAFE)  # fmt: skip
    try:
        tube = Tube(c, np.ones(len(ys)), 0.9, 1.1, R_SAFE)
    except TubeGeometryError:
        try:
            waypoint_frames(c)
        except TubeGeometryError:  # no frames: the core refuses it, the scene does not draw it
            assert boundaries(m) is None
        return  # a fold: the core refuses it, the scene draws what it was sent
    walls = boundaries(m)
    assert walls is not None
    for drawn, core in ((walls["wall"], tube.boundary_chains(False)),
                        (walls["effective"], tube.boundary_chains(True))):  # fmt: skip
        assert all(np.array_equal(a, b) for a, b in zip(drawn, core, strict=True))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.integers(0, 3 * SCENE_PERIOD_NS), min_size=1, max_size=60))
def test_scene_clock_draws_each_period_once_before_later_stamps(steps: list[int]) -> None:
    stamps = np.cumsum(steps).tolist()
    clock = SceneClock()
    due = [(s, clock.due(s)) for s in stamps]
    times = [t for _, t in due if t is not None]
    assert times == sorted(set(times))  # strictly increasing, never twice
    for s, t in due:
        if t is not None:
            assert t % SCENE_PERIOD_NS == 0 and t < s <= t + SCENE_PERIOD_NS + max(steps)
    # Stamps that advance by at most one period leave no boundary without a scene (>= 5 Hz).
    if max(steps) <= SCENE_PERIOD_NS and stamps[-1] > 0:
        expected = list(range(0, stamps[-1], SCENE_PERIOD_NS))
        assert times == expected[: len(times)] and len(expected) - len(times) <= 1


def test_recorder_writes_the_scene_at_5_hz_and_a_rebuild_gives_the_same_bytes(
    tmp_path: Path,
) -> None:
    log = write_synthetic_log(tmp_path / "run.mcap", agents=3, duration_s=4.0, run_id="scene-t")
    reader = open_log(log.path)
    ctx = run_context(reader)
    recorded = list(recorded_scenes(reader, ctx.keys))
    assert recorded and all(m.schema_name == SCENE_SCHEMA_NAME for m in recorded)
    # a sim-clock log: publish and log time are run time anchored at the run's start
    assert ctx.anchor_ns is not None and ctx.anchor_ns > 1_700_000_000_000_000_000
    stamps = [m.publish_time_ns - ctx.anchor_ns for m in recorded]
    assert stamps == list(range(0, 4_000_000_001, SCENE_PERIOD_NS))  # 5 Hz, and the final one
    assert all(m.log_time_ns == m.publish_time_ns for m in recorded)
    rebuilt = list(scenes(reader, ctx))
    assert [(m.publish_time_ns, m.log_time_ns, m.data) for m in recorded] == rebuilt
    scene = json.loads(recorded[-1].data)  # its timestamps are on the log's axis too (a date)
    shown = scene["entities"][0]["timestamp"]
    assert shown["sec"] * 10**9 + shown["nsec"] == recorded[-1].log_time_ns
    last = _entities(scene)
    assert {"tube", "agent/0", "agent/1", "agent/2", "obstacle/0"} <= set(last)
    # Frames carry the same state: every agent, its hull and APT, at the frame's time.
    fr = list(frames(reader, ctx))
    assert [f.t_ns for f in fr] == stamps
    assert set(fr[-1].agents) == {0, 1, 2} and set(fr[-1].hulls) == {0, 1, 2}


def test_recording_without_a_builder_writes_no_scene(tmp_path: Path) -> None:
    keys = Keys("plain")
    with LogWriter(tmp_path / "x.mcap", {}) as w:
        rec = Recording(w, keys)
        for k in range(5):
            rec.add(keys.truth(0), encode(_state(0, (0.0, 0.0, 1.0), k * SCENE_PERIOD_NS)), k + 1)
        rec.close()
    info = open_log(tmp_path / "x.mcap").info()
    assert [c.schema for c in info.channels] == ["AgentState"]


def test_a_drawing_error_costs_the_scene_not_the_recording(tmp_path: Path) -> None:
    class Broken(SceneBuilder):
        def scene(self, t_ns: int) -> dict[str, Any]:
            raise RuntimeError("boom")

    keys = Keys("broken")
    with LogWriter(tmp_path / "x.mcap", {}) as w:
        rec = Recording(w, keys, Broken(R_SAFE, THETA_Z))
        for k in range(4):
            rec.add(keys.truth(0), encode(_state(0, (0.0, 0.0, 1.0), k * SCENE_PERIOD_NS)), k + 1)
        rec.close()
    assert rec.scene_errors >= 1
    reader = open_log(tmp_path / "x.mcap")
    assert [msgspec.json.decode(m.data)["seq"] for m in reader.messages()] == [1, 1, 1, 1]


def test_agent_colours_are_distinct_for_36_agents_and_apart_from_the_obstacles() -> None:
    colours = [agent_color(i)[:3] for i in range(36)]
    pairs = [math.dist(a, b) for i, a in enumerate(colours) for b in colours[i + 1 :]]
    assert min(pairs) > 0.15  # RGB distance: agents 0/10, 1/11 no longer share one
    assert min(math.dist(c, OBSTACLE[:3]) for c in colours) > 0.3
