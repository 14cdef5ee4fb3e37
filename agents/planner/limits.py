"""Velocity and acceleration limit rows (docs/METHOD.md, "Limits"): the facets that bound the
unit ball, the rows acting on U, and their bounds (the acceleration rows' once, the velocity
rows' every step)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import HalfspaceIntersection

from swarm_runtime.config.planner import PlannerConfig

if TYPE_CHECKING:
    from agents.planner.layout import Layout

INF = np.inf


def limit_facets(shape: str, facets_around_z: int) -> tuple[np.ndarray, float]:
    """Facet normals D (n, 3) and offset rho so that {x : D x <= rho} lies inside the unit ball.

    "box" is the per-axis box (D = [I; -I], rho = 1, which contains the ball rather than lying in
    it: the per-axis reading of the limits). "polytope" uses rings of facets at elevations 0 and
    +-45 degrees plus the two caps, scaled so every vertex is on or inside the unit sphere.
    """
    if shape == "box":
        return np.vstack([np.eye(3), -np.eye(3)]), 1.0
    n = facets_around_z
    normals = []
    for elev, phase in ((0.0, 0.0), (math.pi / 4, math.pi / n), (-math.pi / 4, math.pi / n)):
        for j in range(n):
            az = 2 * math.pi * j / n + phase
            normals.append(
                [math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)]
            )
    normals += [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]
    D = np.array(normals)
    hs = HalfspaceIntersection(np.hstack([D, -np.ones((D.shape[0], 1))]), np.zeros(3))
    rho = 1.0 / float(np.max(np.linalg.norm(hs.intersections, axis=1)))
    return D, rho


def limit_matrix(M: np.ndarray, theta: np.ndarray, K: int, Dv: np.ndarray, box: bool) -> np.ndarray:
    """Rows of the velocity/acceleration limits acting on U: Theta x_k (box) or D Theta x_k."""
    scaled = M * np.tile(theta, K)[:, None]
    if box:
        return scaled
    return np.kron(np.eye(K), Dv) @ scaled


def static_bounds(lay: Layout, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(l0, u0): every row unbounded but the acceleration limits, which never change."""
    l0 = np.full(lay.m, -INF)
    u0 = np.full(lay.m, INF)
    if lay.box:
        l0[lay.acc], u0[lay.acc] = -cfg.a_max, cfg.a_max
    else:
        u0[lay.acc] = cfg.a_max * lay.rho_v
    return l0, u0


def velocity_bounds(
    l: np.ndarray,
    u: np.ndarray,
    lay: Layout,
    cfg: PlannerConfig,
    v0: np.ndarray,
    speed_limit: float | None = None,
) -> None:
    """Velocity rows: the zero-input velocity is v0 at every step, so bounds shift by it."""
    v_max = cfg.v_max
    if speed_limit is not None and math.isfinite(speed_limit) and 0 < speed_limit < v_max:
        v_max = speed_limit
    tv = lay.theta_v * v0
    if lay.box:
        shift = np.tile(tv, lay.K)
        l[lay.vel] = -v_max - shift
        u[lay.vel] = v_max - shift
    else:
        u[lay.vel] = np.tile(v_max * lay.rho_v - lay.Dv @ tv, lay.K)
