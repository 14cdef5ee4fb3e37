"""Outputs and diagnostics: a plan's positions, velocities and APT from its inputs, the rows
it violates, what it falls short of each neighbour's separation, and the counters."""

from __future__ import annotations

import math
import time

import numpy as np

from agents.apt import APT
from agents.planner.interface import PlanDiagnostics, PlanOutput
from agents.planner.layout import Bounds, Horizon, Layout
from agents.planner.problems import Problems
from agents.planner.state import Attempt, Plan, Posed
from swarm_runtime.config.planner import PlannerConfig

COUNTERS = ("rung0", "rung1", "rung2", "rung3", "errors", "rejected_apts", "relinearised",
            "slack_backup")  # fmt: skip


def count(counters: dict[str, int], d: PlanDiagnostics) -> None:
    """Planner.counters: one rung per step; errors, rejected APTs, relinearised steps (kept
    plans of Planner._relinearised), slack solves OSQP took over from DAQP."""
    counters[f"rung{d.rung}"] += 1
    counters["errors"] += int(d.error)
    counters["rejected_apts"] += d.rejected_apts
    counters["relinearised"] += int(d.relinearised)
    counters["slack_backup"] += d.slack_backup


class Outputs:
    """The outputs of one planner's steps."""

    def __init__(
        self, agent_id: int, cfg: PlannerConfig, lay: Layout, hz: Horizon, problems: Problems
    ) -> None:
        self.agent_id, self.cfg, self.lay, self.hz, self.problems = agent_id, cfg, lay, hz, problems

    def output(
        self, t: float, x0: np.ndarray, att: Attempt, t_start: float, posed: Posed | None = None
    ) -> tuple[PlanOutput, Plan]:
        """The plan of inputs att.U from x0 at t, and the Plan the next step reads."""
        hz = self.hz
        U = att.U
        inputs = U.reshape(hz.K, 3)
        positions = x0[:3] + hz.steps * x0[3:] + (hz.pred.B_pos @ U).reshape(hz.K, 3)
        velocities = x0[3:] + (hz.pred.B_vel @ U).reshape(hz.K, 3)
        goal = None if posed is None else posed.ctx.subgoal  # where this plan was going
        final = posed is not None and bool(getattr(posed.ctx.inp.hull, "is_final", False))
        apt = APT(self.agent_id, t, hz.h, positions, subgoal=goal, final=final)
        plan = Plan(t, apt, inputs.copy(), velocities, np.array(x0, dtype=float))
        u_cmd = inputs[0].copy()
        bounds = posed.bounds if posed is not None else None
        r = self._row_values(U, bounds)
        diag = PlanDiagnostics(
            assembly_ms=posed.assembly_ms if posed is not None else 0.0,
            solve_ms=att.solve_ms,
            total_ms=(time.perf_counter() - t_start) * 1e3,
            status=att.status,
            iterations=att.iterations,
            rung=att.rung,
            active=posed.rows.active if posed is not None else (),
            live_rows=self._live_rows(bounds),
            rejected_apts=posed.rows.rejected if posed is not None else 0,
            max_violation=self._violation(r, bounds),
            slack_backup=att.slack_backup,
        )
        out = PlanOutput(
            u=u_cmd,
            apt=apt,
            positions=positions,
            velocities=velocities,
            inputs=inputs,
            diag=diag,
            shortfalls=self.shortfalls(r, posed) if att.rung == 2 else {},
        )
        return out, plan

    def unusable(self, t: float, reason: str, t_start: float) -> PlanOutput:
        """Rung 3 with nothing known at all: command nothing, publish an unusable APT."""
        K = self.hz.K
        nan = np.full((K, 3), np.nan)
        diag = PlanDiagnostics(
            assembly_ms=0.0,
            solve_ms=0.0,
            total_ms=(time.perf_counter() - t_start) * 1e3,
            status=f"fallback: {reason}; no state",
            iterations=0,
            rung=3,
            active=(),
            live_rows=0,
            rejected_apts=0,
            max_violation=math.nan,
        )
        t_apt = t if math.isfinite(t) else 0.0
        apt = APT(self.agent_id, t_apt, self.hz.h, nan)
        return PlanOutput(
            np.zeros(3), apt, nan, nan.copy(), np.zeros(self.hz.n).reshape(K, 3), diag
        )

    def _row_values(self, U: np.ndarray, bounds: Bounds | None) -> np.ndarray | None:
        """A U for the returned plan (None without rows or a finite plan): one product shared
        by the violation check and the shortfalls."""
        if bounds is None or not np.all(np.isfinite(U)):
            return None
        return self.problems.A_dense @ U

    @staticmethod
    def _violation(r: np.ndarray | None, bounds: Bounds | None) -> float:
        """The plan's worst violation of the rows imposed (m, or the row's scaled units)."""
        if r is None or bounds is None:
            return math.nan
        with np.errstate(invalid="ignore"):
            worst = max(float(np.max(bounds.l - r)), float(np.max(r - bounds.u)), 0.0)
        return worst

    @staticmethod
    def _live_rows(bounds: Bounds | None) -> int:
        if bounds is None:
            return 0
        return int(np.count_nonzero(np.isfinite(bounds.l) | np.isfinite(bounds.u)))

    def shortfalls(self, r: np.ndarray | None, posed: Posed | None) -> dict[int, np.ndarray]:
        """How far (m) each planned point falls short of its half of a neighbour's separation.

        On the slack rung an agent may give up part of its half of a separation; a neighbour
        that keeps only its own half would then plan closer than r'_min. Sent with the APT, the
        shortfall makes that neighbour keep as much more at the same times on its next step (a
        squeeze lasts longer than a step), so the pair's plans add up to r'_min again; bounded
        by r'_min / 2, where the neighbour keeps it all.
        """
        if r is None or posed is None or not self.cfg.shortfall_margin:
            return {}
        rows, K = posed.rows, self.hz.K
        ids = rows.ids
        if ids.size == 0:
            return {}
        coll = slice(self.lay.coll.start, self.lay.coll.start + ids.size * K)
        low = posed.bounds.l[coll]
        with np.errstate(invalid="ignore"):
            gap = (low - r[coll]) / rows.scale[: low.size] - self.cfg.constraint_backoff
        gap = np.where(np.isfinite(low), gap, 0.0).reshape(ids.size, K)
        # Only what falls short of our own half: the neighbour's own shortfall that we were
        # asked to carry on top and could not is its deficit, not ours. Counted in, a boxed
        # pair echoed each deficit back to the other, which could carry it no better, and the
        # requests grew step by step in a crowd (a generated bottleneck: 9 planned pairs short).
        gap = np.clip(gap - rows.given, 0.0, 0.5 * self.cfg.r_safe)
        out: dict[int, np.ndarray] = {}
        for j, g in zip(ids, gap, strict=True):  # a silent one's two pairs: the larger
            if j >= 0 and g.max() > 0:
                out[int(j)] = np.maximum(out[int(j)], g) if int(j) in out else g
        return out
