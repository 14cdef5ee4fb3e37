"""The world process: plants, motion-capture noise, obstacles and, under the sim clock, the clock.

    python -m swarm_runtime.world_node --run RUN --connect tcp/127.0.0.1:PORT --scenario FILE

The scenario must be explicit (every agent's start and exit given), as the launcher writes it.
Under `--clock sim` the world is the lockstep master (swarm_runtime.clock); under `--clock wall`
it integrates in real time at `--rate` Hz and agents plan on their own timers.

With `--vehicles external` (wall clock only) the agents fly their own MAVLink vehicles and
publish their own measured state: the world has no plants then. It is the run clock (a
ClockTick of phase "wall" every loop, which agents and their state stamps follow), republishes
each agent's newest state as its truth on the world's time grid (the analyzer pairs agents by
stamp), moves the obstacles, detects arrivals from those states and ends the run.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from swarm_runtime.bus import LivelinessWatch
from swarm_runtime.clock import Barrier, tick_ns, tick_s
from swarm_runtime.config.scenario import Scenario
from swarm_runtime.convert import state_arrays
from swarm_runtime.delivery import restarts_due
from swarm_runtime.keys import Keys, agent_process
from swarm_runtime.messages import Ack, AgentState, ClockTick, Command, HullMsg, Message
from swarm_runtime.node import (
    EXIT_BAD_INPUT,
    Node,
    NodeArgs,
    NodeError,
    base_parser,
    declare_alive,
    merged,
    parse_node_args,
    run_node,
)
from swarm_runtime.obstacles import Obstacle
from swarm_runtime.world import (
    WorldSnapshot,
    obstacles_from_scenario,
    set_exit,
    world_from_scenario,
)
from swarm_runtime.world_shell import WorldShell, subscribe_inputs

NAME = "world"
START_TIMEOUT_S = 60.0
STEP_TIMEOUT_S = 30.0  # a live member silent this long in one phase is a runtime fault


def finish(node: Node, t_ns: int, snap: WorldSnapshot, agents: int) -> int:
    """Say the run is over, then stay on the bus until the launcher stops us (SIGTERM), so that
    the launcher never mistakes our exit for a crash and late subscribers still see the end."""
    node.event(t_ns, "finished", t=snap.t, arrived=len(snap.arrived), agents=agents)
    while True:
        node.pump(timeout=0.1)


def run_sim(node: Node, args: NodeArgs, shell: WorldShell) -> int:
    """The lockstep master loop (see swarm_runtime.clock)."""
    s, k = args.scenario, node.keys
    n = s.swarm.agents
    agents = {agent_process(i) for i in range(n)}
    tube_barrier, agent_barrier = Barrier({"tube"}), Barrier(set(agents))
    alive = node.bus.watch_liveliness(k.all_alive())
    subscribe_inputs(node, sim=True)
    declare_alive(node)
    members = {"tube", *agents, *args.extra.wait_for}
    _wait_members(node, alive, members, k)
    tick_key = k.clock()
    world, h = shell.world, s.planner.h
    snap = world.snapshot()
    step = 0
    barrier_of = {"tube": tube_barrier, **{a: agent_barrier for a in agents}}
    hull_keys = [k.hull(i) for i in range(n)]
    # Members the scenario neither kills nor restarts (those follow its events) come back by
    # themselves after being cut off (frozen past their link lease): admitted again at a tick.
    scheduled = {
        m for m in barrier_of for e in s.faults.events
        if e.applies_to(m) and e.action in ("kill", "restart")
    }  # fmt: skip
    returning: dict[str, int] = {}
    while True:
        t_ns = tick_ns(step, h)
        for ev in restarts_due(s.faults.events, snap.t - h, snap.t):
            for name in sorted(m for m in barrier_of if ev.applies_to(m)):
                _rejoin(node, alive, name, barrier_of[name], k)
        _readmit(node, alive, barrier_of, set(barrier_of) - scheduled, returning, step, t_ns)
        shell.publish(snap, t_ns)
        if snap.t >= s.run.duration - 1e-9 or len(snap.arrived) == n:
            return finish(node, t_ns, snap, n)
        for phase, barrier in (("tube", tube_barrier), ("agents", agent_barrier)):
            _drop_dead(alive, barrier, k, node, t_ns)
            barrier.start(step, phase)
            expect = merged(node.published, tube_barrier.published, agent_barrier.published)
            gone = sorted(set(barrier_of) - tube_barrier.members - agent_barrier.members)
            tick = ClockTick(
                stamp_ns=t_ns, seq=node.next_seq(tick_key), tick=step, t_ns=t_ns, phase=phase,
                expect=expect, gone=gone,
            )  # fmt: skip
            node.put(tick_key, tick, block=True)
            _wait_barrier(node, alive, barrier, k, t_ns)
        cmd_keys = [k.cmd(int(a.split("-")[1])) for a in agent_barrier.members]
        deadline = time.monotonic() + STEP_TIMEOUT_S
        while node.inbox.missing(agent_barrier.published, cmd_keys) or node.inbox.missing(
            tube_barrier.published, hull_keys
        ):
            if time.monotonic() > deadline:
                raise NodeError(f"step {step}: commands or hulls announced but not received")
            node.pump(timeout=0.01)
        shell.latch_exits(snap.t, tube_barrier.published)
        shell.latch_commands(snap.t, agent_barrier.published)
        step += 1
        snap = world.step(h, t_next=tick_s(step, h))


def _wait_members(node: Node, alive: LivelinessWatch, members: set[str], k: Keys) -> None:
    want = {k.alive(m) for m in members}
    deadline = time.monotonic() + START_TIMEOUT_S
    while not want <= alive.alive:
        alive.poll()
        if time.monotonic() > deadline:
            missing = sorted(m for m in members if k.alive(m) not in alive.alive)
            raise NodeError(f"processes did not join within {START_TIMEOUT_S:.0f} s: {missing}")
        time.sleep(0.005)


def _rejoin(node: Node, alive: LivelinessWatch, name: str, barrier: Barrier, k: Keys) -> None:
    """A restarted process is due back: wait for it (the run stands still meanwhile, so the
    moment it rejoins is the same in every run), then count it in the barrier again."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while k.alive(name) not in alive.alive:
        alive.poll()
        if time.monotonic() > deadline:
            raise NodeError(f"restarted process {name} did not come back")
        node.pump(timeout=0.01)
    barrier.members.add(name)


def _readmit(
    node: Node,
    alive: LivelinessWatch,
    barrier_of: Mapping[str, Barrier],
    rejoinable: set[str],
    returning: dict[str, int],
    step: int,
    t_ns: int,
) -> None:
    """Admit again a member that left (its token went: frozen past the link lease) and is back
    (its session reconnected): once its token has been there for a whole tick, so that its
    subscriptions are back too, it is counted in its barrier from this tick on (event
    "process.rejoined"). It cannot have what was published while it was away: it waits only for
    its own inputs of the tick (run_lockstep's rejoin keys). `alive` is polled by _drop_dead."""
    for name in sorted(rejoinable):
        barrier = barrier_of[name]
        if name in barrier.members:
            returning.pop(name, None)
            continue
        if node.keys.alive(name) not in alive.alive:
            returning.pop(name, None)
            continue
        if step > returning.setdefault(name, step):
            barrier.members.add(name)
            returning.pop(name)
            node.event(t_ns, "process.rejoined", process=name)


def _drop_dead(alive: LivelinessWatch, barrier: Barrier, k: Keys, node: Node, t_ns: int) -> None:
    for ev in alive.poll():
        if ev.kind != "left":
            continue
        name = ev.key.rsplit("/", 1)[-1]
        if name in barrier.members:
            barrier.remove(name)
            node.event(t_ns, "process.left", process=name)
    for name in list(barrier.members):
        if k.alive(name) not in alive.alive:
            barrier.remove(name)


def _wait_barrier(node: Node, alive: LivelinessWatch, barrier: Barrier, k: Keys, t_ns: int) -> None:
    deadline = time.monotonic() + STEP_TIMEOUT_S
    while not barrier.complete:
        for _key, msg in node.pump(timeout=0.01):
            if isinstance(msg, Ack):
                barrier.ack(msg.process, msg.tick, msg.phase, msg.published)
        _drop_dead(alive, barrier, k, node, t_ns)
        if time.monotonic() > deadline:
            raise NodeError(
                f"tick {barrier.tick} {barrier.phase}: no ack from {sorted(barrier.waiting_for)}"
            )


def run_wall(node: Node, args: NodeArgs, shell: WorldShell, rate_hz: float) -> int:
    """Real time: integrate at rate_hz, publish every step, schedule the newest commands.

    The clock starts once every process has joined: on a busy computer processes start seconds
    apart, and the obstacles would otherwise move (and the walls with them) while agents that
    are not there yet cannot get out of the way."""
    s, k = args.scenario, node.keys
    subscribe_inputs(node)
    alive = node.bus.watch_liveliness(k.all_alive())
    declare_alive(node)
    members = {"tube", *map(agent_process, range(s.swarm.agents)), *args.extra.wait_for}
    _wait_members(node, alive, members, k)
    world, dt = shell.world, 1.0 / rate_hz
    snap = world.snapshot()
    t0 = time.monotonic()
    step = 0
    latency = LatencyMeter()
    held = HullWait()
    landed: dict[str, tuple[int, float]] = {}  # cmd key -> (seq, run time it arrived)
    arrivals: dict[str, tuple[int, float]] = {}  # this step's: cmd key -> (seq, monotonic)

    def take(msgs: list[tuple[str, Message]]) -> None:
        for key, msg in msgs:
            if isinstance(msg, Command):
                latency.command(msg.stamp_ns)
                arrivals[key] = (msg.seq, time.monotonic())

    while True:
        t_ns = round(snap.t * 1e9)
        latency.published(t_ns)
        shell.publish(snap, t_ns)
        published_at = time.monotonic()
        if snap.t >= s.run.duration - 1e-9 or len(snap.arrived) == s.swarm.agents:
            late = {
                "late_commands": sum(world.late_commands.values()),
                "clock_held_s": round(held.waited_s, 3),
                "hull_lag_max_ms": round(held.lag_max_s * 1e3, 1),
            }
            if world.late_by:
                late["late_p99_ms"] = float(np.percentile(world.late_by, 99) * 1e3)
            node.event(t_ns, "latency", **latency.summary(), **late)
            return finish(node, t_ns, snap, s.swarm.agents)
        step += 1
        next_at = t0 + step * dt
        arrivals.clear()
        while True:  # at least once, also when behind: the commands must be read
            take(node.pump(timeout=max(0.0, next_at - time.monotonic())))
            if time.monotonic() >= next_at:
                break
        _wait_for_hulls(node, alive, snap.t, s.planner.h, s.swarm.agents, take, held)
        # The step's run time [t, t + dt] passed between publishing t and now: a command landed
        # at its share of it (a world behind the wall clock stretches its steps, not its time).
        span = max(time.monotonic() - published_at, 1e-9)
        for key, (seq, at) in arrivals.items():
            landed[key] = (seq, snap.t + dt * min(max((at - published_at) / span, 0.0), 1.0))
        # The interval [snap.t, snap.t + dt] has just passed in wall time: what landed in it
        # takes effect from when it landed (or its start), never earlier.
        shell.latch_exits(snap.t)
        shell.schedule_commands(snap.t + dt, landed)
        snap = world.step(dt)


HULL_LAG_STEPS = 1.0  # the world's clock runs at most this many planning steps ahead of the hulls
HULL_WAIT_MAX_S = 2.0  # and waits for them at most this long (wall) per step


@dataclass
class HullWait:
    """How long the clock was held for the hulls (wall s), and how far behind the clock the
    newest hulls were once it moved on (run s): reported with the run's latency."""

    waited_s: float = 0.0
    lag_max_s: float = 0.0


def _wait_for_hulls(
    node: Node,
    alive: LivelinessWatch,
    t: float,
    h: float,
    agents: int,
    take: Callable[[list[tuple[str, Message]]], None],
    held: HullWait | None = None,
) -> None:
    """Hold the clock while the tube service's newest hulls are more than HULL_LAG_STEPS behind
    it (a service short of CPU): the obstacles, and the walls they push, move no further than
    the hulls have followed, and the whole run slows down instead. Not for a tube service that
    is gone (liveliness), and at most HULL_WAIT_MAX_S per step."""
    keys = node.keys
    start = time.monotonic()
    deadline = start + HULL_WAIT_MAX_S

    def hull_time() -> float:
        hulls = (node.inbox.latest(keys.hull(i), now=math.inf) for i in range(agents))
        return max((m.stamp_ns for m in hulls if isinstance(m, HullMsg)), default=-1) * 1e-9

    while t - hull_time() > HULL_LAG_STEPS * h + 1e-9 and time.monotonic() < deadline:
        alive.poll()
        if keys.alive("tube") not in alive.alive or hull_time() < 0:
            return
        take(node.pump(timeout=0.005))  # what arrives meanwhile is not lost on the caller
    if held is not None and hull_time() >= 0:
        held.waited_s += time.monotonic() - start
        held.lag_max_s = max(held.lag_max_s, t - hull_time())


@dataclass
class ExternalVehicles:
    """The world core when agents fly their own vehicles: no plants, only bookkeeping.

    An agent's own measurement (from its flight controller) is the best truth there is. The
    analyzer pairs agents by stamp, so each agent's newest state is brought to the world's time t:
    extrapolated at constant velocity over at most `extrapolate_s` (telemetry and bus latency,
    tens of ms), held beyond that, and left out once older than `fresh_s` (a silent agent's
    position is unknown, not where it was last heard).
    """

    exit_slots: dict[int, np.ndarray]
    obstacles: Sequence[Obstacle] = ()
    arrival_tolerance: float = 0.15
    extrapolate_s: float = 0.1
    fresh_s: float = 0.5
    _arrived_at: dict[int, float] = field(default_factory=dict)

    def set_exit(self, agent_id: int, slot: Sequence[float] | np.ndarray) -> None:
        set_exit(self.exit_slots, agent_id, slot)

    def step(self, t: float, states: Mapping[int, AgentState]) -> WorldSnapshot:
        """What the world publishes at time t given each agent's newest state message."""
        truth: dict[int, np.ndarray] = {}
        for i, m in sorted(states.items()):
            age = t - m.stamp_ns * 1e-9
            if age > self.fresh_s:
                continue
            p, v = state_arrays(m)
            dt = min(max(age, -self.extrapolate_s), self.extrapolate_s)
            truth[i] = np.concatenate([p + dt * v, v])
        newly = []
        for i, x in truth.items():
            near = np.linalg.norm(x[:3] - self.exit_slots[i]) <= self.arrival_tolerance
            if i not in self._arrived_at and near:
                self._arrived_at[i] = t
                newly.append(i)
        return WorldSnapshot(
            t=t,
            truth=truth,
            measured=truth,
            arrived=frozenset(self._arrived_at),
            newly_arrived=tuple(newly),
            obstacles=tuple(self.obstacles),
        )


def external_from_scenario(s: Scenario) -> ExternalVehicles:
    exits = {a.id: a.exit for a in s.agents if a.exit is not None}
    if len(exits) != s.swarm.agents:
        raise ValueError("the world needs an explicit scenario: an exit for every agent")
    return ExternalVehicles(
        exit_slots={i: np.asarray(e, dtype=float) for i, e in exits.items()},
        obstacles=obstacles_from_scenario(s),
        arrival_tolerance=s.run.arrival_tolerance,
    )


def run_external(
    node: Node, args: NodeArgs, shell: WorldShell, relay: ExternalVehicles, rate_hz: float
) -> int:
    """Real time with the agents' own vehicles: be the run clock and the bookkeeper.

    The clock starts once every process has joined (an agent joins once its vehicle is
    connected, in offboard and armed), so the run's time does not include vehicle start-up."""
    s, k = args.scenario, node.keys
    n = s.swarm.agents
    subscribe_inputs(node, vehicles=True)
    alive = node.bus.watch_liveliness(k.all_alive())
    declare_alive(node)
    _wait_members(node, alive, {"tube", *map(agent_process, range(n)), *args.extra.wait_for}, k)
    dt_ns, tick_key = round(1e9 / rate_hz), k.clock()
    t0, step, latency = time.monotonic(), 0, LatencyMeter()
    while True:
        t_ns = step * dt_ns
        tick = ClockTick(stamp_ns=t_ns, seq=node.next_seq(tick_key), tick=step, t_ns=t_ns,
                         phase="wall")  # fmt: skip
        node.put(tick_key, tick, block=True)
        newest = {i: node.inbox.latest(k.state(i), now=t_ns * 1e-9) for i in range(n)}
        states = {i: m for i, m in newest.items() if isinstance(m, AgentState)}
        shell.latch_exits(t_ns * 1e-9, target=relay)
        snap = relay.step(t_ns * 1e-9, states)
        shell.publish(snap, t_ns, measured=False)
        if snap.t >= s.run.duration - 1e-9 or len(snap.arrived) == n:
            node.event(t_ns, "latency", **latency.summary())
            return finish(node, t_ns, snap, n)
        step += 1
        next_at = t0 + step * dt_ns * 1e-9
        while True:  # at least once, also when behind
            for _key, msg in node.pump(timeout=max(0.0, next_at - time.monotonic())):
                if isinstance(msg, AgentState):  # the agent's measurement, as heard here
                    latency.published(msg.stamp_ns)
                elif isinstance(msg, Command):
                    latency.command(msg.stamp_ns)
            if time.monotonic() >= next_at:
                break


class LatencyMeter:
    """State-to-command latency: from publishing the state stamped t to receiving the first
    command planned from it (a command carries the stamp of the state it was planned from)."""

    def __init__(self, keep: int = 512) -> None:
        self._sent: dict[int, float] = {}
        self._keep = keep
        self.samples_ms: list[float] = []

    def published(self, stamp_ns: int) -> None:
        self._sent[stamp_ns] = time.monotonic()
        if len(self._sent) > self._keep:
            self._sent.pop(next(iter(self._sent)))

    def command(self, stamp_ns: int) -> None:
        sent = self._sent.get(stamp_ns)
        if sent is not None:
            self.samples_ms.append((time.monotonic() - sent) * 1e3)

    def summary(self) -> dict[str, float]:
        if not self.samples_ms:
            return {"n": 0}
        a = np.array(self.samples_ms)
        return {
            "n": int(a.size),
            "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()),
        }


def body(node: Node, args: NodeArgs) -> int:
    external = args.extra.vehicles == "external"
    if external and args.clock != "wall":
        print(f"{NAME}: --vehicles external needs --clock wall", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        world = world_from_scenario(args.scenario)
        relay = external_from_scenario(args.scenario) if external else None
    except ValueError as exc:
        raise NodeError(str(exc)) from exc
    shell = WorldShell(node, world, args.scenario.planner.h)
    if relay is not None:
        return run_external(node, args, shell, relay, args.extra.rate)
    if args.clock == "sim":
        return run_sim(node, args, shell)
    return run_wall(node, args, shell, args.extra.rate)


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser("python -m swarm_runtime.world_node", "The world process.")
    parser.add_argument("--rate", type=float, default=50.0, help="wall clock: integration Hz")
    parser.add_argument(
        "--wait-for", action="append", default=[], help="also wait for this process to join"
    )
    parser.add_argument(
        "--vehicles",
        choices=("world", "external"),
        default="world",
        help="world: plants here; external: agents fly their own (MAVLink) vehicles",
    )
    args = parse_node_args(parser, argv)
    return run_node(NAME, args, body)


if __name__ == "__main__":
    sys.exit(main())
