"""A load nemesis: the wall-clock swarm on a computer that is slower or busier than it was
built on slows down and never leaves the tube (agents.lead, docs/METHOD.md "Real time")."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import pytest

from tests.launching import busy_processes, launched

# Quiet arrival of paper-dynamic-12 under the wall clock on the 2-core machines of the class
# (docs/BENCHMARKS.md, "Real time under load"): at most this; loaded runs may take twice as long.
QUIET_ARRIVAL_S = 30.0

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def _fly(tmp_path: Path, scenario: str, cpus: set[int] | None = None) -> dict[str, Any]:
    run = f"load{os.getpid()}-{time.monotonic_ns() % 10**9}"
    args = (scenario, "--clock", "wall", "--stop-after", "90", "--no-record")
    with launched(tmp_path, run, *args, cpus=cpus) as launch:
        code, summary = launch.finish(timeout=240.0)
    assert code == 0, summary
    return summary


def _safe_and_arrived(s: dict[str, Any], agents: int) -> None:
    assert s["arrived"] == agents, s
    assert s["collisions"] == 0 and s["obstacle_collisions"] == 0, s
    assert s["tube_violations"] == 0, s
    assert s["t_finish_s"] <= 2 * QUIET_ARRIVAL_S, s


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs CPU affinity (Linux)")
def test_the_whole_swarm_on_one_core_slows_down_and_stays_in_the_tube(tmp_path: Path) -> None:
    """Every process of the run on core 0: the state-to-command path takes about five times
    as long as on two quiet cores; the agents plan that far ahead, and every agent arrives."""
    s = _fly(tmp_path, "paper-dynamic-12", cpus={0})
    _safe_and_arrived(s, 12)
    assert s["state_to_cmd"]["p50_ms"] > 40.0, s["state_to_cmd"]  # it was loaded
    assert s["budget"]["max_lead_ms"] >= 50.0, s["budget"]  # and the agents led for it


def test_two_busy_processes_beside_the_swarm_change_nothing_that_matters(tmp_path: Path) -> None:
    with busy_processes(2):
        s = _fly(tmp_path, "paper-dynamic-12")
    _safe_and_arrived(s, 12)
    assert s["budget"] is not None and s["budget"]["max_lead_ms"] > 0.0, s["budget"]
