"""Runtime benchmark: whole multi-process launches, timed from outside.

    python -m tools.bench runtime [--json] [--agents 12,25,50] [--wall-agents 12] [--skip-wall]
        [--rt-priority 10] [--tls-pairs 2] [--load-scenarios paper-dynamic-12,hw-dynamic-3]

For each swarm size: `swarm launch paper-dynamic-12 --agents N --clock sim` (the tube is long
enough for 50 agents' start and exit grids at 0.55 m spacing) with wall time including and
excluding start-up, real-time factor, total CPU of every process (getrusage of the waited-for
process tree), and the peak of the summed resident memory of all processes (sampled from /proc).
Then wall-clock launches: TLS (the default) and plain tcp (--insecure) in interleaved pairs, the
state-to-command latency of each and TLS minus TCP per pair; one with `--rt-priority 10` (where
this user may: root, CAP_SYS_NICE or `ulimit -r`); and the load nemesis, each load scenario
flown to the end quiet, with the whole launch pinned to one core, and beside two busy processes
at normal priority: arrival, latency, tube violations, collisions and what the agents did about
the load (command lead, late steps, speed limit; agents.lead).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from tools.launch import realtime_problem_for


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        pass
    return 0


LOADS = ("quiet", "one core", "two busy processes")
BUSY = [sys.executable, "-c", "while True: pass"]


def pinned_cli(cpus: set[int]) -> list[str]:
    """The swarm CLI pinned to `cpus`, it and every process it starts (the affinity is set
    before the CLI is executed, and children inherit it)."""
    code = (
        f"import os, sys; os.sched_setaffinity(0, {sorted(cpus)!r}); "
        "os.execv(sys.executable, [sys.executable, '-m', 'tools.cli', *sys.argv[1:]])"
    )
    return [sys.executable, "-c", code]


@dataclass(frozen=True)
class Flight:
    """One `swarm launch` of the benchmark and the load it flies under."""

    clock: str
    agents: int | None = None  # None: the scenario's own
    duration: float | None = None  # --stop-after
    rt_priority: int = 0
    insecure: bool = False
    scenario: str = "paper-dynamic-12"
    load: str = "quiet"

    @property
    def run_id(self) -> str:
        """A new run id (at most 40 characters, as run ids are)."""
        load = str(LOADS.index(self.load))
        tags = [self.scenario[:16], self.clock, str(self.agents or "n"), load]
        tags += [f"rt{self.rt_priority}"] if self.rt_priority else []
        tags += ["tcp"] if self.insecure else []
        return "-".join(tags) + f"-{time.monotonic_ns() % 10**5}"

    def command(self, run: str) -> list[str]:
        """The CLI (pinned with every process it starts to core 0 under "one core")."""
        cli = [sys.executable, "-m", "tools.cli"]
        if self.load == "one core":
            cli = pinned_cli({0})
        cmd = [*cli, "launch", self.scenario, "--clock", self.clock, "--no-record", "--json",
               "--run", run]  # fmt: skip
        cmd += ["--agents", str(self.agents)] if self.agents is not None else []
        cmd += ["--stop-after", str(self.duration)] if self.duration is not None else []
        cmd += ["--rt-priority", str(self.rt_priority)] if self.rt_priority else []
        return cmd + (["--insecure"] if self.insecure else [])


def launch(flight: Flight, folder: Path) -> dict:
    """Fly `flight` in `folder` (with two busy processes beside it if its load says so)."""
    busy = [subprocess.Popen(BUSY) for _ in range(2 if flight.load == LOADS[2] else 0)]
    try:
        return _timed(flight, folder)
    finally:
        for b in busy:
            b.kill()
            b.wait()


def _timed(flight: Flight, folder: Path) -> dict:
    run = flight.run_id
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    err = (folder / f"{run}.stderr").open("w+")
    proc = subprocess.Popen(flight.command(run), cwd=folder, stdout=subprocess.PIPE, stderr=err)
    launch_file = folder / "runs" / run / "launch.json"
    peak_kb = 0
    pids: list[int] = []
    try:
        while proc.poll() is None:
            if not pids and launch_file.exists():
                try:
                    info = json.loads(launch_file.read_text())
                    pids = [info["launcher_pid"], *info["pids"].values()]
                except (json.JSONDecodeError, KeyError):
                    pids = []
            if pids:
                peak_kb = max(peak_kb, sum(_rss_kb(p) for p in pids))
            time.sleep(0.2)
        out = proc.stdout.read() if proc.stdout else b""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    lines = out.decode().strip().splitlines()
    if not lines:  # the launch printed no summary: say why instead of failing the benchmark
        err.seek(0)
        tail = err.read().strip().splitlines()[-3:]
        return {
            "scenario": flight.scenario,
            "load": flight.load,
            "error": tail,
            "exit": proc.returncode,
        }
    summary = json.loads(lines[-1])
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {
        "scenario": flight.scenario,
        "load": flight.load,
        "agents": summary["agents"],
        "clock": flight.clock,
        "rt_priority": flight.rt_priority,
        "transport": summary.get("transport", "tcp" if flight.insecure else "tls"),
        "ended": summary["ended"],
        "arrived": summary["arrived"],
        "collisions": summary["collisions"],
        "tube_violations": summary["tube_violations"],
        "min_boundary_clearance_m": summary["min_boundary_clearance_m"],
        "t_finish_s": summary["t_finish_s"],
        "t_run_s": summary["t_end_s"],
        "wall_s": round(wall, 2),
        "wall_after_startup_s": round(wall - summary["startup_s"], 2),
        "startup_s": summary["startup_s"],
        "realtime_factor": summary["realtime_factor"],
        "cpu_s": round(cpu, 2),
        "cpu_cores": round(cpu / wall, 2),
        "rss_peak_mb": round(peak_kb / 1024, 1),
        "state_to_cmd": summary.get("state_to_cmd"),
        "deadlines_missed": summary.get("deadlines_missed"),
        "budget": summary.get("budget"),
        "solve_mean_ms": round(summary["solve_mean_ms"], 3),
    }


def run(as_json: bool, argv: list[str]) -> dict:
    p = argparse.ArgumentParser(prog="python -m tools.bench runtime")
    p.add_argument("--agents", default="12,25,50")
    p.add_argument("--wall-agents", type=int, default=12)
    p.add_argument("--wall-duration", type=float, default=30.0)
    p.add_argument("--skip-wall", action="store_true")
    p.add_argument(
        "--rt-priority", type=int, default=10, help="the second wall-clock run's (0: no such run)"
    )
    p.add_argument("--tls-pairs", type=int, default=2, help="interleaved TLS / TCP wall runs")
    p.add_argument(
        "--load-scenarios",
        default="paper-dynamic-12,hw-dynamic-3",
        help="flown quiet, on one core and beside two busy processes ('' for none)",
    )
    a = p.parse_args(argv)
    results: dict = {
        "machine": f"{os.cpu_count()} cores",
        "sim": [],
        "wall": None,
        "wall_tcp": None,
        "wall_rt": None,
        "tls_overhead_ms": None,
        "tls_overhead_speed_corrected_ms": None,
        "tls_pairs": [],
        "load": [],
    }
    rt_problem = realtime_problem_for(a.rt_priority, "wall") if a.rt_priority else "not asked for"
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for n in (int(x) for x in a.agents.split(",") if x):
            results["sim"].append(launch(Flight("sim", agents=n), folder))
        if not a.skip_wall:
            _wall_rows(results, a, folder, rt_problem)
        for scenario in (x for x in a.load_scenarios.split(",") if x):
            for load in LOADS:
                flight = Flight("wall", duration=90.0, scenario=scenario, load=load)
                results["load"].append(launch(flight, folder))
    if not as_json:
        _print(results)
    return results


def _wall_rows(results: dict, a: argparse.Namespace, folder: Path, rt_problem: str) -> None:
    """State-to-command over mutual TLS with access control (the default) beside plain tcp
    (--insecure), in interleaved pairs of this same run; then one under SCHED_RR."""
    for _ in range(max(a.tls_pairs, 1)):
        tls = launch(Flight("wall", a.wall_agents, a.wall_duration), folder)
        tcp = launch(Flight("wall", a.wall_agents, a.wall_duration, insecure=True), folder)
        results["tls_pairs"].append({"tls": tls, "tcp": tcp, "overhead_ms": tls_overhead(tls, tcp)})
    first = results["tls_pairs"][0]
    results["wall"], results["wall_tcp"] = first["tls"], first["tcp"]
    results["tls_overhead_ms"] = median_overhead(results["tls_pairs"])
    results["tls_overhead_speed_corrected_ms"] = speed_corrected_overhead(results["tls_pairs"])
    if rt_problem:
        results["wall_rt_skipped"] = rt_problem
    else:
        rt = Flight("wall", a.wall_agents, a.wall_duration, a.rt_priority)
        results["wall_rt"] = launch(rt, folder)


def median_overhead(pairs: list[dict]) -> dict | None:
    """The median over the pairs of TLS minus TCP, p50 and p99 (ms)."""
    out = {}
    for q in ("p50_ms", "p99_ms"):
        values = [p["overhead_ms"][q] for p in pairs if p["overhead_ms"] and q in p["overhead_ms"]]
        if values:
            out[q] = round(float(statistics.median(values)), 3)
    return out or None


def speed_corrected_overhead(pairs: list[dict]) -> dict | None:
    """TLS minus TCP state-to-command latency (ms) with the machine's speed in each run held
    fixed: the least-squares fit of each quantile over every run of the pairs on the run's own
    mean solve time, a constant and 1 for TLS; its TLS term, and the spread of what is left.

    The speed of these machines changes from run to run (the planner's mean solve time of the
    same flight: 5.3-9.1 ms in one sitting) and state-to-command follows it (correlation 0.91),
    so a difference of two runs is mostly a difference of machine speed. Needs four runs."""
    runs = [(p[side], side == "tls") for p in pairs for side in ("tls", "tcp") if p.get(side)]
    out: dict = {}
    for q in ("p50_ms", "p99_ms"):
        rows = [
            (r["solve_mean_ms"], float(tls), r["state_to_cmd"][q])
            for r, tls in runs
            if isinstance(r.get("solve_mean_ms"), int | float)
            and isinstance((r.get("state_to_cmd") or {}).get(q), int | float)
        ]
        kinds = {tls for _, tls, _ in rows}
        if len(rows) < 4 or kinds != {0.0, 1.0}:
            continue
        data = np.array(rows)
        design = np.c_[data[:, 0], np.ones(len(data)), data[:, 1]]
        coef, *_ = np.linalg.lstsq(design, data[:, 2], rcond=None)
        left = data[:, 2] - design @ coef
        out[q] = round(float(coef[2]), 3)
        out[f"{q}_residual_sd"] = round(float(left.std(ddof=min(3, len(data) - 1))), 3)
    return out or None


def tls_overhead(tls: dict, tcp: dict) -> dict | None:
    """TLS minus TCP state-to-command latency, p50 and p99 (ms), when both runs measured it."""
    a, b = tls.get("state_to_cmd") or {}, tcp.get("state_to_cmd") or {}
    out = {}
    for q in ("p50_ms", "p99_ms"):
        if isinstance(a.get(q), int | float) and isinstance(b.get(q), int | float):
            out[q] = round(a[q] - b[q], 3)
    return out or None


def _print(results: dict) -> None:
    table = Table(title="swarm launch paper-dynamic-12 (sim clock unless stated)")
    cols = ["agents", "clock", "transport", "ended", "arrived", "wall_s", "startup_s",
            "realtime_factor", "cpu_cores", "rss_peak_mb", "solve_mean_ms"]  # fmt: skip
    for c in cols:
        table.add_column(c)
    walls = [w for w in (results["wall"], results.get("wall_tcp"), results["wall_rt"]) if w]
    for r in [*results["sim"], *walls]:
        table.add_row(*(str(r.get(c, r.get("error", ""))) for c in cols))
    Console().print(table)
    for w in (w for w in walls if "error" not in w):
        how = f"SCHED_RR {w['rt_priority']}" if w["rt_priority"] else "normal priority"
        how += f", {w['transport']}"
        Console().print(f"wall clock, {how}: state->command {w['state_to_cmd']}, "
                        f"deadlines missed {w['deadlines_missed']}")  # fmt: skip
    for i, pair in enumerate(results.get("tls_pairs", []), 1):
        Console().print(f"pair {i}: TLS - TCP state->command {pair['overhead_ms']}")
    if overhead := results.get("tls_overhead_ms"):
        Console().print(f"TLS overhead on state->command (TLS - TCP, median of pairs): {overhead}")
    if corrected := results.get("tls_overhead_speed_corrected_ms"):
        Console().print(f"the same, the machine's speed in each run held fixed: {corrected}")
    if skipped := results.get("wall_rt_skipped"):
        Console().print(f"no real-time wall-clock run: {skipped}")
    if results.get("load"):
        _print_load(results["load"])


def _print_load(rows: list[dict]) -> None:
    table = Table(title="wall clock under load (swarm launch SCENARIO --clock wall)")
    for c in ("scenario", "load", "arrived", "t_finish_s", "p50 / p99 ms", "tube viol.",
              "collisions", "late", "max lead ms", "min speed"):  # fmt: skip
        table.add_column(c)
    for r in rows:
        if "error" in r:
            Console().print(f"{r['scenario']}, {r['load']}: no summary: {r['error']}")
            continue
        lat, b = r["state_to_cmd"] or {}, r["budget"] or {}
        table.add_row(
            r["scenario"], r["load"], f"{r['arrived']}/{r['agents']}", str(r["t_finish_s"]),
            f"{lat.get('p50_ms', float('nan')):.0f} / {lat.get('p99_ms', float('nan')):.0f}",
            str(r["tube_violations"]), str(r["collisions"]),
            f"{lat.get('late_commands', 0)}/{lat.get('n', 0)}",
            str(b.get("max_lead_ms", 0)), str(b.get("min_speed_share", 1.0)),
        )  # fmt: skip
    Console().print(table)
