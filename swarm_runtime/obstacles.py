"""Non-cooperative obstacles: shape, height and a known motion law.

Pure geometry, no bus. The world moves obstacles along their motion law; the tube service deforms
the tube around their footprints; the analysis measures distances to them. An obstacle never
reacts to the swarm (the paper's dynamic obstacles are non-cooperative intruders).

Motion: with one path point the obstacle moves at constant `velocity` from `path[0]` once
`t_start` is reached; with several it travels the polyline at `speed` and stops at the last point.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Literal

import numpy as np
import shapely

ShapeName = Literal["circle", "ellipse", "box"]
_CURVE_SEGMENTS = 48  # polygon vertices used for circle and ellipse footprints


@dataclass(frozen=True, eq=False)
class Obstacle:
    """One obstacle: a prism of footprint `shape` over z in [0, height]."""

    obstacle_id: int
    shape: ShapeName
    size: tuple[float, float]  # circle (r, r); ellipse semi-axes (a, b); box half-extents (hx, hy)
    height: float
    heading: float = 0.0  # rad, orientation of the footprint's first axis
    path: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))
    velocity: tuple[float, float] = (0.0, 0.0)  # used when path has one point
    speed: float = 0.0  # along the path when it has two or more points
    t_start: float = 0.0  # stays at path[0] before t_start

    def __post_init__(self) -> None:
        path = np.asarray(self.path, dtype=float).reshape(-1, 2)
        object.__setattr__(self, "path", path)
        if self.shape not in ("circle", "ellipse", "box"):
            raise ValueError(f"obstacle {self.obstacle_id}: unknown shape {self.shape!r}")
        if len(self.size) != 2 or min(self.size) <= 0:
            raise ValueError(f"obstacle {self.obstacle_id}: size must be two values > 0")
        if self.height <= 0:
            raise ValueError(f"obstacle {self.obstacle_id}: height must be > 0")
        if path.shape[0] == 0 or not np.all(np.isfinite(path)):
            raise ValueError(f"obstacle {self.obstacle_id}: path needs finite points")
        if path.shape[0] >= 2 and self.speed < 0:
            raise ValueError(f"obstacle {self.obstacle_id}: speed must be >= 0")

    # --- motion -------------------------------------------------------------------------------

    @cached_property
    def _path_cum(self) -> np.ndarray:
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    def position_at(self, t: float) -> np.ndarray:
        """Centre (x, y) at run time t."""
        tau = max(0.0, t - self.t_start)
        if self.path.shape[0] == 1:
            return self.path[0] + np.asarray(self.velocity, dtype=float) * tau
        cum = self._path_cum
        s = min(self.speed * tau, cum[-1])
        return np.array([np.interp(s, cum, self.path[:, 0]), np.interp(s, cum, self.path[:, 1])])

    def velocity_at(self, t: float) -> np.ndarray:
        """Velocity (x, y) at run time t (zero before t_start and after the path's end)."""
        if t < self.t_start:
            return np.zeros(2)
        if self.path.shape[0] == 1:
            return np.asarray(self.velocity, dtype=float).copy()
        cum = self._path_cum
        s = self.speed * (t - self.t_start)
        if s >= cum[-1] or self.speed == 0.0:
            return np.zeros(2)
        i = int(np.searchsorted(cum, s, side="right") - 1)
        d = self.path[i + 1] - self.path[i]
        n = np.linalg.norm(d)
        return d / n * self.speed if n > 0 else np.zeros(2)

    # --- shape --------------------------------------------------------------------------------

    @cached_property
    def local_vertices(self) -> np.ndarray:
        """Footprint vertices (k, 2), counter-clockwise, centred at the origin, rotated by heading.

        Circles and ellipses are inscribed polygons; `distance` is exact for circles and boxes.
        """
        return _footprint_vertices(self.shape, self.size, self.heading)

    def vertices_at(self, t: float) -> np.ndarray:
        """Footprint vertices (k, 2) in the world frame at time t."""
        return self.local_vertices + self.position_at(t)

    def footprint(self, t: float) -> shapely.Polygon:
        """The x-y footprint at time t as a shapely polygon."""
        return shapely.Polygon(self.vertices_at(t))

    def bounding_radius(self) -> float:
        """Radius of the smallest centred disk that holds the footprint."""
        a, b = self.size
        if self.shape == "circle":
            return float(a)
        if self.shape == "ellipse":
            return float(max(a, b))
        return float(np.hypot(a, b))

    def distance(self, p_xy: np.ndarray, t: float) -> float:
        """Signed distance from p (x, y) to the footprint at time t, negative inside."""
        q = np.asarray(p_xy, dtype=float)[:2] - self.position_at(t)
        if self.shape == "circle":
            return float(np.linalg.norm(q) - self.size[0])
        c, s = np.cos(self.heading), np.sin(self.heading)
        local = np.array([c * q[0] + s * q[1], -s * q[0] + c * q[1]])
        if self.shape == "box":
            d = np.abs(local) - np.asarray(self.size, dtype=float)
            outside = float(np.linalg.norm(np.maximum(d, 0.0)))
            return outside + min(float(np.max(d)), 0.0)
        poly = self._local_polygon  # ellipse: its inscribed polygon
        pt = shapely.Point(q)
        d = float(poly.exterior.distance(pt))
        return -d if poly.contains(pt) else d

    def distances(self, points_xy: np.ndarray, t: float) -> np.ndarray:
        """`distance` of each row of points_xy (k, 2) at time t, to the bit: an ellipse's in one
        shapely call (the metrics ask it for every agent at every step), the exact shapes'
        point by point."""
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        if self.shape != "ellipse":
            return np.array([self.distance(p, t) for p in pts], dtype=float)
        q = shapely.points(pts - self.position_at(t))
        poly = self._local_polygon
        d = shapely.distance(self._local_exterior, q)
        return np.where(shapely.contains(poly, q), -d, d)

    @cached_property
    def _local_exterior(self) -> shapely.LinearRing:
        return self._local_polygon.exterior

    @cached_property
    def _local_polygon(self) -> shapely.Polygon:
        """The footprint in its own frame, built once: metrics ask it for every agent (and once
        per shape: an obstacle read from a log is a new Obstacle at every step)."""
        return _footprint_polygon(self.shape, tuple(map(float, self.size)), float(self.heading))


def _footprint_vertices(shape: str, size: tuple[float, float], heading: float) -> np.ndarray:
    a, b = size
    if shape == "box":
        pts = np.array([[a, b], [-a, b], [-a, -b], [a, -b]], dtype=float)
    else:
        th = np.linspace(0.0, 2.0 * np.pi, _CURVE_SEGMENTS, endpoint=False)
        b = a if shape == "circle" else b
        pts = np.column_stack([a * np.cos(th), b * np.sin(th)])
    c, s = np.cos(heading), np.sin(heading)
    return pts @ np.array([[c, s], [-s, c]])


@lru_cache(maxsize=64)
def _footprint_polygon(shape: str, size: tuple[float, float], heading: float) -> shapely.Polygon:
    """The footprint polygon of a shape in its own frame (shapely geometries are immutable, so
    obstacles of one shape share it)."""
    return shapely.Polygon(_footprint_vertices(shape, size, heading))
