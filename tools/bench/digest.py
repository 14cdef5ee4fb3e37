"""Flight digests: `python -m tools.bench digest [--json]`

Flies a few runs with the one-process simulation (sim clock) and prints, per run, the sha256 of
every APT message's bytes (as encoded for the wire), of every true state, and of the flight's
figures, in step order, with the wall time. A refactor that keeps the trajectories to the bit
keeps every digest; compare them before and after on the same machine (OpenBLAS picks other
kernels on other CPUs, whose last bits differ: docs/ARCHITECTURE.md, Determinism).

The runs: paper-dynamic-12 and paper-static-10 (each cut short; obstacles through the swarm, and
the static tube's neck), and paper-dynamic-12 faulted (APT latency with jitter and drop, an agent
killed, the tube service restarted), so the fault receivers and restarts are covered too.
"""

from __future__ import annotations

import argparse
import hashlib
import time
from typing import Any

import msgspec

FAULTED = (
    'faults.links=[{links=["agent-*->agent-*"], kinds=["apt"], latency=0.1, jitter=0.03, '
    "drop=0.1}]",
    'faults.events=[{at=8.0, process="agent-5", action="kill"}, '
    '{at=5.0, process="tube", action="restart", duration=2.0}]',
)
# (name, scenario, --set overrides)
RUNS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("paper-dynamic-12", "paper-dynamic-12", ()),
    ("paper-static-10", "paper-static-10", ()),
    ("paper-dynamic-12-faulted", "paper-dynamic-12", (*FAULTED, "run.duration=18")),
)
# Figures of the flight itself: the rest of Metrics times the solver on the wall clock.
FLIGHT = ("arrived", "t_finish_s", "t_end_s", "solves", "d_min_m", "d_min_planned_m",
          "min_boundary_clearance_m", "collisions", "tube_violations", "min_obstacle_distance_m",
          "obstacle_collisions", "planned_separation_violations", "synchronous",
          "fallbacks", "mean_live_rows", "holding", "holding_why")  # fmt: skip


def digest(scenario: str, sets: tuple[str, ...]) -> dict[str, Any]:
    """Fly one run; the digests of its APTs, true states and figures, and its wall time."""
    from swarm_runtime.config.scenario import resolve
    from swarm_runtime.messages import encode
    from tools.simulate import simulate

    started = time.perf_counter()
    result = simulate(resolve(scenario, list(sets)), keep_steps=True)
    apts, truth = hashlib.sha256(), hashlib.sha256()
    n_apts = 0
    for step in result.steps:
        for i in sorted(step.apts):
            apts.update(encode(step.apts[i]))
            n_apts += 1
        for i in sorted(step.truth):
            truth.update(i.to_bytes(4, "little") + step.truth[i].tobytes())
    metrics = msgspec.to_builtins(result.metrics)
    figures = msgspec.json.encode({k: metrics[k] for k in FLIGHT})
    return {
        "steps": len(result.steps),
        "apts": n_apts,
        "apt_sha256": apts.hexdigest(),
        "truth_sha256": truth.hexdigest(),
        "figures_sha256": hashlib.sha256(figures).hexdigest(),
        "wall_s": round(time.perf_counter() - started, 2),
    }


def run(as_json: bool, argv: list[str]) -> dict:
    argparse.ArgumentParser(prog="python -m tools.bench digest").parse_args(argv)
    result = {name: digest(scenario, sets) for name, scenario, sets in RUNS}
    if not as_json:
        for name, d in result.items():
            print(f"{name}: {d['steps']} steps, {d['apts']} APTs, {d['wall_s']} s")
            for key in ("apt_sha256", "truth_sha256", "figures_sha256"):
                print(f"  {key:15} {d[key]}")
    return result
