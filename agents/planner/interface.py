"""The planner's inputs and outputs: what a step is given and what it returns."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.apt import APT
from swarm_runtime.geometry import HullConstraint


@dataclass(frozen=True)
class PlanInput:
    t: float  # run time of this planning step (s)
    state: np.ndarray  # (6,) measured [p; v]
    hull: HullConstraint
    neighbours: Sequence[APT]  # latest APTs of neighbours (any age)
    u_prev: np.ndarray  # (3,) input applied over the previous step
    # Announce a braking plan (rung 0) instead of solving: the agent has not heard from every
    # neighbour since it (re)started (agents.runner.AgentRunner).
    hold: bool = False
    # The speed limit of this step (m/s) when lower than v_max: an agent that cannot keep up
    # slows down (agents.lead). None: v_max.
    speed_limit: float | None = None
    # The previous plan is flown by time (wall-clock command schedules, agents.runner): the
    # state observer may compare with it between two of its steps. False: only at its steps
    # (a vehicle whose own controller follows the plan's setpoints does not fly it exactly).
    flown_by_time: bool = False


@dataclass(frozen=True)
class PlanDiagnostics:
    assembly_ms: float
    solve_ms: float
    total_ms: float
    status: str  # solver status text (with the reason when a rung was skipped)
    iterations: int
    rung: int  # 0 first-step announcement, 1 hard QP, 2 slack QP, 3 shifted plan + braking
    active: tuple[tuple[int, int], ...]  # (neighbour id, k_risk 1-based) of imposed neighbours
    live_rows: int  # constraint rows with a finite bound this step
    rejected_apts: int  # APTs refused by check_apt this step
    max_violation: float  # of the returned plan against the rows imposed this step
    # What Planner.counters tallies beyond the rung: the step raised (and ended on rung 3),
    # how many slack solves DAQP failed and OSQP took over (agents.planner.ladder), and whether
    # the plan kept is the relinearised one (agents.planner.core, Planner._relinearised).
    error: bool = False
    slack_backup: int = 0
    relinearised: bool = False
    deadlock: int = 0  # the deadlock's level after this step (agents.planner.deadlock); 0: none


@dataclass(frozen=True)
class PlanOutput:
    u: np.ndarray  # (3,) command over [t, t+h)
    apt: APT  # own APT: t0 = t, points = planned p_1..p_K
    positions: np.ndarray  # (K, 3)
    velocities: np.ndarray  # (K, 3)
    inputs: np.ndarray  # (K, 3)
    diag: PlanDiagnostics
    # Neighbour id -> (K,) how far (m) each planned point falls short of its half of their
    # separation (slack rung only; sent with the APT, see agents.planner.outputs.shortfalls).
    shortfalls: dict[int, np.ndarray] = field(default_factory=dict)
