"""The inbox interface the process shells act through, and its in-memory implementation.

A shell (agents.shell.AgentShell, tube_service.shell.TubeShell, swarm_runtime.world_shell.
WorldShell) reads its inputs with `visible(key, upto, now)`, publishes with `put` and `event`,
and declares what it reads with `subscribe`: that is all it knows of the bus (`Port`). A process
gives it its `swarm_runtime.node.Node`; the one-process simulation (tools.simulate) gives every
simulated process a `LocalPort` on one `LocalBus`, so the two run the same shells.

`LocalBus` files each message into the inbox of every port that subscribed to its key, behind
that port's own fault receiver (swarm_runtime.delivery), as the processes' receive paths do. What
a phase publishes is delivered when the simulation calls `deliver()` at the end of the phase: the
members of a lockstep phase see only what was published before its tick (the tick's `expect`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from swarm_runtime.clock import Inbox
from swarm_runtime.delivery import Receiver
from swarm_runtime.faults import FaultModel
from swarm_runtime.keys import WORLD, Keys
from swarm_runtime.messages import Event, Message, Rejections


class Port(Protocol):
    """What a shell uses of its process's place on the bus."""

    keys: Keys
    inbox: Inbox
    rejections: Rejections
    published: dict[str, int]

    def subscribe(self, key_expr: str, kind: type[Message]) -> None: ...

    def visible(self, key: str, upto: Mapping[str, int] | None, now: float) -> Message | None: ...

    def next_seq(self, key: str) -> int: ...

    def put(self, key: str, message: Message, *, block: bool = False) -> bool: ...

    def event(self, stamp_ns: int, kind: str, **detail: str | int | float | bool) -> None: ...


def visible(inbox: Inbox, key: str, upto: Mapping[str, int] | None, now: float) -> Message | None:
    """The newest message on `key` a process may act on at run time `now`.

    Under the sim clock `upto` is the tick's announcement: only what was published before
    the tick counts (a key it does not announce has nothing yet, even if a faster sender's
    newer message is already here). Under the wall clock (`upto` None) the newest delivered.
    """
    if upto is None:
        return inbox.latest(key, None, now)
    if key not in upto:
        return None
    return inbox.latest(key, upto[key], now)


def process_event(
    keys: Keys, name: str, seq: int, stamp_ns: int, kind: str, detail: dict[str, Any]
) -> tuple[str, Event]:
    """Process `name`'s event number `seq` and its key: the world's are the run's (arrived,
    finished, ...); every other process has its own key."""
    msg = Event(stamp_ns=stamp_ns, seq=seq, source=name, kind=kind, detail=detail)
    return (keys.event() if name == WORLD else keys.process_event(name)), msg


def key_matches(expr: str, key: str) -> bool:
    """Whether a concrete key matches a key expression of the forms Keys declares: `*` is one
    chunk, a final `**` any number of chunks."""
    want, have = expr.split("/"), key.split("/")
    if want and want[-1] == "**":
        return len(have) >= len(want) - 1 and all(
            w in ("*", h) for w, h in zip(want[:-1], have, strict=False)
        )
    return len(want) == len(have) and all(w in ("*", h) for w, h in zip(want, have, strict=True))


@dataclass
class LocalPort:
    """One simulated process's place on a LocalBus: its inbox, sequence numbers and session."""

    name: str
    bus: LocalBus
    session: int  # this process start's (Message.session): a restart is a new one
    inbox: Inbox = field(default_factory=Inbox)
    rejections: Rejections = field(default_factory=Rejections)
    published: dict[str, int] = field(default_factory=dict)
    subscriptions: list[str] = field(default_factory=list)
    _event_seq: int = 0

    @property
    def keys(self) -> Keys:
        return self.bus.keys

    def subscribe(self, key_expr: str, kind: type[Message]) -> None:
        self.subscriptions.append(key_expr)
        self.bus.routes.clear()

    def reads(self, key: str) -> bool:
        return any(key_matches(expr, key) for expr in self.subscriptions)

    def visible(self, key: str, upto: Mapping[str, int] | None, now: float) -> Message | None:
        return visible(self.inbox, key, upto, now)

    def next_seq(self, key: str) -> int:
        return self.published.get(key, 0) + 1

    def put(self, key: str, message: Message, *, block: bool = False) -> bool:
        self.published[key] = message.seq
        self.bus.publish(key, message, self.name)
        return True

    def event(self, stamp_ns: int, kind: str, **detail: str | int | float | bool) -> None:
        self._event_seq += 1
        self.put(*process_event(self.keys, self.name, self._event_seq, stamp_ns, kind, detail))


class LocalBus:
    """The simulated processes' bus: routes by subscription, delivers at the end of a phase."""

    def __init__(self, keys: Keys, model: FaultModel | None) -> None:
        self.keys = keys
        self.model = model
        self.ports: dict[str, LocalPort] = {}
        self.receivers: dict[str, Receiver] = {}
        self.routes: dict[tuple[str, str], list[str]] = {}  # (key, sender) -> its readers
        self._sessions = 0
        self._queue: list[tuple[str, Message, str]] = []

    def join(self, name: str) -> LocalPort:
        """A new process `name` (again, after a restart: an empty inbox and a new session); its
        fault receiver is the link's, whichever start of the process it delivers to."""
        self._sessions += 1
        port = self.ports[name] = LocalPort(name, self, self._sessions)
        self.receivers.setdefault(name, Receiver(name, self.keys, self.model))
        return port

    def publish(self, key: str, message: Message, sender: str) -> None:
        self._queue.append((key, message, sender))

    def deliver(self) -> None:
        """File everything published since the last delivery, in the order it was published."""
        queue, self._queue = self._queue, []
        for key, message, sender in queue:
            if to := self._readers(key, sender):
                self.send(key, message, to, sender)

    def _readers(self, key: str, sender: str) -> list[str]:
        """The ports subscribed to `key`, in the order they joined first; a process never reads
        its own key."""
        to = self.routes.get((key, sender))
        if to is None:
            to = self.routes[(key, sender)] = [
                name for name, port in self.ports.items() if name != sender and port.reads(key)
            ]
        return to

    def send(self, key: str, message: Message, to: list[str], sender: str) -> None:
        """File one message in the inboxes of `to`, each behind its own fault receiver. The
        message is filed as its sender made it; its sender's session goes beside it."""
        session = self.ports[sender].session
        for name in to:
            deliver_t, _ = self.receivers[name].verdict(key, message)
            self.ports[name].inbox.add(key, message.seq, message, deliver_t, session)
