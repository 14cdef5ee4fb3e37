"""The receiver side of every link into one process: when (and whether) it may see a message.

Each process (and, in the one-process simulation, each simulated process) owns a `Receiver`.
For every data message it receives it asks the fault model for the verdict on the directed link
src -> dst (never src -> src: a process hearing its own message, as an agent subscribed to
every APT hears its own, crosses no link), files the message in its inbox with the delivery
time (None when lost), counts it, and says whether the fault should be recorded. Control
traffic (clock, acks, events) is never faulted: the lockstep is the simulator's machinery, not
a link of the swarm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from swarm_runtime.config.faults import ProcessEvent
from swarm_runtime.faults import FaultModel, FaultStats, Verdict
from swarm_runtime.keys import Keys
from swarm_runtime.messages import Message

DATA_KINDS = frozenset({"state", "hull", "apt", "cmd", "obstacle", "tube_state"})


def source_process(kind: str, ident: int | str | None) -> str:
    """The process that publishes a key of this kind (who is at the far end of the link)."""
    if kind in ("state", "truth", "obstacle"):
        return "world"
    if kind in ("hull", "tube_state"):
        return "tube"
    return f"agent-{ident}"


@dataclass
class Receiver:
    name: str
    keys: Keys
    model: FaultModel | None = None
    stats: FaultStats = field(default_factory=FaultStats)

    def verdict(self, key: str, msg: Message) -> tuple[float | None, Verdict | None]:
        """(delivery run time or None if lost, the verdict if a fault model decided it)."""
        sent_t = msg.stamp_ns * 1e-9
        if self.model is None:
            return sent_t, None
        try:
            kind, ident = self.keys.parse(key)
        except ValueError:
            return sent_t, None
        if kind not in DATA_KINDS:
            return sent_t, None
        src = source_process(kind, ident)
        if src == self.name:  # a process's own message back to itself crosses no link
            return sent_t, None
        v = self.model.verdict(src, self.name, kind, msg.seq, sent_t)
        self.stats.record(src, self.name, kind, v)
        return v.t, v


def fault_event(key: str, msg: Message, v: Verdict, receiver: str) -> tuple[str, dict] | None:
    """The event that records an injected fault, or None if the message went through untouched."""
    if v.t is None:
        return "fault.drop", {"key": key, "seq": msg.seq, "dst": receiver, "reason": v.reason}
    if v.delay is not None and v.delay > 0:
        return "fault.delay", {"key": key, "seq": msg.seq, "dst": receiver, "delay": v.delay}
    return None


ProcessState = str  # "up" | "frozen" | "down"


def process_state(events: Sequence[ProcessEvent], name: str, t: float) -> ProcessState:
    """What the scenario's process events make of process `name` at run time t.

    kill: down from `at` on. freeze: frozen during [at, at + duration). restart: down during
    [at, at + duration), then up again as a new process (no memory of before). Under the sim
    clock the processes apply their own schedule at tick times (a kill is a real SIGKILL of
    itself), so a faulted run is as reproducible as a clean one.
    """
    state: ProcessState = "up"
    for ev in sorted(events, key=lambda e: e.at):
        if not ev.applies_to(name) or ev.at > t + 1e-9:
            continue
        if ev.action == "kill":
            return "down"
        inside = t < ev.ends_at - 1e-9
        if ev.action == "freeze" and inside:
            state = "frozen"
        elif ev.action == "restart":
            state = "down" if inside else "up"
    return state


def restarts_due(events: Sequence[ProcessEvent], t0: float, t1: float) -> list[ProcessEvent]:
    """Restart events whose process comes back within (t0, t1]."""
    return [e for e in events if e.action == "restart" and t0 < e.ends_at <= t1 + 1e-9]
