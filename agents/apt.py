"""Assumed predicted trajectories (APTs): what an agent tells its neighbours it will do.

An APT is evaluated by time, not by index: a receiver asks where the sender will be at its own step
times, so a message that is one step (or 0.37 s) old is shifted correctly. Between points it is
interpolated linearly; before the first point it holds the first, past the end it holds the last
(the sender is assumed to stop there, which is what its braking tail does).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from swarm_runtime.geometry import interpolate


@dataclass(frozen=True)
class APT:
    """Planned positions of one agent: points[k-1] belongs to run time t0 + k*h, k = 1..K."""

    agent_id: int
    t0: float
    h: float
    points: np.ndarray  # (K, 3)
    cooperative: bool = True  # False: silent, dead or an obstacle -> the receiver takes it all
    margin: float = 0.0  # extra separation (m) the receiver keeps from this neighbour
    # (K,) or None: more (m) to keep at each point's time, what the sender's plan gave up of
    # its half of the receiver's separation (agents.planner.outputs.Outputs.shortfalls).
    shortfall: np.ndarray | None = None
    # (K, 3) or None: the points as the sender announced them, where `points` are what the
    # receiver made of them (a silent neighbour held where its vehicle brakes to). A pair's
    # plane drawn from the announced plans is the one the sender draws too (collision_rows).
    announced: np.ndarray | None = None
    subgoal: np.ndarray | None = None  # (3,) where the sender says it is going, if it does
    final: bool = False  # that sub-goal is the sender's exit slot (where it then stays)

    def at(self, times: np.ndarray) -> np.ndarray:
        """Positions (n, 3) at the given run times (linear interpolation, ends held)."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        return interpolate(self.points[None], np.array([self.t0]), np.array([self.h]), times)[0]


def evaluate_apts(apts: Sequence[APT], times: np.ndarray) -> np.ndarray:
    """All APTs at the same times: (N, n, 3). APTs of equal length are evaluated in one batch."""
    times = np.asarray(times, dtype=float)
    out = np.empty((len(apts), times.shape[0], 3))
    by_length: dict[int, list[int]] = {}
    for idx, apt in enumerate(apts):
        by_length.setdefault(apt.points.shape[0], []).append(idx)
    for idxs in by_length.values():
        pts = np.stack([apts[i].points for i in idxs])
        t0 = np.array([apts[i].t0 for i in idxs], dtype=float)
        h = np.array([apts[i].h for i in idxs], dtype=float)
        out[idxs] = interpolate(pts, t0, h, times)
    return out


def shortfalls_at(apts: Sequence[APT], times: np.ndarray) -> np.ndarray:
    """Every APT's shortfall (0 where it has none) at the given times, by time as `at`: (N, n)."""
    times = np.asarray(times, dtype=float)
    out = np.zeros((len(apts), times.shape[0]))
    for idx, apt in enumerate(apts):
        if apt.shortfall is not None:
            values = apt.shortfall[None, :, None]
            t0, h = np.array([apt.t0]), np.array([apt.h])
            out[idx] = interpolate(values, t0, h, times)[0, :, 0]
    return out


def check_apt(apt: object, K_expected: int | None = None) -> str | None:
    """None if the APT can be used, else a short reason; a refused APT is counted, never used."""
    if not isinstance(apt, APT):
        return "type"
    points = apt.points
    if not isinstance(points, np.ndarray) or points.ndim != 2 or points.shape[1] != 3:
        return "shape"
    if points.shape[0] < 1 or (K_expected is not None and points.shape[0] != K_expected):
        return "shape"
    if not np.issubdtype(points.dtype, np.number):
        return "dtype"
    if not np.isfinite(points).all():  # one pass in the usual case; which kind only if bad
        return "nan" if np.isnan(points).any() else "inf"
    try:
        t0, h, margin = float(apt.t0), float(apt.h), float(apt.margin)
    except (TypeError, ValueError):
        return "time"
    if not (math.isfinite(t0) and math.isfinite(h)) or h <= 0:
        return "time"
    if not math.isfinite(margin) or margin < 0:
        return "margin"
    shortfall = apt.shortfall
    if shortfall is not None:
        if not isinstance(shortfall, np.ndarray) or shortfall.shape != (points.shape[0],):
            return "shape"
        if not np.all(np.isfinite(shortfall)) or np.any(shortfall < 0):
            return "margin"
    return None
