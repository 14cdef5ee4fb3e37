"""What a received message means, checked against the run's scenario (after `messages.decode`,
which checks its syntax).

`check(key, msg, ctx)` is a pure function: the reason a message cannot be true in this run
("h: ...", "position: ...", "stamp: ...") or None. `Guard` adds what needs memory, per receiver:
the run clock (the newest stamp it published or accepted), sequence numbers monotonic per sender
session (`Message.session`, random per process start: a restart is a new session whose seq starts
again from 1, a replay is an old seq of a known session), the sim clock's ticks (only from the
world's session, only the next one, a jump only when the tick after it confirms it) and
`finished` events (only from the world's session, agreeing with its ticks). A rejected message is
counted per key and reason by the receiver's `Rejections` and never reaches its inbox; nothing
here raises on any content.

There is no authentication here (an authenticated transport is swarm_runtime.bus's job): a
message that a process of the run could have sent passes.
"""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from swarm_runtime.clock import PHASES, step_ns
from swarm_runtime.config.scenario import Scenario
from swarm_runtime.keys import Keys, agent_process
from swarm_runtime.messages import (
    Ack,
    AgentState,
    AptMsg,
    ClockTick,
    Command,
    Diag,
    Event,
    HullMsg,
    Message,
    ObstacleMsg,
    ObstacleNear,
    Rejections,
    TubeState,
)

POSITION_PAD_M = 50.0  # beyond the scenario's extent (tube, starts, exits) nothing is plausible
SPEED_FACTOR = 4.0  # speeds above this many times v_max (plus 1 m/s) are not plausible
U_TOLERANCE = 1e-3  # relative: a command above a_max by more than this is refused
STAMP_PAST_S = 30.0  # stamps older than this behind the receiver's run clock are refused
STAMP_FUTURE_STEPS = 3  # sim clock: stamps more than this many steps ahead are refused
STAMP_FUTURE_S = 2.0  # wall clock: stamps more than this ahead of the run clock are refused
RUN_END_PAD_S = 60.0  # no stamp beyond the run's duration plus this
# A receiver whose clock has not moved for this long (s, wall) was cut off (frozen, its session
# reconnecting): it takes the next stamps as they come and resyncs its clock from them.
CLOCK_STALE_S = 1.0
RESTART_SEQ = 64  # a new session on a known key starts again near seq 1 (a restart)
SESSIONS_PER_KEY = 64  # sessions remembered per key (the event key has one per process)
MAX_LENGTH_M = 1e4  # sizes, margins, radii, shortfalls


def new_session() -> int:
    """A random non-zero 63-bit session id (0 is "no session": logs written before sessions)."""
    return secrets.randbits(63) or 1


@dataclass(frozen=True)
class Context:
    """What the run's scenario says a message may contain."""

    h: float
    K: int
    a_max: float
    v_max: float
    agents: int
    obstacles: frozenset[int]
    lo: tuple[float, float, float]  # plausible positions (agents, tube, hulls)
    hi: tuple[float, float, float]
    obstacle_pad: float  # how far obstacles may travel beyond that in the run
    duration_ns: int
    clock: str = "sim"
    processes: frozenset[str] = frozenset()

    @property
    def step_ns(self) -> int:
        return step_ns(self.h)

    @classmethod
    def from_scenario(cls, s: Scenario, clock: str = "sim") -> Context:
        g = s.geometry
        pts: list[tuple[float, float]] = [tuple(w) for w in g.waypoints]  # type: ignore[misc]
        pts += [tuple(g.start), tuple(g.end)]  # type: ignore[list-item]
        c, r = g.centre, g.arc_radius
        pts += [(c[0] - r, c[1] - r), (c[0] + r, c[1] + r)]
        pts += [(g.start[0] + g.length, g.start[1] + g.amplitude)]
        pts += [(g.start[0], g.start[1] - g.amplitude)]
        # No point of a segments centreline is farther from its start than its whole length,
        # nor of an S-bend (turned by `heading`) than its length plus its lateral shift.
        reach = sum(seg.arc_length for seg in g.segments)
        if g.kind == "s_bend":
            reach = abs(g.length) + abs(g.amplitude)
        pts += [(g.start[0] - reach, g.start[1] - reach), (g.start[0] + reach, g.start[1] + reach)]
        zs = [g.z_min, g.z_max]
        for a in s.agents:
            for p in (a.start, a.exit):
                if p is not None:
                    pts.append((p[0], p[1]))
                    zs.append(p[2])
        for o in s.obstacles:
            pts += [tuple(p) for p in o.path]  # type: ignore[misc]
        finite = [p for p in pts if all(math.isfinite(v) and abs(v) < 1e12 for v in p)]
        radius = max([g.radius, *g.radii, 0.0])
        pad = POSITION_PAD_M + (radius if math.isfinite(radius) else 0.0)
        xs = [p[0] for p in finite] or [0.0]
        ys = [p[1] for p in finite] or [0.0]
        zs = [z for z in zs if math.isfinite(z)] or [0.0]
        speeds = [math.hypot(*o.velocity) + o.speed for o in s.obstacles]
        duration = s.run.duration if math.isfinite(s.run.duration) else 1e6
        processes = {"world", "tube", "recorder", "launcher"}
        processes |= {agent_process(i) for i in range(s.swarm.agents)}
        processes |= {f"vehicle-{i}" for i in range(s.swarm.agents)}
        return cls(
            h=s.planner.h,
            K=s.planner.K,
            a_max=s.planner.a_max,
            v_max=s.planner.v_max,
            agents=s.swarm.agents,
            obstacles=frozenset(o.id for o in s.obstacles),
            lo=(min(xs) - pad, min(ys) - pad, min(zs) - pad),
            hi=(max(xs) + pad, max(ys) + pad, max(zs) + pad),
            obstacle_pad=max(speeds, default=0.0) * (duration + RUN_END_PAD_S),
            duration_ns=round((duration + RUN_END_PAD_S) * 1e9),
            clock=clock,
            processes=frozenset(processes),
        )


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _point(p: Iterable[float], ctx: Context, pad: float, axes: str) -> str | None:
    """A point of len(axes) finite coordinates within the scenario's extent (+ pad)."""
    p = tuple(p)
    if len(p) != len(axes) or not _finite(*p):
        return f"position: {p!r} is not {len(axes)} finite values"
    for v, lo, hi, axis in zip(p, ctx.lo, ctx.hi, axes, strict=False):
        if not lo - pad <= v <= hi + pad:
            return f"position: {axis} = {v:.6g} outside [{lo - pad:.6g}, {hi + pad:.6g}]"
    return None


def _position(p: Iterable[float], ctx: Context, pad: float = 0.0) -> str | None:
    return _point(p, ctx, pad, "xyz")


def _plane(p: Iterable[float], ctx: Context, pad: float = 0.0) -> str | None:
    return _point(p, ctx, pad, "xy")


def _length(name: str, v: float) -> str | None:
    if not _finite(v) or not 0.0 <= v <= MAX_LENGTH_M:
        return f"{name}: {v!r} not in [0, {MAX_LENGTH_M:g}] m"
    return None


def _first(*problems: str | None) -> str | None:
    return next((p for p in problems if p is not None), None)


def check_state(m: AgentState, ctx: Context) -> str | None:
    limit = SPEED_FACTOR * ctx.v_max + 1.0
    if not _finite(*m.vel) or math.hypot(*m.vel) > limit:
        return f"speed: |v| = {math.hypot(*m.vel) if _finite(*m.vel) else m.vel} > {limit:g}"
    return _position(m.p, ctx)


def check_command(m: Command, ctx: Context) -> str | None:
    limit = ctx.a_max * (1.0 + U_TOLERANCE) + 1e-9
    if len(m.u) != 3 or not _finite(*m.u) or max(abs(u) for u in m.u) > limit:
        return f"u: {m.u!r} beyond a_max {ctx.a_max:g}"
    if not m.stamp_ns <= m.valid_until_ns <= m.stamp_ns + 10 * ctx.step_ns:
        return f"valid_until: {m.valid_until_ns} not within 10 steps after the stamp"
    if m.start_ns is not None and not m.stamp_ns <= m.start_ns <= m.stamp_ns + ctx.step_ns:
        return f"start: {m.start_ns} not within one step after the stamp"
    for u in m.then:
        if len(u) != 3 or not _finite(*u) or max(abs(x) for x in u) > limit:
            return f"then: {u!r} beyond a_max {ctx.a_max:g}"
    return None


def apt_fits(m: AptMsg, h: float, K: int) -> str | None:
    """h and K as configured and K finite points: what a neighbour's planner divides by and
    interpolates (one APT with h = 0 crashed every agent before this check)."""
    if not _finite(m.h) or not math.isclose(m.h, h, rel_tol=1e-9, abs_tol=0.0):
        return f"h: {m.h!r} != planner.h {h!r}"
    if len(m.points) != K:
        return f"K: {len(m.points)} points != planner.K {K}"
    try:  # one array, not a Python loop: this runs for every neighbour at every planner step
        pts = np.array(m.points)
    except (TypeError, ValueError):
        return "nonfinite: points"
    if pts.shape != (K, 3) or pts.dtype.kind not in "fi" or not np.isfinite(pts).all():
        return "nonfinite: points"
    return None


def check_apt(m: AptMsg, ctx: Context) -> str | None:
    """`apt_fits`, points in the scenario's extent, bounded margins and shortfalls."""
    if (problem := apt_fits(m, ctx.h, ctx.K)) is not None:
        return problem
    problem = _first(*(_position(p, ctx) for p in m.points))
    if problem is not None:
        return problem
    if (p := _length("margin", m.margin)) is not None:
        return p
    for j, s in m.shortfalls.items():
        if not 0 <= j < ctx.agents or j == m.agent_id:
            return f"shortfalls: neighbour {j} is not another agent of the run"
        if len(s) != ctx.K:
            return f"shape: shortfalls for {j} have {len(s)} values, not K = {ctx.K}"
        if (p := _first(*(_length("shortfalls", v) for v in s))) is not None:
            return p
    if m.t0_ns != m.stamp_ns:
        return f"stamp: t0_ns {m.t0_ns} != stamp_ns {m.stamp_ns}"
    return None


def check_hull(m: HullMsg, ctx: Context) -> str | None:
    for a, b in zip(m.normals, m.offsets, strict=True):
        if not _finite(*a, b) or abs(b) > 1e6 or math.hypot(*a) > 1e6:
            return f"hull: face {a!r}, {b!r} not finite and bounded"
    if not _finite(m.z_min, m.z_max) or m.z_min > m.z_max:
        return f"hull: z band [{m.z_min!r}, {m.z_max!r}]"
    if m.z_min < ctx.lo[2] or m.z_max > ctx.hi[2]:
        return f"hull: z band [{m.z_min:.6g}, {m.z_max:.6g}] outside the scenario's"
    # a region drifting faster than an agent can fly, or for longer than a plan, is no tube's
    if math.hypot(*m.drift) > ctx.v_max or m.drift_for > ctx.K * ctx.h:
        return f"hull: drift {m.drift!r} for {m.drift_for!r} s beyond v_max or the horizon"
    if m.wall_speed > ctx.v_max or m.valid_for > ctx.K * ctx.h:
        return f"hull: walls at {m.wall_speed!r} m/s after {m.valid_for!r} s, beyond v_max or K h"
    return _first(
        _position(m.subgoal, ctx),
        None if m.exit_slot is None else _position(m.exit_slot, ctx),
        *(_plane(v, ctx) for v in m.vertices),
        *(_near_obstacle(o, m, ctx) for o in m.obstacles),
    )


def _near_obstacle(o: ObstacleNear, m: HullMsg, ctx: Context) -> str | None:
    """An obstacle path in a hull: the run's obstacle, at the planner's step, from about the
    hull's time, where the run's obstacles can be."""
    if o.obstacle_id not in ctx.obstacles:
        return f"hull: obstacle {o.obstacle_id} is not the run's"
    if not math.isclose(o.h, ctx.h, rel_tol=1e-9) or abs(o.t0_ns - m.stamp_ns) > ctx.step_ns:
        return f"hull: obstacle {o.obstacle_id} path at h {o.h!r} from {o.t0_ns} ns"
    return _first(
        _length("obstacle radius", o.radius),
        *(_plane(c, ctx, pad=ctx.obstacle_pad) for c in o.centres),
    )


def check_tube(m: TubeState, ctx: Context) -> str | None:
    if not _finite(m.z_min, m.z_max) or m.z_min > m.z_max:
        return f"tube: z band [{m.z_min!r}, {m.z_max!r}]"
    return _first(
        _length("r_safe", m.r_safe),
        *(_plane(p, ctx) for p in m.centreline),
        *(_length("radius", r) for r in m.radii),
        *(_length("blocked", v) for iv in m.blocked for v in iv),
    )


def check_obstacle(m: ObstacleMsg, ctx: Context) -> str | None:
    if m.obstacle_id not in ctx.obstacles:
        return f"id: obstacle {m.obstacle_id} is not the run's"
    return _first(
        *(_length("size", v) for v in m.size),
        _length("height", m.height),
        None if _finite(m.heading, *m.velocity) else "nonfinite: heading or velocity",
        _plane(m.position, ctx, pad=ctx.obstacle_pad),
    )


def check_tick(m: ClockTick, ctx: Context) -> str | None:
    if m.t_ns != m.stamp_ns:
        return f"tick: t_ns {m.t_ns} != stamp_ns {m.stamp_ns}"
    if m.phase == "wall":
        return None
    if m.phase not in PHASES:
        return f"tick: unknown phase {m.phase!r}"
    if m.t_ns != m.tick * ctx.step_ns:
        return f"tick: t_ns {m.t_ns} is not tick {m.tick} x h"
    return None


def check(key: str, msg: Message, ctx: Context, keys: Keys | None = None) -> str | None:
    """Why `msg` received on `key` cannot be true in this run, or None. Never raises."""
    try:
        return _check(key, msg, ctx, keys)
    except Exception as exc:  # a check that fails on odd content rejects, never crashes
        return f"invalid: {exc!r}"[:200]


def _check(key: str, msg: Message, ctx: Context, keys: Keys | None) -> str | None:
    if msg.stamp_ns > ctx.duration_ns:
        return f"stamp: {msg.stamp_ns} ns after the run's end"
    parsed = None
    if keys is not None:
        try:
            parsed = keys.parse(key)
        except ValueError:
            return f"key: {key!r} is not a key of this run"
    agent_id = getattr(msg, "agent_id", None)
    if agent_id is not None:
        if not 0 <= agent_id < ctx.agents:
            return f"id: agent {agent_id} is not in the swarm"
        if parsed is not None and parsed.id != agent_id:
            return f"id: agent {agent_id} on the key of agent {parsed.id}"
    if isinstance(msg, AgentState):
        return check_state(msg, ctx)
    if isinstance(msg, Command):
        return check_command(msg, ctx)
    if isinstance(msg, AptMsg):
        return check_apt(msg, ctx)
    if isinstance(msg, HullMsg):
        return check_hull(msg, ctx)
    if isinstance(msg, TubeState):
        return check_tube(msg, ctx)
    if isinstance(msg, ObstacleMsg):
        if parsed is not None and parsed.id != msg.obstacle_id:
            return f"id: obstacle {msg.obstacle_id} on the key of obstacle {parsed.id}"
        return check_obstacle(msg, ctx)
    if isinstance(msg, ClockTick):
        return check_tick(msg, ctx)
    if isinstance(msg, Ack):
        if ctx.processes and msg.process not in ctx.processes:
            return f"source: {msg.process!r} is not a process of the run"
        if parsed is not None and parsed.id != msg.process:
            return f"source: ack of {msg.process!r} on the key of {parsed.id!r}"
        return None
    if isinstance(msg, Event):
        if ctx.processes and msg.source not in ctx.processes:
            return f"source: {msg.source!r} is not a process of the run"
        if msg.kind in ("finished", "arrived", "latency") and msg.source != "world":
            return f"source: {msg.kind!r} from {msg.source!r}, only the world sends it"
        return None
    if isinstance(msg, Diag):
        return None
    return None


@dataclass
class _Ticks:
    """The world's ticks as one receiver accepts them: (tick, phase) strictly in order."""

    last: int | None = None  # 2 tick + phase index of the last accepted tick
    jump: int | None = None  # an out-of-order candidate, accepted when the next one confirms it

    def admit(self, m: ClockTick) -> str | None:
        idx = m.tick if m.phase == "wall" else 2 * m.tick + PHASES.index(m.phase)
        if self.last is None or idx == self.last + 1:
            self.last, self.jump = idx, None
            return None
        if self.jump is not None and idx == self.jump + 1:
            # Two consecutive ticks after a gap (this receiver was cut off, e.g. frozen): resync.
            self.last, self.jump = idx, None
            return None
        if idx > self.last:
            self.jump = idx
            return f"tick: {m.tick} {m.phase} is not the next one after {self.last}"
        return f"tick: {m.tick} {m.phase} is not after the last one ({self.last})"


@dataclass
class Guard:
    """One receiver's semantic checks with memory (see the module doc). `admit(key, msg)` is
    None for a message to file, else the reason to count; `advance(t_ns)` moves the receiver's
    run clock (Node.put calls it with every stamp it publishes)."""

    ctx: Context
    keys: Keys | None = None
    legacy: bool = False  # accept session 0 (logs recorded before sessions) without seq checks
    now_ns: int | None = None
    world_session: int | None = None
    monotonic: Callable[[], float] = time.monotonic
    _seqs: dict[str, dict[int, int]] = field(default_factory=dict)
    _ticks: _Ticks = field(default_factory=_Ticks)
    _advanced_at: float = 0.0

    @classmethod
    def for_scenario(
        cls, s: Scenario, clock: str = "sim", keys: Keys | None = None, legacy: bool = False
    ) -> Guard:
        return cls(Context.from_scenario(s, clock), keys, legacy)

    def advance(self, t_ns: int) -> None:
        if self.now_ns is None or t_ns > self.now_ns:
            self.now_ns = t_ns
            self._advanced_at = self.monotonic()

    def admit(self, key: str, msg: Message) -> str | None:
        try:
            return self._admit(key, msg)
        except Exception as exc:  # never raise on content
            return f"invalid: {exc!r}"[:200]

    def _admit(self, key: str, msg: Message) -> str | None:
        if (problem := check(key, msg, self.ctx, self.keys)) is not None:
            return problem
        tick = isinstance(msg, ClockTick)
        if not tick and (problem := self._stamp(msg)) is not None:
            return problem  # ticks: their own order below (a receiver cut off must resync)
        truth = isinstance(msg, AgentState) and key.endswith("/truth")
        # What only the world sends (it is never restarted: its death ends the run), and the
        # agents' measured states under the sim clock (with MAVLink vehicles agents send them).
        world_only = tick or truth or isinstance(msg, ObstacleMsg)
        world_only |= isinstance(msg, AgentState) and self.ctx.clock == "sim"
        world_clock = tick or isinstance(msg, AgentState)
        world = self.world_session
        if (tick or truth or isinstance(msg, ObstacleMsg)) and world is None and msg.session:
            world = msg.session  # the first of the world's streams heard (and accepted)
        legacy = self.legacy and not msg.session
        if world_only and world is not None and msg.session != world and not legacy:
            return "session: another session than the world's on the world's key"
        if tick and world is None and not legacy:
            return "session: a tick without a session"
        if (problem := self._seq(key, msg)) is not None:
            return problem
        finished = isinstance(msg, Event) and msg.kind == "finished"
        if finished and (problem := self._finished(msg)) is not None:  # type: ignore[arg-type]
            return problem
        if tick and (problem := self._ticks.admit(msg)) is not None:  # type: ignore[arg-type]
            return problem
        self._commit(key, msg)  # only what is accepted moves the receiver's state
        self.world_session = world
        if world_clock and msg.session == self.world_session:
            self.advance(msg.stamp_ns)
        return None

    def _stamp(self, msg: Message) -> str | None:
        now = self.now_ns
        if now is None:
            return None  # no run clock yet (a late joiner): the run's end bounds it (check)
        idle = self.monotonic() - self._advanced_at
        if self.ctx.clock == "sim":
            ahead = STAMP_FUTURE_STEPS * self.ctx.step_ns
        else:  # the run clock moves in real time
            ahead = round((STAMP_FUTURE_S + max(idle, 0.0)) * 1e9)
        if msg.stamp_ns > now + ahead and idle <= CLOCK_STALE_S:
            return f"stamp: {msg.stamp_ns} ns is ahead of the run clock {now} ns"
        if msg.stamp_ns < now - round(STAMP_PAST_S * 1e9):
            return f"stamp: {msg.stamp_ns} ns is far behind the run clock {now} ns"
        return None

    def _seq(self, key: str, msg: Message) -> str | None:
        if msg.session == 0:
            return None if self.legacy else "session: none (0)"
        sessions = self._seqs.get(key, {})
        last = sessions.get(msg.session)
        if last is not None:
            if msg.seq <= last:
                return f"seq: {msg.seq} replayed (session's last {last})"
        elif sessions and msg.seq > RESTART_SEQ and not key.endswith("/event"):
            # A key's sender restarted: its new session starts from seq 1; a stranger's high seq
            # would mask the real stream in every inbox.
            return f"session: a new session starting at seq {msg.seq}"
        return None

    def _commit(self, key: str, msg: Message) -> None:
        if msg.session == 0:
            return
        sessions = self._seqs.setdefault(key, {})
        sessions.pop(msg.session, None)  # the most recently heard last: evicted last
        sessions[msg.session] = msg.seq
        if len(sessions) > SESSIONS_PER_KEY:
            sessions.pop(next(iter(sessions)))

    def _finished(self, ev: Event) -> str | None:
        """`finished` only from the world's session, at the run time its ticks have reached."""
        legacy = self.legacy and not ev.session
        if not legacy and (self.world_session is None or ev.session != self.world_session):
            return "source: finished from another session than the world's"
        t = ev.detail.get("t")
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
            return "finished: no run time"
        now = (self.now_ns or 0) * 1e-9
        if abs(t - now) > 2 * self.ctx.h + 1e-6:
            return f"finished: t = {t:.6g} s but the world's clock is at {now:.6g} s"
        return None


def count(rejections: Rejections, key: str, reason: str) -> None:
    """Count a semantic rejection like a malformed payload (per key, per reason)."""
    kind, _, detail = reason.partition(":")
    rejections._count(key, kind.strip() or "invalid", detail.strip())
