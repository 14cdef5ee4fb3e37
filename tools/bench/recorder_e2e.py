"""`python -m tools.bench recorder_e2e [--json] [--rate 20000] [--duration 5] [--agents 100]`

End to end through the recorder process: this benchmark opens the hub of a bus, spawns
`python -m swarm_runtime.recorder`, publishes real typed messages (100 agents' state at 30 Hz and
APTs at 5 Hz, scaled to `--rate` messages/s) over Zenoh on loopback for `--duration` s, stops the
recorder with SIGTERM and reads the log back: messages/s sustained, and how many were lost
(every published seq must be in the log). The writer alone is measured by `tools.bench.recorder`.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from swarm_runtime.bus import Bus
from swarm_runtime.bus_config import BusConfig
from swarm_runtime.config.scenario import resolve, to_toml
from swarm_runtime.keys import Keys
from swarm_runtime.messages import AgentState, AptMsg, encode
from tools.logs import open_log


def _payloads(agents: int, seq: int, t_ns: int, apt: bool) -> list[tuple[int, bytes]]:
    out = []
    for i in range(agents):
        if apt:
            pts = [(0.1 * k + i, 0.0, 1.0) for k in range(15)]
            m = AptMsg(stamp_ns=t_ns, seq=seq, agent_id=i, t0_ns=t_ns, h=0.2, points=pts)
        else:
            m = AgentState(stamp_ns=t_ns, seq=seq, agent_id=i, p=(i, 0.5, 1.0), vel=(0.3, 0, 0))
        out.append((i, encode(m)))
    return out


def run(as_json: bool, argv: list[str]) -> dict:
    p = argparse.ArgumentParser(prog="python -m tools.bench recorder_e2e")
    p.add_argument("--rate", type=float, default=20_000.0, help="messages per second offered")
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--agents", type=int, default=100)
    a = p.parse_args(argv)
    run_id = "bench-recorder"
    keys = Keys(run_id)
    with tempfile.TemporaryDirectory() as tmp, Bus(BusConfig.hub(), "launcher") as bus:
        scenario = Path(tmp) / "scenario.toml"
        scenario.write_text(to_toml(resolve("corridor-swap-2")))
        log = Path(tmp) / "bench.mcap"
        endpoint = bus.locators()[0]
        watch = bus.watch_liveliness(keys.alive("recorder"))
        rec = subprocess.Popen(
            [sys.executable, "-m", "swarm_runtime.recorder", "--run", run_id, "--connect",
             endpoint, "--scenario", str(scenario), "--out", str(log)],
        )  # fmt: skip
        try:
            watch.wait_for(keys.alive("recorder"), alive=True, timeout=30)
            pubs = {
                (kind, i): bus.publisher(keys.agent(i, kind), block=True)
                for kind in ("state", "apt")
                for i in range(a.agents)
            }
            sent, t_start = _publish(pubs, a, keys)
            elapsed = time.monotonic() - t_start
            time.sleep(0.5)
            rec.send_signal(signal.SIGTERM)
            rec.wait(timeout=30)
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait()
        t0 = time.monotonic()
        recorded = sum(1 for m in open_log(log).messages(["*/state", "*/apt"]))
        read_s = time.monotonic() - t0
    result = {
        "offered_msgs_per_s": round(sent / elapsed, 1),
        "sent": sent,
        "recorded": recorded,
        "lost": sent - recorded,
        "recorded_msgs_per_s": round(recorded / elapsed, 1),
        "read_back_s": round(read_s, 3),
    }
    if not as_json:
        print(result)
    return result


def _publish(pubs: dict, a: argparse.Namespace, keys: Keys) -> tuple[int, float]:
    """Publish at about --rate msg/s in 10 ms batches (state 30 Hz : APT 5 Hz per agent)."""
    per_batch = max(1, round(a.rate * 0.01))
    state_share = 30 / 35
    sent, seq_state, seq_apt = 0, 0, 0
    t_start = time.monotonic()
    batch = 0
    while time.monotonic() - t_start < a.duration:
        want_states = round(per_batch * state_share)
        n = 0
        while n < per_batch:
            apt = n >= want_states
            if apt:
                seq_apt += 1
            else:
                seq_state += 1
            seq = seq_apt if apt else seq_state
            kind = "apt" if apt else "state"
            for i, data in _payloads(min(a.agents, per_batch - n), seq, seq * 10_000_000, apt):
                pubs[(kind, i)].put(data)
                n += 1
                sent += 1
        batch += 1
        pause = t_start + batch * 0.01 - time.monotonic()
        if pause > 0:
            time.sleep(pause)
    return sent, t_start
