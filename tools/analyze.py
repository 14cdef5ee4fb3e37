"""Metrics of a run from its messages alone: live during a launch, or offline from its log.

`RunAnalyzer` takes (key, payload) pairs in any order, as the recorder and the launcher see them,
and computes the same `Metrics` as the one-process simulation: true separation and tube clearance
per tick (each tick's truth against the tube state in force at that tick), planned separation
from the APTs' first points, solve figures from the diagnostics, arrivals from the world's events.

`analyze_log` is `swarm analyze`: a log's metrics by the same `RunAnalyzer` that `swarm launch`
feeds live (so both print the same figures), plus per-key loss and latency (`LinkTracker`):

- loss: every message carries its sender's per-key `seq` (1, 2, ...) and session, so the
  recorded count against each sender's seq range says how many the recorder never got (a
  restarted sender is a new session; old logs' events, all on one key, are numbered per source);
- latency: under the sim clock a log's time is run time (log_time = anchor + stamp), and there
  is no one-way latency to report (run time advances as fast as the lockstep allows); for older
  logs, whose log_time was receive time, what is reported per key kind is the receive-time spread
  of one tick: how long after the first message of a kind stamped t the last one arrived.
  Under the wall clock run time starts at 0 when the world
  starts, so log_time - stamp is latency plus one constant offset; the offset is estimated as the
  smallest (log_time - stamp) over all messages and latency is reported above it (a lower bound
  on the true one-way delay distribution, exact in its spread).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from swarm_runtime.clock import PHASES as LOCKSTEP_PHASES
from swarm_runtime.config.scenario import Scenario
from swarm_runtime.convert import apt_points
from swarm_runtime.keys import Keys
from swarm_runtime.messages import (
    AgentState,
    AptMsg,
    ClockTick,
    Diag,
    Event,
    HullMsg,
    ObstacleMsg,
    Rejections,
    TubeState,
)
from swarm_runtime.metrics import Metrics, MetricsAccumulator, obstacle_distances, truth_clearances
from swarm_runtime.nodes import KIND_TYPES
from tube_service.runner import obstacle_from_msg, tube_from_msg
from tube_service.tube import Tube

if TYPE_CHECKING:  # the log reader's imports (mcap) only where a log is read; the live checks
    from swarm_runtime.validate import Guard  # only where a live feed is analysed
    from tools.logs import LogReader

ANALYSED = frozenset({"truth", "apt", "diag", "tube_state", "obstacle", "event", "hull"})


@dataclass
class RunAnalyzer:
    scenario: Scenario  # explicit, as the run used it
    keys: Keys
    rejections: Rejections = field(default_factory=Rejections)
    # Semantic checks of a live feed (swarm_runtime.validate): what it refuses is counted in
    # `rejections` and does not enter the metrics. None: decoding checks only (a log).
    guard: Guard | None = None
    # a sim-clock run: the lockstep's ticks were on the bus (the wall clock's are phase "wall")
    lockstep: bool = False
    truth: dict[int, dict[int, np.ndarray]] = field(default_factory=lambda: defaultdict(dict))
    first_points: dict[int, dict[int, np.ndarray]] = field(
        default_factory=lambda: defaultdict(dict)
    )
    # agent -> its APTs as (t0_ns, h, points): planned separation across planning times
    apts: dict[int, list[tuple[int, float, np.ndarray]]] = field(
        default_factory=lambda: defaultdict(list)
    )
    diags: list[Diag] = field(default_factory=list)
    tubes: list[TubeState] = field(default_factory=list)
    obstacles: dict[int, dict[int, ObstacleMsg]] = field(default_factory=lambda: defaultdict(dict))
    arrivals: dict[int, float] = field(default_factory=dict)
    hulls: dict[int, HullMsg] = field(default_factory=dict)  # agent -> its newest hull
    finished: Event | None = None
    latency: dict[str, str | int | float | bool] | None = None  # wall clock: state -> command
    messages: int = 0
    _kinds: dict[str, str | None] = field(default_factory=dict)  # key -> its kind, parsed once

    @property
    def deadlines_missed(self) -> int:
        """Planning deadlines missed, all agents (each agent's diag counts cumulatively)."""
        last: dict[int, int] = {}
        for d in self.diags:
            last[d.agent_id] = max(last.get(d.agent_id, 0), d.deadlines_missed)
        return sum(last.values())

    @property
    def budget(self) -> dict[str, float | int] | None:
        """Wall clock: how the agents kept to their compute budget (agents.lead), from their
        diagnostics: the largest command lead, the steps whose response exceeded their lead, the
        measured response (p50 / p99, ms) and the lowest speed limit (share of v_max). None
        when no agent led (the sim clock)."""
        led = [d for d in self.diags if d.lead_ms > 0 or d.speed_share < 1.0]
        if not led:
            return None
        late: dict[int, int] = {}
        for d in self.diags:
            late[d.agent_id] = max(late.get(d.agent_id, 0), d.late_steps)
        responses = np.array([d.response_ms for d in self.diags if d.response_ms > 0] or [0.0])
        return {
            "max_lead_ms": float(max(d.lead_ms for d in led)),
            "late_steps": sum(late.values()),
            "steps": len(self.diags),
            "response_p50_ms": float(np.percentile(responses, 50)),
            "response_p99_ms": float(np.percentile(responses, 99)),
            "min_speed_share": float(min(d.speed_share for d in self.diags)),
        }

    def _kind(self, key: str) -> str | None:
        if key not in self._kinds:
            try:
                self._kinds[key] = self.keys.parse(key).kind
            except ValueError:
                self._kinds[key] = None
        return self._kinds[key]

    def feed(self, key: str, data: bytes) -> None:
        kind = self._kind(key)
        if kind is None:
            return
        if kind == "clock" and not self.lockstep:  # a sim-clock run: its lockstep's ticks
            tick = self.rejections.decode(key, ClockTick, data)
            self.lockstep = tick is not None and tick.phase in LOCKSTEP_PHASES
        if kind not in ANALYSED:
            return
        cls = KIND_TYPES[kind]
        msg = self.rejections.decode(key, cls, data)
        if msg is None:
            return
        if self.guard is not None and (reason := self.guard.admit(key, msg)) is not None:
            from swarm_runtime.validate import count

            count(self.rejections, key, reason)
            return
        self.messages += 1
        if isinstance(msg, AgentState):
            self.truth[msg.stamp_ns][msg.agent_id] = np.array([*msg.p, *msg.vel])
        elif isinstance(msg, AptMsg) and msg.points:
            self.first_points[msg.t0_ns][msg.agent_id] = np.asarray(msg.points[0])
            self.apts[msg.agent_id].append((msg.t0_ns, msg.h, apt_points(msg)))
        elif isinstance(msg, Diag):
            self.diags.append(msg)
        elif isinstance(msg, HullMsg):
            newest = self.hulls.get(msg.agent_id)
            if newest is None or (msg.stamp_ns, msg.seq) >= (newest.stamp_ns, newest.seq):
                self.hulls[msg.agent_id] = msg
        elif isinstance(msg, TubeState):
            self.tubes.append(msg)
        elif isinstance(msg, ObstacleMsg):
            self.obstacles[msg.stamp_ns][msg.obstacle_id] = msg
        elif isinstance(msg, Event) and key == self.keys.event():
            # Only the world's key carries the run's events; another process's own events key
            # (event/<name>) is not the world's, whatever source its payload claims.
            self._event(msg)

    def _event(self, ev: Event) -> None:
        if ev.source != "world":
            return
        if ev.kind == "arrived":
            self.arrivals[int(ev.detail["agent"])] = float(ev.detail["t"])
        elif ev.kind == "finished":
            self.finished = ev
        elif ev.kind == "latency":
            self.latency = dict(ev.detail)

    def finish(self) -> Metrics:
        s, cfg = self.scenario, self.scenario.planner
        acc = MetricsAccumulator(
            scenario=s.name,
            seed=s.run.seed,
            activation=cfg.activation,
            agent_ids=list(range(s.swarm.agents)),
            r_min=cfg.r_min,
            r_safe=cfg.r_safe,
            theta_z=cfg.theta_z,
            synchronous=s.faults.empty and self.lockstep,
        )
        tubes = sorted(self.tubes, key=lambda m: (m.stamp_ns, m.seq))
        tube_at = _TubeTimeline(tubes)
        for t_ns in sorted(self.truth):
            truth = self.truth[t_ns]
            tube = tube_at(t_ns)
            clearances = _clearances(tube, truth) if tube else {}
            t = t_ns * 1e-9
            seen = [
                obstacle_from_msg(m, t) for _, m in sorted(self.obstacles.get(t_ns, {}).items())
            ]
            acc.record_truth(
                truth, clearances, obstacle_distances=obstacle_distances(seen, truth, t)
            )
        announced: dict[int, set[int]] = defaultdict(set)
        for d in self.diags:
            if d.rung == 0:  # the plan's time: its measurement's stamp plus the lead
                announced[d.stamp_ns + round(d.lead_ms * 1e6)].add(d.agent_id)
        for t0 in sorted(self.first_points):
            acc.record_plans(self.first_points[t0], t0 * 1e-9, announced.get(t0, ()))
        for a, items in self.apts.items():
            for t0, h, points in items:
                acc.record_apt(a, t0, h, points, announced=a in announced.get(t0, ()))
        for d in sorted(self.diags, key=lambda d: (d.stamp_ns, d.agent_id)):
            acc.record_solve(d.total_ms, d.solve_ms, d.rung, d.live_rows)
            acc.record_deadlock(d.agent_id, d.stamp_ns * 1e-9, d.deadlock)
        for i, h in sorted(self.hulls.items()):
            acc.record_hull(i, h.blocked, h.is_final, np.asarray(h.subgoal), h.waiting)
        t_end = (
            float(self.finished.detail["t"])
            if self.finished is not None
            else max(self.truth, default=0) * 1e-9
        )
        return acc.finish(self.arrivals, t_end)


def _clearances(tube: Tube, truth: dict[int, np.ndarray]) -> dict[int, float]:
    """Each agent's truth clearance (metrics.truth_clearance), all agents in one call."""
    ids = list(truth)
    values = truth_clearances(tube, np.array([truth[i][:3] for i in ids]))
    return dict(zip(ids, values.tolist(), strict=True))


class _TubeTimeline:
    """The tube in force at a time: the newest tube state stamped at or before it."""

    def __init__(self, states: list[TubeState]) -> None:
        self.stamps = [m.stamp_ns for m in states]
        self.states = states
        self._built: dict[int, Tube] = {}

    def __call__(self, t_ns: int) -> Tube | None:
        idx = int(np.searchsorted(self.stamps, t_ns, side="right")) - 1
        if idx < 0:
            return None
        if idx not in self._built:
            self._built[idx] = tube_from_msg(self.states[idx])
        return self._built[idx]


# -- a log: metrics, loss and latency ----------------------------------------------------------


class _Head(msgspec.Struct):
    """The fields every message has that loss and latency need; the rest is skipped. An event
    also names its source: logs where every process put its events on one key number them per
    source."""

    stamp_ns: int = 0
    seq: int = 0
    session: int = 0
    source: str = ""


_HEAD = msgspec.json.Decoder(_Head)


@dataclass
class _KeyTrack:
    kind: str
    count: int = 0
    # per sender (session, event source): its seqs. Each sender numbers its own messages from 1,
    # so a restarted process (a new session) or a second source on one key is no duplicate.
    seqs: dict[tuple[int, str], set[int]] = field(default_factory=dict)
    delays_ns: list[int] = field(default_factory=list)  # log_time - stamp (offset removed later)

    def add(self, sender: tuple[int, str], seq: int) -> None:
        self.count += 1
        self.seqs.setdefault(sender, set()).add(seq)

    @property
    def unique(self) -> int:
        return sum(len(v) for v in self.seqs.values())

    @property
    def expected(self) -> int:
        """Seqs each sender's range [first, last] holds, summed over the senders."""
        return sum(max(v) - min(v) + 1 for v in self.seqs.values())


@dataclass(frozen=True)
class KeyStats:
    """Loss and latency of one key (one sender -> the recorder)."""

    key: str
    kind: str
    count: int
    seq_first: int  # over all senders
    seq_last: int
    senders: int  # sessions (and event sources) that put on the key
    expected: int  # seqs in each sender's [first, last], summed
    missing: int  # of those, never recorded
    duplicates: int
    latency_p50_ms: float | None
    latency_p99_ms: float | None
    latency_max_ms: float | None


@dataclass(frozen=True)
class LogAnalysis:
    metrics: Metrics
    clock: str
    latency_kind: str  # what the latency figures mean under this clock
    offset_ns: int | None  # the estimated log_time - run time offset (wall clock)
    links: list[KeyStats]
    kinds: dict[str, dict[str, float | int | None]]  # per key kind: totals and latency
    apt_loss: dict[int, dict[str, int]]  # per sending agent: recorded, expected, missing
    truncated: bool
    extras: dict[str, Any] = field(default_factory=dict)  # what launch adds to Metrics
    finished: bool = True  # the world's "finished" event is in the log

    @property
    def incomplete(self) -> bool:
        """The log ends before the run did (truncated, no "finished" event) and shows no safety
        failure so far: the metrics are the run's up to where the log ends, and not arriving is
        no verdict then."""
        safety = {"agent collisions", "obstacle collisions", "tube violations"}
        return self.truncated and not self.finished and safety.isdisjoint(self.metrics.failed)

    @property
    def verdict(self) -> str:
        if self.incomplete:
            return "incomplete"
        return "success" if self.metrics.success else "failed"

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = msgspec.to_builtins(self.metrics)
        out.update(msgspec.to_builtins(self.extras))
        out["links"] = {
            "clock": self.clock,
            "latency": self.latency_kind,
            "offset_ns": self.offset_ns,
            "per_kind": self.kinds,
            "per_key": [msgspec.to_builtins(_as_dict(s)) for s in self.links],
            "apt_loss": {str(i): v for i, v in sorted(self.apt_loss.items())},
        }
        out["truncated"] = self.truncated
        out["verdict"] = self.verdict
        return out


def _as_dict(s: KeyStats) -> dict[str, Any]:
    return {name: getattr(s, name) for name in KeyStats.__dataclass_fields__}


def _above(delays_ns: list[int], offset: int | None) -> np.ndarray:
    """Delays minus the offset, in integers first: epoch nanoseconds (~1.7e18) do not fit a
    float64 to the nanosecond, their difference does."""
    return (np.asarray(delays_ns, dtype=np.int64) - (offset or 0)).astype(float)


def _ms(values: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(values, q)) * 1e-6, 6) if values.size else None


class LinkTracker:
    """Collects, per key, the seqs recorded and the receive times against the stamps."""

    def __init__(self, keys: Keys, clock: str, receive_times: bool = True) -> None:
        self.keys = keys
        self.clock = clock
        # False: log_time is anchored run time (a sim-clock log of format 2), no receive times
        self.receive_times = receive_times
        self.tracks: dict[str, _KeyTrack] = {}
        # sim clock: (kind, stamp) -> [first, last] receive time of that tick's messages
        self._ticks: dict[tuple[str, int], list[int]] = {}

    def add(self, key: str, data: bytes, log_time_ns: int) -> None:
        track = self.tracks.get(key)
        if track is None:
            try:
                kind = self.keys.parse(key).kind
            except ValueError:
                return  # the scene channel, foreign keys
            track = _KeyTrack(kind)
        try:
            head = _HEAD.decode(data)
        except msgspec.DecodeError:
            return  # not a message (the RunAnalyzer counts it as rejected)
        self.tracks.setdefault(key, track)
        track.add((head.session, head.source), head.seq)
        if self.clock == "wall":
            track.delays_ns.append(log_time_ns - head.stamp_ns)
        elif self.receive_times:
            span = self._ticks.get((track.kind, head.stamp_ns))
            if span is None:
                self._ticks[(track.kind, head.stamp_ns)] = [log_time_ns, log_time_ns]
            else:
                span[0] = min(span[0], log_time_ns)
                span[1] = max(span[1], log_time_ns)

    def result(self) -> tuple[str, int | None, list[KeyStats], dict[str, dict[str, Any]]]:
        offset = None
        if self.clock == "wall":
            lows = [min(t.delays_ns) for t in self.tracks.values() if t.delays_ns]
            offset = min(lows) if lows else None
        links = [self._link(k, t, offset) for k, t in sorted(self.tracks.items())]
        return self._latency_kind(), offset, links, self._kinds(links, offset)

    def _latency_kind(self) -> str:
        if self.clock == "wall":
            return "log_time - stamp above the smallest such offset of the log"
        if not self.receive_times:
            return "none: under the sim clock the log's time is run time (no receive times)"
        return "receive-time spread of one tick per key kind (sim clock: no one-way latency)"

    def _link(self, key: str, t: _KeyTrack, offset: int | None) -> KeyStats:
        every = set().union(*t.seqs.values()) if t.seqs else set()
        first, last = (min(every), max(every)) if every else (0, 0)
        delays = _above(t.delays_ns, offset)
        return KeyStats(
            key=key,
            kind=t.kind,
            count=t.count,
            seq_first=first,
            seq_last=last,
            senders=len(t.seqs),
            expected=t.expected,
            missing=t.expected - t.unique,
            duplicates=t.count - t.unique,
            latency_p50_ms=_ms(delays, 50),
            latency_p99_ms=_ms(delays, 99),
            latency_max_ms=_ms(delays, 100),
        )

    def _kinds(self, links: list[KeyStats], offset: int | None) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        by_kind: dict[str, list[KeyStats]] = defaultdict(list)
        for s in links:
            by_kind[s.kind].append(s)
        for kind, group in sorted(by_kind.items()):
            if self.clock == "wall":
                values = _above([d for s in group for d in self.tracks[s.key].delays_ns], offset)
            else:
                values = np.asarray(
                    [b - a for (k, _), (a, b) in self._ticks.items() if k == kind], dtype=float
                )
            out[kind] = {
                "keys": len(group),
                "count": sum(s.count for s in group),
                "missing": sum(s.missing for s in group),
                "p50_ms": _ms(values, 50),
                "p99_ms": _ms(values, 99),
                "max_ms": _ms(values, 100),
            }
        return out


def _apt_loss(links: Iterable[KeyStats], keys: Keys) -> dict[int, dict[str, int]]:
    out = {}
    for s in links:
        if s.kind == "apt":
            agent = keys.parse(s.key).id
            out[int(agent)] = {"recorded": s.count, "expected": s.expected, "missing": s.missing}
    return out


def analyze_log(reader: LogReader) -> LogAnalysis:
    """Metrics, loss and latency of a log (one pass over its messages)."""
    from tools.run_context import run_context  # the log's own modules: imported for logs only

    ctx = run_context(reader)
    analyzer = RunAnalyzer(ctx.scenario, ctx.keys)
    tracker = LinkTracker(ctx.keys, ctx.clock, receive_times=ctx.anchor_ns is None)
    for m in reader.messages():
        analyzer.feed(m.key, m.data)
        tracker.add(m.key, m.data, m.log_time_ns)
    latency_kind, offset, links, kinds = tracker.result()
    return LogAnalysis(
        metrics=analyzer.finish(),
        clock=ctx.clock,
        latency_kind=latency_kind,
        offset_ns=offset,
        links=links,
        kinds=kinds,
        apt_loss=_apt_loss(links, ctx.keys),
        truncated=reader.truncated,
        extras=summary_extras(analyzer),
        finished=analyzer.finished is not None,
    )


def summary_extras(analyzer: Any) -> dict[str, Any]:
    """The run figures `swarm launch --json` prints beside the Metrics, taken from the same
    analyzer (the wall-clock state -> command latency event, missed planning deadlines), so the
    two summaries stay comparable key by key."""
    out: dict[str, Any] = {}
    if hasattr(analyzer, "latency"):
        out["state_to_cmd"] = analyzer.latency
    if hasattr(analyzer, "deadlines_missed"):
        out["deadlines_missed"] = analyzer.deadlines_missed
    if hasattr(analyzer, "budget"):
        out["budget"] = analyzer.budget
    return out
