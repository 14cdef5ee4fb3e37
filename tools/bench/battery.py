"""The generated battery: `python -m tools.bench battery [--json] [--count 200] [--seed S]
[--families curved,...] [--workers 2] [--failures DIR] [--launch N]`

Flies `count` generated scenarios (tools.generate; the families in turn) in one process each
under the sim clock, and prints the pass rate, the failures by class (agent collision, obstacle
collision, tube violation, planned separation, not arrived with its cause), the worst figures
over all runs, and the failing scenarios, which it writes as TOML files to `--failures` (default
runs/battery-S/) so that each can be flown again with `swarm simulate FILE`. `--launch N` flies
the first N again with `swarm launch --clock sim`, one process per agent, and says where the
verdicts differ.

Scenario k of battery seed S is family k mod F at generator seed S * 1,000,000 + k: batteries of
different seeds share no scenario, and the same battery is the same scenarios on every machine.
"""

from __future__ import annotations

import argparse
import multiprocessing
import re
import signal
import statistics
import time
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

SEED_STRIDE = 1_000_000
# the figures of each run the battery keeps (tools.simulate's Metrics fields)
FIGURES = ("agents", "arrived", "t_finish_s", "collisions", "obstacle_collisions",
           "tube_violations", "planned_separation_violations", "d_min_m", "d_min_planned_m",
           "min_boundary_clearance_m", "min_obstacle_distance_m", "holding_why",
           "deadlocks", "deadlock_s")  # fmt: skip


Job = tuple[str, int, tuple[str, ...]]  # family, generator seed, --set overrides


def jobs(count: int, seed: int, families: list[str], sets: tuple[str, ...] = ()) -> list[Job]:
    return [(families[k % len(families)], seed * SEED_STRIDE + k, sets) for k in range(count)]


def fly(job: Job) -> dict[str, Any]:
    """Generate and fly one scenario; its figures and failure classes (never raises)."""
    from swarm_runtime.config.scenario import from_tree, overridden
    from tools.generate import generate
    from tools.simulate import simulate

    family, seed, sets = job
    started = time.perf_counter()
    row: dict[str, Any] = {"family": family, "seed": seed}
    try:
        tree = generate(family, seed)
        scenario = from_tree(tree["name"], overridden(tree, list(sets)))
        m = simulate(scenario).metrics
    except Exception as exc:  # a crash is a failure class of its own, with its message
        row.update(classes=[f"error: {type(exc).__name__}: {exc}"], wall_s=_since(started))
        return row
    row.update({k: getattr(m, k) for k in FIGURES})
    row.update(
        name=scenario.name,
        obstacles=len(scenario.obstacles),
        classes=classes_of(m),
        wall_s=_since(started),
    )
    return row


def launched_verdict(family: str, seed: int, sets: tuple[str, ...], folder: Path) -> list[str]:
    """The failure classes of the same generated scenario flown by `swarm launch --clock sim`
    (every agent, the tube service and the world their own processes), for comparison with the
    one-process flight's."""
    import json
    import subprocess
    import sys

    import msgspec

    from swarm_runtime.metrics import Metrics
    from tools.generate import generate_toml

    path = folder / f"gen-{family}-{seed}.toml"
    path.write_text(generate_toml(family, seed))
    args = [sys.executable, "-m", "tools.cli", "launch", str(path), "--clock", "sim"]
    args += ["--json", "--no-record", *(f"--set={x}" for x in sets)]
    try:
        done = subprocess.run(args, capture_output=True, text=True, timeout=1800, check=False)
    except subprocess.TimeoutExpired:
        return ["error: launch did not end within 30 min"]
    try:
        summary = json.loads(done.stdout)
    except ValueError:
        return [f"error: launch exit {done.returncode}: {done.stderr.strip()[-200:]}"]
    fields = set(Metrics.__struct_fields__)
    return classes_of(msgspec.convert({k: v for k, v in summary.items() if k in fields}, Metrics))


def compare_launches(
    rows: list[dict[str, Any]], n: int, folder: Path, sets: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Fly the first n scenarios again under `swarm launch --clock sim`: the same verdict?"""
    folder.mkdir(parents=True, exist_ok=True)
    differ = []
    picked = [r for r in rows if "agents" in r][:n]
    for r in picked:
        got = launched_verdict(r["family"], r["seed"], sets, folder)
        if got != r["classes"]:
            differ.append({"name": r.get("name"), "simulate": r["classes"], "launch": got})
    return {"flown": len(picked), "same_verdict": len(picked) - len(differ), "differ": differ}


def map_or_stop(
    pool: ProcessPoolExecutor, work: Sequence[Any], flight: Callable[[Any], Any] | None = None
) -> list[Any]:
    """pool.map(flight, work) (flight: `fly`, a generated scenario); on SIGTERM or Ctrl-C the
    workers are ended with it, never left flying their scenarios on their own."""

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        return list(pool.map(flight or fly, work))
    except KeyboardInterrupt:
        for worker in multiprocessing.active_children():
            worker.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise SystemExit(130) from None
    finally:
        signal.signal(signal.SIGTERM, previous)


def classes_of(m: Any) -> list[str]:
    """The failure classes of one run's metrics (empty: it passed)."""
    out = []
    if m.collisions or m.d_min_m < m.r_min_m:
        out.append("agent collision")
    if m.obstacle_collisions:
        out.append("obstacle collision")
    if m.tube_violations:
        out.append("tube violation")
    if m.synchronous and not m.planned_ok:
        out.append("planned separation")
    if m.arrived < m.agents:
        causes = sorted({_cause(why) for why in m.holding_why.values()}) or ["unknown"]
        out.extend(f"not arrived: {c}" for c in causes)
    return out


def _cause(why: str) -> str:
    """The kind of a holding reason without its figures and names ('stopped, boxed in by agents
    3, 10 (nearest neighbour 0.44 m); 0.47 m short of its slot' -> 'stopped, boxed in by agents;
    short of its slot'), so that the table counts kinds."""
    kind = re.sub(r"\([^)]*\)", "", why)
    kind = re.sub(r"\bat\b|[\d.]+(?: m/s| m| s)?", "", kind)
    kind = re.sub(r"(?:,\s*)+(?=;|$)|\s+(?=[,;:])", "", re.sub(r"\s+", " ", kind))
    return re.sub(r"(,\s*)+", ", ", kind).strip(" ,;") or why


def _since(started: float) -> float:
    return round(time.perf_counter() - started, 2)


def median(values: list[float]) -> float | None:
    return round(statistics.median(values), 2) if values else None


def summarise(rows: list[dict[str, Any]], wall_s: float) -> dict[str, Any]:
    flown = [r for r in rows if "agents" in r]
    failing = [r for r in rows if r["classes"]]
    by_class = Counter(c for r in failing for c in r["classes"])
    by_family = Counter(r["family"] for r in failing)

    def worst(key: str, pick: Any = min) -> float | None:
        values = [r[key] for r in flown if r.get(key) is not None]
        return round(pick(values), 4) if values else None

    return {
        "count": len(rows),
        "passed": len(rows) - len(failing),
        "pass_rate": round((len(rows) - len(failing)) / max(len(rows), 1), 4),
        "failures_by_class": dict(by_class.most_common()),
        "failures_by_family": dict(by_family.most_common()),
        "worst": {
            "d_min_m": worst("d_min_m"),
            "d_min_planned_m": worst("d_min_planned_m"),
            "min_boundary_clearance_m": worst("min_boundary_clearance_m"),
            "min_obstacle_distance_m": worst("min_obstacle_distance_m"),
            "tube_violations": worst("tube_violations", max),
        },
        "agents_flown": sum(r["agents"] for r in flown),
        # how long the flights took, for comparing two runs of the same scenarios scenario by
        # scenario (a mechanism that costs time shows here, not in the pass rate)
        "t_finish_median_s": median([r["t_finish_s"] for r in flown if r.get("t_finish_s")]),
        "t_finish_s": {r["name"]: r.get("t_finish_s") for r in flown if "name" in r},
        "deadlocks": sum(r.get("deadlocks") or 0 for r in flown),
        "deadlock_agent_s": round(sum(r.get("deadlock_s") or 0.0 for r in flown), 1),
        "wall_s": round(wall_s, 1),
        "wall_per_scenario_median_s": round(statistics.median(r["wall_s"] for r in rows), 2),
        "failing": [
            {k: r.get(k) for k in ("family", "seed", "name", "classes", "holding_why", "file")}
            for r in failing
        ],
    }


def write_failures(rows: list[dict[str, Any]], folder: Path) -> None:
    """Each failing scenario as TOML, named by family and seed, for `swarm simulate FILE`."""
    from tools.generate import generate_toml

    failing = [r for r in rows if r["classes"]]
    if not failing:
        return
    folder.mkdir(parents=True, exist_ok=True)
    for r in failing:
        path = folder / f"gen-{r['family']}-{r['seed']}.toml"
        try:
            path.write_text(generate_toml(r["family"], r["seed"]))
            r["file"] = str(path)
        except Exception as exc:  # a generation error has no file; its class says why
            r["file"] = f"not written: {exc}"


def run(as_json: bool, argv: list[str]) -> dict[str, Any]:
    from tools.generate import FAMILIES

    p = argparse.ArgumentParser(prog="python -m tools.bench battery")
    p.add_argument("--count", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--families", default=",".join(FAMILIES), help="comma-separated")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--failures", default=None, help="folder for failing scenarios")
    p.add_argument(
        "--launch", type=int, default=0, metavar="N", help="also fly the first N scenarios with "
        "`swarm launch --clock sim` (one process per agent) and compare the verdicts",
    )  # fmt: skip
    p.add_argument(
        "--set", dest="sets", action="append", default=[], help="override a field of every "
        "scenario (repeatable), e.g. --set tube.hull.drift=false",
    )  # fmt: skip
    a = p.parse_args(argv)
    families = [f.strip() for f in a.families.split(",") if f.strip()]
    unknown = sorted(set(families) - set(FAMILIES))
    if unknown or not families:
        p.error(f"unknown families {unknown}: expected some of {', '.join(FAMILIES)}")
    if a.count < 1 or a.workers < 1 or a.seed < 0:
        p.error("--count and --workers must be >= 1, --seed >= 0")
    started = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=a.workers, mp_context=ctx) as pool:
        rows = map_or_stop(pool, jobs(a.count, a.seed, families, tuple(a.sets)))
    folder = Path(a.failures or f"runs/battery-{a.seed}")
    write_failures(rows, folder)
    result = {
        "seed": a.seed,
        "families": families,
        **summarise(rows, time.perf_counter() - started),
    }
    if a.launch > 0:
        launched = folder / "launched"
        result["launch_comparison"] = compare_launches(rows, a.launch, launched, tuple(a.sets))
    if not as_json:
        _print(result)
    return result


def _print(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = Console()
    console.print(
        f"battery seed {result['seed']}: {result['passed']}/{result['count']} passed "
        f"({100 * result['pass_rate']:.1f} %), {result['agents_flown']} agents flown in "
        f"{result['wall_s']} s"
    )
    table = Table(title="failures by class")
    table.add_column("class")
    table.add_column("scenarios", justify="right")
    for name, n in result["failures_by_class"].items():
        table.add_row(escape(name), str(n))
    console.print(table)
    worst = Table(title="worst over all runs")
    worst.add_column("figure")
    worst.add_column("value", justify="right")
    for name, v in result["worst"].items():
        worst.add_row(name, "-" if v is None else str(v))
    console.print(worst)
    for f in result["failing"]:
        console.print(f"  {escape(f['name'] or f['family'])}: {escape(', '.join(f['classes']))}"
                      f"  {escape(str(f.get('file')))}")  # fmt: skip
    if "launch_comparison" in result:
        c = result["launch_comparison"]
        console.print(f"swarm launch --clock sim: the same verdict on {c['same_verdict']} of "
                      f"{c['flown']}")  # fmt: skip
        for d in c["differ"]:
            console.print(f"  {escape(str(d['name']))}: simulate {escape(str(d['simulate']))}, "
                          f"launch {escape(str(d['launch']))}")  # fmt: skip
