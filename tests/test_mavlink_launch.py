"""The launched swarm flying MAVLink vehicles: `swarm launch --vehicles mavlink-sim --clock wall`.

The pure pieces (the agents' run clock, the world's bookkeeping without plants) are tested
directly; the rest launches real processes (the launcher, world, tube, recorder, agents and one
point-mass MAVLink vehicle per agent) in real time and checks, by the pids the launcher wrote to
launch.json, that none is left behind. Each launch is real time: hw-static-4 (about 15 s of
flight, bounded with run.duration=40), hw-dynamic-3 (about 6 s), and a 14 s hw-static-4 in which
an agent and another agent's vehicle are SIGKILLed mid-flight.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from launching import (
    SWARM,
    children_gone,
    finish,
    hand_started_agent,
    launch_info,
    launched,
    start,
)

from agents.vehicles.frames import ned_to_enu
from agents.vehicles.mavlink_bridge import mavlink2, open_mavlink2
from agents.vehicles.run_clock import RunClock
from swarm_runtime.bus import Bus
from swarm_runtime.bus_config import BusConfig
from swarm_runtime.config.scenario import resolve, to_toml
from swarm_runtime.messages import AgentState, AptMsg, Diag, Event, decode
from swarm_runtime.ports import free_udp_port
from swarm_runtime.world_node import ExternalVehicles
from tools.logs import open_log
from tools.mavlink_vehicle.vehicle import px4_custom_mode

pytestmark = [pytest.mark.slow, pytest.mark.realtime]  # wall-clock flights

PX4_HOLD = px4_custom_mode(4, 3)  # AUTO.LOITER, where PX4 goes when offboard setpoints stop


# ----- helpers ------------------------------------------------------------------------------------


def launch_mavlink(
    cwd: Path, scenario: str, run: str, *extra: str, timeout: float = 120.0
) -> tuple[int, dict[str, Any], dict[str, Any]]:
    """Launch with spawned MAVLink vehicles; (exit code, JSON summary, launch.json)."""
    proc = start(
        cwd, scenario, "--vehicles", "mavlink-sim", "--clock", "wall", "--json", "--run", run,
        "--timeout", str(timeout - 15), *extra,
    )  # fmt: skip
    info: dict[str, Any] = {"pids": {}}
    try:
        info = launch_info(cwd, run)
        code, out, err = finish(proc, timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        children_gone(info)
    assert out.strip(), f"no summary; stderr: {err[-2000:]}"
    return code, json.loads(out.strip().splitlines()[-1]), info


def records(cwd: Path, run: str) -> list[tuple[str, bytes]]:
    return [(m.key, m.data) for m in open_log(cwd / "runs" / f"{run}.mcap").messages()]


def flight_summary(recs: list[tuple[str, bytes]]) -> str:
    """Per agent, from its diagnostics: when it planned on the slack rung, and any neighbour
    it treated as gone. Part of a failure's message, so a CI log carries its own diagnosis (the
    recording goes with the test's folder)."""
    diags = [decode(Diag, data) for key, data in recs if key.endswith("/diag")]
    lines = []
    for i in sorted({d.agent_id for d in diags}):
        mine = [d for d in diags if d.agent_id == i]
        slack = [round(d.stamp_ns * 1e-9, 2) for d in mine if d.rung >= 2]
        gone = sorted({j for d in mine for j in d.gone_neighbours})
        oldest = max((max(d.neighbour_ages_ms.values(), default=0.0) for d in mine), default=0.0)
        lines.append(f"agent {i}: {len(mine)} plans, slack rung at {slack[:30]}, gone {gone}, "
                     f"oldest neighbour APT {oldest:.0f} ms")  # fmt: skip
    return "; ".join(lines)


def events(recs: list[tuple[str, bytes]], kind: str) -> list[Event]:
    # the world's on event, every other process's on event/<name>
    out = [decode(Event, data) for key, data in recs if "/event" in key]
    return [e for e in out if e.kind == kind]


def assert_mavlink_traffic(recs: list[tuple[str, bytes]], agents: int) -> None:
    """Every agent reported its MAVLink counters, and they show a real exchange."""
    last: dict[int, Event] = {}
    for e in events(recs, "mavlink"):
        last[int(e.detail["agent"])] = e
    assert sorted(last) == list(range(agents))
    for e in last.values():
        d = e.detail
        assert int(d["setpoints_sent"]) > 50 and int(d["telemetry_received"]) > 50, d
        assert int(d["mode_changes"]) == 1 and int(d["acks"]) >= 2, d  # offboard and arm


class VehicleProbe:
    """A second MAVLink client of one vehicle (its udpin link answers every client): reads the
    vehicle's own LOCAL_POSITION_NED and heartbeat, independently of the agent flying it."""

    def __init__(self, url: str) -> None:
        self.mav = mavlink2()
        self.conn = open_mavlink2(url, source_system=250, source_component=190)
        self.samples: list[tuple[float, np.ndarray]] = []  # (monotonic, NED position)
        self.modes: list[tuple[float, int]] = []
        self._hello = 0.0

    def read(self, duration: float) -> None:
        end = time.monotonic() + duration
        while time.monotonic() < end:
            now = time.monotonic()
            if now - self._hello > 0.5:  # a udpin peer only answers clients it has heard from
                self.conn.mav.heartbeat_send(
                    self.mav.MAV_TYPE_GCS, self.mav.MAV_AUTOPILOT_INVALID, 0, 0, 0
                )
                self._hello = now
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None or msg.get_srcComponent() != 1:
                continue
            if msg.get_type() == "LOCAL_POSITION_NED":
                self.samples.append((now, np.array([msg.x, msg.y, msg.z])))
            elif msg.get_type() == "HEARTBEAT":
                self.modes.append((now, msg.custom_mode))

    def moved(self) -> float:
        if len(self.samples) < 2:
            return 0.0
        return float(np.linalg.norm(self.samples[-1][1] - self.samples[0][1]))

    def close(self) -> None:
        self.conn.close()


# ----- pure pieces --------------------------------------------------------------------------------


def test_run_clock_takes_the_least_delayed_tick_and_never_runs_backwards() -> None:
    now = [100.0]
    clock = RunClock(window=1.0, clock=lambda: now[0])
    assert not clock.started and clock.now_s() == 0.0
    clock.observe(1_000_000_000, received=100.0)  # run time 1.0 at local 100.0
    clock.observe(1_020_000_000, received=100.05)  # pumped 30 ms late: ignored
    now[0] = 100.1
    assert clock.now_s() == pytest.approx(1.1)
    clock.observe(500_000_000, received=100.1)  # a much older tick cannot pull the clock back
    assert clock.now_s() == pytest.approx(1.1)
    now[0] = 101.5
    assert clock.now_s() == pytest.approx(2.5)
    now[0] = 101.6  # the window moved on: only the recent, 100 ms later tick counts ...
    clock.observe(2_500_000_000, received=101.6)
    assert clock.now_s() == pytest.approx(2.5)  # ... and the clock waits rather than go back
    now[0] = 101.7
    assert clock.now_s() == pytest.approx(2.6)
    clock.observe(2_650_000_000, received=101.7)
    assert clock.now_ns() == 2_650_000_000


def state(i: int, t: float, p: tuple[float, float, float], v: tuple[float, ...]) -> AgentState:
    return AgentState(stamp_ns=round(t * 1e9), seq=1, agent_id=i, p=p, vel=v)  # type: ignore[arg-type]


def test_external_world_brings_states_to_its_time_and_detects_arrival() -> None:
    ext = ExternalVehicles(exit_slots={0: np.array([1.0, 0, 1]), 1: np.array([5.0, 0, 1])})
    snap = ext.step(
        2.0,
        {
            0: state(0, 1.95, (0.8, 0.0, 1.0), (1.0, 0.0, 0.0)),  # 50 ms old: extrapolated
            1: state(1, 1.0, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),  # 1 s old: unknown, left out
        },
    )
    assert sorted(snap.truth) == [0]
    assert snap.truth[0][:3] == pytest.approx([0.85, 0.0, 1.0])
    assert snap.newly_arrived == () and not snap.arrived
    snap = ext.step(2.5, {0: state(0, 2.2, (0.95, 0.0, 1.0), (0.5, 0.0, 0.0))})
    assert snap.truth[0][0] == pytest.approx(1.0)  # 0.3 s old: extrapolated 0.1 s at most
    assert snap.newly_arrived == (0,) and snap.arrived == {0}
    assert ext.step(2.6, {0: state(0, 2.6, (1.0, 0, 1), (0, 0, 0))}).newly_arrived == ()


# ----- processes ----------------------------------------------------------------------------------


def test_mavlink_sim_with_the_sim_clock_is_bad_input_in_one_line(tmp_path: Path) -> None:
    proc = start(tmp_path, "hw-static-4", "--vehicles", "mavlink-sim", "--clock", "sim")
    code, _out, err = finish(proc, 30)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--clock wall" in lines[0], err
    assert not (tmp_path / "runs").exists()  # nothing was started


def test_an_agent_without_its_vehicle_exits_3_with_a_clear_error(tmp_path: Path) -> None:
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(to_toml(resolve("hw-static-4")))
    port = free_udp_port()  # nobody listens there
    with Bus(BusConfig.hub(), "hub") as hub:
        endpoint = hub.locators()[0]
        proc = subprocess.Popen(
            [sys.executable, "-m", "agents", "--run", "novehicle", "--connect", endpoint,
             "--scenario", str(scenario), "--clock", "wall", "--id", "0",
             "--vehicle-url", f"udpout:127.0.0.1:{port}", "--vehicle-timeout", "1"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        code, _out, err = finish(proc, 30)
    assert code == 3
    assert f"no heartbeat from a vehicle on udpout:127.0.0.1:{port}" in err, err


def test_an_agent_started_by_hand_flies_its_own_vehicle(tmp_path: Path) -> None:
    """`swarm agent --vehicle-url` joins a MAVLink launch: the launcher spawned vehicle 2 and
    wrote where it listens (launch.json); agent 2, started by hand, connects to it and flies."""
    args = ("hw-dynamic-3", "--vehicles", "mavlink-sim", "--clock", "wall",
            "--external-agent", "2", "--timeout", "90")  # fmt: skip
    with launched(tmp_path, "mvjoin", *args) as launch:
        url = launch.info["vehicle_urls"]["2"]
        endpoint = launch.info["endpoints"][0]
        certs = tmp_path / "runs" / "mvjoin" / "certs"
        tls = ("--cert", str(certs / "agent-2.pem"), "--key", str(certs / "agent-2.key"),
               "--ca", str(certs / "ca.pem"))  # fmt: skip
        agent_args = ("--connect", endpoint, "--run", "mvjoin", "--id", "2", "--clock", "wall",
                      "--vehicle-url", url, *tls)  # fmt: skip
        with hand_started_agent(tmp_path, *agent_args) as agent:
            _code, m = launch.finish(120)
            assert agent.wait(timeout=15) == 0  # it leaves when the launcher does
    assert m["ended"] == "finished" and m["arrived"] == 3, m
    assert m["collisions"] == 0, m
    assert_mavlink_traffic(records(tmp_path, "mvjoin"), 3)


def test_hw_static_4_flies_through_mavlink_vehicles(tmp_path: Path) -> None:
    sim = subprocess.run(
        [*SWARM, "simulate", "hw-static-4", "--json"], capture_output=True, text=True, cwd=tmp_path
    )
    reference = json.loads(sim.stdout)
    code, m, info = launch_mavlink(tmp_path, "hw-static-4", "mvs4", "--set", "run.duration=40")
    assert sorted(n for n in info["pids"] if n.startswith("vehicle-")) == [
        f"vehicle-{i}" for i in range(4)
    ]
    recs = records(tmp_path, "mvs4")
    assert_mavlink_traffic(recs, 4)
    note = (
        f"(`swarm simulate hw-static-4` itself: {reference['collisions']} collisions, "
        f"{reference['tube_violations']} tube violations, {reference['arrived']}/4 arrived) "
        f"{flight_summary(recs)}"
    )
    assert m["ended"] == "finished" and m["died"] == {}, m
    assert m["collisions"] == 0 and m["d_min_m"] >= m["r_min_m"], f"{m} {note}"
    assert m["tube_violations"] == 0 and m["arrived"] == 4, f"{m} {note}"
    assert code == 0, f"{m} {note}"


def test_hw_dynamic_3_flies_through_mavlink_vehicles(tmp_path: Path) -> None:
    code, m, _info = launch_mavlink(tmp_path, "hw-dynamic-3", "mvd3")
    assert_mavlink_traffic(records(tmp_path, "mvd3"), 3)
    assert m["ended"] == "finished" and m["died"] == {}, m
    assert m["min_obstacle_distance_m"] is not None  # the obstacle moved and was measured
    assert m["min_obstacle_distance_m"] > m["r_min_m"] / 2, m  # never touches the vehicle
    assert m["collisions"] == 0 and m["d_min_m"] >= m["r_min_m"], m
    # In real time the hull a UAV plans with may be older than in the lockstep: the scenario
    # is refreshed twice a step (tube.wall_updates_per_step), without which 5 of 10 runs had
    # 1-6 agent-steps up to 2.1 cm out of the tube next to the intruding vehicle.
    assert m["tube_violations"] == 0 and m["arrived"] == 3, m
    assert code == 0, m


def test_setpoint_loss_holds_the_vehicle_and_neighbours_keep_clear(tmp_path: Path) -> None:
    """SIGKILL agent 3 mid-flight: its vehicle, no longer fed setpoints, fails safe to Hold and
    stays put, and the others treat agent 3 as non-cooperative (silent) and keep r_min from it.
    SIGKILL vehicle 2: agent 2 says its vehicle is lost and turns into a non-cooperative hold."""
    run, s = "mvkill", resolve("hw-static-4")
    proc = start(
        tmp_path, "hw-static-4", "--vehicles", "mavlink-sim", "--clock", "wall", "--json",
        "--run", run, "--set", "run.duration=14", "--timeout", "60",
    )  # fmt: skip
    info: dict[str, Any] = {"pids": {}}
    probe: VehicleProbe | None = None
    try:
        info = launch_info(tmp_path, run)
        probe = VehicleProbe(info["vehicle_urls"]["3"])
        deadline = time.monotonic() + 30
        while probe.moved() < 0.3:  # flying: the run has started and agent 3 is under way
            assert time.monotonic() < deadline and proc.poll() is None, "vehicle 3 never moved"
            probe.read(0.1)
        os.kill(info["pids"]["agent-3"], signal.SIGKILL)
        os.kill(info["pids"]["vehicle-2"], signal.SIGKILL)
        killed_at = time.monotonic()
        probe.read(4.0)
        code, out, err = finish(proc, 60)
    finally:
        if probe is not None:
            probe.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        children_gone(info)
    m = json.loads(out.strip().splitlines()[-1])
    assert m["ended"] == "finished", (m, err[-2000:])
    assert set(m["died"]) == {"agent-3", "vehicle-2"}, m

    # The vehicle: Hold within the setpoint timeout (0.5 s) and a little, then it stays put.
    hold_at = next(t for t, mode in probe.modes if t > killed_at and mode == PX4_HOLD)
    assert hold_at - killed_at < 2.0
    settled = [p for t, p in probe.samples if t > hold_at + 1.5]
    assert len(settled) > 30
    spread = np.ptp(np.array(settled), axis=0)
    assert np.all(spread < 0.01), spread
    held = ned_to_enu(settled[-1])

    recs = records(tmp_path, run)
    # The others: agent 3 is silent to them (older than silent_after: non-cooperative) and no
    # one comes closer to where its vehicle holds than r_min.
    diags = [decode(Diag, d) for k, d in recs if k.endswith("/diag")]
    late = [d for d in diags if d.agent_id in (0, 1) and 3 in d.neighbour_ages_ms]
    assert late and max(d.neighbour_ages_ms[3] for d in late) > s.agent.silent_after * 1e3
    truths = [decode(AgentState, d) for k, d in recs if k.endswith("/truth")]
    gone_at = max(t.stamp_ns for t in truths if t.agent_id == 3)  # its last own measurement
    assert np.linalg.norm(ned_to_enu(probe.samples[-1][1]) - held) < 0.01
    others = np.array([t.p for t in truths if t.agent_id in (0, 1) and t.stamp_ns > gone_at])
    assert len(others) > 100  # they flew on
    scale = np.array([1.0, 1.0, s.planner.theta_z])  # the ellipsoidal distance of the metrics
    d = np.linalg.norm((others - held) / scale, axis=1)
    assert d.min() >= s.planner.r_min, d.min()
    # Agent 2 lost its vehicle: an event, then non-cooperative APTs that hold one point.
    lost = events(recs, "vehicle.lost")
    assert [e.source for e in lost] == ["agent-2"]
    apts = [decode(AptMsg, d) for k, d in recs if k.endswith("agent/2/apt")]
    after = [a for a in apts if a.stamp_ns >= lost[0].stamp_ns]
    assert after and all(not a.cooperative for a in after)
    assert all(np.ptp(np.array(a.points), axis=0).max() == 0.0 for a in after)
    assert code in (0, 1)  # a mission with two agents down may fail; the run itself did not
