"""A polyline's corners rounded: the centreline `Tube.polyline` samples (tube_service.tube).

Every corner gets a circular fillet, of a radius a `FilletRule` picks at that corner: by default
1.5 x the tube's largest effective radius (less where the segments are short), or exactly the
scenario's `corner_radius`; a corner where no admissible radius fits is a TubeGeometryError that
names it. The points are spaced at about the tube's waypoint spacing.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from swarm_runtime.geometry import TubeGeometryError

# The radius of the fillet at waypoint i for a turn of `turn` rad with `room` m of straight on
# each side; raises TubeGeometryError when no radius is admissible there.
FilletRule = Callable[[int, float, float], float]


def default_fillet(rt_max: float) -> FilletRule:
    """1.5 x the largest effective radius, less where the segments are short, >= 1.02 x."""

    def radius_at(i: int, turn: float, room: float) -> float:
        half = math.tan(abs(turn) / 2.0)
        radius = min(1.5 * rt_max, room / half)
        if radius < 1.02 * rt_max:
            raise TubeGeometryError(
                f"the turn of {math.degrees(abs(turn)):.0f} deg at waypoint {i} is sharper than "
                f"the radius allows: a fillet of radius >= {1.02 * rt_max:.2f} m needs "
                f"{1.02 * rt_max * half:.2f} m of straight on each side, there is {room:.2f} m "
                "(the tube would fold: a U-turn tighter than the radius)"
            )
        return radius

    return radius_at


def requested_fillet(radius: float, cum_w: np.ndarray, effective: np.ndarray) -> FilletRule:
    """Exactly `radius` at every corner: it must fit the straights beside the corner and be
    larger than the effective radius along the fillet (the inner wall would fold otherwise)."""

    def radius_at(i: int, turn: float, room: float) -> float:
        half = math.tan(abs(turn) / 2.0)
        largest = room / half
        corner = f"waypoint {i} (a turn of {math.degrees(abs(turn)):.0f} deg)"
        if radius > largest * (1.0 + 1e-9):
            raise TubeGeometryError(
                f"corner_radius {radius:g} m does not fit the corner at {corner}: its fillet needs "
                f"{radius * half:.2f} m of straight on each side, there is {room:.2f} m; the "
                f"largest radius that fits there is {largest:.2f} m"
            )
        reach = radius * half  # arc length of the polyline the fillet replaces on each side
        stations = np.array([cum_w[i] - reach, cum_w[i], cum_w[i] + reach])
        inner = float(np.max(np.interp(stations, cum_w, effective)))
        if radius <= inner:
            fits = (
                f"use a corner_radius above {inner:.2f} m (the largest that fits there is "
                f"{largest:.2f} m)"
                if largest > inner
                else f"the largest radius that fits there is {largest:.2f} m, so no radius "
                "does: move the waypoints apart or make the tube narrower"
            )
            raise TubeGeometryError(
                f"corner_radius {radius:g} m at {corner} is not larger than the tube's effective "
                f"radius there ({inner:.2f} m, radius - r'_min/2): the tube would fold on the "
                f"inside of the turn; {fits}"
            )
        return radius

    return radius_at


def filleted(w: np.ndarray, spacing: float, fillet: FilletRule) -> np.ndarray:
    """Points along the polyline w with circular fillets at the corners, at about `spacing`."""
    seg = np.diff(w, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    d = seg / seg_len[:, None]
    pieces: list[np.ndarray] = []
    cursor = w[0]
    for i in range(1, w.shape[0] - 1):
        turn = math.atan2(_cross2(d[i - 1], d[i]), float(d[i - 1] @ d[i]))
        if abs(turn) < 1e-3:
            continue
        half = math.tan(abs(turn) / 2.0)
        room = min(
            seg_len[i - 1] * (1.0 if i == 1 else 0.5),
            seg_len[i] * (1.0 if i == len(d) - 1 else 0.5),
        )
        radius = fillet(i, turn, float(room))
        t_in, t_out = w[i] - radius * half * d[i - 1], w[i] + radius * half * d[i]
        pieces.append(_line(cursor, t_in, spacing))
        centre = t_in + radius * np.sign(turn) * np.array([-d[i - 1][1], d[i - 1][0]])
        a0 = math.atan2(*(t_in - centre)[::-1])
        k = max(2, math.ceil(radius * abs(turn) / spacing) + 1)
        th = a0 + np.linspace(0.0, turn, k)
        pieces.append(centre + radius * np.column_stack([np.cos(th), np.sin(th)]))
        cursor = t_out
    pieces.append(_line(cursor, w[-1], spacing))
    pts = np.concatenate(pieces)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
    return pts[keep]


def _line(a: np.ndarray, b: np.ndarray, spacing: float) -> np.ndarray:
    k = max(1, math.ceil(float(np.linalg.norm(b - a)) / spacing - 1e-9))
    return a + np.linspace(0.0, 1.0, k + 1)[:, None] * (b - a)


def _cross2(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def project_polyline(w: np.ndarray, cum: np.ndarray, q: np.ndarray) -> float:
    """Arc length along polyline w of the point closest to q."""
    a, d = w[:-1], np.diff(w, axis=0)
    dd = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", q - a, d) / dd, 0.0, 1.0)
    i = int(np.argmin(np.sum((a + t[:, None] * d - q) ** 2, axis=1)))
    return float(cum[i] + t[i] * math.sqrt(dd[i]))
