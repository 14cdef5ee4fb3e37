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

from agents.shell import AgentShell, subscribe_inputs
from agents.vehicles.mavlink_agent import VehicleLink
from agents.vehicles.mavlink_bridge import MavlinkBridge, MavlinkBridgeError, vehicle_url
from agents.vehicles.run_clock import RunClock
from swarm_runtime.clock import PlanningSlots, step_ns
from swarm_runtime.config.faults import ProcessEvent
from swarm_runtime.keys import agent_process
from swarm_runtime.messages import AgentState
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
    shell.watch_neighbours(node.bus)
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
    shell = AgentShell(node, args.scenario, args.clock, i)
    if args.extra.vehicle_url:
        return body_vehicle(node, args, shell)
    subscribe_inputs(node, i, own_state=True, clock=args.clock == "sim")
    if args.clock == "wall":
        shell.watch_neighbours(node.bus)
        shell.fly_scheduled(lead=args.scenario.agent.command_lead)
    declare_alive(node)
    if args.clock == "sim":
        return run_sim(node, shell, args.scenario.faults.events)
    return run_wall(node, shell, args.scenario.planner.h, args.extra.phase)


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
