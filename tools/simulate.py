"""One-process swarm simulation in the paper's synchronous scheme.

Every step k, in this order, exactly as the multi-process sim clock runs it:

1. the world's snapshot at t_k becomes state messages (measured) and obstacle messages;
2. the tube service deforms the tube and builds every agent's hull from them;
3. every agent plans with its state, its hull and its neighbours' APTs of step k-1;
4. the world latches the commands and integrates to t_{k+1}.

The world, tube and agent shells are the ones the processes run (swarm_runtime.world_shell,
tube_service.shell, agents.shell), each on its own port of one in-memory bus
(swarm_runtime.port) with its own inbox and fault receiver; what a phase publishes is delivered
when the phase ends, as a lockstep tick announces only what was published before it. Every step
plans on one BLAS thread as every process does (swarm_runtime.threads), so the trajectories
equal those of `swarm launch --clock sim` to the bit, whatever BLAS thread count the caller's
environment or program has set.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import ThreadpoolController

from agents.shell import AgentShell
from agents.shell import subscribe_inputs as subscribe_agent
from swarm_runtime.clock import tick_ns, tick_s
from swarm_runtime.config.scenario import Scenario
from swarm_runtime.delivery import process_state
from swarm_runtime.faults import FaultModel
from swarm_runtime.keys import Keys, agent_process
from swarm_runtime.messages import AptMsg
from swarm_runtime.metrics import Metrics, MetricsAccumulator, obstacle_distances, truth_clearance
from swarm_runtime.port import LocalBus
from swarm_runtime.threads import one_blas_thread
from swarm_runtime.world import WorldSnapshot, world_from_scenario
from swarm_runtime.world_shell import WorldShell
from swarm_runtime.world_shell import subscribe_inputs as subscribe_world
from tube_service.layout import build_layout, explicit_scenario
from tube_service.runner import TubeOutput
from tube_service.shell import TubeShell
from tube_service.shell import subscribe_inputs as subscribe_tube
from tube_service.tube import Tube


@dataclass
class StepRecord:
    """What one synchronous step produced (kept for equivalence tests and plots)."""

    t_ns: int
    truth: dict[int, np.ndarray]
    apts: dict[int, AptMsg]


@dataclass
class SimResult:
    metrics: Metrics
    scenario: Scenario
    steps: list[StepRecord] = field(default_factory=list)


class SwarmSimulation:
    """The shells of one run, wired in one process; `step()` advances one planning step.

    This object is the clock master (swarm_runtime.world_node.run_sim): it orders the phases,
    applies the scenario's process events at tick times and says which agents are gone.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario = explicit_scenario(scenario)
        layout = build_layout(scenario)
        cfg = scenario.planner
        self.keys = Keys("sim")
        self.world = world_from_scenario(scenario)
        ids = sorted(layout.starts)
        model = None if scenario.faults.empty else FaultModel(scenario.faults, scenario.run.seed)
        self.bus = LocalBus(self.keys, model)
        world_port = self.bus.join("world")
        subscribe_world(world_port)
        self.world_shell = WorldShell(world_port, self.world, cfg.h)
        self.tube = self._tube_shell()
        self.agents = {i: self._agent_shell(i) for i in ids}
        self._was_down: set[str] = set()
        self.k = 0
        self.metrics = MetricsAccumulator(
            scenario=scenario.name,
            seed=scenario.run.seed,
            activation=cfg.activation,
            agent_ids=ids,
            r_min=cfg.r_min,
            r_safe=cfg.r_safe,
            theta_z=cfg.theta_z,
            synchronous=scenario.faults.empty,
        )
        self.snapshot: WorldSnapshot = self.world.snapshot()
        self.current_tube: Tube = layout.tube
        self._blas = ThreadpoolController()  # scanned once, every import done

    def _tube_shell(self) -> TubeShell:
        port = self.bus.join("tube")
        subscribe_tube(port, clock=False)
        return TubeShell(port, self.scenario, "sim")

    def _agent_shell(self, i: int) -> AgentShell:
        port = self.bus.join(agent_process(i))
        subscribe_agent(port, i, own_state=True, clock=False)
        return AgentShell(port, self.scenario, "sim", i)

    @property
    def done(self) -> bool:
        return len(self.snapshot.arrived) == len(self.agents)

    def step(self) -> StepRecord:
        """One planning step of the whole swarm, on one BLAS thread (the caller's count after)."""
        with one_blas_thread(self._blas):
            return self._step()

    def _step(self) -> StepRecord:
        h, snap, k = self.scenario.planner.h, self.snapshot, self.k
        t_ns, t = tick_ns(k, h), snap.t
        # Process events first: a process that comes back this step is there, with an empty
        # inbox, before the step's states are published (as the world waits for it to join).
        up = {name: self._up(name, t) for name in list(self.bus.ports) if name != "world"}
        self.world_shell.publish(snap, t_ns)
        self.bus.deliver()
        tube_out = self._tube_step(t_ns) if up["tube"] else None
        self.bus.deliver()
        if tube_out is not None:
            self.current_tube = tube_out.update.tube
        self._record_truth(snap)
        for i, hull in (tube_out.hulls if tube_out else {}).items():
            self.metrics.record_hull(
                i, hull.blocked, hull.is_final, np.asarray(hull.subgoal), hull.waiting
            )
        gone = [agent_process(j) for j in sorted(self.gone_at(t_ns))]
        outputs = {
            i: out
            for i, shell in self.agents.items()
            if up[agent_process(i)] and (out := shell.step(t_ns, None, gone=gone)) is not None
        }
        self.bus.deliver()
        for out in outputs.values():
            d = out.diag
            self.metrics.record_solve(d.total_ms, d.solve_ms, d.rung, d.live_rows)
            self.metrics.record_deadlock(d.agent_id, d.stamp_ns * 1e-9, d.deadlock)
        self.world_shell.latch_exits(t)
        self.world_shell.latch_commands(t)
        apts = {i: out.apt for i, out in outputs.items()}
        announced = {i for i, out in outputs.items() if out.diag.rung == 0}
        self.metrics.record_plans(
            {i: np.asarray(m.points[0]) for i, m in apts.items()}, t, announced
        )
        for i, m in apts.items():
            self.metrics.record_apt(i, m.t0_ns, m.h, np.asarray(m.points), i in announced)
        record = StepRecord(t_ns=t_ns, truth=snap.truth, apts=apts)
        self.k += 1
        self.snapshot = self.world.step(h, t_next=tick_s(self.k, h))
        return record

    def _up(self, name: str, t: float) -> bool:
        """Apply the scenario's process events as the processes do (swarm_runtime.node.
        run_lockstep): down or frozen processes do nothing; one that comes back after a restart
        is a new process, with a fresh core, an empty inbox and a new session."""
        state = process_state(self.scenario.faults.events, name, t)
        if state == "down":
            self._was_down.add(name)
        elif name in self._was_down:
            self._was_down.discard(name)
            self._restart(name)
        return state == "up"

    def _restart(self, name: str) -> None:
        if name == "tube":
            self.tube = self._tube_shell()
        else:
            i = int(name.split("-")[1])
            self.agents[i] = self._agent_shell(i)

    def _tube_step(self, t_ns: int) -> TubeOutput:
        return self.tube.step(t_ns, None)

    def gone_at(self, t_ns: int) -> frozenset[int]:
        """Agents the clock master's tick names as gone at t_ns: down (killed, or restarting)
        since the previous tick, as the world sees them leave during that tick's barrier."""
        events, h, t = self.scenario.faults.events, self.scenario.planner.h, t_ns * 1e-9
        return frozenset(
            j
            for j in self.agents
            if all(process_state(events, agent_process(j), s) == "down" for s in (t - h, t))
        )

    def _record_truth(self, snap: WorldSnapshot) -> None:
        tube = self.current_tube
        clearances = {i: truth_clearance(tube, x[:3]) for i, x in snap.truth.items()}
        obstacles = list(snap.obstacles)
        self.metrics.record_truth(
            snap.truth,
            clearances,
            obstacle_distances=obstacle_distances(obstacles, snap.truth, snap.t),
        )

    def finish(self) -> Metrics:
        self._record_truth(self.snapshot)
        return self.metrics.finish(self.world.arrival_times, self.snapshot.t)


def simulate(
    scenario: Scenario,
    keep_steps: bool = False,
    on_step: Callable[[SwarmSimulation], None] | None = None,
) -> SimResult:
    """Run a scenario to the arrival of every agent or its duration; return its metrics."""
    sim = SwarmSimulation(scenario)
    steps: list[StepRecord] = []
    while not sim.done and sim.snapshot.t < sim.scenario.run.duration - 1e-9:
        record = sim.step()
        if keep_steps:
            steps.append(record)
        if on_step is not None:
            on_step(sim)
    return SimResult(metrics=sim.finish(), scenario=sim.scenario, steps=steps)
