"""One-process swarm simulation in the paper's synchronous scheme.

Every step k, in this order, exactly as the multi-process sim clock runs it:

1. the world's snapshot at t_k becomes state messages (measured) and obstacle messages;
2. the tube runner deforms the tube and builds every agent's hull from them;
3. every agent runner plans with its state, its hull and its neighbours' APTs of step k-1;
4. the world latches the commands and integrates to t_{k+1}.

The runners are the same objects the processes use and the messages are the same structs, so the
trajectories equal those of `swarm launch --clock sim` to the bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agents.runner import AgentRunner, deterministic
from swarm_runtime.clock import tick_ns, tick_s
from swarm_runtime.config.scenario import Scenario
from swarm_runtime.messages import AptMsg
from swarm_runtime.metrics import Metrics, MetricsAccumulator
from swarm_runtime.obstacles import Obstacle
from swarm_runtime.world import WorldSnapshot, obstacle_msg, state_msg, world_from_scenario
from tube_service.core import TubeServiceCore
from tube_service.layout import build_layout, explicit_scenario
from tube_service.runner import TubeRunner
from tube_service.tube import Tube


def truth_clearance(tube: Tube, p: np.ndarray) -> float:
    """Signed clearance of a true centre to the effective tube, altitude band included."""
    return min(tube.clearance(p[:2]), p[2] - tube.z_min, tube.z_max - p[2])


def obstacle_distance(
    obstacles: list[Obstacle], truth: dict[int, np.ndarray], t: float
) -> float | None:
    """Smallest distance from any agent centre to any obstacle body (3-D: above it counts)."""
    if not obstacles:
        return None
    best = float("inf")
    for o in obstacles:
        for x in truth.values():
            d_xy = o.distance(x[:2], t)
            above = x[2] - o.height
            best = min(best, float(np.hypot(max(d_xy, 0.0), above)) if above > 0 else d_xy)
    return best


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
    """The cores of one run, wired in one process; `step()` advances one planning step."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario = explicit_scenario(scenario)
        layout = build_layout(scenario)
        cfg = scenario.planner
        self.world = world_from_scenario(scenario)
        self.tube = TubeRunner(TubeServiceCore(layout.tube, layout.tasks, scenario.tube))
        planner_cfg = deterministic(cfg)
        self.agents = {i: AgentRunner(i, planner_cfg) for i in sorted(layout.starts)}
        self.apts: dict[int, AptMsg] = {}
        self.k = 0
        self.metrics = MetricsAccumulator(
            scenario=scenario.name,
            seed=scenario.run.seed,
            activation=cfg.activation,
            agent_ids=sorted(self.agents),
            r_min=cfg.r_min,
            r_safe=cfg.r_safe,
            theta_z=cfg.theta_z,
        )
        self.snapshot: WorldSnapshot = self.world.snapshot()
        self.current_tube: Tube = layout.tube

    @property
    def done(self) -> bool:
        return len(self.snapshot.arrived) == len(self.agents)

    def step(self) -> StepRecord:
        h, snap, k = self.scenario.planner.h, self.snapshot, self.k
        t_ns, seq = tick_ns(k, h), k + 1
        states = {i: state_msg(i, x, t_ns, seq) for i, x in snap.measured.items()}
        obstacles = [obstacle_msg(o, snap.t, t_ns, seq) for o in snap.obstacles]
        tube_out = self.tube.step(t_ns, h, states, obstacles)
        self.current_tube = tube_out.update.tube
        self._record_truth(snap)
        apts: dict[int, AptMsg] = {}
        for i, runner in self.agents.items():
            out = runner.step(t_ns, states[i], tube_out.hulls[i], self.apts)
            apts[i] = out.apt
            self.world.set_command(i, np.asarray(out.cmd.u))
            d = out.diag
            self.metrics.record_solve(d.total_ms, d.solve_ms, d.rung, d.live_rows)
        self.metrics.record_plans({i: np.asarray(m.points[0]) for i, m in apts.items()})
        self.apts = apts
        record = StepRecord(t_ns=t_ns, truth=snap.truth, apts=apts)
        self.k += 1
        self.snapshot = self.world.step(h, t_next=tick_s(self.k, h))
        return record

    def _record_truth(self, snap: WorldSnapshot) -> None:
        tube = self.current_tube
        clearances = {i: truth_clearance(tube, x[:3]) for i, x in snap.truth.items()}
        obstacles = list(snap.obstacles)
        self.metrics.record_truth(
            snap.truth, clearances, obstacle_distance(obstacles, snap.truth, snap.t)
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
