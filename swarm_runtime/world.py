"""The world core: the agents' plants, motion-capture noise, moving obstacles and arrival.

A plain object with explicit state; `step(dt, commands)` advances it and returns what every process
may see. The plants are exact discretisations of the double integrator under a zero-order hold of
the last command, so any dt (the planning step, or finer in wall-clock runs) is exact. A
wall-clock command is a schedule (`InputSchedule`: the plan's inputs from a start time, one per
planning step): it takes effect at its start or, if it lands later, when it lands, and a step that
spans a change of input is integrated piecewise, so the plant flies what the plan said by time.
Measurement noise is drawn from one generator per agent seeded by (seed, agent id), so the noise
an agent sees does not depend on how many other agents there are or in which order they step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from swarm_runtime.config.scenario import Scenario
from swarm_runtime.convert import vec
from swarm_runtime.messages import AgentState, ObstacleMsg
from swarm_runtime.obstacles import Obstacle


def exact_step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Double integrator [p; v] under constant acceleration u for dt seconds (exact)."""
    p, v = x[:3], x[3:]
    return np.concatenate([p + dt * v + 0.5 * dt * dt * u, v + dt * u])


@dataclass(frozen=True)
class InputSchedule:
    """Inputs (n, 3) from `start`, input k over [start + k h, start + (k + 1) h), the last one
    held; after `valid_until` the vehicle brakes. One input with start -inf: a held command."""

    inputs: np.ndarray
    start: float = -math.inf
    h: float = math.inf
    valid_until: float = math.inf

    def at(self, t: float) -> np.ndarray:
        n = len(self.inputs)
        if n == 1:
            return self.inputs[0]
        k = math.floor((t - self.start) / self.h + 1e-9)
        return self.inputs[min(max(k, 0), n - 1)]

    def next_change(self, t: float) -> float:
        """The first time after t at which the input changes (inf if it never does)."""
        n = len(self.inputs)
        if n == 1:
            return math.inf
        k = math.floor((t - self.start) / self.h + 1e-9) + 1
        return self.start + k * self.h if 1 <= k < n else math.inf


def _brake(x: np.ndarray, dt: float, a_max: float) -> np.ndarray:
    """The flight controller's failsafe: brake to a hover within a_max, never overshooting."""
    return np.clip(-x[3:] / dt, -a_max, a_max)


def fly(
    x: np.ndarray, sched: InputSchedule, t: float, dt: float, a_max: float = math.inf
) -> np.ndarray:
    """x after dt from run time t on `sched`, piecewise where its input changes; braking (at
    most a_max, never overshooting) once it is no longer valid. One piece when nothing changes
    (then exactly `exact_step(x, u, dt)`)."""
    left = dt
    while True:
        change = sched.next_change(t)
        piece = left if change >= t + left - 1e-12 else change - t
        u = sched.at(t) if t < sched.valid_until - 1e-12 else _brake(x, piece, a_max)
        x = exact_step(x, u, piece)
        left -= piece
        if left <= 1e-12:
            return x
        t = change


@dataclass(frozen=True)
class WorldSnapshot:
    """What the world publishes after a step: truth for metrics, measurements for agents."""

    t: float
    truth: dict[int, np.ndarray]  # (6,) true [p; v]
    measured: dict[int, np.ndarray]  # (6,) what the agent sees
    arrived: frozenset[int]
    newly_arrived: tuple[int, ...]
    obstacles: tuple[Obstacle, ...]


def set_exit(
    slots: dict[int, np.ndarray], agent_id: int, slot: Sequence[float] | np.ndarray
) -> None:
    """Where an agent is to arrive from now on (the tube service hands exit slots out,
    tube_service.exits). Misshapen or non-finite slots and unknown agents are ignored."""
    arr = np.asarray(slot, dtype=float)
    if agent_id in slots and arr.shape == (3,) and np.all(np.isfinite(arr)):
        slots[agent_id] = arr.copy()


@dataclass
class World:
    """Plants, noise, obstacles and arrival detection for a whole swarm."""

    initial: Mapping[int, np.ndarray]  # (6,) initial [p; v] per agent
    exit_slots: dict[int, np.ndarray]  # (3,) per agent, updated by set_exit
    obstacles: Sequence[Obstacle] = ()
    sigma: float = 0.0  # position noise standard deviation (m)
    seed: int = 0
    arrival_tolerance: float = 0.15
    a_max: float = float("inf")  # braking authority when a command expires
    t: float = 0.0
    _x: dict[int, np.ndarray] = field(init=False)
    _u: dict[int, InputSchedule] = field(init=False)
    # A schedule that takes effect later (its start, or when it landed): at most a few.
    _pending: dict[int, list[tuple[float, InputSchedule]]] = field(init=False)
    late_commands: dict[int, int] = field(init=False)  # landed after their start
    late_by: list[float] = field(init=False)  # how late (s), each late command
    _rng: dict[int, np.random.Generator] = field(init=False)
    _arrived_at: dict[int, float] = field(init=False)

    def __post_init__(self) -> None:
        self._x = {i: np.asarray(x, dtype=float).copy() for i, x in self.initial.items()}
        self._u = {i: InputSchedule(np.zeros((1, 3))) for i in self._x}
        self._pending = {i: [] for i in self._x}
        self.late_commands = {i: 0 for i in self._x}
        self.late_by = []
        self._rng = {i: np.random.default_rng([self.seed, i]) for i in self._x}
        self._arrived_at = {}
        self.exit_slots = {i: np.asarray(e, dtype=float).copy() for i, e in self.exit_slots.items()}
        self._check_arrivals()

    @property
    def agent_ids(self) -> list[int]:
        return sorted(self._x)

    @property
    def arrival_times(self) -> dict[int, float]:
        return dict(self._arrived_at)

    def set_command(self, agent_id: int, u: np.ndarray, valid_until: float = float("inf")) -> None:
        """Latch a command; it is held (zero-order) until the next one or until `valid_until`,
        after which the vehicle brakes to a hover (its flight controller's failsafe).
        Non-finite commands are refused."""
        u = np.asarray(u, dtype=float)
        if u.shape == (3,) and np.all(np.isfinite(u)) and agent_id in self._x:
            self._u[agent_id] = InputSchedule(u.reshape(1, 3).copy(), valid_until=valid_until)
            self._pending[agent_id].clear()

    def schedule_command(
        self,
        agent_id: int,
        inputs: np.ndarray,
        start: float,
        h: float,
        valid_until: float,
        landed: float,
    ) -> None:
        """A plan's inputs from `start` (one per step h), as a vehicle gets them: in effect from
        `start`, or from `landed` (the run time it arrived) if that is later, when it counts as
        late. Replaces what was due from then on; refused if not finite (n, 3)."""
        u = np.asarray(inputs, dtype=float)
        ok = u.ndim == 2 and u.shape[0] >= 1 and u.shape[1] == 3 and np.all(np.isfinite(u))
        if not (ok and agent_id in self._x and math.isfinite(start) and h > 0):
            return
        if landed > start + 1e-9:
            self.late_commands[agent_id] += 1
            self.late_by.append(landed - start)
        due = max(start, landed)
        pending = [(t, p) for t, p in self._pending[agent_id] if t < due]
        sched = InputSchedule(u.copy(), start=start, h=h, valid_until=valid_until)
        self._pending[agent_id] = [*pending, (due, sched)]

    def commanded(self, agent_id: int, t: float | None = None) -> np.ndarray:
        """The input the plant of `agent_id` flies at run time t (default: now) as far as it
        has been told: the schedule due by then (before braking on expiry)."""
        t = self.t if t is None else t
        sched = self._u[agent_id]
        for due, pending in self._pending[agent_id]:
            if due <= t + 1e-12:
                sched = pending
        return sched.at(t).copy()

    def set_exit(self, agent_id: int, slot: Sequence[float] | np.ndarray) -> None:
        set_exit(self.exit_slots, agent_id, slot)

    def _advance(self, i: int, x: np.ndarray, dt: float) -> np.ndarray:
        """x after dt from self.t: each schedule takes effect when it is due, and in between the
        plant flies the one in effect (`fly`)."""
        pending = self._pending[i]
        t, left = self.t, dt
        while True:
            while pending and pending[0][0] <= t + 1e-12:
                self._u[i] = pending.pop(0)[1]
            piece = left
            if pending and pending[0][0] < t + left - 1e-12:
                piece = pending[0][0] - t
            x = fly(x, self._u[i], t, piece, self.a_max)
            left -= piece
            if left <= 1e-12:
                return x
            t += piece

    def step(
        self,
        dt: float,
        commands: Mapping[int, np.ndarray] | None = None,
        t_next: float | None = None,
    ) -> WorldSnapshot:
        """Advance dt seconds; `t_next` sets the new time exactly (a lockstep tick time) instead
        of accumulating dt, so every process agrees on it to the bit."""
        for i, u in (commands or {}).items():
            self.set_command(i, u)
        for i, x in self._x.items():
            self._x[i] = self._advance(i, x, dt)
        self.t = self.t + dt if t_next is None else t_next
        return self.snapshot(self._check_arrivals())

    def snapshot(self, newly: tuple[int, ...] = ()) -> WorldSnapshot:
        truth = {i: x.copy() for i, x in self._x.items()}
        return WorldSnapshot(
            t=self.t,
            truth=truth,
            measured={i: self._measure(i, x) for i, x in truth.items()},
            arrived=frozenset(self._arrived_at),
            newly_arrived=newly,
            obstacles=tuple(self.obstacles),
        )

    def _measure(self, agent_id: int, x: np.ndarray) -> np.ndarray:
        if self.sigma <= 0:
            return x
        noisy = x.copy()
        noisy[:3] += self._rng[agent_id].normal(0.0, self.sigma, 3)
        return noisy

    def _check_arrivals(self) -> tuple[int, ...]:
        newly = []
        for i, x in self._x.items():
            if i in self._arrived_at:
                continue
            if np.linalg.norm(x[:3] - self.exit_slots[i]) <= self.arrival_tolerance:
                self._arrived_at[i] = self.t
                newly.append(i)
        return tuple(newly)


# --- from a scenario, and to messages ------------------------------------------------------------


def obstacles_from_scenario(s: Scenario) -> list[Obstacle]:
    return [
        Obstacle(
            obstacle_id=o.id,
            shape=o.shape,
            size=o.size,
            height=o.height,
            heading=o.heading,
            path=np.asarray(o.path, dtype=float),
            velocity=o.velocity,
            speed=o.speed,
            t_start=o.t_start,
        )
        for o in s.obstacles
    ]


def world_from_scenario(s: Scenario) -> World:
    """The world of an explicit scenario (every agent has a start and an exit slot)."""
    starts = {a.id: a.start for a in s.agents if a.start is not None}
    exits = {a.id: a.exit for a in s.agents if a.exit is not None}
    if len(starts) != s.swarm.agents or len(exits) != s.swarm.agents:
        raise ValueError("the world needs an explicit scenario: start and exit for every agent")
    return World(
        initial={i: np.array([*p, 0.0, 0.0, 0.0]) for i, p in starts.items()},
        exit_slots={i: np.asarray(e, dtype=float) for i, e in exits.items()},
        obstacles=obstacles_from_scenario(s),
        sigma=s.planner.sigma if s.run.noise else 0.0,
        seed=s.run.seed,
        arrival_tolerance=s.run.arrival_tolerance,
        a_max=s.planner.a_max,
    )


def state_msg(
    i: int, x: np.ndarray, t_ns: int, seq: int, landed: tuple[int, int] = (0, 0)
) -> AgentState:
    """`landed`: (seq, response ns) of the agent's newest command the vehicle has taken."""
    return AgentState(
        stamp_ns=t_ns, seq=seq, agent_id=i, p=vec(x[:3]), vel=vec(x[3:]),  # type: ignore[arg-type]
        cmd_seq=landed[0], cmd_response_ns=landed[1],
    )  # fmt: skip


def obstacle_msg(o: Obstacle, t: float, t_ns: int, seq: int) -> ObstacleMsg:
    return ObstacleMsg(
        stamp_ns=t_ns,
        seq=seq,
        obstacle_id=o.obstacle_id,
        shape=o.shape,
        size=o.size,
        height=o.height,
        heading=o.heading,
        position=vec(o.position_at(t)),  # type: ignore[arg-type]
        velocity=vec(o.velocity_at(t)),  # type: ignore[arg-type]
    )
