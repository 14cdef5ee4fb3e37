"""The pure core of the MAVLink point-mass vehicle: plant, tracking controller, modes and arming.

No sockets and no MAVLink library here: the protocol layer decodes messages into calls on
`VehicleCore` and encodes its state into telemetry. Everything is in the vehicle's local NED frame
(as a flight controller sees the world) and in the caller's time `now` (seconds), so tests drive
it deterministically without a clock.

Plant: a double integrator (p' = v, v' = a) integrated in fixed sub-steps of at most 1/200 s, the
velocity clipped at v_max. Controller: a cascade that is a PD with acceleration feed-forward while
unsaturated,

    v_cmd = v_sp + kp (p_sp - p)        (clipped at v_max)
    a     = a_ff + kv (v_cmd - v)       (clipped at a_max)

i.e. a = a_ff + kv kp (p_sp - p) + kv (v_sp - v); the defaults kp = 1.5, kv = 6 give a critically
damped loop at 3 rad/s. Each axis uses whatever the setpoint gives for it (NaN = ignored): no
position -> no position term; no velocity -> v_sp = 0 when a position is given; only an
acceleration -> open-loop acceleration; nothing at all on an axis -> brake that axis.

Modes follow PX4 (custom_mode: main mode in bits 16-23, sub mode in bits 24-31) or ArduPilot
Copter (custom_mode = mode number). Only OFFBOARD / GUIDED track setpoints; every other supported
mode holds position (a point mass with no sticks holds). Like PX4, OFFBOARD (and arming in it) is
refused unless a setpoint arrived within `setpoint_timeout`, and when setpoints stop for longer
than that in OFFBOARD the vehicle fails safe to AUTO.LOITER (Hold): brake, then hold where it
stopped. ArduPilot stays in GUIDED and holds the same way until setpoints come back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum, IntEnum
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

GRAVITY = 9.80665
FORCE_DISARM_MAGIC = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (dis)arming
MAX_SUBSTEP = 1.0 / 200.0  # integration step bound (s): the brief asks for >= 100 Hz
HOLD_LATCH_SPEED = 0.05  # m/s per axis below which braking ends and the hold point is latched
DISARM_MAX_SPEED = 0.1  # m/s: faster than this counts as "flying", disarm refused unless forced


class MavResult(IntEnum):
    """MAV_RESULT values (MAVLink common), so the core stays free of the MAVLink library."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Autopilot(str, Enum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class Behaviour(Enum):
    HOLD = "hold"  # brake, then hold the point where the vehicle stopped
    TRACK = "track"  # follow external setpoints (OFFBOARD / GUIDED)


# MAV_MODE_FLAG bits used in HEARTBEAT.base_mode.
FLAG_CUSTOM_MODE = 1
FLAG_AUTO = 4
FLAG_GUIDED = 8
FLAG_STABILIZE = 16
FLAG_MANUAL_INPUT = 64
FLAG_SAFETY_ARMED = 128


@dataclass(frozen=True)
class FlightMode:
    name: str
    custom_mode: int
    behaviour: Behaviour
    base_flags: int  # the MAV_MODE_FLAGs this autopilot reports in the mode (armed flag aside)


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 packs main mode into bits 16-23 and sub mode into bits 24-31 of custom_mode."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


PX4_OFFBOARD_MAIN = 6
ARDUPILOT_GUIDED = 4

_STAB = FLAG_CUSTOM_MODE | FLAG_STABILIZE
_PX4_MODES = [
    FlightMode("MANUAL", px4_custom_mode(1), Behaviour.HOLD, _STAB | FLAG_MANUAL_INPUT),
    FlightMode("ALTCTL", px4_custom_mode(2), Behaviour.HOLD, _STAB | FLAG_MANUAL_INPUT),
    FlightMode("POSCTL", px4_custom_mode(3), Behaviour.HOLD, _STAB | FLAG_MANUAL_INPUT),
    FlightMode(
        "AUTO.LOITER", px4_custom_mode(4, 3), Behaviour.HOLD, _STAB | FLAG_AUTO | FLAG_GUIDED
    ),
    FlightMode(
        "OFFBOARD",
        px4_custom_mode(PX4_OFFBOARD_MAIN),
        Behaviour.TRACK,
        _STAB | FLAG_AUTO | FLAG_GUIDED,
    ),
    FlightMode("STABILIZED", px4_custom_mode(7), Behaviour.HOLD, _STAB | FLAG_MANUAL_INPUT),
]
_ARDUPILOT_MODES = [
    FlightMode("STABILIZE", 0, Behaviour.HOLD, _STAB | FLAG_MANUAL_INPUT),
    FlightMode("ALT_HOLD", 2, Behaviour.HOLD, _STAB | FLAG_MANUAL_INPUT),
    FlightMode("GUIDED", ARDUPILOT_GUIDED, Behaviour.TRACK, _STAB | FLAG_GUIDED),
    FlightMode("LOITER", 5, Behaviour.HOLD, _STAB | FLAG_MANUAL_INPUT),
    FlightMode("POSHOLD", 16, Behaviour.HOLD, _STAB | FLAG_MANUAL_INPUT),
    FlightMode("BRAKE", 17, Behaviour.HOLD, _STAB),
]
MODES: dict[Autopilot, dict[int, FlightMode]] = {
    Autopilot.PX4: {m.custom_mode: m for m in _PX4_MODES},
    Autopilot.ARDUPILOT: {m.custom_mode: m for m in _ARDUPILOT_MODES},
}
# PX4 boots into Hold without RC in SITL-like setups; ArduPilot Copter boots into STABILIZE.
INITIAL_MODE = {Autopilot.PX4: "AUTO.LOITER", Autopilot.ARDUPILOT: "STABILIZE"}
# Where each autopilot goes when offboard setpoints stop (PX4: Hold; ArduPilot stays in GUIDED).
FAILSAFE_MODE = {Autopilot.PX4: "AUTO.LOITER", Autopilot.ARDUPILOT: None}


def mode_by_name(autopilot: Autopilot, name: str) -> FlightMode:
    for mode in MODES[autopilot].values():
        if mode.name == name:
            return mode
    raise KeyError(f"{autopilot.value} has no mode {name!r}")


@dataclass(frozen=True)
class VehicleParams:
    v_max: float = 1.0  # m/s
    a_max: float = 2.0  # m/s^2
    kp: float = 1.5  # position gain (1/s), outer loop
    kv: float = 6.0  # velocity gain (1/s), inner loop
    # "box": per-axis limits, matching the planner's default limit_shape; "norm": Euclidean.
    limit_shape: Literal["box", "norm"] = "box"
    setpoint_timeout: float = 0.5  # s: PX4's offboard-signal window and loss timeout

    def __post_init__(self) -> None:
        if min(self.v_max, self.a_max, self.kp, self.kv, self.setpoint_timeout) <= 0:
            raise ValueError("v_max, a_max, kp, kv and setpoint_timeout must be > 0")
        if self.limit_shape not in ("box", "norm"):
            raise ValueError("limit_shape must be 'box' or 'norm'")


@dataclass
class Setpoint:
    """One decoded position target in NED; NaN marks an axis the sender asked to ignore."""

    position: NDArray[np.float64]
    velocity: NDArray[np.float64]
    acceleration: NDArray[np.float64]
    stamp: float


def _clip(vec: NDArray[np.float64], limit: float, shape: str) -> NDArray[np.float64]:
    if shape == "box":
        return np.clip(vec, -limit, limit)
    norm = float(np.linalg.norm(vec))
    return vec if norm <= limit else vec * (limit / norm)


def _as_target(values: ArrayLike | None) -> NDArray[np.float64]:
    if values is None:
        return np.full(3, np.nan)
    arr = np.asarray(values, dtype=float).reshape(3)
    return arr.copy()


@dataclass
class VehicleCore:
    """State machine plus plant. Call `step(dt, now)` with monotonically increasing `now`."""

    autopilot: Autopilot
    params: VehicleParams = field(default_factory=VehicleParams)
    start_ned: ArrayLike = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        self.autopilot = Autopilot(self.autopilot)
        self.position = np.asarray(self.start_ned, dtype=float).reshape(3).copy()
        self.velocity = np.zeros(3)
        self.acceleration = np.zeros(3)
        self.armed = False
        self.mode = mode_by_name(self.autopilot, INITIAL_MODE[self.autopilot])
        self.setpoint: Setpoint | None = None
        self.hold_point: NDArray[np.float64] | None = None  # None while braking into a hold
        self.holding_after_loss = False  # GUIDED-style hold after setpoint loss
        self.counters: dict[str, int] = {
            "setpoints_accepted": 0,
            "setpoints_ignored": 0,
            "failsafes": 0,
            "mode_changes": 0,
            "arms": 0,
            "disarms": 0,
            "steps": 0,
        }
        self.events: list[str] = []  # human-readable log of state changes, for STATUSTEXT

    # ----- inputs -----------------------------------------------------------------------------

    def offboard_signal(self, now: float) -> bool:
        """PX4's offboard signal: a setpoint arrived within the last setpoint_timeout."""
        return (
            self.setpoint is not None and now - self.setpoint.stamp <= self.params.setpoint_timeout
        )

    def handle_setpoint(
        self,
        now: float,
        position: ArrayLike | None = None,
        velocity: ArrayLike | None = None,
        acceleration: ArrayLike | None = None,
    ) -> bool:
        """Store a NED setpoint (NaN or None = ignored). False if this autopilot ignores it now.

        PX4 takes setpoints in any mode (they make up the offboard signal) and follows them only
        in OFFBOARD; ArduPilot Copter ignores them outside GUIDED.
        """
        if self.autopilot is Autopilot.ARDUPILOT and self.mode.behaviour is not Behaviour.TRACK:
            self.counters["setpoints_ignored"] += 1
            return False
        self.setpoint = Setpoint(
            _as_target(position), _as_target(velocity), _as_target(acceleration), now
        )
        if self.holding_after_loss:
            self.holding_after_loss = False
            self._event("setpoints resumed")
        self.counters["setpoints_accepted"] += 1
        return True

    def command_arm(self, now: float, arm: bool, force: bool = False) -> MavResult:
        """MAV_CMD_COMPONENT_ARM_DISARM. Re-arming an armed vehicle is accepted (idempotent)."""
        if arm == self.armed:
            return MavResult.ACCEPTED
        if arm:
            px4_offboard = (
                self.autopilot is Autopilot.PX4 and self.mode.behaviour is Behaviour.TRACK
            )
            if px4_offboard and not self.offboard_signal(now) and not force:
                self._event("arming denied: no offboard signal")
                return MavResult.TEMPORARILY_REJECTED
            self.armed = True
            self.counters["arms"] += 1
            self._enter_hold()
            self._event("armed")
            return MavResult.ACCEPTED
        moving = float(np.max(np.abs(self.velocity))) > DISARM_MAX_SPEED
        if moving and not force:
            self._event("disarm refused: vehicle is moving (flying)")
            return MavResult.DENIED if self.autopilot is Autopilot.PX4 else MavResult.FAILED
        self.armed = False
        self.velocity[:] = 0.0
        self.acceleration[:] = 0.0
        self.counters["disarms"] += 1
        self._event("disarmed")
        return MavResult.ACCEPTED

    def command_set_mode(self, now: float, base_mode: int, custom_mode: int) -> MavResult:
        """DO_SET_MODE / SET_MODE with the custom-mode flag; PX4 custom_mode is main<<16|sub<<24."""
        if not int(base_mode) & FLAG_CUSTOM_MODE:
            return MavResult.DENIED  # legacy base-mode-only switching is not modelled
        mode = MODES[self.autopilot].get(int(custom_mode))
        if mode is None:
            return MavResult.DENIED if self.autopilot is Autopilot.PX4 else MavResult.FAILED
        if mode == self.mode:
            return MavResult.ACCEPTED
        needs_signal = self.autopilot is Autopilot.PX4 and mode.behaviour is Behaviour.TRACK
        if needs_signal and not self.offboard_signal(now):
            self._event("OFFBOARD refused: no setpoints streaming")
            return MavResult.TEMPORARILY_REJECTED
        self._switch_mode(mode)
        return MavResult.ACCEPTED

    # ----- dynamics ---------------------------------------------------------------------------

    def step(self, dt: float, now: float) -> None:
        """Advance by dt seconds, ending at time `now`; failsafes are checked first."""
        if dt < 0:
            raise ValueError("dt must be >= 0")
        self._check_setpoint_loss(now)
        if not self.armed or dt == 0.0:
            return
        n = max(1, math.ceil(dt / MAX_SUBSTEP - 1e-9))
        h = dt / n
        for _ in range(n):
            self._substep(h)
        self.counters["steps"] += 1

    def attitude(self) -> tuple[float, float, float]:
        """Roll, pitch, yaw (rad) a quadrotor would need for the current acceleration (yaw 0).

        Thrust per unit mass is a - g (NED, gravity along +z): nose-down (negative) pitch
        accelerates north, right (positive) roll accelerates east.
        """
        up = GRAVITY - float(self.acceleration[2])  # thrust's upward component per unit mass
        if up <= 0.0:
            return 0.0, 0.0, 0.0  # commanded free fall or faster: attitude undefined, report level
        pitch = -math.atan2(float(self.acceleration[0]), up)
        roll = math.atan2(float(self.acceleration[1]), up)
        return roll, pitch, 0.0

    def heartbeat_fields(self) -> tuple[int, int, int]:
        """(base_mode, custom_mode, system_status) for HEARTBEAT; MAV_STATE STANDBY=3, ACTIVE=4."""
        base = self.mode.base_flags | (FLAG_SAFETY_ARMED if self.armed else 0)
        return base, self.mode.custom_mode, 4 if self.armed else 3

    # ----- internals --------------------------------------------------------------------------

    def _event(self, text: str) -> None:
        self.events.append(text)

    def _switch_mode(self, mode: FlightMode) -> None:
        self.mode = mode
        self.counters["mode_changes"] += 1
        self.holding_after_loss = False
        if mode.behaviour is Behaviour.HOLD:
            self._enter_hold()
        self._event(f"mode {mode.name}")

    def _enter_hold(self) -> None:
        self.hold_point = None  # brake first; latch the point once stopped

    def _check_setpoint_loss(self, now: float) -> None:
        if not (self.armed and self.mode.behaviour is Behaviour.TRACK):
            return
        if self.offboard_signal(now) or self.holding_after_loss:
            return
        self.counters["failsafes"] += 1
        target = FAILSAFE_MODE[self.autopilot]
        if target is not None:
            self._event("offboard setpoints lost: failsafe to Hold")
            self._switch_mode(mode_by_name(self.autopilot, target))
        else:
            self._event("guided setpoints lost: holding position")
            self.holding_after_loss = True
            self._enter_hold()

    def _hold_targets(self) -> tuple[NDArray[np.float64], ...]:
        nan = np.full(3, np.nan)
        if self.hold_point is None and float(np.max(np.abs(self.velocity))) < HOLD_LATCH_SPEED:
            # Braking alone (a = -kv v) would still travel v / kv: hold there, with no jerk back.
            self.hold_point = self.position + self.velocity / self.params.kv
        if self.hold_point is None:
            return nan, np.zeros(3), nan  # braking: velocity target zero
        return self.hold_point, np.zeros(3), nan

    def _targets(self) -> tuple[NDArray[np.float64], ...]:
        tracking = self.mode.behaviour is Behaviour.TRACK and not self.holding_after_loss
        if tracking and self.setpoint is not None:
            sp = self.setpoint
            return sp.position, sp.velocity, sp.acceleration
        return self._hold_targets()

    def _command(self) -> NDArray[np.float64]:
        p_sp, v_sp, a_sp = self._targets()
        has_p, has_v, has_a = ~np.isnan(p_sp), ~np.isnan(v_sp), ~np.isnan(a_sp)
        v_ff = np.where(has_v, np.nan_to_num(v_sp), 0.0)
        pos_term = np.where(has_p, self.params.kp * (np.nan_to_num(p_sp) - self.position), 0.0)
        # Axes with neither position nor velocity but an acceleration are open loop; axes with
        # nothing at all brake (velocity target zero).
        closed = has_p | has_v | ~has_a
        v_cmd = np.where(closed, v_ff + pos_term, 0.0)
        v_cmd = _clip(v_cmd, self.params.v_max, self.params.limit_shape)
        feedback = np.where(closed, self.params.kv * (v_cmd - self.velocity), 0.0)
        accel = np.where(has_a, np.nan_to_num(a_sp), 0.0) + feedback
        return _clip(accel, self.params.a_max, self.params.limit_shape)

    def _substep(self, h: float) -> None:
        accel = self._command()
        self.position = self.position + self.velocity * h + 0.5 * accel * h * h
        self.velocity = _clip(self.velocity + accel * h, self.params.v_max, self.params.limit_shape)
        self.acceleration = accel
