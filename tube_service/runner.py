"""The tube service as a function of messages: (states, obstacles) -> (hulls, tube state).

Like agents.runner, the one place that converts between the tube core's numpy values and the
wire structs, shared by the one-process simulation and the tube service process.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swarm_runtime.convert import hull_to_msg
from swarm_runtime.messages import AgentState, HullMsg, ObstacleMsg, TubeState
from swarm_runtime.obstacles import Obstacle
from tube_service.tube import Tube

if TYPE_CHECKING:  # annotations only: the log tools convert messages without the core's scipy
    from tube_service.core import TubeServiceCore, TubeUpdate

TUBE_STATE_EVERY = 5  # steps between tube/state messages when the tube does not change


def obstacle_from_msg(m: ObstacleMsg, t: float) -> Obstacle:
    """The obstacle as reported at time t, extrapolated at constant velocity from there."""
    return Obstacle(
        obstacle_id=m.obstacle_id,
        shape=m.shape,
        size=m.size,
        height=m.height,
        heading=m.heading,
        path=np.array([m.position]),
        velocity=m.velocity,
        t_start=t,
    )


def tube_state_msg(
    tube: Tube, blocked: Sequence[tuple[float, float]], t_ns: int, seq: int
) -> TubeState:
    return TubeState(
        stamp_ns=t_ns,
        seq=seq,
        version=tube.version,
        centreline=tube.centreline.tolist(),
        radii=tube.radii.tolist(),
        z_min=tube.z_min,
        z_max=tube.z_max,
        r_safe=tube.r_safe,
        blocked=[(float(a), float(b)) for a, b in blocked],
    )


def tube_from_msg(m: TubeState) -> Tube:
    return Tube(
        centreline=np.asarray(m.centreline, dtype=float),
        radii=np.asarray(m.radii, dtype=float),
        z_min=m.z_min,
        z_max=m.z_max,
        r_safe=m.r_safe,
        version=m.version,
    )


@dataclass(frozen=True)
class TubeOutput:
    hulls: dict[int, HullMsg]
    tube_state: TubeState | None  # None when there is nothing new to say
    update: TubeUpdate


class TubeRunner:
    def __init__(self, core: TubeServiceCore) -> None:
        self.core = core
        self.steps = 0
        self.tube_seq = 0
        self._last_version: int | None = None

    def step(
        self,
        t_ns: int,
        dt: float,
        states: Mapping[int, AgentState],
        obstacles: Sequence[ObstacleMsg],
        late: float = 0.0,
    ) -> TubeOutput:
        """`late`: how much later than its period this update came (TubeServiceCore.step)."""
        t = t_ns * 1e-9
        positions = {i: np.asarray(m.p, dtype=float) for i, m in sorted(states.items())}
        seen = [obstacle_from_msg(o, t) for o in sorted(obstacles, key=lambda o: o.obstacle_id)]
        update = self.core.step(t, dt, positions, seen, late)
        self.steps += 1
        hulls = {
            i: hull_to_msg(h, i, t_ns, self.steps, update.exits.get(i))
            for i, h in sorted(update.hulls.items())
        }
        tube_state = None
        if update.tube.version != self._last_version or self.steps % TUBE_STATE_EVERY == 1:
            self._last_version = update.tube.version
            self.tube_seq += 1
            tube_state = tube_state_msg(update.tube, update.blocked, t_ns, self.tube_seq)
        return TubeOutput(hulls=hulls, tube_state=tube_state, update=update)
