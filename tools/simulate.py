"""One-process swarm simulation in the paper's synchronous scheme.

Every step, in this order: the world publishes measured states; the tube core updates the tube and
the agents' hulls; each agent plans with its neighbours' APTs from the previous step; the world
applies the commands for one step h. The multi-process runtime runs the same cores in the same
order under its sim clock, so both give the same trajectories.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agents.apt import APT
from agents.planner import PlanInput, Planner, PlanOutput
from swarm_runtime.config.scenario import Scenario
from swarm_runtime.metrics import Metrics, MetricsAccumulator
from swarm_runtime.obstacles import Obstacle
from swarm_runtime.world import World, WorldSnapshot
from tube_service.core import TubeServiceCore, TubeUpdate
from tube_service.layout import Layout, build_layout
from tube_service.tube import Tube


def build_obstacles(scenario: Scenario) -> list[Obstacle]:
    return [
        Obstacle(
            obstacle_id=o.id,
            shape=o.shape,
            size=o.size,
            height=o.height,
            heading=o.heading,
            path=np.asarray(o.path, dtype=float),
            velocity=o.velocity,
            speed=o.speed,
            t_start=o.t_start,
        )
        for o in scenario.obstacles
    ]


def build_world(scenario: Scenario, layout: Layout, obstacles: list[Obstacle]) -> World:
    initial = {i: np.concatenate([p, np.zeros(3)]) for i, p in layout.starts.items()}
    return World(
        initial=initial,
        exit_slots={i: t.exit_slot for i, t in layout.tasks.items()},
        obstacles=obstacles,
        sigma=scenario.planner.sigma if scenario.run.noise else 0.0,
        seed=scenario.run.seed,
        arrival_tolerance=scenario.run.arrival_tolerance,
    )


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
            above = max(0.0, x[2] - o.height)
            best = min(best, float(np.hypot(max(d_xy, 0.0), above)) if above > 0 else d_xy)
    return best


@dataclass
class StepRecord:
    """What one synchronous step produced (kept for equivalence tests and plots)."""

    t: float
    truth: dict[int, np.ndarray]
    apts: dict[int, APT]
    hull_versions: dict[int, int]


@dataclass
class SimResult:
    metrics: Metrics
    steps: list[StepRecord] = field(default_factory=list)


class SwarmSimulation:
    """The cores of one run, wired in one process; `step()` advances one planning step."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.layout = build_layout(scenario)
        self.obstacles = build_obstacles(scenario)
        self.world = build_world(scenario, self.layout, self.obstacles)
        self.tube = TubeServiceCore(self.layout.tube, self.layout.tasks, scenario.tube)
        self.planners = {i: Planner(i, scenario.planner) for i in self.layout.starts}
        self.apts: dict[int, APT] = {}
        self.u_prev = {i: np.zeros(3) for i in self.planners}
        cfg = scenario.planner
        self.metrics = MetricsAccumulator(
            scenario=scenario.name,
            seed=scenario.run.seed,
            activation=cfg.activation,
            agent_ids=sorted(self.planners),
            r_min=cfg.r_min,
            r_safe=cfg.r_safe,
            theta_z=cfg.theta_z,
        )
        self.snapshot: WorldSnapshot = self.world.snapshot()
        self.last_update: TubeUpdate | None = None

    @property
    def done(self) -> bool:
        return len(self.snapshot.arrived) == len(self.planners)

    def step(self) -> StepRecord:
        h = self.scenario.planner.h
        snap = self.snapshot
        positions = {i: x[:3] for i, x in snap.measured.items()}
        update = self.tube.step(snap.t, h, positions, self.obstacles)
        self._record_truth(snap, update.tube)
        outputs = {i: self._plan(i, snap, update) for i in sorted(self.planners)}
        self.apts = {i: out.apt for i, out in outputs.items()}
        self.metrics.record_plans({i: out.positions[0] for i, out in outputs.items()})
        commands = {i: out.u for i, out in outputs.items()}
        self.u_prev = commands
        record = StepRecord(
            t=snap.t,
            truth=snap.truth,
            apts=self.apts,
            hull_versions={i: hull.tube_version for i, hull in update.hulls.items()},
        )
        self.snapshot = self.world.step(h, commands)
        self.last_update = update
        return record

    def _plan(self, i: int, snap: WorldSnapshot, update: TubeUpdate) -> PlanOutput:
        neighbours = [apt for j, apt in self.apts.items() if j != i]
        out = self.planners[i].step(
            PlanInput(
                t=snap.t,
                state=snap.measured[i],
                hull=update.hulls[i],
                neighbours=neighbours,
                u_prev=self.u_prev[i],
            )
        )
        d = out.diag
        self.metrics.record_solve(d.total_ms, d.solve_ms, d.rung, d.live_rows)
        return out

    def _record_truth(self, snap: WorldSnapshot, tube: Tube) -> None:
        clearances = {i: truth_clearance(tube, x[:3]) for i, x in snap.truth.items()}
        self.metrics.record_truth(
            snap.truth, clearances, obstacle_distance(self.obstacles, snap.truth, snap.t)
        )

    def finish(self) -> Metrics:
        tube = self.last_update.tube if self.last_update else self.layout.tube
        self._record_truth(self.snapshot, tube)
        return self.metrics.finish(self.world.arrival_times, self.snapshot.t)


def simulate(
    scenario: Scenario,
    keep_steps: bool = False,
    on_step: Callable[[SwarmSimulation], None] | None = None,
) -> SimResult:
    """Run a scenario to arrival of every agent or its duration; return its metrics."""
    sim = SwarmSimulation(scenario)
    steps: list[StepRecord] = []
    while not sim.done and sim.snapshot.t < scenario.run.duration - 1e-9:
        record = sim.step()
        if keep_steps:
            steps.append(record)
        if on_step is not None:
            on_step(sim)
    return SimResult(metrics=sim.finish(), steps=steps)
