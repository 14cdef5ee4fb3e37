"""How the elastic tube's walls move over a look-ahead (tube_service.elastic.ElasticTube.motion):
the tube now and then, each waypoint's velocity, and the part of the tube a drifting hull may
be carried in (tube_service.hull.drifting_hull)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tube_service.tube import Tube, TubeGeometryError


@dataclass(frozen=True, eq=False)
class WallMotion:
    """How the tube moves over the next `lookahead` s, as `ElasticTube.ahead` predicts it: the
    tube now and then, and each waypoint's velocity (its offset rate along its nominal normal)."""

    now: Tube
    later: Tube
    lookahead: float
    nominal: Tube
    offsets: tuple[np.ndarray, np.ndarray]  # (n,) now and then, along the nominal normals

    @property
    def velocities(self) -> np.ndarray:
        """(n, 2) m/s per waypoint."""
        rate = (self.offsets[1] - self.offsets[0]) / self.lookahead
        return rate[:, None] * self.nominal.normals

    def velocity_at(self, station: float) -> np.ndarray:
        """(2,) the velocity of the tube's section at a station (fractional waypoint index)."""
        v = self.velocities
        i = np.arange(v.shape[0])
        return np.array([np.interp(station, i, v[:, k]) for k in (0, 1)])

    def reversed(self, reverse: Callable[[Tube], Tube]) -> WallMotion:
        """The same motion seen from the tube's end (`reverse`: Tube.reversed, or a cache of
        it): the waypoints in the opposite order and their offsets along the flipped normals,
        so every section moves as before."""
        o_now, o_then = self.offsets
        return WallMotion(
            reverse(self.now), reverse(self.later), self.lookahead, reverse(self.nominal),
            (-o_now[::-1], -o_then[::-1]),
        )  # fmt: skip

    def carried(self, drift: np.ndarray, extra: float = 0.0) -> Tube | None:
        """The part of the tube of now whose points, moved by drift * lookahead, are in the tube
        then: where the walls move with the drift it is the whole section, where they move
        otherwise it gives way by the difference (as ElasticTube.ahead does for drift 0). None
        if it would fold."""
        nom = self.nominal
        o_now, o_then = self.offsets
        back = o_then - (nom.normals @ np.asarray(drift, dtype=float)) * self.lookahead
        half = 0.5 * np.abs(back - o_now)
        mid = 0.5 * (back + o_now)
        radii = np.maximum(nom.radii - half - extra * (half > 1e-9), 1e-3)
        try:
            return Tube(
                nom.centreline + mid[:, None] * nom.normals, radii, nom.z_min, nom.z_max,
                nom.r_safe, self.now.version,
            )  # fmt: skip
        except TubeGeometryError:
            return None
