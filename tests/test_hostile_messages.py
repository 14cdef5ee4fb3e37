"""No message of any content can crash a receiver or change what it believes.

Arbitrary and adversarial payloads of every message type (random bytes, JSON of the wrong
types, well-formed structs with NaN, inf, huge, zero or negative h, K, u, positions, stamps, seq
and sessions) go through every receiver's entry point in-process: the validator, a process's
receive path (`Node.pump`: decode, guard, inbox), the agent runner's input path, the world's
command latching, the tube runner, the recorder and the launcher's analyzer. Nothing raises, and
what is rejected leaves the receiver's state (inbox, latched commands, recording, metrics) as
it was. Then the attacks of the issue, one by one, and a clean flight that rejects nothing.
"""

from __future__ import annotations

import errno
import math
from collections.abc import Iterator
from typing import Any

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.runner import AgentRunner, deterministic
from swarm_runtime.clock import Inbox, tick_ns
from swarm_runtime.config.scenario import resolve
from swarm_runtime.keys import Keys
from swarm_runtime.messages import (
    AgentState,
    AptMsg,
    ClockTick,
    Command,
    Event,
    HullMsg,
    Message,
    ObstacleMsg,
    Rejections,
    TubeState,
    decode,
    encode,
)
from swarm_runtime.node import Node
from swarm_runtime.nodes import KIND_TYPES
from swarm_runtime.recorder import DiskFull, Recording
from swarm_runtime.validate import Guard, check
from swarm_runtime.world import world_from_scenario
from swarm_runtime.world_shell import WorldShell
from tools.analyze import RunAnalyzer
from tube_service.core import TubeServiceCore
from tube_service.layout import build_layout, explicit_scenario
from tube_service.runner import TubeRunner

SCENARIO = explicit_scenario(resolve("paper-dynamic-12", ["run.duration=20"]))
KEYS = Keys("hostile")
H = SCENARIO.planner.h
K = SCENARIO.planner.K
WORLD, AGENT = 11, 22  # sessions of the world and of agent 1
HOSTILE = 99


# -- a process's receive path without Zenoh ------------------------------------------------------


class _Sub:
    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []

    def drain(self) -> list[tuple[str, bytes]]:
        out, self.items = self.items, []
        return out


class _Pub:
    def put(self, data: bytes) -> None:
        pass


class _Bus:
    overflowed = 0

    def publisher(self, key: str, block: bool = False) -> _Pub:
        return _Pub()

    def wait(self, timeout: float) -> None:
        pass


def node(name: str = "agent-0") -> tuple[Node, _Sub]:
    n = Node(name=name, bus=_Bus(), keys=KEYS)  # type: ignore[arg-type]
    n.guard = Guard.for_scenario(SCENARIO, "sim", KEYS)
    sub = _Sub()
    for kind in ("state", "hull", "apt", "cmd"):
        n._subs.append((sub, KIND_TYPES[kind]))  # type: ignore[arg-type]
    return n, sub


def _route(n: Node, sub: _Sub, key: str, data: bytes) -> None:
    """File the payload on the one subscription that carries its key's type."""
    kind = KEYS.parse(key).kind
    n._subs = [(s, KIND_TYPES[kind]) for s, _ in n._subs[:1]]
    sub.items.append((key, data))
    n.pump()


def inbox_view(inbox: Inbox) -> dict[str, list[tuple[int, Any]]]:
    return {k: [(s, m) for s, m, _ in v] for k, v in inbox._by_key.items()}


# -- what a run says before the attack -----------------------------------------------------------


def state(i: int, k: int, session: int = WORLD, seq: int | None = None) -> AgentState:
    t = tick_ns(k, H)
    return AgentState(stamp_ns=t, seq=k + 1 if seq is None else seq, session=session, agent_id=i,
                      p=(1.0 + 0.1 * k, 0.0, 1.0), vel=(0.5, 0.0, 0.0))  # fmt: skip


def tick(k: int, phase: str = "tube", session: int = WORLD, seq: int | None = None) -> ClockTick:
    t = tick_ns(k, H)
    seq = 2 * k + (phase == "agents") + 1 if seq is None else seq
    return ClockTick(stamp_ns=t, seq=seq, session=session, tick=k, t_ns=t, phase=phase)


def apt(i: int, k: int, session: int = AGENT, seq: int | None = None, **kw: Any) -> AptMsg:
    t = tick_ns(k, H)
    points = [(1.0 + 0.1 * j, 0.5 * i, 1.0) for j in range(K)]
    fields = dict(stamp_ns=t, seq=k + 1 if seq is None else seq, session=session, agent_id=i,
                  t0_ns=t, h=H, points=points)  # fmt: skip
    fields.update(kw)
    return AptMsg(**fields)  # type: ignore[arg-type]


def command(i: int, k: int, u: tuple[float, float, float], session: int = AGENT) -> Command:
    t = tick_ns(k, H)
    return Command(stamp_ns=t, seq=k + 1, session=session, agent_id=i, u=u,
                   valid_until_ns=t + round(2.5 * H * 1e9))  # fmt: skip


def templates() -> dict[str, Message]:
    """One valid message per key kind, the base of the adversarial structs."""
    hull = HullMsg(stamp_ns=tick_ns(3, H), seq=4, session=33, agent_id=0,
                   normals=[(1.0, 0.0)], offsets=[5.0], z_min=0.9, z_max=1.1,
                   subgoal=(2.0, 0.0, 1.0))  # fmt: skip
    tube = TubeState(stamp_ns=tick_ns(3, H), seq=4, session=33, version=1,
                     centreline=[(0.0, 0.0), (5.0, 0.0)], radii=[1.0, 1.0], z_min=0.9,
                     z_max=1.1, r_safe=0.4)  # fmt: skip
    obstacle = ObstacleMsg(stamp_ns=tick_ns(3, H), seq=4, session=WORLD, obstacle_id=0,
                           shape="ellipse", size=(0.3, 0.2), height=2.0, heading=0.0,
                           position=(3.0, 0.0))  # fmt: skip
    event = Event(stamp_ns=tick_ns(3, H), seq=9, session=WORLD, source="world", kind="finished",
                  detail={"t": 0.6, "arrived": 0, "agents": 12})  # fmt: skip
    return {
        "agent/0/state": state(0, 3, seq=4),
        "agent/0/truth": state(0, 3, seq=4),
        "agent/1/apt": apt(1, 3, seq=4),
        "agent/0/cmd": command(0, 3, (0.1, 0.0, 0.0)),
        "agent/0/hull": hull,
        "tube/state": tube,
        "obstacle/0": obstacle,
        "clock": tick(3, "agents"),
        "event": event,
    }


TEMPLATES = templates()
BAD_NUMBERS = [
    math.nan, math.inf, -math.inf, 1e300, -1e300, 1e-300, 0.0, -0.0, -1.0, 3.0, 1e9, 2**63 - 1,
    2**63, 2**64, -(2**63), 10**30, True, None, "0.2", [], {}, [1e300, 1e300, 1e300],
]  # fmt: skip


def _bad_value() -> st.SearchStrategy[Any]:
    return st.one_of(
        st.sampled_from(BAD_NUMBERS),
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(min_value=-(2**70), max_value=2**70),
        st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
        st.text(max_size=8),
    )


def _mutated(name: str, field: str, value: Any) -> bytes:
    """The template's JSON with one field (or one element of it) replaced by `value`."""
    tree = msgspec.to_builtins(TEMPLATES[name])
    tree[field] = value
    try:
        return msgspec.json.encode(tree)
    except (TypeError, OverflowError, ValueError, msgspec.EncodeError):
        return b"{}"


def _python_json(name: str, field: str, value: Any) -> bytes:
    """As Python's json writes it: NaN/Infinity literals and ints of any size."""
    import json

    tree = msgspec.to_builtins(TEMPLATES[name])
    tree[field] = value
    try:
        return json.dumps(tree).encode()
    except (TypeError, ValueError):
        return b"[]"


@st.composite
def payloads(draw: st.DrawFn) -> tuple[str, bytes]:
    name = draw(st.sampled_from(sorted(TEMPLATES)))
    fields = sorted(msgspec.to_builtins(TEMPLATES[name]))
    how = draw(st.sampled_from(["bytes", "json", "field", "pyjson", "struct"]))
    if how == "bytes":
        data = draw(st.binary(max_size=256))
    elif how == "json":
        value = draw(st.recursive(
            st.none() | st.booleans() | st.floats(allow_nan=False) | st.text(max_size=5),
            lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=4),
            max_leaves=10,
        ))  # fmt: skip
        data = msgspec.json.encode(value)
    elif how == "field":
        data = _mutated(name, draw(st.sampled_from(fields)), draw(_bad_value()))
    elif how == "pyjson":
        data = _python_json(name, draw(st.sampled_from(fields)), draw(_bad_value()))
    else:
        data = _adversarial_struct(name, draw)
    return f"{KEYS.prefix}/{name}", data


def _adversarial_struct(name: str, draw: st.DrawFn) -> bytes:
    """A well-formed struct (it decodes) whose values are wrong for this run."""
    base = TEMPLATES[name]
    big = st.sampled_from([0, 1, 2**31, 10**18, 2**63 - 1])
    real = st.sampled_from([0.0, 1e-300, 1e300, -1e300, H * (1 + 1e-6), 3.0, -3.0, 1e6])
    changes: dict[str, Any] = {
        "stamp_ns": draw(big), "seq": draw(big), "session": draw(big),
    }  # fmt: skip
    if isinstance(base, AptMsg):
        n = draw(st.sampled_from([0, 1, K - 1, K + 1, 200]))
        changes.update(h=draw(real), points=[(draw(real), 0.0, 1.0)] * n, t0_ns=draw(big))
    elif isinstance(base, AgentState):
        changes.update(p=(draw(real), draw(real), 1.0), vel=(draw(real), 0.0, 0.0),
                       agent_id=draw(st.sampled_from([0, 1, 12, 10**9])))  # fmt: skip
    elif isinstance(base, Command):
        changes.update(u=(0.0, draw(real), 0.0), valid_until_ns=draw(big))
    elif isinstance(base, ClockTick):
        changes.update(tick=draw(st.sampled_from([0, 4, 10**9])), t_ns=draw(big),
                       phase=draw(st.sampled_from(["tube", "agents", "wall", "x"])))  # fmt: skip
    elif isinstance(base, Event):
        changes.update(source=draw(st.sampled_from(["world", "agent-3", "nobody"])),
                       detail={"t": draw(real)})  # fmt: skip
    elif isinstance(base, HullMsg):
        changes.update(subgoal=(draw(real), 0.0, 1.0), offsets=[draw(real)])
    elif isinstance(base, ObstacleMsg):
        changes.update(position=(draw(real), 0.0), obstacle_id=draw(st.sampled_from([0, 7])))
    elif isinstance(base, TubeState):
        changes.update(radii=[draw(real), 1.0])
    fields = draw(st.sets(st.sampled_from(sorted(changes)), min_size=1))
    msg = msgspec.structs.replace(base, **{f: changes[f] for f in fields})
    return msgspec.json.encode(msg)


def _flying_node() -> tuple[Node, _Sub]:
    """Agent 0's receive path after three clean ticks (a clock, a world session, streams)."""
    n, sub = node()
    for k in range(3):
        _route(n, sub, KEYS.state(0), encode(state(0, k)))
        _route(n, sub, KEYS.apt(1), encode(apt(1, k)))
    n.guard._ticks.admit(tick(2, "agents"))  # type: ignore[union-attr]
    n.guard.world_session = WORLD  # type: ignore[union-attr]
    assert n.rejections.total == 0, n.rejections.by_kind
    return n, sub


SETTINGS = settings(max_examples=300, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])  # fmt: skip


@SETTINGS
@given(payloads())
def test_the_validator_never_raises(item: tuple[str, bytes]) -> None:
    key, data = item
    kind = KIND_TYPES[KEYS.parse(key).kind]
    rejections = Rejections()
    msg = rejections.decode(key, kind, data)
    if msg is not None:
        ctx = Guard.for_scenario(SCENARIO).ctx
        reason = check(key, msg, ctx, KEYS)
        assert reason is None or isinstance(reason, str)
        Guard.for_scenario(SCENARIO, keys=KEYS).admit(key, msg)


@SETTINGS
@given(st.lists(payloads(), min_size=1, max_size=5))
def test_a_process_receive_path_files_nothing_it_rejects(items: list[tuple[str, bytes]]) -> None:
    n, sub = _flying_node()
    for key, data in items:
        before = inbox_view(n.inbox)
        rejected = n.rejections.total
        _route(n, sub, key, data)  # never raises
        if n.rejections.total > rejected:
            assert inbox_view(n.inbox) == before


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(payloads(), min_size=1, max_size=4))
def test_the_agent_runner_plans_with_whatever_the_guard_let_in(
    items: list[tuple[str, bytes]],
) -> None:
    """AgentRunner.step's input path: what passes the guard, the planner takes without raising."""
    n, sub = _flying_node()
    for key, data in items:
        _route(n, sub, key, data)
    runner = AgentRunner(0, deterministic(SCENARIO.planner), SCENARIO.agent, range(12))
    st_msg = n.inbox.latest(KEYS.state(0), now=math.inf)
    hull = TEMPLATES["agent/0/hull"]
    assert isinstance(st_msg, AgentState) and isinstance(hull, HullMsg)
    apts = {1: m} if isinstance(m := n.inbox.latest(KEYS.apt(1), now=math.inf), AptMsg) else {}
    out = runner.step(st_msg.stamp_ns, st_msg, hull, apts)  # type: ignore[arg-type]
    assert np.all(np.isfinite(out.plan.u))


@SETTINGS
@given(st.lists(payloads(), min_size=1, max_size=5))
def test_the_world_latches_no_rejected_command(items: list[tuple[str, bytes]]) -> None:
    n, sub = node("world")
    n.guard.world_session = n.session  # type: ignore[union-attr]
    n.guard.advance(tick_ns(3, H))  # type: ignore[union-attr]
    world = world_from_scenario(SCENARIO)
    shell = WorldShell(n, world)
    _route(n, sub, KEYS.cmd(0), encode(command(0, 3, (0.1, 0.0, 0.0))))
    shell.latch_commands(3 * H)
    latched = world.commanded(0)
    for key, data in items:
        rejected = n.rejections.total
        _route(n, sub, key, data)
        shell.latch_commands(3 * H)
        if n.rejections.total > rejected:
            np.testing.assert_array_equal(world.commanded(0), latched)
        latched = world.commanded(0)
        assert np.all(np.abs(world.commanded(0)) <= SCENARIO.planner.a_max * 1.001)


def test_the_tube_runner_takes_what_the_guard_let_in() -> None:
    layout = build_layout(SCENARIO)
    runner = TubeRunner(TubeServiceCore(layout.tube, layout.tasks, SCENARIO.tube))
    n, sub = node("tube")
    n.guard.world_session = WORLD  # type: ignore[union-attr]
    for p in [(1e300, 0.0, 1.0), (50.0, 0.0, 1.0), (-40.0, 30.0, 1.0), (2.0, 0.0, 1.0)]:
        m = msgspec.structs.replace(state(0, 1), p=p)
        _route(n, sub, KEYS.state(0), msgspec.json.encode(m))
    states = (
        {0: m} if isinstance(m := n.inbox.latest(KEYS.state(0), now=math.inf), AgentState) else {}
    )
    runner.step(tick_ns(1, H), H, states, [])


class _Writer:
    def __init__(self, full: bool = False) -> None:
        self.written: list[str] = []
        self.full = full

    def write(self, key: str, *args: Any) -> None:
        if self.full:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.written.append(key)

    def maybe_flush(self) -> bool:
        return False


@SETTINGS
@given(st.lists(payloads(), min_size=1, max_size=5))
def test_the_recorder_writes_nothing_it_rejects(items: list[tuple[str, bytes]]) -> None:
    writer = _Writer()
    rec = Recording(writer, KEYS, guard=Guard.for_scenario(SCENARIO, "sim", KEYS))  # type: ignore[arg-type]
    rec.add(KEYS.clock(), encode(tick(0)), 0)
    for key, data in items:
        written, rejected = len(writer.written), sum(rec.rejected.values())
        rec.add(key, data, 1)
        if sum(rec.rejected.values()) > rejected:
            assert len(writer.written) == written


def test_a_full_disk_is_named_not_a_crash() -> None:
    rec = Recording(_Writer(full=True), KEYS)  # type: ignore[arg-type]
    with pytest.raises(DiskFull):
        rec.add(KEYS.clock(), encode(tick(0)), 0)


def _clean_feed() -> Iterator[tuple[str, bytes]]:
    for k in range(5):
        for i in range(2):
            m = AgentState(stamp_ns=tick_ns(k, H), seq=k + 1, session=WORLD, agent_id=i,
                           p=(1.0 + 0.1 * k, 2.0 * i, 1.0), vel=(0.5, 0.0, 0.0))  # fmt: skip
            yield KEYS.truth(i), encode(m)


@SETTINGS
@given(st.lists(payloads(), min_size=1, max_size=6))
def test_the_analyzers_verdict_is_unchanged_by_rejected_messages(
    items: list[tuple[str, bytes]],
) -> None:
    def analyzer() -> RunAnalyzer:
        return RunAnalyzer(SCENARIO, KEYS, guard=Guard.for_scenario(SCENARIO, "sim", KEYS))

    clean = analyzer()
    for key, data in _clean_feed():
        clean.feed(key, data)
    hostile = analyzer()
    for key, data in _clean_feed():
        hostile.feed(key, data)
    accepted = 0
    for key, data in items:
        before = hostile.rejections.total
        hostile.feed(key, data)
        accepted += hostile.rejections.total == before
    if accepted == 0:
        assert msgspec.to_builtins(hostile.finish()) == msgspec.to_builtins(clean.finish())


# -- the attacks, one by one -------------------------------------------------------------


def test_one_apt_with_h_zero_is_rejected_and_cannot_crash_the_runner() -> None:
    n, sub = _flying_node()
    _route(n, sub, KEYS.apt(1), encode(apt(1, 3, h=0.0)))
    assert n.rejections.by_kind == {(KEYS.apt(1), "h"): 1}
    runner = AgentRunner(0, deterministic(SCENARIO.planner), SCENARIO.agent, range(12))
    hull = TEMPLATES["agent/0/hull"]
    s = state(0, 3)
    # Straight into the runner, past every shell: left out, no ZeroDivisionError.
    for bad in (apt(1, 0, h=0.0), apt(1, 0, h=1e-300), apt(1, 0, points=[])):
        runner.step(s.stamp_ns, s, hull, {1: bad}, gone=frozenset({1}))  # type: ignore[arg-type]


def test_a_command_beyond_a_max_is_rejected() -> None:
    n, sub = node("world")
    n.guard.advance(tick_ns(3, H))  # type: ignore[union-attr]
    _route(n, sub, KEYS.cmd(3), encode(command(3, 3, (0.0, 3.0, 0.0))))
    assert n.rejections.by_kind == {(KEYS.cmd(3), "u"): 1}
    assert n.inbox.latest(KEYS.cmd(3), now=math.inf) is None


def test_forged_state_far_away_or_too_fast_is_rejected() -> None:
    n, sub = _flying_node()
    far = msgspec.structs.replace(state(0, 3, session=WORLD), p=(1e4, 0.0, 1.0))
    fast = msgspec.structs.replace(state(0, 3, session=WORLD), vel=(31.4, 0.0, 0.0))
    for m in (far, fast):
        _route(n, sub, KEYS.state(0), encode(m))
    assert set(n.rejections.by_kind) == {(KEYS.state(0), "position"), (KEYS.state(0), "speed")}


def test_the_worlds_streams_are_taken_only_from_the_worlds_session() -> None:
    """A forged truth (the verdict's input) or state from another session, even a plausible
    one starting at seq 1 as a restart would, is refused: the world is never restarted."""
    g = Guard.for_scenario(SCENARIO, "sim", KEYS)
    assert g.admit(KEYS.clock(), tick(0)) is None
    assert g.admit(KEYS.truth(3), state(3, 0)) is None
    assert g.admit(KEYS.truth(3), state(3, 1, session=HOSTILE, seq=1)) is not None
    assert g.admit(KEYS.state(3), state(3, 1, session=HOSTILE, seq=1)) is not None
    assert g.admit(KEYS.truth(3), state(3, 1)) is None


def test_a_forged_tick_far_ahead_or_from_another_session_is_rejected() -> None:
    g = Guard.for_scenario(SCENARIO, "sim", KEYS)
    assert g.admit(KEYS.clock(), tick(0)) is None
    assert g.admit(KEYS.clock(), tick(0, "agents")) is None
    huge = ClockTick(stamp_ns=10**9 * 200_000_000, seq=3, session=WORLD, tick=10**9,
                     t_ns=10**9 * 200_000_000, phase="agents")  # fmt: skip
    assert g.admit(KEYS.clock(), huge) is not None
    assert g.admit(KEYS.clock(), tick(1, session=HOSTILE, seq=1)) is not None
    assert g.admit(KEYS.clock(), tick(50, seq=101)) is not None  # a jump, not confirmed
    assert g.admit(KEYS.clock(), tick(1)) is None  # the real next one still passes
    assert g.admit(KEYS.clock(), tick(0, "agents", seq=2)) is not None  # a replay


def test_a_tick_stream_after_a_gap_is_taken_once_two_ticks_agree() -> None:
    """A receiver that was cut off (frozen) resyncs: two consecutive ticks from the world."""
    g = Guard.for_scenario(SCENARIO, "sim", KEYS)
    assert g.admit(KEYS.clock(), tick(0)) is None
    assert g.admit(KEYS.clock(), tick(40)) is not None
    assert g.admit(KEYS.clock(), tick(40, "agents")) is None
    assert g.admit(KEYS.clock(), tick(41)) is None


def test_a_forged_finished_event_is_rejected() -> None:
    g = Guard.for_scenario(SCENARIO, "sim", KEYS)
    for k in range(3):
        assert g.admit(KEYS.clock(), tick(k)) is None
        assert g.admit(KEYS.clock(), tick(k, "agents")) is None
    forged = msgspec.structs.replace(TEMPLATES["event"], session=HOSTILE, seq=1)
    assert g.admit(KEYS.event(), forged) is not None  # not the world's session
    early = msgspec.structs.replace(TEMPLATES["event"], detail={"t": 10.0})
    assert g.admit(KEYS.event(), early) is not None  # the world's clock is at 0.4 s
    real = msgspec.structs.replace(TEMPLATES["event"], detail={"t": 3 * H})
    assert g.admit(KEYS.event(), real) is None


def test_seq_is_monotonic_per_session_a_restart_is_not_a_replay() -> None:
    g = Guard.for_scenario(SCENARIO, "sim", KEYS)
    key = KEYS.apt(1)
    assert g.admit(key, apt(1, 0, seq=100)) is None  # first heard mid-stream
    assert g.admit(key, apt(1, 0, seq=100)) is not None  # replayed
    assert g.admit(key, apt(1, 0, seq=99)) is not None  # older
    assert g.admit(key, apt(1, 0, session=HOSTILE, seq=10**6)) is not None  # masks the stream
    assert g.admit(key, apt(1, 0, session=77, seq=1)) is None  # restarted
    assert g.admit(key, apt(1, 0, seq=101)) is None  # the old session still counts its own


def test_a_clean_flight_is_never_rejected() -> None:
    """Every message of a simulated flight passes the guard of every process that receives it."""
    from tools.simulate import SwarmSimulation

    sim = SwarmSimulation(resolve("paper-dynamic-12", ["run.duration=4"]))
    guards = {n: Guard.for_scenario(sim.scenario, "sim", sim.keys) for n in sim.bus.ports}
    rejected: list[str] = []
    send = sim.bus.send

    def sender(key: str) -> int:
        kind, i = sim.keys.parse(key)
        if kind in ("state", "truth", "obstacle"):
            return 1  # the world's session
        return 2 if kind in ("hull", "tube_state") else 10 + int(i)  # type: ignore[arg-type]

    def checked(key: str, msg: Message, to: list[str], source: str) -> None:
        msg = msgspec.structs.replace(msg, session=sender(key))
        decode(type(msg), encode(msg))
        for name in to:
            reason = guards[name].admit(key, msg)
            if reason is not None:
                rejected.append(f"{name} {key}: {reason}")
        send(key, msg, to, source)

    sim.bus.send = checked  # type: ignore[method-assign]
    while sim.snapshot.t < 4.0 - 1e-9:
        sim.step()
    assert not rejected, rejected[:5]
