"""The multi-process runtime: equivalence with the one-process simulation, determinism, stop
paths without orphans, a killed agent, garbage on the bus, and an agent joining by hand.

Every test launches real processes (`swarm launch` as a subprocess, in a temporary folder) and
checks, by the process ids the launcher wrote to launch.json, that none is left behind.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from launching import SWARM, children_gone, finish, launch_info, start

from swarm_runtime.bus import Bus, BusConfig
from swarm_runtime.config.scenario import resolve
from swarm_runtime.keys import Keys
from swarm_runtime.messages import AptMsg, Diag, decode
from tools.logs import open_log
from tools.simulate import simulate


def run_launch(
    cwd: Path, *args: str, timeout: float = 120.0, run: str | None = None
) -> tuple[int, dict, dict]:
    run = run or f"t{os.getpid()}-{time.monotonic_ns() % 10**9}"
    proc = start(cwd, *args, "--run", run, "--json")
    info: dict = {}
    try:
        info = launch_info(cwd, run)
        code, out, err = finish(proc, timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
        if info:
            children_gone(info)
    assert out.strip(), err
    return code, json.loads(out.strip().splitlines()[-1]), info


def apts_from_log(path: Path) -> dict[tuple[int, int], np.ndarray]:
    out = {}
    for m in open_log(path).messages(["*/apt"]):
        apt = decode(AptMsg, m.data)
        out[(apt.t0_ns, apt.agent_id)] = np.asarray(apt.points)
    return out


@pytest.mark.parametrize("name", ["corridor-swap-2", "paper-static-10", "paper-dynamic-12"])
def test_launch_gives_the_same_trajectories_as_simulate(tmp_path: Path, name: str) -> None:
    log = tmp_path / "run.mcap"
    _, summary, _ = run_launch(tmp_path, name, "--out", str(log))
    assert summary["ended"] == "finished"
    result = simulate(resolve(name), keep_steps=True)
    launched = apts_from_log(log)
    expected = {(s.t_ns, i): np.asarray(m.points) for s in result.steps for i, m in s.apts.items()}
    assert set(launched) == set(expected)
    worst = max(float(np.max(np.abs(launched[k] - expected[k]))) for k in expected)
    assert worst <= 1e-9
    assert summary["t_finish_s"] == result.metrics.t_finish_s
    assert summary["d_min_m"] == result.metrics.d_min_m


def _payloads(path: Path) -> dict[str, list[bytes]]:
    """Every payload per key, in order; diagnostics without their wall-time fields."""
    out: dict[str, list[bytes]] = {}
    for m in open_log(path).messages():
        key = m.key.split("/", 2)[2]  # drop swarm/<run>/
        data = m.data
        if key.endswith("/diag"):
            d = json.loads(data)
            for wall in ("assembly_ms", "solve_ms", "total_ms"):
                d.pop(wall)
            data = json.dumps(d, sort_keys=True).encode()
        out.setdefault(key, []).append(data)
    return out


def test_two_sim_clock_launches_are_identical(tmp_path: Path) -> None:
    logs = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    for log in logs:  # the same run id, in two folders: keys are part of the payloads
        folder = tmp_path / log.stem
        folder.mkdir()
        run_launch(folder, "corridor-swap-2", "--seed", "5", "--out", str(log), run="same-run")
    a, b = (_payloads(log) for log in logs)
    assert a.keys() == b.keys()
    for key in a:
        assert a[key] == b[key], key


def test_timeout_stops_everything(tmp_path: Path) -> None:
    code, summary, _ = run_launch(tmp_path, "paper-dynamic-12", "--timeout", "3", "--no-record")
    assert code == 3
    assert summary["ended"] == "timeout"


def test_sigterm_to_the_launcher_stops_everything(tmp_path: Path) -> None:
    run = "sigterm-test"
    proc = start(tmp_path, "paper-dynamic-12", "--run", run, "--no-record", "--json")
    info = {}
    try:
        info = launch_info(tmp_path, run)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        code, out, _ = finish(proc, 30)
    finally:
        if proc.poll() is None:
            proc.kill()
        if info:
            children_gone(info)
    assert code == 130
    assert json.loads(out.strip().splitlines()[-1])["ended"] == "interrupted"


def test_dead_world_is_a_runtime_fault_and_dead_agent_is_reported(tmp_path: Path) -> None:
    run = "kill-test"
    proc = start(tmp_path, "paper-dynamic-12", "--run", run, "--no-record", "--json")
    info = {}
    try:
        info = launch_info(tmp_path, run)
        time.sleep(4.0)  # past start-up: the swarm is flying
        os.kill(info["pids"]["agent-3"], signal.SIGKILL)
        time.sleep(1.0)
        os.kill(info["pids"]["world"], signal.SIGKILL)
        code, out, _ = finish(proc, 60)
    finally:
        if proc.poll() is None:
            proc.kill()
        if info:
            children_gone(info)
    summary = json.loads(out.strip().splitlines()[-1])
    assert code == 3
    assert summary["ended"] == "child-died"
    assert summary["died"]["agent-3"] == -signal.SIGKILL
    assert summary["died"]["world"] == -signal.SIGKILL


def test_a_killed_agent_is_reported_and_the_others_go_on(tmp_path: Path) -> None:
    run = "agent-kill"
    log = tmp_path / "k.mcap"
    proc = start(
        tmp_path, "square-swap-4", "--run", run, "--out", str(log), "--json",
        "--set", "run.duration=20",
    )  # fmt: skip
    info = {}
    try:
        info = launch_info(tmp_path, run)
        _wait_for_ticks(log, 5)
        os.kill(info["pids"]["agent-2"], signal.SIGKILL)
        code, out, _ = finish(proc, 90)
    finally:
        if proc.poll() is None:
            proc.kill()
        if info:
            children_gone(info)
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["ended"] == "finished"
    assert summary["died"] == {"agent-2": -signal.SIGKILL}
    assert code == 1  # not all arrived: a failed mission, not a crash
    assert 2 in summary["holding"]
    assert summary["collisions"] == 0
    # The others went on planning to the end of the run, around their dead neighbour.
    last = {}
    for m in open_log(log).messages(["*/diag"]):
        d = decode(Diag, m.data)
        last[d.agent_id] = d.stamp_ns
    assert all(last[i] >= 19.0e9 for i in (0, 1, 3)), last
    assert last[2] < 19.0e9


def _wait_for_ticks(log: Path, n: int, timeout: float = 30.0) -> None:
    """Wait until the run is n planning steps in (the recorder's file grows chunk by chunk)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if sum(1 for _ in open_log(log).messages(["*/agent/0/cmd"])) >= n:
                return
        except Exception:
            pass
        time.sleep(0.2)
    raise AssertionError("the run did not start")


def test_garbage_on_every_key_is_rejected_and_the_run_completes(tmp_path: Path) -> None:
    run = "garbage-test"
    log = tmp_path / "g.mcap"
    proc = start(tmp_path, "corridor-swap-2", "--run", run, "--out", str(log), "--json")
    info = {}
    keys = Keys(run)
    bad = [b"\xff\x00garbage", b'{"v": 1, "stamp_ns": 1, "seq": 1}', b'{"v":1,"p":[NaN,0,0]}']
    targets = [
        *(keys.agent(i, kind) for i in (0, 1) for kind in ("state", "hull", "apt", "cmd", "diag")),
        keys.clock(), keys.ack("world"), keys.tube_state(), keys.obstacle(0), keys.event(),
    ]  # fmt: skip
    try:
        info = launch_info(tmp_path, run)
        with Bus(BusConfig.member(info["endpoints"][:1]), "attacker") as bus:
            pubs = [bus.publisher(k) for k in targets]
            deadline = time.monotonic() + 60
            while proc.poll() is None and time.monotonic() < deadline:
                for pub in pubs:
                    for payload in bad:
                        pub.put(payload)
                time.sleep(0.01)
        _, out, _ = finish(proc, 60)
    finally:
        if proc.poll() is None:
            proc.kill()
        if info:
            children_gone(info)
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["ended"] == "finished"
    assert summary["collisions"] == 0 and summary["arrived"] == 2
    rejected = {}
    for m in open_log(log).messages(["*/diag"]):
        rejected.update(decode(Diag, m.data).rejected_msgs)
    assert any(k.endswith("/apt") for k in rejected), rejected
    assert open_log(log).info().metadata.get("rejected"), "the recorder counts what it refused"


def test_an_agent_started_by_hand_joins_from_a_second_endpoint(tmp_path: Path) -> None:
    from swarm_runtime.bus import free_tcp_endpoint

    run = "join-test"
    second = free_tcp_endpoint()
    proc = start(
        tmp_path, "corridor-swap-2", "--run", run, "--no-record", "--json",
        "--listen", "tcp/127.0.0.1:0", "--listen", second, "--external-agent", "1",
    )  # fmt: skip
    info = {}
    agent = None
    try:
        info = launch_info(tmp_path, run)
        agent = subprocess.Popen(
            [*SWARM, "agent", "--connect", second, "--run", run, "--id", "1"],
            cwd=tmp_path,
        )
        _, out, _ = finish(proc, 90)
        assert agent.wait(timeout=15) == 0  # it leaves when the launcher does
    finally:
        for p in (proc, agent):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        if info:
            children_gone(info)
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["ended"] == "finished"
    assert summary["arrived"] == 2
