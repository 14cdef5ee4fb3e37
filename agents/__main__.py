"""One UAV agent as its own OS process: the DMPC planner between the bus and its vehicle.

    python -m agents --run RUN --connect ENDPOINT --scenario FILE --id I [--clock sim|wall]
        [--vehicle-url udpout:127.0.0.1:14540]

Under the sim clock it plans in the "agents" phase of every tick with exactly the inputs that
tick announces; under the wall clock it plans every h on its own timer (with an optional phase
offset), with the newest state, hull and neighbour APTs it has, evaluated by time.

With --vehicle-url (wall clock only) it flies its own MAVLink vehicle instead of a world plant
(agents.vehicles.mavlink_agent): it measures itself from the vehicle's telemetry, publishes that
as its state, follows the run clock from the world's wall ticks, and streams its plan to the
vehicle as setpoints. It joins the run (liveliness) only once the vehicle is connected, in
offboard and armed; a vehicle that does not answer is a runtime fault (exit 3).
"""

from __future__ import annotations

import gc
import sys
import time
from collections.abc import Sequence

import msgspec

from agents.lead import CommandLead
from agents.runner import AgentOutput, AgentRunner, deterministic
from agents.vehicles.mavlink_agent import VehicleLink
from agents.vehicles.mavlink_bridge import MavlinkBridge, MavlinkBridgeError, vehicle_url
from agents.vehicles.run_clock import RunClock
from swarm_runtime.bus import LivelinessWatch
from swarm_runtime.clock import PlanningSlots, step_ns
from swarm_runtime.config.faults import ProcessEvent
from swarm_runtime.keys import agent_process
from swarm_runtime.messages import AgentState, AptMsg, ClockTick, HullMsg, Message
from swarm_runtime.node import (
    EXIT_BAD_INPUT,
    Node,
    NodeArgs,
    NodeError,
    base_parser,
    declare_alive,
    parse_node_args,
    run_lockstep,
    run_node,
)


class AgentShell:
    def __init__(self, node: Node, args: NodeArgs, agent_id: int) -> None:
        s = args.scenario
        config = deterministic(s.planner) if args.clock == "sim" else s.planner
        self.node, self.keys, self.id = node, node.keys, agent_id
        self.others = [j for j in range(s.swarm.agents) if j != agent_id]
        self.runner = AgentRunner(agent_id, config, s.agent, self.others)
        self.state_timeout_ns = round(s.agent.state_timeout * 1e9)
        self.deadlines_missed = 0
        self._liveliness: LivelinessWatch | None = None
        self._seen_alive: set[int] = set()
        # Wall clock with the world's plants: commands are schedules; with a lead (agents.lead)
        # each plan is made for when its command lands.
        self.schedule = False
        self.lead: CommandLead | None = None

    def fly_scheduled(self, lead: bool) -> None:
        p = self.runner.config
        self.schedule = True
        if lead:
            self.lead = CommandLead(p.h, p.v_max, p.a_max, self.runner.robustness)

    def watch_neighbours(self) -> None:
        """Wall clock: follow the neighbours' liveliness tokens (under the sim clock every
        tick says who is gone, so that all agents learn of a death at the same step)."""
        self._liveliness = self.node.bus.watch_liveliness(self.keys.all_alive())

    def gone(self, names: Sequence[str] | None) -> frozenset[int]:
        """Neighbours known to have left: named by the tick, or seen alive and now not."""
        if names is not None:
            return frozenset(j for j in self.others if agent_process(j) in names)
        if self._liveliness is None:
            return frozenset()
        self._liveliness.poll()
        alive = self._liveliness.alive
        now = {j for j in self.others if self.keys.alive(agent_process(j)) in alive}
        self._seen_alive |= now
        return frozenset(self._seen_alive - now)

    def input_keys(self) -> list[str]:
        k = self.keys
        return [k.state(self.id), k.hull(self.id)] + [k.apt(j) for j in self.others]

    def step(
        self,
        now_ns: int,
        upto: dict[str, int] | None,
        state: AgentState | None = None,
        gone: Sequence[str] | None = None,
    ) -> AgentOutput | None:
        """Plan and publish with what may be seen at run time now_ns (announced, delivered);
        None if it cannot: no hull yet, or no fresh measurement of its own state (then the last
        command expires and the vehicle brakes: a braking hold, never flying blind). `state`:
        the agent's own measurement (MAVLink vehicle) instead of the world's from the inbox;
        `gone`: the tick's list of processes that left (sim clock; else per liveliness)."""
        k, now = self.keys, now_ns * 1e-9

        def newest(key: str) -> Message | None:
            return self.node.visible(key, upto, now)

        state = state if state is not None else newest(k.state(self.id))
        hull = newest(k.hull(self.id))
        if not isinstance(state, AgentState) or not isinstance(hull, HullMsg):
            return None
        if now_ns - state.stamp_ns > self.state_timeout_ns:
            return None
        apts = {j: m for j in self.others if isinstance(m := newest(k.apt(j)), AptMsg)}
        lead = self.lead
        lead_ns = round(lead.lead_s * 1e9) if lead is not None else 0
        share = lead.speed_share if lead is not None else 1.0
        out = self.runner.step(
            state.stamp_ns, state, hull, apts, self.gone(gone), lead_ns, share, self.schedule
        )
        self.node.put(k.apt(self.id), out.apt)
        self.node.put(k.cmd(self.id), out.cmd, block=True)
        if lead is not None:
            lead.planned(out.cmd.seq, lead_ns * 1e-9)
        rejected = {key: n for key, n in self.node.rejections.counts.items() if n}
        diag = msgspec.structs.replace(
            out.diag, rejected_msgs=rejected, deadlines_missed=self.deadlines_missed,
            lead_ms=lead_ns * 1e-6, speed_share=share,
            response_ms=lead.last_response_s * 1e3 if lead is not None else 0.0,
            late_steps=lead.late_steps if lead is not None else 0,
        )  # fmt: skip
        self.node.put(k.diag(self.id), diag)
        return out


FRESH_STATE_WAIT_S = 0.05  # own vehicle: longest wait for a new measurement before planning
WALL_WAIT_S = 0.02  # wall clock: longest sleep between looks at the inbox (signals, launcher)


def run_sim(node: Node, shell: AgentShell, events: Sequence[ProcessEvent]) -> int:
    k = shell.keys
    return run_lockstep(
        node,
        "agents",
        shell.input_keys(),
        lambda tick: shell.step(tick.t_ns, tick.expect, gone=tick.gone),
        events,
        rejoin_keys=[k.state(shell.id), k.hull(shell.id)],
    )


def run_wall(node: Node, shell: AgentShell, h: float, phase: float) -> int:
    """Plan once per step, in this agent's slot on the run clock (k h + phase): from the first
    measurement stamped in the slot, at once (as a flight stack plans on a motion-capture frame;
    the stamp is the plan's run time), with the newest hull and neighbour APTs, evaluated by time.

    The slots follow the world's stamps, not this process's timer: the launcher's phases (i h / N)
    then spread the swarm's solves over the step whatever moment each process started at. On
    timers started with the processes, the start-up moments decide the alignment, and agents
    that share a frame queue behind each other's solves (docs/BENCHMARKS.md, "Multi-process
    runtime"). No new measurement, no plan: the last command
    expires and the vehicle brakes; the first measurement after a gap is planned from at once,
    the next plan is in the slot again. A step that takes longer than the run time to the next
    slot is a missed deadline."""
    slots = PlanningSlots(step_ns(h), round(phase * 1e9))
    key = shell.keys.state(shell.id)
    # What start-up allocated (modules, the planner's matrices) is never garbage: kept out of
    # the collector's full passes, which otherwise land on a planning step now and then.
    gc.freeze()
    slot: int | None = None
    while True:
        node.pump(timeout=WALL_WAIT_S)
        newest = node.inbox.latest(key, now=float("inf"))  # the world's clock as last heard
        if not isinstance(newest, AgentState):
            continue
        t_ns = newest.stamp_ns
        if shell.lead is not None and newest.cmd_seq:  # when our last command landed
            shell.lead.landed(newest.cmd_seq, newest.cmd_response_ns * 1e-9)
        slot = slots.first_at_or_after(t_ns) if slot is None else slot
        if not slots.due(t_ns, slot):
            continue
        started = time.monotonic()
        shell.step(t_ns, None)
        slot = slots.after(t_ns)
        if time.monotonic() - started > (slot - t_ns) * 1e-9:
            shell.deadlines_missed += 1


def run_wall_vehicle(
    node: Node, shell: AgentShell, link: VehicleLink, h: float, phase: float
) -> int:
    """The wall loop with the agent's own vehicle: poll it between steps (setpoints out,
    telemetry in, published as our state), and every h on this process's timer plan from the
    newest sample (each vehicle is its own clock source: there is no shared frame to slot into);
    a step that ends after the next deadline is a missed one and the timer skips ahead instead
    of bunching steps. The link is closed on every exit."""
    period = step_ns(h) * 1e-9
    next_at = time.monotonic() + phase
    try:
        while True:
            link.idle(until=next_at)
            link.wait_fresh(FRESH_STATE_WAIT_S)
            link.step(lambda state: shell.step(state.stamp_ns, None, state=state))
            next_at += period
            if time.monotonic() > next_at:
                shell.deadlines_missed += 1
                link.deadlines_missed = shell.deadlines_missed
                next_at = time.monotonic() + period
    finally:
        link.close()


def open_vehicle(node: Node, args: NodeArgs, i: int) -> VehicleLink:
    """Connect to the vehicle, stream a hold, switch it to offboard and arm it (NodeError if it
    does not answer or refuses: the agent cannot fly without it)."""
    s, x = args.scenario, args.extra
    clock = RunClock()
    bridge = MavlinkBridge(x.vehicle_url, i, x.autopilot, run_clock=clock.now_s)
    try:
        bridge.connect(timeout=x.vehicle_timeout)
        bridge.start_offboard()
    except MavlinkBridgeError as exc:
        bridge.close()
        raise NodeError(f"vehicle: {exc}") from exc
    except BaseException:
        bridge.close()
        raise
    return VehicleLink(
        node, i, bridge, clock, h=s.planner.h, horizon=s.planner.K, a_max=s.planner.a_max,
        state_timeout=s.agent.state_timeout,
    )  # fmt: skip


def body_vehicle(node: Node, args: NodeArgs, shell: AgentShell) -> int:
    if args.clock != "wall":
        print("agents: --vehicle-url needs --clock wall (MAVLink is real time)", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        vehicle_url(shell.id, args.extra.vehicle_url)
    except (KeyError, IndexError, ValueError) as exc:
        print(f"agents: bad --vehicle-url {args.extra.vehicle_url!r}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    subscribe_inputs(node, shell.id, own_state=False, clock=True)  # the vehicle gives the state
    shell.watch_neighbours()
    link = open_vehicle(node, args, shell.id)
    try:
        declare_alive(node)
    except BaseException:
        link.close()
        raise
    return run_wall_vehicle(node, shell, link, args.scenario.planner.h, args.extra.phase)


def body(node: Node, args: NodeArgs) -> int:
    i = args.extra.id
    if not 0 <= i < args.scenario.swarm.agents:
        print(f"agents: --id must be in 0..{args.scenario.swarm.agents - 1}", file=sys.stderr)
        return EXIT_BAD_INPUT
    shell = AgentShell(node, args, i)
    if args.extra.vehicle_url:
        return body_vehicle(node, args, shell)
    subscribe_inputs(node, i, own_state=True, clock=args.clock == "sim")
    if args.clock == "wall":
        shell.watch_neighbours()
        shell.fly_scheduled(lead=args.scenario.agent.command_lead)
    declare_alive(node)
    if args.clock == "sim":
        return run_sim(node, shell, args.scenario.faults.events)
    return run_wall(node, shell, args.scenario.planner.h, args.extra.phase)


def subscribe_inputs(node: Node, i: int, own_state: bool, clock: bool) -> None:
    """What agent i reads: its hull, every APT, and its state and the clock where they come from
    the bus."""
    k = node.keys
    if own_state:
        node.subscribe(k.state(i), AgentState)
    node.subscribe(k.hull(i), HullMsg)
    node.subscribe(k.all_agents("apt"), AptMsg)
    if clock:
        node.subscribe(k.clock(), ClockTick)


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser("python -m agents", "One UAV agent process.")
    parser.add_argument("--id", type=int, required=True, help="agent id (0-based)")
    parser.add_argument("--phase", type=float, default=0.0, help="wall clock: timer offset (s)")
    parser.add_argument(
        "--vehicle-url",
        default=None,
        help="fly this MAVLink vehicle (URL or template with {port}/{id}/{sysid}; wall clock)",
    )
    parser.add_argument(
        "--vehicle-timeout", type=float, default=30.0, help="s to wait for the vehicle"
    )
    parser.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot"),
        default=None,
        help="if the heartbeat is unclear",
    )
    args = parse_node_args(parser, argv)
    return run_node(agent_process(args.extra.id), args, body)


if __name__ == "__main__":
    sys.exit(main())
