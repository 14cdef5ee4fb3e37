"""Collision rows (docs/METHOD.md, "Collision avoidance"): neighbours' APTs validated, the
hull's moving obstacles as non-cooperative neighbours, risk-aware activation, the normals
(held, planar, relinearised, horizontal at an obstacle), and the half-spaces written into the
constraint matrix and the lower bounds, priced by how far the neighbour can be trusted."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from agents.apt import APT, check_apt, evaluate_apts, shortfalls_at
from agents.collision import (
    fallback_normals,
    halfspaces,
    held_directions,
    risk_activation,
    scaled_distance,
)
from agents.planner.layout import Horizon, Layout
from agents.planner.limits import INF
from agents.planner.tube import tube_margin
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.geometry import HullConstraint

if TYPE_CHECKING:
    from agents.planner.state import StepContext

STALE_STEPS = 1.5  # a neighbour's APT older than this many steps is stale (synchronous: 1)


def reach_price_factors(cfg: PlannerConfig, K: int) -> np.ndarray:
    """Slack price factors of a cooperative neighbour's separation rows, steps 1..K.

    From the free response, an input moves step k's planned position by up to
    a_max (k h)^2 / 2: four centimetres at step 1, sixteen at step 2. A shortfall left at
    step 2 is at step 1 on the next plan, where almost nothing can repair it, so a row costs
    the step-1 price divided by k^step_price_exponent (at least the tube rows' price). Step
    1's own price is in the slack weights (first_step_collision_price). Measured on the
    generated battery (docs/BENCHMARKS.md): with step 1 alone priced up, squeezed pairs
    planned 0.36-0.40 m apart in 17 of 200 scenarios.
    """
    k = np.arange(1, K + 1, dtype=float)
    first = cfg.first_step_collision_price
    factors = np.maximum(1.0, first / k**cfg.step_price_exponent)
    factors[0] = 1.0
    return factors


_TimedPlan = tuple[float, np.ndarray]  # (t, p_bar_i at t+h..t+Kh)


@dataclass(frozen=True)
class Versions:
    """The last two versions of each neighbour's APT (by id) and of our own assumed
    trajectory: what the activation drift compares (PlannerConfig.activation_drift). Kept in
    PlanState; a step's StepContext holds the versions after its inputs."""

    apts: Mapping[int, tuple[APT, APT | None]] = field(default_factory=dict)
    own: tuple[_TimedPlan, _TimedPlan | None] | None = None

    def after(self, neighbours: Sequence[APT], t: float, own: np.ndarray) -> Versions:
        """These versions with a step's APTs (those check_apt accepts) and own trajectory."""
        apts = dict(self.apts)
        for apt in neighbours:
            if check_apt(apt) is not None:
                continue
            last = apts.get(apt.agent_id)
            if last is None or last[0].t0 != apt.t0:
                apts[apt.agent_id] = (apt, None if last is None else last[0])
        mine = self.own
        if mine is None or mine[0][0] != t:
            mine = ((t, own.copy()), None if mine is None else mine[0])
        return Versions(apts, mine)


def matched_plans(
    published: Sequence[APT], newest: APT | None, neighbours: Sequence[APT]
) -> tuple[APT, ...]:
    """Our plans a step keeps for the next (PlanState.published): the newest, and for each
    neighbour's APT the one of ours it was drawn against (pair_plan), so that a neighbour heard
    no more is still paired with the version of our plan it last heard."""
    newest_only = [] if newest is None else [newest]
    mine = [*published, *newest_only]
    keep = {id(p): p for p in newest_only}
    heard = neighbours if isinstance(neighbours, Sequence) else ()  # garbage in: no pairs
    for apt in heard:
        t0 = apt.t0 if isinstance(apt, APT) else None
        if isinstance(t0, float) and math.isfinite(t0):
            match = pair_plan(mine, t0)
            if match is not None:
                keep[id(match)] = match
    return tuple(sorted(keep.values(), key=lambda p: p.t0))


def pair_plan(published: Sequence[APT], t0: float) -> APT | None:
    """The newest of our published plans made no later than t0: the one a neighbour whose
    APT was made at t0 had last heard (synchronous steps: the one made at t0 itself)."""
    best = None
    for p in published:
        if p.t0 <= t0 + 1e-6 and (best is None or p.t0 > best.t0):
            best = p
    return best


@dataclass(frozen=True)
class _Pairs:
    """The pairs one step imposes rows for: each valid APT with the version of our own plan
    its plane is drawn from. A neighbour heard within STALE_STEPS is paired with our latest
    plan (the paper's pair); a stale one with the plan of ours it last heard (pair_plan), and
    its rows are imposed whatever the activation test says (`frozen`): both sides then draw
    the same plane, whatever each has flown since, and keep to their halves of it. A silent
    neighbour that may be alive (APT.announced) has both: the whole separation from where it
    brakes to (it may be dead) and its half of the last plane the pair shared (it may be cut
    off and flying on, keeping to the other half)."""

    apts: list[APT]
    own: np.ndarray  # (N, K, 3) our points of each pair at t+h..t+Kh
    own_now: np.ndarray  # (N, 3) our point of each pair at t
    frozen: np.ndarray  # (N,) bool


@dataclass(frozen=True)
class ImposedRows:
    """The collision rows one solve imposed: whose, how scaled, what the neighbours gave up."""

    active: tuple[tuple[int, int], ...]  # (neighbour id, k_risk 1-based)
    rejected: int  # APTs refused by check_apt
    ids: np.ndarray  # (n,) the imposed neighbours, in row-block order
    given: np.ndarray  # (n, K) the shortfall of its own each asked us to carry (given_up)
    scale: np.ndarray  # (n K,) the factor each row was scaled by (its slack price factor)
    noncoop: bool  # a non-cooperative neighbour is among them
    values: np.ndarray  # the matrix entries with these rows (the input buffer when none)
    written: bool  # `values` is a new buffer


@dataclass(frozen=True)
class _Selected:
    """The active neighbours, nearest first when more than the layout holds."""

    sel: np.ndarray  # indices into the valid APTs
    k_risk: np.ndarray  # (valid,) 0-based first step at risk
    others: np.ndarray  # (valid, K, 3) their points at t+h..t+Kh
    now: np.ndarray  # (valid, 3) their points at t
    ids: np.ndarray
    coop: np.ndarray
    obstacle: np.ndarray
    margin: np.ndarray
    given: np.ndarray  # (valid, K)
    own: np.ndarray  # (valid, K, 3) our points of each pair (_Pairs)
    own_now: np.ndarray  # (valid, 3)


class Collisions:
    """The collision rows of one planner."""

    def __init__(self, agent_id: int, cfg: PlannerConfig, lay: Layout, hz: Horizon) -> None:
        self.agent_id, self.cfg, self.lay, self.hz = agent_id, cfg, lay, hz
        self.r_safe = cfg.r_safe
        self.backoff = cfg.constraint_backoff
        self.tube_margin = tube_margin(cfg)
        self._reach_prices = reach_price_factors(cfg, hz.K)
        self._no_ids = np.zeros(0, dtype=np.intp)
        self._no_given = np.zeros((0, hz.K))
        self._no_scale = np.zeros(0)

    def rows(
        self,
        ctx: StepContext,
        own_now: np.ndarray,
        l: np.ndarray,
        noncoop_from_now: bool = False,
    ) -> ImposedRows:
        """Validate the context's APTs, activate, and write the collision half-spaces of the
        active set: their entries into a copy of the context's value buffer, their lower bounds
        into l. `own_now` is p_bar_i at t. `noncoop_from_now`: non-cooperative neighbours' rows
        along the direction from their APT points to our current position
        (Planner._relinearised)."""
        t, own, values = ctx.t, ctx.own, ctx.values
        valid, rejected = self._valid(ctx.neighbours)
        none = ImposedRows(
            (), rejected, self._no_ids, self._no_given, self._no_scale, False, values, False
        )
        if not valid or self.lay.N == 0:
            return none
        pairs = self._pairs(valid, t, own, own_now, ctx.published)
        s = self._select(pairs, t, ctx.x0, own, ctx.versions)
        if s is None:
            return none
        sel = s.sel
        valid = pairs.apts
        directions = self._directions(s, ctx.band, noncoop_from_now)
        C, rhs = halfspaces(
            s.own[sel],
            s.others[sel],
            self.r_safe,
            self.cfg.theta_z,
            s.coop[sel],
            s.margin[sel, None] + s.given[sel],
            fallback_normals(self.agent_id, s.ids[sel]),
            directions,
        )
        scale = self._prices(valid, s, t)
        new_values, low = self._write(C * scale[..., None], rhs * scale, scale, s, ctx.P0, values)
        n_act = sel.size
        l[self.lay.coll.start : self.lay.coll.start + n_act * self.hz.K] = low.ravel()
        active_ids = tuple((int(s.ids[j]), int(s.k_risk[j]) + 1) for j in sel)
        return ImposedRows(
            active_ids,
            rejected,
            s.ids[sel],
            s.given[sel],
            scale.ravel(),
            bool(np.any(~s.coop[sel])),
            new_values,
            True,
        )

    def _valid(self, neighbours: Sequence[APT]) -> tuple[list[APT], int]:
        """The APTs check_apt accepts, less our own, and how many it refused."""
        valid: list[APT] = []
        rejected = 0
        for apt in neighbours:
            if check_apt(apt) is not None:
                rejected += 1
            elif apt.agent_id != self.agent_id:
                valid.append(apt)
        return valid, rejected

    def _pairs(
        self,
        valid: list[APT],
        t: float,
        own: np.ndarray,
        own_now: np.ndarray,
        published: Sequence[APT],
    ) -> _Pairs:
        """Each valid APT with the version of our plan its plane is drawn from (_Pairs)."""
        times = t + self.hz.kh
        latest = np.vstack([own_now[None], own])
        late = STALE_STEPS * self.hz.h
        if self.cfg.stale_plane != "shared" or all(t - a.t0 <= late for a in valid):
            n = len(valid)  # every pair is the paper's: one buffer shared by all
            shared = np.broadcast_to(latest, (n, *latest.shape))
            return _Pairs(valid, shared[:, 1:], shared[:, 0], np.zeros(n, dtype=bool))
        out: list[tuple[APT, np.ndarray, bool]] = []  # (APT, our points of the pair, frozen)
        for apt in valid:
            stale = apt.agent_id >= 0 and t - apt.t0 > late
            match = pair_plan(published, apt.t0) if stale else None
            if match is None:
                out.append((apt, latest, False))
            elif apt.cooperative:
                out.append((apt, match.at(times), True))
            else:
                out.append((apt, latest, False))  # the whole separation from where it brakes to
                if apt.announced is not None:  # and our half of the plane it may keep to
                    heard = APT(apt.agent_id, apt.t0, apt.h, apt.announced, True, apt.margin)
                    out.append((heard, match.at(times), True))
        stacked = np.stack([mine for _, mine, _ in out])
        frozen = np.array([f for _, _, f in out])
        return _Pairs([a for a, _, _ in out], stacked[:, 1:], stacked[:, 0], frozen)

    def _select(
        self, pairs: _Pairs, t: float, x0: np.ndarray, own: np.ndarray, seen: Versions
    ) -> _Selected | None:
        """Risk-aware activation (or all in range): the neighbours whose rows are imposed.
        A stale pair's rows are imposed whenever it is in range (_Pairs)."""
        cfg, valid = self.cfg, pairs.apts
        pts = evaluate_apts(valid, t + self.hz.kh)  # (N, K+1, 3): at t, t+h, ..., t+Kh
        ids = np.array([a.agent_id for a in valid])
        obstacle = ids < 0
        if np.any(obstacle):  # at our own altitude, step by step: horizontal separation
            pts[obstacle, 0, 2] = pairs.own_now[obstacle, 2]
            pts[obstacle, 1:, 2] = pairs.own[obstacle, :, 2]
        in_range = np.linalg.norm(pts[:, 0] - x0[:3], axis=1) <= cfg.comm_range
        margin = np.array([float(a.margin) for a in valid])
        given = self.given_up(valid, t)  # (N, K)
        coop = np.array([bool(a.cooperative) for a in valid])
        others = pts[:, 1:]
        if cfg.activation == "always":
            d_min = scaled_distance(pairs.own, others, cfg.theta_z).min(axis=1)
            active, k_risk = in_range, np.zeros(len(valid), dtype=np.intp)
        else:
            threshold = self.r_safe + margin + given.max(axis=1) + cfg.activation_margin
            if cfg.activation_drift:
                threshold = threshold + self._drifts(valid, t, own, others, seen)
            act = risk_activation(pairs.own, others, threshold, cfg.theta_z)
            active = (act.active | pairs.frozen) & in_range
            k_risk = np.where(pairs.frozen, 0, act.k_risk)
            d_min = act.min_distance
        sel = np.flatnonzero(active)
        if sel.size == 0:
            return None
        if sel.size > self.lay.N:  # keep the nearest
            sel = sel[np.argsort(d_min[sel], kind="stable")[: self.lay.N]]
        return _Selected(
            sel, k_risk, others, pts[:, 0], ids, coop, obstacle, margin, given,
            pairs.own, pairs.own_now,
        )  # fmt: skip

    def _drifts(
        self, valid: list[APT], t: float, own: np.ndarray, others: np.ndarray, seen: Versions
    ) -> np.ndarray:
        """(N,) how far each pair's plans moved per step between their last two versions:
        the neighbour's APT plus our own, the largest scaled change over the steps both
        versions cover, divided by how many steps apart the versions are. A pair whose plans
        move that much per step can close by about as much before the next activation test,
        so it is activated that much earlier. `others` (N, K, 3): the current APTs at
        t+h..t+Kh; `seen`: the versions after this step's inputs."""
        times = t + self.hz.kh[1:]
        out = np.full(len(valid), self._own_drift(seen, own, times))
        previous: list[APT] = []
        rows: list[int] = []
        for j, apt in enumerate(valid):
            last = seen.apts.get(apt.agent_id)
            if last is not None and last[1] is not None and last[0].t0 == apt.t0:
                previous.append(last[1])
                rows.append(j)
        if rows:
            old = evaluate_apts(previous, times)  # (n, K, 3)
            ends = np.array([p.t0 + p.h * (p.points.shape[0] - 1) for p in previous])
            obstacle = np.array([p.agent_id < 0 for p in previous])
            old[obstacle, :, 2] = others[rows][obstacle, :, 2]  # compared at our altitude
            change = scaled_distance(others[rows], old, self.cfg.theta_z)  # (n, K)
            change[times[None, :] > ends[:, None] + 1e-9] = 0.0  # past the old plan's end
            # Per planning step: versions further apart than one step (a neighbour heard again
            # after lost messages or a partition) moved that much over several steps.
            apart = np.array([valid[j].t0 for j in rows]) - np.array([p.t0 for p in previous])
            out[rows] += change.max(axis=1) * self._per_step(apart)
        return out

    def _own_drift(self, seen: Versions, own: np.ndarray, times: np.ndarray) -> float:
        """How far our own assumed trajectory moved between its last two versions."""
        if seen.own is None or seen.own[1] is None:
            return 0.0
        t_prev, own_prev = seen.own[1]
        grid = t_prev + self.hz.kh[1:]
        cover = times <= grid[-1] + 1e-9
        if not np.any(cover):
            return 0.0
        old = np.stack([np.interp(times[cover], grid, own_prev[:, i]) for i in range(3)], 1)
        change = float(scaled_distance(own[cover], old, self.cfg.theta_z).max())
        return change * float(self._per_step(seen.own[0][0] - t_prev))

    def _per_step(self, apart: np.ndarray | float) -> np.ndarray:
        """The share of a change between versions `apart` seconds apart that falls in one step."""
        return np.minimum(1.0, self.hz.h / np.maximum(apart, 1e-9))

    def _directions(
        self, s: _Selected, band: float | None, noncoop_from_now: bool
    ) -> np.ndarray | None:
        """The rows' normals where they are not the usual ones (own - other, per step)."""
        cfg, sel = self.cfg, s.sel
        others, own, own_now = s.others[sel], s.own[sel], s.own_now[sel]
        directions = None
        if cfg.normals == "held":
            directions = held_directions(
                own, others, own_now, s.now[sel], self.r_safe, cfg.theta_z, cfg.normal_twist
            )
        planar = self.planar(band)
        if planar:
            # The band cannot hold a vertical separation (theta_z r'_min): a normal with a z
            # component only makes the pair push each other up and down against the band
            # (noise in z starts it). Horizontal normals keep |dxy| >= r'_min, hence the
            # ellipsoidal distance too.
            directions = (own - others) if directions is None else directions.copy()
            directions[..., 2] = 0.0
        if noncoop_from_now and np.any(~s.coop[sel]):
            nc = ~s.coop[sel]
            directions = (own - others) if directions is None else directions.copy()
            directions[nc] = own_now[nc, None, :] - others[nc]
            if planar:
                directions[..., 2] = 0.0
        if np.any(s.obstacle[sel]):
            # An obstacle stands on the ground and reaches above the band: no passing over it.
            directions = (own - others) if directions is None else directions.copy()
            directions[s.obstacle[sel], :, 2] = 0.0
        return directions

    def _prices(self, valid: list[APT], s: _Selected, t: float) -> np.ndarray:
        """(n_act, K) the factor each neighbour's rows are scaled by, per step.

        Rows of a neighbour whose plan is stale or who does not cooperate are scaled up, which
        multiplies their price in the slack QP (the hard QP is unchanged): such a neighbour
        may not be where, or avoid us as, we assume, so its separation must give way last.
        A fresh cooperative neighbour's rows are priced by how little the plan can still move
        there (reach_price_factors): a shortfall planned a few steps ahead is flown a few
        steps later, when no input can undo it.
        """
        sel = s.sel
        age = t - np.array([valid[j].t0 for j in sel])
        stale = ~s.coop[sel] | (age > STALE_STEPS * self.hz.h)
        return np.where(stale[:, None], self.cfg.stale_collision_price, self._reach_prices[None, :])

    def _write(
        self,
        C: np.ndarray,
        rhs: np.ndarray,
        scale: np.ndarray,
        s: _Selected,
        P0: np.ndarray,
        values: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The scaled rows' entries into a copy of `values`, and their lower bounds (n_act, K):
        C U >= rhs - C P0, tightened by the backoff and (after step 1) the buffer, free before
        the first step at risk less risk_lead."""
        cfg, lay, K = self.cfg, self.lay, self.hz.K
        t_rows, _, t_axis, t_coef = lay.coll_t
        n_act = s.sel.size
        start = lay.coll_start
        out = values.copy()
        out[start : start + n_act * lay.coll_len] = (C[:, t_rows, t_axis] * t_coef).ravel()
        low = rhs - np.einsum("skd,kd->sk", C, P0) + self.backoff * scale
        low[:, 1:] += cfg.collision_buffer * scale[:, 1:]  # in metres, as the row is scaled
        first = np.maximum(s.k_risk[s.sel] - cfg.risk_lead, 0)
        low[np.arange(K)[None, :] < first[:, None]] = -INF
        return out, low

    def planar(self, band: float | None) -> bool:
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

    def obstacle_apts(self, hull: HullConstraint) -> list[APT]:
        """The hull's moving obstacles as non-cooperative neighbours with negative ids (-1 - id):
        points at their path's times, a margin that makes the row keep their disc plus r'/2
        (at least r', the row's own), horizontal normals (_directions: they stand on the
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

    def given_up(self, apts: Sequence[APT], t: float) -> np.ndarray:
        """(N, K): what each neighbour's plan gave up of its half of our separation, at our
        step times t + h .. t + Kh; kept on top of our half if shortfall_margin is on."""
        if not self.cfg.shortfall_margin:
            return np.zeros((len(apts), self.hz.K))
        given = shortfalls_at(apts, t + self.hz.kh[1:])
        # Only from a neighbour that planned with our latest plan (one step old: it answers
        # it). A stale one's rows are priced up already (stale_collision_price); its shortfall
        # on top would push us out of the tube for a squeeze that may be long over.
        fresh = np.array([a.cooperative and t - a.t0 <= STALE_STEPS * self.hz.h for a in apts])
        given[~fresh] = 0.0
        return given
