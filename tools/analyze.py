"""Metrics of a run from its messages alone: live during a launch, or offline from its log.

`RunAnalyzer` takes (key, payload) pairs in any order, as the recorder and the launcher see them,
and computes the same `Metrics` as the one-process simulation: true separation and tube clearance
per tick (each tick's truth against the tube state in force at that tick), planned separation
from the APTs' first points, solve figures from the diagnostics, arrivals from the world's events.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from swarm_runtime.clock import PHASES as LOCKSTEP_PHASES
from swarm_runtime.config.scenario import Scenario
from swarm_runtime.keys import Keys
from swarm_runtime.messages import (
    KIND_TYPES,
    AgentState,
    AptMsg,
    ClockTick,
    Diag,
    Event,
    HullMsg,
    ObstacleMsg,
    Rejections,
    TubeState,
    apt_points,
)
from swarm_runtime.metrics import Metrics, MetricsAccumulator, obstacle_distances, truth_clearance
from swarm_runtime.validate import Guard, count
from tube_service.runner import obstacle_from_msg, tube_from_msg
from tube_service.tube import Tube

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

    def feed(self, key: str, data: bytes) -> None:
        try:
            kind = self.keys.parse(key).kind
        except ValueError:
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
            clearances = {i: truth_clearance(tube, x[:3]) for i, x in truth.items()} if tube else {}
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
        for i, h in sorted(self.hulls.items()):
            acc.record_hull(i, h.blocked, h.is_final, np.asarray(h.subgoal), h.waiting)
        t_end = (
            float(self.finished.detail["t"])
            if self.finished is not None
            else max(self.truth, default=0) * 1e-9
        )
        return acc.finish(self.arrivals, t_end)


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
