"""The planner's state between steps, and what one step assembles before its collision rows.

After Drake's systems, a step is `Planner.plan(state, inputs) -> (outputs, state)`: a PlanState
is everything a step reads from the steps before it, and is never changed in place (a step
returns a new one). A retry is a second call on the same state and StepContext.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.apt import APT
from agents.planner.collision_rows import ImposedRows, Versions
from agents.planner.deadlock import Deadlock
from agents.planner.interface import PlanInput
from agents.planner.layout import Bounds


@dataclass(frozen=True)
class Plan:
    """A plan as returned: made at t, its points p_1..p_K (the APT), velocities and inputs."""

    t: float
    apt: APT
    inputs: np.ndarray  # (K, 3)
    velocities: np.ndarray  # (K, 3)
    start: np.ndarray | None = None  # (6,) the state it was made from, at t


@dataclass(frozen=True)
class PlanState:
    """What one step hands the next."""

    plan: Plan | None  # the previous plan; None before a first step
    last_u: np.ndarray  # (3,) the previous command: u_prev when the input's is not finite
    filtered: int  # measurements folded into the estimate since the last reset (estimator)
    hull_key: tuple[bytes, int] | None  # the hull faces `values` holds (tube)
    # The constraint matrix's COO value buffer as the last step wrote it (layout order). Rows
    # a step does not impose keep their last entries, with infinite bounds.
    values: np.ndarray
    last_qp: tuple[np.ndarray, Bounds] | None  # (f, bounds) of the last QP: Planner.export_qp
    # detection's window and level (agents.planner.deadlock)
    deadlock: Deadlock = field(default_factory=Deadlock)
    # the neighbours' and our own last two plans, for the activation drift (collision_rows)
    versions: Versions = field(default_factory=Versions)
    # our published plans a stale neighbour may still be drawing its planes from
    # (collision_rows.matched_plans), oldest first
    published: tuple[APT, ...] = ()

    @classmethod
    def initial(cls, values: np.ndarray) -> PlanState:
        """A first step's state: no plan, no hull, the matrix entries `values`."""
        return cls(None, np.zeros(3), 0, None, values, None)


@dataclass(frozen=True)
class StepContext:
    """One step up to its collision rows: the estimate, the free response, the limit and tube
    rows. Solving it (agents.planner.core) adds the collision rows and runs the ladder."""

    inp: PlanInput
    t: float
    t_start: float  # perf_counter at the step's start: the time budget counts from it
    x0: np.ndarray  # (6,) the estimated state the plan starts from
    P0: np.ndarray  # (K, 3) free response p_1..p_K (zero input)
    own: np.ndarray  # (K, 3) p_bar_i: our previous plan at t+h..t+Kh
    f: np.ndarray  # (3K,) linear cost term
    bounds: Bounds  # limit and tube rows; collision rows as in the layout's l0/u0
    band: float | None  # height of the altitude band (None: unbounded)
    neighbours: Sequence[APT]  # the neighbours' APTs and the hull's moving obstacles
    hull_note: str
    subgoal: np.ndarray  # (3,) the hull's sub-goal (the cost's target may be moved off it)
    versions: Versions  # the plans' versions with this step's (PlanState.versions after it)
    published: tuple[APT, ...]  # PlanState.published
    values: np.ndarray  # the value buffer with this step's hull faces
    hull_key: tuple[bytes, int]
    tube_dirty: bool  # `values` has new hull faces


@dataclass(frozen=True)
class Posed:
    """A StepContext with one solve's collision rows: the QP the ladder solves."""

    ctx: StepContext
    bounds: Bounds  # the context's, with the collision rows' lower bounds
    rows: ImposedRows
    a_dirty: bool  # entries changed this step: the hard QP is handed the matrix
    assembly_ms: float


@dataclass(frozen=True)
class Attempt:
    """What a step made of its problem: the inputs it returns and how it found them."""

    U: np.ndarray  # (3K,)
    rung: int
    status: str
    solve_ms: float = 0.0
    iterations: int = 0
    slack_backup: int = 0  # slack solves OSQP took over from DAQP
