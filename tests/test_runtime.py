"""The multi-process runtime: two sim-clock launches alike (test_determinism.py: alike with the
one-process simulation too), staggered wall-clock slots, real-time priority, stop
paths without orphans, a killed agent, garbage on the bus, and an agent joining by hand.

Every test launches real processes (`swarm launch` as a subprocess, in a temporary folder) and
checks, by the process ids the launcher wrote to launch.json, that none is left behind.
"""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from launching import hand_started_agent, launched

from swarm_runtime.bus import Bus
from swarm_runtime.bus_config import BusConfig
from swarm_runtime.keys import Keys
from swarm_runtime.messages import ClockTick, Diag, decode
from swarm_runtime.priority import realtime_problem, thread_policies
from tools.logs import open_log


def run_launch(
    cwd: Path, *args: str, timeout: float = 120.0, run: str | None = None
) -> tuple[int, dict, dict]:
    run = run or f"t{os.getpid()}-{time.monotonic_ns() % 10**9}"
    with launched(cwd, run, *args) as launch:
        code, summary = launch.finish(timeout)
    return code, summary, launch.info


def _payloads(path: Path) -> dict[str, list[bytes]]:
    """Every payload per key, in order; without the sender's session (random per process
    start), the diagnostics' wall-time fields and the scene's timestamps (on the log's axis:
    run time anchored at each launch's own wall-clock start)."""
    out: dict[str, list[bytes]] = {}
    for m in open_log(path).messages():
        key = m.key.split("/", 2)[2]  # drop swarm/<run>/
        data = m.data
        if key == "scene":
            d = json.loads(data)
            for item in (*d["entities"], *d["deletions"]):
                item.pop("timestamp")
            data = json.dumps(d, sort_keys=True).encode()
        else:
            d = json.loads(data)
            d.pop("session", None)
            if key.endswith("/diag"):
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


@dataclass
class WallFlight:
    """One wall-clock square-swap-4 launch, watched while it flies; shared by the tests below."""

    code: int
    summary: dict
    log: Path
    rt_problem: str  # why --rt-priority could not be asked for here ("" when it was)
    policies: dict[str, set[int]]  # process -> the scheduling policies of its threads
    levels: dict[str, int]  # process -> its main thread's priority
    launcher_main: int
    launcher_all: set[int]


@pytest.fixture(scope="module")
def wall_flight(tmp_path_factory: pytest.TempPathFactory) -> WallFlight:
    """With --rt-priority 10 where this machine allows it (one flight serves the staggered
    slots and the priorities: the wall-clock tier runs alone, every flight of it counts)."""
    tmp_path = tmp_path_factory.mktemp("wall")
    log = tmp_path / "w.mcap"
    problem = realtime_problem(10)
    args = ["square-swap-4", "--clock", "wall", "--out", str(log)]
    args += [] if problem else ["--rt-priority", "10"]
    with launched(tmp_path, f"wall-{os.getpid()}", *args) as launch:
        pids = launch.info["pids"]
        path = ["world", *(f"agent-{i}" for i in range(4))]
        deadline = time.monotonic() + 30.0
        while not problem and time.monotonic() < deadline:  # each sets its policy once started
            if all(os.sched_getscheduler(pids[n]) == os.SCHED_RR for n in path):
                break
            time.sleep(0.1)
        policies = {n: set(thread_policies(pid).values()) for n, pid in pids.items()}
        levels = {n: os.sched_getparam(pids[n]).sched_priority for n in path}
        launcher = launch.info["launcher_pid"]
        launcher_main = os.sched_getscheduler(launcher)
        launcher_all = set(thread_policies(launcher).values())
        code, summary = launch.finish(120)
    return WallFlight(code, summary, log, problem, policies, levels, launcher_main, launcher_all)


@pytest.mark.slow
@pytest.mark.realtime
def test_wall_clock_agents_plan_in_their_staggered_slots(wall_flight: WallFlight) -> None:
    """Under the wall clock the launcher staggers agent i by i h / N on the run clock: every
    plan of agent i is made from a measurement in its slot (the first 50 Hz frame at or after
    k h + i h / N), whenever its process started, so the swarm's solves spread over the step;
    the mission succeeds, latency is measured and no deadline is missed."""
    summary = wall_flight.summary
    assert wall_flight.code == 0, summary
    assert summary["arrived"] == 4 and summary["collisions"] == 0
    assert summary["state_to_cmd"]["n"] > 100
    assert summary["deadlines_missed"] == 0
    h_ns, frame_ns = 200_000_000, 20_000_000
    offsets: dict[int, set[int]] = {}
    for m in open_log(wall_flight.log).messages(["*/diag"]):
        d = decode(Diag, m.data)
        slot = d.agent_id * h_ns // 4
        offsets.setdefault(d.agent_id, set()).add((d.stamp_ns - slot) % h_ns)
    assert sorted(offsets) == [0, 1, 2, 3]
    for i, seen in offsets.items():
        assert all(o < frame_ns + 1_000_000 or o > h_ns - 1_000_000 for o in seen), (i, seen)


@pytest.mark.slow
@pytest.mark.realtime
def test_rt_priority_runs_the_state_to_command_path_under_sched_rr(wall_flight: WallFlight) -> None:
    """With --rt-priority the agents (at 10), the world and the launcher's router threads (at
    11, above the agents) run under SCHED_RR; the tube service and the launcher's own thread
    stay normal (their work is off the path); the mission flies as without it."""
    if wall_flight.rt_problem:
        pytest.skip(wall_flight.rt_problem)
    for name in ["world", *(f"agent-{i}" for i in range(4))]:
        assert wall_flight.policies[name] == {os.SCHED_RR}, (name, wall_flight.policies[name])
    assert wall_flight.levels == {"world": 11, **{f"agent-{i}": 10 for i in range(4)}}
    assert wall_flight.policies["tube"] == {os.SCHED_OTHER}
    assert wall_flight.launcher_main == os.SCHED_OTHER
    assert os.SCHED_RR in wall_flight.launcher_all  # the router's threads
    assert wall_flight.code == 0, wall_flight.summary
    assert wall_flight.summary["arrived"] == 4 and wall_flight.summary["collisions"] == 0


@pytest.mark.slow
def test_timeout_stops_everything(tmp_path: Path) -> None:
    code, summary, _ = run_launch(tmp_path, "paper-dynamic-12", "--timeout", "3", "--no-record")
    assert code == 3
    assert summary["ended"] == "timeout"


@pytest.mark.slow
def test_sigterm_to_the_launcher_stops_everything(tmp_path: Path) -> None:
    with launched(tmp_path, "sigterm-test", "paper-dynamic-12", "--no-record") as launch:
        time.sleep(1.0)
        launch.proc.send_signal(signal.SIGTERM)
        code, summary = launch.finish(30)
    assert code == 130
    assert summary["ended"] == "interrupted"


@pytest.mark.slow
def test_dead_world_is_a_runtime_fault_and_dead_agent_is_reported(tmp_path: Path) -> None:
    log = tmp_path / "d.mcap"
    with launched(tmp_path, "kill-test", "paper-dynamic-12", "--out", str(log)) as launch:
        _wait_for_ticks(log, 5)  # past start-up: the swarm is flying
        os.kill(launch.info["pids"]["agent-3"], signal.SIGKILL)
        time.sleep(1.0)
        os.kill(launch.info["pids"]["world"], signal.SIGKILL)
        code, summary = launch.finish(60)
    assert code == 3
    assert summary["ended"] == "child-died"
    assert summary["died"]["agent-3"] == -signal.SIGKILL
    assert summary["died"]["world"] == -signal.SIGKILL


@pytest.mark.slow
def test_a_killed_agent_is_reported_and_the_others_go_on(tmp_path: Path) -> None:
    log = tmp_path / "k.mcap"
    args = ("square-swap-4", "--out", str(log), "--set", "run.duration=20")
    with launched(tmp_path, "agent-kill", *args) as launch:
        _wait_for_ticks(log, 5)
        os.kill(launch.info["pids"]["agent-2"], signal.SIGKILL)
        code, summary = launch.finish(90)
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
    # Every tick after the death names it gone (liveliness, as the world saw it leave), so the
    # others treat it as non-cooperative at once instead of after `silent_after`.
    gone = [(t.t_ns, t.gone) for m in open_log(log).messages(["*/clock"])
            if (t := decode(ClockTick, m.data)).t_ns > last[2] + 0.5e9]  # fmt: skip
    assert gone and all(names == ["agent-2"] for _, names in gone), gone[:3]


@pytest.mark.slow
@pytest.mark.realtime
def test_under_the_wall_clock_a_killed_agent_is_gone_for_the_others_at_once(tmp_path: Path) -> None:
    """Liveliness, not the silence deadline: within a step or two of the SIGKILL every other
    agent plans with the dead one as gone (non-cooperative, held where it brakes to)."""
    log = tmp_path / "wk.mcap"
    args = ("square-swap-4", "--clock", "wall", "--out", str(log), "--set", "run.duration=8")
    with launched(tmp_path, "wall-kill", *args) as launch:
        _wait_for_ticks(log, 10)
        os.kill(launch.info["pids"]["agent-2"], signal.SIGKILL)
        launch.finish(60)
    diags = [decode(Diag, m.data) for m in open_log(log).messages(["*/diag"])]
    last_of_2 = max(d.stamp_ns for d in diags if d.agent_id == 2)
    others = [d for d in diags if d.agent_id != 2 and d.stamp_ns > last_of_2]
    assert others
    assert all(2 not in d.gone_neighbours for d in diags if d.stamp_ns <= last_of_2)
    # silent_after is 0.6 s: everything planned from 0.4 s after the death on names it gone
    late = [d for d in others if d.stamp_ns > last_of_2 + 0.4e9]
    assert late and all(d.gone_neighbours == [2] for d in late), [
        (d.agent_id, d.stamp_ns, d.gone_neighbours) for d in late[:4]
    ]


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


@pytest.mark.slow
def test_garbage_on_every_key_is_rejected_and_the_run_completes(tmp_path: Path) -> None:
    run = "garbage-test"
    log = tmp_path / "g.mcap"
    keys = Keys(run)
    bad = [b"\xff\x00garbage", b'{"v": 1, "stamp_ns": 1, "seq": 1}', b'{"v":1,"p":[NaN,0,0]}']
    targets = [
        *(keys.agent(i, kind) for i in (0, 1) for kind in ("state", "hull", "apt", "cmd", "diag")),
        keys.clock(), keys.ack("world"), keys.tube_state(), keys.obstacle(0), keys.event(),
    ]  # fmt: skip
    # --insecure: anyone on the bus (what the receivers' own checks must survive; a secure
    # launch lets no such client in, tests/test_hostile_client.py)
    with launched(tmp_path, run, "corridor-swap-2", "--out", str(log), "--insecure") as launch:
        with Bus(BusConfig.member(launch.info["endpoints"][:1]), "attacker") as bus:
            pubs = [bus.publisher(k) for k in targets]
            deadline = time.monotonic() + 60
            while launch.proc.poll() is None and time.monotonic() < deadline:
                for pub in pubs:
                    for payload in bad:
                        pub.put(payload)
                time.sleep(0.01)
        _, summary = launch.finish(60)
    assert summary["ended"] == "finished"
    assert summary["collisions"] == 0 and summary["arrived"] == 2
    rejected = {}
    for m in open_log(log).messages(["*/diag"]):
        rejected.update(decode(Diag, m.data).rejected_msgs)
    assert any(k.endswith("/apt") for k in rejected), rejected
    assert open_log(log).info().metadata.get("rejected"), "the recorder counts what it refused"


@pytest.mark.slow
def test_an_agent_started_by_hand_joins_from_a_second_endpoint(tmp_path: Path) -> None:
    from swarm_runtime.ports import free_tcp_endpoint

    second = "tls/" + free_tcp_endpoint().split("/", 1)[1]
    args = ("corridor-swap-2", "--no-record", "--listen", "tls/127.0.0.1:0", "--listen", second,
            "--external-agent", "1")  # fmt: skip
    with launched(tmp_path, "join-test", *args) as launch:
        certs = tmp_path / "runs" / "join-test" / "certs"
        agent_args = ("--connect", second, "--run", "join-test", "--id", "1",
                      "--cert", str(certs / "agent-1.pem"), "--key", str(certs / "agent-1.key"),
                      "--ca", str(certs / "ca.pem"))  # fmt: skip
        with hand_started_agent(tmp_path, *agent_args) as agent:
            _, summary = launch.finish(90)
            assert agent.wait(timeout=15) == 0  # it leaves when the launcher does
    assert summary["ended"] == "finished"
    assert summary["arrived"] == 2
