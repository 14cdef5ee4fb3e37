"""Local convex hulls of the tube (paper section 3.3, "linearisation within local sub-tubes").

For an agent at p: sample effective cross-sections of the tube around p (from `look_behind`
behind to the field of view ahead), clip them to the field-of-view disk, take their convex hull
and CHECK it lies in the effective tube; if not (the inner side of a bend), shrink the extent by
bisection until it does. The smallest candidate, a slice of the quadrangle that holds the agent,
is always inside. Then drop vertices down to `max_vertices` (for a convex polygon this only
shrinks it), never dropping one whose removal would exclude the agent.

An agent outside the effective tube gets the hull around the nearest point inside it, flagged
`outside` (the planner softens its tube rows); the hull is never empty. The polygon work (the
clipped convex hull, the cuts along inner walls and clear of obstacles, simplification,
half-spaces) is in tube_service.hull_cuts; this module decides what a hull must hold and when it
is rebuilt.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import shapely
import shapely.affinity

from swarm_runtime.config.tube import HullConfig
from swarm_runtime.geometry import HullConstraint
from tube_service.hull_cuts import candidate_ring, halfspaces, simplify
from tube_service.tube import Tube
from tube_service.wall_motion import WallMotion

_MIN_SLICE = 0.05  # stations: half-width of the always-valid slice around the agent
_CARRIED_EXTRA = (0.0, 2e-3, 1e-2)  # m: further shrinks tried for a drifting hull's region


@dataclass(frozen=True, eq=False)
class AgentTask:
    """What an agent does in the tube: its lane and where it leaves."""

    lane: float  # signed lateral offset of the agent's lane from the centreline (m)
    exit_slot: np.ndarray  # (3,) the agent's final goal, past/at the tube end
    # Hold at this arc length, short of the slot, until told otherwise (tube_service.exits: a
    # row is entered only once the rows beyond it are full). None: go to the slot.
    wait_s: float | None = None
    # The agent travels from the tube's end to its start (layout): the tube service keeps its
    # hull, queue and exit row in the reversed tube's frame (tube_service.direction).
    from_end: bool = False

    def __post_init__(self) -> None:
        slot = np.asarray(self.exit_slot, dtype=float).reshape(-1)
        if slot.shape != (3,) or not np.all(np.isfinite(slot)):
            raise ValueError(f"exit_slot must be 3 finite values, got {self.exit_slot!r}")
        object.__setattr__(self, "exit_slot", slot)


# An agent that stayed within STALL_DISTANCE of one place for STALL_TIME with its sub-goal
# outside its hull is stalled (HullManager._stalled). Long enough that an agent held up for a
# moment by its neighbours keeps its sub-goal.
STALL_DISTANCE = 0.05
STALL_TIME = 3.0

# --- sub-goal ---------------------------------------------------------------------------------


def subgoal_point(tube: Tube, s_goal: float, task: AgentTask, cfg: HullConfig) -> np.ndarray:
    """The point at arc length s_goal offset to the agent's lane, kept inside the effective tube."""
    u = np.array([tube.station(s_goal)])
    right, left = tube.chain_section(u)
    right, left = right[0], left[0]
    width = float(np.linalg.norm(left - right))
    inset = min(cfg.goal_inset / width, 0.5) if width > 0 else 0.5
    lam = float(np.clip(0.5 + task.lane / width, inset, 1.0 - inset)) if width > 0 else 0.5
    z = float(np.clip(task.exit_slot[2], tube.z_min, tube.z_max))
    xy = right + lam * (left - right)
    return np.array([xy[0], xy[1], z])


def exit_s(tube: Tube, task: AgentTask) -> float:
    """Arc length of the agent's exit slot, or of where it is to wait: sub-goals go no further
    (an agent aiming past its slot overshoots it into the rows beyond, which the agents still
    to arrive must cross)."""
    s = min(tube.project(task.exit_slot[:2]), tube.length)
    return s if task.wait_s is None else min(s, task.wait_s)


# --- geometry helpers -------------------------------------------------------------------------


def locate(tube: Tube, p_xy: np.ndarray) -> float | None:
    """Station u whose (chain-interpolated) cross-section passes through p, or None if p is
    outside the effective tube.

    In quadrangle i the sections are R(f) -> L(f) with R, L linear in f; p lies on one when
    cross(L(f) - R(f), p - R(f)) = 0, a quadratic in f.
    """
    left, right = tube._chains
    i0 = min(int(tube.station(tube.project(p_xy))), tube.n - 2)
    for i in sorted(range(max(0, i0 - 2), min(tube.n - 1, i0 + 3)), key=lambda j: abs(j - i0)):
        f = _section_param(right[i], right[i + 1], left[i], left[i + 1], p_xy)
        if f is not None:
            return i + f
    return None


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _section_param(
    r0: np.ndarray, r1: np.ndarray, l0: np.ndarray, l1: np.ndarray, p: np.ndarray
) -> float | None:
    """f in [0, 1] such that p lies on the segment R(f) -> L(f) of one quadrangle, or None."""
    a, c, dr = p - r0, l0 - r0, r1 - r0
    e = (l1 - l0) - dr
    qa, qb, qc = -_cross(e, dr), _cross(e, a) - _cross(c, dr), _cross(c, a)
    if abs(qa) < 1e-12:
        roots = [-qc / qb] if abs(qb) > 1e-15 else []
    else:
        disc = qb * qb - 4.0 * qa * qc
        if disc < 0.0:
            return None
        sq = math.sqrt(disc)
        roots = [(-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)]
    for f in roots:
        if -1e-9 <= f <= 1.0 + 1e-9:
            f = min(max(f, 0.0), 1.0)
            d = c + f * e
            dd = float(d @ d)
            lam = float((a - f * dr) @ d) / dd if dd > 0 else -1.0
            if -1e-9 <= lam <= 1.0 + 1e-9:
                return f
    return None


def _anchor(tube: Tube, p_xy: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """A point inside the effective tube to build around, its station, and whether p is inside.

    Inside: p itself. Outside: on the cross-section through the tube point nearest to p, p's
    lateral position clipped just inside the boundary (the "nearest valid region").
    """
    u = locate(tube, p_xy)
    if u is not None:
        return p_xy, u, True
    near = shapely.shortest_line(tube.polygon(True), shapely.Point(p_xy)).coords[0]
    u = locate(tube, np.asarray(near))
    if u is None:  # rounding put the boundary point a hair outside: use its projection
        u = tube.station(tube.project(np.asarray(near)))
    right, left = tube.chain_section(np.array([u]))
    right, left = right[0], left[0]
    d = left - right
    dd = float(d @ d)
    eps = min(0.05 / math.sqrt(dd), 0.25)
    lam = float(np.clip((p_xy - right) @ d / dd, eps, 1.0 - eps))
    return right + lam * d, u, False


def _sections(
    tube: Tube, u_lo: float, u_hi: float, u_anchor: float, spacing_u: float
) -> np.ndarray:
    """Stations from u_lo to u_hi at about spacing_u, including the anchor's own station."""
    k = max(1, math.ceil((u_hi - u_lo) / spacing_u - 1e-9))
    u = np.linspace(u_lo, u_hi, k + 1)
    return np.unique(np.concatenate([u, [u_anchor]]))


def _min_slice(tube: Tube, u_anchor: float) -> np.ndarray:
    """The slice of the anchor's quadrangle within _MIN_SLICE stations: convex, inside, holds it."""
    i = min(math.floor(u_anchor), tube.n - 2)
    u0 = max(float(i), u_anchor - _MIN_SLICE)
    u1 = min(float(i + 1), u_anchor + _MIN_SLICE)
    right, left = tube.chain_section(np.array([u0, u1]))
    return np.array([right[0], right[1], left[1], left[0]])


def _blocked_ahead(
    blocked: Sequence[tuple[float, float]], s_a: float
) -> tuple[float, float] | None:
    """The first blocked interval that ends ahead of arc length s_a."""
    ahead = [iv for iv in blocked if iv[1] > s_a]
    return min(ahead, key=lambda iv: iv[0]) if ahead else None


def _backs_out(
    tube: Tube,
    block: tuple[float, float],
    s_a: float,
    threats: Sequence[np.ndarray],
    reach: float,
) -> bool:
    """An agent at s_a inside the blocked interval leaves it backwards when the nearest obstacle
    within `reach` of the interval is ahead of it along the tube (level or behind: it flies on),
    or, with none known, when it is in the back half (the interval grew back over it). The half
    says little where obstacles cross side by side and the interval splits and joins round the
    agent: one in the back half of the stretch of the obstacle ahead of both backed out towards
    them and was caught against the wall (gen-mixed-62)."""
    near = [
        s_o
        for c in threats
        if np.all(np.isfinite(c))
        and block[0] - reach <= (s_o := tube.project(c)) <= block[1] + reach
    ]
    if not near:
        return s_a - block[0] <= block[1] - s_a
    return min(near, key=lambda s_o: abs(s_o - s_a)) > s_a


def build_hull(
    tube: Tube,
    p: np.ndarray,
    task: AgentTask,
    s_goal: float,
    cfg: HullConfig,
    t: float,
    blocked: Sequence[tuple[float, float]] = (),
    stop: np.ndarray | None = None,
    pull_back: bool = False,
    threats: Sequence[np.ndarray] = (),
) -> HullConstraint:
    """The agent's local convex region of the effective tube and its sub-goal.

    `s_goal` is the sub-goal's arc length on `tube`; at (or past) the exit slot's the sub-goal is
    the exit slot (`is_final`). A blocked interval ahead caps both the hull and the sub-goal,
    which is then placed `block_standoff` before it so the agent holds. An agent the interval
    has grown over leaves it away from what blocks it (`_backs_out`): backing out, the hull
    ends at the agent's own section, so that it never flies further in, and the sub-goal goes
    `block_standoff` before the interval, at most `look_behind` back; flying on, it keeps its
    sub-goal (braking there holds it in the obstacle's way) and the hull ends at the next
    interval. `threats`: x-y of the obstacles' centres. `stop` (x-y of where the agent would
    come to rest braking now) is kept in the hull where a choice allows it: a hull that holds
    the position but not the braking path leaves the planner no feasible plan.
    `pull_back` (an agent stalled at its hull's edge, HullManager): a sub-goal the hull does not
    hold is moved back along the tube towards the agent until it does.
    """
    p = np.asarray(p, dtype=float)
    p_xy = p[:2]
    anchor, u_a, inside = _anchor(tube, p_xy)
    s_a = tube.s_at_station(u_a)

    block = _blocked_ahead(blocked, s_a)
    s_end = tube.length
    is_blocked = False
    if block is not None and block[0] - s_a < cfg.r_fov + cfg.subgoal_lookahead:
        is_blocked = True
        # The hull ends where the stretch begins, or where the agent comes to rest braking now
        # if that is further: a stretch that appears (or grows back) within its braking
        # distance leaves no plan that stops before it, and the slack QP then gives way on the
        # tube rows or its neighbours' (docs/BENCHMARKS.md, battery). What blocks stays out by
        # the obstacles' keep-out cut (hull_cuts.clear_of).
        s_stop = tube.project(stop) if stop is not None and inside else s_a
        if block[0] > s_a:
            s_end = max(block[0], s_stop)
            s_goal = min(s_goal, max(s_a, block[0] - cfg.block_standoff))
        elif _backs_out(tube, block, s_a, threats, cfg.r_fov):  # no further in, back out
            s_end = max(s_a, s_stop)
            s_goal = min(s_goal, max(block[0] - cfg.block_standoff, s_a - cfg.look_behind, 0.0))
        else:  # flies on out, up to the next stretch
            beyond = _blocked_ahead(blocked, block[1] + 1e-9)
            if beyond is not None and beyond[0] > block[1]:
                s_end = max(beyond[0], s_stop)
                s_goal = min(s_goal, max(s_a, beyond[0] - cfg.block_standoff))
    s_exit = exit_s(tube, task)
    is_final = task.wait_s is None and s_goal >= s_exit - 1e-9 and s_end >= s_exit
    goal = task.exit_slot.copy() if is_final else subgoal_point(tube, s_goal, task, cfg)

    centre = p_xy if np.linalg.norm(p_xy - anchor) < 0.5 * cfg.r_fov else anchor
    stop_xy = [] if stop is None or not inside else [np.asarray(stop, dtype=float)[:2]]
    verts = _fit(tube, anchor, u_a, s_a, s_end, centre, cfg, [*stop_xy, goal[:2]])
    verts = simplify(verts, cfg.max_vertices, [anchor, *stop_xy, goal[:2]])
    A, b = halfspaces(verts)
    if pull_back and not is_final and np.any(A @ goal[:2] > b + 1e-9):
        for s in np.linspace(s_goal, s_a, 9)[1:]:
            g = subgoal_point(tube, float(s), task, cfg)
            if np.all(A @ g[:2] <= b + 1e-9):
                goal = g
                break
    return HullConstraint(
        A=A,
        b=b,
        z_min=tube.z_min,
        z_max=tube.z_max,
        subgoal=goal,
        tube_version=tube.version,
        outside=not inside,
        blocked=is_blocked,
        is_final=is_final,
        # held short of its exit row, the rows beyond not yet parked (tube_service.exits)
        waiting=task.wait_s is not None and s_goal >= min(task.wait_s, s_exit) - 1e-9,
        stamp=float(t),
        vertices=verts,
    )


def _fit(
    tube: Tube,
    anchor: np.ndarray,
    u_a: float,
    s_a: float,
    s_end: float,
    centre: np.ndarray,
    cfg: HullConfig,
    prefer: Sequence[np.ndarray] = (),
) -> np.ndarray:
    """The largest candidate (bisection on the extent) that lies inside the effective tube.

    The extent behind the agent is given up before the extent ahead: a bend just behind an
    agent that has rounded it should not shrink the region it is about to fly through.
    """
    u_back = tube.station(s_a - cfg.look_behind)
    u_fwd = max(tube.station(min(s_a + cfg.r_fov, s_end)), u_a)
    spacing_u = cfg.section_spacing / max(tube.length / (tube.n - 1), 1e-9)

    def attempt(back: float, fwd: float) -> np.ndarray | None:
        lo = u_a - max(back * (u_a - u_back), _MIN_SLICE)
        hi = u_a + max(fwd * (u_fwd - u_a), _MIN_SLICE)
        lo, hi = max(lo, 0.0), min(hi, float(tube.n - 1))
        u = _sections(tube, lo, hi, u_a, spacing_u)
        verts = candidate_ring(tube, u, anchor, u_a, centre, cfg.r_fov, prefer)
        if verts is None or not tube.covers(shapely.Polygon(verts)):
            return None
        return verts

    best = attempt(1.0, 1.0)
    if best is not None:
        return best
    best = attempt(0.0, 1.0)
    if best is not None:  # the full extent ahead fits: keep as much behind as also fits
        return _bisect(lambda lam: attempt(lam, 1.0), best, cfg.bisection_steps)
    best = _bisect(lambda lam: attempt(0.0, lam), None, cfg.bisection_steps)
    return best if best is not None else _min_slice(tube, u_a)


def _bisect(
    attempt: Callable[[float], np.ndarray | None], best: np.ndarray | None, steps: int
) -> np.ndarray | None:
    """The candidate of the largest extent in (0, 1) that fits, by bisection (best: at 0)."""
    lo_lam, hi_lam = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo_lam + hi_lam)
        verts = attempt(mid)
        if verts is None:
            hi_lam = mid
        else:
            best, lo_lam = verts, mid
    return best


def drifting_hull(
    motion: WallMotion,
    p: np.ndarray,
    task: AgentTask,
    s_goal: float,
    cfg: HullConfig,
    t: float,
    blocked: Sequence[tuple[float, float]] = (),
    stop: np.ndarray | None = None,
    threats: Sequence[np.ndarray] = (),
) -> HullConstraint | None:
    """The agent's hull drifting with the walls at the agent's section, or None where that
    cannot be checked safe (then the hull holds still, in the part of the tube that stays
    admissible, ElasticTube.ahead).

    A wall moving sideways at up to v_shift narrows the part common to now and the look-ahead by
    the whole move; a swarm a few agents abreast is squeezed there, and the agent at the wall
    trades its separation against the tube. A hull that moves with the tube keeps the width
    where the walls move as the agent's section does: it is built in the part of the tube of now
    that the drift carries into the tube predicted then (WallMotion.carried), and sent only if
    it lies in the tube now and, moved for the look-ahead, in the tube then (both checked).
    `s_goal` is the sub-goal's arc length on the tube of now."""
    p = np.asarray(p, dtype=float)
    now, later = motion.now, motion.later
    if not now.contains(p[:2]):
        return None  # an agent outside gets the nearest region of the tube, holding still
    drift = motion.velocity_at(now.station(now.project(p[:2])))
    if not np.all(np.isfinite(drift)) or float(np.hypot(*drift)) < 1e-6:
        return None
    shift = drift * motion.lookahead
    for extra in _CARRIED_EXTRA:  # the sections tilt with the bend: give way a little more
        tube = motion.carried(drift, extra)
        if tube is None or not tube.contains(p[:2]):
            return None
        hull = build_hull(tube, p, task, tube.s_at_station(now.station(s_goal)), cfg, t,
                          blocked, stop, threats=threats)  # fmt: skip
        region = shapely.Polygon(hull.vertices)
        moved = shapely.Polygon(hull.vertices + shift)
        if not hull.outside and now.covers(region) and later.covers(moved):
            return replace(hull, drift=drift, drift_for=motion.lookahead)
    return None


# --- per-agent manager ------------------------------------------------------------------------


class HullManager:
    """One agent's hull: decides when to rebuild it and moves its sub-goal forward monotonically.

    The sub-goal is tracked as a tube station (fractional waypoint index), which the elastic
    deformation keeps attached to the same place along the tube; its arc length never decreases
    on a fixed tube.
    """

    def __init__(self, agent_id: int, task: AgentTask, cfg: HullConfig) -> None:
        self.agent_id = agent_id
        self.task = task
        self.cfg = cfg
        self.hull: HullConstraint | None = None
        self.goal_station: float | None = None
        self.builds = 0
        self._retasked = False
        self._still: tuple[float, np.ndarray] | None = None  # since when, and where, it is still

    def retask(self, task: AgentTask) -> None:
        """A new exit slot (tube_service.exits): the next update rebuilds the hull for it."""
        self.task = task
        self._retasked = True

    def _advance(self, tube: Tube, s_p: float) -> None:
        s_new = min(s_p + self.cfg.subgoal_lookahead, exit_s(tube, self.task))
        u_new = tube.station(s_new)
        keep = self.goal_station is not None and not self._retasked  # a new slot may be nearer
        self.goal_station = max(self.goal_station, u_new) if keep else u_new

    def _reached(self, tube: Tube, p_xy: np.ndarray, s_p: float) -> bool:
        """The task trigger: near the tracked sub-goal (or already past it along the tube)."""
        assert self.goal_station is not None
        s_goal = tube.s_at_station(self.goal_station)
        if s_goal >= exit_s(tube, self.task) - 1e-9:
            return False  # the final sub-goal (exit slot) never advances
        goal = subgoal_point(tube, s_goal, self.task, self.cfg)
        near = float(np.linalg.norm(p_xy - goal[:2])) < self.cfg.subgoal_tolerance
        return near or s_p >= s_goal

    def update(
        self,
        t: float,
        p: np.ndarray,
        tube: Tube,
        obstacles_changed_near: bool,
        blocked: Sequence[tuple[float, float]] = (),
        stop: np.ndarray | None = None,
        motion: WallMotion | None = None,
        threats: Sequence[np.ndarray] = (),
        lane: float | None = None,
        merging: bool = False,
    ) -> tuple[HullConstraint, str | None]:
        """The current hull and the trigger that rebuilt it this call ("init", "task",
        "obstacle", "time", "stalled"), or None if the previous hull still holds. `stop`: see
        build_hull.
        `motion`: how the tube of now moves, for a hull that drifts with the walls
        (drifting_hull); `tube` is the part that stays admissible, for one that holds still.
        `threats`: x-y of the obstacles' centres (build_hull). `lane`: the sub-goal's lateral
        offset from `tube`'s centreline in place of the task's (`tube` a lane of the tube,
        tube_service.lanes). `merging`: the agent is outside the lane it must keep to; its
        sub-goal goes no further along the tube than the agent, so that it moves across into
        the lane behind those already in it and does not meet the other way's agents there."""
        p = np.asarray(p, dtype=float)
        s_p = tube.project(p[:2])
        if self._still is None or np.linalg.norm(p[:2] - self._still[1][:2]) >= STALL_DISTANCE:
            self._still = (t, p.copy())
        trigger: str | None = None
        if self.hull is None or self.goal_station is None:
            self._advance(tube, s_p)
            trigger = "init"
        elif self._retasked or self._reached(tube, p[:2], s_p):
            self._advance(tube, s_p)
            trigger = "task"
        elif obstacles_changed_near:
            trigger = "obstacle"
        elif t - self.hull.stamp >= self.cfg.t_max - 1e-9:
            trigger = "stalled" if self._stalled(t) else "time"
        self._retasked = False
        if trigger is not None:
            assert self.goal_station is not None
            pull_back = trigger == "stalled"
            task = self.task if lane is None else replace(self.task, lane=lane)
            s_cap = s_p if merging else None
            self.hull = self._build(
                t, p, tube, blocked, stop, motion, pull_back, threats, task, s_cap
            )
            self.builds += 1
        assert self.hull is not None
        return self.hull, trigger

    def _stalled(self, t: float) -> bool:
        """Still for STALL_TIME with a sub-goal outside the hull: the QP is optimal where the
        agent is, at the hull's edge nearest the sub-goal, and a rebuild from the same place
        gives the same hull, for good."""
        hull, still = self.hull, self._still
        if hull is None or still is None or hull.is_final or hull.blocked or hull.waiting:
            return False
        return t - still[0] >= STALL_TIME - 1e-9 and not hull.contains(hull.subgoal[:2], 1e-9)

    def _build(
        self,
        t: float,
        p: np.ndarray,
        tube: Tube,
        blocked: Sequence[tuple[float, float]],
        stop: np.ndarray | None,
        motion: WallMotion | None,
        pull_back: bool = False,
        threats: Sequence[np.ndarray] = (),
        task: AgentTask | None = None,
        s_cap: float | None = None,
    ) -> HullConstraint:
        assert self.goal_station is not None
        task = self.task if task is None else task
        s_goal = tube.s_at_station(self.goal_station)
        if s_cap is not None:
            s_goal = min(s_goal, s_cap)
        still = build_hull(tube, p, task, s_goal, self.cfg, t, blocked, stop, pull_back, threats)
        if motion is None:
            return still
        s_now = motion.now.s_at_station(self.goal_station)
        if s_cap is not None:
            s_now = min(s_now, motion.now.project(p[:2]))
        drifting = drifting_hull(motion, p, task, s_now, self.cfg, t, blocked, stop, threats)
        return still if drifting is None else drifting
