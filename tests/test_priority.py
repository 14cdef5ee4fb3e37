"""Real-time priority for the state-to-command path: checks and refusals (no launch here; the
launch that runs under it is in tests/test_runtime.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from swarm_runtime import priority
from swarm_runtime.launch_plan import LaunchPlan
from tools.launch import ENTRIES, realtime_problem_for


def test_a_priority_out_of_range_is_named() -> None:
    assert priority.range_problem(10) == ""
    assert "1..99" in priority.range_problem(100)
    with pytest.raises(priority.PriorityError, match=r"1\.\.99"):
        priority.set_realtime(0)


def test_no_permission_is_one_clear_line_and_leaves_the_thread_as_it_was(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def refuse(_pid: int, _policy: int, _param: os.sched_param) -> None:
        raise PermissionError(1, "Operation not permitted")

    before = os.sched_getscheduler(0)
    monkeypatch.setattr(priority.os, "sched_setscheduler", refuse)
    problem = priority.realtime_problem(10)
    assert "not permitted" in problem and "CAP_SYS_NICE" in problem and "ulimit -r 10" in problem
    monkeypatch.undo()
    assert os.sched_getscheduler(0) == before


def test_the_check_undoes_what_it_tried() -> None:
    if priority.realtime_problem(10):
        pytest.skip("this user may not use real-time priority")
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_rt_priority_is_for_the_wall_clock_only(tmp_path: Path) -> None:
    assert "--clock wall" in realtime_problem_for(10, "sim")
    assert realtime_problem_for(0, "sim") == ""
    with pytest.raises(ValueError, match="--clock wall"):
        LaunchPlan(run_id="r", scenario_path=tmp_path / "s.toml", agents=1, entries=ENTRIES,
                   rt_priority=10)  # fmt: skip
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "launch", "--rt-priority", "10", "--no-record"],
        cwd=tmp_path, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2
    assert "--rt-priority needs --clock wall" in done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
    by_hand = subprocess.run(
        [sys.executable, "-m", "tools.cli", "agent", "--connect", "tcp/127.0.0.1:1", "--run",
         "r", "--id", "0", "--rt-priority", "10"],
        cwd=tmp_path, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert by_hand.returncode == 2 and "--rt-priority needs --clock wall" in by_hand.stderr
    assert "must be in" not in realtime_problem_for(99, "wall", headroom=0)  # one process: 99
    assert "1..98" in realtime_problem_for(99, "wall")  # a launch's carriers run one above


def test_only_the_path_processes_get_the_argument(tmp_path: Path) -> None:
    plan = LaunchPlan(
        run_id="r", scenario_path=tmp_path / "s.toml", agents=2, clock="wall", rt_priority=7,
        entries=ENTRIES, record=tmp_path / "r.mcap",
    )  # fmt: skip
    marked = {
        s.name: s.argv[s.argv.index("--rt-priority") + 1]
        for s in plan.processes("tcp/127.0.0.1:1")
        if "--rt-priority" in s.argv
    }  # not the tube service, not the recorder; the carrier above the agents
    assert marked == {"agent-0": "7", "agent-1": "7", "world": "8"}
    plan = LaunchPlan(
        run_id="r", scenario_path=tmp_path / "s.toml", agents=1, clock="wall", rt_priority=7,
        entries=ENTRIES, vehicles="mavlink-sim", vehicle_starts=((0.0, 0.0, 1.0),),
    )  # fmt: skip
    marked = {
        s.name: s.argv[s.argv.index("--rt-priority") + 1]
        for s in plan.processes("tcp/127.0.0.1:1")
        if "--rt-priority" in s.argv
    }
    assert marked == {"agent-0": "7", "vehicle-0": "8", "world": "8"}
    with pytest.raises(ValueError, match=r"1\.\.98"):
        LaunchPlan(run_id="r", scenario_path=tmp_path / "s.toml", agents=1, clock="wall",
                   entries=ENTRIES, rt_priority=99)  # fmt: skip
