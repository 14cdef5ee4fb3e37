"""Runtime benchmark: whole multi-process launches, timed from outside.

    python -m tools.bench runtime [--json] [--agents 12,25,50] [--wall-agents 12] [--skip-wall]
        [--rt-priority 10]

For each swarm size: `swarm launch paper-dynamic-12 --agents N --clock sim` (the tube is long
enough for 50 agents' start and exit grids at 0.55 m spacing) with wall time including and
excluding start-up, real-time factor, total CPU of every process (getrusage of the waited-for
process tree), and the peak of the summed resident memory of all processes (sampled from /proc).
Then wall-clock launches, one at normal priority and one with `--rt-priority 10` (where this
user may: root, CAP_SYS_NICE or `ulimit -r`): state-to-command latency p50/p99 and missed
planning deadlines.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


def launch(
    agents: int,
    clock: str,
    folder: Path,
    duration: float | None = None,
    rt_priority: int = 0,
    insecure: bool = False,
) -> dict:
    run = f"bench-{clock}-{agents}" + (f"-rt{rt_priority}" if rt_priority else "")
    run += "-tcp" if insecure else ""
    cmd = [sys.executable, "-m", "tools.cli", "launch", "paper-dynamic-12", "--agents",
           str(agents), "--clock", clock, "--no-record", "--json", "--run", run]  # fmt: skip
    if duration is not None:
        cmd += ["--stop-after", str(duration)]
    if rt_priority:
        cmd += ["--rt-priority", str(rt_priority)]
    if insecure:
        cmd.append("--insecure")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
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
    summary = json.loads(out.decode().strip().splitlines()[-1])
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {
        "agents": agents,
        "clock": clock,
        "rt_priority": rt_priority,
        "transport": summary.get("transport", "tcp" if insecure else "tls"),
        "ended": summary["ended"],
        "arrived": summary["arrived"],
        "collisions": summary["collisions"],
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
    a = p.parse_args(argv)
    results: dict = {
        "machine": f"{os.cpu_count()} cores",
        "sim": [],
        "wall": None,
        "wall_tcp": None,
        "wall_rt": None,
        "tls_overhead_ms": None,
    }
    rt_problem = realtime_problem_for(a.rt_priority, "wall") if a.rt_priority else "not asked for"
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(x) for x in a.agents.split(",")):
            results["sim"].append(launch(n, "sim", Path(tmp)))
        if not a.skip_wall:
            # State-to-command over mutual TLS with access control (the default) beside plain
            # tcp (--insecure), one after the other in this same run of the benchmark.
            results["wall"] = launch(a.wall_agents, "wall", Path(tmp), a.wall_duration)
            results["wall_tcp"] = launch(
                a.wall_agents, "wall", Path(tmp), a.wall_duration, insecure=True
            )
            results["tls_overhead_ms"] = tls_overhead(results["wall"], results["wall_tcp"])
            if rt_problem:
                results["wall_rt_skipped"] = rt_problem
            else:
                results["wall_rt"] = launch(
                    a.wall_agents, "wall", Path(tmp), a.wall_duration, a.rt_priority
                )
    if not as_json:
        _print(results)
    return results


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
        table.add_row(*(str(r[c]) for c in cols))
    Console().print(table)
    for w in walls:
        how = f"SCHED_RR {w['rt_priority']}" if w["rt_priority"] else "normal priority"
        how += f", {w['transport']}"
        Console().print(f"wall clock, {how}: state->command {w['state_to_cmd']}, "
                        f"deadlines missed {w['deadlines_missed']}")  # fmt: skip
    if overhead := results.get("tls_overhead_ms"):
        Console().print(f"TLS overhead on state->command (TLS - TCP): {overhead}")
    if skipped := results.get("wall_rt_skipped"):
        Console().print(f"no real-time wall-clock run: {skipped}")
