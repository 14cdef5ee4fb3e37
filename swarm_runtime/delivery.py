"""The receiver side of every link into one process: when (and whether) it may see a message.

Each process (and, in the one-process simulation, each simulated process) owns a `Receiver`.
For every data message it receives it asks the fault model for the verdict on the directed link
src -> dst, files the message in its inbox with the delivery time (None when lost), counts it,
and says whether the fault should be recorded. Control traffic (clock, acks, events) is never
faulted: the lockstep is the simulator's machinery, not a link of the swarm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
