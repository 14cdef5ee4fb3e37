"""RunAnalyzer: the metrics of a run from its messages, as `swarm launch` and `swarm analyze` do."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.config.scenario import resolve
from swarm_runtime.convert import apt_to_msg
from swarm_runtime.keys import Keys
from swarm_runtime.messages import Diag, encode
from tools.analyze import RunAnalyzer

H = 0.2
K = 15


def _apt(analyzer: RunAnalyzer, agent: int, t0_s: float, x: float, seq: int) -> None:
    t0 = round(t0_s * 1e9)
    points = np.tile([x, 0.0, 1.0], (K, 1))
    analyzer.feed(analyzer.keys.apt(agent), encode(apt_to_msg(agent, points, t0, H, t0, seq)))


def test_planned_separation_pairs_plans_made_at_different_times() -> None:
    """Under the wall clock no two agents plan at the same time: each new plan is measured
    against the neighbour's plan in force when it was made, at the new plan's first point."""
    keys = Keys("r")
    analyzer = RunAnalyzer(scenario=resolve("corridor-swap-2"), keys=keys)
    _apt(analyzer, 0, 0.0, 0.0, 1)
    _apt(analyzer, 1, 0.1, 0.3, 1)  # against agent 0's plan of t = 0: 0.3 m
    _apt(analyzer, 0, 0.2, 0.05, 2)  # against agent 1's plan of t = 0.1: 0.25 m
    _apt(analyzer, 1, 0.3, 0.5, 2)  # 0.45 m
    assert analyzer.finish().d_min_planned_m == pytest.approx(0.25)


def test_announcements_are_not_plans_and_aligned_plans_pair_as_before() -> None:
    keys = Keys("r")
    analyzer = RunAnalyzer(scenario=resolve("corridor-swap-2"), keys=keys)
    _apt(analyzer, 0, 0.0, 0.0, 1)
    _apt(analyzer, 1, 0.0, 0.1, 1)  # both announce at t = 0, 0.1 m apart (measurements)
    for agent in (0, 1):
        diag = Diag(stamp_ns=0, seq=1, agent_id=agent, rung=0)
        analyzer.feed(keys.diag(agent), encode(diag))
    _apt(analyzer, 0, 0.2, 0.0, 2)
    _apt(analyzer, 1, 0.2, 0.42, 2)  # the sim clock: same times
    assert analyzer.finish().d_min_planned_m == pytest.approx(0.42)
