"""Run metrics: the paper's Table 2 and the safety figures a user checks before trusting a run.

`MetricsAccumulator` is fed one sample per planning step (from the one-process simulation, the
launcher, or a recorded log) and `finish()` gives `Metrics`. Distances between agents use the
paper's ellipsoidal metric |Theta_r^-1 (p_i - p_j)| on TRUE positions; planned distances use the
first point of each agent's new plan (where it commits to be one step later).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass, field

import msgspec
import numpy as np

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
    fallbacks: dict[str, int]  # rung -> count ("1" hard, "2" slack, "3" braking)
    mean_live_rows: float
    holding: list[int] = []  # agents that did not arrive
    holding_why: dict[str, str] = {}  # agent id -> why it is holding, as far as the truth says

    @property
    def success(self) -> bool:
        return (
            self.arrived == self.agents
            and self.collisions == 0
            and self.tube_violations == 0
            and self.d_min_m >= self.r_min_m
        )


def pair_distances(points: np.ndarray, theta_z: float) -> np.ndarray:
    """Ellipsoidal distances |Theta_r^-1 (p_i - p_j)| of every pair i < j of the rows of points."""
    scaled = np.asarray(points, dtype=float) / np.array([1.0, 1.0, theta_z])
    diff = scaled[:, None, :] - scaled[None, :, :]
    iu = np.triu_indices(len(scaled), 1)
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))[iu]


def pairwise_min(points: np.ndarray, theta_z: float) -> float:
    """Smallest ellipsoidal distance among the rows of points (n, 3); inf for n < 2."""
    d = pair_distances(points, theta_z)
    return float(d.min()) if d.size else float("inf")


@dataclass
class MetricsAccumulator:
    scenario: str
    seed: int
    activation: str
    agent_ids: list[int]
    r_min: float
    r_safe: float
    theta_z: float
    d_min: float = float("inf")
    d_min_planned: float = float("inf")
    min_clearance: float = float("inf")
    min_obstacle: float = float("inf")
    collisions: int = 0
    violations: int = 0
    solve_ms: list[float] = field(default_factory=list)
    qp_ms: list[float] = field(default_factory=list)
    live_rows: list[int] = field(default_factory=list)
    rungs: dict[str, int] = field(default_factory=lambda: {"1": 0, "2": 0, "3": 0})
    last_truth: dict[int, np.ndarray] = field(default_factory=dict)
    last_planned: dict[int, float] = field(default_factory=dict)  # agent -> time of its last plan
    t_end: float = 0.0  # set by finish

    def record_truth(
        self,
        truth: Mapping[int, np.ndarray],
        clearances: Mapping[int, float],
        obstacle_distance: float | None = None,
    ) -> None:
        """One sample of the true state: separation, tube clearance, obstacle distance."""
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
        points = np.array([p for i, p in sorted(first_points.items()) if i not in announced])
        points = points.reshape(-1, 3)
        self.d_min_planned = min(self.d_min_planned, pairwise_min(points, self.theta_z))

    def record_planned_distance(self, distance: float) -> None:
        """A planned separation found by another pairing of plans (tools.analyze: across the
        agents' own planning times under the wall clock)."""
        self.d_min_planned = min(self.d_min_planned, float(distance))

    def record_solve(self, total_ms: float, qp_ms: float, rung: int, live_rows: int) -> None:
        if rung == 0:  # a first step's announcement: no QP was solved (PlannerConfig)
            return
        self.solve_ms.append(total_ms)
        self.qp_ms.append(qp_ms)
        self.live_rows.append(live_rows)
        self.rungs[str(rung)] = self.rungs.get(str(rung), 0) + 1

    def finish(self, arrival_times: Mapping[int, float], t_end: float) -> Metrics:
        self.t_end = t_end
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
            fallbacks={k: v for k, v in self.rungs.items() if k != "1"},
            mean_live_rows=float(np.mean(self.live_rows)) if self.live_rows else 0.0,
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
        others = [y[:3] for j, y in self.last_truth.items() if j != i]
        nearest = (
            float(pair_distances(np.array([x[:3], *others]), self.theta_z)[: len(others)].min())
            if others
            else float("inf")
        )
        if speed >= MOVING_MPS:
            return f"still flying at {speed:.2f} m/s"
        if nearest < self.r_safe + BOXED_MARGIN_M:
            return f"stopped, boxed in (nearest neighbour {nearest:.2f} m)"
        return f"stopped in the open (nearest neighbour {nearest:.2f} m)"
