"""One UAV agent as its own OS process: the DMPC planner between the bus and its vehicle.

    python -m agents --run RUN --connect ENDPOINT --scenario FILE --id I [--clock sim|wall]

Under the sim clock it plans in the "agents" phase of every tick with exactly the inputs that
tick announces; under the wall clock it plans every h on its own timer (with an optional phase
offset), with the newest state, hull and neighbour APTs it has, evaluated by time.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

import msgspec

from agents.runner import AgentRunner, deterministic
from swarm_runtime.clock import step_ns
from swarm_runtime.config.faults import ProcessEvent
from swarm_runtime.messages import AgentState, AptMsg, ClockTick, HullMsg, Message
from swarm_runtime.node import (
    EXIT_BAD_INPUT,
    Node,
    NodeArgs,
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
        self.runner = AgentRunner(agent_id, config, s.agent)
        self.state_timeout_ns = round(s.agent.state_timeout * 1e9)
        self.others = [j for j in range(s.swarm.agents) if j != agent_id]
        self.deadlines_missed = 0

    def input_keys(self) -> list[str]:
        k = self.keys
        return [k.state(self.id), k.hull(self.id)] + [k.apt(j) for j in self.others]

    def step(self, now_ns: int, upto: dict[str, int] | None) -> bool:
        """Plan and publish with what may be seen at run time now_ns (announced, delivered);
        False if it cannot: no hull yet, or no fresh measurement of its own state (then the last
        command expires and the vehicle brakes: a braking hold, never flying blind)."""
        k, inbox, now = self.keys, self.node.inbox, now_ns * 1e-9

        def newest(key: str) -> Message | None:
            return inbox.latest(key, None if upto is None else upto.get(key), now)

        state, hull = newest(k.state(self.id)), newest(k.hull(self.id))
        if not isinstance(state, AgentState) or not isinstance(hull, HullMsg):
            return False
        if now_ns - state.stamp_ns > self.state_timeout_ns:
            return False
        apts = {j: m for j in self.others if isinstance(m := newest(k.apt(j)), AptMsg)}
        out = self.runner.step(state.stamp_ns, state, hull, apts)
        self.node.put(k.apt(self.id), out.apt)
        self.node.put(k.cmd(self.id), out.cmd, block=True)
        rejected = {key: n for key, n in self.node.rejections.counts.items() if n}
        diag = msgspec.structs.replace(
            out.diag, rejected_msgs=rejected, deadlines_missed=self.deadlines_missed
        )
        self.node.put(k.diag(self.id), diag)
        return True


FRESH_STATE_WAIT_S = 0.05  # wall clock: longest wait for a new measurement before planning


def run_sim(node: Node, shell: AgentShell, events: Sequence[ProcessEvent]) -> int:
    k = shell.keys
    return run_lockstep(
        node,
        "agents",
        shell.input_keys(),
        lambda tick: shell.step(tick.t_ns, tick.expect),
        events,
        rejoin_keys=[k.state(shell.id), k.hull(shell.id)],
    )


def run_wall(node: Node, shell: AgentShell, h: float, phase: float) -> int:
    """Plan every h on this process's own timer. When the timer fires the agent waits for the
    next fresh measurement (as a flight stack waits for the next motion-capture frame) and plans
    from it at once (its stamp is the plan's run time), with the newest hull and neighbour APTs,
    evaluated by time. A step that ends after the next deadline is a missed deadline; the timer
    then skips ahead instead of bunching steps."""
    period = step_ns(h) * 1e-9
    key = shell.keys.state(shell.id)
    next_at = time.monotonic() + phase
    while True:
        while time.monotonic() < next_at:
            node.pump(timeout=max(0.0, next_at - time.monotonic()))
        node.pump()
        seen = node.inbox.last_seq(key) or 0
        fresh_by = time.monotonic() + FRESH_STATE_WAIT_S
        while (node.inbox.last_seq(key) or 0) <= seen and time.monotonic() < fresh_by:
            node.pump(timeout=fresh_by - time.monotonic())
        newest = node.inbox.latest(key, now=float("inf"))  # the world's clock as last heard
        if isinstance(newest, AgentState):
            shell.step(newest.stamp_ns, None)
        next_at += period
        if time.monotonic() > next_at:
            shell.deadlines_missed += 1
            next_at = time.monotonic() + period


def body(node: Node, args: NodeArgs) -> int:
    i = args.extra.id
    if not 0 <= i < args.scenario.swarm.agents:
        print(f"agents: --id must be in 0..{args.scenario.swarm.agents - 1}", file=sys.stderr)
        return EXIT_BAD_INPUT
    shell = AgentShell(node, args, i)
    k = node.keys
    node.subscribe(k.state(i), AgentState)
    node.subscribe(k.hull(i), HullMsg)
    node.subscribe(k.all_agents("apt"), AptMsg)
    if args.clock == "sim":
        node.subscribe(k.clock(), ClockTick)
    declare_alive(node)
    if args.clock == "sim":
        return run_sim(node, shell, args.scenario.faults.events)
    h = args.scenario.planner.h
    phase = args.extra.phase if args.extra.phase is not None else 0.0
    return run_wall(node, shell, h, phase)


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser("python -m agents", "One UAV agent process.")
    parser.add_argument("--id", type=int, required=True, help="agent id (0-based)")
    parser.add_argument("--phase", type=float, default=None, help="wall clock: timer offset (s)")
    args = parse_node_args(parser, argv)
    return run_node(f"agent-{args.extra.id}", args, body)


if __name__ == "__main__":
    sys.exit(main())
