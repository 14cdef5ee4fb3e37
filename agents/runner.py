"""An agent as a function of messages: (state, hull, neighbours' APTs) -> (APT, command, diag).

The planner core works on numpy values; the runtime moves typed messages. `AgentRunner` is the
one place that converts between them, so the one-process simulation and the agent process run
exactly the same code on exactly the same values (JSON float round trips are exact), and their
trajectories agree to the bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import msgspec
import numpy as np

from agents.apt import APT
from agents.planner import PlanInput, Planner, PlanOutput
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.messages import (
    AgentState,
    AptMsg,
    Command,
    Diag,
    HullMsg,
    apt_points,
    apt_to_msg,
    hull_from_msg,
    vec,
)

COMMAND_VALID_STEPS = 2.5  # a command is valid this many steps; then the vehicle brakes


def apt_from_msg(m: AptMsg) -> APT:
    return APT(
        agent_id=m.agent_id,
        t0=m.t0_ns * 1e-9,
        h=m.h,
        points=apt_points(m),
        cooperative=m.cooperative,
        margin=m.margin,
    )


def deterministic(config: PlannerConfig) -> PlannerConfig:
    """The config without a wall-time budget: under the sim clock a step's result must not
    depend on how loaded the machine is (the budget would cut solves short at random)."""
    return msgspec.structs.replace(config, time_budget_ms=math.inf)


@dataclass(frozen=True)
class AgentOutput:
    apt: AptMsg
    cmd: Command
    diag: Diag
    plan: PlanOutput


class AgentRunner:
    """One agent's planner behind message inputs and outputs, with its own sequence numbers."""

    def __init__(self, agent_id: int, config: PlannerConfig) -> None:
        self.agent_id = agent_id
        self.config = config
        self.planner = Planner(agent_id, config)
        self.u_prev = np.zeros(3)
        self.steps = 0
        self._hull_cache: tuple[int, HullMsg, object] | None = None
        self._apt_cache: dict[int, tuple[int, APT]] = {}

    def step(
        self,
        t_ns: int,
        state: AgentState,
        hull: HullMsg,
        neighbours: Mapping[int, AptMsg],
    ) -> AgentOutput:
        """Plan step t_ns from the newest state, hull and neighbour APTs (keyed by agent id)."""
        x = np.array([*state.p, *state.vel])
        out = self.planner.step(
            PlanInput(
                t=t_ns * 1e-9,
                state=x,
                hull=self._hull(hull),
                neighbours=[self._apt(j, m) for j, m in sorted(neighbours.items())
                            if j != self.agent_id],
                u_prev=self.u_prev,
            )
        )  # fmt: skip
        self.u_prev = out.u
        self.steps += 1
        seq, h = self.steps, self.config.h
        d = out.diag
        ages = {j: max(0.0, (t_ns - m.t0_ns) * 1e-6) for j, m in neighbours.items()}
        return AgentOutput(
            apt=apt_to_msg(self.agent_id, out.apt.points, t_ns, h, t_ns, seq),
            cmd=Command(
                stamp_ns=t_ns, seq=seq, agent_id=self.agent_id, u=vec(out.u),  # type: ignore[arg-type]
                valid_until_ns=t_ns + round(COMMAND_VALID_STEPS * h * 1e9),
            ),
            diag=Diag(
                stamp_ns=t_ns, seq=seq, agent_id=self.agent_id, assembly_ms=d.assembly_ms,
                solve_ms=d.solve_ms, total_ms=d.total_ms, status=d.status[:200],
                iterations=d.iterations, rung=d.rung, active=list(d.active),
                live_rows=d.live_rows, rejected_apts=d.rejected_apts,
                neighbour_ages_ms={j: a for j, a in ages.items() if j != self.agent_id},
            ),
            plan=out,
        )  # fmt: skip

    def _hull(self, m: HullMsg) -> object:
        cached = self._hull_cache
        if cached is not None and cached[0] == m.seq and cached[1] is m:
            return cached[2]
        hull = hull_from_msg(m)
        self._hull_cache = (m.seq, m, hull)
        return hull

    def _apt(self, j: int, m: AptMsg) -> APT:
        cached = self._apt_cache.get(j)
        if cached is not None and cached[0] == m.seq:
            return cached[1]
        apt = apt_from_msg(m)
        self._apt_cache[j] = (m.seq, apt)
        return apt
