"""Processes that come back: an agent frozen with SIGSTOP for 3 s, past its link lease, is
dropped (under the sim clock from the lock-step barrier); after SIGCONT its session reconnects,
the world admits it again at a tick (sim clock) or it re-syncs to the run clock (wall clock), it
flies on to its exit, and the launcher says so (`rejoined` in the summary, a "process.rejoined"
event in the log).

A real launch (tests/launching.py: every process it started is gone afterwards, by pid)."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
from launching import launched

from swarm_runtime.messages import Event, decode
from tools.logs import open_log

pytestmark = [pytest.mark.slow]  # a launch


@pytest.mark.parametrize("clock", ["sim", pytest.param("wall", marks=pytest.mark.realtime)])
def test_a_frozen_agent_that_resumes_rejoins_the_run(tmp_path: Path, clock: str) -> None:
    log = tmp_path / "run.mcap"
    run = f"rejoin-{clock}-{os.getpid()}"
    args = ("square-swap-4", "--clock", clock, "--out", str(log))
    with launched(tmp_path, run, *args) as launch:
        deadline = time.monotonic() + 120
        while not log.exists() or log.stat().st_size < 60_000:  # the flight is under way
            assert launch.proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        agent = launch.info["pids"]["agent-1"]
        os.kill(agent, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(agent, signal.SIGCONT)
        code, summary = launch.finish(240)
    assert summary["ended"] == "finished", summary
    assert summary["rejoined"] == ["agent-1"], summary
    assert summary["died"] == {}
    assert summary["arrived"] == 4 and summary["collisions"] == 0, summary
    assert code == 0
    events = [decode(Event, m.data) for m in open_log(log).messages(["*/event*"])]
    rejoined = [e for e in events if e.kind == "process.rejoined"]
    assert rejoined, "the log says it came back"
    if clock == "wall":
        return
    kinds = [(e.kind, e.detail.get("process")) for e in events if e.source == "world"]
    left = kinds.index(("process.left", "agent-1"))
    assert kinds.index(("process.rejoined", "agent-1")) > left
