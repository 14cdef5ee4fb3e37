"""The solve ladder (docs/METHOD.md, "The step"): (1) the hard QP; (2) the same QP with penalised
slack on every tube and collision row (agents.qp.SoftRows), OSQP taking over when DAQP fails on
it; (3) the previous plan shifted by one step with a braking tail (agents.planner.braking)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from agents.planner.braking import Braking
from agents.planner.estimator import shifted_inputs
from agents.planner.layout import Bounds, Horizon
from agents.planner.problems import Problems
from agents.planner.state import Attempt, Plan, Posed
from agents.qp import QPResult, QPSolver
from swarm_runtime.config.planner import PlannerConfig


def remaining(t_start: float, budget: float) -> float:
    """Seconds left of the step's time budget."""
    return budget - (time.perf_counter() - t_start)


@dataclass
class _Climb:
    """One climb of the ladder: its result so far and what it cost."""

    result: QPResult | None = None
    rung: int = 1
    solve_ms: float = 0.0
    iterations: int = 0
    slack_backup: int = 0
    statuses: list[str] = field(default_factory=list)

    def took(self, result: QPResult, t_solve: float, status: str) -> None:
        self.result = result
        self.solve_ms += (time.perf_counter() - t_solve) * 1e3  # update (refactorisation) included
        self.iterations += result.iterations
        self.statuses.append(status)


class Ladder:
    """The ladder of one planner."""

    def __init__(
        self, cfg: PlannerConfig, hz: Horizon, problems: Problems, braking: Braking
    ) -> None:
        self.cfg, self.hz, self.problems, self.braking = cfg, hz, problems, braking
        self.budget = cfg.time_budget_ms * 1e-3

    def solve(self, posed: Posed, plan: Plan | None) -> Attempt:
        """Climb the ladder on `posed` from the previous plan `plan` (the warm start)."""
        ctx = posed.ctx
        warm = shifted_inputs(plan, self.hz, ctx.t)
        climb = _Climb()
        if remaining(ctx.t_start, self.budget) <= 0:
            climb.statuses.append("assembly over time budget")
            climb.rung = 3
        elif bool(getattr(ctx.inp.hull, "outside", False)):
            climb.statuses.append("hull outside: tube rows softened")
        else:
            self._hard(posed, warm, climb)
        if climb.rung < 3 and (climb.result is None or not climb.result.ok):
            climb.rung = 2
            left = remaining(ctx.t_start, self.budget)
            if left > 0:
                self._slack(posed, warm, left, climb)
        result = climb.result
        if result is None or not result.ok or time.perf_counter() - ctx.t_start > self.budget:
            over = time.perf_counter() - ctx.t_start > self.budget
            reason = "over time budget" if over else "QP failed"
            U = self.braking.fallback_inputs(plan, ctx.x0, ctx.t)
            status = "fallback: " + "; ".join([*climb.statuses, reason])
            return self._attempt(U, 3, status, climb)
        status = "; ".join(s for s in [*climb.statuses, ctx.hull_note] if s)
        return self._attempt(result.x[: self.hz.n], climb.rung, status, climb)

    @staticmethod
    def _attempt(U: np.ndarray, rung: int, status: str, climb: _Climb) -> Attempt:
        return Attempt(U, rung, status, climb.solve_ms, climb.iterations, climb.slack_backup)

    def _hard(self, posed: Posed, warm: np.ndarray, climb: _Climb) -> None:
        """Rung 1: the hard QP, handed the matrix only when the step changed its entries."""
        p, ctx = self.problems, posed.ctx
        t_solve = time.perf_counter()
        Ax = p.A.data if posed.a_dirty else None
        b = posed.bounds
        p.hard.update(q=ctx.f, l=b.l, u=b.u, Ax=Ax, A_dense=p.A_dense)
        p.hard.warm_start(warm)
        result = p.hard.solve(remaining(ctx.t_start, self.budget))
        climb.took(result, t_solve, result.status)

    def _slack(self, posed: Posed, warm: np.ndarray, left: float, climb: _Climb) -> None:
        """Rung 2: the same rows, tube and collision rows relaxed by penalised slack >= 0.

        The slack problem is always feasible, yet an active-set solver can cycle on it: a
        degenerate set of soft rows (a crowd's separations and the hull's faces meeting at one
        point) took DAQP past its iteration limit from a warm and from a cold start alike, and
        the step fell to the fallback, whose plan flew the agent out of the tube (a generated
        start of 30 agents). OSQP's splitting method does not cycle: it solves that problem in
        a few hundred iterations, so it takes over when DAQP fails, in the time that is left.
        """
        ctx, b = posed.ctx, posed.bounds
        t_solve = time.perf_counter()
        result = self._solve_soft(self.problems.slack, ctx.f, b, warm, left)
        if not result.ok and self.cfg.solver != "osqp":
            left = remaining(ctx.t_start, self.budget)
            if left > 0:
                backup = self._solve_soft(self.problems.slack_backup(), ctx.f, b, warm, left)
                climb.slack_backup += 1
                result = QPResult(
                    x=backup.x,
                    ok=backup.ok,
                    status=f"{result.status}; osqp {backup.status}",
                    iterations=result.iterations + backup.iterations,
                    solve_ms=result.solve_ms + backup.solve_ms,
                )
        climb.took(result, t_solve, f"slack: {result.status}")

    def _solve_soft(
        self, solver: QPSolver, f: np.ndarray, bounds: Bounds, warm: np.ndarray, left: float
    ) -> QPResult:
        p = self.problems
        solver.update(q=f, l=bounds.l, u=bounds.u, Ax=p.A.data, A_dense=p.A_dense)
        solver.warm_start(warm)
        return solver.solve(left)
