"""MAVLink 2 around the vehicle core: decode commands and setpoints, schedule telemetry.

What a ground station or an offboard computer sees: HEARTBEAT (QUADROTOR, PX4 or ArduPilot
custom modes), SYS_STATUS with every sensor present, enabled and healthy, EXTENDED_SYS_STATE,
LOCAL_POSITION_NED and ATTITUDE at 30 Hz (rates settable with MAV_CMD_SET_MESSAGE_INTERVAL),
COMMAND_ACK for every COMMAND_LONG / COMMAND_INT addressed to it, STATUSTEXT for state changes.
Frames other than MAV_FRAME_LOCAL_NED and force setpoints are refused and counted, not guessed.
"""

from __future__ import annotations

import math
import select
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.vehicles.frames import TargetFields, decode_type_mask
from agents.vehicles.mavlink_bridge import mavlink2
from tools.mavlink_vehicle.vehicle import (
    FORCE_DISARM_MAGIC,
    Autopilot,
    MavResult,
    VehicleCore,
    px4_custom_mode,
)

mav = mavlink2()

# Streams the vehicle can produce, with their default intervals (s).
DEFAULT_INTERVALS: dict[int, float] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 30.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 1.0 / 30.0,
}
MIN_INTERVAL = 1.0 / 200.0  # faster requests are served at the loop's top rate
MAX_WAIT = 0.02  # s: the serve loop wakes at least this often so the plant keeps integrating

_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
)
_CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
# Version words as the autopilots report them (major, minor, patch, FIRMWARE_VERSION_TYPE_OFFICIAL).
_SW_VERSION = {Autopilot.PX4: (1, 15, 0), Autopilot.ARDUPILOT: (4, 5, 0)}
_AUTOPILOT_ID = {
    Autopilot.PX4: mav.MAV_AUTOPILOT_PX4,
    Autopilot.ARDUPILOT: mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
}

CommandResult = tuple[MavResult, Callable[[], None] | None]


def _version_word(major: int, minor: int, patch: int) -> int:
    return (major << 24) | (minor << 16) | (patch << 8) | 0xFF


@dataclass
class MavlinkVehicle:
    """One vehicle on one MAVLink connection (a pymavlink mavfile), driven by `pump(now)`."""

    conn: Any  # pymavlink.mavutil.mavfile
    core: VehicleCore
    system_id: int
    component_id: int = 1
    boot_time: float = 0.0
    intervals: dict[int, float | None] = field(default_factory=lambda: dict(DEFAULT_INTERVALS))

    def __post_init__(self) -> None:
        self.next_due: dict[int, float] = {m: self.boot_time for m in self.intervals}
        self.last_step: float | None = None
        self.counters: dict[str, int] = {
            "commands": 0,
            "acks": 0,
            "unsupported_commands": 0,
            "setpoints_received": 0,
            "setpoints_rejected": 0,
            "not_for_us": 0,
            "bad_data": 0,
            "messages_sent": 0,
        }
        self._events_sent = 0
        self._known_clients = 0
        self._handlers: dict[str, Callable[[Any, float], None]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
        }
        self._commands: dict[int, Callable[[list[float], float], CommandResult]] = {
            mav.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mav.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mav.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mav.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
            mav.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
        }
        self._senders: dict[int, Callable[[float], None]] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self.send_heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_extended_sys_state,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._send_local_position,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._send_attitude,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
        }

    # ----- the loop ---------------------------------------------------------------------------

    def pump(self, now: float) -> None:
        """Handle what arrived, advance the plant to `now`, send what is due."""
        self.drain(now)
        self._greet_new_clients(now)
        dt = 0.0 if self.last_step is None else max(0.0, now - self.last_step)
        self.core.step(dt, now)
        self.last_step = now
        self._send_events()
        self.send_due(now)

    def serve(self, clock: Callable[[], float], stop: Callable[[], bool]) -> None:
        """Run until `stop()`: sleep on the socket until a message or the next telemetry is due."""
        while not stop():
            now = clock()
            wait = min(MAX_WAIT, max(0.0, self.next_wakeup() - now))
            fd = self.conn.fd if getattr(self.conn, "fd", None) is not None else self.conn.port
            select.select([fd], [], [], wait)
            self.pump(clock())

    def _greet_new_clients(self, now: float) -> None:
        """Heartbeat at once when a new peer appears, so it need not wait up to a second.

        A `udpin` link only learns where to send when a peer first speaks to it.
        """
        clients = len(getattr(self.conn, "clients", ()))
        if clients > self._known_clients:
            self.send_heartbeat(now)
        self._known_clients = clients

    def drain(self, now: float, limit: int = 1000) -> None:
        for _ in range(limit):
            msg = self.conn.recv_msg()
            if msg is None:
                if not _readable(self.conn):
                    return
                continue
            self.handle(msg, now)

    def handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counters["bad_data"] += 1
            return
        handler = self._handlers.get(kind)
        if handler is not None:
            handler(msg, now)

    # ----- telemetry --------------------------------------------------------------------------

    def next_wakeup(self) -> float:
        due = [self.next_due[m] for m, iv in self.intervals.items() if iv is not None]
        return min(due) if due else math.inf

    def send_due(self, now: float) -> None:
        for msg_id, interval in self.intervals.items():
            if interval is None or now < self.next_due[msg_id]:
                continue
            self._senders[msg_id](now)
            nxt = self.next_due[msg_id] + interval
            self.next_due[msg_id] = nxt if nxt > now else now + interval  # no catch-up bursts

    def time_boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self.boot_time) * 1000.0) & 0xFFFFFFFF

    def send_heartbeat(self, now: float) -> None:
        base_mode, custom_mode, status = self.core.heartbeat_fields()
        autopilot = _AUTOPILOT_ID[self.core.autopilot]
        self.conn.mav.heartbeat_send(
            mav.MAV_TYPE_QUADROTOR, autopilot, base_mode, custom_mode, status, 3
        )
        self._sent()

    def _send_sys_status(self, now: float) -> None:
        # load 10 %, 16.0 V, current unknown (-1), 100 % battery, no comm errors.
        self.conn.mav.sys_status_send(
            _SENSORS, _SENSORS, _SENSORS, 100, 16000, -1, 100, 0, 0, 0, 0, 0, 0
        )
        self._sent()

    def _send_extended_sys_state(self, now: float) -> None:
        landed = mav.MAV_LANDED_STATE_IN_AIR if self.core.armed else mav.MAV_LANDED_STATE_ON_GROUND
        self.conn.mav.extended_sys_state_send(mav.MAV_VTOL_STATE_UNDEFINED, landed)
        self._sent()

    def _send_local_position(self, now: float) -> None:
        p, v = self.core.position, self.core.velocity
        self.conn.mav.local_position_ned_send(
            self.time_boot_ms(now), *map(float, p), *map(float, v)
        )
        self._sent()

    def _send_attitude(self, now: float) -> None:
        roll, pitch, yaw = self.core.attitude()
        self.conn.mav.attitude_send(self.time_boot_ms(now), roll, pitch, yaw, 0.0, 0.0, 0.0)
        self._sent()

    def _send_autopilot_version(self, now: float) -> None:
        word = _version_word(*_SW_VERSION[self.core.autopilot])
        self.conn.mav.autopilot_version_send(
            _CAPABILITIES,
            word,
            word,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            0x5457000000000000 | self.system_id,  # "TW" + system id: unique per vehicle
        )
        self._sent()

    def _send_events(self) -> None:
        for text in self.core.events[self._events_sent :]:
            severity = mav.MAV_SEVERITY_WARNING if "refused" in text or "lost" in text else 6
            self.conn.mav.statustext_send(severity, text.encode()[:50])
            self._sent()
        self._events_sent = len(self.core.events)

    def _sent(self) -> None:
        self.counters["messages_sent"] += 1

    # ----- inbound ----------------------------------------------------------------------------

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        ok_sys = target_system in (0, self.system_id)
        ok_comp = target_component is None or target_component in (0, self.component_id)
        if not (ok_sys and ok_comp):
            self.counters["not_for_us"] += 1
        return ok_sys and ok_comp

    def _on_command_long(self, msg: Any, now: float) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            params = [msg.param1, msg.param2, msg.param3, msg.param4]
            self._run_command(msg, msg.command, params, now)

    def _on_command_int(self, msg: Any, now: float) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            params = [msg.param1, msg.param2, msg.param3, msg.param4]
            self._run_command(msg, msg.command, params, now)

    def _run_command(self, msg: Any, command: int, params: list[float], now: float) -> None:
        self.counters["commands"] += 1
        handler = self._commands.get(command)
        if handler is None:
            self.counters["unsupported_commands"] += 1
            result, then = MavResult.UNSUPPORTED, None
        else:
            result, then = handler(params, now)
        self._ack(msg, command, result)
        if then is not None and result == MavResult.ACCEPTED:
            then()  # e.g. the requested message, sent after its ACK as PX4 does

    def _ack(self, msg: Any, command: int, result: MavResult) -> None:
        self.conn.mav.command_ack_send(
            command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        self.counters["acks"] += 1
        self._sent()

    def _on_set_mode(self, msg: Any, now: float) -> None:
        if not self._for_us(msg.target_system):
            return
        result = self.core.command_set_mode(now, msg.base_mode, msg.custom_mode)
        # ArduPilot acknowledges SET_MODE with the message id; PX4 turns it into DO_SET_MODE.
        ack_id = 11 if self.core.autopilot is Autopilot.ARDUPILOT else mav.MAV_CMD_DO_SET_MODE
        self._ack(msg, ack_id, result)

    def _on_setpoint(self, msg: Any, now: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        self.counters["setpoints_received"] += 1
        fields = decode_type_mask(msg.type_mask)
        if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED or fields.force:
            self.counters["setpoints_rejected"] += 1
            return
        position, velocity, accel = _masked(msg, fields)
        if not self.core.handle_setpoint(now, position, velocity, accel):
            self.counters["setpoints_rejected"] += 1

    # ----- commands ---------------------------------------------------------------------------

    def _cmd_arm(self, params: list[float], now: float) -> CommandResult:
        if params[0] not in (0.0, 1.0):
            return MavResult.DENIED, None
        force = math.isclose(params[1], FORCE_DISARM_MAGIC)
        return self.core.command_arm(now, params[0] == 1.0, force), None

    def _cmd_set_mode(self, params: list[float], now: float) -> CommandResult:
        base_mode, main = int(params[0]), int(params[1])
        if self.core.autopilot is Autopilot.PX4:
            custom = px4_custom_mode(main, int(params[2]))
        else:
            custom = main
        return self.core.command_set_mode(now, base_mode, custom), None

    def _cmd_set_interval(self, params: list[float], now: float) -> CommandResult:
        msg_id, interval_us = int(params[0]), params[1]
        if msg_id not in DEFAULT_INTERVALS:
            return MavResult.DENIED, None
        if interval_us < 0:
            self.intervals[msg_id] = None
        elif interval_us == 0:
            self.intervals[msg_id] = DEFAULT_INTERVALS[msg_id]
        else:
            self.intervals[msg_id] = max(MIN_INTERVAL, interval_us * 1e-6)
        self.next_due[msg_id] = now
        return MavResult.ACCEPTED, None

    def _cmd_get_interval(self, params: list[float], now: float) -> CommandResult:
        msg_id = int(params[0])
        if msg_id not in DEFAULT_INTERVALS:
            return MavResult.DENIED, None
        interval = self.intervals[msg_id]
        value = -1 if interval is None else round(interval * 1e6)
        return MavResult.ACCEPTED, lambda: self.conn.mav.message_interval_send(msg_id, value)

    def _cmd_request_message(self, params: list[float], now: float) -> CommandResult:
        sender = self._senders.get(int(params[0]))
        if sender is None:
            return MavResult.DENIED, None
        return MavResult.ACCEPTED, lambda: sender(now)

    def _cmd_capabilities(self, params: list[float], now: float) -> CommandResult:
        if params[0] != 1.0:
            return MavResult.DENIED, None
        return MavResult.ACCEPTED, lambda: self._send_autopilot_version(now)


def _masked(msg: Any, fields: TargetFields) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The setpoint's vectors with ignored axes as NaN."""

    def pick(values: tuple[float, float, float], used: tuple[bool, bool, bool]) -> np.ndarray:
        return np.array([v if u else np.nan for v, u in zip(values, used, strict=True)])

    return (
        pick((msg.x, msg.y, msg.z), fields.position),
        pick((msg.vx, msg.vy, msg.vz), fields.velocity),
        pick((msg.afx, msg.afy, msg.afz), fields.acceleration),
    )


def _readable(conn: Any) -> bool:
    """True when the socket still holds datagrams (recv_msg returns None for partial data)."""
    port = getattr(conn, "port", None)
    if port is None:
        return False
    ready, _, _ = select.select([port], [], [], 0.0)
    return bool(ready)
