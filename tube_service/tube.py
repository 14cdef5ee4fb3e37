"""The persistent virtual tube: centreline, radius profile, altitude band (paper section 2.3).

The admissible region for agent centres is swept by cross-sections: at waypoint i the segment of
half-width R_tube,i = max(R_i - r'_min/2, r'_min/2) along the normal n_i. The region is the union
of the quadrangles between consecutive cross-sections. At a waypoint the normal is the bisector
of the adjacent segments' normals (no mitre: at a sharp corner the tube is slightly narrower,
which is the safe side).

A `Tube` is immutable; the elastic model makes new ones with `with_centreline`. Geometry that is
costly (the polygon) is computed once per instance and cached.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely

from swarm_runtime.geometry import (
    TubeGeometryError,
    boundary_chains,
    effective_radii,
    left_normal,
    region_between,
    waypoint_frames,
)
from swarm_runtime.obstacles import Obstacle
from tube_service.centreline import default_fillet, filleted, project_polyline, requested_fillet

COVER_TOL = 1e-6  # m: tolerance of the "inside the effective tube" checks


def check_no_fold(centreline: np.ndarray, normals: np.ndarray, half_widths: np.ndarray) -> None:
    """Raise if consecutive cross-sections cross (a turn sharper than the tube's radius).

    Both boundary chains must advance along every segment; otherwise the quadrangle between the
    two cross-sections folds over itself and the region is not a tube any more.
    """
    seg = np.diff(centreline, axis=0)
    for sign in (1.0, -1.0):
        edge = np.diff(centreline + sign * half_widths[:, None] * normals, axis=0)
        adv = np.einsum("ij,ij->i", edge, seg)
        bad = np.flatnonzero(adv <= 0.0)
        if bad.size:
            i = int(bad[0])
            side = "left" if sign > 0 else "right"
            raise TubeGeometryError(
                f"the tube folds on its {side} side between waypoints {i} and {i + 1}: the turn "
                f"is sharper than the effective radius {half_widths[i]:.3f} m "
                "(a U-turn tighter than the radius)"
            )


@dataclass(frozen=True, eq=False)
class Tube:
    """Centreline (n, 2), nominal radius per waypoint, altitude band, safety radius r'_min."""

    centreline: np.ndarray
    radii: np.ndarray
    z_min: float
    z_max: float
    r_safe: float
    version: int = 0

    def __post_init__(self) -> None:
        c = np.array(self.centreline, dtype=float)
        r = np.array(self.radii, dtype=float)
        if r.ndim == 0:
            r = np.full(c.shape[0] if c.ndim == 2 else 0, float(r))
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
            raise TubeGeometryError(f"centreline must be (n >= 2, 2), got shape {c.shape}")
        if r.shape != (c.shape[0],):
            raise TubeGeometryError(f"radii must have shape ({c.shape[0]},), got {r.shape}")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))):
            raise TubeGeometryError("centreline and radii must be finite")
        if np.any(r <= 0.0):
            i = int(np.flatnonzero(r <= 0.0)[0])
            raise TubeGeometryError(f"radius at waypoint {i} is {r[i]} m: radii must be > 0")
        if not self.r_safe > 0.0:
            raise TubeGeometryError(f"r_safe must be > 0, got {self.r_safe}")
        if not self.z_max > self.z_min:
            raise TubeGeometryError(f"altitude band is empty: [{self.z_min}, {self.z_max}]")
        c.setflags(write=False)
        r.setflags(write=False)
        object.__setattr__(self, "centreline", c)
        object.__setattr__(self, "radii", r)
        tang, norm, cum = waypoint_frames(c)
        check_no_fold(c, norm, self.effective_radii)
        object.__setattr__(self, "_frames", (tang, norm, cum))

    # --- basic geometry -----------------------------------------------------------------------

    @cached_property
    def effective_radii(self) -> np.ndarray:
        """R_tube,i = max(R_i - r'_min/2, r'_min/2): the half-width admissible for agent centres."""
        return effective_radii(self.radii, self.r_safe)

    @property
    def tangents(self) -> np.ndarray:
        return self._frames[0]

    @property
    def normals(self) -> np.ndarray:
        """Unit left normals at the waypoints (n, 2)."""
        return self._frames[1]

    @property
    def cum_length(self) -> np.ndarray:
        """Arc length of every waypoint (n,), starting at 0."""
        return self._frames[2]

    @property
    def length(self) -> float:
        return float(self._frames[2][-1])

    @property
    def n(self) -> int:
        return int(self.centreline.shape[0])

    def station(self, s: float) -> float:
        """Fractional waypoint index of arc length s (clipped to the tube).

        Stations survive deformation (waypoint i stays waypoint i), so a sub-goal tracked as a
        station stays at the same place along the tube when the tube bends.
        """
        cum = self.cum_length
        return float(np.interp(s, cum, np.arange(self.n, dtype=float)))

    def s_at_station(self, u: float) -> float:
        return float(np.interp(u, np.arange(self.n, dtype=float), self.cum_length))

    def _interp(self, s: float | np.ndarray, values: np.ndarray) -> np.ndarray:
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        cum = self.cum_length
        return np.stack([np.interp(s, cum, values[:, k]) for k in range(values.shape[1])], -1)

    def point_at(self, s: float | np.ndarray) -> np.ndarray:
        """Centreline point(s) at arc length s (clipped to [0, length])."""
        return self._interp(s, self.centreline)

    def tangent_at(self, s: float | np.ndarray) -> np.ndarray:
        """Unit tangent at s, interpolated between waypoint tangents."""
        v = self._interp(s, self.tangents)
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    def normal_at(self, s: float | np.ndarray) -> np.ndarray:
        """Unit left normal at s (the direction of positive lateral offset)."""
        return left_normal(self.tangent_at(s))

    def effective_radius_at(self, s: float | np.ndarray) -> np.ndarray | float:
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        out = np.interp(s, self.cum_length, self.effective_radii)
        return float(out) if out.ndim == 0 else out

    def cross_sections(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centre (k, 2), unit normal (k, 2) and effective half-width (k,) at arc lengths s."""
        s = np.asarray(s, dtype=float)
        return self.point_at(s), self.normal_at(s), np.asarray(self.effective_radius_at(s))

    def project(self, p_xy: np.ndarray) -> float:
        """Arc length of the centreline point closest to p."""
        p = np.asarray(p_xy, dtype=float)[:2]
        a = self.centreline[:-1]
        d = np.diff(self.centreline, axis=0)
        dd = np.einsum("ij,ij->i", d, d)
        t = np.clip(np.einsum("ij,ij->i", p - a, d) / dd, 0.0, 1.0)
        dist2 = np.sum((a + t[:, None] * d - p) ** 2, axis=1)
        i = int(np.argmin(dist2))
        return float(self.cum_length[i] + t[i] * math.sqrt(dd[i]))

    # --- region -------------------------------------------------------------------------------

    def boundary_chains(self, effective: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Left and right boundary points (n, 2) of the cross-sections."""
        w = self.effective_radii if effective else self.radii
        return boundary_chains(self.centreline, self.normals, w)

    def quads(self, effective: bool = True) -> np.ndarray:
        """The quadrangles between consecutive cross-sections (n-1, 4, 2), counter-clockwise."""
        left, right = self.boundary_chains(effective)
        return np.stack([right[:-1], right[1:], left[1:], left[:-1]], axis=1)

    def polygon(self, effective: bool = True) -> shapely.Polygon:
        """The tube region: the union of the quadrangles between cross-sections (cached)."""
        return self._polygons[bool(effective)]

    @cached_property
    def _polygons(self) -> dict[bool, shapely.Polygon]:
        return {flag: self._build_polygon(flag) for flag in (True, False)}

    def _build_polygon(self, effective: bool) -> shapely.Polygon:
        return region_between(*self.boundary_chains(effective))

    @cached_property
    def _boundary(self) -> shapely.Geometry:
        b = self.polygon(True).boundary
        shapely.prepare(b)
        return b

    @cached_property
    def _tolerant_polygon(self) -> shapely.Geometry:
        poly = self.polygon(True).buffer(COVER_TOL, quad_segs=1)
        shapely.prepare(poly)
        return poly

    def covers(self, geom: shapely.Geometry) -> bool:
        """True if `geom` lies in the effective tube, up to COVER_TOL (rounding of shared edges)."""
        return bool(self._tolerant_polygon.covers(geom))

    def chain_section(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Right and left end points (k, 2) of the effective cross-sections at stations u.

        Interpolated linearly between the boundary chains, so the points lie exactly on the
        quadrangles' edges (a normal-interpolated section would bulge out by rounding).
        """
        u = np.clip(np.asarray(u, dtype=float), 0.0, self.n - 1)
        i = np.minimum(np.floor(u).astype(int), self.n - 2)
        f = (u - i)[:, None]
        left, right = self._chains
        return right[i] + f * (right[i + 1] - right[i]), left[i] + f * (left[i + 1] - left[i])

    @cached_property
    def _chains(self) -> tuple[np.ndarray, np.ndarray]:
        return self.boundary_chains(True)

    def clearance(self, p_xy: np.ndarray) -> float:
        """Signed distance from p to the effective boundary: positive inside, negative outside."""
        return float(self.clearances(np.asarray(p_xy, dtype=float)[:2])[0])

    def clearances(self, points_xy: np.ndarray) -> np.ndarray:
        """`clearance` of each row of points_xy (k, 2)."""
        pts = shapely.points(np.asarray(points_xy, dtype=float).reshape(-1, 2))
        d = shapely.distance(self._boundary, pts)
        return np.where(shapely.covers(self.polygon(True), pts), d, -d)

    def contains(self, p_xy: np.ndarray) -> bool:
        """True if p lies in the effective tube (boundary included)."""
        return bool(self.polygon(True).covers(shapely.Point(np.asarray(p_xy, dtype=float)[:2])))

    # --- derived tubes and builders -----------------------------------------------------------

    def with_centreline(self, centreline: np.ndarray, version: int) -> Tube:
        """A tube of the same radii and band on a new centreline (same number of waypoints)."""
        c = np.asarray(centreline, dtype=float)
        if c.shape != self.centreline.shape:
            raise TubeGeometryError(
                f"new centreline must keep shape {self.centreline.shape}, got {c.shape}"
            )
        return Tube(c, self.radii, self.z_min, self.z_max, self.r_safe, version)

    def reversed(self) -> Tube:
        """The same tube seen from its end: waypoints in the opposite order, so arc length runs
        from the old end (s' = length - s), station u' = n - 1 - u and the left normal flips."""
        return Tube(
            self.centreline[::-1], self.radii[::-1], self.z_min, self.z_max, self.r_safe,
            self.version,
        )  # fmt: skip

    @classmethod
    def polyline(
        cls,
        waypoints: np.ndarray,
        radii: float | Sequence[float] | np.ndarray,
        z_band: tuple[float, float],
        r_safe: float,
        spacing: float = 0.25,
        corner_radius: float | None = None,
    ) -> Tube:
        """Tube through `waypoints`, corners rounded, resampled at about `spacing`.

        The paper fits a continuously differentiable centreline to the waypoints; here every
        corner gets a circular fillet of radius 1.5 x the largest effective radius (smaller if the
        adjacent segments are short, but never below 1.02 x: a tighter turn would fold the tube,
        which is a TubeGeometryError), or of exactly `corner_radius` if given (a
        TubeGeometryError naming the corner if it does not fit or would fold the tube). A fillet
        may take all of a first or last segment and half of one between two corners. `radii` is
        per input waypoint (or a scalar), interpolated in arc length of the input polyline.
        """
        w = np.asarray(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 2:
            raise TubeGeometryError(f"waypoints must be (n >= 2, 2), got shape {w.shape}")
        if not spacing > 0:
            raise TubeGeometryError(f"spacing must be > 0, got {spacing}")
        r = np.broadcast_to(np.asarray(radii, dtype=float), (w.shape[0],)).copy()
        if np.any(r <= 0.0):
            i = int(np.flatnonzero(r <= 0.0)[0])
            raise TubeGeometryError(f"radius at waypoint {i} is {r[i]} m: radii must be > 0")
        waypoint_frames(w)  # names coincident waypoints and reversals in the caller's indices
        effective = np.maximum(r - 0.5 * r_safe, 0.5 * r_safe)
        cum_w = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))])
        if corner_radius is None:
            fillet = default_fillet(float(np.max(effective)))
        else:
            fillet = requested_fillet(float(corner_radius), cum_w, effective)
        path = filleted(w, spacing, fillet)
        s_orig = np.array([project_polyline(w, cum_w, q) for q in path])
        return cls(path, np.interp(s_orig, cum_w, r), z_band[0], z_band[1], r_safe)

    @classmethod
    def straight(
        cls,
        start: Sequence[float],
        end: Sequence[float],
        radius: float,
        z_band: tuple[float, float],
        r_safe: float,
        spacing: float = 0.25,
    ) -> Tube:
        """Straight tube from start to end of constant radius."""
        return cls.polyline(np.array([start, end], dtype=float), radius, z_band, r_safe, spacing)

    @classmethod
    def arc(
        cls,
        centre: Sequence[float],
        bend_radius: float,
        theta_start: float,
        theta_end: float,
        radius: float | Sequence[float],
        z_band: tuple[float, float],
        r_safe: float,
        spacing: float = 0.25,
    ) -> Tube:
        """Circular-arc tube around `centre` from angle theta_start to theta_end (rad).

        `radius` is the tube radius (scalar, or (start, end) for a linear profile).
        """
        if not bend_radius > 0:
            raise TubeGeometryError(f"bend_radius must be > 0, got {bend_radius}")
        sweep = abs(theta_end - theta_start) * bend_radius
        k = max(2, math.ceil(sweep / spacing) + 1)
        th = np.linspace(theta_start, theta_end, k)
        pts = np.asarray(centre, dtype=float) + bend_radius * np.column_stack(
            [np.cos(th), np.sin(th)]
        )
        return cls._profiled(pts, radius, z_band, r_safe)

    @classmethod
    def s_bend(
        cls,
        start: Sequence[float],
        length: float,
        offset: float,
        radius: float | Sequence[float],
        z_band: tuple[float, float],
        r_safe: float,
        heading: float = 0.0,
        spacing: float = 0.25,
    ) -> Tube:
        """S-bend: y = offset/2 (1 - cos(pi x / length)) for x in [0, length], then rotated.

        Level at both ends (zero slope), lateral shift `offset`; `length` is the extent along
        `heading`. `radius` scalar or (start, end) for a linear profile.
        """
        if not length > 0:
            raise TubeGeometryError(f"length must be > 0, got {length}")
        x = np.linspace(0.0, length, 2000)
        y = 0.5 * offset * (1.0 - np.cos(np.pi * x / length))
        arc_len = float(np.sum(np.hypot(np.diff(x), np.diff(y))))
        k = max(2, math.ceil(arc_len / spacing) + 1)
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        s = np.linspace(0.0, cum[-1], k)
        xs = np.interp(s, cum, x)
        ys = 0.5 * offset * (1.0 - np.cos(np.pi * xs / length))
        c, sn = math.cos(heading), math.sin(heading)
        pts = np.column_stack([c * xs - sn * ys, sn * xs + c * ys]) + np.asarray(start, float)
        return cls._profiled(pts, radius, z_band, r_safe)

    @classmethod
    def _profiled(
        cls,
        pts: np.ndarray,
        radius: float | Sequence[float],
        z_band: tuple[float, float],
        r_safe: float,
    ) -> Tube:
        """Tube on sampled points with a scalar or (start, end) linear radius profile."""
        r = np.asarray(radius, dtype=float)
        if r.ndim == 0:
            radii = np.full(pts.shape[0], float(r))
        elif r.shape == (2,):
            _, _, cum = waypoint_frames(pts)
            radii = r[0] + (r[1] - r[0]) * cum / cum[-1]
        else:
            raise TubeGeometryError("radius must be a scalar or a (start, end) pair")
        return cls(pts, radii, z_band[0], z_band[1], r_safe)


def paper_dynamic_tube() -> tuple[Tube, list[Obstacle]]:
    """A tube with two obstacles after the paper's dynamic scenario (section 4.2.2), for tests.

    The built-in `paper-dynamic-12` scenario reconstructs the same section differently (a
    straight tube, obstacles at x = 6.5 and 13 m: its TOML says why); this S-bend is the
    geometry the tube, hull and elastic tests exercise.

    The paper publishes only figures: a 19.5 m tube, nominal radius 1 m (effective 0.8 m with
    r'_min 0.4 m), two elliptical obstacles at 0.3 m/s intruding from different sides, 1.5 m
    deformation threshold. The shape is not published; this reconstruction uses a gentle S-bend
    (1.5 m lateral shift over 19.43 m along x, arc length 19.5 m) at altitude 0.5..2.5 m. The
    ellipses (semi-axes 0.6 x 0.35 m, 3 m tall) come in perpendicular to the tube, stop with their
    centre 0.5 m from the nominal centreline (deep inside it) and go back out the same way: the
    first from the left at x = 6 m from t = 4 s, the second from the right at x = 13.5 m from
    t = 14 s.
    """
    tube = Tube.s_bend((0.0, 0.0), 19.429, 1.5, 1.0, (0.5, 2.5), 0.4)
    obstacles = []
    for oid, (s_at, side, t0) in enumerate(((6.0, 1.0, 4.0), (13.5, -1.0, 14.0))):
        s = tube.project(np.array([s_at, 0.75]))
        c, n = tube.point_at(s), tube.normal_at(s)
        outside, inside = c + side * 3.5 * n, c + side * 0.5 * n
        heading = math.atan2(n[1], n[0]) + math.pi / 2  # long axis along the tube
        obstacles.append(
            Obstacle(
                obstacle_id=oid,
                shape="ellipse",
                size=(0.6, 0.35),
                height=3.0,
                heading=heading,
                path=np.array([outside, inside, outside]),
                speed=0.3,
                t_start=t0,
            )
        )
    return tube, obstacles
