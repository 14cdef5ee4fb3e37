"""`python -m tools.bench recorder [--json]`: how fast LogWriter records and LogReader reads back.

The traffic is the runtime's: N agents (100 by default) each publishing a ~150 B state message at
30 Hz and a ~1 KB APT (15 predicted points) at 5 Hz, as JSON with full-precision floats. The
writer is driven as fast as it goes for `--duration` seconds of wall time, with log times that
advance like a real recording; the file is then read back through `LogReader.messages` and every
message is compared with what was written, so "zero loss" is checked, not assumed.

Payloads come from pools generated before the clock starts (JSON encoding is the publisher's cost,
not the recorder's); the pools are large enough that no payload repeats within a chunk, so the
compression ratio is not flattered.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from swarm_runtime.recording import LogWriter
from tools.logs import open_log

TARGET_MSGS_PER_S = 20_000
STATE_HZ, APT_HZ, APT_POINTS = 30, 5, 15
STATE_SCHEMA = {"type": "object", "title": "tube_swarm.AgentState"}
APT_SCHEMA = {"type": "object", "title": "tube_swarm.Apt"}


def _state(rng: random.Random, agent: int, seq: int) -> bytes:
    body = {
        "agent": agent,
        "seq": seq,
        "stamp_ns": 1_700_000_000_000_000_000 + seq * 33_333_333,
        "p": [rng.uniform(-10, 10) for _ in range(3)],
        "v": [rng.uniform(-1, 1) for _ in range(3)],
    }
    return json.dumps(body, separators=(",", ":")).encode()


def _apt(rng: random.Random, agent: int, seq: int) -> bytes:
    body = {
        "agent": agent,
        "seq": seq,
        "stamp_ns": 1_700_000_000_000_000_000 + seq * 200_000_000,
        "t0_ns": 1_700_000_000_000_000_000 + seq * 200_000_000,
        "h": 0.2,
        "points": [[rng.uniform(-10, 10) for _ in range(3)] for _ in range(APT_POINTS)],
    }
    return json.dumps(body, separators=(",", ":")).encode()


class Traffic:
    """The message stream of `agents` agents: (key, schema name, schema, data, log time)."""

    def __init__(self, agents: int, seed: int = 0) -> None:
        rng = random.Random(seed)
        self.agents = agents
        self.state_keys = [f"swarm/bench/agent/{i}/state" for i in range(agents)]
        self.apt_keys = [f"swarm/bench/agent/{i}/apt" for i in range(agents)]
        # >= 20 ticks of distinct payloads: far more than one 256 KB chunk holds
        self.states = [_state(rng, i % agents, i) for i in range(agents * 60)]
        self.apts = [_apt(rng, i % agents, i) for i in range(agents * 20)]

    def ticks(self) -> Iterator[list[tuple[str, str, dict, bytes, int]]]:
        """One list per 30 Hz tick, log times strictly increasing (as a recorder stamps them)."""
        tick_ns = 1_000_000_000 // STATE_HZ
        s = a = 0
        for tick in range(10**12):
            batch = []
            for i in range(self.agents):
                batch.append((self.state_keys[i], "AgentState", STATE_SCHEMA, self.states[s]))
                s = (s + 1) % len(self.states)
            if tick % (STATE_HZ // APT_HZ) == 0:
                for i in range(self.agents):
                    batch.append((self.apt_keys[i], "Apt", APT_SCHEMA, self.apts[a]))
                    a = (a + 1) % len(self.apts)
            t0 = 1_000_000_000 + tick * tick_ns
            step = tick_ns // (len(batch) + 1)
            yield [(*m, t0 + j * step) for j, m in enumerate(batch)]


def _write(path: Path, traffic: Traffic, duration_s: float, chunk_size: int) -> dict[str, Any]:
    n = payload = 0
    start = time.perf_counter()
    with LogWriter(path, {"bench": {"agents": str(traffic.agents)}}, chunk_size=chunk_size) as w:
        for batch in traffic.ticks():
            for key, name, schema, data, t in batch:
                w.write(key, name, schema, data, t, t)
                payload += len(data)
            n += len(batch)
            if time.perf_counter() - start >= duration_s:
                break
    elapsed = time.perf_counter() - start  # includes the final chunk and the summary
    return {"written": n, "payload_bytes": payload, "write_s": elapsed}


def _read_and_verify(path: Path, traffic: Traffic, written: int) -> dict[str, Any]:
    """Read every message back and compare it with the stream that was written."""
    expected = (m for batch in traffic.ticks() for m in batch)
    read = mismatched = 0
    start = time.perf_counter()
    log = open_log(path)
    for msg in log.messages():
        key, _, _, data, t = next(expected)
        if msg.key != key or msg.data != data or msg.log_time_ns != t:
            mismatched += 1
        read += 1
    elapsed = time.perf_counter() - start
    info = log.info()
    return {
        "read": read,
        "read_s": elapsed,
        "lost": written - read,
        "mismatched": mismatched,
        "truncated": log.truncated,
        "info_count": info.message_count,
    }


def _one_run(directory: Path, traffic: Traffic, duration_s: float, chunk_size: int) -> dict:
    path = directory / f"bench-{time.monotonic_ns()}.mcap"
    try:
        w = _write(path, traffic, duration_s, chunk_size)
        size = path.stat().st_size
        r = _read_and_verify(path, traffic, w["written"])
    finally:
        path.unlink(missing_ok=True)
    return {
        "write_msgs_per_s": w["written"] / w["write_s"],
        "read_msgs_per_s": r["read"] / r["read_s"],
        "messages_written": w["written"],
        "messages_read": r["read"],
        "lost": r["lost"],
        "mismatched": r["mismatched"],
        "bytes_per_msg_on_disk": size / max(w["written"], 1),
        "payload_bytes_per_msg": w["payload_bytes"] / max(w["written"], 1),
        "compression_ratio": w["payload_bytes"] / max(size, 1),
        "write_mb_per_s": w["payload_bytes"] / w["write_s"] / 1e6,
        "file_bytes": size,
        "truncated": r["truncated"],
    }


def run(as_json: bool, argv: list[str]) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m tools.bench recorder")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds of writing per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs; figures are medians")
    parser.add_argument("--agents", type=int, default=100)
    parser.add_argument("--chunk-size", type=int, default=256 * 1024)
    parser.add_argument("--dir", type=Path, default=None, help="where the scratch logs go")
    args = parser.parse_args(argv)
    traffic = Traffic(args.agents)
    with tempfile.TemporaryDirectory(dir=args.dir) as d:
        runs = [
            _one_run(Path(d), traffic, args.duration, args.chunk_size) for _ in range(args.repeats)
        ]
    result = _summarise(runs, args)
    result["state_bytes"] = round(statistics.mean(map(len, traffic.states)), 1)
    result["apt_bytes"] = round(statistics.mean(map(len, traffic.apts)), 1)
    if not as_json:
        _print(result)
    return result


def _summarise(runs: list[dict], args: argparse.Namespace) -> dict[str, Any]:
    def med(name: str) -> float:
        return round(statistics.median(r[name] for r in runs), 2)

    offered = args.agents * (STATE_HZ + APT_HZ)  # msg/s the simulated swarm produces
    write = med("write_msgs_per_s")
    return {
        "write_msgs_per_s": write,
        "read_msgs_per_s": med("read_msgs_per_s"),
        "bytes_per_msg_on_disk": med("bytes_per_msg_on_disk"),
        "payload_bytes_per_msg": med("payload_bytes_per_msg"),
        "compression_ratio": med("compression_ratio"),
        "write_mb_per_s": med("write_mb_per_s"),
        "lost": sum(r["lost"] for r in runs),
        "mismatched": sum(r["mismatched"] for r in runs),
        "target_msgs_per_s": TARGET_MSGS_PER_S,
        "meets_target": write >= TARGET_MSGS_PER_S
        and all(r["lost"] == 0 == r["mismatched"] for r in runs),
        "agents": args.agents,
        "offered_msgs_per_s": offered,
        "realtime_factor": round(write / offered, 2),
        "duration_s": args.duration,
        "repeats": args.repeats,
        "chunk_size": args.chunk_size,
        "cpu_count": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "runs": [
            {k: round(v, 2) if isinstance(v, float) else v for k, v in r.items()} for r in runs
        ],
    }


def _print(result: dict[str, Any]) -> None:
    table = Table(title=f"recorder: {result['agents']} agents, medians of {result['repeats']} runs")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for name in (
        "write_msgs_per_s",
        "read_msgs_per_s",
        "bytes_per_msg_on_disk",
        "payload_bytes_per_msg",
        "compression_ratio",
        "write_mb_per_s",
        "lost",
        "mismatched",
        "realtime_factor",
        "meets_target",
        "load_avg_1m",
    ):
        table.add_row(name, str(result[name]))
    Console().print(table)
