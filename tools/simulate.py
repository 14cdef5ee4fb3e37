"""One-process swarm simulation in the paper's synchronous scheme.

Every step k, in this order, exactly as the multi-process sim clock runs it:

1. the world's snapshot at t_k becomes state messages (measured) and obstacle messages;
2. the tube runner deforms the tube and builds every agent's hull from them;
3. every agent runner plans with its state, its hull and its neighbours' APTs of step k-1;
4. the world latches the commands and integrates to t_{k+1}.

The runners are the same objects the processes use and the messages are the same structs, and
every step plans on one BLAS thread as every process does (swarm_runtime.threads), so the
trajectories equal those of `swarm launch --clock sim` to the bit, whatever BLAS thread count the
caller's environment or program has set.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import ThreadpoolController

from agents.runner import AgentOutput, AgentRunner, deterministic
from swarm_runtime.clock import Inbox, tick_ns, tick_s
from swarm_runtime.config.scenario import Scenario
from swarm_runtime.delivery import Receiver, process_state
from swarm_runtime.faults import FaultModel
from swarm_runtime.keys import Keys, agent_process
from swarm_runtime.messages import AgentState, AptMsg, Command, HullMsg, Message, ObstacleMsg
from swarm_runtime.metrics import Metrics, MetricsAccumulator, obstacle_distances, truth_clearance
from swarm_runtime.threads import one_blas_thread
from swarm_runtime.world import WorldSnapshot, obstacle_msg, state_msg, world_from_scenario
from tube_service.core import TubeServiceCore
from tube_service.layout import build_layout, explicit_scenario
from tube_service.runner import TubeOutput, TubeRunner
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
    """The cores of one run, wired in one process; `step()` advances one planning step.

    Each simulated process has its own inbox behind its own fault receiver, exactly as the
    processes of a launch have, so injected faults act the same way in both.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario = explicit_scenario(scenario)
        layout = build_layout(scenario)
        cfg = scenario.planner
        self.keys = Keys("sim")
        self.world = world_from_scenario(scenario)
        self.tube = TubeRunner(TubeServiceCore(layout.tube, layout.tasks, scenario.tube))
        planner_cfg = deterministic(cfg)
        ids = sorted(layout.starts)
        self.agents = {i: AgentRunner(i, planner_cfg, scenario.agent, ids) for i in ids}
        model = None if scenario.faults.empty else FaultModel(scenario.faults, scenario.run.seed)
        names = ["world", "tube", *(agent_process(i) for i in self.agents)]
        self.receivers = {n: Receiver(n, self.keys, model) for n in names}
        self.inboxes = {n: Inbox() for n in names}
        # Each simulated process's session (Message.session): a restart is a new one, as a
        # restarted process has, so that receivers drop the old one's history as theirs do.
        self.sessions = {n: k + 1 for k, n in enumerate(names)}
        self.state_timeout_ns = round(scenario.agent.state_timeout * 1e9)
        self._was_down: set[str] = set()
        self.k = 0
        self.metrics = MetricsAccumulator(
            scenario=scenario.name,
            seed=scenario.run.seed,
            activation=cfg.activation,
            agent_ids=sorted(self.agents),
            r_min=cfg.r_min,
            r_safe=cfg.r_safe,
            theta_z=cfg.theta_z,
            synchronous=scenario.faults.empty,
        )
        self.snapshot: WorldSnapshot = self.world.snapshot()
        self.current_tube: Tube = layout.tube
        self._blas = ThreadpoolController()  # scanned once, every import done

    @property
    def done(self) -> bool:
        return len(self.snapshot.arrived) == len(self.agents)

    def step(self) -> StepRecord:
        """One planning step of the whole swarm, on one BLAS thread (the caller's count after)."""
        with one_blas_thread(self._blas):
            return self._step()

    def _send(self, key: str, msg: Message, to: list[str], sender: str) -> None:
        session = self.sessions[sender]
        for name in to:
            deliver_t, _ = self.receivers[name].verdict(key, msg)
            self.inboxes[name].add(key, msg.seq, msg, deliver_t, session)

    def _step(self) -> StepRecord:
        h, snap, k, keys = self.scenario.planner.h, self.snapshot, self.k, self.keys
        t_ns, seq, t = tick_ns(k, h), k + 1, snap.t
        # Process events first: a process that comes back this step is there, with an empty
        # inbox, before the step's states are published (as the world waits for it to join).
        up = {name: self._up(name, t) for name in self.inboxes if name != "world"}
        for i, x in snap.measured.items():
            self._send(
                keys.state(i), state_msg(i, x, t_ns, seq), ["tube", agent_process(i)], "world"
            )
        for o in snap.obstacles:
            self._send(
                keys.obstacle(o.obstacle_id), obstacle_msg(o, t, t_ns, seq), ["tube"], "world"
            )
        tube_out = self._tube_step(t_ns) if up["tube"] else None
        if tube_out is not None:
            self.current_tube = tube_out.update.tube
        self._record_truth(snap)
        for i, hull in (tube_out.hulls if tube_out else {}).items():
            self._send(keys.hull(i), hull, [agent_process(i), "world"], "tube")
            self.metrics.record_hull(
                i, hull.blocked, hull.is_final, np.asarray(hull.subgoal), hull.waiting
            )
        gone = self.gone_at(t_ns)
        outputs = {
            i: out
            for i in self.agents
            if up[agent_process(i)] and (out := self._agent_step(i, t_ns, gone)) is not None
        }
        for i, out in outputs.items():
            others = [agent_process(j) for j in self.agents if j != i]
            self._send(keys.apt(i), out.apt, others, agent_process(i))
            self._send(keys.cmd(i), out.cmd, ["world"], agent_process(i))
            d = out.diag
            self.metrics.record_solve(d.total_ms, d.solve_ms, d.rung, d.live_rows)
        world_inbox = self.inboxes["world"]
        for i in self.agents:  # as swarm_runtime.world_node.WorldShell.latch_exits
            hull = world_inbox.latest(keys.hull(i), now=t)
            if isinstance(hull, HullMsg) and hull.exit_slot is not None:
                self.world.set_exit(i, hull.exit_slot)
        for i in self.agents:
            cmd = world_inbox.latest(keys.cmd(i), now=t)
            if isinstance(cmd, Command):
                self.world.set_command(i, np.asarray(cmd.u), cmd.valid_until_ns * 1e-9)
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
        is a new process, with a fresh core and an empty inbox."""
        state = process_state(self.scenario.faults.events, name, t)
        if state == "down":
            self._was_down.add(name)
        elif name in self._was_down:
            self._was_down.discard(name)
            self.inboxes[name] = Inbox()
            self._restart(name)
        return state == "up"

    def _restart(self, name: str) -> None:
        s = self.scenario
        self.sessions[name] = max(self.sessions.values()) + 1
        if name == "tube":
            layout = build_layout(s)
            self.tube = TubeRunner(TubeServiceCore(layout.tube, layout.tasks, s.tube))
        else:
            i = int(name.split("-")[1])
            self.agents[i] = AgentRunner(i, deterministic(s.planner), s.agent, self.agents)

    def _tube_step(self, t_ns: int) -> TubeOutput:
        inbox, keys, t = self.inboxes["tube"], self.keys, t_ns * 1e-9
        states = {
            i: m
            for i in self.agents
            if isinstance(m := inbox.latest(keys.state(i), now=t), AgentState)
        }
        obstacles = [
            m
            for o in sorted(ob.obstacle_id for ob in self.world.obstacles)
            if isinstance(m := inbox.latest(keys.obstacle(o), now=t), ObstacleMsg)
        ]
        return self.tube.step(t_ns, self.scenario.planner.h, states, obstacles)

    def _agent_step(
        self, i: int, t_ns: int, gone: frozenset[int] = frozenset()
    ) -> AgentOutput | None:
        """As agents.__main__.AgentShell.step: plan with what agent i may see at t_ns, with the
        agents the tick names as gone."""
        inbox, keys, now = self.inboxes[agent_process(i)], self.keys, t_ns * 1e-9
        state, hull = inbox.latest(keys.state(i), now=now), inbox.latest(keys.hull(i), now=now)
        if not isinstance(state, AgentState) or not isinstance(hull, HullMsg):
            return None
        if t_ns - state.stamp_ns > self.state_timeout_ns:
            return None
        apts = {
            j: m
            for j in self.agents
            if j != i and isinstance(m := inbox.latest(keys.apt(j), now=now), AptMsg)
        }
        return self.agents[i].step(state.stamp_ns, state, hull, apts, gone)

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
