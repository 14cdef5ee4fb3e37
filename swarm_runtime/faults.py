"""The fault model: what a receiver does to each message on a directed link src -> dst.

Pure: no Zenoh, no processes, no clocks. The runtime asks `FaultModel.delivery(src, dst, kind,
seq, sent_t)` for every message it receives and holds the message until the returned run time
(or discards it on None). Times are run-clock seconds, so a profile means the same under the sim
clock (lockstep) and the wall clock; under the wall clock the runtime delivers at
max(arrival, delivery).

Reproducibility. Every random draw comes from a counter-based generator: the 256-bit BLAKE2b
digest of (seed, src, dst, kind, seq), split into four 64-bit uniforms (Bernoulli drop, jitter,
Gilbert-Elliott transition, Gilbert-Elliott loss). BLAKE2b is specified bit for bit, unlike
Python's per-process salted `hash()`, so two processes, two runs and two machines agree; and a
draw depends on the message's identity, not on how many draws came before it, so a receiver
joining late or a message lost in transport shifts nothing. The same seed also gives the same
drop pattern whatever latency is configured (common random numbers for comparisons).

Gilbert-Elliott state is a Markov chain along the sequence numbers of one (link, kind): the
state of seq 0 is drawn from the stationary distribution, the state of seq n from the state of
n - 1 and the transition draw of n. It is computed by iterating from the last state asked for
(O(1) amortised for increasing seqs) or from a checkpoint kept every `_CHECKPOINT` seqs (bounded
cost for a seq asked out of order); the first seq asked after a late join costs O(seq) once.

reorder = false keeps per (link, kind) the latest delivery time of the delivered messages seen
so far: a message is delivered at max(own time, that running max), so it never overtakes an
earlier one. That running max is history, not a pure function of the message: it is
deterministic because a receiver sees each publisher's messages in send order (Zenoh keeps
per-publisher FIFO order, and the sim clock delivers in a fixed order), so the history is the
same in every run. A seq asked after a higher one (which a FIFO transport never does) is held
behind the delivered messages with lower seqs among the last `_MEMO` seen; an answer once given
is remembered there, so asking twice gives the same answer.

Partitions cut a message whose flight [sent_t, delivery] overlaps a partition window while src
and dst are in different groups: a link that goes down also loses what is in flight on it.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections import OrderedDict
from dataclasses import asdict, dataclass, fields
from fnmatch import fnmatchcase
from typing import Any, Literal, NamedTuple

import msgspec

from swarm_runtime.config.faults import (
    FaultConfig,
    GilbertElliott,
    LinkFault,
    Partition,
    ProcessEvent,
    split_link_pattern,
)

RNG_NAME = "blake2b-256(seed, src, dst, kind, seq) -> 4 x u64, v1"
_CHECKPOINT = 256  # Gilbert-Elliott checkpoint spacing (seqs)
_MEMO = 4096  # reorder=False: answers remembered per (link, kind)
_TO_UNIT = 2.0**-53

Reason = Literal["delivered", "drop", "burst", "partition"]


class Verdict(NamedTuple):
    """What happens to one message: delivered at run time `t` after `delay`, or lost."""

    t: float | None  # delivery run time; None: lost
    reason: Reason  # "delivered", or why it was lost
    delay: float | None  # t - sent_t; None when lost


def _field(data: bytes) -> bytes:
    """Length-prefixed, so no two different (src, dst, kind) tuples hash the same input."""
    return len(data).to_bytes(4, "little") + data


def _seed_bytes(seed: int) -> bytes:
    """Any Python int (negative or wider than 64 bits) as unambiguous bytes."""
    return seed.to_bytes((seed.bit_length() + 8) // 8 + 1, "little", signed=True)


class _Stream:
    """Per (src, dst, kind): the matched fault, the keyed hasher and the chain/FIFO state."""

    __slots__ = ("base", "checkpoints", "fault", "fifo_max", "ge_bad", "ge_seq", "last_seq", "memo")

    def __init__(self, base: Any, fault: LinkFault | None) -> None:
        self.base = base
        self.fault = fault
        self.ge_seq = -1  # seq of the cached chain state (-1: none yet)
        self.ge_bad = False
        self.checkpoints: list[bool] = []  # chain state at seq j * _CHECKPOINT
        self.last_seq = -1  # highest seq answered (reorder=False)
        self.fifo_max = -math.inf  # latest delivery among answered, delivered seqs
        self.memo: OrderedDict[int, Verdict] = OrderedDict()

    def draws(self, seq: int) -> tuple[float, float, float, float]:
        """Four independent uniforms in [0, 1) owned by message `seq` of this stream."""
        h = self.base.copy()
        h.update(seq.to_bytes(8, "little"))
        a, b, c, d = struct.unpack("<4Q", h.digest())
        return (
            (a >> 11) * _TO_UNIT,
            (b >> 11) * _TO_UNIT,
            (c >> 11) * _TO_UNIT,
            (d >> 11) * _TO_UNIT,
        )

    def bad_state(self, ge: GilbertElliott, seq: int) -> bool:
        """Gilbert-Elliott state of message `seq` (True: bad), iterated from seq 0."""
        if not self.checkpoints:
            self.checkpoints.append(self.draws(0)[2] < ge.stationary_bad)
        # Start from the closest known state at or before seq: a checkpoint or the cache.
        j = min(seq // _CHECKPOINT, len(self.checkpoints) - 1)
        n, bad = j * _CHECKPOINT, self.checkpoints[j]
        if n <= self.ge_seq <= seq:
            n, bad = self.ge_seq, self.ge_bad
        while n < seq:
            n += 1
            u = self.draws(n)[2]
            bad = u >= ge.p_bad_to_good if bad else u < ge.p_good_to_bad
            if n % _CHECKPOINT == 0 and n // _CHECKPOINT == len(self.checkpoints):
                self.checkpoints.append(bad)
        self.ge_seq, self.ge_bad = n, bad
        return bad


class FaultModel:
    """Seeded, reproducible faults of one run; every process builds its own from the same
    config and run seed and they all agree. Not thread-safe: one receiver loop calls it."""

    def __init__(self, config: FaultConfig, run_seed: int) -> None:
        self.config = config
        self.seed = int(config.seed if config.seed is not None else run_seed)
        self._rules = [
            (fault, [split_link_pattern(p) for p in fault.links]) for fault in config.links
        ]
        self._streams: dict[tuple[str, str, str], _Stream] = {}
        self._groups: dict[tuple[int, str], int | None] = {}
        self._events = sorted(config.events, key=lambda e: e.at)  # stable: ties keep file order
        self._prefix = _field(b"tube-swarm/faults/v1") + _field(_seed_bytes(self.seed))

    # --- links -----------------------------------------------------------------------------

    def link_fault(self, src: str, dst: str, kind: str) -> LinkFault | None:
        """The first configured LinkFault matching (src -> dst, kind), or None."""
        for fault, patterns in self._rules:
            if any(fnmatchcase(src, s) and fnmatchcase(dst, d) for s, d in patterns) and any(
                fnmatchcase(kind, k) for k in fault.kinds
            ):
                return fault
        return None

    def _stream(self, src: str, dst: str, kind: str) -> _Stream:
        key = (src, dst, kind)
        stream = self._streams.get(key)
        if stream is None:
            material = self._prefix + b"".join(_field(x.encode()) for x in key)
            base = hashlib.blake2b(material, digest_size=32)
            stream = self._streams[key] = _Stream(base, self.link_fault(src, dst, kind))
        return stream

    def delivery(self, src: str, dst: str, kind: str, seq: int, sent_t: float) -> float | None:
        """Run time at which `dst` may see message `seq` of `kind` that `src` sent at `sent_t`;
        None if it is lost (dropped, burst-lost or cut by a partition)."""
        return self.verdict(src, dst, kind, seq, sent_t).t

    def verdict(self, src: str, dst: str, kind: str, seq: int, sent_t: float) -> Verdict:
        """`delivery` with the reason, for the receiver's FaultStats and the recording."""
        seq = int(seq)
        if seq < 0:
            raise ValueError(f"seq must be >= 0, got {seq}")
        stream = self._stream(src, dst, kind)
        fault = stream.fault
        if fault is None:
            return self._cut_or_deliver(src, dst, sent_t, sent_t)
        if not fault.reorder and seq in stream.memo:
            return stream.memo[seq]
        u_drop, u_jitter, _, u_loss = stream.draws(seq)
        if u_drop < fault.drop:
            result = Verdict(None, "drop", None)
        elif fault.burst is not None and u_loss < self._burst_loss(stream, fault.burst, seq):
            result = Verdict(None, "burst", None)
        else:
            t = sent_t + fault.latency + fault.jitter * u_jitter
            if not fault.reorder:
                t = max(t, self._fifo_before(stream, seq))
            result = self._cut_or_deliver(src, dst, sent_t, t)
        if not fault.reorder:
            self._remember(stream, seq, result)
        return result

    @staticmethod
    def _burst_loss(stream: _Stream, ge: GilbertElliott, seq: int) -> float:
        return ge.drop_in_bad if stream.bad_state(ge, seq) else ge.drop_in_good

    @staticmethod
    def _fifo_before(stream: _Stream, seq: int) -> float:
        """Latest delivery among delivered messages with a lower seq seen so far."""
        if seq > stream.last_seq:
            return stream.fifo_max
        earlier = [v.t for m, v in stream.memo.items() if m < seq and v.t is not None]
        return max(earlier, default=-math.inf)

    @staticmethod
    def _remember(stream: _Stream, seq: int, result: Verdict) -> None:
        stream.memo[seq] = result
        if len(stream.memo) > _MEMO:
            stream.memo.popitem(last=False)
        stream.last_seq = max(stream.last_seq, seq)
        if result.t is not None:
            stream.fifo_max = max(stream.fifo_max, result.t)

    def _cut_or_deliver(self, src: str, dst: str, sent_t: float, t: float) -> Verdict:
        if self._cut(src, dst, sent_t, t):
            return Verdict(None, "partition", None)
        return Verdict(t, "delivered", t - sent_t)

    # --- partitions ------------------------------------------------------------------------

    def _group(self, index: int, partition: Partition, name: str) -> int | None:
        key = (index, name)
        if key not in self._groups:
            self._groups[key] = next(
                (
                    g
                    for g, pats in enumerate(partition.groups)
                    if any(fnmatchcase(name, p) for p in pats)
                ),
                None,
            )
        return self._groups[key]

    def _cut(self, src: str, dst: str, t0: float, t1: float) -> bool:
        """Whether src and dst are split by a partition at some time in [t0, t1]."""
        for i, p in enumerate(self.config.partitions):
            if p.start > t1 or (p.end is not None and t0 >= p.end):
                continue
            a, b = self._group(i, p, src), self._group(i, p, dst)
            if a is not None and b is not None and a != b:
                return True
        return False

    def partitioned(self, src: str, dst: str, t: float) -> bool:
        """Whether no message can pass from src to dst at run time t."""
        return self._cut(src, dst, t, t)

    # --- process events ---------------------------------------------------------------------

    def events_between(self, t0: float, t1: float) -> list[ProcessEvent]:
        """Process events due in [t0, t1), by time (half-open: consecutive windows never return
        an event twice)."""
        return [e for e in self._events if t0 <= e.at < t1]

    def describe(self) -> dict[str, Any]:
        """The resolved fault profile for the recording's metadata (convertible back to a
        FaultConfig with `msgspec.convert(d["config"], FaultConfig)`)."""
        config = msgspec.to_builtins(self.config)
        config["seed"] = self.seed
        return {"seed": self.seed, "rng": RNG_NAME, "empty": self.config.empty, "config": config}


# --- statistics --------------------------------------------------------------------------------


@dataclass
class LinkStats:
    """What one receiver did to one (link, kind)."""

    delivered: int = 0
    dropped: int = 0  # all losses: drop + burst + partition
    dropped_random: int = 0  # Bernoulli drop
    dropped_burst: int = 0  # Gilbert-Elliott
    dropped_partition: int = 0
    delayed: int = 0  # delivered with an injected delay > 0
    delay_sum: float = 0.0  # s, over delivered messages
    delay_max: float = 0.0

    def add(self, verdict: Verdict) -> None:
        if verdict.t is None:
            self.dropped += 1
            if verdict.reason == "drop":
                self.dropped_random += 1
            elif verdict.reason == "burst":
                self.dropped_burst += 1
            else:
                self.dropped_partition += 1
            return
        delay = verdict.delay or 0.0
        self.delivered += 1
        self.delayed += int(delay > 0)
        self.delay_sum += delay
        self.delay_max = max(self.delay_max, delay)

    def merge(self, other: LinkStats) -> None:
        for f in fields(self):
            mine, theirs = getattr(self, f.name), getattr(other, f.name)
            setattr(self, f.name, max(mine, theirs) if f.name == "delay_max" else mine + theirs)

    def to_dict(self) -> dict[str, float]:
        out: dict[str, float] = asdict(self)
        total = self.delivered + self.dropped
        out["loss"] = self.dropped / total if total else 0.0
        out["delay_mean"] = self.delay_sum / self.delivered if self.delivered else 0.0
        return out


class FaultStats:
    """Counts per (link, kind) that a receiver updates with each verdict; `to_dict` is what goes
    into the recording and the run summary, `from_dict` + `merge` add up several receivers."""

    def __init__(self) -> None:
        self.links: dict[tuple[str, str, str], LinkStats] = {}

    def record(self, src: str, dst: str, kind: str, verdict: Verdict) -> None:
        key = (src, dst, kind)
        stats = self.links.get(key)
        if stats is None:
            stats = self.links[key] = LinkStats()
        stats.add(verdict)

    def merge(self, other: FaultStats) -> None:
        for key, theirs in other.links.items():
            self.links.setdefault(key, LinkStats()).merge(theirs)

    def total(self) -> LinkStats:
        out = LinkStats()
        for stats in self.links.values():
            out.merge(stats)
        return out

    def to_dict(self) -> dict[str, Any]:
        """{"total": {...}, "links": {"src->dst": {"total": {...}, "kinds": {kind: {...}}}}}."""
        links: dict[str, dict[str, Any]] = {}
        for (src, dst, kind), stats in sorted(self.links.items()):
            entry = links.setdefault(f"{src}->{dst}", {"total": LinkStats(), "kinds": {}})
            entry["total"].merge(stats)
            entry["kinds"][kind] = stats.to_dict()
        for entry in links.values():
            entry["total"] = entry["total"].to_dict()
        return {"total": self.total().to_dict(), "links": links}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FaultStats:
        out = cls()
        names = {f.name for f in fields(LinkStats)}
        for link, entry in data.get("links", {}).items():
            src, dst = split_link_pattern(link)
            for kind, counts in entry["kinds"].items():
                out.links[(src, dst, kind)] = LinkStats(
                    **{k: v for k, v in counts.items() if k in names}
                )
        return out
