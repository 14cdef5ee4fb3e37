"""Elastic tube reconstruction around intruding obstacles (paper section 3.3).

The equations and the rules they keep: docs/METHOD.md, "Elastic reconstruction".

Each waypoint l_i of the centreline moves only along its NOMINAL normal n_i, by a lateral offset
o_i; the deformed centreline is l_i + o_i n_i and R_tube is untouched. Per update:

1. Target offsets from the obstacles (evaluated at the nominal waypoints, so the target is a
   function of where the obstacles are, not of the tube's own state, and relaxing back to
   nominal is exact):
   - potential (the paper's): for a waypoint within delta_safe of obstacle O_j,
     U = gamma / (d~ + zeta), d~ = d / delta_safe, d the distance to O_j's centre, and
     f = -grad U = gamma / (delta_safe (d~ + zeta)^2) along (l_i - c_j) / d. Its component along
     n_i, times `compliance` (m^2), is a gentle early bend that begins as soon as the obstacle
     comes within `deform_threshold` of the nominal tube: delta_safe for waypoint i is
     deform_threshold + R_i + the obstacle's bounding radius.
   - clearance floor (the gain the paper does not publish, made explicit): the smallest
     offset that keeps the deformed centreline out of footprint (+) disk(R_tube + r'_min/2 +
     clearance_margin), read off where the nominal cross-section line of waypoint i crosses
     that inflated footprint, at the obstacle's current and predicted (t + predict_horizon)
     positions. Each obstacle pushes the tube to one side (away from its centre at first, then
     remembered while that side stays feasible within `max_offset`).
   The target is max(potential, floor) per side.
2. Shape: a slope limit (cone dilation, <= max_slope m per m, so the bend stays wider than the
   tube), a max filter over 2m+1 waypoints, then the paper's Gaussian smoothing over 2m+1
   waypoints. Dilations only raise and the Gaussian averages values that are each >= the floor,
   so the smoothed target still clears the floor. Tapered to zero at both ends (ends fixed).
3. Motion: towards a larger push at up to v_shift (no jumps); back towards a smaller target by
   the restoring spring o <- target + (o - target) exp(-restore_rate dt), also capped at
   v_shift, snapping to the target within snap_tolerance (bounded return time).
4. Look-ahead (`ahead`): the tube the hulls are built in is the part of the effective tube that
   stays inside it from now until `lookahead` s later, had the target held: the agents follow a
   moving wall only through their next hulls and plans, so a hull built on the tube of now alone
   lets a wall moving at v_shift pass through an agent at the wall before it can react.
5. Check: every quadrangle of the deformed effective tube is tested (shapely) against each
   obstacle's footprint + r'_min/2; the arc-length sections that still intersect are reported
   `blocked` (obstacle too wide or too fast for v_shift, beyond max_offset, at a fixed end, or
   obstacles pushing from both sides).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.ndimage import maximum_filter1d

from swarm_runtime.config.tube import ElasticConfig
from swarm_runtime.geometry import line_crossings
from swarm_runtime.obstacles import Obstacle
from tube_service.tube import Tube, TubeGeometryError
from tube_service.wall_motion import WallMotion

_AHEAD_EXTRA = (0.0, 2e-3, 1e-2)  # m: further shrinks tried for the look-ahead tube
_SWEEP_SAMPLES = 3  # footprints joined to cover an obstacle's path over the prediction horizon
_AREA_TOL = 1e-8  # m^2: an overlap smaller than this is touching, not intrusion
_YIELD_ROUNDS = 3  # holds tried before a wall that would pass over an agent stays where it is
_YIELD_RAMP = 1.0  # m of arc length over which a held stretch joins the moving tube
_YIELD_OUTSIDE = 0.5  # m: an agent further outside the tube than this holds no wall


@dataclass(frozen=True, eq=False)
class ElasticResult:
    tube: Tube  # deformed (version increments when the shape changed)
    changed: bool
    max_shift: float  # largest waypoint move this update (<= v_shift * dt)
    blocked: tuple[tuple[float, float], ...]  # arc-length intervals (of `tube`) still intruded


def _resample(nominal: Tube, spacing: float) -> Tube:
    """The nominal tube at about `spacing` between waypoints if it is much coarser."""
    seg = np.diff(nominal.cum_length)
    if float(np.max(seg)) <= 1.5 * spacing:
        return nominal
    return Tube.polyline(
        nominal.centreline, nominal.radii, (nominal.z_min, nominal.z_max), nominal.r_safe, spacing
    )


def _merge(intervals: list[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    out: list[list[float]] = []
    for a, b in sorted(intervals):
        if out and a <= out[-1][1] + 1e-9:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return tuple((float(a), float(b)) for a, b in out)


class ElasticTube:
    """Owns the nominal tube and its deformed copy; `step` advances the deformation."""

    def __init__(self, nominal: Tube, cfg: ElasticConfig, eps: float | None = None) -> None:
        """`eps`: the agents' uncertainty margin (m), the yield margin "eps" stands for (None:
        the planner's default)."""
        self.cfg = cfg
        self.yield_margin = cfg.yield_distance(eps)
        self.nominal = _resample(nominal, cfg.waypoint_spacing)
        nom = self.nominal
        self._base = nom.centreline
        self._tang = nom.tangents
        self._norm = nom.normals
        self._rt = nom.effective_radii
        self._s = nom.cum_length
        self.offset = np.zeros(nom.n)
        self.velocity = np.zeros(nom.n)  # offset rate over the last update (m/s)
        self.target = np.zeros(nom.n)  # shaped target of the last update
        self.target_rate = np.zeros(nom.n)  # its change per second over the last update
        self.tube = nom
        self.updates = 0
        self.ahead_fallbacks = 0  # look-ahead tubes refused (not inside the current one, or fold)
        self._ahead: dict[float, Tube] = {}  # look-ahead tubes of this update, by look-ahead
        self._ahead_update = -1
        self._motion: tuple[float, int, WallMotion | None] | None = None  # cached as _ahead
        self.fold_rejections = 0  # updates refused because the bent tube would fold
        self._side: dict[int, float] = {}  # push side remembered per obstacle
        self._inflated: dict[int, tuple[Obstacle, np.ndarray]] = {}
        m = cfg.smoothing_half_width
        j = np.arange(-m, m + 1, dtype=float)
        self._kernel = np.exp(-0.5 * (j / cfg.smoothing_sigma) ** 2)
        self._norm_w = np.convolve(np.ones(nom.n), self._kernel, mode="same")
        self._taper = cfg.max_slope * np.minimum(self._s, self._s[-1] - self._s)

    # --- targets ------------------------------------------------------------------------------

    def _inflated_vertices(self, ob: Obstacle) -> np.ndarray:
        """Footprint (+) disk(max R_tube + r'_min/2 + margin), centred at the origin."""
        cached = self._inflated.get(ob.obstacle_id)
        if cached is not None and cached[0] is ob:
            return cached[1]
        grow = float(np.max(self._rt)) + 0.5 * self.nominal.r_safe + self.cfg.clearance_margin
        poly = shapely.Polygon(ob.local_vertices).buffer(grow, quad_segs=8)
        verts = np.asarray(poly.exterior.coords)[:-1]
        self._inflated[ob.obstacle_id] = (ob, verts)
        return verts

    def _floor(self, ob: Obstacle, t: float, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Offsets needed at waypoints idx to clear ob on the + side and on the - side, at its
        current and predicted positions."""
        local = self._inflated_vertices(ob)
        pos = np.zeros(idx.size)
        neg = np.zeros(idx.size)
        times = (t, t + self.cfg.predict_horizon) if self.cfg.predict_horizon > 0 else (t,)
        for tk in times:
            hit, lo, hi = line_crossings(
                local + ob.position_at(tk), self._base[idx], self._tang[idx], self._norm[idx]
            )
            pos = np.maximum(pos, np.where(hit, np.maximum(hi, 0.0), 0.0))
            neg = np.maximum(neg, np.where(hit, np.maximum(-lo, 0.0), 0.0))
        return pos, neg

    def _choose_side(self, ob: Obstacle, need_pos: float, need_neg: float, eta_c: float) -> float:
        """+1 or -1: the remembered side while feasible, else the cheaper feasible one."""
        limit = self.cfg.max_offset
        prev = self._side.get(ob.obstacle_id)
        need = {1.0: need_pos, -1.0: need_neg}
        if prev is not None and need[prev] <= limit:
            return prev
        away = -1.0 if eta_c > 0 else 1.0
        if need_pos == need_neg:
            return away
        return 1.0 if need_pos < need_neg else -1.0

    def _targets(self, t: float, obstacles: Sequence[Obstacle]) -> tuple[np.ndarray, np.ndarray]:
        """Raw per-waypoint push demands on the + side and the - side (before shaping)."""
        cfg = self.cfg
        n = self.nominal.n
        dem_pos, dem_neg = np.zeros(n), np.zeros(n)
        seen = set()
        for ob in obstacles:
            if ob.height <= self.nominal.z_min:
                continue  # below the altitude band: it does not intrude
            c = ob.position_at(t)
            rel = self._base - c
            d = np.hypot(rel[:, 0], rel[:, 1])
            bound = ob.bounding_radius()
            delta = cfg.deform_threshold + self.nominal.radii + bound
            reach = (
                np.max(self._rt) + 0.5 * self.nominal.r_safe + cfg.clearance_margin + bound
            ) + float(np.linalg.norm(ob.velocity_at(t))) * cfg.predict_horizon
            idx = np.flatnonzero((d <= delta) | (d <= reach))
            if idx.size == 0:
                continue
            seen.add(ob.obstacle_id)
            f_pos, f_neg = self._floor(ob, t, idx)
            eta_c = float(-(rel[idx] * self._norm[idx]).sum(axis=1)[np.argmin(d[idx])])
            side = self._choose_side(
                ob, float(f_pos.max(initial=0.0)), float(f_neg.max(initial=0.0)), eta_c
            )
            self._side[ob.obstacle_id] = side
            pot = self._potential(rel[idx], d[idx], delta[idx], self._norm[idx], side)
            demand = np.maximum(np.where(side > 0, f_pos, f_neg), pot)
            if side > 0:
                dem_pos[idx] = np.maximum(dem_pos[idx], demand)
            else:
                dem_neg[idx] = np.maximum(dem_neg[idx], demand)
        for oid in [k for k in self._side if k not in seen]:
            del self._side[oid]  # gone: choose afresh if it comes back
        return dem_pos, dem_neg

    def _potential(
        self, rel: np.ndarray, d: np.ndarray, delta: np.ndarray, norm: np.ndarray, side: float
    ) -> np.ndarray:
        """compliance * (f . n) on the chosen side, f = -grad gamma / (d/delta + zeta)."""
        cfg = self.cfg
        active = d <= delta
        dn = np.where(active, d / delta, 1.0)
        mag = cfg.gamma / (delta * (dn + cfg.zeta) ** 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            lateral = np.where(d > 0, (rel * norm).sum(axis=1) / d, 0.0)
        return np.where(active, cfg.compliance * np.maximum(side * mag * lateral, 0.0), 0.0)

    def _shape(self, demand: np.ndarray) -> np.ndarray:
        """Slope-limit, max-filter, Gaussian-smooth, cap and taper one side's demand."""
        if not np.any(demand > 0.0):
            return np.zeros_like(demand)
        cfg = self.cfg
        j = np.flatnonzero(demand > 0.0)
        cone = demand[j][None, :] - cfg.max_slope * np.abs(self._s[:, None] - self._s[j][None, :])
        y = np.maximum(cone.max(axis=1), 0.0)
        y = maximum_filter1d(y, 2 * cfg.smoothing_half_width + 1, mode="constant", cval=0.0)
        y = np.convolve(y, self._kernel, mode="same") / self._norm_w
        y = np.minimum(np.minimum(y, cfg.max_offset), self._taper)
        y[0] = y[-1] = 0.0
        return y

    # --- motion -------------------------------------------------------------------------------

    def _move(self, target: np.ndarray, dt: float) -> np.ndarray:
        """Rate-limited move of the offsets towards the target: a push straight there, otherwise
        the restoring spring; at most v_shift, and (with wall_accel set) the wall's speed
        changing by at most wall_accel per second, so that an agent at a wall can follow it."""
        cfg = self.cfg
        o = self.offset
        pushing = (target * o >= 0.0) & (np.abs(target) > np.abs(o))
        relaxed = target + (o - target) * math.exp(-cfg.restore_rate * dt)
        cap = cfg.v_shift * dt
        lo, hi = np.full_like(o, -cap), np.full_like(o, cap)
        if cfg.wall_accel is not None:
            ease = cfg.wall_accel * dt
            lo = np.maximum((self.velocity - ease) * dt, -cap)
            hi = np.minimum((self.velocity + ease) * dt, cap)
        step = np.where(pushing, target - o, relaxed - o)
        step = np.clip(step, lo, np.maximum(lo, hi))
        new = np.clip(o + step, -cfg.max_offset, cfg.max_offset)
        snap = ~pushing & (np.abs(new - target) < cfg.snap_tolerance)
        new = np.where(snap & (np.abs(target - o) <= cap), target, new)
        new[0] = new[-1] = 0.0
        return np.minimum(np.abs(new), np.maximum(self._taper, np.abs(o))) * np.sign(new)

    @property
    def moving(self) -> bool:
        """The walls moved at the last update or are yet to reach their target."""
        return bool(np.any(self.velocity) or np.any(self.offset != self.target))

    def ahead(self, lookahead: float) -> Tube:
        """The tube whose effective region is the current one intersected with the one `lookahead`
        s later (moving at the same rates towards the target extrapolated at its last rate):
        what stays admissible.

        Each waypoint's effective section spans o +- R_tube along the nominal normal; over the
        look-ahead it moves from o to o', so the part common to both is centred at (o + o') / 2 with
        a radius smaller by |o' - o| / 2. The deformed sections tilt with the bend, so that tube
        can poke out of the current one; then the current centreline with every radius smaller by
        the whole move |o' - o| is taken (inside the current tube, and a wall that moves by d
        along the nominal normal moves by at most d along the tilted one). Only if that folds too
        is it the current tube (`ahead_fallbacks` counts it): a wall's move is never ignored
        because the bend tilts its sections.
        """
        if lookahead <= 0.0:
            return self.tube
        if self._ahead_update != self.updates:
            self._ahead, self._ahead_update = {}, self.updates
        cached = self._ahead.get(lookahead)
        if cached is not None:
            return cached
        later = self._later(lookahead)
        move = np.abs(later - self.offset)
        out = self.tube
        if np.any(move > 1e-9):
            out = self._common_part(later, move)
        self._ahead[lookahead] = out
        return out

    def _later(self, lookahead: float) -> np.ndarray:
        """The offsets `lookahead` s ahead: moving at the same rates towards the target
        extrapolated at its last rate."""
        return self._move(self.target + self.target_rate * lookahead, lookahead)

    def motion(self, lookahead: float) -> WallMotion | None:
        """The tube's predicted motion over `lookahead` s; None while nothing moves (or the
        tube it predicts would fold)."""
        if lookahead <= 0.0:
            return None
        cached = self._motion
        if cached is not None and cached[:2] == (lookahead, self.updates):
            return cached[2]
        later = self._later(lookahead)
        out: WallMotion | None = None
        if np.any(np.abs(later - self.offset) > 1e-9):
            try:
                tube = self.nominal.with_centreline(
                    self._base + later[:, None] * self._norm, self.tube.version
                )
            except TubeGeometryError:
                tube = None
            if tube is not None:
                offsets = (self.offset.copy(), later)
                out = WallMotion(self.tube, tube, lookahead, self.nominal, offsets)
        self._motion = (lookahead, self.updates, out)
        return out

    def _common_part(self, later: np.ndarray, move: np.ndarray) -> Tube:
        nom, moving = self.nominal, move > 1e-9
        mid = 0.5 * (later + self.offset)
        candidates = [
            (self._base + mid[:, None] * self._norm, nom.radii - 0.5 * move - extra * moving)
            for extra in _AHEAD_EXTRA
        ]
        candidates.append((self.tube.centreline, nom.radii - move - _AHEAD_EXTRA[-1] * moving))
        for shape, radii in candidates:
            try:
                cand = Tube(
                    shape, np.maximum(radii, 1e-3), nom.z_min, nom.z_max, nom.r_safe,
                    self.tube.version,
                )  # fmt: skip
            except TubeGeometryError:
                continue
            if self.tube.covers(cand.polygon(True)):
                return cand
        self.ahead_fallbacks += 1
        return self.tube

    def _sweep_times(self, t: float) -> np.ndarray:
        """The times an obstacle's path over the prediction horizon is sampled at."""
        return np.linspace(t, t + self.cfg.predict_horizon, _SWEEP_SAMPLES)

    def _swept(self, ob: Obstacle, t: float) -> shapely.Geometry:
        """The ground the obstacle covers from t to t + predict_horizon (its footprint at a few
        times along the way, each pair joined by their convex hull)."""
        horizon = self.cfg.predict_horizon
        times = self._sweep_times(t)
        at = [ob.position_at(float(tk)) for tk in times]
        if horizon <= 0.0 or all(np.array_equal(p, at[0]) for p in at):
            return ob.footprint(t)  # still over the horizon (or yet to start beyond it)
        prints = [ob.footprint(float(tk)) for tk in times]
        return shapely.union_all(
            [shapely.convex_hull(shapely.union(a, b)) for a, b in itertools.pairwise(prints)]
        )

    def _blocked(self, tube: Tube, t: float, obstacles: Sequence[Obstacle]) -> list[tuple]:
        """Arc-length sections of `tube` whose effective quadrangles meet footprint + r'_min/2,
        the footprint swept over predict_horizon: an agent holds before where the obstacle is
        going, not only where it is, so that it is not overtaken while it holds."""
        out: list[tuple[float, float]] = []
        half = 0.5 * tube.r_safe
        reach_base = float(np.max(tube.radii)) + half + float(np.max(np.diff(tube.cum_length)))
        cum = tube.cum_length
        for ob in obstacles:
            if ob.height <= tube.z_min:
                continue
            c = ob.position_at(t)
            d = np.hypot(*(tube.centreline - c).T)
            times = self._sweep_times(t)
            sweep = max(float(np.linalg.norm(ob.position_at(float(tk)) - c)) for tk in times)
            near = np.flatnonzero(d <= reach_base + ob.bounding_radius() + sweep)
            if near.size == 0:
                continue
            segs = np.unique(np.clip(np.concatenate([near - 1, near]), 0, tube.n - 2))
            quads = shapely.polygons(tube.quads(True)[segs])
            keep = self._swept(ob, t).buffer(half, quad_segs=8)
            shapely.prepare(keep)
            hit = shapely.intersects(keep, quads)
            if not np.any(hit):
                continue
            # a quadrangle of a strongly bent tube can twist (its two sides cross): made valid,
            # it is the same ground, and the intersection is defined
            area = shapely.area(shapely.intersection(keep, shapely.make_valid(quads[hit])))
            for i in segs[hit][area > _AREA_TOL]:
                out.append((float(cum[i]), float(cum[i + 1])))
        return out

    def _shifted(self, offsets: np.ndarray) -> Tube:
        """The tube at these offsets (TubeGeometryError if it folds)."""
        shape = self._base + offsets[:, None] * self._norm
        return self.nominal.with_centreline(shape, self.tube.version + 1)

    def _placed(self, new: np.ndarray, occupants: np.ndarray | None) -> tuple[np.ndarray, Tube]:
        """The offsets `new` and their tube, the walls yielding to `occupants` if given
        (TubeGeometryError if the tube would fold)."""
        if occupants is None:
            return new, self._shifted(new)
        return self._yielding(new, occupants)

    def _straight_step(
        self, new: np.ndarray, target: np.ndarray, occupants: np.ndarray | None
    ) -> tuple[np.ndarray, Tube]:
        """When the rate-limited move `new` would fold the tube: the same distance straight
        towards the target instead, or no move (`fold_rejections`).

        The rate limit moves each waypoint on its own, and the walls' yielding holds some of
        them back, so the offsets can bend more sharply than either the current shape or the
        target: a stopped obstacle's deformation, eased around queued agents, came to a shape
        whose every next move folded, and the tube stood half-deformed for good (the stretch
        stayed blocked, the queue waited forever). A step along target - offset is a blend of
        two shapes that do not fold; scaled so that no waypoint moves further than the largest
        move of `new`, it keeps the speed limit."""
        move = target - self.offset
        reach = float(np.max(np.abs(move)))
        if reach > 1e-12:
            frac = min(1.0, float(np.max(np.abs(new - self.offset))) / reach)
            try:
                return self._placed(self.offset + frac * move, occupants)
            except TubeGeometryError:
                pass
        self.fold_rejections += 1
        return self.offset.copy(), self.tube

    def _yielding(self, new: np.ndarray, occupants: np.ndarray) -> tuple[np.ndarray, Tube]:
        """The offsets `new` and their tube, held back where a wall would pass over an agent.

        A wall moves over an agent only as far as the agent has moved out of its way: an agent
        measured at least the yield margin inside stays that far inside, one nearer the wall or
        outside it gets no nearer or further out (one more than _YIELD_OUTSIDE out is in no
        wall's way: parked past the tube's end, say). The agents follow a moving wall through
        their look-ahead hulls (`ahead`), which still show where the walls are going; a wall
        that passed over an agent that could not make room (a packed group held short of a
        blocked stretch) would leave it outside. Where an agent would be passed over, the tube's
        move is held within `hold` of its station (the wall nearest an agent can belong to a
        section that far along a bent tube) and eases back in over _YIELD_RAMP.
        """
        tube = self._shifted(new)
        now = self.tube.clearances(occupants) if occupants.size else np.zeros(0)
        occupants, now = occupants[now > -_YIELD_OUTSIDE], now[now > -_YIELD_OUTSIDE]
        if occupants.size == 0:
            return new, tube
        keep = np.minimum(now, self.yield_margin)
        hold = 2.0 * float(np.max(self.nominal.radii))
        step = new - self.offset
        for held in range(_YIELD_ROUNDS + 1):
            over = tube.clearances(occupants) < keep - 1e-9
            if not over.any():
                return self.offset + step, tube
            if held == _YIELD_ROUNDS:
                break
            ease = np.ones_like(step)
            for p in occupants[over]:
                far = np.abs(self._s - self.nominal.project(p)) - hold
                ease = np.minimum(ease, np.clip(far / _YIELD_RAMP, 0.0, 1.0))
            step = step * ease
            tube = self._shifted(self.offset + step)
        return self.offset.copy(), self.tube

    def step(
        self,
        t: float,
        dt: float,
        obstacles: Sequence[Obstacle],
        occupants: np.ndarray | None = None,
    ) -> ElasticResult:
        """Advance the deformation by one update of length dt at run time t. `occupants` (k, 2):
        where the agents are; the walls yield to them (`_yielding`)."""
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        dem_pos, dem_neg = self._targets(t, obstacles)
        target = self._shape(dem_pos) - self._shape(dem_neg)
        self.target_rate = (target - self.target) / dt
        self.target = target
        self.updates += 1
        new = self._move(target, dt)
        changed = not np.array_equal(new, self.offset)
        if changed:
            pts = None
            if occupants is not None and self.cfg.yield_to_agents:
                pts = np.asarray(occupants, dtype=float).reshape(-1, 2)
                pts = pts[np.all(np.isfinite(pts), axis=1)]
            try:
                new, tube = self._placed(new, pts)
            except TubeGeometryError:
                new, tube = self._straight_step(new, target, pts)
            changed = not np.array_equal(new, self.offset)
        max_shift = float(np.max(np.abs(new - self.offset))) if changed else 0.0
        if changed:
            self.tube = tube
            self.velocity = (new - self.offset) / dt
            self.offset = new
        else:
            self.velocity = np.zeros_like(self.velocity)
        blocked = _merge(self._blocked(self.tube, t, obstacles))
        return ElasticResult(self.tube, changed, max_shift, blocked)
