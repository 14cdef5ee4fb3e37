"""Agent i's shell: between its port on the bus (swarm_runtime.port) and its runner.

`AgentShell.step` takes what the agent may see at a run time (its state, its hull, its
neighbours' APTs), plans with the runner and publishes the APT, the command and the diagnostics.
The agent process (agents.__main__) drives it from the bus, the one-process simulation
(tools.simulate) from its in-memory bus: one step for both.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import msgspec

from agents.lead import CommandLead
from agents.runner import AgentOutput, AgentRunner, deterministic
from swarm_runtime.config.scenario import Scenario
from swarm_runtime.keys import agent_process
from swarm_runtime.messages import AgentState, AptMsg, HullMsg, Message
from swarm_runtime.nodes import AGENT, CLOCK, VEHICLES
from swarm_runtime.nodes import subscribe_inputs as subscribe_declared
from swarm_runtime.port import Port

if TYPE_CHECKING:  # the bus (Zenoh) only where a process runs
    from swarm_runtime.bus import Bus, LivelinessWatch


class AgentShell:
    """Agent i between its port and its runner: what it may see in, its plan's messages out."""

    def __init__(self, node: Port, scenario: Scenario, clock: str, agent_id: int) -> None:
        s = scenario
        config = deterministic(s.planner) if clock == "sim" else s.planner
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

    def watch_neighbours(self, bus: Bus) -> None:
        """Wall clock: follow the neighbours' liveliness tokens (under the sim clock every
        tick says who is gone, so that all agents learn of a death at the same step)."""
        self._liveliness = bus.watch_liveliness(self.keys.all_alive())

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


def subscribe_inputs(node: Port, i: int, own_state: bool, clock: bool) -> None:
    """What agent i reads (declared in swarm_runtime.nodes.AGENT): its hull, every APT, and its
    state and the clock where they come from the bus."""
    modes = ([] if own_state else [VEHICLES]) + ([CLOCK] if clock else [])
    subscribe_declared(node, AGENT, modes, i)
