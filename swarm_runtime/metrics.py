"""Run metrics: the paper's Table 2 and the safety figures a user checks before trusting a run.

`MetricsAccumulator` is fed one sample per planning step (from the one-process simulation, the
launcher, or a recorded log) and `finish()` gives `Metrics`. Distances between agents use the
paper's ellipsoidal metric |Theta_r^-1 (p_i - p_j)| on TRUE positions; planned distances use the
first point of each agent's new plan (where it commits to be one step later).

The verdict (`Metrics.success`, `Metrics.failed`): no agent collision, no obstacle collision (a
true centre within r_min / 2 of an obstacle's body), no tube violation, every agent arrived, and,
in the paper's synchronous scheme (sim clock, no injected faults), no pair of plans closer than
r'_min (the paper's guarantee; with delays, drops, killed processes or the wall clock's
asynchronous planning the planned separation is reported but not required).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Protocol

import msgspec
import numpy as np

from swarm_runtime.geometry import interpolate
from swarm_runtime.obstacles import Obstacle


class _Region(Protocol):
    """What the truth clearance needs of a tube (tube_service.tube.Tube is one)."""

    z_min: float
    z_max: float

    def clearance(self, p_xy: np.ndarray) -> float: ...

    def clearances(self, points_xy: np.ndarray) -> np.ndarray: ...


def truth_clearance(tube: _Region, p: np.ndarray) -> float:
    """Signed clearance of a true centre to the effective tube, altitude band included."""
    return min(tube.clearance(p[:2]), p[2] - tube.z_min, tube.z_max - p[2])


def truth_clearances(tube: _Region, points: np.ndarray) -> np.ndarray:
    """`truth_clearance` of each row of points (k, 3), to the bit: the region's clearance of
    every point at once (one shapely call, not one per agent) and the same minimum."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    sideways = tube.clearances(p[:, :2]) if len(p) else np.zeros(0)
    return np.minimum(np.minimum(sideways, p[:, 2] - tube.z_min), tube.z_max - p[:, 2])


def obstacle_distances(
    obstacles: Sequence[Obstacle], truth: Mapping[int, np.ndarray], t: float
) -> dict[int, float] | None:
    """Each agent centre's distance to its nearest obstacle body (3-D: above it counts as
    clear; negative inside the footprint below its height); None without obstacles."""
    if not obstacles:
        return None
    ids = list(truth)
    points = np.array([np.asarray(truth[i], dtype=float)[:3] for i in ids]).reshape(-1, 3)
    best = np.full(len(ids), np.inf)
    for o in obstacles:  # every agent at once (the same values as one at a time, to the bit)
        d_xy = o.distances(points[:, :2], t)
        above = points[:, 2] - o.height
        over = np.hypot(np.maximum(d_xy, 0.0), above)
        best = np.minimum(best, np.where(above > 0, over, d_xy))
    return dict(zip(ids, best.tolist(), strict=True))


SILENT_S = 1.0  # this long without a plan at the end of the run: the agent counts as silent
MOVING_MPS = 0.05  # slower than this at the end: stopped
BOXED_MARGIN_M = 0.1  # a neighbour within r'_min + this of a stopped agent boxes it in
TUBE_TOLERANCE_M = 1e-3  # a true centre this far outside the effective tube counts as a violation


class Metrics(msgspec.Struct, frozen=True, kw_only=True):
    scenario: str
    seed: int
    activation: str
    agents: int
    arrived: int
    t_finish_s: float | None  # time the last agent arrived; None if not all arrived
    t_end_s: float  # run time when the run stopped
    solves: int
    solve_mean_ms: float
    solve_p50_ms: float
    solve_p99_ms: float
    solve_max_ms: float
    qp_mean_ms: float  # the solver alone, without assembly (the paper's t_solve)
    d_min_m: float  # true positions, ellipsoidal metric
    d_min_planned_m: float
    r_min_m: float
    r_safe_m: float  # r'_min
    s_margin_pct: float  # (d_min - r'_min) / r'_min, as the paper's s_margin
    min_boundary_clearance_m: float
    collisions: int  # pairs-steps with true ellipsoidal distance below r_min
    tube_violations: int  # agent-steps with the true centre outside the effective tube
    min_obstacle_distance_m: float | None
    # agent-steps whose true centre is within r_min / 2 of an obstacle's body (3-D, as
    # obstacle_distances measures it); 0 where a log does not say
    obstacle_collisions: int = 0
    # pairs of plans closer than r'_min, paired as d_min_planned is (announcements left out)
    planned_separation_violations: int = 0
    # the paper's synchronous scheme (sim clock, no injected faults): only then is planned
    # separation >= r'_min required (it is reported always)
    synchronous: bool = True
    fallbacks: dict[str, int]  # rung -> count ("1" hard, "2" slack, "3" braking)
    mean_live_rows: float
    # deadlocks the planners reported (agents.planner.deadlock): begun, ended within the run,
    # and agent-seconds spent in one
    deadlocks: int = 0
    deadlocks_resolved: int = 0
    deadlock_s: float = 0.0
    holding: list[int] = []  # agents that did not arrive
    holding_why: dict[str, str] = {}  # agent id -> why it is holding, as far as the truth says

    @property
    def failed(self) -> list[str]:
        """The verdict's checks this run failed, in the summary table's words (empty: success)."""
        checks = [
            ("agent collisions", self.collisions == 0 and self.d_min_m >= self.r_min_m),
            ("obstacle collisions", self.obstacle_collisions == 0),
            ("tube violations", self.tube_violations == 0),
            ("not all arrived", self.arrived == self.agents),
            ("planned separation < r'_min", not self.synchronous or self.planned_ok),
        ]
        return [name for name, ok in checks if not ok]

    @property
    def planned_ok(self) -> bool:
        """Every pair of plans kept r'_min (the paper's guarantee in a fault-free run)."""
        return self.planned_separation_violations == 0 and self.d_min_planned_m >= self.r_safe_m

    @property
    def success(self) -> bool:
        return not self.failed


@lru_cache(maxsize=256)
def upper_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """np.triu_indices(n, 1), made once per n (read-only): the pairs i < j of n agents, asked
    for at every step, cost more to build than the distances themselves."""
    iu = np.triu_indices(n, 1)
    for a in iu:
        a.setflags(write=False)
    return iu


def pair_distances(points: np.ndarray, theta_z: float) -> np.ndarray:
    """Ellipsoidal distances |Theta_r^-1 (p_i - p_j)| of every pair i < j of the rows of points."""
    scaled = np.asarray(points, dtype=float) / np.array([1.0, 1.0, theta_z])
    diff = scaled[:, None, :] - scaled[None, :, :]
    iu = upper_pairs(len(scaled))
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))[iu]


def pairwise_min(points: np.ndarray, theta_z: float) -> float:
    """Smallest ellipsoidal distance among the rows of points (n, 3); inf for n < 2."""
    d = pair_distances(points, theta_z)
    return float(d.min()) if d.size else float("inf")


def planned_across_times(
    apts: Mapping[int, Sequence[tuple[int, float, np.ndarray]]],
    announced: Mapping[int, Collection[int]],
    theta_z: float,
    r_safe: float,
) -> tuple[float, set[tuple[int, int, int]]]:
    """Smallest distance between an agent's new plan and each neighbour's plan in force when
    it was made (the neighbour's newest APT from no later), at the plan's first point; and the
    pairs closer than r_safe as (t0 of the new plan in ns, i, j) with i < j.

    `apts`: agent -> its APTs as (t0_ns, h, points (K, 3)); `announced`: t0_ns -> the agents
    whose APT then was a first-step announcement (rung 0), left out. Under the sim clock every
    agent plans at the same times and this pairs plans made together (as `record_plans` does);
    under the wall clock each agent plans on its own phase and no two APTs share a t0, so this
    is the only pairing there is."""
    series = {}
    for a, items in apts.items():
        kept = [
            e
            for e in sorted(items, key=lambda e: e[0])
            if a not in announced.get(e[0], ()) and np.all(np.isfinite(e[2]))
        ]
        if kept and len({e[2].shape for e in kept}) == 1:
            t0 = np.array([e[0] for e in kept], dtype=np.int64)
            h = np.array([e[1] for e in kept])
            series[a] = (t0, h, np.stack([e[2] for e in kept]))
    inv = np.array([1.0, 1.0, 1.0 / theta_z])
    best = float("inf")
    violations: set[tuple[int, int, int]] = set()
    for a, (t0a, ha, pa) in series.items():
        t_first = t0a * 1e-9 + ha  # the time of each plan's first point
        for b, (t0b, hb, pb) in series.items():
            i = np.searchsorted(t0b, t0a, side="right") - 1  # b's newest APT by then
            ok = i >= 0
            if b == a or not ok.any():
                continue
            i = i[ok]
            other = interpolate(pb[i], t0b[i] * 1e-9, hb[i], t_first[ok][:, None])[:, 0]
            d = np.linalg.norm((pa[ok, 0] - other) * inv, axis=1)
            best = min(best, float(d.min()))
            pair = (min(a, b), max(a, b))
            violations.update((t, *pair) for t in t0a[ok][d < r_safe].tolist())
    return best, violations


@dataclass
class MetricsAccumulator:
    scenario: str
    seed: int
    activation: str
    agent_ids: list[int]
    r_min: float
    r_safe: float
    theta_z: float
    synchronous: bool = True  # see Metrics.synchronous
    d_min: float = float("inf")
    d_min_planned: float = float("inf")
    min_clearance: float = float("inf")
    min_obstacle: float = float("inf")
    collisions: int = 0
    violations: int = 0
    obstacle_collisions: int = 0
    # (t0 in ns, i, j), i < j, of each pair of plans closer than r'_min: a set, so that the two
    # pairings of the same plans (record_plans, and across planning times at finish) count once
    planned_violations: set[tuple[int, int, int]] = field(default_factory=set)
    # agent -> its APTs as (t0_ns, h, points) and the t0s of its announcements: planned
    # separation across planning times (`planned_across_times`), computed at finish
    apts: dict[int, list[tuple[int, float, np.ndarray]]] = field(default_factory=dict)
    announced: dict[int, set[int]] = field(default_factory=dict)  # t0_ns -> agents
    solve_ms: list[float] = field(default_factory=list)
    qp_ms: list[float] = field(default_factory=list)
    live_rows: list[int] = field(default_factory=list)
    rungs: dict[str, int] = field(default_factory=lambda: {"1": 0, "2": 0, "3": 0})
    last_truth: dict[int, np.ndarray] = field(default_factory=dict)
    last_planned: dict[int, float] = field(default_factory=dict)  # agent -> time of its last plan
    # agent -> what its newest hull said: (blocked ahead, sub-goal is its slot, sub-goal (3,))
    last_hull: dict[int, tuple[bool, bool, np.ndarray, bool]] = field(default_factory=dict)
    # agent -> (time of its last plan, its deadlock level then); episodes begun, ended; seconds
    deadlock_last: dict[int, tuple[float, int]] = field(default_factory=dict)
    deadlock_counts: list[float] = field(default_factory=lambda: [0, 0, 0.0])
    t_end: float = 0.0  # set by finish

    def record_truth(
        self,
        truth: Mapping[int, np.ndarray],
        clearances: Mapping[int, float],
        obstacle_distance: float | None = None,
        obstacle_distances: Mapping[int, float] | None = None,
    ) -> None:
        """One sample of the true state: separation, tube clearance, obstacle distance (the
        smallest, or each agent's to its nearest obstacle: then contacts are counted too)."""
        self.last_truth = {i: np.asarray(x, dtype=float) for i, x in truth.items()}
        points = np.array([truth[i][:3] for i in sorted(truth)])
        d = pair_distances(points, self.theta_z)
        if d.size:
            self.d_min = min(self.d_min, float(d.min()))
            self.collisions += int(np.count_nonzero(d < self.r_min))
        for c in clearances.values():
            self.min_clearance = min(self.min_clearance, c)
            if c < -TUBE_TOLERANCE_M:
                self.violations += 1
        if obstacle_distance is not None:
            self.min_obstacle = min(self.min_obstacle, obstacle_distance)
        for d_ob in (obstacle_distances or {}).values():
            self.min_obstacle = min(self.min_obstacle, d_ob)
            if d_ob < 0.5 * self.r_min:
                self.obstacle_collisions += 1

    def record_plans(
        self,
        first_points: Mapping[int, np.ndarray],
        t: float,
        announced: Collection[int] = (),
    ) -> None:
        """The first planned point of the agents that planned at time t (s). `announced`:
        agents whose step was a first-step announcement (rung 0), their measured position and
        not a plan made with the neighbours', so not counted in the planned separation."""
        self.last_planned.update(dict.fromkeys(first_points, t))
        ids = [i for i in sorted(first_points) if i not in announced]
        points = np.array([first_points[i] for i in ids]).reshape(-1, 3)
        d = pair_distances(points, self.theta_z)
        if d.size:
            self.d_min_planned = min(self.d_min_planned, float(d.min()))
            iu = upper_pairs(len(ids))
            t_ns = round(t * 1e9)
            for a, b in zip(iu[0][d < self.r_safe], iu[1][d < self.r_safe], strict=True):
                self.planned_violations.add((t_ns, ids[a], ids[b]))

    def record_apt(
        self, agent_id: int, t0_ns: int, h: float, points: np.ndarray, announced: bool = False
    ) -> None:
        """One APT as sent (an announcement: `announced`), for the pairing across planning
        times that `finish` makes. The one-process simulation and the log analyzer both feed
        every APT here, so both compute the planned separation by the same code."""
        self.apts.setdefault(agent_id, []).append((t0_ns, h, np.asarray(points, dtype=float)))
        if announced:
            self.announced.setdefault(t0_ns, set()).add(agent_id)

    def record_hull(
        self, i: int, blocked: bool, is_final: bool, subgoal: np.ndarray, waiting: bool = False
    ) -> None:
        """Agent i's newest hull (in time order): why it holds, if it does, at the end."""
        goal = np.asarray(subgoal, dtype=float)
        self.last_hull[i] = (bool(blocked), bool(is_final), goal, bool(waiting))

    def record_solve(self, total_ms: float, qp_ms: float, rung: int, live_rows: int) -> None:
        if rung == 0:  # a first step's announcement: no QP was solved (PlannerConfig)
            return
        self.solve_ms.append(total_ms)
        self.qp_ms.append(qp_ms)
        self.live_rows.append(live_rows)
        self.rungs[str(rung)] = self.rungs.get(str(rung), 0) + 1

    def record_deadlock(self, agent_id: int, t: float, level: int) -> None:
        """An agent's deadlock level after its plan at time t (s; Diag.deadlock, in time order
        per agent): a rise from 0 begins a deadlock, a fall to 0 ends it, and the time between
        plans with a level counts as time in deadlock."""
        t_prev, level_prev = self.deadlock_last.get(agent_id, (t, 0))
        counts = self.deadlock_counts
        if level_prev > 0:
            counts[2] += max(0.0, t - t_prev)
        if level > 0 and level_prev == 0:
            counts[0] += 1
        elif level == 0 and level_prev > 0:
            counts[1] += 1
        self.deadlock_last[agent_id] = (t, level)

    def finish(self, arrival_times: Mapping[int, float], t_end: float) -> Metrics:
        self.t_end = t_end
        best, violations = planned_across_times(
            self.apts, self.announced, self.theta_z, self.r_safe
        )
        self.d_min_planned = min(self.d_min_planned, best)
        self.planned_violations |= violations
        solve = np.array(self.solve_ms) if self.solve_ms else np.zeros(1)
        all_arrived = len(arrival_times) == len(self.agent_ids)
        return Metrics(
            scenario=self.scenario,
            seed=self.seed,
            activation=self.activation,
            agents=len(self.agent_ids),
            arrived=len(arrival_times),
            t_finish_s=round(float(max(arrival_times.values())), 6) if all_arrived else None,
            t_end_s=round(float(t_end), 6),
            solves=len(self.solve_ms),
            solve_mean_ms=float(solve.mean()),
            solve_p50_ms=float(np.percentile(solve, 50)),
            solve_p99_ms=float(np.percentile(solve, 99)),
            solve_max_ms=float(solve.max()),
            qp_mean_ms=float(np.mean(self.qp_ms)) if self.qp_ms else 0.0,
            d_min_m=float(self.d_min),
            d_min_planned_m=float(self.d_min_planned),
            r_min_m=self.r_min,
            r_safe_m=self.r_safe,
            s_margin_pct=float(100.0 * (self.d_min - self.r_safe) / self.r_safe),
            min_boundary_clearance_m=float(self.min_clearance),
            collisions=self.collisions,
            tube_violations=self.violations,
            min_obstacle_distance_m=None
            if self.min_obstacle == float("inf")
            else self.min_obstacle,
            obstacle_collisions=self.obstacle_collisions,
            planned_separation_violations=len(self.planned_violations),
            synchronous=self.synchronous,
            fallbacks={k: v for k, v in self.rungs.items() if k != "1"},
            mean_live_rows=float(np.mean(self.live_rows)) if self.live_rows else 0.0,
            deadlocks=int(self.deadlock_counts[0]),
            deadlocks_resolved=int(self.deadlock_counts[1]),
            deadlock_s=round(float(self.deadlock_counts[2]), 6),
            holding=sorted(set(self.agent_ids) - set(arrival_times)),
            holding_why={
                str(i): self.why_holding(i) for i in set(self.agent_ids) - set(arrival_times)
            },
        )

    def why_holding(self, i: int) -> str:
        """What the end of the run says about an agent that did not arrive."""
        silent = self.t_end - self.last_planned.get(i, float("-inf"))
        if silent > SILENT_S:
            since = "the whole run" if silent == float("inf") else f"its last {silent:.1f} s"
            return f"no plan in {since}: process down, frozen or cut off"
        x = self.last_truth.get(i)
        if x is None:
            return "no state at the end of the run"
        speed = float(np.linalg.norm(x[3:6])) if x.size >= 6 else 0.0
        others = {j: y[:3] for j, y in self.last_truth.items() if j != i}
        ids = list(others)
        dist = (
            pair_distances(np.array([x[:3], *others.values()]), self.theta_z)[: len(others)]
            if others
            else np.zeros(0)
        )
        nearest = float(dist.min()) if dist.size else float("inf")
        cause = self._hull_cause(i, x)
        if speed >= MOVING_MPS:
            return f"still flying at {speed:.2f} m/s{cause}"
        boxing = [ids[k] for k in np.flatnonzero(dist < self.r_safe + BOXED_MARGIN_M)]
        if boxing:
            who = ", ".join(str(j) for j in sorted(boxing))
            return f"stopped, boxed in by agents {who} (nearest neighbour {nearest:.2f} m){cause}"
        return f"stopped in the open (nearest neighbour {nearest:.2f} m){cause}"

    def _hull_cause(self, i: int, x: np.ndarray) -> str:
        """What the agent's newest hull says it was doing: holding before a blocked stretch,
        short of its slot, waiting for the rows beyond its exit row, or short of a sub-goal it
        does not reach ('' without a hull)."""
        hull = self.last_hull.get(i)
        if hull is None:
            return ""
        blocked, is_final, goal, waiting = hull
        if blocked:
            return "; holding before a stretch an obstacle blocks"
        if waiting:
            return "; waiting short of its exit row for the rows beyond"
        away = float(np.linalg.norm(goal[:2] - x[:2]))
        if is_final:
            return f"; {away:.2f} m short of its slot"
        return f"; its sub-goal {away:.2f} m away, its slot beyond"
