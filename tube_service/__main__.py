"""The tube service process: the elastic tube and every agent's local hull.

    python -m tube_service --run RUN --connect ENDPOINT --scenario FILE [--clock sim|wall]

Under the sim clock it acts in the "tube" phase of every tick; under the wall clock it updates
every planning step h on its own timer with the newest states and obstacles it has.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

from swarm_runtime.config.faults import ProcessEvent
from swarm_runtime.messages import AgentState
from swarm_runtime.node import (
    EXIT_OK,
    Node,
    NodeArgs,
    base_parser,
    declare_alive,
    parse_node_args,
    run_lockstep,
    run_node,
)
from tube_service.shell import TubeShell, subscribe_inputs

NAME = "tube"


def run_sim(node: Node, shell: TubeShell, events: Sequence[ProcessEvent]) -> int:
    step = lambda tick: shell.step(tick.t_ns, tick.expect)  # noqa: E731
    return run_lockstep(node, "tube", shell.input_keys(), step, events)


def run_wall(node: Node, shell: TubeShell) -> int:
    """Update every period with the newest states and obstacles, at the agents' CPU priority:
    the hulls are what keeps the agents inside the moving walls, and a service niced below a
    busy computer's agents updated them seconds apart (docs/BENCHMARKS.md, "Real time under
    load"). The agents absorb the service's bursts in their command lead (agents.lead)."""
    period = shell.dt  # the update period: h / wall_updates_per_step
    t0 = time.monotonic()
    n = 0
    last_ns: int | None = None
    while True:
        n += 1
        next_at = t0 + n * period
        # At least once per update, also when behind: an update from an undrained inbox would
        # see no new state, and a service that cannot keep up would stop its clock.
        node.pump(timeout=max(0.0, next_at - time.monotonic()))
        while time.monotonic() < next_at:
            node.pump(timeout=max(0.0, next_at - time.monotonic()))
        n = max(n, int((time.monotonic() - t0) / period))  # behind: skip, never burst
        # Run time: the newest stamp of any agent's state (any one agent may be dead).
        stamps = [
            m.stamp_ns
            for i in shell.agents
            if isinstance(m := node.inbox.latest(node.keys.state(i), now=float("inf")), AgentState)
        ]
        if not stamps or (last_ns is not None and max(stamps) <= last_ns):
            continue  # no time has passed on the run clock: nothing to update
        t_ns = max(stamps)
        # The walls move by the run time that passed, however late this update is.
        dt = period if last_ns is None else (t_ns - last_ns) * 1e-9
        shell.step(t_ns, None, dt)
        last_ns = t_ns
    return EXIT_OK


def body(node: Node, args: NodeArgs) -> int:
    shell = TubeShell(node, args.scenario, args.clock)
    subscribe_inputs(node, clock=args.clock == "sim")
    declare_alive(node)
    if args.clock == "sim":
        return run_sim(node, shell, args.scenario.faults.events)
    return run_wall(node, shell)


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser("python -m tube_service", "The tube service process.")
    return run_node(NAME, parse_node_args(parser, argv), body)


if __name__ == "__main__":
    sys.exit(main())
