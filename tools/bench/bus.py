"""`python -m tools.bench bus [--json] [--n 12]`: measure the two candidate Zenoh topologies.

For each topology a hub session is opened in this process (the launcher's role) and N child
processes are spawned (subprocess, never fork), each publishing an AgentState at `--rate` Hz on
its own key and subscribing to every agent's state, as agents will. Reported per topology:

- threads: OS threads of the children and of the hub (from /proc/<pid>/status);
- cpu_pct: CPU time of children + hub over the measurement window (100 = one core);
- latency p50/p99: publisher stamp (time.time_ns) to receipt, over every received message;
- delivery: received / expected messages in the window;
- kill_detect_ms: SIGKILL of one child to the hub's liveliness "left" event;
- stop_detect_ms: SIGSTOP of another child to its "left" event (bounded by the link lease).

Topologies: "router" (hub in router mode, children clients of it), "peer" (hub a listening
peer, children peers that connect to it and to each other through gossip: a full mesh) and
"router-tls" (the router with mutual TLS and a certificate per child, as a secure launch has
it, without its access control: what TLS alone costs beside "router") and "router-tls-acl"
(with access control too: each child may put only its own state, as a secure launch's rules).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarm_runtime.bus import Bus, exit_on_signals, poll
from swarm_runtime.bus_config import BusConfig, Mode, TlsPaths
from swarm_runtime.keys import Keys, new_run_id
from swarm_runtime.messages import AgentState, Rejections, encode
from swarm_runtime.security import Rights, access_control, run_credentials

CLK_TCK = os.sysconf("SC_CLK_TCK")
TOPOLOGIES = ("router", "peer", "router-tls", "router-tls-acl")


# --------------------------------------------------------------------------- child process


def child_main(argv: list[str]) -> None:
    """One simulated agent: publish own state at `rate`, receive everyone's, report latencies."""
    p = argparse.ArgumentParser()
    p.add_argument("--child", action="store_true")
    p.add_argument("--config", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--index", type=int, required=True)
    p.add_argument("--rate", type=float, default=5.0)
    a = p.parse_args(argv)
    exit_on_signals()
    keys = Keys(a.run)
    name = f"agent-{a.index}"
    lat_ns: list[int] = []
    recv_wall: list[int] = []
    rej = Rejections()
    with Bus(BusConfig.from_json(a.config), name) as bus:
        sub = bus.subscribe(keys.all_agents("state"), capacity=1024)
        pub = bus.publisher(keys.state(a.index))
        bus.liveliness_token(keys.alive(name))
        try:
            _child_loop(a.index, a.rate, sub, pub, rej, lat_ns, recv_wall)
        finally:
            out = {"lat_ns": lat_ns, "recv_wall_ns": recv_wall, "rejected": rej.total}
            sys.stdout.write(json.dumps(out) + "\n")
            sys.stdout.flush()


def _child_loop(
    index: int,
    rate: float,
    sub: Any,
    pub: Any,
    rej: Rejections,
    lat_ns: list[int],
    recv_wall: list[int],
) -> None:
    period = 1.0 / rate
    # Spread phases so that publications do not all coincide (as with wall-clock agents).
    next_t = time.monotonic() + (index * 0.618 % 1.0) * period
    seq = 0
    while True:
        if time.monotonic() >= next_t:
            seq += 1
            msg = AgentState(
                stamp_ns=time.time_ns(),
                seq=seq,
                agent_id=index,
                p=(float(index), 0.0, 1.0),
                vel=(0.0, 0.0, 0.0),
            )
            pub.put(encode(msg))
            next_t += period
        got = poll([sub], timeout=max(0.0, next_t - time.monotonic()))
        items = [got[1], *sub.drain()] if got is not None else []
        for key, data in items:
            now = time.time_ns()
            m = rej.decode(key, AgentState, data)
            if m is not None and m.agent_id != index:
                lat_ns.append(now - m.stamp_ns)
                recv_wall.append(now)


# --------------------------------------------------------------------------- parent side


@dataclass
class Child:
    index: int
    proc: subprocess.Popen[str]
    stderr: Any
    report: dict[str, Any] | None = None


@dataclass
class TopologyResult:
    topology: str
    n: int
    threads_children: int = 0
    threads_hub: int = 0
    cpu_pct_children: float = 0.0
    cpu_pct_hub: float = 0.0
    latency_ms_p50: float = float("nan")
    latency_ms_p99: float = float("nan")
    latency_ms_max: float = float("nan")
    delivery: float = 0.0
    startup_s: float = float("nan")
    kill_detect_ms: float | None = None
    stop_detect_ms: float | None = None
    lease_ms: int = 0
    errors: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["threads_total"] = self.threads_children + self.threads_hub
        d["threads_per_child"] = round(self.threads_children / max(self.n, 1), 1)
        d["cpu_pct_total"] = round(self.cpu_pct_children + self.cpu_pct_hub, 1)
        return d


def _proc_threads(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("Threads:"):
                return int(line.split()[1])
    return 0


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def _configs(
    topology: str, lease_ms: int, n: int, folder: Path, run_id: str
) -> tuple[BusConfig, Mode, dict[int, TlsPaths]]:
    """The hub's config, the children's mode and, for TLS, each child's credentials."""
    if topology == "router":
        return BusConfig.hub(lease_ms=lease_ms), "client", {}
    if topology == "peer":
        hub = BusConfig(mode="peer", listen=("tcp/127.0.0.1:0",), lease_ms=lease_ms)
        return hub, "peer", {}
    if topology in ("router-tls", "router-tls-acl"):
        names = [f"agent-{i}" for i in range(n)]
        router, creds = run_credentials(folder / "certs", names, ["tls/127.0.0.1:0"])
        acl = None
        if topology == "router-tls-acl":
            k = Keys(run_id)

            def states(name: str) -> Rights:
                return Rights((k.state(int(name.split("-")[1])),), (k.all_agents("state"),))

            acl = json.dumps(access_control(k, names, rights_of=states))
        tls_hub = (router.ca, router.cert, router.key)
        hub = BusConfig.hub(("tls/127.0.0.1:0",), lease_ms, tls_hub, access_control=acl)
        tls = {i: (c.ca, c.cert, c.key) for i, c in enumerate(creds[name] for name in names)}
        return hub, "client", tls
    raise ValueError(f"unknown topology {topology!r}")


def _spawn(index: int, cfg: BusConfig, run_id: str, rate: float) -> Child:
    err = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 -- outlives this call, closed in _stop_all
    cmd = [sys.executable, "-m", "tools.bench.bus", "--child", "--config", cfg.to_json()]
    cmd += ["--run", run_id, "--index", str(index), "--rate", str(rate)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    return Child(index, proc, err)


def _stop_all(children: list[Child], grace_s: float = 3.0) -> None:
    """SIGTERM every child by pid (SIGCONT first for a frozen one), collect reports, SIGKILL
    stragglers."""
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGCONT)
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for c in children:
        try:
            out, _ = c.proc.communicate(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            out, _ = c.proc.communicate()
        line = out.strip().splitlines()[-1] if out and out.strip() else ""
        if line.startswith("{"):
            c.report = json.loads(line)
        c.stderr.close()


def _detect(hub_watch: Any, key: str, sig: int, child: Child, timeout: float) -> float | None:
    """Send `sig` to the child and time until its liveliness token is reported gone (ms)."""
    hub_watch.poll()
    t0 = time.monotonic()
    child.proc.send_signal(sig)
    ev = hub_watch.wait_for(key, alive=False, timeout=timeout)
    return None if ev is None else (ev.t_mono - t0) * 1e3


def run_topology(
    topology: str, n: int, rate: float, window: float, lease_ms: int
) -> TopologyResult:
    res = TopologyResult(topology=topology, n=n, lease_ms=lease_ms)
    run_id = new_run_id()
    keys = Keys(run_id)
    folder = Path(tempfile.mkdtemp(prefix="bench-bus-"))
    hub_cfg, child_mode, tls = _configs(topology, lease_ms, n, folder, run_id)
    children: list[Child] = []
    wall = (0, 0)
    with Bus(hub_cfg, "launcher") as hub:
        try:
            watch = hub.watch_liveliness(keys.all_alive())

            def child_cfg(i: int) -> BusConfig:
                return BusConfig.member(
                    hub.locators(), mode=child_mode, lease_ms=lease_ms, tls=tls.get(i)
                )

            t_start = time.monotonic()
            children = [_spawn(i, child_cfg(i), run_id, rate) for i in range(n)]
            names = {keys.alive(f"agent-{i}") for i in range(n)}
            while not names <= watch.alive and time.monotonic() - t_start < 30.0:
                watch.poll()
                time.sleep(0.01)
            res.startup_s = time.monotonic() - t_start
            if not names <= watch.alive:
                res.errors.append(f"only {len(watch.alive & names)}/{n} children came up")
                return res
            time.sleep(1.0)  # let the mesh settle before measuring
            wall = _measure(res, children, window)
            if n >= 2:
                key0, key1 = keys.alive("agent-0"), keys.alive("agent-1")
                res.kill_detect_ms = _detect(watch, key0, signal.SIGKILL, children[0], 5.0)
                res.stop_detect_ms = _detect(
                    watch, key1, signal.SIGSTOP, children[1], 4.0 * lease_ms / 1e3
                )
        finally:
            _stop_all(children)
            shutil.rmtree(folder, ignore_errors=True)
    _latency(res, children, wall, rate)
    return res


def _measure(res: TopologyResult, children: list[Child], window: float) -> tuple[int, int]:
    """Threads and CPU over the window; returns the window as wall-clock ns (for latencies)."""
    pids = [c.proc.pid for c in children]
    me = os.getpid()
    cpu0 = sum(_proc_cpu_s(p) for p in pids)
    hub0 = _proc_cpu_s(me)
    w0, wall0 = time.monotonic(), time.time_ns()
    time.sleep(window / 2)
    res.threads_children = sum(_proc_threads(p) for p in pids)
    res.threads_hub = _proc_threads(me)
    time.sleep(window / 2)
    dt, wall1 = time.monotonic() - w0, time.time_ns()
    res.cpu_pct_children = round(100.0 * (sum(_proc_cpu_s(p) for p in pids) - cpu0) / dt, 1)
    res.cpu_pct_hub = round(100.0 * (_proc_cpu_s(me) - hub0) / dt, 1)
    return wall0, wall1


def _latency(
    res: TopologyResult, children: list[Child], wall: tuple[int, int], rate: float
) -> None:
    """Latency percentiles and delivery ratio over the window, from the children's reports."""
    t0, t1 = wall
    lat: list[int] = []
    reporters = 0
    for c in children:
        if c.report is None:
            if c.index != 0:  # child 0 was SIGKILLed on purpose; child 1 is resumed and reports
                res.errors.append(f"child {c.index} sent no report (rc={c.proc.returncode})")
            continue
        reporters += 1
        for w, dl in zip(c.report["recv_wall_ns"], c.report["lat_ns"], strict=True):
            if t0 <= w <= t1:
                lat.append(dl)
    # Every reporting child hears the n - 1 others, all alive during the window.
    expected = reporters * (res.n - 1) * rate * (t1 - t0) / 1e9
    if lat:
        a = np.asarray(lat, dtype=float) / 1e6
        res.latency_ms_p50 = round(float(np.percentile(a, 50)), 3)
        res.latency_ms_p99 = round(float(np.percentile(a, 99)), 3)
        res.latency_ms_max = round(float(a.max()), 3)
    res.delivery = round(len(lat) / expected, 3) if expected > 0 else 0.0


def run(as_json: bool, argv: list[str]) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="python -m tools.bench bus")
    p.add_argument("--n", type=int, default=12, help="child processes per topology")
    p.add_argument("--rate", type=float, default=5.0, help="Hz each child publishes at")
    p.add_argument("--window", type=float, default=6.0, help="measurement window (s)")
    p.add_argument("--lease-ms", type=int, default=1000, help="link lease of every session")
    p.add_argument("--topologies", default=",".join(TOPOLOGIES))
    a = p.parse_args(argv)
    results = [
        run_topology(t, a.n, a.rate, a.window, a.lease_ms).as_dict()
        for t in a.topologies.split(",")
    ]
    out = {"bench": "bus", "n": a.n, "rate_hz": a.rate, "window_s": a.window, "results": results}
    if not as_json:
        _print_table(out)
    return out


def _print_table(out: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    cols = [
        ("threads_total", "threads (all)"),
        ("threads_hub", "threads (hub)"),
        ("threads_per_child", "thr/child"),
        ("cpu_pct_total", "CPU % (100 = 1 core)"),
        ("cpu_pct_hub", "hub CPU %"),
        ("latency_ms_p50", "p50 ms"),
        ("latency_ms_p99", "p99 ms"),
        ("latency_ms_max", "max ms"),
        ("delivery", "delivery"),
        ("startup_s", "all joined, s"),
        ("kill_detect_ms", "SIGKILL seen gone, ms"),
        ("stop_detect_ms", "SIGSTOP seen gone, ms"),
    ]
    t = Table(title=f"Zenoh bus, {out['n']} processes at {out['rate_hz']} Hz")
    t.add_column("metric")
    for r in out["results"]:
        t.add_column(r["topology"], justify="right")
    for k, head in cols:
        cells = []
        for r in out["results"]:
            v = r[k]
            cells.append("-" if v is None else f"{v:.1f}" if isinstance(v, float) else str(v))
        t.add_row(head, *cells)
    console = Console()
    console.print(t)
    for r in out["results"]:
        for e in r["errors"]:
            console.print(f"[red]{r['topology']}: {e}[/red]")


if __name__ == "__main__":
    if "--child" in sys.argv[1:]:
        child_main(sys.argv[1:])
    else:
        print(json.dumps(run(as_json=True, argv=sys.argv[1:])))
