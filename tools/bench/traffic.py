"""Traffic both ways: `python -m tools.bench traffic [--json] [--seeds 10] [--workers 2]
[--launch N]`.

Flies the built-in scenarios of traffic through one tube (swap-ends-16 and head-on-corridor-12,
two swarms swapping ends under `tube.traffic = "two-way"`; square-swap-8, one way with every
path crossing) for seeds 0 to N-1 with `swarm simulate`, and beside each two-way scenario the
same tube with the same agents one way (the default start and exit grids), and the two swarms
with `traffic = "one-way"` (no lanes). Prints per variant: the runs that succeeded, the worst
figures, the median finish time and the throughput, agents through the tube per minute
(agents / t_finish). `--launch N` flies the first N seeds of each built-in again with `swarm
launch --clock sim` (every agent its own process) and reports whether the figures agree.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

from tools.bench.battery import map_or_stop

# (label, built-in, overrides)
ONE_WAY = ("agents=[]", 'tube.traffic="one-way"')  # the default grids: every agent one way
NO_LANES = ('tube.traffic="one-way"',)
VARIANTS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("swap-ends-16", "swap-ends-16", ()),
    ("swap-ends-16, one way", "swap-ends-16", ONE_WAY),
    ("swap-ends-16, no lanes", "swap-ends-16", NO_LANES),
    ("head-on-corridor-12", "head-on-corridor-12", ()),
    ("head-on-corridor-12, one way", "head-on-corridor-12", ONE_WAY),
    ("head-on-corridor-12, no lanes", "head-on-corridor-12", NO_LANES),
    ("square-swap-8", "square-swap-8", ()),
)
FIGURES = ("agents", "arrived", "t_finish_s", "collisions", "obstacle_collisions",
           "tube_violations", "planned_separation_violations", "d_min_m", "d_min_planned_m",
           "min_boundary_clearance_m", "deadlocks")  # fmt: skip

Job = tuple[str, str, tuple[str, ...], int]


def fly(job: Job) -> dict[str, Any]:
    from swarm_runtime.config.scenario import resolve
    from tools.simulate import simulate

    label, name, sets, seed = job
    m = simulate(resolve(name, [*sets, f"run.seed={seed}"])).metrics
    row = {k: getattr(m, k) for k in FIGURES}
    row.update(label=label, seed=seed, success=m.success)
    return row


def launched(name: str, seed: int) -> dict[str, Any]:
    """The figures of `swarm launch NAME --clock sim --seed S --no-record --json`."""
    args = [sys.executable, "-m", "tools.cli", "launch", name, "--clock", "sim", "--seed",
            str(seed), "--no-record", "--json"]  # fmt: skip
    done = subprocess.run(args, capture_output=True, text=True, timeout=1800, check=False)
    try:
        out = json.loads(done.stdout)
    except json.JSONDecodeError:
        return {"error": f"launch exit {done.returncode}: {done.stderr.strip()[-200:]}"}
    return {k: out.get(k) for k in FIGURES}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    finish = [r["t_finish_s"] for r in rows if r["t_finish_s"]]
    through = [60.0 * r["arrived"] / r["t_finish_s"] for r in rows if r["t_finish_s"]]

    def worst(key: str, pick: Any = min) -> float | None:
        values = [r[key] for r in rows if r.get(key) is not None]
        return round(pick(values), 4) if values else None

    return {
        "runs": len(rows),
        "succeeded": sum(bool(r["success"]) for r in rows),
        "all_arrived": sum(r["arrived"] == r["agents"] for r in rows),
        "agents": rows[0]["agents"] if rows else None,
        "collisions": sum(r["collisions"] + r["obstacle_collisions"] for r in rows),
        "tube_violations": sum(r["tube_violations"] for r in rows),
        "d_min_m": worst("d_min_m"),
        "d_min_planned_m": worst("d_min_planned_m"),
        "min_boundary_clearance_m": worst("min_boundary_clearance_m"),
        "t_finish_median_s": round(statistics.median(finish), 2) if finish else None,
        "agents_per_min_median": round(statistics.median(through), 1) if through else None,
    }


def run(as_json: bool, argv: list[str]) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="python -m tools.bench traffic")
    p.add_argument("--seeds", type=int, default=10, help="seeds 0 to N-1 per variant")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--launch", type=int, default=0, metavar="N",
                   help="also fly the first N seeds of each built-in with `swarm launch "
                   "--clock sim` and compare")  # fmt: skip
    a = p.parse_args(argv)
    work = [(label, name, sets, s) for label, name, sets in VARIANTS for s in range(a.seeds)]
    with ProcessPoolExecutor(a.workers, mp_context=get_context("spawn")) as pool:
        rows = map_or_stop(pool, work, fly)
    result: dict[str, Any] = {"seeds": a.seeds, "variants": {}}
    for label, _, sets in VARIANTS:
        mine = [r for r in rows if r["label"] == label]
        result["variants"][label] = {"overrides": list(sets), **summarise(mine)}
    if a.launch > 0:
        result["launch"] = _compare(rows, a.launch)
    if not as_json:
        _print(result)
    return result


def _compare(rows: list[dict[str, Any]], n: int) -> dict[str, Any]:
    """The first n seeds of each built-in flown again under `swarm launch --clock sim`."""
    compared, differ = 0, []
    for label, name, sets in VARIANTS:
        if sets:
            continue
        for r in [r for r in rows if r["label"] == label][:n]:
            got = launched(name, r["seed"])
            compared += 1
            same = {k: r[k] for k in FIGURES} == got
            if not same:
                differ.append({"name": name, "seed": r["seed"], "simulate": r, "launch": got})
    return {"flown": compared, "identical": compared - len(differ), "differ": differ}


def _print(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"traffic through one tube, seeds 0-{result['seeds'] - 1}, swarm simulate")
    for col in ("variant", "succeeded", "all arrived", "collisions", "tube viol.", "d_min",
                "planned", "clearance", "t_finish p50", "agents/min"):  # fmt: skip
        table.add_column(col, justify="left" if col == "variant" else "right")
    for label, v in result["variants"].items():
        table.add_row(
            label, f"{v['succeeded']}/{v['runs']}", f"{v['all_arrived']}/{v['runs']}",
            str(v["collisions"]), str(v["tube_violations"]), _m(v["d_min_m"]),
            _m(v["d_min_planned_m"]), _m(v["min_boundary_clearance_m"]),
            f"{v['t_finish_median_s']} s" if v["t_finish_median_s"] else "-",
            str(v["agents_per_min_median"] or "-"),
        )  # fmt: skip
    console = Console(width=150)
    console.print(table)
    if "launch" in result:
        c = result["launch"]
        console.print(f"swarm launch --clock sim: identical figures in {c['identical']} of "
                      f"{c['flown']} flights")  # fmt: skip


def _m(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f} m"
