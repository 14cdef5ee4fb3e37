"""Wire messages: round trips, every rejection kind, Rejections, conversion helpers."""

from __future__ import annotations

import json
import logging
import math

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_runtime.convert import apt_points, apt_to_msg, hull_from_msg, hull_to_msg, state_arrays
from swarm_runtime.geometry import HullConstraint
from swarm_runtime.messages import (
    MAX_ARRAY,
    MAX_PAYLOAD,
    MESSAGE_TYPES,
    Ack,
    AgentState,
    AptMsg,
    ClockTick,
    Command,
    DecodeError,
    Diag,
    EncodeError,
    Event,
    HullMsg,
    Message,
    ObstacleMsg,
    Rejections,
    SafetyFigures,
    TubeState,
    decode,
    encode,
    json_schema,
)

COMMON = {"stamp_ns": 1_000_000_123, "seq": 7}

SAMPLES: list[Message] = [
    AgentState(**COMMON, agent_id=3, p=(1.0, -2.5, 3.25), vel=(0.1, 0.0, -0.2)),
    Command(**COMMON, agent_id=3, u=(0.5, 0.0, -9.0), valid_until_ns=2_000_000_000),
    AptMsg(
        **COMMON,
        agent_id=2,
        t0_ns=5,
        h=0.1,
        points=[(0.0, 0.0, 1.0), (0.1, 0.0, 1.0)],
        cooperative=False,
        margin=0.05,
        shortfalls={4: [0.0, 0.03]},
    ),
    HullMsg(
        **COMMON,
        agent_id=1,
        normals=[(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0)],
        offsets=[1.0, 2.0, 0.5],
        z_min=0.5,
        z_max=3.0,
        subgoal=(4.0, 0.0, 1.5),
        tube_version=9,
        outside=True,
        blocked=False,
        is_final=True,
        vertices=[(1.0, 2.0), (-0.5, 2.0), (-0.5, -1.0)],
    ),
    Diag(
        **COMMON,
        agent_id=4,
        assembly_ms=0.3,
        solve_ms=1.2,
        total_ms=1.7,
        status="solved",
        iterations=25,
        rung=1,
        active=[(2, 5), (3, 0)],
        live_rows=40,
        rejected_apts=1,
        neighbour_ages_ms={2: 12.5, 3: 130.0},
        rejected_msgs={"swarm/r/agent/2/apt": 3},
    ),
    TubeState(
        **COMMON,
        version=3,
        centreline=[(0.0, 0.0), (10.0, 0.0), (20.0, 5.0)],
        radii=[2.0, 1.5, 2.0],
        z_min=0.5,
        z_max=3.0,
        r_safe=0.3,
        blocked=[(12.0, 14.5)],
    ),
    ObstacleMsg(
        **COMMON,
        obstacle_id=0,
        shape="ellipse",
        size=(1.0, 0.5),
        height=4.0,
        heading=0.7,
        position=(5.0, 1.0),
        velocity=(-0.5, 0.0),
    ),
    ClockTick(**COMMON, tick=12, t_ns=1_200_000_000, phase="agents", expect={"swarm/r/clock": 3}),
    ClockTick(**COMMON, tick=0, t_ns=0),
    Ack(**COMMON, process="agent-0", tick=12, published={"swarm/r/agent/0/apt": 11}),
    Event(
        **COMMON,
        source="launcher",
        kind="fault.drop",
        detail={"link": "1->2", "seq": 4, "p": 0.25, "burst": True},
    ),
    SafetyFigures(
        **COMMON, agents=3, d_min_m=0.61, d_min_pair=(0, 2), clearance_min_m=0.07, clearance_agent=1
    ),
    SafetyFigures(**COMMON, agents=1),  # one agent and no tube yet: nothing to measure
]


def _raw(msg: Message, **override: object) -> bytes:
    """JSON of `msg` with some fields replaced (to craft bad payloads)."""
    d = json.loads(encode(msg))
    d.update(override)
    return json.dumps(d).encode()


def _kind(cls: type[Message], data: bytes) -> str:
    with pytest.raises(DecodeError) as info:
        decode(cls, data)
    return info.value.kind


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg: Message) -> None:
    data = encode(msg)
    back = decode(type(msg), data)
    assert back == msg
    assert encode(back) == data  # byte-identical re-encoding (replay republishes bytes)
    assert back.v == 1


def test_every_type_is_registered_and_has_a_schema() -> None:
    assert {type(m) for m in SAMPLES} == set(MESSAGE_TYPES.values())
    for name, cls in MESSAGE_TYPES.items():
        schema = json_schema(cls)
        props = schema["$defs"][name]["properties"]
        assert {"v", "stamp_ns", "seq"} <= set(props)
        assert schema["$defs"][name].get("additionalProperties") is False


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec3 = st.tuples(finite, finite, finite)


@settings(max_examples=100, deadline=None)
@given(
    p=vec3,
    v=vec3,
    seq=st.integers(0, 2**63 - 1),
    pts=st.lists(vec3, max_size=30),
    h=st.floats(0, 1e6),
)
def test_round_trip_is_exact_for_any_finite_values(
    p: tuple[float, float, float],
    v: tuple[float, float, float],
    seq: int,
    pts: list[tuple[float, float, float]],
    h: float,
) -> None:
    s = AgentState(stamp_ns=seq, seq=seq, agent_id=0, p=p, vel=v)
    assert decode(AgentState, encode(s)) == s
    a = AptMsg(stamp_ns=0, seq=seq, agent_id=1, t0_ns=0, h=h, points=pts)
    back = decode(AptMsg, encode(a))
    assert back.points == [tuple(x) for x in pts]


# ------------------------------------------------------------------ rejections

STATE = SAMPLES[0]
APT = SAMPLES[2]


@pytest.mark.parametrize("data", [b"", b"\xff\xfe\x00", b"{", b"[1,2", b"hello", b'{"a":}'])
def test_garbage(data: bytes) -> None:
    assert _kind(AgentState, data) == "garbage"


@pytest.mark.parametrize(
    "override",
    [
        {"agent_id": "three"},
        {"agent_id": -1},
        {"seq": 1.5},
        {"p": "up"},
        {"stamp_ns": 2**64},
        {"extra_field": 1},
    ],
)
def test_wrong_type_or_field_is_schema(override: dict[str, object]) -> None:
    assert _kind(AgentState, _raw(STATE, **override)) == "schema"


def test_missing_field_and_wrong_message_type_are_schema() -> None:
    d = json.loads(encode(STATE))
    del d["p"]
    assert _kind(AgentState, json.dumps(d).encode()) == "schema"
    assert _kind(Command, encode(STATE)) == "schema"
    assert _kind(AgentState, b"[1, 2, 3]") == "schema"


@pytest.mark.parametrize(
    "data",
    [
        b'{"v":1,"stamp_ns":1,"seq":1,"agent_id":0,"p":[NaN,0,0],"vel":[0,0,0]}',
        b'{"v":1,"stamp_ns":1,"seq":1,"agent_id":0,"p":[0,0,0],"vel":[Infinity,0,0]}',
        b'{"v":1,"stamp_ns":1,"seq":1,"agent_id":0,"p":[0,-Infinity,0],"vel":[0,0,0]}',
        b'{"v":1,"stamp_ns":1,"seq":1,"agent_id":0,"p":[1e999,0,0],"vel":[0,0,0]}',
        b'{"v":1,"stamp_ns":1,"seq":1,"agent_id":0,"p":[0,0,-1e400],"vel":[0,0,0]}',
        b'{"v":1,"stamp_ns":1,"seq":1,"agent_id":0,"p":[null,0,0],"vel":[0,0,0]}',
    ],
    ids=["nan", "inf", "-inf", "1e999", "-1e400", "null"],
)
def test_nonfinite(data: bytes) -> None:
    assert _kind(AgentState, data) == "nonfinite"


def test_nonfinite_deep_inside_nested_fields() -> None:
    bad = _raw(SAMPLES[4], neighbour_ages_ms={"2": 1e999})
    assert _kind(Diag, bad) == "nonfinite"
    bad = _raw(SAMPLES[10], detail={"x": 1e999})
    assert _kind(Event, bad) == "nonfinite"


def test_encode_refuses_nonfinite() -> None:
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(EncodeError) as info:
            encode(AgentState(stamp_ns=0, seq=0, agent_id=0, p=(0.0, bad, 0.0), vel=(0, 0, 0)))
        assert info.value.kind == "nonfinite"


@pytest.mark.parametrize(
    "points",
    [[[0, 0], [1, 1]], [[0, 0, 0], [1, 1]], [[0, 0, 0, 0]], [0, 1, 2]],
    ids=["Kx2", "ragged", "Kx4", "flat"],
)
def test_points_must_be_k_by_3(points: list[object]) -> None:
    kind = _kind(AptMsg, _raw(APT, points=points))
    assert kind == ("schema" if points == [0, 1, 2] else "shape")


def test_inconsistent_lengths_are_shape() -> None:
    assert _kind(HullMsg, _raw(SAMPLES[3], offsets=[1.0])) == "shape"
    assert _kind(TubeState, _raw(SAMPLES[5], radii=[1.0])) == "shape"
    with pytest.raises(ValueError):
        HullMsg(
            **COMMON,
            agent_id=0,
            normals=[(1.0, 0.0)],
            offsets=[],
            z_min=0,
            z_max=1,
            subgoal=(0, 0, 0),
        )


def test_oversize_list_and_payload() -> None:
    too_many = [[0.0, 0.0, 1.0]] * (MAX_ARRAY + 1)
    assert _kind(AptMsg, _raw(APT, points=too_many, shortfalls={})) == "oversize"
    fits = _raw(APT, points=too_many[:MAX_ARRAY], shortfalls={})
    assert decode(AptMsg, fits).points[0] == (0.0, 0.0, 1.0)
    assert _kind(Event, _raw(SAMPLES[10], source="x" * 10_000)) == "oversize"
    huge = b'{"pad":"' + b"x" * MAX_PAYLOAD + b'"}'
    assert _kind(AgentState, huge) == "oversize"
    with pytest.raises(EncodeError) as info:
        encode(apt_to_msg(0, np.zeros((MAX_ARRAY + 1, 3)), 0, 0.1, 0, 0))
    assert info.value.kind == "oversize"


@pytest.mark.parametrize("v", [0, 2, 99, -1])
def test_unknown_version(v: int) -> None:
    assert _kind(AgentState, _raw(STATE, v=v)) == "version"
    # A future version with fields this reader does not know is still a version error.
    assert _kind(AgentState, _raw(STATE, v=v, new_field=[1, 2])) == "version"


def test_decode_error_kinds_are_declared() -> None:
    assert set(DecodeError.KINDS) == {
        "garbage",
        "schema",
        "version",
        "nonfinite",
        "shape",
        "oversize",
    }


# ------------------------------------------------------------------ Rejections


def test_rejections_count_per_key_and_never_raise(caplog: pytest.LogCaptureFixture) -> None:
    rej = Rejections()
    good = encode(STATE)
    with caplog.at_level(logging.WARNING, logger="swarm_runtime.messages"):
        assert rej.decode("k/a", AgentState, good) == STATE
        for _ in range(3):
            assert rej.decode("k/a", AgentState, b"junk") is None
        assert rej.decode("k/a", AgentState, _raw(STATE, v=5)) is None
        assert rej.decode("k/b", AgentState, b"junk") is None
        assert rej.decode("k/b", AgentState, None) is None  # type: ignore[arg-type]
        assert rej.decode("k/b", AgentState, 12345) is None  # type: ignore[arg-type]
    assert rej.counts == {"k/a": 4, "k/b": 3}
    assert rej.by_kind[("k/a", "garbage")] == 3
    assert rej.by_kind[("k/a", "version")] == 1
    assert rej.total == 7
    # One log line per (key, kind): k/a garbage, k/a version, k/b garbage.
    assert len(caplog.records) == 3


# ------------------------------------------------------------------ conversions


def test_hull_round_trip_through_the_wire() -> None:
    h = HullConstraint(
        A=np.array([[1.0, 0.0], [0.0, 1.0], [-0.6, -0.8]]),
        b=np.array([2.0, 1.0, 0.5]),
        z_min=0.4,
        z_max=2.5,
        subgoal=np.array([3.0, 0.5, 1.2]),
        tube_version=4,
        outside=True,
        blocked=True,
        is_final=False,
        vertices=np.array([[2.0, 1.0], [0.0, 1.0], [2.0, -2.0]]),
    )
    m = decode(HullMsg, encode(hull_to_msg(h, agent_id=5, stamp_ns=2_500_000_000, seq=3)))
    back = hull_from_msg(m)
    for name in ("A", "b", "subgoal", "vertices"):
        np.testing.assert_array_equal(getattr(back, name), getattr(h, name))
    assert (back.z_min, back.z_max, back.tube_version) == (0.4, 2.5, 4)
    assert (back.outside, back.blocked, back.is_final) == (True, True, False)
    assert back.stamp == pytest.approx(2.5)
    assert m.agent_id == 5 and m.seq == 3
    assert back.contains(np.array([0.5, 0.5, 1.0])) == h.contains(np.array([0.5, 0.5, 1.0]))


def test_empty_hull_keeps_its_shapes() -> None:
    h = HullConstraint(A=np.zeros((0, 2)), b=np.zeros(0), z_min=0, z_max=1, subgoal=np.zeros(3))
    back = hull_from_msg(decode(HullMsg, encode(hull_to_msg(h, 0, 0, 0))))
    assert back.A.shape == (0, 2) and back.b.shape == (0,) and back.vertices.shape == (0, 2)


def test_state_and_apt_helpers() -> None:
    p, v = state_arrays(STATE)
    assert p.shape == v.shape == (3,) and p[1] == -2.5
    pts = np.arange(12, dtype=float).reshape(4, 3)
    m = decode(AptMsg, encode(apt_to_msg(1, pts, t0_ns=10, h=0.1, stamp_ns=0, seq=1)))
    np.testing.assert_array_equal(apt_points(m), pts)
    empty = apt_to_msg(1, np.zeros((0, 3)), 0, 0.1, 0, 0)
    assert apt_points(decode(AptMsg, encode(empty))).shape == (0, 3)


def test_structs_are_frozen() -> None:
    with pytest.raises(AttributeError):
        STATE.seq = 8  # type: ignore[misc]
    assert isinstance(STATE, msgspec.Struct)


def test_apt_shortfalls_have_one_value_per_point() -> None:
    base = apt_to_msg(2, np.zeros((3, 3)), 0, 0.2, 0, 1, shortfalls={5: np.array([0, 0.1, 0])})
    assert decode(AptMsg, encode(base)).shortfalls == {5: [0.0, 0.1, 0.0]}
    raw = json.loads(encode(base))
    raw["shortfalls"] = {"5": [0.1, 0.1]}  # two values for three points
    with pytest.raises(DecodeError) as err:
        decode(AptMsg, json.dumps(raw).encode())
    assert err.value.kind == "shape"
    raw["shortfalls"] = {"5": [0.1, -0.1, 0.0]}
    with pytest.raises(DecodeError):
        decode(AptMsg, json.dumps(raw).encode())
