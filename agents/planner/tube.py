"""Tube rows (docs/METHOD.md, "Tube constraints"): the hull's faces and the altitude band over
all K steps, tightened by the tube margin, and the hull's entries of the constraint matrix."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from agents.planner.layout import Bounds, Horizon, Layout
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.geometry import HullConstraint

if TYPE_CHECKING:
    from agents.planner.state import PlanState


def tube_margin(cfg: PlannerConfig) -> float:
    """How far (m) tube rows are tightened: eps, or the configured value."""
    tm = cfg.tube_margin
    return cfg.eps if tm == "eps" else float(tm)


@dataclass(frozen=True)
class Hull:
    """A hull as the rows use it: finite faces only, at most the layout's number."""

    A: np.ndarray  # (M, 2)
    b: np.ndarray  # (M,)
    z_lo: float | None  # None: no valid altitude band
    z_hi: float | None
    subgoal: np.ndarray  # (3,)
    note: str  # what was dropped or replaced, for the status


@dataclass(frozen=True)
class TubeRows:
    subgoal: np.ndarray  # where the plan heads (moved with a drifting hull)
    note: str
    values: np.ndarray  # the matrix entries with this hull's faces
    key: tuple[bytes, int]  # the faces `values` holds
    dirty: bool  # `values` is a new buffer: the faces changed


class Tube:
    """The tube rows of one planner."""

    def __init__(self, cfg: PlannerConfig, lay: Layout, hz: Horizon) -> None:
        self.cfg, self.lay, self.hz = cfg, lay, hz
        self.backoff = cfg.constraint_backoff
        self.margin = tube_margin(cfg)
        # Step 1 is reachable within 90 % of a_max h^2 / 2 along an axis.
        self.reach = 0.45 * cfg.a_max * hz.h**2

    def rows(
        self,
        hull: HullConstraint,
        t: float,
        x0: np.ndarray,
        P0: np.ndarray,
        bounds: Bounds,
        state: PlanState,
    ) -> TubeRows:
        """Hull faces and altitude band into `bounds` over all K steps; the faces' entries into
        a copy of the state's value buffer when they are not the ones it holds. A drifting
        hull's faces move with it step by step, its sub-goal to where it holds.

        The plan starts from the MEASURED state, and the true p_1 is the planned one minus the
        measurement error: a plan touching the boundary puts the truth outside about half of
        the time. Tube rows are tightened by tube_margin; on step 1, where the measurement
        error may not be correctable within one step of a_max, the tightening gives way as far
        as needed to keep the row reachable (never past the untightened boundary).
        """
        l, u = bounds.l, bounds.u
        hd = self.hull_data(hull, x0)
        shifts = self.drift(hull, t)  # (K, 2)
        if hd.z_lo is not None and hd.z_hi is not None:
            self._altitude(hd.z_lo, hd.z_hi, P0, l, u)
        g = hd.subgoal
        if shifts is not None:
            g = g.copy()
            g[:2] += shifts[-1]
        if hd.A.shape[0]:
            self._faces(hd.A, hd.b, P0, shifts, u, self.late_margin(hull, t))
        new_key = (hd.A.tobytes(), hd.A.shape[0])
        if new_key == state.hull_key:
            return TubeRows(g, hd.note, state.values, new_key, False)
        return TubeRows(g, hd.note, self._face_values(hd.A, state.values), new_key, True)

    def _altitude(
        self, z_lo: float, z_hi: float, P0: np.ndarray, l: np.ndarray, u: np.ndarray
    ) -> None:
        """The band's rows, tightened by tube_margin (capped by altitude_margin_share)."""
        bo, reach = self.backoff, self.reach
        tz = min(self.margin, self.cfg.altitude_margin_share * (z_hi - z_lo))
        lo = z_lo - P0[:, 2] + bo + tz
        hi = z_hi - P0[:, 2] - bo - tz
        lo[0] = min(lo[0], max(reach, z_lo - P0[0, 2] + bo))
        hi[0] = max(hi[0], min(-reach, z_hi - P0[0, 2] - bo))
        l[self.lay.alt_lo], u[self.lay.alt_hi] = lo, hi

    def _faces(
        self,
        A: np.ndarray,
        b: np.ndarray,
        P0: np.ndarray,
        shifts: np.ndarray | None,
        u: np.ndarray,
        late: float = 0.0,
    ) -> None:
        """The faces' upper bounds: a_m' p_k <= b_m, less the free response, tightened by
        tube_margin and `late` (late_margin)."""
        M, K = A.shape[0], self.hz.K
        clear = b[:, None] - A @ P0[:, :2].T - self.backoff  # (M, K)
        if shifts is not None:
            clear += A @ shifts.T
        first = clear[:, 0].copy()
        clear -= self.margin + late
        step1 = -self.reach * np.sum(np.abs(A), axis=1)
        clear[:, 0] = np.maximum(clear[:, 0], np.minimum(step1, first))
        start = self.lay.hull.start
        u[start : start + M * K] = clear.ravel()

    def _face_values(self, A: np.ndarray, values: np.ndarray) -> np.ndarray:
        """A copy of `values` with the faces A (padded to the layout's number) written in."""
        lay = self.lay
        padded = np.zeros((lay.M, 2))
        padded[: A.shape[0]] = A
        _, _, t_axis, t_coef = lay.hull_t
        out = values.copy()
        out[lay.hull_slice] = (padded[:, t_axis] * t_coef).ravel()
        return out

    def late_margin(self, hull: HullConstraint, t: float) -> float:
        """How much further (m) a plan made at t keeps from the faces: the hull holds for
        `valid_for` s after its stamp as the walls move, and this plan's first step lands at
        t + h; by then walls moving at `wall_speed` may have come that much further. Zero under
        the sim clock (a plan is made at its hull's stamp, which holds for two steps); under
        the wall clock, a hull that reached a late plan (a service or an agent short of CPU)."""
        valid_for = float(getattr(hull, "valid_for", 0.0))
        speed = float(getattr(hull, "wall_speed", 0.0))
        if not (valid_for > 0.0 and speed > 0.0 and math.isfinite(valid_for * speed)):
            return 0.0
        return speed * max(0.0, t + self.hz.h - float(hull.stamp) - valid_for)

    def drift(self, hull: HullConstraint, t: float) -> np.ndarray | None:
        """(K, 2) how far a drifting hull has moved at steps 1..K of a plan made at t; None
        for a hull that holds still (or whose drift is not finite: it is then held still)."""
        drift = np.asarray(getattr(hull, "drift", np.zeros(2)), dtype=float).reshape(-1)
        span = float(getattr(hull, "drift_for", 0.0))
        if drift.shape != (2,) or not np.all(np.isfinite(drift)) or not math.isfinite(span):
            return None
        if span <= 0.0 or not np.any(drift):
            return None
        tau = np.clip(t + self.hz.kh[1:] - float(hull.stamp), 0.0, span)
        return tau[:, None] * drift[None, :]

    def hull_data(self, hull: HullConstraint, x0: np.ndarray) -> Hull:
        """Validated hull: faces with non-finite data are dropped, never passed to the solver."""
        note = ""
        A = np.asarray(hull.A, dtype=float).reshape(-1, 2)
        b = np.asarray(hull.b, dtype=float).reshape(-1)
        if A.shape[0] != b.shape[0]:
            A, b, note = np.zeros((0, 2)), np.zeros(0), "hull: A/b mismatch"
        keep = np.all(np.isfinite(A), axis=1) & np.isfinite(b)
        if not keep.all():
            A, b, note = A[keep], b[keep], "hull: non-finite faces dropped"
        M = self.lay.M
        if A.shape[0] > M:
            # Dropping faces enlarges the region: keep the ones nearest the agent, and say so.
            nearest = np.argsort(b - A @ x0[:2])[:M]
            A, b, note = A[nearest], b[nearest], f"hull: {A.shape[0]} faces > {M}"
        z_lo: float | None = float(hull.z_min)
        z_hi: float | None = float(hull.z_max)
        if not (math.isfinite(z_lo) and math.isfinite(z_hi) and z_lo + 2 * self.backoff <= z_hi):
            z_lo = z_hi = None
            note = note or "hull: invalid altitude band ignored"
        g = np.asarray(hull.subgoal, dtype=float).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            g = x0[:3].copy()
            note = note or "hull: invalid sub-goal, holding"
        return Hull(A, b, z_lo, z_hi, g, note)
