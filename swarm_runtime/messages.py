"""The wire format: one typed, versioned msgspec struct per message, encoded as JSON.

The bytes `encode` returns are the bytes that go over Zenoh and the bytes that land in the MCAP
recording, so a message is validated on both ends: `encode` refuses what a receiver would reject
(NaN, ragged arrays, oversize lists), and `decode` turns every malformed payload into one named
`DecodeError` kind instead of an exception deep inside a process main. `Rejections` wraps `decode`
for the shells: it counts rejections per key, logs each (key, kind) once and never raises, so a
bad sender cannot crash or flood a receiver: every failure is named and counted.

Structs hold plain lists/tuples of floats, not numpy arrays: msgspec encodes them directly and the
pure cores convert at the boundary (swarm_runtime.convert: the `*_from_msg` / `*_to_msg` helpers).
"""

from __future__ import annotations

import logging
import re
from typing import Annotated, Any, Literal, TypeVar

import msgspec

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
"""Version every message of this module is written with; decoders accept `SUPPORTED_VERSIONS`."""
SUPPORTED_VERSIONS: frozenset[int] = frozenset({SCHEMA_VERSION})
MAX_ARRAY = 4096
"""Upper bound on the length of any list or dict in a message (rows, not scalars)."""
MAX_PAYLOAD = 1 << 20
"""Largest payload decoded at all (1 MiB); anything bigger is rejected before parsing."""
MAX_STR = 256

_FMAX = 1.7976931348623157e308
# Bounds that every finite float satisfies and NaN/inf do not: msgspec then rejects overflowing
# numbers such as 1e999 (which parse to inf) at decode time with "Number out of range".
Finite = Annotated[float, msgspec.Meta(ge=-_FMAX, le=_FMAX)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0, le=_FMAX)]
_IMAX = (1 << 63) - 1  # int64, what every consumer (numpy, MCAP, Rust) can hold
Count = Annotated[int, msgspec.Meta(ge=0, le=_IMAX)]
Id = Annotated[int, msgspec.Meta(ge=0, le=_IMAX)]
Name = Annotated[str, msgspec.Meta(max_length=MAX_STR)]
Vec2 = tuple[Finite, Finite]
Vec3 = tuple[Finite, Finite, Finite]
Scalar = str | int | Finite | bool
_Max = msgspec.Meta(max_length=MAX_ARRAY)  # every list/dict: at most MAX_ARRAY entries
Vec2List = Annotated[list[Vec2], _Max]
Vec3List = Annotated[list[Vec3], _Max]
FloatList = Annotated[list[Finite], _Max]
NonNegList = Annotated[list[NonNeg], _Max]
SeqMap = Annotated[dict[Name, Count], _Max]  # key -> last seq (or count)
NameList = Annotated[list[Name], _Max]

T = TypeVar("T", bound="Message")


class DecodeError(Exception):
    """A payload that is not a valid message; `kind` names why (counted per key by receivers)."""

    KINDS = ("garbage", "schema", "version", "nonfinite", "shape", "oversize")

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


class EncodeError(ValueError):
    """A message the sender must not put on the wire (a receiver would reject it as `kind`)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


class Message(
    msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True, omit_defaults=False
):
    """Fields every message carries: schema version, run-clock stamp, per-key sequence and the
    sender's session (random per process start, set by `Node.put`; 0: none, as in logs whose
    senders set none): seq is monotonic per session, so a restart, a new session whose seq
    starts again from 1, is told apart from a replay (swarm_runtime.validate)."""

    v: int = SCHEMA_VERSION
    stamp_ns: Count
    seq: Count
    session: Count = 0


def _shape(ok: bool, what: str) -> None:
    """Raise the post-decode consistency error msgspec turns into a ValidationError."""
    if not ok:
        raise ValueError(f"shape: {what}")


class AgentState(Message, frozen=True):
    """Position and velocity of one UAV (measured on agent/<i>/state, true on agent/<i>/truth)."""

    agent_id: Id
    p: Vec3
    vel: Vec3  # the velocity; not `v`, which is the schema version every message carries
    # Wall clock, measured states: the newest command of this agent the vehicle has taken (its
    # seq; 0: none yet) and how long after the measurement it was planned from it landed, on the
    # run clock (the agent's response as the vehicle saw it; agents.lead).
    cmd_seq: Count = 0
    cmd_response_ns: Count = 0


class Command(Message, frozen=True):
    """Acceleration set-point; the world holds it until `valid_until_ns`, then brakes.

    Wall clock: the plan's inputs as a schedule. `u` applies from `start_ns` (the run time the
    plan was made for: the state it was planned from, `stamp_ns`, plus the agent's command
    lead), each of `then` for the planning step after it, so a command that lands late finds the
    vehicle where the plan put it and a missed plan is flown on as announced. None and [] (the
    sim clock): `u` from receipt, held."""

    agent_id: Id
    u: Vec3
    valid_until_ns: Count
    start_ns: Count | None = None
    then: Annotated[list[Vec3], msgspec.Meta(max_length=16)] = []


class AptMsg(Message, frozen=True):
    """Assumed predicted trajectory: K points sampled every `h` seconds from `t0_ns`."""

    agent_id: Id
    t0_ns: Count
    h: NonNeg
    points: Vec3List
    cooperative: bool = True
    margin: NonNeg = 0.0
    # Neighbour id -> how far (m) each point of this plan falls short of its half of their
    # separation (one value per point): the neighbour keeps that much more
    # (agents.planner.outputs.Outputs.shortfalls).
    shortfalls: Annotated[dict[Id, NonNegList], _Max] = {}
    # Where the sender is going (its hull's sub-goal), if it says: a receiver held up by it tells
    # a queue (it goes our way, or waits) from a deadlock (it comes our way, or is parked at
    # its exit slot) by it (agents.planner.deadlock.in_the_way).
    subgoal: Vec3 | None = None
    subgoal_final: bool = False  # that sub-goal is the sender's exit slot: there, it stays

    def __post_init__(self) -> None:
        n = len(self.points)
        _shape(all(len(s) == n for s in self.shortfalls.values()), "shortfalls != points")


class ObstacleNear(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """An obstacle's path in a HullMsg (geometry.ObstaclePath): centres at t0 + k h."""

    obstacle_id: Id
    radius: NonNeg
    t0_ns: Count
    h: Annotated[float, msgspec.Meta(gt=0.0, le=_FMAX)]
    centres: Annotated[list[Vec2], msgspec.Meta(max_length=256)]


class HullMsg(Message, frozen=True):
    """Local convex hull {A p_xy <= b, z band} plus sub-goal, as `HullConstraint` on the wire."""

    agent_id: Id
    normals: Vec2List
    offsets: FloatList
    z_min: Finite
    z_max: Finite
    subgoal: Vec3
    tube_version: Count = 0
    outside: bool = False
    blocked: bool = False
    is_final: bool = False
    waiting: bool = False  # held short of its exit row until the rows beyond have parked
    vertices: Vec2List = []
    # The agent's exit slot as the tube service assigns it (tube_service.exits): the world
    # detects arrival there. None from a service that does not say.
    exit_slot: Vec3 | None = None
    # How the region moves with the walls around it (geometry.HullConstraint): m/s in x-y, for
    # drift_for s after the stamp; zero from a service that does not say.
    drift: Vec2 = (0.0, 0.0)
    drift_for: NonNeg = 0.0
    # How long after the stamp the region holds as the walls move (s: the look-ahead the tube
    # service built it on), and how fast the walls may move after that (m/s: v_shift while the
    # tube moves, 0 at rest): a plan whose first step lands later keeps that much further from
    # the faces (agents.planner.tube). Zero from a service that does not say.
    valid_for: NonNeg = 0.0
    wall_speed: NonNeg = 0.0
    # The moving obstacles near the agent and where they will be; none from a service that
    # does not say.
    obstacles: Annotated[list[ObstacleNear], msgspec.Meta(max_length=64)] = []

    def __post_init__(self) -> None:
        _shape(len(self.normals) == len(self.offsets), "normals and offsets differ in length")


class Diag(Message, frozen=True):
    """Per-step planner diagnostics (agent -> recorder), stamped with the measurement the plan
    was made from (the plan's own time is that plus `lead_ms`)."""

    agent_id: Id
    assembly_ms: NonNeg = 0.0
    solve_ms: NonNeg = 0.0
    total_ms: NonNeg = 0.0
    status: Name = ""
    iterations: Count = 0
    rung: Count = 0
    active: Annotated[list[tuple[Id, Count]], _Max] = []  # (neighbour id, prediction step k)
    live_rows: Count = 0
    rejected_apts: Count = 0
    neighbour_ages_ms: Annotated[dict[Id, NonNeg], _Max] = {}
    gone_neighbours: Annotated[list[Id], _Max] = []  # treated as gone (liveliness), sorted
    rejected_msgs: SeqMap = {}
    deadlines_missed: Count = 0  # wall clock: planning steps that overran the next deadline
    # Wall clock (agents.lead): how far ahead of its measurement this plan was made for, the
    # last measured response (measurement stamp to command sent), the steps whose response
    # exceeded their lead, and the speed limit as a share of v_max.
    lead_ms: NonNeg = 0.0
    response_ms: NonNeg = 0.0
    late_steps: Count = 0
    speed_share: NonNeg = 1.0
    # The planner's deadlock level after this step (agents.planner.deadlock); 0: none.
    deadlock: Count = 0


class TubeState(Message, frozen=True):
    """The deformed tube: centreline with per-vertex radius, altitude band, blocked sections."""

    version: Count
    centreline: Vec2List
    radii: NonNegList
    z_min: Finite
    z_max: Finite
    r_safe: NonNeg
    blocked: Annotated[list[tuple[NonNeg, NonNeg]], _Max] = []  # arc-length intervals (s0, s1)

    def __post_init__(self) -> None:
        _shape(len(self.centreline) == len(self.radii), "centreline and radii differ in length")


class ObstacleMsg(Message, frozen=True):
    """A moving obstacle as the world sees it (world -> all)."""

    obstacle_id: Id
    shape: Literal["circle", "ellipse", "box"]
    size: Vec2
    height: NonNeg
    heading: Finite
    position: Vec2
    velocity: Vec2 = (0.0, 0.0)


class ClockTick(Message, frozen=True):
    """Sim-clock tick t of one phase ("tube", then "agents"); `expect` (key -> last seq) lists
    everything published before it, so a receiver knows when its inbox is complete; `gone`
    (sorted) the run's processes the clock master saw leave per liveliness and not come back,
    so that every agent learns of a death at the same tick."""

    tick: Count
    t_ns: Count
    phase: Name = ""
    expect: SeqMap = {}
    gone: NameList = []


class Ack(Message, frozen=True):
    """A process has handled `tick`; `published` is the last seq it sent per key."""

    process: Name
    tick: Count
    phase: Name = ""
    published: SeqMap = {}


class Event(Message, frozen=True):
    """Lifecycle and injected-fault events (any -> recorder)."""

    source: Name
    kind: Name
    detail: Annotated[dict[Name, Scalar], _Max] = {}


class SafetyFigures(Message, frozen=True):
    """The swarm's safety figures at one run-clock tick (recorder -> the log and the live view,
    key `safety`), by the definitions of swarm_runtime.metrics, so that their minima over the run
    are `swarm analyze`'s d_min and min boundary clearance: the smallest true ellipsoidal
    distance of two agents, and the smallest true clearance to the effective tube, altitude band
    included. None: fewer than two agents (distance) or no tube state yet (clearance)."""

    agents: Count  # agents with a true state at this tick
    d_min_m: Finite | None = None
    d_min_pair: tuple[Id, Id] | None = None  # the two agents at d_min_m (i < j)
    clearance_min_m: Finite | None = None
    clearance_agent: Id | None = None  # the agent at clearance_min_m


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        AgentState,
        Command,
        AptMsg,
        HullMsg,
        Diag,
        TubeState,
        ObstacleMsg,
        ClockTick,
        Ack,
        Event,
        SafetyFigures,
    )
}

_ENCODER = msgspec.json.Encoder()
_DECODERS: dict[type, msgspec.json.Decoder] = {
    cls: msgspec.json.Decoder(cls) for cls in MESSAGE_TYPES.values()
}


class _VersionOnly(msgspec.Struct):
    """Lenient view of a payload used only to tell a version mismatch from a schema error."""

    v: int = SCHEMA_VERSION


_VERSION_DECODER = msgspec.json.Decoder(_VersionOnly)
_NONFINITE_TOKEN = re.compile(rb"(?<![\w\"])-?(NaN|Infinity|inf|nan)(?![\w\"])")


def _classify(err: msgspec.ValidationError) -> str:
    """Map a msgspec validation message onto a DecodeError kind."""
    text = str(err)
    if "Number out of range" in text or "got `null`" in text:
        # inf arrives as an overflowing literal (1e999); NaN/inf arrive as null from encoders that,
        # like msgspec itself, write non-finite floats as null.
        return "nonfinite"
    if "of length <=" in text:
        return "oversize"
    if "of length" in text or text.startswith("shape:"):
        return "shape"
    return "schema"


def _malformed(data: bytes, err: Exception) -> DecodeError:
    """Not JSON at all. Overflowing numbers (1e999) and NaN/Infinity literals (as Python's json
    writes them) are named nonfinite."""
    nonfinite = "Number out of range" in str(err) or _NONFINITE_TOKEN.search(data)
    return DecodeError("nonfinite" if nonfinite else "garbage", str(err))


def _raise_if_malformed(data: bytes) -> None:
    try:
        msgspec.json.decode(data)
    except msgspec.DecodeError as e:
        raise _malformed(data, e) from None


def _peek_version(data: bytes) -> int | None:
    try:
        return _VERSION_DECODER.decode(data).v
    except msgspec.DecodeError:
        return None


def decode(kind: type[T], data: bytes) -> T:
    """Decode and validate one payload as `kind`; raise DecodeError naming what is wrong."""
    if len(data) > MAX_PAYLOAD:
        raise DecodeError("oversize", f"{len(data)} bytes > {MAX_PAYLOAD}")
    try:
        msg = _DECODERS[kind].decode(data)
    except msgspec.ValidationError as e:
        # Typed decoding stops at the first wrong value, possibly before a syntax error further
        # on: only a well-formed document is a schema problem rather than garbage.
        _raise_if_malformed(data)
        version = _peek_version(data)
        if version is not None and version not in SUPPORTED_VERSIONS:
            raise DecodeError("version", f"v={version}") from None
        raise DecodeError(_classify(e), str(e)) from None
    except msgspec.DecodeError as e:
        raise _malformed(data, e) from None
    if msg.v not in SUPPORTED_VERSIONS:
        raise DecodeError("version", f"v={msg.v}")
    return msg


def encode(msg: Message) -> bytes:
    """JSON bytes of `msg`, checked by the receiving decoder so nothing unreadable is sent."""
    data = _ENCODER.encode(msg)
    try:
        decode(type(msg), data)
    except DecodeError as e:
        raise EncodeError(e.kind, f"{type(msg).__name__}: {e.detail}") from None
    return data


def json_schema(kind: type[Message]) -> dict[str, Any]:
    """JSON Schema of a message type, embedded in the MCAP recording next to its channel."""
    return msgspec.json.schema(kind)


class Rejections:
    """Decode-or-count for process shells: per-key rejection counters, one log line per kind.

    `counts[key]` is the number of payloads rejected on that key (it feeds Diag.rejected_msgs);
    `by_kind[(key, kind)]` breaks it down. `decode` returns None instead of raising.
    """

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self.counts: dict[str, int] = {}
        self.by_kind: dict[tuple[str, str], int] = {}
        self._log = logger or log

    def decode(self, key: str, kind: type[T], data: bytes) -> T | None:
        try:
            return decode(kind, data)
        except DecodeError as e:
            self._count(key, e.kind, e.detail)
        except Exception as e:  # never let a payload crash the receiver
            self._count(key, "garbage", repr(e))
        return None

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def _count(self, key: str, kind: str, detail: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1
        n = self.by_kind.get((key, kind), 0) + 1
        self.by_kind[(key, kind)] = n
        if n == 1:
            self._log.warning("rejected %s message on %s: %s", kind, key, detail[:200])
