"""The swarm's safety figures per tick, as a channel: what Foxglove's Plot panel plots.

Foxglove plots message paths, so the two figures a user watches during a run, the smallest
distance between two agents and the smallest clearance to the tube, are put on a channel of their
own: `SafetyMonitor` is fed the recorded messages (as the scene builder is) and gives one
`SafetyFigures` per run-clock tick of true states. The recorder writes them on
`swarm/<run>/safety` (topic `/safety`), so the log, `swarm replay --foxglove` and the live view
of `swarm launch --foxglove` all carry them.

The figures are swarm_runtime.metrics' own (the same functions `swarm analyze` uses):
`pair_distances` (the ellipsoidal metric on true positions) and `truth_clearances` (the signed
clearance to the effective tube, altitude band included). A tick's figures use its true states
and the newest tube state stamped at or before it, as the analyzer pairs them, so their minima
over a run are `swarm analyze`'s d_min and min boundary clearance.

`EffectiveTube` is the effective region of a tube state, built by the function that builds
tube_service.tube.Tube's region (swarm_runtime.geometry.region_between, on the same boundary
chains: the same clearances to the bit; tests/test_safety_figures.py holds the two together); it
lives here because the recorder is in the base layer, which imports nothing above it.
"""

from __future__ import annotations

import bisect

import numpy as np
import shapely

from swarm_runtime.geometry import (
    TubeGeometryError,
    boundary_chains,
    effective_radii,
    region_between,
    waypoint_frames,
)
from swarm_runtime.messages import AgentState, Message, SafetyFigures, TubeState
from swarm_runtime.metrics import pair_distances, truth_clearances, upper_pairs

SAFETY_KIND = "safety"  # the key under swarm/<run>/ and the topic /safety


class EffectiveTube:
    """Where agent centres may be in a tube state: the region between its effective boundary
    chains (radius max(R - r'_min/2, r'_min/2)) and its altitude band."""

    def __init__(self, m: TubeState) -> None:
        c = np.asarray(m.centreline, dtype=float).reshape(-1, 2)
        radii = np.asarray(m.radii, dtype=float)
        _, normals, _ = waypoint_frames(c)  # TubeGeometryError for a centreline that is no tube
        left, right = boundary_chains(c, normals, effective_radii(radii, m.r_safe))
        self.z_min, self.z_max = m.z_min, m.z_max
        self.polygon = region_between(left, right)
        self._boundary = self.polygon.boundary
        shapely.prepare(self._boundary)

    def clearance(self, p_xy: np.ndarray) -> float:
        """Signed distance from p to the effective boundary: positive inside, negative outside."""
        return float(self.clearances(np.asarray(p_xy, dtype=float)[:2])[0])

    def clearances(self, points_xy: np.ndarray) -> np.ndarray:
        """`clearance` of each row of points_xy (k, 2)."""
        pts = shapely.points(np.asarray(points_xy, dtype=float).reshape(-1, 2))
        d = shapely.distance(self._boundary, pts)
        return np.where(shapely.covers(self.polygon, pts), d, -d)


def effective_tube(m: TubeState) -> EffectiveTube | None:
    """The region of a tube state; None for a centreline that is no tube."""
    try:
        return EffectiveTube(m)
    except TubeGeometryError:
        return None


class SafetyMonitor:
    """Takes the run's messages in recording order; `feed` returns the figures of the ticks the
    message closes (a true state stamped later than the tick's), `close` those still open.

    `theta_z` is the vertical scale of the ellipsoidal metric (PlannerConfig.theta_z)."""

    def __init__(self, theta_z: float) -> None:
        self.theta_z = float(theta_z)
        self.seq = 0
        self._tubes: list[TubeState] = []  # every tube state so far, by (stamp, seq)
        self._stamps: list[int] = []  # their stamps, for the search
        self._regions: dict[int, EffectiveTube | None] = {}  # id(tube state) -> its region
        self._ticks: dict[int, dict[int, np.ndarray]] = {}  # stamp -> agent -> true position

    def feed(self, kind: str, msg: Message) -> list[SafetyFigures]:
        if isinstance(msg, TubeState):
            at = bisect.bisect_right(self._tubes, (msg.stamp_ns, msg.seq), key=_order)
            self._tubes.insert(at, msg)
            self._stamps.insert(at, msg.stamp_ns)
            return []
        if kind != "truth" or not isinstance(msg, AgentState):
            return []
        done = [t for t in self._ticks if t < msg.stamp_ns]
        self._ticks.setdefault(msg.stamp_ns, {})[msg.agent_id] = np.asarray(msg.p, dtype=float)
        return [self._figures(t, self._ticks.pop(t)) for t in sorted(done)]

    def close(self) -> list[SafetyFigures]:
        """The figures of the ticks not closed yet (the end of the run)."""
        return [self._figures(t, self._ticks.pop(t)) for t in sorted(self._ticks)]

    def _figures(self, t_ns: int, truth: dict[int, np.ndarray]) -> SafetyFigures:
        self.seq += 1
        ids = sorted(truth)
        out: dict[str, object] = {"agents": len(ids)}
        d = pair_distances(np.array([truth[i] for i in ids]).reshape(-1, 3), self.theta_z)
        if d.size:
            k = int(np.argmin(d))
            iu = upper_pairs(len(ids))
            out.update(d_min_m=float(d[k]), d_min_pair=(ids[iu[0][k]], ids[iu[1][k]]))
        region = self._region_at(t_ns)
        if region is not None and ids:
            clear = truth_clearances(region, np.array([truth[i] for i in ids]))
            worst = int(np.argmin(clear))
            out.update(clearance_min_m=float(clear[worst]), clearance_agent=ids[worst])
        return SafetyFigures(stamp_ns=t_ns, seq=self.seq, **out)  # type: ignore[arg-type]

    def _region_at(self, t_ns: int) -> EffectiveTube | None:
        """The region of the newest tube state stamped at or before t_ns."""
        at = bisect.bisect_right(self._stamps, t_ns) - 1
        if at < 0:
            return None
        m = self._tubes[at]
        if id(m) not in self._regions:
            self._regions = {id(m): effective_tube(m)}  # one region held: the tube moves on
        return self._regions[id(m)]


def _order(m: TubeState) -> tuple[int, int]:
    return (m.stamp_ns, m.seq)
