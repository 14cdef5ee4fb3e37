"""The tube service as a pure core: obstacles and agent positions in, tube and hulls out.

The service process and the one-process simulation are thin shells over `TubeServiceCore.step`.
Per step: the elastic tube deforms around the obstacles; then every agent's HullManager decides
whether its hull must be rebuilt, in the part of the tube that stays admissible over the next
`wall_lookahead_steps` updates (ElasticTube.ahead), a subset of the current effective tube. The
core supplies the obstacle trigger: the tube near the agent moved (more than `rebuild_shift`
within the agent's reach) or the blocked sections changed, or an obstacle's predicted path (now
to now + predict_horizon) newly comes within its bounding radius plus r'_min/2 of the agent's
hull.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import shapely

from swarm_runtime.config.tube import TubeConfig
from swarm_runtime.geometry import HullConstraint, ObstaclePath
from swarm_runtime.obstacles import Obstacle
from tube_service.direction import DerivedTubes, ReversedView, mirrored_blocked, mirrored_task
from tube_service.elastic import ElasticTube
from tube_service.exits import ExitAssigner
from tube_service.hull import AgentTask, HullManager
from tube_service.hull_cuts import clear_of
from tube_service.lanes import lane_blocked, lane_bounds, lane_tube, oncoming
from tube_service.tube import Tube


@dataclass(frozen=True, eq=False)
class TubeUpdate:
    t: float
    tube: Tube
    changed: bool
    blocked: tuple[tuple[float, float], ...]
    hulls: dict[int, HullConstraint]  # current hull of every agent
    exits: dict[int, np.ndarray]  # every agent's current exit slot (3,)
    triggers: dict[int, str]  # agents whose hull was rebuilt this step, and why


_PARTIAL_LOOKAHEAD = (0.5, 0.25)  # fractions of the look-ahead tried for an agent outside it


def queue_starts(
    tube: Tube,
    stations: Mapping[int, float],
    blocked: Sequence[tuple[float, float]],
    spacing: float,
    standoff: float,
) -> dict[int, tuple[tuple[float, float], ...]]:
    """Per agent queued before a blocked stretch: the blocked intervals with that stretch begun
    further back, by the rows of the queue ahead of it.

    The agents behind a stretch (`stations`: arc length on `tube`) are ranked by how near they
    are to it and filled into rows `spacing` apart from its start backwards, as many abreast as
    fit across the effective tube at that `spacing`; an agent's stretch begins at its row. Its
    hull then ends there and its sub-goal holds `standoff` (block_standoff) before, so the queue
    forms with room to give. One already past its row holds where it is: its stretch begins
    `standoff` ahead of it, the room it brakes in.
    """
    out: dict[int, tuple[tuple[float, float], ...]] = {}
    if spacing <= 0:
        return out
    ivs = sorted(blocked)
    for k, (a, b) in enumerate(ivs):
        prev_end = ivs[k - 1][1] if k else -math.inf
        queue = sorted((s, aid) for aid, s in stations.items() if prev_end <= s < a)
        row_start, left = a, None
        for s_agent, aid in reversed(queue):
            if left is None or left == 0:
                if left == 0:
                    row_start -= spacing
                width = 2.0 * float(tube.effective_radius_at(max(row_start, 0.0)))
                left = int(width // spacing) + 1
            left -= 1
            start = max(row_start, min(s_agent + standoff, a))
            out[aid] = (*ivs[:k], (start, b), *ivs[k + 1 :])
    return out


class TubeServiceCore:
    """Elastic tube plus one HullManager per agent."""

    def __init__(
        self,
        nominal: Tube,
        tasks: Mapping[int, AgentTask],
        cfg: TubeConfig,
        planning_step: float | None = None,
        eps: float | None = None,
    ) -> None:
        """`eps`: the agents' uncertainty margin (PlannerConfig.eps), which walls keep from
        where an agent is measured (ElasticConfig.yield_margin "eps"; None: the default's)."""
        self.cfg = cfg
        # The agents' h, if updates come more often than they plan: the walls' look-ahead is
        # counted in planning steps (None: one update per step, as under the sim clock).
        self.planning_step = planning_step
        self.elastic = ElasticTube(nominal, cfg.elastic, eps)
        # Agents travelling from the tube's end work in the reversed tube's frame throughout
        # (tube_service.direction); `tasks` are in the tube's own.
        self.from_end = frozenset(aid for aid, task in tasks.items() if task.from_end)
        self._reversed = ReversedView(nominal)
        # Two-way traffic: lanes of the tubes hulls are built in (tube_service.lanes).
        self._lanes = DerivedTubes(lane_tube) if cfg.traffic == "two-way" else None
        self._lane_mode: dict[int, str] = {}  # "lane", "merge" (heading for it) or ""
        own = {
            aid: mirrored_task(task, nominal.length) if aid in self.from_end else task
            for aid, task in tasks.items()
        }
        self.managers = {aid: HullManager(aid, task, cfg.hull) for aid, task in own.items()}
        # One pool of exit slots per end: an agent is handed only slots at the end it travels
        # to, so agents that swap ends arrive only by crossing.
        self.exits: list[tuple[ExitAssigner, bool]] = []
        if cfg.exits == "by_arrival":
            for from_end in (False, True):
                pool = {a: t for a, t in own.items() if (a in self.from_end) == from_end}
                if pool or not from_end:  # agents without a task join the tube's own pool
                    tube = self._reversed.tube(nominal) if from_end else nominal
                    claim, park = cfg.exit_claim_distance, cfg.exit_park_distance
                    self.exits.append((ExitAssigner(tube, pool, claim, park), from_end))
        self.default_tasks = 0  # agents that reported a position without a task
        self._built_on: dict[int, tuple[Tube, tuple[tuple[float, float], ...]]] = {}
        self._hull_poly: dict[int, tuple[HullConstraint, shapely.Polygon]] = {}
        self._intruders: dict[int, frozenset[int]] = {}
        self._motion: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}  # t, p, v estimate

    @property
    def tube(self) -> Tube:
        return self.elastic.tube

    def _manager(self, aid: int) -> HullManager:
        """The agent's manager; an agent without a task gets lane 0 and the tube end as exit."""
        mgr = self.managers.get(aid)
        if mgr is None:
            nom = self.elastic.nominal
            z = 0.5 * (nom.z_min + nom.z_max)
            task = AgentTask(0.0, np.array([*nom.centreline[-1], z]))
            mgr = self.managers[aid] = HullManager(aid, task, self.cfg.hull)
            self.default_tasks += 1
        return mgr

    def _tube_moved_near(
        self, aid: int, p_xy: np.ndarray, tube: Tube, blocked: tuple[tuple[float, float], ...]
    ) -> bool:
        """The tube within the agent's reach moved since its hull was built, or blocking changed."""
        built = self._built_on.get(aid)
        if built is None:
            return False
        old, old_blocked = built
        if old_blocked != blocked:
            return True
        if old is tube:
            return False
        reach = self.cfg.hull.r_fov + self.cfg.hull.look_behind + float(np.max(tube.radii))
        near = np.hypot(*(old.centreline - p_xy).T) <= reach
        shift = np.hypot(*(tube.centreline[near] - old.centreline[near]).T)
        return bool(shift.size and shift.max() > self.cfg.hull.rebuild_shift)

    def _new_intruder(
        self, aid: int, hull: HullConstraint | None, t: float, obstacles: Sequence[Obstacle]
    ) -> bool:
        """An obstacle's predicted path newly enters the safety margin around the agent's hull."""
        if hull is None:
            return False
        cached = self._hull_poly.get(aid)
        if cached is None or cached[0] is not hull:
            cached = (hull, shapely.Polygon(hull.vertices))
            self._hull_poly[aid] = cached
        poly = cached[1]
        horizon = self.cfg.elastic.predict_horizon
        margin = 0.5 * self.elastic.nominal.r_safe
        now = set()
        for ob in obstacles:
            a, b = ob.position_at(t), ob.position_at(t + horizon)
            path = shapely.LineString([a, b]) if np.any(a != b) else shapely.Point(a)
            if shapely.distance(poly, path) <= ob.bounding_radius() + margin:
                now.add(ob.obstacle_id)
        before = self._intruders.get(aid, frozenset())
        self._intruders[aid] = frozenset(now)
        return bool(now - before)

    def _stop_point(self, aid: int, t: float, dt: float, p: np.ndarray) -> np.ndarray | None:
        """Where the agent would come to rest: one step of latency, then braking.

        The service only sees positions, so the velocity is their smoothed finite difference
        (gain 0.5: the localisation noise over one step is sigma sqrt(2) / dt).
        """
        prev = self._motion.get(aid)
        v = np.zeros(2)
        if prev is not None and 0.0 < t - prev[0] <= 2.0 * dt + 1e-9:
            v = 0.5 * prev[2] + 0.5 * (p[:2] - prev[1]) / (t - prev[0])
        self._motion[aid] = (t, p[:2].copy(), v)
        speed = float(np.hypot(*v))
        if prev is None or speed < 1e-6:
            return None
        return p[:2] + v * (dt + 0.5 * speed / self.cfg.hull.brake_decel)

    def _keep_out(self, t: float, obstacles: Sequence[Obstacle]) -> dict[int, shapely.Geometry]:
        """Per obstacle reaching into the altitude band (by id): the convex hull of its
        footprints now and over predict_horizon, grown by r'/2 (hull_cuts.clear_of cuts hulls clear
        of them)."""
        horizon = self.cfg.elastic.predict_horizon
        grow = 0.5 * self.elastic.nominal.r_safe
        out = {}
        for ob in obstacles:
            if ob.height <= self.elastic.nominal.z_min:
                continue
            prints = [ob.footprint(t + tau) for tau in np.linspace(0.0, horizon, 3)]
            region = shapely.convex_hull(shapely.union_all(prints)).buffer(grow, quad_segs=8)
            out[ob.obstacle_id] = region
        return out

    def _paths(self, t: float, dt: float, obstacles: Sequence[Obstacle]) -> dict[int, ObstaclePath]:
        """Where each obstacle will be (by id), at the planner's step, over `obstacle_paths` s
        from t."""
        h = self.planning_step or dt
        horizon = self.cfg.hull.obstacle_paths
        if horizon <= 0 or not h > 0:
            return {}
        times = t + h * np.arange(math.ceil(horizon / h) + 1)
        return {
            ob.obstacle_id: ObstaclePath(
                ob.obstacle_id,
                ob.bounding_radius(),
                t,
                h,
                np.array([ob.position_at(float(tau)) for tau in times]),
            )
            for ob in obstacles
        }

    @staticmethod
    def _caught(keep_out: Mapping[int, shapely.Geometry], p_xy: np.ndarray) -> tuple[int, ...]:
        """The obstacles whose keep-out region holds the agent: a hull cannot be cut clear of a
        region the agent is in (hull_cuts.clear_of), so the planner is told where the obstacle goes
        and keeps clear of it step by step (planner.obstacle_rows)."""
        if not keep_out or not np.all(np.isfinite(p_xy)):
            return ()
        agent = shapely.Point(p_xy)
        return tuple(i for i, g in keep_out.items() if g.intersects(agent))

    def _hull_tube(self, p_xy: np.ndarray, ahead_s: float, ahead: Tube) -> Tube:
        """The tube an agent's hull is built in: the look-ahead tube, or, for an agent inside
        the tube now but outside the look-ahead (a wall moving its way), the look-ahead over the
        longest fraction of that time that still holds it. The walls yield to the agents
        (ElasticTube._yielding), so such an agent is behind the wall's schedule, not in its way;
        a hull that holds it keeps its hard QP, and one that leans the wall's way still moves
        it aside."""
        if not self.cfg.elastic.yield_to_agents or ahead.contains(p_xy):
            return ahead
        now = self.elastic.tube
        if not now.contains(p_xy):
            return ahead  # outside the tube: recover into where the walls are going
        for frac in _PARTIAL_LOOKAHEAD:
            tube = self.elastic.ahead(frac * ahead_s)
            if tube.contains(p_xy):
                return tube
        return now

    def _queued(
        self,
        tube: Tube,
        positions: Mapping[int, np.ndarray],
        stops: Mapping[int, np.ndarray | None],
        blocked: tuple[tuple[float, float], ...],
    ) -> dict[int, tuple[tuple[float, float], ...]]:
        """queue_starts for the agents, each at the further of where it is and where it would
        come to rest braking now (a row it cannot stop before is no row for it)."""
        if not blocked:
            return {}
        stations = {}
        for aid, p in positions.items():
            if not np.all(np.isfinite(p[:2])):
                continue
            s_now = tube.project(p[:2])
            stop = stops.get(aid)
            s_stop = tube.project(stop) if stop is not None and np.all(np.isfinite(stop)) else s_now
            stations[aid] = max(s_now, s_stop)
        spacing = self.cfg.hull.queue_spacing * self.elastic.nominal.r_safe
        return queue_starts(tube, stations, blocked, spacing, self.cfg.hull.block_standoff)

    def _lane_users(self, tube: Tube, positions: Mapping[int, np.ndarray]) -> set[int]:
        """Under two-way traffic, the agents with someone coming the other way ahead of them
        (tube_service.lanes); those parked at their exits come no more."""
        if self._lanes is None or not self.from_end:
            return set()
        progress, moving = {}, set()
        park = self.cfg.exit_park_distance
        for aid, p in positions.items():
            if not np.all(np.isfinite(p[:3])):
                continue
            progress[aid] = tube.project(p[:2])
            mgr = self.managers.get(aid)
            if mgr is None or np.linalg.norm(p[:3] - mgr.task.exit_slot) > park:
                moving.add(aid)
        return oncoming(progress, self.from_end, moving, self.elastic.nominal.r_safe)

    def _lane(
        self,
        tube: Tube,
        blocked: tuple[tuple[float, float], ...],
        p: np.ndarray,
        task: AgentTask,
    ) -> tuple[Tube, tuple[tuple[float, float], ...], float | None, bool]:
        """The tube the agent's hull is built in, the blocked stretches on it, its sub-goal's
        offset from that tube's centreline and whether it is its lane.

        In its lane: the lane of `tube` (its own frame), the sub-goal in the lane. Outside it
        (it was flying in the whole section when someone came the other way): the whole
        section, the sub-goal moved across into the lane (HullManager.update, `merging`), so
        that it merges with every hard row kept (a lane's hull around an agent outside it would
        soften them). Where no lane can be made: `tube` itself, and no offset."""
        lane = self._lanes.get(tube) if self._lanes is not None else None
        if lane is None:
            return tube, blocked, None, False
        offsets, halves = lane_bounds(tube)
        u = tube.station(tube.project(p[:2]))
        stations = np.arange(tube.n, dtype=float)
        centre = float(np.interp(u, stations, offsets))
        if not lane.contains(p[:2]):
            half = float(np.interp(u, stations, halves))
            return tube, blocked, float(np.clip(task.lane, centre - half, centre + half)), False
        return lane, lane_blocked(blocked, tube, lane), task.lane - centre, True

    def _travelling(
        self, positions: Mapping[int, np.ndarray], from_end: bool
    ) -> dict[int, np.ndarray]:
        """The positions of the agents that travel from the tube's end (from_end False: from its
        start)."""
        return {a: p for a, p in positions.items() if (a in self.from_end) == from_end}

    def _last_xy(self, aid: int, positions: Mapping[int, np.ndarray]) -> np.ndarray:
        p = positions.get(aid)
        if p is not None:
            return np.asarray(p, dtype=float)[:2]
        known = self._motion.get(aid)  # not heard this step: where it was last
        return known[1] if known is not None else np.full(2, np.nan)

    def step(
        self,
        t: float,
        dt: float,
        agent_positions: Mapping[int, np.ndarray],
        obstacles: Sequence[Obstacle],
        late: float = 0.0,
    ) -> TubeUpdate:
        """Deform the tube for time t and refresh the hulls of the agents that need it.

        `late` (s): how much later than its period this update came (a service short of CPU
        under the wall clock); the hulls look that much further ahead, since the next update
        may be as late and the walls move meanwhile."""
        positions = {aid: np.asarray(p, dtype=float) for aid, p in agent_positions.items()}
        occupants = np.array([p[:2] for p in positions.values()]).reshape(-1, 2)
        res = self.elastic.step(t, dt, obstacles, occupants)
        ahead_s = self.cfg.hull.wall_lookahead_steps * (self.planning_step or dt) + max(late, 0.0)
        hull_tube = self.elastic.ahead(ahead_s)
        motion = self.elastic.motion(ahead_s) if self.cfg.hull.drift else None
        triggers: dict[int, str] = {}
        reverse = self._reversed
        reverse.begin_step()
        if self._lanes is not None:
            self._lanes.begin_step()
        for assigner, from_end in self.exits:
            mine = self._travelling(agent_positions, from_end)
            known = {a: p for a, p in mine.items() if a in self.managers}
            tube = reverse.tube(res.tube) if from_end else res.tube
            for aid, task in assigner.step(known, tube).items():
                self.managers[aid].retask(task)
        stops = {aid: self._stop_point(aid, t, dt, p) for aid, p in positions.items()}
        queued = self._queued(hull_tube, self._travelling(positions, False), stops, res.blocked)
        blocked_rev, motion_rev = res.blocked, None  # the reversed frame's, when anyone uses it
        if self.from_end:
            blocked_rev = mirrored_blocked(res.blocked, res.tube.length)
            back = self._travelling(positions, True)
            queued |= self._queued(reverse.tube(hull_tube), back, stops, blocked_rev)
            motion_rev = reverse.motion(motion)
        threats = [ob.position_at(t) for ob in obstacles if ob.height > self.elastic.nominal.z_min]
        in_lanes = self._lane_users(res.tube, positions)
        for aid, p in positions.items():
            mgr = self._manager(aid)
            from_end = aid in self.from_end
            blocked = queued.get(aid, blocked_rev if from_end else res.blocked)
            tube = self._hull_tube(p[:2], ahead_s, hull_tube)
            if from_end:
                tube = reverse.tube(tube)
            moves = motion_rev if from_end else motion
            lane, in_lane = None, False
            if aid in in_lanes:
                tube, blocked, lane, in_lane = self._lane(tube, blocked, p, mgr.task)
                moves = None if in_lane else moves  # a lane's hull holds still
            moved = self._tube_moved_near(aid, p[:2], res.tube, blocked)
            mode = "lane" if in_lane else "merge" if lane is not None else ""
            if self._lane_mode.get(aid, "") != mode:
                moved, self._lane_mode[aid] = True, mode  # into, towards or out of a lane
            intruder = self._new_intruder(aid, mgr.hull, t, obstacles)
            stop = stops[aid]
            merging = lane is not None and not in_lane
            _, trigger = mgr.update(
                t, p, tube, moved or intruder, blocked, stop, moves, threats, lane, merging
            )
            if trigger is not None:
                triggers[aid] = trigger
                self._built_on[aid] = (res.tube, blocked)
        keep_out, cap = self._keep_out(t, obstacles), self.cfg.hull.max_vertices
        regions = list(keep_out.values())
        at = {
            a: self._last_xy(a, agent_positions)
            for a, m in self.managers.items()
            if m.hull is not None
        }
        caught = {a: self._caught(keep_out, p_xy) for a, p_xy in at.items()}
        # sampled only for the obstacles that catch someone this step
        paths = self._paths(
            t, dt, [o for o in obstacles if any(o.obstacle_id in c for c in caught.values())]
        )
        # Each hull holds for the look-ahead it was built on; after that the walls may move at
        # up to v_shift while the tube moves (agents.planner.tube: a late plan keeps clear).
        wall_speed = self.cfg.elastic.v_shift if self.elastic.moving else 0.0
        hulls = {}
        for aid, p_xy in at.items():
            hull = self.managers[aid].hull
            assert hull is not None
            hull = clear_of(hull, p_xy, regions, cap) if regions else hull
            mine = tuple(paths[i] for i in caught[aid] if i in paths)
            hulls[aid] = replace(hull, obstacles=mine, valid_for=ahead_s, wall_speed=wall_speed)
        exits = {aid: m.task.exit_slot for aid, m in self.managers.items()}
        return TubeUpdate(t, res.tube, res.changed, res.blocked, hulls, exits, triggers)
