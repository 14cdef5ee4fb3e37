"""The paper's Table 2 against this project: `python -m tools.bench reproduce [--json] [--seeds 10]`

For each paper scenario (and the small test scenarios with `--all`), runs `swarm simulate` over
seeds 0..N-1 and reports the mean and the worst of every metric; then the ablation the paper's
Figure 2 argues, risk-aware activation against the always-on (BVC) baseline, on the two paper
simulations. One JSON object; docs/REPRODUCTION.md is written from it.
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
from concurrent.futures import ProcessPoolExecutor

PAPER_SCENARIOS = ("paper-static-10", "paper-dynamic-12", "hw-static-4", "hw-dynamic-3")
SMALL_SCENARIOS = ("corridor-swap-2", "square-swap-4")
# For each metric: which way is worse (the "worst" column takes that extreme over seeds).
WORSE = {
    "t_finish_s": max,
    "solve_mean_ms": max,
    "solve_p99_ms": max,
    "solve_max_ms": max,
    "d_min_m": min,
    "d_min_planned_m": min,
    "s_margin_pct": min,
    "min_boundary_clearance_m": min,
    "min_obstacle_distance_m": min,
    "collisions": max,
    "tube_violations": max,
    "arrived": min,
    "fallbacks_2": max,
    "fallbacks_3": max,
    "mean_live_rows": max,
}


def one(args: tuple[str, int, str]) -> dict:
    from swarm_runtime.config.scenario import resolve
    from tools.simulate import simulate

    name, seed, activation = args
    s = resolve(name, [f"run.seed={seed}", f'planner.activation="{activation}"'])
    m = simulate(s).metrics
    row = {k: getattr(m, k) for k in WORSE if hasattr(m, k)}
    row["fallbacks_2"] = m.fallbacks.get("2", 0)
    row["fallbacks_3"] = m.fallbacks.get("3", 0)
    row["agents"] = m.agents
    row["success"] = m.success
    return {"scenario": name, "seed": seed, "activation": activation, **row}


def summarise(rows: list[dict]) -> dict:
    out: dict = {"runs": len(rows), "successes": sum(r["success"] for r in rows)}
    for key, worse in WORSE.items():
        values = [r[key] for r in rows if r.get(key) is not None]
        if len(values) < len(rows):
            out[f"{key}_missing"] = len(rows) - len(values)
        if values:
            out[key] = {"mean": round(statistics.mean(values), 4), "worst": round(worse(values), 4)}
    return out


def run(as_json: bool, argv: list[str]) -> dict:
    p = argparse.ArgumentParser(prog="python -m tools.bench reproduce")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--all", action="store_true", help="also the small test scenarios")
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args(argv)
    names = PAPER_SCENARIOS + (SMALL_SCENARIOS if a.all else ())
    jobs = [(n, s, "risk") for n in names for s in range(a.seeds)]
    jobs += [(n, s, "always") for n in PAPER_SCENARIOS[:2] for s in range(a.seeds)]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=a.workers, mp_context=ctx) as pool:
        rows = list(pool.map(one, jobs))
    result: dict = {"seeds": a.seeds, "risk": {}, "always": {}}
    for act in ("risk", "always"):
        for n in names:
            picked = [r for r in rows if r["scenario"] == n and r["activation"] == act]
            if picked:
                result[act][n] = summarise(picked)
    if not as_json:
        import json

        print(json.dumps(result, indent=1))
    return result
