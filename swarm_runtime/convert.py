"""Between the wire structs (swarm_runtime.messages) and the numpy objects of the pure cores.

The structs hold plain lists and tuples of floats (msgspec encodes them directly); the cores work
on arrays and `swarm_runtime.geometry` objects. These helpers are the one place a hull, an APT or
a state changes form (the runners call them), so an empty hull stays (0, 2) on both sides.
"""

from __future__ import annotations

import numpy as np

from swarm_runtime.geometry import HullConstraint, ObstaclePath
from swarm_runtime.messages import AgentState, AptMsg, HullMsg, ObstacleNear


def hull_to_msg(
    h: HullConstraint,
    agent_id: int,
    stamp_ns: int,
    seq: int,
    exit_slot: np.ndarray | None = None,
) -> HullMsg:
    """Wire form of a HullConstraint (its `stamp` in seconds is carried by `stamp_ns`)."""
    return HullMsg(
        stamp_ns=stamp_ns,
        seq=seq,
        agent_id=agent_id,
        normals=np.asarray(h.A, dtype=float).reshape(-1, 2).tolist(),
        offsets=np.asarray(h.b, dtype=float).reshape(-1).tolist(),
        z_min=float(h.z_min),
        z_max=float(h.z_max),
        subgoal=tuple(np.asarray(h.subgoal, dtype=float).reshape(3).tolist()),
        tube_version=int(h.tube_version),
        outside=bool(h.outside),
        blocked=bool(h.blocked),
        is_final=bool(h.is_final),
        waiting=bool(h.waiting),
        vertices=np.asarray(h.vertices, dtype=float).reshape(-1, 2).tolist(),
        exit_slot=None if exit_slot is None else vec(exit_slot),  # type: ignore[arg-type]
        drift=vec(np.asarray(h.drift, dtype=float).reshape(2)),  # type: ignore[arg-type]
        drift_for=float(h.drift_for),
        valid_for=float(h.valid_for),
        wall_speed=float(h.wall_speed),
        obstacles=[
            ObstacleNear(
                obstacle_id=int(o.obstacle_id),
                radius=float(o.radius),
                t0_ns=round(o.t0 * 1e9),
                h=float(o.h),
                centres=np.asarray(o.centres, dtype=float).reshape(-1, 2).tolist(),
            )
            for o in h.obstacles
        ],
    )


def hull_from_msg(m: HullMsg) -> HullConstraint:
    """HullConstraint of a decoded HullMsg (arrays reshaped so an empty hull stays (0, 2))."""
    return HullConstraint(
        A=np.asarray(m.normals, dtype=float).reshape(-1, 2),
        b=np.asarray(m.offsets, dtype=float).reshape(-1),
        z_min=m.z_min,
        z_max=m.z_max,
        subgoal=np.asarray(m.subgoal, dtype=float),
        tube_version=m.tube_version,
        outside=m.outside,
        blocked=m.blocked,
        is_final=m.is_final,
        waiting=m.waiting,
        stamp=m.stamp_ns * 1e-9,
        vertices=np.asarray(m.vertices, dtype=float).reshape(-1, 2),
        drift=np.asarray(m.drift, dtype=float),
        drift_for=m.drift_for,
        valid_for=m.valid_for,
        wall_speed=m.wall_speed,
        obstacles=tuple(
            ObstaclePath(
                o.obstacle_id,
                o.radius,
                o.t0_ns * 1e-9,
                o.h,
                np.asarray(o.centres, dtype=float).reshape(-1, 2),
            )
            for o in m.obstacles
        ),
    )


def vec(a: np.ndarray | list[float] | tuple[float, ...]) -> tuple[float, ...]:
    """A numpy vector as the tuple of Python floats a struct field expects."""
    return tuple(np.asarray(a, dtype=float).reshape(-1).tolist())


def state_arrays(m: AgentState) -> tuple[np.ndarray, np.ndarray]:
    """(p, v) of an AgentState as float arrays of shape (3,)."""
    return np.asarray(m.p, dtype=float), np.asarray(m.vel, dtype=float)


def apt_points(m: AptMsg) -> np.ndarray:
    """The APT points as a (K, 3) array (K may be 0)."""
    return np.asarray(m.points, dtype=float).reshape(-1, 3)


def apt_to_msg(
    agent_id: int,
    points: np.ndarray,
    t0_ns: int,
    h: float,
    stamp_ns: int,
    seq: int,
    cooperative: bool = True,
    margin: float = 0.0,
    shortfalls: dict[int, np.ndarray] | None = None,
    subgoal: np.ndarray | None = None,
    subgoal_final: bool = False,
) -> AptMsg:
    """AptMsg from a (K, 3) array of predicted positions."""
    return AptMsg(
        stamp_ns=stamp_ns,
        seq=seq,
        agent_id=agent_id,
        t0_ns=t0_ns,
        h=float(h),
        points=np.asarray(points, dtype=float).reshape(-1, 3).tolist(),
        cooperative=cooperative,
        margin=float(margin),
        shortfalls={
            int(j): np.asarray(s, dtype=float).tolist() for j, s in (shortfalls or {}).items()
        },
        subgoal=None if subgoal is None else _vec3(subgoal),
        subgoal_final=bool(subgoal_final),
    )


def _vec3(v: np.ndarray) -> tuple[float, float, float]:
    x, y, z = np.asarray(v, dtype=float).reshape(3).tolist()
    return (x, y, z)
