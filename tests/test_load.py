"""A load nemesis: the wall-clock swarm on a computer that is slower or busier than it was
built on slows down and never leaves the tube (agents.lead, docs/METHOD.md "Real time")."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import pytest

from swarm_runtime.config.scenario import resolve
from swarm_runtime.world_node import HULL_LAG_STEPS
from tests.launching import busy_processes, launched

# Quiet arrival under the wall clock on the 2-core machines of the class, at most (docs/
# BENCHMARKS.md, "Real time under load"); a loaded run may take twice as long.
QUIET_ARRIVAL_S = {"paper-dynamic-12": 30.0, "hw-dynamic-3": 10.0}

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def _fly(tmp_path: Path, scenario: str, cpus: set[int] | None = None) -> dict[str, Any]:
    run = f"load{os.getpid()}-{time.monotonic_ns() % 10**9}"
    args = (scenario, "--clock", "wall", "--stop-after", "90", "--no-record")
    with launched(tmp_path, run, *args, cpus=cpus) as launch:
        code, summary = launch.finish(timeout=240.0)
    brief = {k: summary.get(k) for k in ("arrived", "t_finish_s", "collisions", "d_min_m",
             "tube_violations", "min_boundary_clearance_m", "obstacle_collisions", "ended",
             "died", "state_to_cmd", "budget")}  # fmt: skip
    assert code in (0, 1), str(brief)  # 1: the verdict failed; the test says which check
    return summary


def _safe_and_arrived(s: dict[str, Any], agents: int) -> None:
    assert s["arrived"] == agents, s
    assert s["collisions"] == 0 and s["obstacle_collisions"] == 0, s
    assert s["tube_violations"] == 0, s
    assert s["t_finish_s"] <= 2 * QUIET_ARRIVAL_S[s["scenario"]], s


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs CPU affinity (Linux)")
def test_the_whole_swarm_on_one_core_slows_down_and_stays_in_the_tube(tmp_path: Path) -> None:
    """Every process of the run on core 0: the state-to-command path takes longer than on
    two quiet cores (how much longer depends on the CPU); the agents plan that far ahead, the
    run's clock slows to what the tube service keeps up with (never a planning step ahead of
    the hulls), and every agent arrives without leaving the tube. Planning slots jitter on one
    core, and a plan made less than a step after the last once restarted the state observer
    from the raw measurement: agents a few centimetres outside the tube (or its altitude
    band) in most runs, up to 3.4 cm (docs/BENCHMARKS.md, "Real time under load")."""
    s = _fly(tmp_path, "paper-dynamic-12", cpus={0})
    _safe_and_arrived(s, 12)
    # The agents led for what they measured: how slow one core makes the state-to-command
    # path depends on the machine (p50 36-53 ms on one AMD EPYC vCPU, 15 ms on a faster one),
    # so the test holds the lead to the measured response, not to a figure: at least the
    # median response, up to the most an agent leads by (beyond it, it slows down instead).
    scenario = resolve("paper-dynamic-12")
    b, h = s["budget"], scenario.planner.h
    most = 1e3 * scenario.agent.lead_max_share * h
    assert b is not None and b["max_lead_ms"] >= min(b["response_p50_ms"], most), b
    # The run's clock never ran more than a planning step ahead of the hulls: it waited for
    # them instead (how long depends on the machine: 0.86-0.92 of real time on AMD EPYC), and
    # never faster than real time.
    lag_limit_ms = 1e3 * HULL_LAG_STEPS * h + 1.0
    assert s["state_to_cmd"]["hull_lag_max_ms"] <= lag_limit_ms, s["state_to_cmd"]
    assert s["realtime_factor"] <= 1.01, s


def test_two_busy_processes_beside_the_swarm_change_nothing_that_matters(tmp_path: Path) -> None:
    """hw-dynamic-3 beside two processes that spin at normal priority: processes start seconds
    apart and every step waits for a core; the vehicle drives into the tube from t = 0, so the
    run's clock must not start before every agent is there to get out of its way."""
    with busy_processes(2):
        s = _fly(tmp_path, "hw-dynamic-3")
    _safe_and_arrived(s, 3)
    assert s["budget"] is not None and s["budget"]["max_lead_ms"] > 0.0, s["budget"]
