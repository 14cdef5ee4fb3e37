"""The MAVLink point-mass vehicle: pure core, protocol in memory, and the process over UDP."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.vehicles.frames import (
    FORCE_SET,
    TargetFields,
    encode_type_mask,
    type_mask,
)
from agents.vehicles.mavlink_bridge import mavlink2, open_mavlink2
from swarm_runtime.ports import free_udp_port
from tools.mavlink_vehicle import spawn_vehicle
from tools.mavlink_vehicle.protocol import MavlinkVehicle
from tools.mavlink_vehicle.vehicle import (
    Autopilot,
    MavResult,
    VehicleCore,
    VehicleParams,
    mode_by_name,
    px4_custom_mode,
)

# Rates measured on the wall clock (bounded loosely enough for a busy machine): one worker.
pytestmark = [pytest.mark.xdist_group("timed")]

mav = mavlink2()
NAN3 = (np.nan, np.nan, np.nan)
OFFBOARD = px4_custom_mode(6)
GUIDED = 4


# ----- the pure core ------------------------------------------------------------------------------


def fly(core: VehicleCore, t: float, duration: float, dt: float = 0.01, **setpoint: Any) -> float:
    """Step the core for `duration`, re-sending `setpoint` every step when given; returns t."""
    for _ in range(round(duration / dt)):
        t += dt
        if setpoint:
            core.handle_setpoint(t, **setpoint)
        core.step(dt, t)
    return t


def offboard_core(start: tuple[float, float, float] = (0.0, 0.0, -1.0), **params: Any) -> Any:
    core = VehicleCore(Autopilot.PX4, VehicleParams(**params), start)
    core.handle_setpoint(0.0, position=start)
    assert core.command_set_mode(0.0, 1, OFFBOARD) == MavResult.ACCEPTED
    assert core.command_arm(0.0, True) == MavResult.ACCEPTED
    return core


def test_px4_offboard_needs_streaming_setpoints() -> None:
    core = VehicleCore(Autopilot.PX4)
    assert core.mode.name == "AUTO.LOITER"
    assert core.command_set_mode(0.0, 1, OFFBOARD) == MavResult.TEMPORARILY_REJECTED
    core.handle_setpoint(1.0, position=(0, 0, 0))
    assert core.command_set_mode(1.6, 1, OFFBOARD) == MavResult.TEMPORARILY_REJECTED  # stale
    assert core.command_set_mode(1.4, 1, OFFBOARD) == MavResult.ACCEPTED
    assert core.mode.name == "OFFBOARD"


def test_px4_arming_in_offboard_needs_signal_and_disarm_in_flight_is_refused() -> None:
    core = VehicleCore(Autopilot.PX4)
    core.handle_setpoint(0.0, position=(0, 0, 0))
    core.command_set_mode(0.0, 1, OFFBOARD)
    assert core.command_arm(2.0, True) == MavResult.TEMPORARILY_REJECTED
    core.handle_setpoint(2.0, velocity=(1.0, 0.0, 0.0))
    assert core.command_arm(2.0, True) == MavResult.ACCEPTED
    t = fly(core, 2.0, 1.0, velocity=(1.0, 0.0, 0.0))
    assert core.command_arm(t, False) == MavResult.DENIED
    assert core.armed
    assert core.command_arm(t, False, force=True) == MavResult.ACCEPTED
    assert not core.armed


def test_modes_and_flags() -> None:
    core = offboard_core()
    base, custom, status = core.heartbeat_fields()
    assert custom == 6 << 16 and base & 1 and base & 128 and status == 4
    assert core.command_set_mode(0.0, 1, px4_custom_mode(42)) == MavResult.DENIED
    assert core.command_set_mode(0.0, 0, px4_custom_mode(3)) == MavResult.DENIED  # no custom flag
    assert core.command_set_mode(0.0, 1, px4_custom_mode(3)) == MavResult.ACCEPTED
    assert core.mode.name == "POSCTL"
    ardu = VehicleCore(Autopilot.ARDUPILOT)
    assert ardu.mode.name == "STABILIZE"
    assert ardu.command_set_mode(0.0, 1, 99) == MavResult.FAILED
    assert ardu.command_set_mode(0.0, 1, GUIDED) == MavResult.ACCEPTED  # no signal needed


def test_tracks_a_position_within_limits() -> None:
    core = offboard_core()
    goal = (2.0, -1.0, -2.0)
    t, speeds, accels = 0.0, [], []
    for _ in range(800):
        t = fly(core, t, 0.01, position=goal)
        speeds.append(np.max(np.abs(core.velocity)))
        accels.append(np.max(np.abs(core.acceleration)))
    assert np.allclose(core.position, goal, atol=1e-3)
    assert max(speeds) <= 1.0 + 1e-12 and max(speeds) > 0.99  # it did saturate at v_max
    assert max(accels) <= 2.0 + 1e-12


def test_velocity_and_acceleration_setpoints_and_mixed_axes() -> None:
    core = offboard_core(v_max=3.0, a_max=4.0)
    # x: position 1, y: velocity 0.5, z: acceleration only (open loop) -0.2 m/s^2.
    fly(
        core,
        0.0,
        4.0,
        position=(1.0, np.nan, np.nan),
        velocity=(np.nan, 0.5, np.nan),
        acceleration=(np.nan, np.nan, -0.2),
    )
    assert core.position[0] == pytest.approx(1.0, abs=1e-3)
    assert core.velocity[1] == pytest.approx(0.5, abs=1e-6)
    assert core.velocity[2] == pytest.approx(-0.8, abs=1e-6)  # -0.2 m/s^2 for 4 s
    # Acceleration feed-forward removes the PD's lag behind an accelerating reference
    # (steady-state error a / (kv kp) = 1/9 m without it); what is left is the 100 Hz sampling.
    assert follow_parabola(feed_forward=True) < 0.01
    assert follow_parabola(feed_forward=False) > 0.09


def follow_parabola(feed_forward: bool) -> float:
    core = offboard_core(start=(0.0, 0.0, 0.0), v_max=5.0, a_max=5.0)
    t = 0.0
    accel = (1.0, 0.0, 0.0) if feed_forward else None
    for _ in range(300):  # the reference at the start of each step, as a 100 Hz stream gives
        core.handle_setpoint(t, (0.5 * t * t, 0, 0), (t, 0, 0), accel)
        t += 0.01
        core.step(0.01, t)
    return abs(core.position[0] - 0.5 * t * t)


def test_axis_with_nothing_brakes() -> None:
    core = offboard_core()
    fly(core, 0.0, 1.0, velocity=(1.0, 0.0, 0.0))
    fly(core, 1.0, 2.0, position=(np.nan, 0.0, -1.0))
    assert abs(core.velocity[0]) < 1e-4  # exponential decay at kv = 6 /s


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-5, 5), min_size=9, max_size=9),
    st.integers(0, 0x1FF),
    st.sampled_from(["box", "norm"]),
)
def test_limits_hold_for_any_setpoint(values: list[float], mask: int, shape: str) -> None:
    core = offboard_core(limit_shape=shape, v_max=1.0, a_max=2.0)
    vec = np.array(values)
    used = ~np.array([bool(mask & (1 << i)) for i in range(9)])
    sp = np.where(used, vec, np.nan)
    t = 0.0
    for _ in range(150):
        t = fly(core, t, 0.02, position=sp[:3], velocity=sp[3:6], acceleration=sp[6:])
        norm = np.max if shape == "box" else np.linalg.norm
        assert norm(np.abs(core.velocity)) <= 1.0 + 1e-9
        assert norm(np.abs(core.acceleration)) <= 2.0 + 1e-9
        assert np.all(np.isfinite(core.position))


def test_px4_failsafe_holds_where_it_stops() -> None:
    core = offboard_core()
    t = fly(core, 0.0, 2.0, velocity=(1.0, 0.0, 0.0))
    assert core.velocity[0] == pytest.approx(1.0, abs=1e-3)
    x_loss = core.position[0]
    t = fly(core, t, 0.49)
    assert core.mode.name == "OFFBOARD"
    t = fly(core, t, 0.02)
    assert core.mode.name == "AUTO.LOITER" and core.counters["failsafes"] == 1
    t = fly(core, t, 1.5)
    held = core.position.copy()
    # Coasted the 0.5 s timeout at 1 m/s, then braked (v^2 / 2 a_max = 0.25 m, plus the ramp).
    assert 0.5 + 0.2 < held[0] - x_loss < 0.5 + 0.4
    t = fly(core, t, 2.0)
    assert np.allclose(core.position, held, atol=1e-3)
    assert np.max(np.abs(core.velocity)) < 1e-3
    # PX4 does not resume offboard by itself when setpoints return.
    fly(core, t, 1.0, velocity=(1.0, 0.0, 0.0))
    assert core.mode.name == "AUTO.LOITER"
    assert np.allclose(core.position, held, atol=1e-3)


def test_ardupilot_guided_ignores_setpoints_elsewhere_and_holds_on_loss() -> None:
    core = VehicleCore(Autopilot.ARDUPILOT)
    assert not core.handle_setpoint(0.0, position=(1, 0, 0))  # STABILIZE: ignored
    assert core.counters["setpoints_ignored"] == 1
    assert core.command_set_mode(0.0, 1, GUIDED) == MavResult.ACCEPTED
    assert core.command_arm(0.0, True) == MavResult.ACCEPTED
    t = fly(core, 0.0, 1.5, velocity=(0.0, 0.8, 0.0))
    t = fly(core, t, 2.0)
    assert core.mode.name == "GUIDED" and core.counters["failsafes"] == 1
    held = core.position.copy()
    t = fly(core, t, 1.0)
    assert np.allclose(core.position, held, atol=1e-3)
    fly(core, t, 4.0, position=(0.0, 0.0, 0.0))  # setpoints back: tracking resumes
    assert np.allclose(core.position, 0.0, atol=1e-2)


def test_step_is_deterministic_and_substep_invariant() -> None:
    a, b = offboard_core(), offboard_core()
    for core in (a, b):
        core.handle_setpoint(0.0, position=(1.0, 2.0, -3.0))
    a.step(0.1, 0.1)
    for k in range(20):
        b.step(0.005, 0.005 * (k + 1))
    assert np.array_equal(a.position, b.position) and np.array_equal(a.velocity, b.velocity)


def test_attitude_signs() -> None:
    core = offboard_core()
    core.acceleration = np.array([1.0, 0.0, 0.0])  # north
    assert core.attitude()[1] < 0  # nose down
    core.acceleration = np.array([0.0, 1.0, 0.0])  # east
    assert core.attitude()[0] > 0  # right roll


def test_params_validated() -> None:
    with pytest.raises(ValueError):
        VehicleParams(v_max=0.0)
    with pytest.raises(ValueError):
        VehicleParams(limit_shape="sphere")  # type: ignore[arg-type]
    assert mode_by_name(Autopilot.PX4, "OFFBOARD").custom_mode == 6 << 16


# ----- the protocol, in memory (simulated time) -------------------------------------------------


class LoopConn:
    """A stand-in for a pymavlink connection: what the vehicle sends is decoded into `sent`."""

    def __init__(self) -> None:
        self.sent: list[Any] = []
        self.inbox: deque[Any] = deque()
        self.mav = mav.MAVLink(self, srcSystem=3, srcComponent=1)
        self._decoder = mav.MAVLink(None)
        self._client = mav.MAVLink(None, srcSystem=255, srcComponent=190)

    def write(self, buf: bytes) -> None:
        self.sent.append(self._decoder.parse_char(buf))

    def recv_msg(self) -> Any:
        return self.inbox.popleft() if self.inbox else None

    def inject(self, msg: Any) -> None:
        """Pack as the client would and decode, so the message has a real header."""
        self.inbox.append(self._decoder.parse_char(msg.pack(self._client)))

    def of_type(self, kind: str) -> list[Any]:
        return [m for m in self.sent if m.get_type() == kind]


def in_memory(autopilot: Autopilot = Autopilot.PX4) -> tuple[LoopConn, MavlinkVehicle]:
    conn = LoopConn()
    return conn, MavlinkVehicle(conn, VehicleCore(autopilot), system_id=3)


def setpoint_msg(mask: int, frame: int = 1, target: int = 3, values: float = 0.5) -> Any:
    v = [values] * 9
    return mav.MAVLink_set_position_target_local_ned_message(
        0, target, 1, frame, mask, *v, 0.0, 0.0
    )


def test_telemetry_rates_and_set_message_interval() -> None:
    conn, vehicle = in_memory()
    for k in range(201):  # 0 .. 1.0 s in 5 ms ticks
        vehicle.pump(k * 0.005)
    assert len(conn.of_type("LOCAL_POSITION_NED")) in (30, 31)
    assert len(conn.of_type("ATTITUDE")) in (30, 31)
    assert len(conn.of_type("HEARTBEAT")) in (1, 2)
    assert len(conn.of_type("SYS_STATUS")) in (1, 2)
    status = conn.of_type("SYS_STATUS")[0]
    present = status.onboard_control_sensors_present
    assert present and present == status.onboard_control_sensors_health
    conn.inject(mav.MAVLink_command_long_message(3, 1, 511, 0, 32, 100000, 0, 0, 0, 0, 0))
    conn.sent.clear()
    for k in range(201):
        vehicle.pump(1.0 + k * 0.005)
    assert len(conn.of_type("LOCAL_POSITION_NED")) in (10, 11)
    assert conn.of_type("COMMAND_ACK")[0].result == MavResult.ACCEPTED


def test_setpoint_masks_frames_and_addressing() -> None:
    conn, vehicle = in_memory()
    core = vehicle.core
    conn.inject(setpoint_msg(type_mask(False, True, False), target=9))  # another system
    conn.inject(setpoint_msg(type_mask(False, True, False), frame=8))  # BODY_NED: refused
    conn.inject(setpoint_msg(type_mask(False, True, False) | FORCE_SET))  # forces: refused
    vehicle.pump(0.0)
    assert core.setpoint is None
    assert vehicle.counters["setpoints_rejected"] == 2 and vehicle.counters["not_for_us"] == 1
    only_vy = encode_type_mask(TargetFields(velocity=(False, True, False)))
    conn.inject(setpoint_msg(only_vy, values=0.7))
    vehicle.pump(0.01)
    sp = core.setpoint
    assert sp is not None and np.isnan(sp.position).all() and np.isnan(sp.acceleration).all()
    assert np.isnan(sp.velocity[[0, 2]]).all() and sp.velocity[1] == pytest.approx(0.7)


def test_set_mode_message_is_acknowledged_like_each_autopilot() -> None:
    for autopilot, mode, ack_id in (
        (Autopilot.PX4, px4_custom_mode(3), 176),
        (Autopilot.ARDUPILOT, 5, 11),
    ):
        conn, vehicle = in_memory(autopilot)
        conn.inject(mav.MAVLink_set_mode_message(3, 1, mode))
        vehicle.pump(0.0)
        ack = conn.of_type("COMMAND_ACK")[0]
        assert (ack.command, ack.result) == (ack_id, MavResult.ACCEPTED)
        assert vehicle.core.mode.custom_mode == mode
        assert ack.target_system == 255 and ack.target_component == 190


# ----- the process over UDP loopback -------------------------------------------------------------


@contextmanager
def vehicle_process(autopilot: str = "px4", system_id: int = 1) -> Iterator[Any]:
    """A spawned vehicle and a raw pymavlink client that has heard its heartbeat."""
    port = free_udp_port()
    proc = spawn_vehicle(port, system_id, autopilot)
    conn = open_mavlink2(f"udpout:127.0.0.1:{port}", 255, 190)
    try:
        hb = None
        deadline = time.monotonic() + 15.0
        while hb is None and time.monotonic() < deadline:
            conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        assert hb is not None, f"vehicle did not start: {proc.poll()}"
        conn.first_heartbeat = hb
        yield conn
    finally:
        conn.close()
        proc.kill()  # by its pid
        proc.wait(5)


def command(conn: Any, cmd: int, *params: float, target: int = 1, timeout: float = 2.0) -> Any:
    p = [float(v) for v in params] + [0.0] * (7 - len(params))
    conn.mav.command_long_send(target, 1, cmd, 0, *p)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
        if ack is not None and ack.command == cmd:
            return ack
    return None


def wait_for(conn: Any, kind: str, timeout: float = 2.0) -> Any:
    return conn.recv_match(type=kind, blocking=True, timeout=timeout)


def test_px4_process_acks_every_command() -> None:
    with vehicle_process("px4", system_id=7) as conn:
        hb = conn.first_heartbeat
        assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4)
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (7, 1)
        assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 on the wire
        assert conn.flightmode == "LOITER"
        status = wait_for(conn, "SYS_STATUS")
        assert status.onboard_control_sensors_health == status.onboard_control_sensors_present
        expected = [
            ((400, 1), MavResult.ACCEPTED),  # arm in Hold
            ((400, 0), MavResult.ACCEPTED),  # disarm while still
            ((400, 2), MavResult.DENIED),  # nonsense param1
            ((176, 1, 6, 0), MavResult.TEMPORARILY_REJECTED),  # OFFBOARD with no setpoints
            ((176, 1, 3, 0), MavResult.ACCEPTED),  # POSCTL
            ((176, 1, 42, 0), MavResult.DENIED),  # no such mode
            ((511, 32, 100000), MavResult.ACCEPTED),  # LOCAL_POSITION_NED at 10 Hz
            ((511, 24, 100000), MavResult.DENIED),  # GPS_RAW_INT: not produced
            ((510, 32), MavResult.ACCEPTED),
            ((512, 148), MavResult.ACCEPTED),  # AUTOPILOT_VERSION
            ((512, 24), MavResult.DENIED),
            ((520, 1), MavResult.ACCEPTED),
            ((22,), MavResult.UNSUPPORTED),  # NAV_TAKEOFF
            ((21,), MavResult.UNSUPPORTED),  # NAV_LAND
            ((246, 1), MavResult.UNSUPPORTED),  # reboot
            ((192,), MavResult.UNSUPPORTED),  # DO_REPOSITION
            ((31000,), MavResult.UNSUPPORTED),  # user command
        ]
        for (cmd, *params), result in expected:
            ack = command(conn, cmd, *params, target=7)
            assert ack is not None, f"no ACK for {cmd}"
            assert ack.result == result, (cmd, params, ack.result)
            assert (ack.target_system, ack.target_component) == (255, 190)
            if cmd == 510:
                assert wait_for(conn, "MESSAGE_INTERVAL").interval_us == 100000
            if cmd in (512, 520) and result == MavResult.ACCEPTED:
                version = wait_for(conn, "AUTOPILOT_VERSION")
                assert version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        # COMMAND_INT goes through the same table.
        conn.mav.command_int_send(7, 1, 0, 22, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        ack = wait_for(conn, "COMMAND_ACK")
        assert (ack.command, ack.result) == (22, MavResult.UNSUPPORTED)
        # A command for another system is not ours to answer.
        assert command(conn, 400, 1, target=8, timeout=0.4) is None


def test_px4_process_stream_rate_and_mavutil_view() -> None:
    with vehicle_process("px4") as conn:
        t0, count = time.monotonic(), 0
        while time.monotonic() - t0 < 1.0:
            count += wait_for(conn, "LOCAL_POSITION_NED", 0.2) is not None
        assert 20 <= count <= 40  # 30 Hz nominal; the machine is shared
        conn.set_mode("POSCTL")  # mavutil's PX4 path: DO_SET_MODE with px4_map flags
        assert command(conn, 400, 1) is not None
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not (
            conn.motors_armed() and conn.flightmode == "POSCTL"
        ):
            conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        assert conn.motors_armed() and conn.flightmode == "POSCTL"


def test_ardupilot_process_modes_and_acks() -> None:
    with vehicle_process("ardupilot", system_id=2) as conn:
        hb = conn.first_heartbeat
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert conn.flightmode == "STABILIZE"
        conn.set_mode("GUIDED")  # mavutil's ArduPilot path
        ack = wait_for(conn, "COMMAND_ACK")
        assert (ack.command, ack.result) == (176, MavResult.ACCEPTED)
        assert command(conn, 176, 1, 99, target=2).result == MavResult.FAILED
        assert command(conn, 400, 1, target=2).result == MavResult.ACCEPTED
        assert command(conn, 22, target=2).result == MavResult.UNSUPPORTED
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not (
            conn.motors_armed() and conn.flightmode == "GUIDED"
        ):
            conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        assert conn.motors_armed() and conn.flightmode == "GUIDED"
