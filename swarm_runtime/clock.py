"""Run time and the sim-clock lockstep, as pure bookkeeping (no bus).

Time is integer nanoseconds of run time everywhere on the wire; step k of a run with step h is at
`tick_ns(k, h)`, computed from k (never accumulated), so every process, and the one-process
simulation, agree on every step time to the bit.

Sim-clock lockstep (the world is the clock master). Each planning step has two phases:

1. "tube": the world has published every agent's measured state for step k; the tube service
   builds the hulls and acknowledges, listing what it published;
2. "agents": every agent plans with its state, its hull and its neighbours' APTs of step k-1,
   publishes its APT and command, and acknowledges.

Every tick message carries `expect`, the last sequence number of every key published before it;
a receiver waits until its `Inbox` holds those, so what it sees does not depend on delivery order
across publishers. The world advances when every live member acknowledged (`Barrier`); a member
that dies (per liveliness) no longer holds the barrier.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

PHASES = ("tube", "agents")


def step_ns(h: float) -> int:
    return round(h * 1e9)


def tick_ns(k: int, h: float) -> int:
    """Run time of step k in ns, computed from k so nothing accumulates rounding."""
    return k * step_ns(h)


def tick_s(k: int, h: float) -> float:
    return tick_ns(k, h) * 1e-9


SLOT_TOLERANCE_NS = 1_000_000  # a frame stamped this much before a slot still serves it


@dataclass(frozen=True)
class PlanningSlots:
    """Wall clock: one planning slot per step, at run times k period + phase.

    The slots are on the run clock (the stamps of the world's measurements), not on a process's
    own timer, so staggered phases stay staggered whatever moment each process started at. A
    measurement serves the slot it is stamped at or just after (`SLOT_TOLERANCE_NS` absorbs the
    stamps' rounding)."""

    period_ns: int
    phase_ns: int = 0

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ValueError("a planning period must be positive")
        object.__setattr__(self, "phase_ns", self.phase_ns % self.period_ns)

    def _at_or_after(self, t_ns: int) -> int:
        return t_ns + (self.phase_ns - t_ns) % self.period_ns

    def first_at_or_after(self, t_ns: int) -> int:
        """The earliest slot a measurement stamped t_ns serves (within the tolerance)."""
        return self._at_or_after(t_ns - SLOT_TOLERANCE_NS)

    def after(self, t_ns: int) -> int:
        """The first slot that a measurement stamped t_ns does not serve (a later one will)."""
        return self._at_or_after(t_ns + SLOT_TOLERANCE_NS + 1)

    @staticmethod
    def due(t_ns: int, slot_ns: int) -> bool:
        return t_ns >= slot_ns - SLOT_TOLERANCE_NS


@dataclass
class Inbox:
    """The messages received per key, by sequence number, with a history per key.

    `latest(key, upto, now)` is the newest message with seq <= upto that may be seen at run time
    `now`: a receiver in lockstep asks for what was announced, not for whatever newer message a
    fast sender already put on the wire; and an injected fault (swarm_runtime.faults) gives each
    message the run time it is delivered at, or None when it is lost. The transport itself is
    lossless, so "has everything announced arrived" (`missing`) is exact; faults are a filter.
    """

    depth: int = 64  # per key: enough for 2.5 s of 5 Hz APTs or 1.3 s of 50 Hz states
    _by_key: dict[str, deque[tuple[int, Any, float | None]]] = field(default_factory=dict)
    _session: dict[str, int] = field(default_factory=dict)  # key -> its sender's session now
    _ended: dict[str, set[int]] = field(default_factory=dict)  # key -> sessions replaced

    def add(
        self, key: str, seq: int, message: Any, deliver_t: float | None = 0.0, session: int = 0
    ) -> None:
        """File a message. `session` is its sender's (Message.session; 0: none): seq counts
        within a session, so a sender that restarts starts again from 1 under a new one."""
        if not self._in_current_session(key, session):
            return
        history = self._by_key.setdefault(key, deque(maxlen=self.depth))
        entry = (seq, message, deliver_t)
        if history and seq <= history[-1][0]:
            # Out of order or repeated: insert in place so `latest` stays correct.
            items = sorted([*(i for i in history if i[0] != seq), entry], key=lambda e: e[0])
            history.clear()
            history.extend(items[-self.depth :])
            return
        history.append(entry)

    def _in_current_session(self, key: str, session: int) -> bool:
        """A new session on a key (its sender restarted) replaces the old one's history, whose
        higher seqs would otherwise hide the new messages; a late message of a replaced session
        is dropped."""
        current = self._session.get(key)
        if not session or current == session:
            return True
        if current is None:
            self._session[key] = session
            return True
        ended = self._ended.setdefault(key, set())
        if session in ended:
            return False
        ended.add(current)
        self._session[key] = session
        self._by_key.pop(key, None)
        return True

    def last_seq(self, key: str) -> int | None:
        history = self._by_key.get(key)
        return history[-1][0] if history else None

    def has(self, key: str, seq: int) -> bool:
        last = self.last_seq(key)
        return last is not None and last >= seq

    def latest(self, key: str, upto: int | None = None, now: float | None = None) -> Any | None:
        for seq, message, deliver_t in reversed(self._by_key.get(key, ())):
            if upto is not None and seq > upto:
                continue
            if deliver_t is None or (now is not None and deliver_t > now + 1e-12):
                continue  # lost, or not delivered yet
            return message
        return None

    def delivered_at(self, key: str, seq: int) -> float | None:
        """The run time message `seq` on `key` is delivered at (0.0: on receipt; None: lost or
        not filed)."""
        for s, _message, deliver_t in reversed(self._by_key.get(key, ())):
            if s == seq:
                return deliver_t
        return None

    def missing(self, expect: Mapping[str, int], keys: Iterable[str] | None = None) -> list[str]:
        """Keys (of `keys`, default all of `expect`) whose announced seq has not arrived."""
        wanted = expect if keys is None else {k: expect[k] for k in keys if k in expect}
        return [k for k, seq in wanted.items() if not self.has(k, seq)]


@dataclass
class Barrier:
    """Which members must acknowledge the current (tick, phase), and what they published."""

    members: set[str]
    tick: int = -1
    phase: str = ""
    acked: set[str] = field(default_factory=set)
    published: dict[str, int] = field(default_factory=dict)

    def start(self, tick: int, phase: str) -> None:
        self.tick, self.phase = tick, phase
        self.acked = set()

    def ack(self, process: str, tick: int, phase: str, published: Mapping[str, int]) -> bool:
        """Record an ack; False (ignored) if it is for another tick or phase or from a stranger."""
        if tick != self.tick or phase != self.phase or process not in self.members:
            return False
        self.acked.add(process)
        for key, seq in published.items():  # each key has one publisher, which says its last
            self.published[key] = seq  # seq: lower than before only after it restarted
        return True

    def remove(self, process: str) -> None:
        self.members.discard(process)

    @property
    def waiting_for(self) -> set[str]:
        return self.members - self.acked

    @property
    def complete(self) -> bool:
        return not self.waiting_for
