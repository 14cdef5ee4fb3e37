"""The planner as a system (after Drake's): `Planner.plan(state, inputs) -> (outputs, state)`,
one condensed QP per step through the ladder, and `Planner.step(inputs)`, which keeps the state
for the shells. A step never raises: any exception lands on rung 3, named in the status.
Before the ladder, an agent's first step after a (re)start only announces a braking plan (rung
0, PlannerConfig.announce_first_step): its neighbours hear where it is before it moves.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from agents.planner import deadlock
from agents.planner.braking import Braking
from agents.planner.collision_rows import Collisions, matched_plans
from agents.planner.cost import cost_matrices, linear_term
from agents.planner.estimator import estimate, first_state, own_apt, own_now
from agents.planner.interface import PlanInput, PlanOutput
from agents.planner.ladder import Ladder
from agents.planner.layout import Bounds, Horizon, Layout
from agents.planner.limits import velocity_bounds
from agents.planner.outputs import COUNTERS, Outputs, count
from agents.planner.problems import Problems
from agents.planner.state import Attempt, PlanState, Posed, StepContext
from agents.planner.tube import Tube
from swarm_runtime.config.planner import PlannerConfig


class Planner:
    """One agent's DMPC planner: allocate once, then `step()` every h seconds (or `plan()` on
    a state of one's own)."""

    def __init__(self, agent_id: int, config: PlannerConfig, max_hull_faces: int = 16) -> None:
        self.agent_id = int(agent_id)
        self.cfg = config
        self.hz = Horizon.of(config)
        self.K, self.h, self.n = self.hz.K, self.hz.h, self.hz.n
        self.H, self.F_z = cost_matrices(self.hz.pred, config)
        self.lay = Layout(self.hz.pred, config, max_hull_faces)
        self.problems = Problems(self.lay, self.H, config)
        self.tube = Tube(config, self.lay, self.hz)
        self.collisions = Collisions(self.agent_id, config, self.lay, self.hz)
        self.braking = Braking(config, self.lay, self.hz)
        self.ladder = Ladder(config, self.hz, self.problems, self.braking)
        self.outputs = Outputs(self.agent_id, config, self.lay, self.hz, self.problems)
        self.r_safe = config.r_safe
        self.state = PlanState.initial(self.lay.values)
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan (own APT, inputs, last hull): the next step is a first step.
        The matrix entries are kept: the solvers hold them, and the rows they belong to are
        rewritten before they bind again."""
        self.state = PlanState.initial(self.state.values)
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)

    # ---------------------------------------------------------------- the step

    def step(self, inp: PlanInput) -> PlanOutput:
        """Plan one step from the planner's own state, keep the new one, count the step."""
        out, self.state = self.plan(self.state, inp)
        count(self.counters, out.diag)
        return out

    def plan(self, state: PlanState, inp: PlanInput) -> tuple[PlanOutput, PlanState]:
        """One step from `state`: the plan and the state the next step starts from. Never
        raises: a failure anywhere ends on rung 3 with its reason."""
        t_start = time.perf_counter()
        try:
            out, new = self._plan(state, inp, t_start)
        except Exception as exc:  # the ladder's last rung catches everything, by design
            out, new = self._safe_fallback(
                state, inp, t_start, f"error: {type(exc).__name__}: {exc}"
            )
        newest = None if new.plan is None or new.plan is state.plan else new.plan.apt
        return out, replace(new, published=matched_plans(new.published, newest, inp.neighbours))

    def _plan(
        self, state: PlanState, inp: PlanInput, t_start: float
    ) -> tuple[PlanOutput, PlanState]:
        """The step: estimate, rung 0 or assemble, solve, and relinearise when it may help."""
        t = float(inp.t)
        x0 = np.asarray(inp.state, dtype=float).reshape(6)
        if not (math.isfinite(t) and np.all(np.isfinite(x0))):
            return self._fallback(state, t, None, t_start, "non-finite state or time")
        x0, filtered = estimate(self.cfg, state.plan, state.filtered, t, x0, inp.flown_by_time)
        state = replace(state, filtered=filtered)
        if (state.plan is None and self.cfg.announce_first_step) or inp.hold:
            note = "waiting for every neighbour's plan" if inp.hold else "first step"
            return self._announce(state, t, x0, f"{note}: announcing a braking plan", t_start)
        ctx = self._assemble(state, inp, t, x0, t_start)
        out, new, noncoop = self._solve(state, ctx)
        if (
            out.diag.rung == 2
            and noncoop
            and self.cfg.noncooperative_relinearise
            and bool(getattr(inp.hull, "outside", False))
        ):
            return self._relinearised(state, ctx, out, new)
        return out, new

    def _announce(
        self, state: PlanState, t: float, x0: np.ndarray, note: str, t_start: float
    ) -> tuple[PlanOutput, PlanState]:
        """Rung 0: a braking plan, announced without solving."""
        U = self.braking.braking_plan(x0, np.zeros((0, 3))).ravel()
        out, plan = self.outputs.output(t, x0, Attempt(U, 0, note), t_start)
        return out, replace(state, plan=plan, last_u=out.u)

    def _assemble(
        self, state: PlanState, inp: PlanInput, t: float, x0: np.ndarray, t_start: float
    ) -> StepContext:
        """Everything before the collision rows: free response, own APT, limit and tube rows."""
        u_prev = np.asarray(inp.u_prev, dtype=float).reshape(3)
        if not np.all(np.isfinite(u_prev)):
            u_prev = state.last_u
        P0 = x0[:3] + self.hz.steps * x0[3:]  # free response p_1..p_K (zero input)
        own = own_apt(state.plan, self.hz, t, P0)
        l, u = self.lay.l0.copy(), self.lay.u0.copy()
        velocity_bounds(l, u, self.lay, self.cfg, x0[3:], inp.speed_limit)
        tube = self.tube.rows(inp.hull, t, x0, P0, Bounds(l, u), state)
        band = float(inp.hull.z_max) - float(inp.hull.z_min)
        neighbours = [*inp.neighbours, *self.collisions.obstacle_apts(inp.hull)]
        goal = deadlock.target(self.cfg, state.deadlock, x0, tube.subgoal)
        return StepContext(
            inp=inp,
            t=t,
            t_start=t_start,
            x0=x0,
            P0=P0,
            own=own,
            f=linear_term(self.F_z, x0, goal, u_prev),
            bounds=Bounds(l, u),
            band=band if math.isfinite(band) else None,
            neighbours=neighbours,
            hull_note=tube.note,
            subgoal=np.asarray(tube.subgoal, dtype=float),
            versions=(
                state.versions.after(neighbours, t, own)
                if self.cfg.activation_drift
                else state.versions
            ),
            published=state.published,
            values=tube.values,
            hull_key=tube.key,
            tube_dirty=tube.dirty,
        )

    def _solve(
        self, state: PlanState, ctx: StepContext, noncoop_from_now: bool = False
    ) -> tuple[PlanOutput, PlanState, bool]:
        """The collision rows on top of `ctx`, the ladder, the outputs: the plan, the state
        after it, and whether a non-cooperative neighbour's rows were among those imposed."""
        l = ctx.bounds.l.copy()
        rows = self.collisions.rows(ctx, own_now(state.plan, ctx.t, ctx.x0), l, noncoop_from_now)
        bounds = Bounds(l, ctx.bounds.u)
        self.problems.hold(rows.values)
        assembly_ms = (time.perf_counter() - ctx.t_start) * 1e3
        posed = Posed(ctx, bounds, rows, ctx.tube_dirty or rows.written, assembly_ms)
        attempt = self.ladder.solve(posed, state.plan)
        out, plan = self.outputs.output(ctx.t, ctx.x0, attempt, ctx.t_start, posed)
        stuck = state.deadlock
        if attempt.rung in (1, 2) and np.all(np.isfinite(plan.apt.points[-1])):

            def blocked() -> bool:
                return deadlock.in_the_way(
                    self.cfg, ctx.x0, ctx.subgoal, ctx.neighbours, rows.ids, ctx.t
                )

            stuck = deadlock.update(self.cfg, stuck, plan.apt.points[-1], ctx.subgoal, blocked)
        out = replace(out, diag=replace(out.diag, deadlock=stuck.level))
        new = replace(
            state,
            plan=plan,
            last_u=out.u,
            hull_key=ctx.hull_key,
            values=rows.values,
            last_qp=(ctx.f, bounds),
            deadlock=stuck,
            versions=ctx.versions,
        )
        return out, new, rows.noncoop

    def _relinearised(
        self, state: PlanState, ctx: StepContext, out: PlanOutput, new: PlanState
    ) -> tuple[PlanOutput, PlanState]:
        """The slack rung once more, the non-cooperative neighbours' rows linearised along their
        direction to our current position; the plan that violates its rows less is kept.
        Only when the agent is outside its tube (the hull says so): there the tube gives way.
        The second solve starts from the same state and context as the first.

        A non-cooperative neighbour's rows keep the whole separation on our side, so any
        direction gives a valid half-space. The usual one (from the previous plan) holds the
        side the last plan passed on: an agent that backed off to let a neighbour by, which then
        froze where it was, stays locked on that side even when the way past it is free and the
        tube closes in behind. Inside the tube the held side is kept: a neighbour silent because
        its APTs were lost is still flying, not where its last APT stops, and a side picked
        against where it would have stopped can be the one it flies into. The cases behind both
        rules: docs/BENCHMARKS.md, "Faults"."""
        alt, alt_state, _ = self._solve(state, ctx, noncoop_from_now=True)
        better = alt.diag.rung in (1, 2) and alt.diag.max_violation < out.diag.max_violation - 1e-4
        backups = out.diag.slack_backup + alt.diag.slack_backup
        if not better:
            return replace(out, diag=replace(out.diag, slack_backup=backups)), new
        diag = replace(
            alt.diag,
            assembly_ms=out.diag.assembly_ms,
            solve_ms=out.diag.solve_ms + alt.diag.solve_ms,
            iterations=out.diag.iterations + alt.diag.iterations,
            status=f"{alt.diag.status}; non-cooperative rows from the current position",
            slack_backup=backups,
            relinearised=True,
        )
        return replace(alt, diag=diag), alt_state

    # ---------------------------------------------------------------- rung 3

    def _fallback(
        self, state: PlanState, t: float, x0: np.ndarray | None, t_start: float, reason: str
    ) -> tuple[PlanOutput, PlanState]:
        """Rung 3 without a QP: the previous plan shifted, then brake within the limits."""
        if x0 is None:
            x0 = first_state(state.plan)
        if x0 is None:  # nothing known at all: command nothing, publish an unusable APT
            return self.outputs.unusable(t, reason, t_start), replace(state, last_u=np.zeros(3))
        if not math.isfinite(t):
            t = (state.plan.t + self.h) if state.plan is not None else 0.0
        U = self.braking.fallback_inputs(state.plan, x0, t)
        out, plan = self.outputs.output(t, x0, Attempt(U, 3, f"fallback: {reason}"), t_start)
        return out, replace(state, plan=plan, last_u=out.u)

    def _safe_fallback(
        self, state: PlanState, inp: PlanInput, t_start: float, reason: str
    ) -> tuple[PlanOutput, PlanState]:
        """Rung 3 reached through an exception: re-read only what is certainly usable. The
        state the step started from is the one the fallback builds on."""
        try:
            t = float(inp.t)
        except Exception:
            t = math.nan
        try:
            x0 = np.asarray(inp.state, dtype=float).reshape(6)
            x0 = x0 if np.all(np.isfinite(x0)) else None
        except Exception:
            x0 = None
        try:
            out, new = self._fallback(state, t, x0, t_start, reason)
        except Exception as exc:  # pragma: no cover - last resort, keeps the contract
            out, new = self._fallback(state, math.nan, None, t_start, f"{reason}; {exc}")
        return replace(out, diag=replace(out.diag, error=True)), new

    # ---------------------------------------------------------------- inspection

    def export_qp(
        self, state: PlanState | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last hard QP of `state` (the planner's own by default) as plain arrays
        (H, f, G, l, u), live rows only: for comparisons."""
        state = self.state if state is None else state
        if state.last_qp is None:
            raise RuntimeError("no step assembled yet")
        f, bounds = state.last_qp
        self.problems.hold(state.values)
        live = np.isfinite(bounds.l) | np.isfinite(bounds.u)
        A = self.problems.A_dense
        return self.H.copy(), f.copy(), A[live].copy(), bounds.l[live], bounds.u[live]
