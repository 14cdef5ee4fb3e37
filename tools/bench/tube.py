"""`python -m tools.bench tube [--json]`: local-hull and elastic-update timing.

Scenario: the tube and obstacles of the built-in `paper-dynamic-12` scenario (the paper's dynamic
tube as this project reconstructs it: 19.5 m, R 1 m, effective 0.8 m, two ellipses at 0.3 m/s
intruding from opposite sides), 12 agents spread along it in three lanes advancing at 0.35 m/s on
the deformed tube, stepped at h = 0.2 s for 60 s. Every step runs one elastic update and rebuilds
the hull of EVERY agent (the worst case; the service rebuilds only on triggers), so `hulls` =
12 x steps.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from swarm_runtime.config.scenario import resolve
from swarm_runtime.world import obstacles_from_scenario
from tube_service.elastic import ElasticTube
from tube_service.hull import AgentTask, build_hull
from tube_service.layout import build_tube
from tube_service.tube import Tube

_LANES = (-0.4, 0.0, 0.4)


def _agents(tube: Tube, n: int) -> tuple[np.ndarray, list[AgentTask]]:
    s0 = np.linspace(0.5, tube.length - 3.0, n)
    end = tube.centreline[-1]
    z = 0.5 * (tube.z_min + tube.z_max)
    tasks = [AgentTask(_LANES[i % 3], np.array([*end, z])) for i in range(n)]
    return s0, tasks


def _measure(duration: float, h: float, n_agents: int) -> dict[str, float]:
    scenario = resolve("paper-dynamic-12")
    nominal = build_tube(scenario.geometry, scenario.planner.r_safe)
    obstacles = obstacles_from_scenario(scenario)
    cfg = scenario.tube
    elastic = ElasticTube(nominal, cfg.elastic)
    s, tasks = _agents(nominal, n_agents)
    hull_ns: list[int] = []
    elastic_ns: list[int] = []
    at = np.array(
        [
            nominal.point_at(s[i]) + task.lane * nominal.normal_at(s[i])
            for i, task in enumerate(tasks)
        ]
    )
    for k in range(round(duration / h)):
        t = k * h
        a = time.perf_counter_ns()
        res = elastic.step(t, h, obstacles, at)  # the walls yield to where the agents were
        elastic_ns.append(time.perf_counter_ns() - a)
        tube = res.tube
        s = np.minimum(s + 0.35 * h, tube.length - 0.1)
        for i, task in enumerate(tasks):
            at[i] = tube.point_at(s[i]) + task.lane * tube.normal_at(s[i])
            p = np.array([*at[i], task.exit_slot[2]])
            goal = min(s[i] + cfg.hull.subgoal_lookahead, tube.length)
            a = time.perf_counter_ns()
            build_hull(tube, p, task, goal, cfg.hull, t, res.blocked)
            hull_ns.append(time.perf_counter_ns() - a)
    hull_ms = np.asarray(hull_ns) / 1e6
    el_ms = np.asarray(elastic_ns) / 1e6
    return {
        "hull_p50_ms": round(float(np.percentile(hull_ms, 50)), 4),
        "hull_p99_ms": round(float(np.percentile(hull_ms, 99)), 4),
        "elastic_p50_ms": round(float(np.percentile(el_ms, 50)), 4),
        "elastic_p99_ms": round(float(np.percentile(el_ms, 99)), 4),
        "hulls": len(hull_ns),
    }


def run(as_json: bool, argv: list[str]) -> dict[str, float]:
    parser = argparse.ArgumentParser(prog="python -m tools.bench tube")
    parser.add_argument("--duration", type=float, default=60.0, help="run time (s)")
    parser.add_argument("--h", type=float, default=0.2, help="step (s)")
    parser.add_argument("--agents", type=int, default=12)
    args = parser.parse_args(argv)
    result = _measure(args.duration, args.h, args.agents)
    if not as_json:
        from rich.console import Console
        from rich.table import Table

        table = Table(
            title="tube service: paper dynamic scenario (targets: p50 hull 1 ms, elastic 2 ms)"
        )
        table.add_column("figure")
        table.add_column("value", justify="right")
        for key, value in result.items():
            table.add_row(key, str(value))
        Console().print(table)
    return result
