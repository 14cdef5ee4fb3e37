"""Determinism that does not depend on the caller: in-process `simulate()`, `swarm simulate` and
`swarm launch --clock sim` fly the same run to the bit (`==`, no tolerance), on a paper
scenario with faults (latency with jitter, drop, an agent killed, the tube service restarted)
and on generated scenarios (the same verdict, from the same flight), also when the caller's
environment asks for two BLAS threads.

Promised on one machine only: across CPU vendors OpenBLAS runs other kernels, whose last bits
differ (docs/ARCHITECTURE.md, Determinism).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest
from launching import launched
from threadpoolctl import threadpool_info, threadpool_limits

from swarm_runtime.config.scenario import resolve, tree_to_toml
from swarm_runtime.messages import AptMsg, decode
from tools.generate import FAMILIES, generate
from tools.logs import open_log
from tools.simulate import simulate

pytestmark = [pytest.mark.slow]  # whole flights, three ways

FAULTED = [
    'faults.links=[{links=["agent-*->agent-*"], kinds=["apt"], latency=0.1, jitter=0.03, '
    "drop=0.1}]",
    'faults.events=[{at=8.0, process="agent-5", action="kill"}, '
    '{at=5.0, process="tube", action="restart", duration=2.0}]',
    "run.duration=18",  # past the kill and the restart, and 10 s of the faulted flight after
]
# (scenario, --set overrides, BLAS threads the caller asks for: None leaves its environment)
GENERATED = Path(__file__).parent / "scenarios"  # from `swarm scenarios generate`
CASES = {
    "corridor-swap-2": ("corridor-swap-2", [], None),
    "paper-dynamic-12-faulted": ("paper-dynamic-12", FAULTED, None),
    # generated scenarios nobody tuned for: a neck in a bend, and two crossing obstacles
    "gen-bottleneck-15-two-blas-threads": (str(GENERATED / "gen-bottleneck-15.toml"), [], 2),
    # 18 s: both obstacles through the swarm (the second enters at 2.6 s), the exits not yet
    "gen-crossing-13": (str(GENERATED / "gen-crossing-13.toml"), ["run.duration=18"], None),
}
# Figures of the flight itself: the rest of Metrics times the solver on the wall clock.
FLIGHT = ("arrived", "t_finish_s", "t_end_s", "solves", "d_min_m", "d_min_planned_m",
          "min_boundary_clearance_m", "collisions", "tube_violations", "min_obstacle_distance_m",
          "obstacle_collisions", "planned_separation_violations", "synchronous",
          "fallbacks", "mean_live_rows", "holding", "holding_why")  # fmt: skip


def flight(metrics: dict) -> dict:
    return {k: metrics[k] for k in FLIGHT}


def caller_env(threads: int | None) -> dict[str, str]:
    env = dict(os.environ)
    if threads is not None:
        env.update(OPENBLAS_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads))
    return env


def cli_simulate(cwd: Path, name: str, sets: list[str], threads: int | None) -> dict:
    argv = [sys.executable, "-m", "tools.cli", "simulate", name, "--json"]
    argv += [a for s in sets for a in ("--set", s)]
    out = subprocess.run(
        argv, cwd=cwd, env=caller_env(threads), capture_output=True, text=True, timeout=300
    )
    assert out.returncode in (0, 1), out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def launch_sim(
    cwd: Path, name: str, sets: list[str], threads: int | None, log: Path
) -> tuple[dict, dict[tuple[int, int], np.ndarray]]:
    args = [name, "--clock", "sim", "--out", str(log), *(a for s in sets for a in ("--set", s))]
    with launched(cwd, f"det-{os.getpid()}", *args, env=caller_env(threads)) as launch:
        _, summary = launch.finish(300)
    apts = {}
    for m in open_log(log).messages(["*/apt"]):
        apt = decode(AptMsg, m.data)
        apts[(apt.t0_ns, apt.agent_id)] = np.asarray(apt.points)
    return summary, apts


@pytest.mark.parametrize("case", sorted(CASES))
def test_simulate_swarm_simulate_and_launch_agree_to_the_bit(tmp_path: Path, case: str) -> None:
    name, sets, threads = CASES[case]
    with threadpool_limits(limits=threads or 1, user_api="blas"):  # the caller's own setting
        result = simulate(resolve(name, sets), keep_steps=True)
    reference = flight(msgspec.to_builtins(result.metrics))
    expected = {(s.t_ns, i): np.asarray(m.points) for s in result.steps for i, m in s.apts.items()}

    assert flight(cli_simulate(tmp_path, name, sets, threads)) == reference
    summary, launched_apts = launch_sim(tmp_path, name, sets, threads, tmp_path / "run.mcap")
    assert summary["ended"] == "finished", summary
    assert set(launched_apts) == set(expected)
    differ = [k for k in sorted(expected) if not np.array_equal(launched_apts[k], expected[k])]
    assert not differ, f"{len(differ)} APTs differ, the first at (t_ns, agent) {differ[0]}"
    assert flight(summary) == reference


def test_simulate_restores_the_callers_blas_threads() -> None:
    """simulate() plans on one thread and leaves the caller's program as it found it."""
    with threadpool_limits(limits=2, user_api="blas"):
        simulate(resolve("corridor-swap-2", ["run.duration=0.4"]))
        after = {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}
    assert after == {2}


# Ten generated scenarios, one of each family and three more, each with its first 5 agents and
# cut at 3 s (a launch's cost is its processes' start): one process and one process per agent
# fly the same flight, so they give the same verdict.
GENERATED_TEN = [(FAMILIES[k % len(FAMILIES)], 700 + k) for k in range(10)]


def _few(tree: dict, n: int) -> dict:
    """The tree for n agents: its `[[agents]]` (two-way traffic) cut to the first and the last,
    renumbered, so that both directions still fly."""
    agents = tree.get("agents") or []
    if agents:
        keep = agents[: n - n // 2] + agents[len(agents) - n // 2 :]
        tree["agents"] = [{**a, "id": i} for i, a in enumerate(keep)]
    return tree


@pytest.mark.parametrize(("family", "seed"), GENERATED_TEN)
def test_launch_gives_the_verdict_of_simulate_on_generated_scenarios(
    tmp_path: Path, family: str, seed: int
) -> None:
    path = tmp_path / f"gen-{family}-{seed}.toml"
    path.write_text(tree_to_toml(_few(generate(family, seed), 5)))
    sets = ["run.duration=3", "swarm.agents=5"]
    reference = flight(msgspec.to_builtins(simulate(resolve(str(path), sets)).metrics))
    summary, _ = launch_sim(tmp_path, str(path), sets, None, tmp_path / "run.mcap")
    assert summary["ended"] == "finished", summary
    assert flight(summary) == reference  # every figure the verdict is made of, to the bit
