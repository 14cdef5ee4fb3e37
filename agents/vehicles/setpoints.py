"""An agent's plan as a function of time: the setpoints the MAVLink bridge streams.

`Plan` holds K rows of position (and velocity, acceleration) from t0 at step h in the project
frame; `Plan.sample(t)` is the setpoint at any time t (agents.vehicles.mavlink_bridge sends it at
30 Hz). No MAVLink here: the sampling is pure and tested on its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class Sample:
    """One setpoint in the project frame; None = not part of the plan (ignored in the mask)."""

    position: NDArray[np.float64]
    velocity: NDArray[np.float64] | None
    acceleration: NDArray[np.float64] | None


def _hermite(s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cubic Hermite basis (p_k, h v_k, p_k+1, h v_k+1) and its derivative in s."""
    s2, s3 = s * s, s * s * s
    basis = np.array([2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2])
    deriv = np.array([6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s])
    return basis, deriv


@dataclass(frozen=True)
class Plan:
    """K rows; row k belongs to time t0 + k h. Arrays are in the project frame (ENU)."""

    t0: float
    h: float
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64] | None = None
    accelerations: NDArray[np.float64] | None = None

    def sample(self, t: float) -> Sample:
        """The plan at time t.

        Between rows: cubic Hermite on (p, v), which reproduces the planner's double integrator
        exactly (a constant-acceleration segment is a quadratic), and the row's acceleration held
        (zero-order hold, as the planner applies it). Without velocities: linear in position.
        Before t0: the first row. Past the last row: hold the last position, velocity and
        acceleration zero, the way a receiver holds an APT's last point.
        """
        k_last = len(self.positions) - 1
        tau = (t - self.t0) / self.h
        if abs(tau - round(tau)) < 1e-9:
            tau = float(round(tau))  # on a knot: its own row, not the previous one by rounding
        has_v, has_a = self.velocities is not None, self.accelerations is not None
        if tau >= k_last:
            zero = np.zeros(3)
            return Sample(
                self.positions[-1].copy(), zero if has_v else None, zero.copy() if has_a else None
            )
        k = max(0, int(np.floor(tau)))
        s = min(max(tau - k, 0.0), 1.0)
        p0, p1 = self.positions[k], self.positions[k + 1]
        accel = self.accelerations[k].copy() if self.accelerations is not None else None
        if self.velocities is None:
            return Sample(p0 + s * (p1 - p0), None, accel)
        v0, v1 = self.velocities[k] * self.h, self.velocities[k + 1] * self.h
        basis, deriv = _hermite(s)
        pos = basis[0] * p0 + basis[1] * v0 + basis[2] * p1 + basis[3] * v1
        vel = (deriv[0] * p0 + deriv[1] * v0 + deriv[2] * p1 + deriv[3] * v1) / self.h
        return Sample(pos, vel, accel)


def plan_rows(name: str, values: ArrayLike | None, k: int | None) -> NDArray[np.float64] | None:
    """`values` as (K, 3) finite float rows (K = `k` when given), or None; ValueError naming
    `name` otherwise."""
    if values is None:
        return None
    arr = np.array(values, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 1:
        raise ValueError(f"{name} must be (K, 3), got {arr.shape}")
    if k is not None and arr.shape[0] != k:
        raise ValueError(f"{name} has {arr.shape[0]} rows, positions have {k}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr
