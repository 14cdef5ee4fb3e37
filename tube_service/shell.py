"""The tube service's shell: between its port on the bus (swarm_runtime.port) and its runner.

`TubeShell.step` takes the newest states and obstacles the service may see at a run time,
updates the tube and publishes every agent's hull and the tube state. The process
(tube_service.__main__) drives it from the bus, the one-process simulation (tools.simulate) from
its in-memory bus: one step for both.
"""

from __future__ import annotations

from collections.abc import Mapping

from swarm_runtime.config.scenario import Scenario
from swarm_runtime.messages import AgentState, Message, ObstacleMsg
from swarm_runtime.nodes import CLOCK, TUBE
from swarm_runtime.nodes import subscribe_inputs as subscribe_declared
from swarm_runtime.port import Port
from tube_service.core import TubeServiceCore
from tube_service.layout import build_layout
from tube_service.runner import TubeOutput, TubeRunner


class TubeShell:
    """The tube service between its port and its runner: states and obstacles in, hulls and the
    tube state out."""

    def __init__(self, node: Port, scenario: Scenario, clock: str) -> None:
        layout = build_layout(scenario)
        self.node, self.keys = node, node.keys
        self.agents = sorted(layout.tasks)
        self.obstacle_ids = sorted(o.id for o in scenario.obstacles)
        self.h = scenario.planner.h
        tube = scenario.tube
        # Under the wall clock the service may update more often than agents plan.
        self.updates = tube.wall_updates_per_step if clock == "wall" else 1
        self.dt = self.h / self.updates
        core = TubeServiceCore(
            layout.tube, layout.tasks, tube, planning_step=self.h, eps=scenario.planner.eps
        )
        self.runner = TubeRunner(core)

    def input_keys(self) -> list[str]:
        k = self.keys
        return [k.state(i) for i in self.agents] + [k.obstacle(o) for o in self.obstacle_ids]

    def step(
        self, t_ns: int, upto: Mapping[str, int] | None, dt: float | None = None
    ) -> TubeOutput:
        """Update at run time t_ns, `dt` after the previous update (default: the period)."""
        k, now = self.keys, t_ns * 1e-9

        def newest(key: str) -> Message | None:
            return self.node.visible(key, upto, now)

        states = {i: m for i in self.agents if isinstance(m := newest(k.state(i)), AgentState)}
        obstacles = [
            m for o in self.obstacle_ids if isinstance(m := newest(k.obstacle(o)), ObstacleMsg)
        ]
        dt = self.dt if dt is None else dt
        # Late by more than a whole period (an update skipped): the hulls look that much further.
        late = max(dt - 2 * self.dt, 0.0)
        out = self.runner.step(t_ns, dt, states, obstacles, late=late)
        for i, hull in out.hulls.items():
            self.node.put(k.hull(i), hull, block=True)
        if out.tube_state is not None:
            self.node.put(k.tube_state(), out.tube_state, block=True)
        for i, trigger in out.update.triggers.items():
            if trigger == "obstacle":
                self.node.event(t_ns, "hull.rebuilt", agent=i, trigger=trigger)
        return out


def subscribe_inputs(node: Port, clock: bool) -> None:
    """What the tube service reads (declared in swarm_runtime.nodes.TUBE): every agent's state,
    every obstacle, and the clock where it comes from the bus."""
    subscribe_declared(node, TUBE, [CLOCK] if clock else [])
