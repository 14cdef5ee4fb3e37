"""The per-agent distributed MPC planner: one condensed QP per step, with a fallback ladder.

A step is `Planner.plan(state, inputs) -> (outputs, state)` (`Planner.step(inputs)` keeps the
state for the shells). One job per module:

| module | job |
| --- | --- |
| `interface` | `PlanInput`, `PlanOutput`, `PlanDiagnostics` |
| `state` | `PlanState` (what a step hands the next), `StepContext`, `Posed`, `Attempt` |
| `core` | `Planner`: allocation, the step, the relinearised retry, rung 3 without a QP |
| `cost` | the cost condensed to 1/2 U'HU + f'U (`cost_matrices`), and evaluated (`cost_value`) |
| `layout` | the horizon's constants and the constraint rows' blocks and fixed sparsity |
| `limits` | velocity and acceleration limit rows and their bounds |
| `tube` | hull-face and altitude-band rows |
| `collision_rows` | collision half-spaces: validation, activation, normals, prices |
| `deadlock` | deadlock detection and the right-hand turn of the cost's target |
| `problems` | the hard and the slack QP, allocated once, and their constraint matrix |
| `ladder` | rungs 1 and 2 (OSQP taking over from DAQP on the slack rung), then rung 3 |
| `braking` | the braking plan (rung 0) and the shifted plan with a braking tail (rung 3) |
| `estimator` | the state observer, and the previous plan read by time |
| `outputs` | a plan's outputs and diagnostics: violation, shortfalls, counters |
"""

from agents.planner.collision_rows import STALE_STEPS
from agents.planner.core import Planner
from agents.planner.cost import cost_matrices, cost_value
from agents.planner.interface import PlanDiagnostics, PlanInput, PlanOutput
from agents.planner.limits import INF, limit_facets
from agents.planner.state import PlanState

__all__ = [
    "INF",
    "STALE_STEPS",
    "PlanDiagnostics",
    "PlanInput",
    "PlanOutput",
    "PlanState",
    "Planner",
    "cost_matrices",
    "cost_value",
    "limit_facets",
]
