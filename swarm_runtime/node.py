"""What every process main shares: arguments, the bus, typed publish/receive, lockstep, exit.

A process main is a short loop over events (after dora-rs's Python nodes): `node.pump()` gives the
decoded messages that arrived, the main feeds them to its pure core and publishes what the core
returns with `node.put()`. Everything else is here, once: the run id and endpoints from arguments
or environment, one Zenoh session closed on every exit path, a liveliness token, per-key sequence
numbers and stamps, validated decoding with per-key rejection counters, the sim-clock tick/ack
protocol, and exit codes (0 done, 2 bad input, 3 runtime fault, 128+signal when stopped).

The process mains parse their arguments with argparse, not with the `swarm` CLI's typer: a
launch spawns one process per agent beside the world, the tube service and the recorder, and
respawns restarted ones while the run waits for them, so each parses its argv before it joins;
argparse imports in about 4 ms, typer with rich in 45-65 ms (measured on a 2-core machine),
for nothing a child uses: its errors are one line on stderr, which the launcher keeps as its log.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import msgspec

from swarm_runtime.bus import (
    Bus,
    LivelinessWatch,
    Publisher,
    Shutdown,
    Subscription,
    exit_on_signals,
)
from swarm_runtime.bus_config import BusConfig
from swarm_runtime.clock import Inbox
from swarm_runtime.config.faults import ProcessEvent
from swarm_runtime.config.scenario import Scenario, ScenarioError, from_tree, parse_toml
from swarm_runtime.delivery import Receiver, fault_event, process_state
from swarm_runtime.faults import FaultModel
from swarm_runtime.keys import Keys
from swarm_runtime.messages import (
    Ack,
    ClockTick,
    EncodeError,
    Message,
    Rejections,
    encode,
)
from swarm_runtime.port import process_event, visible
from swarm_runtime.priority import PriorityError, range_problem, set_realtime
from swarm_runtime.threads import single_threaded_blas
from swarm_runtime.validate import Guard, count, new_session

log = logging.getLogger("swarm.node")

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_FAULT = 3

ENV_RUN = "SWARM_RUN"
ENV_CONNECT = "SWARM_CONNECT"
ENV_SCENARIO = "SWARM_SCENARIO"
ENV_CLOCK = "SWARM_CLOCK"
FETCH_TIMEOUT_S = 10.0
# Longest wait on the bus's doorbell before the loop looks again at what has no doorbell (the
# launcher's liveliness): a sample wakes the wait at once.
PUMP_MAX_WAIT_S = 0.02
# The launcher's token gone this long means it is gone (not our session reconnecting).
LAUNCHER_GRACE_S = 3.0
REJECTED_EVERY_S = 1.0  # a "rejected" event at most this often, when the counts changed


class NodeError(RuntimeError):
    """A runtime fault the node cannot recover from (exit code 3)."""


@dataclass(frozen=True)
class NodeArgs:
    run: str
    connect: tuple[str, ...]
    scenario_or_none: Scenario | None  # explicit (every agent's start and exit); None: fetch it
    scenario_text: str  # its TOML, as recorded
    clock: str  # "sim" | "wall"
    lease_ms: int | None
    extra: argparse.Namespace
    rt_priority: int = 0  # wall clock: SCHED_RR at this priority (swarm_runtime.priority); 0 off
    tls: tuple[str, str, str] | None = None  # (CA, certificate, key): joins a tls/ router

    @property
    def scenario(self) -> Scenario:
        if self.scenario_or_none is None:
            raise NodeError("the scenario is not known yet")
        return self.scenario_or_none


def base_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--run", default=os.environ.get(ENV_RUN), help="run id (env SWARM_RUN)")
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        help="Zenoh endpoint of the launcher, e.g. tcp/127.0.0.1:7447 (env SWARM_CONNECT)",
    )
    p.add_argument("--scenario", default=os.environ.get(ENV_SCENARIO), help="resolved TOML")
    p.add_argument("--clock", choices=("sim", "wall"), default=os.environ.get(ENV_CLOCK, "sim"))
    p.add_argument("--lease-ms", type=int, default=1000, help="Zenoh link lease")
    p.add_argument("--log-level", default="WARNING")
    p.add_argument("--ca", help="the run's CA certificate (PEM), for a tls/ endpoint")
    p.add_argument("--cert", help="this process's certificate (PEM), for a tls/ endpoint")
    p.add_argument("--key", help="this process's private key (PEM), for a tls/ endpoint")
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="wall clock: run under SCHED_RR at this priority (0: normal scheduling)",
    )
    return p


def parse_node_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> NodeArgs:
    """Parse and validate; bad input prints one line and exits with code 2."""
    a = parser.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), format="%(name)s: %(message)s")
    connect = tuple(a.connect or [e for e in os.environ.get(ENV_CONNECT, "").split(",") if e])
    problems = []
    if not a.run:
        problems.append("--run (or SWARM_RUN) is required")
    if not connect:
        problems.append("--connect (or SWARM_CONNECT) is required")
    problems += tls_problems(connect, a.ca, a.cert, a.key)
    if a.rt_priority:
        if a.clock != "wall":
            problems.append("--rt-priority needs --clock wall")
        elif problem := range_problem(a.rt_priority):
            problems.append(problem)
    if problems:
        parser.exit(EXIT_BAD_INPUT, f"{parser.prog}: error: {'; '.join(problems)}\n")
    text = ""
    try:
        Keys(a.run)
        if a.scenario:  # otherwise fetched from the launcher once on the bus (run_node)
            text = Path(a.scenario).read_text()
            scenario_from_text(text, a.scenario)
    except (OSError, ValueError, ScenarioError) as exc:
        parser.exit(EXIT_BAD_INPUT, f"{parser.prog}: error: {exc}\n")
    return NodeArgs(
        run=a.run,
        connect=connect,
        scenario_or_none=scenario_from_text(text, a.scenario) if text else None,
        scenario_text=text,
        clock=a.clock,
        lease_ms=a.lease_ms,
        extra=a,
        rt_priority=a.rt_priority,
        tls=(a.ca, a.cert, a.key) if a.ca else None,
    )


def tls_problems(
    connect: Sequence[str], ca: str | None, cert: str | None, key: str | None
) -> list[str]:
    """What is wrong with a process's TLS arguments (one line each; [] if nothing)."""
    given = {"--ca": ca, "--cert": cert, "--key": key}
    if not any(given.values()):
        if any(e.startswith("tls/") for e in connect):
            return ["a tls/ endpoint needs --cert, --key and --ca (the launch's runs/<run>/certs/)"]
        return []
    if missing := [flag for flag, v in given.items() if not v]:
        return [f"TLS needs {', '.join(missing)} too"]
    unreadable = [f"{flag} {v}" for flag, v in given.items() if not os.access(str(v), os.R_OK)]
    if unreadable:
        return [f"cannot read {', '.join(unreadable)}"]
    if plain := [e for e in connect if not e.startswith("tls/")]:
        return [f"with a certificate, connect to tls/ endpoints only, not {', '.join(plain)}"]
    return []


@dataclass
class Node:
    """One process on the bus: typed publishing with seq/stamp, validated receiving, lockstep."""

    name: str
    bus: Bus
    keys: Keys
    inbox: Inbox = field(default_factory=Inbox)
    rejections: Rejections = field(default_factory=Rejections)
    published: dict[str, int] = field(default_factory=dict)
    _pubs: dict[str, Publisher] = field(default_factory=dict)
    _subs: list[tuple[Subscription, type[Message]]] = field(default_factory=list)
    _event_seq: int = 0
    _launcher: LivelinessWatch | None = None
    _launcher_seen: bool = False
    _launcher_lost_at: float | None = None
    reconnects: int = 0  # times the session came back after the launcher's token left
    receiver: Receiver | None = None  # injected faults on the links into this process
    # Semantic checks against the run's scenario (swarm_runtime.validate); None: syntax only.
    guard: Guard | None = None
    session: int = field(default_factory=new_session)  # this process start's, on every message
    _rejected_sent: int = 0
    _rejected_at: float = 0.0

    # -- publishing ------------------------------------------------------------------------------

    def next_seq(self, key: str) -> int:
        return self.published.get(key, 0) + 1

    def put(self, key: str, message: Message, *, block: bool = False) -> bool:
        """Encode and publish (with this process's session); a message the encoder refuses is
        counted, never sent."""
        if message.session != self.session:
            message = msgspec.structs.replace(message, session=self.session)
        try:
            data = encode(message)
        except EncodeError as exc:
            self.rejections.counts[f"encode:{key}"] = (
                self.rejections.counts.get(f"encode:{key}", 0) + 1
            )
            log.warning("%s: refused to send on %s: %s", self.name, key, exc)
            return False
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.bus.publisher(key, block=block)
        pub.put(data)
        self.published[key] = message.seq
        if self.guard is not None:
            self.guard.advance(message.stamp_ns)  # what we publish is stamped on our run clock
        return True

    def event(self, stamp_ns: int, kind: str, **detail: str | int | float | bool) -> None:
        """Publish a lifecycle or fault event (never dropped: the recording must show it)."""
        self._event_seq += 1
        key, msg = process_event(self.keys, self.name, self._event_seq, stamp_ns, kind, detail)
        self.put(key, msg, block=True)

    # -- receiving -------------------------------------------------------------------------------

    def subscribe(self, key_expr: str, kind: type[Message]) -> None:
        """Subscribe to every key matching `key_expr`, each carrying messages of type `kind`."""
        # A ring on the doorbell (woken at once), deep enough that nothing of a tick is pushed
        # out unread (a lockstep tick carries ~100 messages at 50 agents).
        self._subs.append((self.bus.subscribe(key_expr, capacity=1 << 14), kind))

    def pump(self, timeout: float = 0.0) -> list[tuple[str, Message]]:
        """Decode everything waiting (waiting up to `timeout` for the first), file it in the inbox.

        Malformed payloads are counted per key by `rejections` and dropped.
        """
        deadline = time.monotonic() + timeout
        while True:
            out = self._drain()
            now = time.monotonic()
            if out or now >= deadline:
                return out
            # Woken by the doorbell as a sample arrives; at most PUMP_MAX_WAIT_S, so the
            # launcher watch (a liveliness channel, no doorbell) is still checked often.
            self.bus.wait(min(deadline - now, PUMP_MAX_WAIT_S))

    def watch_launcher(self) -> None:
        """Exit (code 0) when the run's launcher goes away: it ended the run, or it died and
        nobody else will stop us (no orphans, even after a SIGKILLed launcher)."""
        self._launcher = self.bus.watch_liveliness(self.keys.alive("launcher"))

    def check_launcher(self) -> None:
        """Exit once the launcher's token has been gone for LAUNCHER_GRACE_S: a process that
        was cut off (frozen past its link lease, SIGSTOP/SIGCONT) sees the token leave and come
        back as its session reconnects, and flies on."""
        if self._launcher is None:
            return
        for ev in self._launcher.poll():
            if ev.kind == "joined":
                if self._launcher_lost_at is not None:
                    self.reconnects += 1
                    print(f"{self.name}: reconnected to the run", file=sys.stderr)
                    stamp = self.guard.now_ns if self.guard is not None else None
                    self.event(stamp or 0, "process.rejoined", process=self.name)
                self._launcher_seen, self._launcher_lost_at = True, None
            elif self._launcher_seen and self._launcher_lost_at is None:
                self._launcher_lost_at = time.monotonic()
        lost = self._launcher_lost_at
        if lost is not None and time.monotonic() - lost > LAUNCHER_GRACE_S:
            raise Shutdown(EXIT_OK)

    def _drain(self) -> list[tuple[str, Message]]:
        self.check_launcher()
        out: list[tuple[str, Message]] = []
        for sub, kind in self._subs:
            for key, data in sub.drain():
                msg = self.rejections.decode(key, kind, data)
                if msg is None:
                    continue
                if self.guard is not None and (reason := self.guard.admit(key, msg)):
                    count(self.rejections, key, reason)
                    continue
                deliver_t, verdict = (
                    self.receiver.verdict(key, msg) if self.receiver else (0.0, None)
                )
                self.inbox.add(key, msg.seq, msg, deliver_t, msg.session)
                if verdict is not None:
                    recorded = fault_event(key, msg, verdict, self.name)
                    if recorded is not None:
                        self.event(msg.stamp_ns, recorded[0], **recorded[1])
                out.append((key, msg))
        self._report_rejected()
        return out

    def _report_rejected(self) -> None:
        """A "rejected" event (per key and reason, keys without the run's prefix) when the
        counts changed, at most every REJECTED_EVERY_S: the launcher reports them. Nothing is
        published in a run that rejects nothing, so such runs stay byte for byte alike."""
        total = self.rejections.total
        now = time.monotonic()
        if total == self._rejected_sent or now - self._rejected_at < REJECTED_EVERY_S:
            return
        self._rejected_sent, self._rejected_at = total, now
        head = self.keys.prefix + "/"
        detail = {
            f"{key.removeprefix(head)} {kind}": n
            for (key, kind), n in sorted(self.rejections.by_kind.items())
        }
        stamp = self.guard.now_ns if self.guard is not None and self.guard.now_ns else 0
        self.event(stamp, "rejected", **dict(list(detail.items())[:256]))

    # -- lockstep --------------------------------------------------------------------------------

    def ack(self, tick: ClockTick) -> None:
        key = self.keys.ack(self.name)
        msg = Ack(
            stamp_ns=tick.t_ns,
            seq=self.next_seq(key),
            process=self.name,
            tick=tick.tick,
            phase=tick.phase,
            published=dict(sorted(self.published.items())),
        )
        self.put(key, msg, block=True)

    def visible(self, key: str, upto: Mapping[str, int] | None, now: float) -> Message | None:
        """The newest message on `key` this process may act on at run time `now` (port.visible)."""
        return visible(self.inbox, key, upto, now)

    def complete(self, tick: ClockTick, keys: Iterable[str]) -> bool:
        """True when every key of `keys` announced by the tick has arrived up to its seq."""
        return not self.inbox.missing(tick.expect, keys)


def run_node(
    name: str,
    args: NodeArgs,
    body: Callable[[Node, NodeArgs], int],
) -> int:
    """Open the bus, declare liveliness, run `body`, close everything on every exit path."""
    exit_on_signals()
    single_threaded_blas()
    keys = Keys(args.run)
    config = BusConfig.member(args.connect, lease_ms=args.lease_ms, tls=args.tls)
    if args.rt_priority:
        try:  # before the session opens: its runtime threads inherit the policy
            set_realtime(args.rt_priority)
        except PriorityError as exc:
            print(f"{name}: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        bus = Bus(config, name)
    except Exception as exc:  # zenoh raises its own error type when no endpoint answers
        print(f"{name}: cannot join the bus at {', '.join(args.connect)}: {exc}", file=sys.stderr)
        return EXIT_FAULT
    code = EXIT_FAULT
    try:
        node = Node(name=name, bus=bus, keys=keys)
        if not args.scenario_text:
            args = _fetch_scenario(bus, keys, args)
        node.guard = Guard.for_scenario(args.scenario, args.clock, keys)
        if name == "world":
            node.guard.world_session = node.session  # the world is its own clock
        faults = args.scenario.faults
        if not faults.empty:
            node.receiver = Receiver(name, keys, FaultModel(faults, args.scenario.run.seed))
        code = body(node, args)
    except Shutdown as stop:
        code = int(stop.code) if isinstance(stop.code, int) else EXIT_OK
    except NodeError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        code = EXIT_FAULT
    finally:
        if lost := bus.overflowed:  # a ring dropped samples unread: say so, never silently
            print(f"{name}: {lost} samples pushed out of full subscription rings", file=sys.stderr)
        bus.close()
    return code


def scenario_from_text(text: str, label: str) -> Scenario:
    return from_tree(label, parse_toml(label, text))


def _fetch_scenario(bus: Bus, keys: Keys, args: NodeArgs) -> NodeArgs:
    """A process started by hand asks the launcher for the run's scenario."""
    data = bus.fetch(keys.scenario(), timeout=FETCH_TIMEOUT_S)
    if data is None:
        raise NodeError(f"no launcher of run {keys.run_id} answered with its scenario")
    text = data.decode()
    scenario = scenario_from_text(text, keys.scenario())
    return replace(args, scenario_or_none=scenario, scenario_text=text)


def declare_alive(node: Node) -> None:
    """Liveliness token, declared last: when others see it, our subscriptions exist."""
    node.watch_launcher()
    node.bus.liveliness_token(node.keys.alive(node.name))


def merged(*maps: Mapping[str, int]) -> dict[str, int]:
    """Key-wise maximum, sorted by key: the bytes must not depend on who answered first."""
    out: dict[str, int] = {}
    for m in maps:
        for k, v in m.items():
            out[k] = max(v, out.get(k, -1))
    return dict(sorted(out.items()))


def wait_until(
    node: Node, ready: Callable[[], bool], timeout: float, what: str, on: Callable[[Any], None]
) -> None:
    """Pump messages into `on` until `ready()`; NodeError after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while not ready():
        if time.monotonic() > deadline:
            raise NodeError(f"timed out after {timeout:.0f} s waiting for {what}")
        for item in node.pump(timeout=0.05):
            on(item)


def run_lockstep(
    node: Node,
    phase: str,
    keys: Sequence[str],
    step: Callable[[ClockTick], None],
    events: Sequence[ProcessEvent] = (),
    rejoin_keys: Sequence[str] | None = None,
) -> int:
    """A lockstep member's loop: wait for our phase's tick, for every input it announces, act,
    acknowledge. The scenario's process events are applied here, at tick times, so a faulted
    run is reproducible: "down" is a real SIGKILL of this process, "frozen" acknowledges without
    acting. A process that joins after tick 0 (restarted) cannot have what was published before
    it joined: on its first tick it waits only for `rejoin_keys`."""
    last_tick = -1
    pending: ClockTick | None = None
    first = True
    frozen_reported = False
    while True:
        for _key, msg in node.pump(timeout=0.05):
            if isinstance(msg, ClockTick) and msg.phase == phase and msg.tick > last_tick:
                pending = msg
        if pending is None:
            continue
        # A process that joins after tick 0 (restarted), or comes back after missing ticks (it
        # was cut off: frozen, SIGSTOP/SIGCONT), cannot have all that was published meanwhile.
        rejoining = pending.tick > 0 if first else pending.tick > last_tick + 1
        needed = rejoin_keys if (rejoining and rejoin_keys is not None) else keys
        if not node.complete(pending, needed):
            continue
        state = process_state(events, node.name, pending.t_ns * 1e-9)
        if state == "down":
            node.event(pending.t_ns, "fault.kill", process=node.name)
            time.sleep(0.05)  # let the event leave before the process dies
            os.kill(os.getpid(), signal.SIGKILL)
        if state == "up":
            step(pending)
            frozen_reported = False
        elif not frozen_reported:
            node.event(pending.t_ns, "fault.freeze", process=node.name)
            frozen_reported = True
        node.ack(pending)
        last_tick, pending, first = pending.tick, None, False
