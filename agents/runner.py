"""An agent as a function of messages: (state, hull, neighbours' APTs) -> (APT, command, diag).

The planner core works on numpy values; the runtime moves typed messages. `AgentRunner` is the
one place that converts between them, so the one-process simulation and the agent process run
exactly the same code on exactly the same values (JSON float round trips are exact), and their
trajectories agree to the bit.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass

import msgspec
import numpy as np

from agents.apt import APT
from agents.planner import PlanInput, Planner, PlanOutput
from swarm_runtime.config.agent import AgentConfig
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.convert import apt_points, apt_to_msg, hull_from_msg, vec
from swarm_runtime.messages import AgentState, AptMsg, Command, Diag, HullMsg
from swarm_runtime.validate import apt_fits
from swarm_runtime.world import InputSchedule, fly

COMMAND_VALID_STEPS = 2.5  # a command is valid this many steps; then the vehicle brakes
SCHEDULED_INPUTS = math.ceil(COMMAND_VALID_STEPS)  # a wall-clock command's inputs, u first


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

    def __init__(
        self,
        agent_id: int,
        config: PlannerConfig,
        robustness: AgentConfig | None = None,
        others: Iterable[int] = (),
    ) -> None:
        """`others`: the run's other agents, whose plans it waits to hear before it moves."""
        self.agent_id = agent_id
        self.config = config
        self.robustness = robustness or AgentConfig()
        self.planner = Planner(agent_id, config)
        self.u_prev = np.zeros(3)
        self.steps = 0
        self._hull_cache: tuple[int, HullMsg, object] | None = None
        self._points: dict[int, tuple[int, np.ndarray]] = {}
        self.others = frozenset(others) - {agent_id}
        self._started_at: float | None = None  # run time of the first step
        self._solving = False
        self._flying: InputSchedule | None = None  # the last scheduled command's inputs

    def step(
        self,
        t_ns: int,
        state: AgentState,
        hull: HullMsg,
        neighbours: Mapping[int, AptMsg],
        gone: AbstractSet[int] = frozenset(),
        lead_ns: int = 0,
        speed_share: float = 1.0,
        schedule: bool = False,
    ) -> AgentOutput:
        """Plan step t_ns from the newest state, hull and neighbour APTs (keyed by agent id);
        `gone`: neighbours whose process is known to have left (liveliness). An APT that does
        not fit this planner (h, K, finite points; swarm_runtime.validate) is left out: the
        shells reject it on receipt, this keeps the core safe whoever calls it.

        Wall clock (`schedule`): the command carries the plan's first inputs from its start,
        which is `lead_ns` after the measurement (agents.lead): the plan is made for then, from
        the state the previous command's inputs bring the vehicle to, with the speed limit
        `speed_share` v_max. The sim clock: a command from t_ns, held, and no lead."""
        cfg = self.config
        neighbours = {j: m for j, m in neighbours.items() if apt_fits(m, cfg.h, cfg.K) is None}
        plan_ns = t_ns + max(lead_ns, 0)
        x = np.array([*state.p, *state.vel])
        u_prev = self.u_prev
        if schedule and self._flying is not None:
            if plan_ns > t_ns:
                x = fly(x, self._flying, t_ns * 1e-9, (plan_ns - t_ns) * 1e-9, cfg.a_max)
            u_prev = self._flying.at(plan_ns * 1e-9 - 1e-9)  # what flies until this plan does
        hold = self._hold(plan_ns * 1e-9, neighbours, gone)
        out = self.planner.step(
            PlanInput(
                t=plan_ns * 1e-9,
                state=x,
                hull=self._hull(hull),
                neighbours=[self.neighbour_apt(j, m, plan_ns, j in gone)
                            for j, m in sorted(neighbours.items()) if j != self.agent_id],
                u_prev=u_prev,
                hold=hold,
                speed_limit=cfg.v_max * speed_share if speed_share < 1.0 else None,
                flown_by_time=schedule,
            )
        )  # fmt: skip
        self.u_prev = out.u
        self.steps += 1
        seq, h = self.steps, self.config.h
        d = out.diag
        ages = {j: max(0.0, (plan_ns - m.t0_ns) * 1e-6) for j, m in neighbours.items()}
        valid_until_ns = plan_ns + round(COMMAND_VALID_STEPS * h * 1e9)
        then: list[tuple[float, float, float]] = []
        if schedule:
            inputs = np.asarray(out.inputs, dtype=float).reshape(-1, 3)[:SCHEDULED_INPUTS]
            if len(inputs) == 0 or not np.all(np.isfinite(inputs)):
                inputs = np.asarray(out.u, dtype=float).reshape(1, 3)
            then = [vec(u) for u in inputs[1:]]  # type: ignore[misc]
            self._flying = InputSchedule(
                np.vstack([np.asarray(out.u, dtype=float).reshape(1, 3), inputs[1:]]),
                start=plan_ns * 1e-9, h=h, valid_until=valid_until_ns * 1e-9,
            )  # fmt: skip
        return AgentOutput(
            apt=apt_to_msg(
                self.agent_id, out.apt.points, plan_ns, h, plan_ns, seq,
                shortfalls=out.shortfalls, subgoal=out.apt.subgoal,
                subgoal_final=out.apt.final,
            ),
            cmd=Command(
                stamp_ns=t_ns, seq=seq, agent_id=self.agent_id, u=vec(out.u),  # type: ignore[arg-type]
                valid_until_ns=valid_until_ns, start_ns=plan_ns if schedule else None,
                then=then,
            ),
            diag=Diag(
                stamp_ns=t_ns, seq=seq, agent_id=self.agent_id, assembly_ms=d.assembly_ms,
                solve_ms=d.solve_ms, total_ms=d.total_ms, status=d.status[:200],
                iterations=d.iterations, rung=d.rung,
                active=[a for a in d.active if a[0] >= 0],  # obstacles: negative ids
                live_rows=d.live_rows, rejected_apts=d.rejected_apts, deadlock=d.deadlock,
                neighbour_ages_ms={j: a for j, a in ages.items() if j != self.agent_id},
                gone_neighbours=sorted(j for j in gone if j in neighbours),
            ),
            plan=out,
        )  # fmt: skip

    def _hold(self, t: float, neighbours: Mapping[int, AptMsg], gone: AbstractSet[int]) -> bool:
        """Hold (announce a braking plan) until every other agent's plan has been heard, at most
        `start_wait` s after this agent's first step: a plan made without a neighbour's APT, or
        on APTs of neighbours that have not heard of it, may close in on them (under latency,
        in the packed start grid; docs/BENCHMARKS.md, "Faults"). Once it solves it never holds
        again."""
        r = self.robustness
        if self._started_at is None:
            self._started_at = t
        if self._solving:
            return False
        unheard = self.others - set(neighbours) - set(gone)
        if r.delay_handling and unheard and t - self._started_at < r.start_wait - 1e-9:
            return True
        self._solving = True
        return False

    def _hull(self, m: HullMsg) -> object:
        cached = self._hull_cache
        if cached is not None and cached[0] == m.seq and cached[1] is m:
            return cached[2]
        hull = hull_from_msg(m)
        self._hull_cache = (m.seq, m, hull)
        return hull

    def neighbour_apt(self, j: int, m: AptMsg, t_ns: int, gone: bool = False) -> APT:
        """The neighbour's APT as this agent will treat it, given its age at t_ns.

        One step old is the synchronous case. Older: keep an extra margin that grows with the
        extra age (it may have deviated from what it announced); silent past `silent_after`, or
        gone per liveliness (its process died: no need to wait for the silence): it is
        non-cooperative, gets the whole separation and is held where its vehicle brakes to.
        Without delay handling (the paper's assumption) every APT is taken as one step old and
        cooperative."""
        cached = self._points.get(j)
        if cached is None or cached[0] != m.seq:
            cached = self._points[j] = (m.seq, apt_points(m))
        r, h = self.robustness, self.config.h
        t0 = m.t0_ns * 1e-9
        # What its plan gave up of its half of our separation, we keep
        # (agents.planner.outputs.Outputs.shortfalls).
        given = m.shortfalls.get(self.agent_id)
        given_up = None if given is None else np.asarray(given, dtype=float)
        going = None if m.subgoal is None else np.asarray(m.subgoal, dtype=float)
        if not r.delay_handling:
            t0 = t_ns * 1e-9 - h
            return APT(
                m.agent_id, t0, m.h, cached[1], m.cooperative, m.margin, given_up,
                subgoal=going, final=m.subgoal_final,
            )  # fmt: skip
        extra = max(0.0, (t_ns - m.t0_ns) * 1e-9 - h)
        margin = m.margin + min(r.stale_margin_rate * extra, r.stale_margin_max)
        if m.cooperative and extra + h <= r.silent_after and not gone:
            return APT(
                m.agent_id, t0, m.h, cached[1], True, margin, given_up,
                subgoal=going, final=m.subgoal_final,
            )  # fmt: skip
        stopped = self._stopped(cached[1], m.h)
        # Silent, not gone: it may be alive and cut off, flying on and keeping to the plane it
        # draws from the last plans we exchanged; we keep to ours (collision_rows).
        announced = None if gone or not m.cooperative else cached[1]
        return APT(
            m.agent_id, t0, m.h, stopped, False, margin, given_up, announced, going,
            m.subgoal_final,
        )  # fmt: skip

    def _stopped(self, points: np.ndarray, h: float) -> np.ndarray:
        """A silent neighbour's APT as far as it can still be true: its last command expired
        COMMAND_VALID_STEPS after the APT was made and its vehicle braked to a hover (about
        v_max / 2 a_max further on); from there on it is held still."""
        hold = COMMAND_VALID_STEPS * h + self.config.v_max / (2.0 * self.config.a_max)
        if len(points) == 0 or not h > 0:
            return points.copy()
        cut = min(len(points), max(1, math.ceil(hold / h)))
        out = points.copy()
        out[cut:] = points[cut - 1]
        return out
