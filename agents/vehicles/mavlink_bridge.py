"""The agent's link to its own flight controller over MAVLink 2 (PX4 offboard or ArduPilot guided).

An agent process uses this instead of the world's plant: it hands the bridge its plan (K rows of
position, velocity, acceleration in the project frame), calls `poll(now)` often, and reads its
state from `state()`. The bridge streams the plan sampled at 30 Hz as SET_POSITION_TARGET_LOCAL_NED,
as the paper's hardware runs did with a 30 Hz low-level loop tracking the plan.

Connection URL per agent (the PX4 multi-vehicle SITL convention): agent i (0-based) talks to UDP
port 14540 + i, where its vehicle listens (`udpin:127.0.0.1:14540+i` on the vehicle side), and
the vehicle's system id is i + 1. A URL may be a template with `{port}` (14540 + i), `{id}` (i)
and `{sysid}` (i + 1); the default is `udpout:127.0.0.1:{port}`.

Clocks: `poll(now)` samples the plan at `now` in the caller's (run) clock; link liveness, the
setpoint rate and telemetry ages use the wall clock (`clock`, monotonic by default), because a
MAVLink link is real time whatever the run clock does.

Liveness: `healthy` is False when nothing at all (heartbeat or telemetry) has come from the
vehicle for `heartbeat_timeout`. Counting only heartbeats would make a 1 s timeout flicker
against a 1 Hz heartbeat, while the 30 Hz telemetry stream detects a dead vehicle just as fast.
A vehicle that sends telemetry but no heartbeat for 3 heartbeat periods also counts as unhealthy.
"""

from __future__ import annotations

import os
import select
import time
from collections import deque
from collections.abc import Callable
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents.vehicles.frames import enu_to_ned, state_ned_to_enu, type_mask
from agents.vehicles.setpoints import Plan, Sample, plan_rows

BASE_PORT = 14540
DEFAULT_URL_TEMPLATE = "udpout:127.0.0.1:{port}"
SETPOINT_RATE = 30.0  # Hz, the paper's low-level loop
HEARTBEAT_PERIOD = 1.0  # s, ours and the autopilots'
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
PX4_OFFBOARD = (1.0, 6.0, 0.0)  # DO_SET_MODE params: custom-mode flag, main mode, sub mode
ARDUPILOT_GUIDED = (1.0, 4.0, 0.0)


def mavlink2() -> ModuleType:
    """The MAVLink 2 `common` dialect module, with pymavlink's global dialect set to match.

    pymavlink picks v1 or v2 from the MAVLINK20 environment variable when a dialect is loaded, and
    connections take the dialect current when they are opened, so set both before opening any.
    """
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if mavutil.current_dialect != "common" or "v20" not in mavutil.mavlink.__name__:
        mavutil.set_dialect("common")
    return mavutil.mavlink


def open_mavlink2(url: str, source_system: int, source_component: int) -> Any:
    """A pymavlink connection speaking MAVLink 2 (common dialect), e.g. 'udpin:127.0.0.1:14540'."""
    mavlink2()
    from pymavlink import mavutil

    return mavutil.mavlink_connection(
        url, source_system=source_system, source_component=source_component, dialect="common"
    )


def vehicle_url(agent_id: int, template: str = DEFAULT_URL_TEMPLATE) -> str:
    """The agent's link URL: `template` with {port} = 14540 + id, {id}, {sysid} = id + 1."""
    if agent_id < 0:
        raise ValueError("agent_id must be >= 0")
    return template.format(port=BASE_PORT + agent_id, id=agent_id, sysid=agent_id + 1)


def vehicle_system_id(agent_id: int) -> int:
    """PX4 SITL instance i runs with MAV_SYS_ID = i + 1 (system id 0 means broadcast)."""
    return agent_id + 1


class MavlinkBridgeError(RuntimeError):
    """A MAVLink link or vehicle did not do what the bridge needs."""


class MavlinkTimeout(MavlinkBridgeError, TimeoutError):
    """Nothing (or not the expected answer) arrived in time."""


class MavlinkCommandRefused(MavlinkBridgeError):
    def __init__(self, command: int, result: int, detail: str = "") -> None:
        self.command, self.result = command, result
        super().__init__(f"command {command} refused with MAV_RESULT {result}{detail}")


class MavlinkBridge:
    """The agent side of one MAVLink vehicle link. Not thread-safe: call it from one loop."""

    def __init__(
        self,
        url: str,
        agent_id: int,
        autopilot_hint: str | None = None,
        heartbeat_timeout: float = 1.0,
        *,
        system_id: int | None = None,
        setpoint_rate: float = SETPOINT_RATE,
        source_system: int = 255,
        source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        clock: Callable[[], float] = time.monotonic,
        run_clock: Callable[[], float] | None = None,
    ) -> None:
        """url: a URL or a template ({port}, {id}, {sysid}, see `vehicle_url`).

        system_id: the vehicle to talk to; None takes the first autopilot heard on the link (one
        link per vehicle is the convention). autopilot_hint ('px4' / 'ardupilot') decides only
        when the heartbeat names neither. run_clock: the time passed to the plan while the
        blocking calls (start_offboard) stream; defaults to `clock`.
        """
        if autopilot_hint not in (None, "px4", "ardupilot"):
            raise ValueError("autopilot_hint must be 'px4', 'ardupilot' or None")
        if heartbeat_timeout <= 0 or setpoint_rate <= 0:
            raise ValueError("heartbeat_timeout and setpoint_rate must be > 0")
        self.url = vehicle_url(agent_id, url) if "{" in url else url
        self.agent_id = agent_id
        self.autopilot_hint = autopilot_hint
        self.heartbeat_timeout = heartbeat_timeout
        self.system_id = system_id
        self.setpoint_period = 1.0 / setpoint_rate
        self._source = (source_system, source_component)
        self._clock = clock
        self._run_clock = run_clock or clock
        self._mav = mavlink2()
        self._conn: Any = None
        self.autopilot: str | None = None
        self.component_id = MAV_COMP_ID_AUTOPILOT1
        self.base_mode = 0
        self.custom_mode = 0
        self._state: NDArray[np.float64] | None = None
        self._state_rx = -np.inf
        self._last_heartbeat_rx = -np.inf
        self._last_rx = -np.inf
        self._last_heartbeat_tx = -np.inf
        self._last_setpoint_tx = -np.inf
        self._was_healthy = False
        self._plan: Plan | None = None
        self._hold: NDArray[np.float64] | None = None
        self.streaming = False
        self._acks: dict[int, int] = {}
        self.status_texts: deque[str] = deque(maxlen=20)
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "setpoints_sent",
                "telemetry_received",
                "heartbeats_received",
                "heartbeats_sent",
                "mode_changes",
                "acks",
                "commands_sent",
                "command_retries",
                "commands_refused",
                "link_lost",
                "bad_data",
                "other_systems",
                "autopilot_hint_mismatch",
            ),
            0,
        )

    # ----- connection -------------------------------------------------------------------------

    def connect(self, timeout: float) -> None:
        """Open the link and wait for the vehicle's heartbeat and first position.

        Our own heartbeat goes out first and every 0.25 s while waiting: a vehicle listening with
        `udpin` only learns where to send once it has heard from us.
        """
        if self._conn is None:
            self._conn = open_mavlink2(self.url, *self._source)
        deadline = self._clock() + timeout
        while self._clock() < deadline and not np.isfinite(self._last_heartbeat_rx):
            self._send_heartbeat(min_period=0.25)
            self._wait_and_read(0.05)
        if not np.isfinite(self._last_heartbeat_rx):
            raise MavlinkTimeout(
                f"no heartbeat from a vehicle on {self.url} within {timeout:.1f} s "
                "(is the vehicle running and listening on that port?)"
            )
        self._request_telemetry()
        while self._clock() < deadline and self._state is None:
            self._send_heartbeat()
            self._wait_and_read(0.05)
        if self._state is None:
            raise MavlinkTimeout(f"vehicle on {self.url} sends no LOCAL_POSITION_NED")
        self._was_healthy = True

    def close(self) -> None:
        """Stop streaming and close the socket (a PX4 vehicle then fails safe to Hold)."""
        self.streaming = False
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    # ----- flight -----------------------------------------------------------------------------

    def start_offboard(self, stream_time: float = 1.0, ack_timeout: float = 2.0) -> None:
        """Stream setpoints >= stream_time, switch to OFFBOARD (GUIDED), arm; raise if refused.

        Without a plan the stream holds the current position, so the vehicle does not move.
        """
        x = self._require_state()
        if self._plan is None:
            self._hold = x[:3].copy()
        self.streaming = True
        end = self._clock() + stream_time
        while self._clock() < end:
            self.poll(self._run_clock())
            self._wait_and_read(0.005)
        self.set_offboard_mode(ack_timeout)
        self.arm(True, ack_timeout=ack_timeout)

    def set_offboard_mode(self, ack_timeout: float = 2.0) -> None:
        """Request OFFBOARD (PX4) or GUIDED (ArduPilot); MavlinkCommandRefused if refused."""
        params = ARDUPILOT_GUIDED if self.autopilot == "ardupilot" else PX4_OFFBOARD
        self._checked(self._mav.MAV_CMD_DO_SET_MODE, params, ack_timeout)
        self.counters["mode_changes"] += 1

    def arm(self, arm: bool = True, force: bool = False, ack_timeout: float = 2.0) -> None:
        params = (1.0 if arm else 0.0, 21196.0 if force else 0.0)
        self._checked(self._mav.MAV_CMD_COMPONENT_ARM_DISARM, params, ack_timeout)

    def set_plan(
        self,
        t0: float,
        h: float,
        positions: ArrayLike,
        velocities: ArrayLike | None = None,
        accelerations: ArrayLike | None = None,
    ) -> None:
        """Replace the plan: (K, 3) arrays in the project frame, row k at time t0 + k h.

        Velocities and accelerations are optional; what is missing is left out of the type_mask
        so the vehicle's own controller fills it in.
        """
        if not h > 0:
            raise ValueError("h must be > 0")
        pos = plan_rows("positions", positions, None)
        assert pos is not None
        k = pos.shape[0]
        vel = plan_rows("velocities", velocities, k)
        acc = plan_rows("accelerations", accelerations, k)
        self._plan = Plan(float(t0), float(h), pos, vel, acc)
        self._hold = None

    def poll(self, now: float) -> None:
        """Read everything pending, keep our heartbeat going, and stream the setpoint at `now`."""
        if self._conn is None:
            return
        self._read()
        self._send_heartbeat()
        if self.streaming and self._clock() - self._last_setpoint_tx >= self.setpoint_period:
            self._send_setpoint(now)
        healthy = self.healthy
        if self._was_healthy and not healthy:
            self.counters["link_lost"] += 1
        self._was_healthy = healthy

    # ----- state ------------------------------------------------------------------------------

    def state(self) -> tuple[NDArray[np.float64], float] | None:
        """Latest [p; v] (6,) in the project frame and its age (s, wall clock), or None."""
        if self._state is None:
            return None
        return self._state.copy(), self._clock() - self._state_rx

    @property
    def healthy(self) -> bool:
        now = self._clock()
        fresh = now - self._last_rx <= self.heartbeat_timeout
        beating = now - self._last_heartbeat_rx <= max(self.heartbeat_timeout, 3 * HEARTBEAT_PERIOD)
        return self._conn is not None and fresh and beating

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & self._mav.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def offboard(self) -> bool:
        """True when the last heartbeat reports OFFBOARD (PX4) or GUIDED (ArduPilot)."""
        if self.autopilot == "ardupilot":
            return self.custom_mode == int(ARDUPILOT_GUIDED[1])
        return (self.custom_mode >> 16) & 0xFF == int(PX4_OFFBOARD[1])

    def send_command(self, command: int, params: tuple[float, ...], timeout: float = 2.0) -> int:
        """COMMAND_LONG with retries (confirmation 0, 1, 2); the MAV_RESULT, MavlinkTimeout if none.

        Setpoints keep streaming while it waits, so a mode change is never starved of them.
        """
        target = self._require_target()
        padded = [float(p) for p in params] + [0.0] * (7 - len(params))
        attempts = 3
        for confirmation in range(attempts):
            self._acks.pop(command, None)
            self._conn.mav.command_long_send(*target, command, confirmation, *padded)
            self.counters["commands_sent"] += 1
            self.counters["command_retries"] += 1 if confirmation else 0
            end = self._clock() + timeout / attempts
            while self._clock() < end:
                self.poll(self._run_clock())
                result = self._acks.get(command)
                if result is not None and result != self._mav.MAV_RESULT_IN_PROGRESS:
                    return result
                self._wait_and_read(0.005)
        raise MavlinkTimeout(f"no COMMAND_ACK for command {command} from {self.url}")

    # ----- internals --------------------------------------------------------------------------

    def _checked(self, command: int, params: tuple[float, ...], timeout: float) -> None:
        result = self.send_command(command, params, timeout)
        if result != self._mav.MAV_RESULT_ACCEPTED:
            self.counters["commands_refused"] += 1
            last = f" (vehicle says: {self.status_texts[-1]})" if self.status_texts else ""
            raise MavlinkCommandRefused(command, result, last)

    def _require_target(self) -> tuple[int, int]:
        if self._conn is None or self.system_id is None:
            raise MavlinkBridgeError("not connected: call connect() first")
        return self.system_id, self.component_id

    def _require_state(self) -> NDArray[np.float64]:
        self._require_target()
        if self._state is None:
            raise MavlinkBridgeError("no telemetry from the vehicle yet")
        return self._state

    def _request_telemetry(self) -> None:
        """Ask for LOCAL_POSITION_NED at the setpoint rate; PX4 and our vehicle stream it already,
        ArduPilot needs asking. Fire and forget: the ACK is counted when it comes."""
        target = self._require_target()
        interval_us = 1e6 / SETPOINT_RATE
        self._conn.mav.command_long_send(
            *target,
            self._mav.MAV_CMD_SET_MESSAGE_INTERVAL,
            0,
            float(self._mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
            interval_us,
            0,
            0,
            0,
            0,
            0,
        )
        self.counters["commands_sent"] += 1

    def _send_heartbeat(self, min_period: float = HEARTBEAT_PERIOD) -> None:
        now = self._clock()
        if now - self._last_heartbeat_tx < min_period:
            return
        mav = self._mav
        self._conn.mav.heartbeat_send(
            mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE
        )
        self._last_heartbeat_tx = now
        self.counters["heartbeats_sent"] += 1

    def _sample(self, now: float) -> Sample:
        if self._plan is not None:
            return self._plan.sample(now)
        hold = self._hold if self._hold is not None else self._require_state()[:3]
        return Sample(hold.copy(), np.zeros(3), None)

    def _send_setpoint(self, now: float) -> None:
        sample = self._sample(now)
        pos = enu_to_ned(sample.position)
        vel = enu_to_ned(sample.velocity) if sample.velocity is not None else np.zeros(3)
        acc = enu_to_ned(sample.acceleration) if sample.acceleration is not None else np.zeros(3)
        mask = type_mask(True, sample.velocity is not None, sample.acceleration is not None)
        boot_ms = int(self._clock() * 1000.0) & 0xFFFFFFFF
        target = self._require_target()
        self._conn.mav.set_position_target_local_ned_send(
            boot_ms, *target, self._mav.MAV_FRAME_LOCAL_NED, mask, *pos, *vel, *acc, 0.0, 0.0
        )
        self._last_setpoint_tx = self._clock()
        self.counters["setpoints_sent"] += 1

    def _wait_and_read(self, wait: float) -> None:
        if self._conn is None:
            return
        select.select([self._conn.port], [], [], wait)
        self._read()

    def _read(self, limit: int = 500) -> None:
        for _ in range(limit):
            msg = self._conn.recv_msg()
            if msg is None:
                return
            self._handle(msg)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counters["bad_data"] += 1
            return
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg)
            return
        if self.system_id is None:
            return  # not locked onto a vehicle yet: its heartbeat comes first
        if msg.get_srcSystem() != self.system_id:
            self.counters["other_systems"] += 1
            return
        if msg.get_srcComponent() != self.component_id:
            return
        self._last_rx = self._clock()
        if kind == "LOCAL_POSITION_NED":
            self._state = state_ned_to_enu((msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz))
            self._state_rx = self._last_rx
            self.counters["telemetry_received"] += 1
        elif kind == "COMMAND_ACK":
            self._acks[msg.command] = msg.result
            self.counters["acks"] += 1
        elif kind == "STATUSTEXT":
            self.status_texts.append(msg.text)

    def _on_heartbeat(self, msg: Any) -> None:
        mav = self._mav
        is_autopilot = msg.autopilot != mav.MAV_AUTOPILOT_INVALID and msg.type != mav.MAV_TYPE_GCS
        if not is_autopilot or msg.get_srcComponent() != self.component_id:
            return
        if self.system_id is None:
            self.system_id = msg.get_srcSystem()
        if msg.get_srcSystem() != self.system_id:
            self.counters["other_systems"] += 1
            return
        self.autopilot = self._autopilot_of(msg.autopilot)
        self.base_mode, self.custom_mode = msg.base_mode, msg.custom_mode
        self._last_heartbeat_rx = self._last_rx = self._clock()
        self.counters["heartbeats_received"] += 1

    def _autopilot_of(self, autopilot: int) -> str:
        named = {
            self._mav.MAV_AUTOPILOT_PX4: "px4",
            self._mav.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
        }.get(autopilot)
        if named is None:
            return self.autopilot_hint or "px4"
        if self.autopilot_hint not in (None, named) and self.autopilot != named:
            self.counters["autopilot_hint_mismatch"] += 1  # the heartbeat wins over the hint
        return named
