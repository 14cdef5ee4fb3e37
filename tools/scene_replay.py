"""Scene replay: a recorded run seen as a sequence of pictures (frames, scenes); its context
(scenario, keys, time axis) is tools.run_context's.

The recorder draws the scene live with swarm_runtime.scene_builder; this module replays a log
through the same `SceneBuilder` and `SceneClock` in the recorder's order (log time, ties in file
order), so that `scenes(log)` gives the recorded scene channel back byte for byte, a log
recorded without one can still be drawn, and `swarm plot` can take its snapshots and animation
frames from the very state the scene shows.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

from swarm_runtime.keys import Keys
from swarm_runtime.messages import (
    MESSAGE_TYPES,
    AgentState,
    AptMsg,
    DecodeError,
    HullMsg,
    Message,
    ObstacleMsg,
    TubeState,
    decode,
)
from swarm_runtime.scene_builder import SCENE_PERIOD_NS, SCENE_SCHEMA_NAME, SceneBuilder, SceneClock
from tools.logs import LogMessage, LogReader
from tools.run_context import RunContext, run_context


def decoded(reader: LogReader, keys: Keys) -> Iterator[tuple[LogMessage, str, Message]]:
    """(log message, key kind, decoded message) for every message of the run in log order;
    the scene channel and anything that does not decode as its schema are skipped."""
    for m in reader.messages():
        cls = MESSAGE_TYPES.get(m.schema_name)
        if cls is None:
            continue
        try:
            kind = keys.parse(m.key).kind
            msg = decode(cls, m.data)
        except (ValueError, DecodeError):
            continue
        yield m, kind, msg


@dataclass(frozen=True)
class Frame:
    """The newest messages of every kind at run time t_ns (what one scene shows)."""

    t_ns: int
    tube: TubeState | None
    nominal: TubeState | None
    agents: dict[int, AgentState]  # true state where recorded, else the measured one
    hulls: dict[int, HullMsg]
    apts: dict[int, AptMsg]
    obstacles: dict[int, ObstacleMsg]


def _frame(b: SceneBuilder, t_ns: int) -> Frame:
    return Frame(
        t_ns=t_ns,
        tube=b.tube,
        nominal=b.nominal,
        agents={**b.state, **b.truth},
        hulls=dict(b.hulls),
        apts=dict(b.apts),
        obstacles=dict(b.obstacles),
    )


OnMessage = Callable[[LogMessage, str, Message], None]


def _walk(
    reader: LogReader, ctx: RunContext, period_ns: int, on_message: OnMessage | None = None
) -> Iterator[tuple[SceneBuilder, int, int]]:
    """(builder, scene time, log time) at each scene time, fed exactly as the recorder does;
    `on_message` sees every decoded message too (for whoever needs more than the newest)."""
    planner = ctx.scenario.planner
    builder = SceneBuilder(planner.r_safe, planner.theta_z)
    clock = SceneClock(period_ns)
    last: tuple[int, int] | None = None  # (stamp, log time) of the newest message fed
    for m, kind, msg in decoded(reader, ctx.keys):
        due = clock.due(msg.stamp_ns)
        if due is not None:
            yield builder, due, m.log_time_ns
        builder.feed(kind, msg)
        if on_message is not None:
            on_message(m, kind, msg)
        stamp = max(msg.stamp_ns, last[0]) if last else msg.stamp_ns
        last = (stamp, m.log_time_ns)
    if last is not None and (clock.last_ns is None or clock.last_ns < last[0]):
        yield builder, last[0], last[1]


def frames(
    reader: LogReader,
    ctx: RunContext | None = None,
    period_ns: int = SCENE_PERIOD_NS,
    on_message: OnMessage | None = None,
) -> Iterator[Frame]:
    """A frame every `period_ns` of run time, and one at the last stamp."""
    ctx = ctx or run_context(reader)
    for builder, t_ns, _ in _walk(reader, ctx, period_ns, on_message):
        yield _frame(builder, t_ns)


def scenes(
    reader: LogReader, ctx: RunContext | None = None, period_ns: int = SCENE_PERIOD_NS
) -> Iterator[tuple[int, int, bytes]]:
    """(publish time, log time, SceneUpdate JSON bytes): what the recorder writes on the scene
    key (on an anchored log both times are the anchored run time, as the scene's timestamps)."""
    ctx = ctx or run_context(reader)
    anchor = ctx.anchor_ns
    for builder, t_ns, log_ns in _walk(reader, ctx, period_ns):
        if anchor is not None:
            yield anchor + t_ns, anchor + t_ns, builder.encode(t_ns, anchor + t_ns)
        else:
            yield t_ns, log_ns, builder.encode(t_ns, log_ns)


def recorded_scenes(reader: LogReader, keys: Keys) -> Iterator[LogMessage]:
    """The scene channel as recorded (empty for a log recorded without one)."""
    for m in reader.messages([f"{keys.prefix}/scene"]):
        if m.schema_name == SCENE_SCHEMA_NAME:
            yield m
