"""The per-agent distributed MPC planner: one condensed QP per step, with a fallback ladder.

Decision variable U = [u_0; ...; u_{K-1}] (3K). Cost (docs/METHOD.md, "Cost") with sub-goal g:

    F = sum_{k<K} W_k |p_k - g|^2 + W_K |p_K - g|^2 + W_u sum |u_k|^2
        + W_d (|u_0 - u_prev|^2 + sum_{k>=1} |u_k - u_{k-1}|^2)

condensed to 1/2 U'HU + f'U with H constant and f = F_z [x0; g; u_prev]. Constraint rows, in this
order and allocated once for the life of the planner (fixed sparsity; unused rows get infinite
bounds): velocity limits, acceleration limits, altitude band (lower, upper), hull faces
(max_hull_faces x K), collision half-spaces (max_neighbours x K).

Ladder: (1) the hard QP; (2) the same QP with penalised slack on every tube and collision row (a
second problem, also allocated once; see agents.qp.SoftRows); (3) the previous plan shifted by one
step with a braking tail. A step never raises: any exception lands on rung 3, named in the status.
Before the ladder, an agent's first step after a (re)start only announces a braking plan (rung 0,
PlannerConfig.announce_first_step): its neighbours hear where it is before it moves.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.spatial import HalfspaceIntersection

from agents.apt import APT, check_apt, evaluate_apts, shortfalls_at
from agents.collision import (
    fallback_normals,
    halfspaces,
    held_directions,
    risk_activation,
    scaled_distance,
)
from agents.model import Prediction, double_integrator, prediction_matrices, rollout
from agents.qp import QPResult, QPSettings, QPSolver, SoftRows, make_solver
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.geometry import HullConstraint

INF = np.inf
STALE_STEPS = 1.5  # a neighbour's APT older than this many steps is stale (synchronous: 1)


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


@dataclass(frozen=True)
class _Retry:
    """What a step assembled before its collision rows: to solve it once more (_relinearised)."""

    inp: PlanInput
    t: float
    x0: np.ndarray
    own: np.ndarray
    P0: np.ndarray
    f: np.ndarray
    l: np.ndarray  # lower bounds, as the first solve had them
    u: np.ndarray
    band: float | None
    hull_note: str
    t_start: float
    assembly_ms: float


@dataclass(frozen=True)
class PlanOutput:
    u: np.ndarray  # (3,) command over [t, t+h)
    apt: APT  # own APT: t0 = t, points = planned p_1..p_K
    positions: np.ndarray  # (K, 3)
    velocities: np.ndarray  # (K, 3)
    inputs: np.ndarray  # (K, 3)
    diag: PlanDiagnostics
    # Neighbour id -> (K,) how far (m) each planned point falls short of its half of their
    # separation (slack rung only; sent with the APT, see Planner._shortfalls).
    shortfalls: dict[int, np.ndarray] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# Limit shapes


def limit_facets(shape: str, facets_around_z: int) -> tuple[np.ndarray, float]:
    """Facet normals D (n, 3) and offset rho so that {x : D x <= rho} lies inside the unit ball.

    "box" is the per-axis box (D = [I; -I], rho = 1, which contains the ball rather than lying in
    it: the per-axis reading of the limits). "polytope" uses rings of facets at elevations 0 and
    +-45 degrees plus the two caps, scaled so every vertex is on or inside the unit sphere.
    """
    if shape == "box":
        return np.vstack([np.eye(3), -np.eye(3)]), 1.0
    n = facets_around_z
    normals = []
    for elev, phase in ((0.0, 0.0), (math.pi / 4, math.pi / n), (-math.pi / 4, math.pi / n)):
        for j in range(n):
            az = 2 * math.pi * j / n + phase
            normals.append(
                [math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)]
            )
    normals += [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]
    D = np.array(normals)
    hs = HalfspaceIntersection(np.hstack([D, -np.ones((D.shape[0], 1))]), np.zeros(3))
    rho = 1.0 / float(np.max(np.linalg.norm(hs.intersections, axis=1)))
    return D, rho


# --------------------------------------------------------------------------------------------
# Cost


def cost_matrices(pred: Prediction, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """H (3K x 3K) and F_z (3K x 12) with f = F_z [x0; g; u_prev], cost = 1/2 U'HU + f'U + c."""
    K = pred.K
    n = 3 * K
    w = np.full(n, cfg.w_stage)
    w[-3:] = cfg.w_terminal
    Bw = pred.B_pos.T * w  # B_pos' W_pos
    R = np.eye(n) - np.eye(n, k=-3)  # (R U)_0 = u_0, (R U)_k = u_k - u_{k-1}
    H = 2.0 * (Bw @ pred.B_pos + cfg.w_u * np.eye(n) + cfg.w_d * R.T @ R)
    S = np.tile(np.eye(3), (K, 1))  # stacks g over the horizon
    F_x = 2.0 * Bw @ pred.A_pos
    F_g = -2.0 * Bw @ S
    F_u = -2.0 * cfg.w_d * R.T[:, :3]
    return 0.5 * (H + H.T), np.hstack([F_x, F_g, F_u])


def cost_value(
    U: np.ndarray, x0: np.ndarray, g: np.ndarray, u_prev: np.ndarray, cfg: PlannerConfig
) -> float:
    """F evaluated directly from a rollout (the reference the condensed cost is tested against)."""
    P, _ = rollout(x0, U, cfg.h)
    inputs = np.asarray(U, float).reshape(-1, 3)
    err = np.sum((P - g) ** 2, axis=1)
    diffs = np.diff(np.vstack([u_prev, inputs]), axis=0)
    return float(
        cfg.w_stage * err[:-1].sum()
        + cfg.w_terminal * err[-1]
        + cfg.w_u * np.sum(inputs**2)
        + cfg.w_d * np.sum(diffs**2)
    )


# --------------------------------------------------------------------------------------------
# Constraint layout: fixed sparsity, values written into a COO buffer and gathered to CSC order


class _Layout:
    """Row blocks and entry templates of the constraint matrix, built once per planner."""

    def __init__(self, pred: Prediction, cfg: PlannerConfig, max_faces: int) -> None:
        K, n = pred.K, 3 * pred.K
        self.K, self.n, self.M, self.N = K, n, max_faces, cfg.max_neighbours
        self.Dv, self.rho_v = limit_facets(cfg.limit_shape, cfg.polytope_facets)
        self.box = cfg.limit_shape == "box"
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        vals: list[np.ndarray] = []
        r0 = 0

        def add(block: np.ndarray) -> int:
            nonlocal r0
            coo = sp.coo_matrix(block)
            rows.append(coo.row + r0)
            cols.append(coo.col)
            vals.append(coo.data)
            start = r0
            r0 += block.shape[0]
            return start

        theta_v, theta_u = np.array(cfg.theta_v), np.array(cfg.theta_u)
        self.vel_rows = self._limit_matrix(pred.B_vel, theta_v)
        self.acc_rows = self._limit_matrix(np.eye(n), theta_u)
        self.r_vel = add(self.vel_rows)
        self.r_acc = add(self.acc_rows)
        Bz = pred.B_pos[2::3]
        self.r_alt_lo = add(Bz)
        self.r_alt_hi = add(Bz)
        n_static = int(sum(v.size for v in vals))
        # Hull and collision blocks: templates of one face / one neighbour slot, tiled.
        self.hull_t = self._template(pred, axes=(0, 1))
        self.coll_t = self._template(pred, axes=(0, 1, 2))
        self.r_hull = r0
        for m in range(max_faces):
            rows.append(self.hull_t[0] + r0 + m * K)
            cols.append(self.hull_t[1])
            vals.append(self.hull_t[3] * (1.0 if m % 2 == 0 else -1.0))
        r0 += max_faces * K
        self.r_coll = r0
        for s in range(self.N):
            rows.append(self.coll_t[0] + r0 + s * K)
            cols.append(self.coll_t[1])
            vals.append(self.coll_t[3] / math.sqrt(3.0))
        r0 += self.N * K
        self.m = r0
        self.rows, self.cols = np.concatenate(rows), np.concatenate(cols)
        self.values = np.concatenate(vals)
        self.hull_slice = slice(n_static, n_static + max_faces * self.hull_t[0].size)
        self.coll_start = self.hull_slice.stop
        self.coll_len = self.coll_t[0].size

    def _limit_matrix(self, M: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Rows of the velocity/acceleration limits acting on U: Theta x_k (box) or D Theta x_k."""
        K = self.K
        scaled = M * np.tile(theta, K)[:, None]
        if self.box:
            return scaled
        return np.kron(np.eye(K), self.Dv) @ scaled

    @staticmethod
    def _template(pred: Prediction, axes: tuple[int, ...]) -> tuple[np.ndarray, ...]:
        """Entries of one row group (K rows): local row k, column, axis, B_pos coefficient."""
        K = pred.K
        r, c, a, v = [], [], [], []
        for k in range(K):
            for m in range(k + 1):
                for ax in axes:
                    r.append(k)
                    c.append(3 * m + ax)
                    a.append(ax)
                    v.append(pred.B_pos[3 * k + ax, 3 * m + ax])
        return np.array(r), np.array(c), np.array(a), np.array(v)

    def csc(self) -> tuple[sp.csc_matrix, np.ndarray]:
        """CSC matrix of the pattern and the permutation from the COO buffer to CSC data order.

        Tagging every entry with its COO position and letting scipy sort them gives the gather
        index once; each step then costs one `values[perm]`.
        """
        shape = (self.m, self.n)
        tag_values = np.arange(1, self.rows.size + 1, dtype=float)
        tag = sp.csc_matrix((tag_values, (self.rows, self.cols)), shape=shape)
        tag.sort_indices()
        perm = tag.data.astype(np.intp) - 1
        A = sp.csc_matrix((self.values[perm], tag.indices.copy(), tag.indptr.copy()), shape=shape)
        return A, perm


@dataclass
class _Bounds:
    l: np.ndarray
    u: np.ndarray


class Planner:
    """One agent's DMPC planner: allocate once, then `step()` every h seconds."""

    def __init__(self, agent_id: int, config: PlannerConfig, max_hull_faces: int = 16) -> None:
        self.agent_id = int(agent_id)
        self.cfg = config
        self.K, self.h = config.K, config.h
        self.n = 3 * self.K
        self.pred = prediction_matrices(self.h, self.K)
        self.H, self.F_z = cost_matrices(self.pred, config)
        self.lay = _Layout(self.pred, config, max_hull_faces)
        self.r_safe = config.r_safe
        self.backoff = config.constraint_backoff
        tm = config.tube_margin
        self.tube_margin = config.eps if tm == "eps" else float(tm)
        self._kh = self.h * np.arange(self.K + 1)  # offsets of t, t+h, ..., t+Kh
        self._steps = np.arange(1, self.K + 1)[:, None] * self.h
        self._setup_static_bounds()
        self._setup_problems()
        self.reset()

    # ---------------------------------------------------------------- allocation

    def _setup_static_bounds(self) -> None:
        lay, cfg = self.lay, self.cfg
        self.l0 = np.full(lay.m, -INF)
        self.u0 = np.full(lay.m, INF)
        n_acc = lay.acc_rows.shape[0]
        acc = slice(lay.r_acc, lay.r_acc + n_acc)
        if lay.box:
            self.l0[acc], self.u0[acc] = -cfg.a_max, cfg.a_max
        else:
            self.u0[acc] = cfg.a_max * lay.rho_v
        self._vel = slice(lay.r_vel, lay.r_vel + lay.vel_rows.shape[0])
        self._alt_lo = slice(lay.r_alt_lo, lay.r_alt_lo + self.K)
        self._alt_hi = slice(lay.r_alt_hi, lay.r_alt_hi + self.K)
        self._hull = slice(lay.r_hull, lay.r_hull + lay.M * self.K)
        self._coll = slice(lay.r_coll, lay.r_coll + lay.N * self.K)
        # Per imposed collision row block, the neighbour and the factor its rows were scaled
        # by (stale price): to read a shortfall back in metres, per neighbour.
        self._coll_scale = np.ones(lay.N * self.K)
        self._reach_prices = self._reach_price_factors()
        self._no_ids = np.zeros(0, dtype=np.intp)
        self._noncoop_rows = False  # the last collision rows hold a non-cooperative neighbour
        self._coll_ids = self._no_ids
        # Per imposed neighbour, the shortfall of its own it asked us to carry (_given_up).
        self._no_given = np.zeros((0, self.K))
        self._coll_given = self._no_given
        self._theta_v = np.array(cfg.theta_v)
        self._theta_u = np.array(cfg.theta_u)

    def _setup_problems(self) -> None:
        lay, cfg, n = self.lay, self.cfg, self.n
        settings = QPSettings(cfg.osqp_eps_abs, cfg.osqp_eps_rel, cfg.osqp_max_iter)
        self.A_hard, self.perm_hard = lay.csc()
        # Dense copy for the violation check (a dense 45-column matvec beats scipy's overhead).
        cols = np.repeat(np.arange(n), np.diff(self.A_hard.indptr))
        self._dense_flat = self.A_hard.indices.astype(np.intp) * n + cols
        self._A_dense = np.ascontiguousarray(self.A_hard.toarray())
        P = sp.csc_matrix(np.triu(self.H))
        q = np.zeros(n)
        l1, u1 = self._feasible_placeholder(lay.m)
        self.hard: QPSolver = make_solver(cfg.solver, P, q, self.A_hard, l1, u1, settings)
        # Rung 2: the same problem with every tube and collision row soft (one slack per row).
        rows = [
            np.arange(sl.start, sl.stop)
            for sl in (self._alt_lo, self._coll, self._alt_hi, self._hull)
        ]
        lower = [
            np.ones(rows[0].size + rows[1].size, bool),
            np.zeros(rows[2].size + rows[3].size, bool),
        ]
        rows_all = np.concatenate(rows)
        # Tube and collision rows are priced alike by default (collision_slack_factor 1):
        # neighbours share a violated separation, the wall does not move out of the way.
        weight = np.full(rows_all.size, cfg.slack_weight)
        is_coll = np.isin(rows_all, np.arange(self._coll.start, self._coll.stop))
        weight[is_coll] *= cfg.collision_slack_factor
        # Step-1 separation rows: the step the command flies and the planned distance is
        # judged at; later steps are planned again before they are flown.
        first = is_coll & ((rows_all - self._coll.start) % self.K == 0)
        weight[first] *= cfg.first_step_collision_price
        soft = SoftRows(rows_all, np.concatenate(lower), weight)
        self.slack: QPSolver = make_solver(cfg.solver, P, q, self.A_hard, l1, u1, settings, soft)
        # The same soft problem for OSQP, made on first need (_solve_slack).
        self._slack_problem = (P, settings, soft)
        self._slack_backup: QPSolver | None = None

    @staticmethod
    def _feasible_placeholder(m: int) -> tuple[np.ndarray, np.ndarray]:
        return np.full(m, -INF), np.full(m, INF)

    def _reach_price_factors(self) -> np.ndarray:
        """Slack price factors of a cooperative neighbour's separation rows, steps 1..K.

        From the free response, an input moves step k's planned position by up to
        a_max (k h)^2 / 2: four centimetres at step 1, sixteen at step 2. A shortfall left at
        step 2 is at step 1 on the next plan, where almost nothing can repair it, so a row costs
        the step-1 price divided by k^step_price_exponent (at least the tube rows' price). Step
        1's own price is in the slack weights (first_step_collision_price). Measured on the
        generated battery (docs/BENCHMARKS.md): with step 1 alone priced up, squeezed pairs
        planned 0.36-0.40 m apart in 17 of 200 scenarios.
        """
        k = np.arange(1, self.K + 1, dtype=float)
        first = self.cfg.first_step_collision_price
        factors = np.maximum(1.0, first / k**self.cfg.step_price_exponent)
        factors[0] = 1.0
        return factors

    def reset(self) -> None:
        """Forget the previous plan (own APT, inputs, last hull): the next step is a first step."""
        self._plan_t: float | None = None
        self._plan_apt: APT | None = None
        self._plan_inputs: np.ndarray | None = None
        self._plan_vel: np.ndarray | None = None
        self._hull_key: tuple[bytes, bytes] | None = None
        self._last_hull: tuple[np.ndarray, np.ndarray, float, float, np.ndarray] | None = None
        self._last_u = np.zeros(3)
        self._last_qp: tuple[np.ndarray, _Bounds] | None = None
        self._filtered = 0  # measurements folded into the estimate since the last reset
        self.counters: dict[str, int] = {
            "rung0": 0,
            "rung1": 0,
            "rung2": 0,
            "rung3": 0,
            "errors": 0,
            "rejected_apts": 0,
            "relinearised": 0,  # slack-rung steps that kept Planner._relinearised's plan
            "slack_backup": 0,  # slack solves DAQP failed and OSQP took over (_solve_slack)
        }

    # ---------------------------------------------------------------- the step

    def step(self, inp: PlanInput) -> PlanOutput:
        """Plan one step. Never raises: a failure anywhere ends on rung 3 with its reason."""
        t_start = time.perf_counter()
        try:
            return self._step(inp, t_start)
        except Exception as exc:  # the ladder's last rung catches everything, by design
            self.counters["errors"] += 1
            return self._safe_fallback(inp, t_start, f"error: {type(exc).__name__}: {exc}")

    def _step(self, inp: PlanInput, t_start: float) -> PlanOutput:
        t = float(inp.t)
        x0 = np.asarray(inp.state, dtype=float).reshape(6)
        if not (math.isfinite(t) and np.all(np.isfinite(x0))):
            return self._fallback(t, None, t_start, "non-finite state or time")
        x0 = self._estimate(t, x0, inp.flown_by_time)
        if (self._plan_apt is None and self.cfg.announce_first_step) or inp.hold:
            U = self._braking_plan(x0, np.zeros((0, 3))).ravel()
            note = "waiting for every neighbour's plan" if inp.hold else "first step"
            note += ": announcing a braking plan"
            return self._output(t, x0, U, 0, note, None, (), 0, 0.0, 0.0, 0, t_start)
        u_prev = np.asarray(inp.u_prev, dtype=float).reshape(3)
        if not np.all(np.isfinite(u_prev)):
            u_prev = self._last_u
        P0 = x0[:3] + self._steps * x0[3:]  # free response p_1..p_K (zero input)
        own = self._own_apt(t, P0)
        l, u = self.l0.copy(), self.u0.copy()
        self._limit_bounds(l, u, x0[3:], inp.speed_limit)
        g, hull_note, dirty = self._tube_bounds(inp.hull, t, x0, P0, l, u)
        band = float(inp.hull.z_max) - float(inp.hull.z_min)
        band = band if math.isfinite(band) else None
        neighbours = [*inp.neighbours, *self._obstacle_apts(inp.hull)]
        active, rejected, coll_dirty = self._collision_rows(neighbours, t, x0, own, P0, l, band)
        f = self.F_z @ np.concatenate([x0, g, u_prev])
        if dirty or coll_dirty:
            self.A_hard.data[:] = self.lay.values[self.perm_hard]
            self._A_dense.ravel()[self._dense_flat] = self.A_hard.data
        bounds = _Bounds(l, u)
        self._last_qp = (f, bounds)
        assembly_ms = (time.perf_counter() - t_start) * 1e3
        out = self._solve_ladder(
            t,
            x0,
            P0,
            f,
            bounds,
            dirty or coll_dirty,
            active,
            rejected,
            hull_note,
            inp.hull,
            t_start,
            assembly_ms,
        )
        if (
            out.diag.rung == 2
            and self._noncoop_rows
            and self.cfg.noncooperative_relinearise
            and bool(getattr(inp.hull, "outside", False))
        ):
            retry = _Retry(inp, t, x0, own, P0, f, l, u, band, hull_note, t_start, assembly_ms)
            return self._relinearised(out, retry)
        return out

    def _relinearised(self, out: PlanOutput, r: _Retry) -> PlanOutput:
        """The slack rung once more, the non-cooperative neighbours' rows linearised along their
        direction to our current position; the plan that violates its rows less is kept.
        Only when the agent is outside its tube (the hull says so): there the tube gives way.

        A non-cooperative neighbour's rows keep the whole separation on our side, so any
        direction gives a valid half-space. The usual one (from the previous plan) holds the
        side the last plan passed on: an agent that backed off to let a neighbour by, which then
        froze where it was, stays locked on that side even when the way past it is free and the
        tube closes in behind. Inside the tube the held side is kept: a neighbour silent because
        its APTs were lost is still flying, not where its last APT stops, and a side picked
        against where it would have stopped can be the one it flies into. The cases behind both
        rules: docs/BENCHMARKS.md, "Faults"."""
        kept = self._plan_state()
        l = r.l.copy()
        l[self._coll] = self.l0[self._coll]  # the collision rows, as before they were written
        neighbours = [*r.inp.neighbours, *self._obstacle_apts(r.inp.hull)]
        self._collision_rows(neighbours, r.t, r.x0, r.own, r.P0, l, r.band, noncoop_from_now=True)
        self.A_hard.data[:] = self.lay.values[self.perm_hard]
        self._A_dense.ravel()[self._dense_flat] = self.A_hard.data
        alt = self._solve_ladder(
            r.t, r.x0, r.P0, r.f, _Bounds(l, r.u), True, out.diag.active,
            out.diag.rejected_apts, r.hull_note, r.inp.hull, r.t_start, r.assembly_ms,
        )  # fmt: skip
        better = alt.diag.rung in (1, 2) and alt.diag.max_violation < out.diag.max_violation - 1e-4
        dropped = out if better else alt
        self.counters[f"rung{dropped.diag.rung}"] -= 1  # one step, one rung
        if not better:
            self._restore_plan_state(kept)
            return out
        self.counters["relinearised"] += 1
        self._last_qp = (r.f, _Bounds(l, r.u))  # export_qp: the rows the kept plan met
        diag = replace(
            alt.diag,
            solve_ms=out.diag.solve_ms + alt.diag.solve_ms,
            iterations=out.diag.iterations + alt.diag.iterations,
            status=f"{alt.diag.status}; non-cooperative rows from the current position",
        )
        return replace(alt, diag=diag)

    def _plan_state(self) -> tuple:
        """What `_output` and `_collision_rows` change: to undo a plan that is not kept."""
        return (
            self._plan_t, self._plan_apt, self._plan_inputs, self._plan_vel, self._last_u,
            self._coll_ids, self._coll_scale.copy(), self.lay.values.copy(),
        )  # fmt: skip

    def _restore_plan_state(self, s: tuple) -> None:
        (self._plan_t, self._plan_apt, self._plan_inputs, self._plan_vel, self._last_u,
         self._coll_ids, scale, values) = s  # fmt: skip
        self._coll_scale[:] = scale
        self.lay.values[:] = values
        self.A_hard.data[:] = values[self.perm_hard]
        self._A_dense.ravel()[self._dense_flat] = self.A_hard.data

    def export_qp(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last hard QP as plain arrays (H, f, G, l, u), live rows only: for comparisons."""
        if self._last_qp is None:
            raise RuntimeError("no step assembled yet")
        f, bounds = self._last_qp
        live = np.isfinite(bounds.l) | np.isfinite(bounds.u)
        return self.H.copy(), f.copy(), self._A_dense[live].copy(), bounds.l[live], bounds.u[live]

    def _own_apt(self, t: float, P0: np.ndarray) -> np.ndarray:
        """p_bar_i at t+h..t+Kh: the previous plan by time, or constant velocity on a first step."""
        if self._plan_apt is None or self._plan_t is None:
            return P0
        steps = (t - self._plan_t) / self.h
        shift = round(steps)
        if abs(steps - shift) < 1e-9 and 0 <= shift < self.K:  # the usual case: whole steps
            pts = self._plan_apt.points
            return np.concatenate([pts[shift:], np.repeat(pts[-1:], shift, axis=0)])
        return self._plan_apt.at(t + self._kh[1:])

    def _estimate(self, t: float, x_meas: np.ndarray, between: bool = False) -> np.ndarray:
        """The state to plan from: the previous plan's prediction corrected by the measurement.

        The paper plans from the raw measurement, so every step re-injects the localisation
        noise: the planned step-1 point jumps by ~sigma, rows tight at step 1 become infeasible
        and the true centre leaves the region the plan kept to. A constant-gain observer
        x = x_pred + L (x_meas - x_pred) keeps the estimate's error at sigma sqrt(L / (2 - L))
        while a real deviation (disturbance, a command not flown) is still followed; a
        deviation beyond `state_reset` m resets to the measurement. L = 1 is the paper.
        """
        L = self.cfg.state_filter_gain
        x_pred = self._predicted(t, between) if L < 1.0 else None
        if x_pred is None or np.linalg.norm(x_meas[:3] - x_pred[:3]) > self.cfg.state_reset:
            self._filtered = 1
            return x_meas
        # Gain 1/n over the first measurements (the least-squares estimate of the offset the
        # first, raw measurement left), never below L: a first measurement 2.5 sigma off would
        # otherwise persist for 1/L steps and the plan would fly the true centre that far out.
        self._filtered += 1
        gain = max(L, 1.0 / self._filtered)
        return x_pred + gain * (x_meas - x_pred)

    def _predicted(self, t: float, between: bool = False) -> np.ndarray | None:
        """The previous plan's state at t, from its first step on: at one of its steps its
        planned point; with `between` (the plan is flown by time), also between two (a
        wall-clock plan made for a later moment than one step on, agents.lead): the plan's
        state flown on with that step's input."""
        if self._plan_apt is None or self._plan_vel is None or self._plan_t is None:
            return None
        steps = (t - self._plan_t) / self.h
        shift = round(steps)
        if abs(steps - shift) > 1e-6:
            if not between:
                return None
            shift = math.floor(steps)
            if not 1 <= shift < self.K or self._plan_inputs is None:
                return None
            at = np.concatenate([self._plan_apt.points[shift - 1], self._plan_vel[shift - 1]])
            tau = t - (self._plan_t + shift * self.h)
            P, V = rollout(at, self._plan_inputs[shift : shift + 1], tau)
            x_pred = np.concatenate([P[0], V[0]])
            return x_pred if np.all(np.isfinite(x_pred)) else None
        if not 1 <= shift <= self.K:
            return None
        x_pred = np.concatenate([self._plan_apt.points[shift - 1], self._plan_vel[shift - 1]])
        return x_pred if np.all(np.isfinite(x_pred)) else None

    def _planar(self, band: float | None) -> bool:
        """Collision normals horizontal: always, never, or when the band is too low ("auto").

        Too low for what the rows ask: two agents one above the other keep theta_z (r'_min +
        2 collision_buffer) apart in z, and their centres may use the band less the altitude
        rows' tightening (tube_margin, capped by altitude_margin_share, and the backoff) at
        each end. A band taller than theta_z r'_min but not than that makes a vertical
        separation that no pair of plans can keep: the pair is pushed against the floor and
        the ceiling, the hard QP is infeasible and the slack plan leaves the band.
        """
        mode = self.cfg.planar_normals
        if mode == "auto":
            if band is None:
                return False
            tight = min(self.tube_margin, self.cfg.altitude_margin_share * band)
            usable = band - 2.0 * (tight + self.backoff)
            return usable < self.cfg.theta_z * (self.r_safe + 2.0 * self.cfg.collision_buffer)
        return bool(mode)

    def _own_now(self, t: float, x0: np.ndarray) -> np.ndarray:
        """p_bar_i at t: the previous plan by time (what neighbours see), else the measurement."""
        if self._plan_apt is None:
            return x0[:3]
        return self._plan_apt.at(np.array([t]))[0]

    def _limit_bounds(
        self, l: np.ndarray, u: np.ndarray, v0: np.ndarray, speed_limit: float | None = None
    ) -> None:
        """Velocity rows: the zero-input velocity is v0 at every step, so bounds shift by it."""
        cfg, lay = self.cfg, self.lay
        v_max = cfg.v_max
        if speed_limit is not None and math.isfinite(speed_limit) and 0 < speed_limit < v_max:
            v_max = speed_limit
        tv = self._theta_v * v0
        if lay.box:
            shift = np.tile(tv, self.K)
            l[self._vel] = -v_max - shift
            u[self._vel] = v_max - shift
        else:
            u[self._vel] = np.tile(v_max * lay.rho_v - lay.Dv @ tv, self.K)

    def _tube_bounds(
        self,
        hull: HullConstraint,
        t: float,
        x0: np.ndarray,
        P0: np.ndarray,
        l: np.ndarray,
        u: np.ndarray,
    ) -> tuple[np.ndarray, str, bool]:
        """Hull faces and altitude band over all K steps; returns (sub-goal, note, A changed).
        A drifting hull's faces move with it step by step, its sub-goal to where it holds."""
        A, b, z_lo, z_hi, g, note = self._hull_data(hull, x0)
        shifts = self._drift(hull, t)  # (K, 2)
        bo = self.backoff
        # The plan starts from the MEASURED state, and the true p_1 is the planned one minus the
        # measurement error: a plan touching the boundary puts the truth outside about half of
        # the time. Tube rows are tightened by tube_margin; on step 1, where the measurement
        # error may not be correctable within one step of a_max, the tightening gives way as far
        # as needed to keep the row reachable (never past the untightened boundary).
        tight = self.tube_margin
        reach = 0.45 * self.cfg.a_max * self.h**2  # 90 % of a_max h^2 / 2 along an axis
        if z_lo is not None:
            tz = min(tight, self.cfg.altitude_margin_share * (z_hi - z_lo))
            lo = z_lo - P0[:, 2] + bo + tz
            hi = z_hi - P0[:, 2] - bo - tz
            lo[0] = min(lo[0], max(reach, z_lo - P0[0, 2] + bo))
            hi[0] = max(hi[0], min(-reach, z_hi - P0[0, 2] - bo))
            l[self._alt_lo], u[self._alt_hi] = lo, hi
        M = A.shape[0]
        if shifts is not None:
            g = g.copy()
            g[:2] += shifts[-1]
        if M:
            clear = b[:, None] - A @ P0[:, :2].T - bo  # (M, K)
            if shifts is not None:
                clear += A @ shifts.T
            first = clear[:, 0].copy()
            clear -= tight
            step1 = -reach * np.sum(np.abs(A), axis=1)
            clear[:, 0] = np.maximum(clear[:, 0], np.minimum(step1, first))
            u[self._hull.start : self._hull.start + M * self.K] = clear.ravel()
        dirty = False
        key = (A.tobytes(), M)
        if key != self._hull_key:
            padded = np.zeros((self.lay.M, 2))
            padded[:M] = A
            _, _, t_axis, t_coef = self.lay.hull_t
            self.lay.values[self.lay.hull_slice] = (padded[:, t_axis] * t_coef).ravel()
            self._hull_key = key
            dirty = True
        return g, note, dirty

    def _drift(self, hull: HullConstraint, t: float) -> np.ndarray | None:
        """(K, 2) how far a drifting hull has moved at steps 1..K of a plan made at t; None
        for a hull that holds still (or whose drift is not finite: it is then held still)."""
        drift = np.asarray(getattr(hull, "drift", np.zeros(2)), dtype=float).reshape(-1)
        span = float(getattr(hull, "drift_for", 0.0))
        if drift.shape != (2,) or not np.all(np.isfinite(drift)) or not math.isfinite(span):
            return None
        if span <= 0.0 or not np.any(drift):
            return None
        tau = np.clip(t + self._kh[1:] - float(hull.stamp), 0.0, span)
        return tau[:, None] * drift[None, :]

    def _hull_data(self, hull: HullConstraint, x0: np.ndarray):
        """Validated hull: faces with non-finite data are dropped, never passed to the solver."""
        note = ""
        A = np.asarray(hull.A, dtype=float).reshape(-1, 2)
        b = np.asarray(hull.b, dtype=float).reshape(-1)
        if A.shape[0] != b.shape[0]:
            A, b, note = np.zeros((0, 2)), np.zeros(0), "hull: A/b mismatch"
        keep = np.all(np.isfinite(A), axis=1) & np.isfinite(b)
        if not keep.all():
            A, b, note = A[keep], b[keep], "hull: non-finite faces dropped"
        if A.shape[0] > self.lay.M:
            # Dropping faces enlarges the region: keep the ones nearest the agent, and say so.
            nearest = np.argsort(b - A @ x0[:2])[: self.lay.M]
            A, b, note = A[nearest], b[nearest], f"hull: {A.shape[0]} faces > {self.lay.M}"
        z_lo, z_hi = float(hull.z_min), float(hull.z_max)
        if not (math.isfinite(z_lo) and math.isfinite(z_hi) and z_lo + 2 * self.backoff <= z_hi):
            z_lo = z_hi = None
            note = note or "hull: invalid altitude band ignored"
        g = np.asarray(hull.subgoal, dtype=float).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            g = x0[:3].copy()
            note = note or "hull: invalid sub-goal, holding"
        return A, b, z_lo, z_hi, g, note

    def _obstacle_apts(self, hull: HullConstraint) -> list[APT]:
        """The hull's moving obstacles as non-cooperative neighbours with negative ids (-1 - id):
        points at their path's times, a margin that makes the row keep their disc plus r'/2
        (at least r', the row's own), horizontal normals (_collision_rows: they stand on the
        ground, taller than the band)."""
        paths = getattr(hull, "obstacles", ())
        if not self.cfg.obstacle_rows or not paths:
            return []
        out = []
        for o in paths:
            c = np.asarray(o.centres, dtype=float).reshape(-1, 2)
            points = np.column_stack([c, np.zeros(len(c))])
            margin = max(0.0, float(o.radius) + 0.5 * self.r_safe - self.r_safe)
            out.append(APT(-1 - int(o.obstacle_id), o.t0 - o.h, o.h, points, False, margin))
        return out

    def _given_up(self, apts: Sequence[APT], t: float) -> np.ndarray:
        """(N, K): what each neighbour's plan gave up of its half of our separation, at our
        step times t + h .. t + Kh; kept on top of our half if shortfall_margin is on."""
        if not self.cfg.shortfall_margin:
            return np.zeros((len(apts), self.K))
        given = shortfalls_at(apts, t + self._kh[1:])
        # Only from a neighbour that planned with our latest plan (one step old: it answers
        # it). A stale one's rows are priced up already (stale_collision_price); its shortfall
        # on top would push us out of the tube for a squeeze that may be long over.
        fresh = np.array([a.cooperative and t - a.t0 <= STALE_STEPS * self.h for a in apts])
        given[~fresh] = 0.0
        return given

    def _collision_rows(
        self,
        neighbours: Sequence[APT],
        t: float,
        x0: np.ndarray,
        own: np.ndarray,
        P0: np.ndarray,
        l: np.ndarray,
        band: float | None = None,
        noncoop_from_now: bool = False,
    ):
        """Validate APTs, activate, and write the collision half-spaces of the active set.
        `noncoop_from_now`: non-cooperative neighbours' rows along the direction from their
        APT points to our current position (Planner._relinearised)."""
        cfg, lay = self.cfg, self.lay
        self._coll_ids = self._no_ids
        self._coll_given = self._no_given
        self._noncoop_rows = False
        valid: list[APT] = []
        rejected = 0
        for apt in neighbours:
            if check_apt(apt) is not None:
                rejected += 1
            elif apt.agent_id != self.agent_id:
                valid.append(apt)
        self.counters["rejected_apts"] += rejected
        if not valid or lay.N == 0:
            return (), rejected, False
        pts = evaluate_apts(valid, t + self._kh)  # (N, K+1, 3): at t, t+h, ..., t+Kh
        ids = np.array([a.agent_id for a in valid])
        obstacle = ids < 0
        if np.any(obstacle):  # at our own altitude, step by step: horizontal separation
            pts[obstacle, 0, 2] = self._own_now(t, x0)[2]
            pts[obstacle, 1:, 2] = own[None, :, 2]
        in_range = np.linalg.norm(pts[:, 0] - x0[:3], axis=1) <= cfg.comm_range
        margin = np.array([float(a.margin) for a in valid])
        given = self._given_up(valid, t)  # (N, K)
        coop = np.array([bool(a.cooperative) for a in valid])
        others = pts[:, 1:]
        if cfg.activation == "always":
            d_min = scaled_distance(own[None], others, cfg.theta_z).min(axis=1)
            active, k_risk = in_range, np.zeros(len(valid), dtype=np.intp)
        else:
            act = risk_activation(
                own,
                others,
                self.r_safe + margin + given.max(axis=1) + cfg.activation_margin,
                cfg.theta_z,
            )
            active, k_risk, d_min = act.active & in_range, act.k_risk, act.min_distance
        sel = np.flatnonzero(active)
        if sel.size == 0:
            return (), rejected, False
        if sel.size > lay.N:  # keep the nearest
            sel = sel[np.argsort(d_min[sel], kind="stable")[: lay.N]]
        directions = None
        if cfg.normals == "held":
            directions = held_directions(
                own,
                others[sel],
                self._own_now(t, x0),
                pts[sel, 0],
                self.r_safe,
                cfg.theta_z,
                cfg.normal_twist,
            )
        if self._planar(band):
            # The band cannot hold a vertical separation (theta_z r'_min): a normal with a z
            # component only makes the pair push each other up and down against the band
            # (noise in z starts it). Horizontal normals keep |dxy| >= r'_min, hence the
            # ellipsoidal distance too.
            directions = (own[None] - others[sel]) if directions is None else directions.copy()
            directions[..., 2] = 0.0
        self._noncoop_rows = bool(np.any(~coop[sel]))
        if noncoop_from_now and self._noncoop_rows:
            nc = ~coop[sel]
            directions = (own[None] - others[sel]) if directions is None else directions.copy()
            directions[nc] = self._own_now(t, x0)[None, None, :] - others[sel][nc]
            if self._planar(band):
                directions[..., 2] = 0.0
        if np.any(obstacle[sel]):
            # An obstacle stands on the ground and reaches above the band: no passing over it.
            directions = (own[None] - others[sel]) if directions is None else directions.copy()
            directions[obstacle[sel], :, 2] = 0.0
        C, rhs = halfspaces(
            own,
            others[sel],
            self.r_safe,
            cfg.theta_z,
            coop[sel],
            margin[sel, None] + given[sel],
            fallback_normals(self.agent_id, ids[sel]),
            directions,
        )
        # Rows of a neighbour whose plan is stale or who does not cooperate are scaled up, which
        # multiplies their price in the slack QP (the hard QP is unchanged): such a neighbour
        # may not be where, or avoid us as, we assume, so its separation must give way last.
        # A fresh cooperative neighbour's rows are priced by how little the plan can still move
        # there (Planner._reach_prices): a shortfall planned a few steps ahead is flown a few
        # steps later, when no input can undo it.
        age = t - np.array([valid[s].t0 for s in sel])
        stale = ~coop[sel] | (age > STALE_STEPS * self.h)
        scale = np.where(stale[:, None], cfg.stale_collision_price, self._reach_prices[None, :])
        C, rhs = C * scale[..., None], rhs * scale
        t_rows, _, t_axis, t_coef = lay.coll_t
        n_act = sel.size
        start = lay.coll_start
        lay.values[start : start + n_act * lay.coll_len] = (C[:, t_rows, t_axis] * t_coef).ravel()
        low = rhs - np.einsum("skd,kd->sk", C, P0) + self.backoff * scale
        low[:, 1:] += cfg.collision_buffer * scale[:, 1:]  # in metres, as the row is scaled
        first = np.maximum(k_risk[sel] - cfg.risk_lead, 0)
        low[np.arange(self.K)[None, :] < first[:, None]] = -INF
        l[self._coll.start : self._coll.start + n_act * self.K] = low.ravel()
        self._coll_scale[: n_act * self.K] = scale.ravel()
        self._coll_ids = ids[sel]
        self._coll_given = given[sel]
        active_ids = tuple((int(ids[s]), int(k_risk[s]) + 1) for s in sel)
        return active_ids, rejected, True

    # ---------------------------------------------------------------- the ladder

    def _solve_ladder(
        self,
        t,
        x0,
        P0,
        f,
        bounds: _Bounds,
        a_dirty: bool,
        active,
        rejected,
        hull_note: str,
        hull: HullConstraint,
        t_start: float,
        assembly_ms: float,
    ):
        budget = self.cfg.time_budget_ms * 1e-3
        warm = self._warm_start_inputs(t)
        solve_ms, iters, statuses = 0.0, 0, []
        result: QPResult | None = None
        rung = 1
        if self._remaining(t_start, budget) <= 0:
            statuses.append("assembly over time budget")
            rung = 3
        elif bool(getattr(hull, "outside", False)):
            statuses.append("hull outside: tube rows softened")
        else:
            t_solve = time.perf_counter()
            Ax = self.A_hard.data if a_dirty else None
            self.hard.update(q=f, l=bounds.l, u=bounds.u, Ax=Ax, A_dense=self._A_dense)
            self.hard.warm_start(warm)
            result = self.hard.solve(self._remaining(t_start, budget))
            solve_ms += (time.perf_counter() - t_solve) * 1e3  # update (refactorisation) included
            iters += result.iterations
            statuses.append(result.status)
        if rung < 3 and (result is None or not result.ok):
            rung = 2
            remaining = self._remaining(t_start, budget)
            if remaining > 0:
                t_solve = time.perf_counter()
                result = self._solve_slack(f, bounds, warm, remaining, t_start)
                solve_ms += (time.perf_counter() - t_solve) * 1e3
                iters += result.iterations
                statuses.append(f"slack: {result.status}")
        if result is None or not result.ok or time.perf_counter() - t_start > budget:
            over = time.perf_counter() - t_start > budget
            reason = "over time budget" if over else "QP failed"
            return self._fallback(
                t,
                x0,
                t_start,
                "; ".join([*statuses, reason]),
                bounds,
                active,
                rejected,
                assembly_ms,
                solve_ms,
                iters,
            )
        U = result.x[: self.n]
        status = "; ".join(s for s in [*statuses, hull_note] if s)
        return self._output(
            t, x0, U, rung, status, bounds, active, rejected, assembly_ms, solve_ms, iters, t_start
        )

    @staticmethod
    def _remaining(t_start: float, budget: float) -> float:
        return budget - (time.perf_counter() - t_start)

    def _warm_start_inputs(self, t: float) -> np.ndarray:
        """The previous inputs shifted by the elapsed steps, the last one repeated."""
        if self._plan_inputs is None or self._plan_t is None:
            return np.zeros(self.n)
        shift = min(max(round((t - self._plan_t) / self.h), 0), self.K - 1)
        prev = self._plan_inputs
        shifted = np.vstack([prev[shift:], np.repeat(prev[-1:], shift, axis=0)])
        return shifted.ravel()

    def _solve_slack(
        self, f, bounds: _Bounds, warm: np.ndarray, remaining: float, t_start: float
    ) -> QPResult:
        """Rung 2: the same rows, tube and collision rows relaxed by penalised slack >= 0.

        The slack problem is always feasible, yet an active-set solver can cycle on it: a
        degenerate set of soft rows (a crowd's separations and the hull's faces meeting at one
        point) took DAQP past its iteration limit from a warm and from a cold start alike, and
        the step fell to the fallback, whose plan flew the agent out of the tube (a generated
        start of 30 agents). OSQP's splitting method does not cycle: it solves that problem in
        a few hundred iterations, so it takes over when DAQP fails, in the time that is left.
        """
        result = self._solve_soft(self.slack, f, bounds, warm, remaining)
        if result.ok or self.cfg.solver == "osqp":
            return result
        budget = self.cfg.time_budget_ms * 1e-3
        left = self._remaining(t_start, budget)
        if left <= 0:
            return result
        if self._slack_backup is None:
            P, settings, soft = self._slack_problem
            l1, u1 = self._feasible_placeholder(self.lay.m)
            q = np.zeros(self.n)
            self._slack_backup = make_solver("osqp", P, q, self.A_hard, l1, u1, settings, soft)
        backup = self._solve_soft(self._slack_backup, f, bounds, warm, left)
        self.counters["slack_backup"] += 1
        return QPResult(
            x=backup.x,
            ok=backup.ok,
            status=f"{result.status}; osqp {backup.status}",
            iterations=result.iterations + backup.iterations,
            solve_ms=result.solve_ms + backup.solve_ms,
        )

    def _solve_soft(
        self, solver: QPSolver, f, bounds: _Bounds, warm: np.ndarray, remaining: float
    ) -> QPResult:
        solver.update(q=f, l=bounds.l, u=bounds.u, Ax=self.A_hard.data, A_dense=self._A_dense)
        solver.warm_start(warm)
        return solver.solve(remaining)

    def _row_values(self, U: np.ndarray, bounds: _Bounds | None) -> np.ndarray | None:
        """A U for the returned plan (None without rows or a finite plan): one product shared
        by the violation check and the shortfalls."""
        if bounds is None or not np.all(np.isfinite(U)):
            return None
        return self._A_dense @ U

    @staticmethod
    def _violation(r: np.ndarray | None, bounds: _Bounds | None) -> float:
        if r is None or bounds is None:
            return math.nan
        with np.errstate(invalid="ignore"):
            worst = max(float(np.max(bounds.l - r)), float(np.max(r - bounds.u)), 0.0)
        return worst

    def _output(
        self,
        t,
        x0,
        U,
        rung,
        status,
        bounds,
        active,
        rejected,
        assembly_ms,
        solve_ms,
        iters,
        t_start,
    ) -> PlanOutput:
        inputs = U.reshape(self.K, 3)
        positions = x0[:3] + self._steps * x0[3:] + (self.pred.B_pos @ U).reshape(self.K, 3)
        velocities = x0[3:] + (self.pred.B_vel @ U).reshape(self.K, 3)
        apt = APT(agent_id=self.agent_id, t0=t, h=self.h, points=positions)
        self._plan_t, self._plan_apt, self._plan_inputs = t, apt, inputs.copy()
        self._plan_vel = velocities
        u_cmd = inputs[0].copy()
        self._last_u = u_cmd
        r = self._row_values(U, bounds)
        self.counters[f"rung{rung}"] += 1
        diag = PlanDiagnostics(
            assembly_ms=assembly_ms,
            solve_ms=solve_ms,
            total_ms=(time.perf_counter() - t_start) * 1e3,
            status=status,
            iterations=iters,
            rung=rung,
            active=tuple(active),
            live_rows=self._live_rows(bounds),
            rejected_apts=rejected,
            max_violation=self._violation(r, bounds),
        )
        return PlanOutput(
            u=u_cmd,
            apt=apt,
            positions=positions,
            velocities=velocities,
            inputs=inputs,
            diag=diag,
            shortfalls=self._shortfalls(r, bounds) if rung == 2 else {},
        )

    def _shortfalls(self, r: np.ndarray | None, bounds: _Bounds | None) -> dict[int, np.ndarray]:
        """How far (m) each planned point falls short of its half of a neighbour's separation.

        On the slack rung an agent may give up part of its half of a separation; a neighbour
        that keeps only its own half would then plan closer than r'_min. Sent with the APT, the
        shortfall makes that neighbour keep as much more at the same times on its next step (a
        squeeze lasts longer than a step), so the pair's plans add up to r'_min again; bounded
        by r'_min / 2, where the neighbour keeps it all.
        """
        ids = self._coll_ids
        if r is None or bounds is None or not self.cfg.shortfall_margin or ids.size == 0:
            return {}
        rows = slice(self._coll.start, self._coll.start + ids.size * self.K)
        low = bounds.l[rows]
        with np.errstate(invalid="ignore"):
            gap = (low - r[rows]) / self._coll_scale[: low.size] - self.backoff
        gap = np.where(np.isfinite(low), gap, 0.0).reshape(ids.size, self.K)
        # Only what falls short of our own half: the neighbour's own shortfall that we were
        # asked to carry on top and could not is its deficit, not ours. Counted in, a boxed
        # pair echoed each deficit back to the other, which could carry it no better, and the
        # requests grew step by step in a crowd (a generated bottleneck: 9 planned pairs short).
        gap = np.clip(gap - self._coll_given, 0.0, 0.5 * self.r_safe)
        return {int(j): g for j, g in zip(ids, gap, strict=True) if j >= 0 and g.max() > 0}

    @staticmethod
    def _live_rows(bounds: _Bounds | None) -> int:
        if bounds is None:
            return 0
        return int(np.count_nonzero(np.isfinite(bounds.l) | np.isfinite(bounds.u)))

    # ---------------------------------------------------------------- rung 3

    def _fallback(
        self,
        t,
        x0,
        t_start,
        reason,
        bounds=None,
        active=(),
        rejected=0,
        assembly_ms=0.0,
        solve_ms=0.0,
        iters=0,
    ) -> PlanOutput:
        """Rung 3: previous plan shifted by the elapsed steps, then brake within the limits."""
        if x0 is None:
            x0 = self._estimated_state()
        if x0 is None:  # nothing known at all: command nothing, publish an unusable APT
            U = np.zeros(self.n)
            nan = np.full((self.K, 3), np.nan)
            diag = PlanDiagnostics(
                assembly_ms,
                solve_ms,
                (time.perf_counter() - t_start) * 1e3,
                f"fallback: {reason}; no state",
                iters,
                3,
                tuple(active),
                0,
                rejected,
                math.nan,
            )
            self.counters["rung3"] += 1
            self._last_u = np.zeros(3)
            t_apt = t if math.isfinite(t) else 0.0
            return PlanOutput(
                np.zeros(3),
                APT(self.agent_id, t_apt, self.h, nan),
                nan,
                nan.copy(),
                U.reshape(self.K, 3),
                diag,
            )
        if not math.isfinite(t):
            t = (self._plan_t + self.h) if self._plan_t is not None else 0.0
        prefix = self._warm_start_inputs(t).reshape(self.K, 3)
        keep = self.K - 1 if self._plan_inputs is not None else 0
        U = self._braking_plan(x0, prefix[:keep]).ravel()
        return self._output(
            t,
            x0,
            U,
            3,
            f"fallback: {reason}",
            bounds,
            active,
            rejected,
            assembly_ms,
            solve_ms,
            iters,
            t_start,
        )

    def _safe_fallback(self, inp: PlanInput, t_start: float, reason: str) -> PlanOutput:
        """Rung 3 reached through an exception: re-read only what is certainly usable."""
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
            return self._fallback(t, x0, t_start, reason)
        except Exception as exc:  # pragma: no cover - last resort, keeps the contract
            return self._fallback(math.nan, None, t_start, f"{reason}; {exc}")

    def _estimated_state(self) -> np.ndarray | None:
        """The previous plan's first predicted state, when the measurement is unusable."""
        if self._plan_apt is None or self._plan_vel is None:
            return None
        return np.concatenate([self._plan_apt.points[0], self._plan_vel[0]])

    def _brake_accel(self, v: np.ndarray) -> np.ndarray:
        """Deceleration along -v, as large as the acceleration limits allow, stopping exactly."""
        speed = float(np.linalg.norm(v))
        if speed < 1e-12:
            return np.zeros(3)
        d = -v / speed
        lay = self.lay
        reach = float(np.max(lay.Dv @ (self._theta_u * d)))
        alpha = self.cfg.a_max * lay.rho_v / reach
        return d * min(alpha, speed / self.h)

    def _braking_plan(self, x0: np.ndarray, prefix: np.ndarray) -> np.ndarray:
        """The longest prefix of the shifted plan after which braking still stops within K."""
        A, B = double_integrator(self.h)
        for j in range(prefix.shape[0], -1, -1):
            x = x0.copy()
            for k in range(j):
                x = A @ x + B @ prefix[k]
            tail = []
            while len(tail) + j < self.K:
                a = self._brake_accel(x[3:])
                tail.append(a)
                x = A @ x + B @ a
            if np.linalg.norm(x[3:]) < 1e-9 or j == 0:
                return np.vstack([prefix[:j], *tail]) if tail else prefix[:j].copy()
        return np.zeros((self.K, 3))  # pragma: no cover - j == 0 always returns
