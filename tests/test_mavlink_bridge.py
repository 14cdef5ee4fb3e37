"""The agent's MAVLink bridge: plan sampling, URLs, and flights against a spawned vehicle."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.vehicles.mavlink_bridge import (
    MavlinkBridge,
    MavlinkBridgeError,
    MavlinkCommandRefused,
    MavlinkTimeout,
    mavlink2,
    open_mavlink2,
    vehicle_system_id,
    vehicle_url,
)
from agents.vehicles.setpoints import Plan
from swarm_runtime.ports import free_udp_port
from tools.mavlink_vehicle import spawn_vehicle

# Timeouts measured on the wall clock (bounded loosely enough for a busy machine): one worker.
pytestmark = [pytest.mark.xdist_group("timed")]

mav = mavlink2()


# ----- pure parts ---------------------------------------------------------------------------------


def double_integrator(x0: np.ndarray, inputs: np.ndarray, h: float) -> tuple[np.ndarray, ...]:
    """Rows k = 0..K-1 of (p, v, u) for x[k+1] = A x[k] + B u[k] (the planner's model)."""
    p, v = [x0[:3]], [x0[3:]]
    for u in inputs[:-1]:
        p.append(p[-1] + h * v[-1] + 0.5 * h * h * u)
        v.append(v[-1] + h * u)
    return np.array(p), np.array(v), np.array(inputs)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-2, 2), min_size=30, max_size=30),
    st.floats(0.05, 0.5),
    st.floats(0.0, 0.999),
)
def test_hermite_sampling_is_exact_for_the_planner_model(
    values: list[float], h: float, frac: float
) -> None:
    inputs = np.array(values).reshape(10, 3)
    x0 = np.array([1.0, -2.0, 1.5, 0.3, 0.0, -0.1])
    p, v, u = double_integrator(x0, inputs, h)
    plan = Plan(10.0, h, p, v, u)
    for k in range(9):
        tau = frac * h
        s = plan.sample(10.0 + k * h + tau)
        assert np.allclose(s.position, p[k] + v[k] * tau + 0.5 * u[k] * tau**2, atol=1e-9)
        assert np.allclose(s.velocity, v[k] + u[k] * tau, atol=1e-9)
        assert np.array_equal(s.acceleration, u[k])


def test_sampling_outside_the_plan_and_without_velocities() -> None:
    p = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0]])
    v = np.full((3, 3), 0.5)
    plan = Plan(0.0, 1.0, p, v, np.ones((3, 3)))
    before = plan.sample(-5.0)
    assert np.array_equal(before.position, p[0]) and np.array_equal(before.velocity, v[0])
    after = plan.sample(10.0)  # past the end: hold the last point, at rest
    assert np.array_equal(after.position, p[-1])
    assert np.array_equal(after.velocity, np.zeros(3))
    assert np.array_equal(after.acceleration, np.zeros(3))
    linear = Plan(0.0, 1.0, p).sample(1.25)
    assert np.allclose(linear.position, [1.25, 0.0, 1.0])
    assert linear.velocity is None and linear.acceleration is None


def test_set_plan_validates() -> None:
    bridge = MavlinkBridge("udpout:127.0.0.1:{port}", 3)
    with pytest.raises(ValueError):
        bridge.set_plan(0.0, 0.2, np.zeros((5, 2)))
    with pytest.raises(ValueError):
        bridge.set_plan(0.0, 0.2, np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError):
        bridge.set_plan(0.0, 0.0, np.zeros((5, 3)))
    with pytest.raises(ValueError):
        bridge.set_plan(0.0, 0.2, np.full((5, 3), np.nan))
    with pytest.raises(MavlinkBridgeError):
        bridge.start_offboard()  # not connected


def test_url_convention() -> None:
    assert vehicle_url(0) == "udpout:127.0.0.1:14540"
    assert vehicle_url(3) == "udpout:127.0.0.1:14543"
    assert vehicle_url(2, "udpout:10.0.0.{sysid}:{port}") == "udpout:10.0.0.3:14542"
    assert vehicle_url(5, "tcp:host-{id}:5760") == "tcp:host-5:5760"
    assert vehicle_system_id(0) == 1
    assert MavlinkBridge("udpout:127.0.0.1:{port}", 4).url == "udpout:127.0.0.1:14544"
    assert MavlinkBridge("udpout:127.0.0.1:9999", 4).url == "udpout:127.0.0.1:9999"
    with pytest.raises(ValueError):
        vehicle_url(-1)


def test_connect_times_out_clearly() -> None:
    bridge = MavlinkBridge(f"udpout:127.0.0.1:{free_udp_port()}", 0)
    t0 = time.monotonic()
    with pytest.raises(MavlinkTimeout, match="no heartbeat"):
        bridge.connect(0.5)
    assert 0.45 <= time.monotonic() - t0 < 3.0  # not before the timeout, and it returns
    assert not bridge.healthy
    bridge.close()


# ----- against a spawned vehicle ------------------------------------------------------------------


@contextmanager
def vehicle(autopilot: str = "px4", start: tuple[float, ...] = (0.0, 0.0, 1.0)) -> Iterator[Any]:
    port = free_udp_port()
    proc = spawn_vehicle(port, 1, autopilot, start)
    try:
        yield port, proc
    finally:
        proc.kill()  # by its pid
        proc.wait(5)


def connected(port: int, autopilot_hint: str | None = None) -> MavlinkBridge:
    bridge = MavlinkBridge(f"udpout:127.0.0.1:{port}", 0, autopilot_hint)
    bridge.connect(15.0)
    return bridge


def line_plan(start: np.ndarray, goal: np.ndarray, h: float = 0.2) -> tuple[np.ndarray, ...]:
    """Accelerate for 3 steps, cruise, brake for 3 steps (a <= 1 m/s^2): a plan the planner could
    make. The distance is a h^2 (9 + 3 n) for n cruise steps."""
    dist = float(np.linalg.norm(goal - start))
    direction = (goal - start) / dist
    cruise = max(0, int(np.ceil((dist / h**2 - 9.0) / 3.0)))
    accel = dist / (h**2 * (9.0 + 3.0 * cruise))
    profile = np.array([1.0] * 3 + [0.0] * cruise + [-1.0] * 3 + [0.0]) * accel
    inputs = np.outer(profile, direction)
    p, v, u = double_integrator(np.concatenate([start, np.zeros(3)]), inputs, h)
    assert np.allclose(p[-1], goal, atol=1e-6)
    return p, v, u


def run(bridge: MavlinkBridge, duration: float, probe: Any = None) -> None:
    end = time.monotonic() + duration
    while time.monotonic() < end:
        now = time.monotonic()
        bridge.poll(now)
        if probe is not None:
            probe(now)
        time.sleep(0.004)


def follow_plan(bridge: MavlinkBridge, goal: np.ndarray) -> float:
    """Fly a line plan to goal; return the worst tracking error along the way."""
    state = bridge.state()
    assert state is not None
    p, v, u = line_plan(state[0][:3], goal)
    t0 = time.monotonic()
    bridge.set_plan(t0, 0.2, p, v, u)
    plan = Plan(t0, 0.2, p, v, u)
    errors: list[float] = []

    def probe(now: float) -> None:
        x, age = bridge.state()  # type: ignore[misc]
        errors.append(float(np.linalg.norm(x[:3] - plan.sample(now - age).position)))

    run(bridge, 0.2 * len(p) + 1.0, probe)
    return max(errors)


def test_px4_connect_offboard_arm_and_follow_a_plan() -> None:
    with vehicle("px4") as (port, _proc):
        bridge = connected(port)
        try:
            assert bridge.autopilot == "px4" and bridge.healthy
            x, age = bridge.state()  # type: ignore[misc]
            assert np.allclose(x, [0, 0, 1, 0, 0, 0]) and age < 0.5
            # PX4 refuses OFFBOARD before setpoints stream.
            with pytest.raises(MavlinkCommandRefused) as refused:
                bridge.set_offboard_mode()
            assert refused.value.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
            bridge.start_offboard()
            goal = np.array([1.5, -0.8, 1.6])
            worst = follow_plan(bridge, goal)
            x, _ = bridge.state()  # type: ignore[misc]
            assert np.linalg.norm(x[:3] - goal) < 0.05
            assert np.linalg.norm(x[3:]) < 0.05
            assert worst < 0.15
            assert bridge.armed and bridge.offboard
            c = bridge.counters
            assert c["setpoints_sent"] > 0.8 * 30 * 4 and c["telemetry_received"] > 0.8 * 30 * 4
            assert c["mode_changes"] == 1 and c["commands_refused"] == 1 and c["link_lost"] == 0
        finally:
            bridge.close()


def monitor(port: int) -> Any:
    """A second client of the vehicle that asks for 20 Hz heartbeats to time mode changes."""
    conn = open_mavlink2(f"udpout:127.0.0.1:{port}", 254, 190)
    conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    conn.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, 50000, 0, 0, 0, 0, 0)
    ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    return conn


def test_setpoint_loss_makes_the_vehicle_hold() -> None:
    with vehicle("px4") as (port, _proc):
        bridge = connected(port)
        watcher = monitor(port)
        try:
            bridge.start_offboard()
            x, _ = bridge.state()  # type: ignore[misc]
            k = np.arange(30)[:, None]
            cruise = x[:3] + np.array([0.6, 0.0, 0.0]) * 0.2 * k
            bridge.set_plan(time.monotonic(), 0.2, cruise, np.tile([0.6, 0.0, 0.0], (30, 1)))
            run(bridge, 1.5)
            while watcher.recv_msg() is not None:
                pass  # drop the backlog so the watcher sees the present
            assert watcher.flightmode == "OFFBOARD"
            bridge.close()  # setpoints stop here
            t_loss = time.monotonic()
            t_hold, samples = None, []
            while time.monotonic() - t_loss < 3.0:
                msg = watcher.recv_match(
                    type=["HEARTBEAT", "LOCAL_POSITION_NED"], blocking=True, timeout=0.1
                )
                if msg is None:
                    continue
                now = time.monotonic() - t_loss
                if msg.get_type() == "HEARTBEAT":
                    if t_hold is None and watcher.flightmode == "LOITER":
                        t_hold = now
                else:
                    samples.append((now, msg.x, msg.y, msg.vx, msg.vy))
            assert t_hold is not None and 0.4 <= t_hold <= 1.0, t_hold
            s = np.array(samples)
            moving_before = s[s[:, 0] < 0.3]
            assert np.all(np.hypot(moving_before[:, 3], moving_before[:, 4]) > 0.4)
            settled = s[s[:, 0] > 2.0]
            assert np.all(np.hypot(settled[:, 3], settled[:, 4]) < 0.02)
            drift = np.ptp(settled[:, 1:3], axis=0)
            assert np.all(drift < 0.01)  # it holds where it stopped
            travel = np.hypot(*(settled[-1, 1:3] - s[0, 1:3]))
            assert travel < 0.6 * 1.0 + 0.2  # coasted at most ~the timeout, then braked
        finally:
            watcher.close()
            bridge.close()


def test_killing_the_vehicle_makes_the_bridge_unhealthy() -> None:
    with vehicle("px4") as (port, proc):
        bridge = connected(port)
        try:
            run(bridge, 0.3)
            assert bridge.healthy
            proc.kill()
            proc.wait(5)
            t_kill = time.monotonic()
            while bridge.healthy and time.monotonic() - t_kill < 3.0:
                bridge.poll(time.monotonic())
                time.sleep(0.01)
            elapsed = time.monotonic() - t_kill
            assert not bridge.healthy
            assert 0.8 <= elapsed <= 2.5, elapsed  # the 1 s heartbeat timeout, polled late
            run(bridge, 0.1)
            assert bridge.counters["link_lost"] == 1
        finally:
            bridge.close()


def test_ardupilot_guided_flight() -> None:
    with vehicle("ardupilot", start=(-1.0, 2.0, 1.2)) as (port, _proc):
        bridge = connected(port, autopilot_hint="ardupilot")
        try:
            assert bridge.autopilot == "ardupilot"
            bridge.start_offboard()
            goal = np.array([0.0, 2.5, 1.0])
            follow_plan(bridge, goal)
            x, _ = bridge.state()  # type: ignore[misc]
            assert np.linalg.norm(x[:3] - goal) < 0.05
            assert bridge.armed and bridge.offboard  # GUIDED, armed
            assert bridge.counters["autopilot_hint_mismatch"] == 0
        finally:
            bridge.close()
