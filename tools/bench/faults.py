"""The safety frontier: `python -m tools.bench faults [--json] [--seeds 5] [--plot PNG]
[--latencies 0,100,200,300,500] [--drops 0,0.1,0.3,0.5]`

Sweeps the latency (0 to 500 ms, with 20 % jitter) and Bernoulli drop (0 to 50 %) of every
agent-to-agent APT link on paper-dynamic-12, over several seeds, with the agents' delay handling
on and off (off = the paper's synchronous assumption: every APT taken as one step old). Each cell
reports collisions (true positions, ellipsoid below r_min), the smallest true distance, tube
violations, t_finish and arrivals. The runs use the one-process simulation, which applies the
same receiver-side fault model as a launch (tests/test_runtime.py checks they agree).
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
from concurrent.futures import ProcessPoolExecutor
from itertools import product

LATENCIES_MS = (0, 100, 200, 300, 500)
DROPS = (0.0, 0.1, 0.3, 0.5)


def one_run(args: tuple[str, int, float, int, bool]) -> dict:
    from swarm_runtime.config.scenario import resolve
    from tools.simulate import simulate

    scenario, latency_ms, drop, seed, handling = args
    link = (
        f'faults.links=[{{links=["agent-*->agent-*"], kinds=["apt"], '
        f"latency={latency_ms / 1000}, jitter={0.2 * latency_ms / 1000}, drop={drop}}}]"
    )
    sets = [f"run.seed={seed}", f"agent.delay_handling={'true' if handling else 'false'}"]
    if latency_ms or drop:
        sets.append(link)
    m = simulate(resolve(scenario, sets)).metrics
    return {
        "latency_ms": latency_ms,
        "drop": drop,
        "seed": seed,
        "handling": handling,
        "collisions": m.collisions,
        "d_min_m": m.d_min_m,
        "tube_violations": m.tube_violations,
        "t_finish_s": m.t_finish_s,
        "arrived": m.arrived,
        "agents": m.agents,
    }


def _cell(runs: list[dict]) -> dict:
    finished = [r["t_finish_s"] for r in runs if r["t_finish_s"] is not None]
    return {
        "collisions": sum(r["collisions"] for r in runs),
        "d_min_m": round(min(r["d_min_m"] for r in runs), 4),
        "tube_violations": sum(r["tube_violations"] for r in runs),
        "t_finish_s": round(statistics.median(finished), 2) if finished else None,
        "arrived": f"{sum(r['arrived'] for r in runs)}/{sum(r['agents'] for r in runs)}",
    }


def run(as_json: bool, argv: list[str]) -> dict:
    p = argparse.ArgumentParser(prog="python -m tools.bench faults")
    p.add_argument("--scenario", default="paper-dynamic-12")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--plot", default=None, help="write the frontier as a PNG here")
    p.add_argument(
        "--latencies", default=",".join(map(str, LATENCIES_MS)), help="ms, comma-separated"
    )
    p.add_argument("--drops", default=",".join(map(str, DROPS)), help="fractions, comma-separated")
    a = p.parse_args(argv)
    try:
        lats = [int(x) for x in a.latencies.split(",")]
        drops = [float(x) for x in a.drops.split(",")]
    except ValueError:
        p.error("--latencies wants whole milliseconds and --drops fractions, comma-separated")
    if min(lats) < 0 or not all(0.0 <= d < 1.0 for d in drops):
        p.error("latencies must be >= 0 and drops in [0, 1)")
    jobs = [
        (a.scenario, lat, drop, seed, handling)
        for handling in (True, False)
        for lat, drop in product(lats, drops)
        for seed in range(a.seeds)
    ]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=a.workers, mp_context=ctx) as pool:
        runs = list(pool.map(one_run, jobs))
    result: dict = {"scenario": a.scenario, "seeds": a.seeds, "latencies_ms": lats,
                    "drops": drops, "handled": {}, "synchronous": {}}  # fmt: skip
    for handling, name in ((True, "handled"), (False, "synchronous")):
        for lat, drop in product(lats, drops):
            cell = [r for r in runs if r["handling"] == handling and r["latency_ms"] == lat
                    and r["drop"] == drop]  # fmt: skip
            result[name][f"{lat}ms/{int(drop * 100)}%"] = _cell(cell)
    if a.plot:
        _plot(result, a.plot)
    if not as_json:
        _print(result)
    return result


def _print(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    lats, drops = result["latencies_ms"], result["drops"]
    for name in ("handled", "synchronous"):
        table = Table(title=f"{result['scenario']}: {name} (collisions / d_min / violations / t)")
        table.add_column("latency \\ drop")
        for drop in drops:
            table.add_column(f"{int(drop * 100)} %")
        for lat in lats:
            cells = [result[name][f"{lat}ms/{int(d * 100)}%"] for d in drops]
            table.add_row(
                f"{lat} ms",
                *(f"{c['collisions']} / {c['d_min_m']:.3f} / {c['tube_violations']} / "
                  f"{c['t_finish_s']}" for c in cells),
            )  # fmt: skip
        Console().print(table)


def _plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    lats, drops = result["latencies_ms"], result["drops"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, name in zip(axes, ("handled", "synchronous"), strict=True):
        grid = np.array(
            [[result[name][f"{lat}ms/{int(d * 100)}%"]["d_min_m"] for d in drops]
             for lat in lats]
        )  # fmt: skip
        im = ax.imshow(grid, origin="lower", cmap="RdYlGn", vmin=0.0, vmax=0.45, aspect="auto")
        for (i, j), v in np.ndenumerate(grid):
            coll = result[name][f"{lats[i]}ms/{int(drops[j] * 100)}%"]["collisions"]
            ax.text(j, i, f"{v:.2f}\n{coll} coll", ha="center", va="center", fontsize=8)
        ax.set_xticks(range(len(drops)), [f"{int(d * 100)} %" for d in drops])
        ax.set_yticks(range(len(lats)), [f"{lat} ms" for lat in lats])
        ax.set_xlabel("APT drop")
        ax.set_title(
            f"min true distance (m), delay handling {'on' if name == 'handled' else 'off'}"
        )
    axes[0].set_ylabel("APT latency (jitter 20 %)")
    fig.colorbar(im, ax=axes, shrink=0.8, label="d_min (m); r_min = 0.2, r'_min = 0.4")
    fig.savefig(path, dpi=110, bbox_inches="tight")
