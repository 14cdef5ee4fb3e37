"""Geometry that more than one layer needs: the local hulls the tube service builds and the
planner uses, the tube's frames (tangents and normals at the waypoints) and effective radii that
the tube core and the scene drawing share, and the interpolation of planned trajectories (APTs)
that the planner and the metrics share.

Kept as plain numpy-backed dataclasses and functions so the pure cores can exchange them without a
bus; the wire message of the runtime is converted to and from these at the process boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import shapely

MIN_SEGMENT = 1e-6  # m: consecutive waypoints closer than this are "coincident"


class TubeGeometryError(ValueError):
    """The tube cannot be built from the given geometry; the message names the problem."""


def left_normal(v: np.ndarray) -> np.ndarray:
    """Rotate 2-vectors (..., 2) by +90 degrees: the left normal of a tangent."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def waypoint_frames(centreline: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-waypoint unit tangents, unit left normals (n, 2) and arc lengths (n,) of a centreline
    (n >= 2, 2). At an inner waypoint the tangent bisects the adjacent segments' directions, so the
    normal bisects their normals (docs/METHOD.md, "Tube and effective radius").

    Raises TubeGeometryError on coincident waypoints or an exact reversal of direction.
    """
    seg = np.diff(centreline, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    bad = np.flatnonzero(seg_len < MIN_SEGMENT)
    if bad.size:
        i = int(bad[0])
        raise TubeGeometryError(
            f"waypoints {i} and {i + 1} coincide at {centreline[i].tolist()}: "
            "remove duplicates (the tangent is undefined)"
        )
    seg_t = seg / seg_len[:, None]
    tang = np.empty_like(centreline)
    tang[0], tang[-1] = seg_t[0], seg_t[-1]
    mid = seg_t[:-1] + seg_t[1:]
    mid_len = np.linalg.norm(mid, axis=1)
    rev = np.flatnonzero(mid_len < 1e-9)
    if rev.size:
        i = int(rev[0]) + 1
        raise TubeGeometryError(f"the centreline reverses direction at waypoint {i}")
    tang[1:-1] = mid / mid_len[:, None]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    return tang, left_normal(tang), cum


def effective_radii(radii: np.ndarray, r_safe: float) -> np.ndarray:
    """R_tube,i = max(R_i - r'_min/2, r'_min/2): the half-width admissible for agent centres."""
    half = 0.5 * r_safe
    return np.maximum(radii - half, half)


def boundary_chains(
    centreline: np.ndarray, normals: np.ndarray, half_widths: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Left and right boundary points (n, 2): the waypoints offset by +- half_widths along their
    normals."""
    off = half_widths[:, None] * normals
    return centreline + off, centreline - off


def region_between(left: np.ndarray, right: np.ndarray) -> shapely.Polygon:
    """The tube's region between its boundary chains (n, 2): the union of the quadrangles between
    consecutive cross-sections. Without folds and without the tube overlapping itself the
    boundary ring is exactly that union, at O(n) cost; else the union itself (its largest part
    if it falls apart). Prepared for repeated queries."""
    import shapely  # only the callers that build regions pay for it

    ring = shapely.Polygon(np.concatenate([right, left[::-1]]))
    if ring.is_valid:
        poly = ring
    else:
        quads = np.stack([right[:-1], right[1:], left[1:], left[:-1]], axis=1)
        poly = shapely.union_all(shapely.make_valid(shapely.polygons(quads)))
        if not isinstance(poly, shapely.Polygon):
            poly = max(getattr(poly, "geoms", [poly]), key=lambda g: g.area)
    shapely.prepare(poly)
    return poly


@dataclass(frozen=True)
class ObstaclePath:
    """Where a moving obstacle will be: `centres[k]` (x-y) at run time t0 + k h, k = 0..n-1, and
    the radius of a disc that holds its footprint. The tube service sends each agent the
    obstacles near it with its hull; the planner keeps its whole separation from them."""

    obstacle_id: int
    radius: float
    t0: float
    h: float
    centres: np.ndarray  # (n, 2)


@dataclass(frozen=True)
class HullConstraint:
    """An agent's local convex region of the tube: {p : A p_xy <= b, z_min <= p_z <= z_max}.

    `A` rows are outward unit normals in x-y, so `b - A p_xy` is the clearance to each face.
    `subgoal` is where the agent's cost pulls it (on the tube centreline ahead, in its lane).
    `outside` says the agent was outside the effective tube when the hull was built: the hull is
    then the nearest valid region and the planner softens its tube rows instead of failing.
    `blocked` says the tube ahead is blocked by an obstacle that no deformation can clear: the agent
    should hold before it (its sub-goal is already placed before the blocked section).
    `drift` (m/s, x-y) is how the region moves while the walls around it move: at run time
    stamp + tau it is {A (p_xy - drift min(tau, drift_for)) <= b}, and its sub-goal moves with it.
    The tube service sends a drifting hull only where it checked the moved region against the
    tube it predicts `drift_for` s ahead; otherwise drift is zero and the region holds as it is.
    """

    A: np.ndarray  # (M, 2) outward unit normals
    b: np.ndarray  # (M,)
    z_min: float
    z_max: float
    subgoal: np.ndarray  # (3,)
    tube_version: int = 0
    outside: bool = False
    blocked: bool = False
    is_final: bool = False  # the sub-goal is the agent's exit slot
    waiting: bool = False  # held short of its exit row until the rows beyond have parked
    stamp: float = 0.0  # run time (s) at which the hull was built
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (M, 2), for display
    drift: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (2,) m/s
    drift_for: float = 0.0  # s after `stamp` over which the region drifts, then holds
    valid_for: float = 0.0  # s after `stamp` the region holds as the walls move (0: not said)
    wall_speed: float = 0.0  # m/s the walls may move after that
    obstacles: tuple[ObstaclePath, ...] = ()  # the moving obstacles near the agent

    def shift_at(self, t: float) -> np.ndarray:
        """(2,) how far the region has drifted at run time t (zero before its stamp)."""
        tau = min(max(t - self.stamp, 0.0), self.drift_for)
        return np.asarray(self.drift, dtype=float).reshape(2) * tau

    def contains(self, p: np.ndarray, tol: float = 1e-9) -> bool:
        """True if the point p (x, y[, z]) lies in the hull (and altitude band if p has z)."""
        p = np.asarray(p, dtype=float)
        inside_xy = bool(np.all(self.A @ p[:2] <= self.b + tol))
        if p.shape[0] < 3:
            return inside_xy
        return inside_xy and self.z_min - tol <= p[2] <= self.z_max + tol

    def clearance(self, p: np.ndarray) -> float:
        """Smallest distance from p (x, y) to a face, positive inside."""
        p = np.asarray(p, dtype=float)
        return float(np.min(self.b - self.A @ p[:2]))


def interpolate(points: np.ndarray, t0: np.ndarray, h: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Batched `APT.at`: points (N, K, D), t0 (N,), h (N,), times (n,) shared by all or (N, n)
    one row per APT -> (N, n, D)."""
    K = points.shape[1]
    times = times[None, :] if times.ndim == 1 else times
    # Fractional index of each time into points: time t0 + (s + 1) h is points[s].
    s = (times - t0[:, None]) / h[:, None] - 1.0
    s = np.clip(s, 0.0, K - 1.0)
    i0 = np.minimum(s.astype(np.intp), K - 2) if K > 1 else np.zeros_like(s, dtype=np.intp)
    frac = (s - i0)[..., None]
    rows = np.arange(points.shape[0])[:, None]
    lower = points[rows, i0]
    if K == 1:
        return lower
    return lower + frac * (points[rows, i0 + 1] - lower)


def line_crossings(
    verts: np.ndarray, origin: np.ndarray, tang: np.ndarray, norm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each line origin_i + eta n_i crosses a convex polygon: (hit, eta_lo, eta_hi)."""
    rel = verts[None, :, :] - origin[:, None, :]  # (m, k, 2)
    w = np.einsum("mkj,mj->mk", rel, tang)
    eta = np.einsum("mkj,mj->mk", rel, norm)
    w1 = np.concatenate((w[:, 1:], w[:, :1]), axis=1)  # each vertex's successor (np.roll)
    eta1 = np.concatenate((eta[:, 1:], eta[:, :1]), axis=1)
    cross = (w * w1 <= 0.0) & (w != w1)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(cross, w / (w - w1), 0.0)
    ex = eta + f * (eta1 - eta)
    lo = np.where(cross, ex, np.inf).min(axis=1)
    hi = np.where(cross, ex, -np.inf).max(axis=1)
    return cross.any(axis=1), lo, hi
