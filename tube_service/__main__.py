"""The tube service process: the elastic tube and every agent's local hull.

    python -m tube_service --run RUN --connect ENDPOINT --scenario FILE [--clock sim|wall]

Under the sim clock it acts in the "tube" phase of every tick; under the wall clock it updates
every planning step h on its own timer with the newest states and obstacles it has.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Sequence

from swarm_runtime.config.faults import ProcessEvent
from swarm_runtime.messages import AgentState, ClockTick, Message, ObstacleMsg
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
from tube_service.core import TubeServiceCore
from tube_service.layout import build_layout
from tube_service.runner import TubeRunner

NAME = "tube"
WALL_NICE = 5  # wall clock: niceness added to the service (see run_wall)


class TubeShell:
    def __init__(self, node: Node, args: NodeArgs) -> None:
        layout = build_layout(args.scenario)
        self.node, self.keys = node, node.keys
        self.agents = sorted(layout.tasks)
        self.obstacle_ids = sorted(o.id for o in args.scenario.obstacles)
        self.h = args.scenario.planner.h
        tube = args.scenario.tube
        # Under the wall clock the service may update more often than agents plan.
        self.updates = tube.wall_updates_per_step if args.clock == "wall" else 1
        self.dt = self.h / self.updates
        core = TubeServiceCore(layout.tube, layout.tasks, tube, planning_step=self.h)
        self.runner = TubeRunner(core)

    def input_keys(self) -> list[str]:
        k = self.keys
        return [k.state(i) for i in self.agents] + [k.obstacle(o) for o in self.obstacle_ids]

    def step(self, t_ns: int, upto: dict[str, int] | None) -> None:
        k, now = self.keys, t_ns * 1e-9

        def newest(key: str) -> Message | None:
            return self.node.visible(key, upto, now)

        states = {i: m for i in self.agents if isinstance(m := newest(k.state(i)), AgentState)}
        obstacles = [
            m for o in self.obstacle_ids if isinstance(m := newest(k.obstacle(o)), ObstacleMsg)
        ]
        out = self.runner.step(t_ns, self.dt, states, obstacles)
        for i, hull in out.hulls.items():
            self.node.put(k.hull(i), hull, block=True)
        if out.tube_state is not None:
            self.node.put(k.tube_state(), out.tube_state, block=True)
        for i, trigger in out.update.triggers.items():
            if trigger == "obstacle":
                self.node.event(t_ns, "hull.rebuilt", agent=i, trigger=trigger)


def run_sim(node: Node, shell: TubeShell, events: Sequence[ProcessEvent]) -> int:
    step = lambda tick: shell.step(tick.t_ns, tick.expect)  # noqa: E731
    return run_lockstep(node, "tube", shell.input_keys(), step, events)


def run_wall(node: Node, shell: TubeShell) -> int:
    # Below the agents in CPU priority: a hull stays valid for up to t_max (1 s), while an
    # agent's state-to-command path is what must not wait for a core. The service rebuilds
    # every hull in one burst per step (about 30 ms of CPU at 12 agents), which otherwise lands
    # on the agents' planning on two cores.
    _lower_priority(WALL_NICE)
    period = shell.dt  # the update period: h / wall_updates_per_step
    t0 = time.monotonic()
    n = 0
    while True:
        n += 1
        next_at = t0 + n * period
        while time.monotonic() < next_at:
            node.pump(timeout=max(0.0, next_at - time.monotonic()))
        # Run time: the newest stamp of any agent's state (any one agent may be dead).
        stamps = [
            m.stamp_ns
            for i in shell.agents
            if isinstance(m := node.inbox.latest(node.keys.state(i), now=float("inf")), AgentState)
        ]
        if stamps:
            shell.step(max(stamps), None)
    return EXIT_OK


def _lower_priority(increment: int) -> None:
    with contextlib.suppress(OSError):  # not permitted here: run at the normal priority
        os.nice(increment)


def body(node: Node, args: NodeArgs) -> int:
    shell = TubeShell(node, args)
    k = node.keys
    node.subscribe(k.all_agents("state"), AgentState)
    node.subscribe(k.all_obstacles(), ObstacleMsg)
    if args.clock == "sim":
        node.subscribe(k.clock(), ClockTick)
    declare_alive(node)
    if args.clock == "sim":
        return run_sim(node, shell, args.scenario.faults.events)
    return run_wall(node, shell)


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser("python -m tube_service", "The tube service process.")
    return run_node(NAME, parse_node_args(parser, argv), body)


if __name__ == "__main__":
    sys.exit(main())
