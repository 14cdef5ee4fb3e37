"""The scenario generator and the battery's bookkeeping (tools.generate, tools.bench.battery).

A family and a seed name one scenario: it resolves, lays out, keeps to the family's ranges, and
is the same tree every time. The battery classes a run's failures from its metrics.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest
import shapely

from swarm_runtime.config.scenario import Scenario, from_tree, resolve
from swarm_runtime.metrics import Metrics
from tools.bench.battery import classes_of, jobs, summarise
from tools.generate import FAMILIES, GenerationError, generate, generate_toml
from tube_service.layout import build_layout

SEEDS = range(6)


def _segments(tree: dict) -> list[dict]:
    return tree["geometry"]["segments"]


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_draws_scenarios_that_resolve_and_keep_to_its_ranges(family: str) -> None:
    for seed in SEEDS:
        tree = generate(family, seed)
        assert tree == generate(family, seed)  # a family and a seed name one scenario
        s = resolve_tree(tree)
        layout = build_layout(s)  # lays out: every start and exit slot inside the tube
        assert 8 <= s.swarm.agents <= 32
        assert layout.tube.polygon(effective=False).is_valid  # it never crosses itself
        for seg in _segments(tree):
            if seg["kind"] == "arc":
                assert seg["radius"] >= 2.5
        radii = [seg["tube_radius"] for seg in _segments(tree)]
        assert min(radii) >= 0.7
        slots = [p[:2] for p in layout.starts.values()]
        slots += [task.exit_slot[:2] for task in layout.tasks.values()]
        for o in s.obstacles:
            assert 0.2 <= o.speed <= 0.5
            path = shapely.LineString(o.path)
            assert all(path.distance(shapely.Point(p)) > max(o.size) for p in slots)
            assert o.height > s.geometry.z_max  # it reaches into the altitude band


def test_the_families_draw_what_they_are_named_for() -> None:
    def arcs(tree: dict) -> int:
        return sum(seg["kind"] == "arc" for seg in _segments(tree))

    assert all(arcs(generate("curved", seed)) >= 1 for seed in SEEDS)
    necks = [min(seg["tube_radius"] for seg in _segments(generate("bottleneck", s))) for s in SEEDS]
    assert all(0.7 <= r <= 0.9 for r in necks)
    bands = [generate("altitude", s)["geometry"] for s in SEEDS]
    assert len({(g["z_min"], g["z_max"]) for g in bands}) == len(bands)
    assert all(1 <= len(generate("crossing", s)["obstacles"]) <= 3 for s in SEEDS)
    for seed in SEEDS:
        (stop,) = resolve_tree(generate("stopping", seed)).obstacles
        tube = build_layout(resolve_tree(generate("stopping", seed))).tube
        assert tube.clearance(np.asarray(stop.path[-1])) > -0.5 * tube.r_safe  # ends inside
        first, second = resolve_tree(generate("opposite", seed)).obstacles
        assert first.path[0] != second.path[0]
        two_way = build_layout(resolve_tree(generate("two-way", seed)))
        back = sum(task.from_end for task in two_way.tasks.values())
        n = len(two_way.tasks)
        assert n // 3 <= back <= n - n // 3 and back > 0  # both ways
        assert resolve_tree(generate("two-way", seed)).tube.traffic == "two-way"


def test_obstacles_that_stop_all_stop_on_one_side_of_the_tube() -> None:
    """Two obstacles stopped from opposite sides near one station can close the tube (it
    cannot bend both ways): gen-mixed-3000062 left a 0.37 m gap in its neck and no agent could
    arrive. Every obstacle that stops (a two-point path ending inside) starts on one side."""
    seen = 0
    for seed in range(60):
        s = resolve_tree(generate("mixed", seed))
        tube = build_layout(s).tube
        sides = set()
        for o in s.obstacles:
            if len(o.path) == 2 and tube.clearance(np.asarray(o.path[-1])) > -tube.r_safe:
                start, stop = np.asarray(o.path[0]), np.asarray(o.path[-1])
                u = tube.station(tube.project(stop))
                normal = tube.normals[min(round(u), tube.n - 1)]
                sides.add(bool((start - stop) @ normal > 0))
        seen += len(sides) > 0
        assert len(sides) <= 1, seed
    assert seen >= 5  # the draw has obstacles that stop


def test_a_crossing_obstacle_is_timed_to_meet_the_swarm() -> None:
    for seed in SEEDS:
        s = resolve_tree(generate("crossing", seed))
        layout = build_layout(s)
        head = max(layout.tube.project(p[:2]) for p in layout.starts.values())
        for o in s.obstacles:
            # where it crosses the centreline (half way along its path; a curved tube may be
            # crossed elsewhere too), and when: the swarm's head is there at 0.7 m/s, give or
            # take 40 %
            path = shapely.LineString(o.path)
            hits = shapely.get_coordinates(
                path.intersection(shapely.LineString(layout.tube.centreline))
            )
            middle = 0.5 * (np.asarray(o.path[0]) + np.asarray(o.path[-1]))
            point = hits[np.argmin(np.linalg.norm(hits - middle, axis=1))]
            t_cross = o.t_start + shapely.Point(o.path[0]).distance(shapely.Point(point)) / o.speed
            t_head = (layout.tube.project(point) - head) / 0.7
            assert 0.6 * t_head - 0.05 <= t_cross <= 1.4 * t_head + 0.05


def test_the_written_toml_is_the_generated_scenario(tmp_path: Path) -> None:
    out = tmp_path / "gen.toml"
    run = subprocess.run(
        [sys.executable, "-m", "tools.cli", "scenarios", "generate", "--family", "mixed",
         "--seed", "3", "--out", str(out)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert resolve(out) == resolve_tree(generate("mixed", 3))
    assert out.read_text() == generate_toml("mixed", 3)


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--family", "spiral", "--seed", "1"], "unknown family 'spiral'"),
        (["--family", "curved", "--seed", "-1"], "--seed must be >= 0"),
    ],
)
def test_bad_generator_input_is_one_line_and_exit_2(args: list[str], says: str) -> None:
    run = subprocess.run(
        [sys.executable, "-m", "tools.cli", "scenarios", "generate", *args],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 2
    assert says in run.stderr and "Traceback" not in run.stderr
    with pytest.raises(GenerationError):
        generate("spiral", 1)


def _metrics(**kw: object) -> Metrics:
    base = dict(
        scenario="x", seed=0, activation="risk", agents=4, arrived=4, t_finish_s=10.0,
        t_end_s=10.0, solves=40, solve_mean_ms=1.0, solve_p50_ms=1.0, solve_p99_ms=1.0,
        solve_max_ms=1.0, qp_mean_ms=1.0, d_min_m=0.45, d_min_planned_m=0.42, r_min_m=0.2,
        r_safe_m=0.4, s_margin_pct=12.5, min_boundary_clearance_m=0.1, collisions=0,
        tube_violations=0, min_obstacle_distance_m=1.0, fallbacks={}, mean_live_rows=10.0,
    )  # fmt: skip
    base.update(kw)
    return msgspec.convert(base, Metrics)


def test_the_battery_classes_each_failure_and_names_why_agents_hold() -> None:
    assert classes_of(_metrics()) == []
    assert classes_of(_metrics(collisions=1)) == ["agent collision"]
    assert classes_of(_metrics(obstacle_collisions=3)) == ["obstacle collision"]
    assert classes_of(_metrics(tube_violations=2)) == ["tube violation"]
    assert classes_of(_metrics(d_min_planned_m=0.39)) == ["planned separation"]
    assert classes_of(_metrics(d_min_planned_m=0.39, synchronous=False)) == []
    held = _metrics(arrived=2, holding=[1, 3], holding_why={
        "1": "stopped, boxed in by agents 0, 2 (nearest neighbour 0.44 m); 0.47 m short of its "
             "slot",
        "3": "still flying at 0.06 m/s",
        "5": "no plan in its last 1.4 s: process down, frozen or cut off",
    })  # fmt: skip
    assert classes_of(held) == [
        "not arrived: no plan in its last: process down, frozen or cut off",
        "not arrived: still flying",
        "not arrived: stopped, boxed in by agents; short of its slot",
    ]  # fmt: skip


def test_battery_jobs_name_distinct_scenarios_per_seed_and_the_summary_counts_them() -> None:
    n = 2 * len(FAMILIES)
    a, b = jobs(n, 0, list(FAMILIES)), jobs(n, 1, list(FAMILIES))
    assert [j[0] for j in a] == list(FAMILIES) * 2
    assert not {j[:2] for j in a} & {j[:2] for j in b}
    rows = [
        {"family": "curved", "seed": 0, "agents": 8, "classes": [], "wall_s": 1.0,
         "d_min_m": 0.41, "min_boundary_clearance_m": 0.02, "name": "a", "t_finish_s": 20.0,
         "deadlocks": 2, "deadlock_s": 1.5},
        {"family": "crossing", "seed": 1, "agents": 9, "classes": ["tube violation"],
         "wall_s": 3.0, "d_min_m": 0.38, "min_boundary_clearance_m": -0.05, "name": "c",
         "t_finish_s": None, "deadlocks": 0, "deadlock_s": 0.0},
    ]  # fmt: skip
    out = summarise(rows, 4.0)
    assert (out["count"], out["passed"], out["pass_rate"]) == (2, 1, 0.5)
    assert out["failures_by_class"] == {"tube violation": 1}
    assert out["worst"]["d_min_m"] == 0.38 and out["worst"]["min_boundary_clearance_m"] == -0.05
    assert out["agents_flown"] == 17 and math.isclose(out["wall_per_scenario_median_s"], 2.0)
    # finish times by scenario (None: not all arrived), their median over those that finished
    assert out["t_finish_s"] == {"a": 20.0, "c": None} and out["t_finish_median_s"] == 20.0
    assert (out["deadlocks"], out["deadlock_agent_s"]) == (2, 1.5)


def resolve_tree(tree: dict) -> Scenario:
    return from_tree(tree["name"], tree)
