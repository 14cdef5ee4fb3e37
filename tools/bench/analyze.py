"""`python -m tools.bench analyze [--json] [--duration S] [--agents N] [--repeat R] [--log F]`:
how long `swarm analyze` takes on a 60 s, 12-agent log, in-process and as the whole command
(target: <= 1 s), and `swarm --help` (target: <= 0.3 s).

The log is synthetic but has the runtime's message mix, written by the recorder's own
`Recording` (so it has the scene and safety channels too): per 0.2 s planning step two clock
ticks, every agent's measured and true state, hull, APT (K = 15 points), command, diagnostics
and ack, the tube's ack, one obstacle, and a tube state every fifth step; arrival and finish
events at the end. Every payload is a real message struct through `encode`, so the analyzer
decodes and validates exactly what it would in a real log. `--log` times a real log instead
(the figure of BENCHMARKS.md is a 12-agent faulted launch's). Timed: `analyze_log` (the
RunAnalyzer pass plus loss and latency), from opening the file to the finished figures; and, as
a user meets them, `swarm analyze LOG` and `swarm --help` as subprocesses (`python -m
tools.entry`, what `swarm` runs: interpreter start, imports, reading, output). The median of
`--repeat` runs is reported (the machine may be shared).
"""

from __future__ import annotations

import argparse
import random
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from swarm_runtime.config.scenario import resolve, to_toml
from swarm_runtime.keys import Keys
from swarm_runtime.messages import (
    Ack,
    AgentState,
    AptMsg,
    ClockTick,
    Command,
    Diag,
    Event,
    HullMsg,
    Message,
    ObstacleMsg,
    TubeState,
    encode,
)
from swarm_runtime.recorder import Recording
from swarm_runtime.recording import LogWriter
from swarm_runtime.safety_figures import SafetyMonitor
from swarm_runtime.scene_builder import SceneBuilder
from tools.logs import open_log

TARGET_S = 1.0
HELP_TARGET_S = 0.3
H_NS = 200_000_000  # planning step
K = 15
TUBE_LENGTH, TUBE_RADIUS = 20.0, 1.0
ANCHOR_NS = 1_800_000_000_000_000_000  # a sim-clock log's run time 0 on its axis (2027-01-15)


@dataclass
class SyntheticLog:
    """What was written, for tests to check the analysis against."""

    path: Path
    run_id: str
    agents: int
    steps: int
    messages: int = 0
    dropped_apts: dict[int, list[int]] = field(default_factory=dict)  # agent -> seqs not written
    delays_ns: list[int] = field(default_factory=list)  # wall clock: latency of every message


class _Writer:
    """Feeds encoded messages to the recorder's Recording with receive times."""

    def __init__(self, rec: Recording, log: SyntheticLog, clock: str, rng: random.Random) -> None:
        self.rec, self.log, self.clock, self.rng = rec, log, clock, rng
        self.t_wall = 1_700_000_000_000_000_000
        self.seqs: dict[str, int] = {}

    def seq(self, key: str) -> int:
        self.seqs[key] = self.seqs.get(key, 0) + 1
        return self.seqs[key]

    def put(self, key: str, msg: Message) -> None:
        if self.clock == "wall":  # receive time = start offset + stamp + latency (0.2..3 ms)
            delay = int(self.rng.uniform(0.2e6, 3e6))
            self.log.delays_ns.append(delay)
            received = 1_700_000_000_000_000_000 + msg.stamp_ns + delay
        else:  # sim clock: run time races ahead of wall time; ~20 us between messages
            self.t_wall += 20_000
            received = self.t_wall
        self.rec.add(key, encode(msg), received)
        self.log.messages += 1


def _tube(t_ns: int, seq: int) -> TubeState:
    xs = np.arange(0.0, TUBE_LENGTH + 1e-9, 0.25)
    return TubeState(stamp_ns=t_ns, seq=seq, version=0, centreline=[(float(x), 0.0) for x in xs],
                     radii=[TUBE_RADIUS] * len(xs), z_min=0.9, z_max=1.1, r_safe=0.4)  # fmt: skip


def _agent_messages(w: _Writer, k: Keys, i: int, step: int, t_ns: int, n: int, drop: float) -> None:
    """Agent i's traffic of one step: state, truth, hull; then APT, command, diagnostics."""
    lane = (i % 4) * 0.4 - 0.6
    x = 0.5 + (i // 4) * 0.55 + 0.5 * t_ns * 1e-9
    p = (x, lane + 0.05 * float(np.sin(0.3 * t_ns * 1e-9 + i)), 1.0)
    state = {"stamp_ns": t_ns, "agent_id": i, "p": p, "vel": (0.5, 0.0, 0.0)}
    w.put(k.truth(i), AgentState(seq=w.seq(k.truth(i)), **state))
    noisy = (p[0] + w.rng.gauss(0, 0.01), p[1] + w.rng.gauss(0, 0.01), p[2])
    w.put(k.state(i), AgentState(seq=w.seq(k.state(i)), **{**state, "p": noisy}))
    x0, x1, y0, y1 = x - 0.3, x + 2.5, -0.8, 0.8
    verts = [(x1, y0), (x1, y1), (x0, y1), (x0, y0)]
    w.put(k.hull(i), HullMsg(
        stamp_ns=t_ns, seq=w.seq(k.hull(i)), agent_id=i,
        normals=[(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)],
        offsets=[x1, y1, -x0, -y0], z_min=0.9, z_max=1.1, subgoal=(x1, lane, 1.0), vertices=verts,
    ))  # fmt: skip
    apt_seq = w.seq(k.apt(i))
    if w.rng.random() < drop:
        w.log.dropped_apts.setdefault(i, []).append(apt_seq)
    else:
        pts = [(x + 0.1 * j, p[1], 1.0) for j in range(1, K + 1)]
        w.put(k.apt(i), AptMsg(stamp_ns=t_ns, seq=apt_seq, agent_id=i, t0_ns=t_ns, h=0.2,
                               points=pts))  # fmt: skip
    w.put(k.cmd(i), Command(stamp_ns=t_ns, seq=w.seq(k.cmd(i)), agent_id=i, u=(0.0, 0.0, 0.0),
                            valid_until_ns=t_ns + 2 * H_NS))  # fmt: skip
    solve = w.rng.lognormvariate(0.0, 0.6)
    w.put(k.diag(i), Diag(stamp_ns=t_ns, seq=w.seq(k.diag(i)), agent_id=i, assembly_ms=0.4,
                          solve_ms=solve, total_ms=solve + 0.4, status="optimal", rung=1,
                          live_rows=150 + n))  # fmt: skip


def write_synthetic_log(
    path: Path,
    agents: int = 12,
    duration_s: float = 60.0,
    clock: str = "sim",
    seed: int = 0,
    drop_apt: float = 0.0,
    run_id: str = "bench-analyze",
    safety: bool = True,
) -> SyntheticLog:
    """A recorded run of `agents` agents flying down a straight tube for `duration_s`."""
    keys = Keys(run_id)
    scenario = resolve("paper-dynamic-12", [f"swarm.agents={agents}"])
    metadata = {
        "scenario": {"name": scenario.name, "toml": to_toml(scenario)},
        "run": {"run_id": run_id, "seed": str(seed), "clock": clock, "software_version": "bench",
                "command_line": "tools.bench analyze"},
        "faults": {"profile": "none"},
    }  # fmt: skip
    anchor = ANCHOR_NS if clock == "sim" else None  # as the recorder: sim-clock logs run time
    if anchor is not None:
        metadata["run"]["time_anchor_ns"] = str(anchor)
    steps = round(duration_s * 1e9 / H_NS)
    log = SyntheticLog(Path(path), run_id, agents, steps)
    planner = scenario.planner
    with LogWriter(Path(path), metadata, key_prefix=keys.prefix) as writer:
        scene = SceneBuilder(planner.r_safe, planner.theta_z)
        monitor = SafetyMonitor(planner.theta_z) if safety else None  # False: as older logs
        rec = Recording(writer, keys, scene, anchor_ns=anchor, safety=monitor)
        w = _Writer(rec, log, clock, random.Random(seed))
        for step in range(steps + 1):
            _step(w, keys, step, agents, drop_apt)
        t_end = steps * H_NS
        for i in range(agents):
            detail = {"agent": i, "t": t_end * 1e-9}
            w.put(keys.event(), Event(stamp_ns=t_end, seq=w.seq(keys.event()), source="world",
                                      kind="arrived", detail=detail))  # fmt: skip
        w.put(keys.event(), Event(stamp_ns=t_end, seq=w.seq(keys.event()), source="world",
                                  kind="finished", detail={"t": t_end * 1e-9}))  # fmt: skip
        rec.close()
    return log


def _step(w: _Writer, k: Keys, step: int, agents: int, drop: float) -> None:
    t_ns = step * H_NS
    w.put(k.clock(), ClockTick(stamp_ns=t_ns, seq=w.seq(k.clock()), tick=step, t_ns=t_ns,
                               phase="tube"))  # fmt: skip
    if step % 5 == 0:
        w.put(k.tube_state(), _tube(t_ns, w.seq(k.tube_state())))
    ox = 10.0 - 0.3 * t_ns * 1e-9
    w.put(k.obstacle(0), ObstacleMsg(stamp_ns=t_ns, seq=w.seq(k.obstacle(0)), obstacle_id=0,
                                     shape="ellipse", size=(0.3, 0.2), height=2.0, heading=0.0,
                                     position=(ox, 1.6), velocity=(-0.3, 0.0)))  # fmt: skip
    for i in range(agents):
        _agent_messages(w, k, i, step, t_ns, agents, drop)
    w.put(k.ack("tube"), Ack(stamp_ns=t_ns, seq=w.seq(k.ack("tube")), process="tube", tick=step))
    w.put(k.clock(), ClockTick(stamp_ns=t_ns, seq=w.seq(k.clock()), tick=step, t_ns=t_ns,
                               phase="agents"))  # fmt: skip
    for i in range(agents):
        name = f"agent-{i}"
        w.put(k.ack(name), Ack(stamp_ns=t_ns, seq=w.seq(k.ack(name)), process=name, tick=step))


def run(as_json: bool, argv: list[str]) -> dict:
    from tools.analyze import analyze_log

    parser = argparse.ArgumentParser(prog="python -m tools.bench analyze")
    parser.add_argument("--duration", type=float, default=60.0, help="run time of the log (s)")
    parser.add_argument("--agents", type=int, default=12)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--log", help="analyse this log instead of a synthetic one")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.log) if args.log else Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        if not args.log:
            write_synthetic_log(path, args.agents, args.duration)
        write_s = time.perf_counter() - t0
        reader = open_log(path)
        info = reader.info()
        times = []
        for _ in range(max(1, args.repeat)):
            t = time.perf_counter()
            result = analyze_log(open_log(path))
            times.append(time.perf_counter() - t)
        size = path.stat().st_size
        command = _command_times(["analyze", str(path)], args.repeat, ok=(0, 1, 4))
    helps = _command_times(["--help"], args.repeat, ok=(0,))
    median = statistics.median(times)
    out = {
        "log": args.log or "synthetic",
        "agents": result.metrics.agents,
        "run_time_s": result.metrics.t_end_s,
        "messages": info.message_count,
        "file_mb": round(size / 1e6, 2),
        "write_s": round(write_s, 3),
        "analyze_median_s": round(median, 3),
        "analyze_min_s": round(min(times), 3),
        "analyze_max_s": round(max(times), 3),
        "messages_per_s": round(info.message_count / median),
        "repeat": len(times),
        "target_s": TARGET_S,
        "within_target": median <= TARGET_S,
        "command_analyze_median_s": round(statistics.median(command[0]), 3),
        "command_analyze_min_s": round(min(command[0]), 3),
        "command_analyze_cpu_s": round(statistics.median(command[1]), 3),
        "command_within_target": statistics.median(command[0]) <= TARGET_S,
        "command_help_median_s": round(statistics.median(helps[0]), 3),
        "command_help_min_s": round(min(helps[0]), 3),
        "command_help_cpu_s": round(statistics.median(helps[1]), 3),
        "help_target_s": HELP_TARGET_S,
        "help_within_target": statistics.median(helps[0]) <= HELP_TARGET_S,
    }
    if not as_json:
        table = Table(title="swarm analyze on a recorded run (median of runs; shared machine)")
        table.add_column("figure")
        table.add_column("value", justify="right")
        for k, v in out.items():
            table.add_row(k, str(v))
        Console().print(table)
    return out


def _command_times(
    args: list[str], repeat: int, ok: tuple[int, ...]
) -> tuple[list[float], list[float]]:
    """Wall and CPU (user + system) times of `swarm ARGS` as a subprocess, `repeat` times (the
    first run warms the page cache and is not counted). On a shared machine the CPU time is the
    figure that does not count the neighbours' load."""
    argv = [sys.executable, "-m", "tools.entry", *args]  # the `swarm` command
    walls, cpus = [], []
    for i in range(max(1, repeat) + 1):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        done = subprocess.run(argv, capture_output=True, timeout=120)
        elapsed = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if done.returncode not in ok:
            raise RuntimeError(f"swarm {' '.join(args)}: exit {done.returncode}: {done.stderr!r}")
        if i > 0:
            walls.append(elapsed)
            cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return walls, cpus
