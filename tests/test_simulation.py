"""The one-process simulation against its targets: every built-in scenario flown to the end, every
agent arriving with no collision, no tube violation, planned separation >= r'_min, no rung-3
step, and the paper scenarios finishing no later than the paper's t_finish.

Three seeds of the small scenarios and one of each paper scenario (the ten-seed figures are the
benchmark's: `python -m tools.bench reproduce --json --all --workers 1`, docs/REPRODUCTION.md).
Solve times are the benchmark's too: a test does not time anything.
"""

from __future__ import annotations

import pytest

from swarm_runtime.config.scenario import resolve
from tools.simulate import simulate

pytestmark = [pytest.mark.slow]  # whole flights

PAPER_T_FINISH_S = {"paper-static-10": 42.20, "paper-dynamic-12": 49.20}
CASES = [
    *[(name, seed) for name in ("corridor-swap-2", "square-swap-4") for seed in (0, 1, 2)],
    *[(name, 0) for name in ("paper-static-10", "paper-dynamic-12", "hw-static-4", "hw-dynamic-3")],
]


@pytest.mark.parametrize(("name", "seed"), CASES)
def test_every_target_of_the_simulation_holds(name: str, seed: int) -> None:
    m = simulate(resolve(name, [f"run.seed={seed}"])).metrics
    assert m.arrived == m.agents, m.holding_why
    assert m.collisions == 0 and m.d_min_m >= m.r_min_m, m.d_min_m
    assert m.tube_violations == 0, m.min_boundary_clearance_m
    assert m.d_min_planned_m >= m.r_safe_m, m.d_min_planned_m
    assert m.fallbacks.get("3", 0) == 0
    if name in PAPER_T_FINISH_S:
        assert m.t_finish_s is not None and m.t_finish_s <= PAPER_T_FINISH_S[name]
