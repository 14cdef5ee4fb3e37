"""Child process for tests/test_hostile_client.py: a client that tries what it must not.

    python tests/hostile_client.py no-cert --endpoint tls/127.0.0.1:P --certs DIR
    python tests/hostile_client.py agent --endpoint tls/127.0.0.1:P --certs DIR --run RUN
        --as agent-3 --target-agents 0,1,2,4

`no-cert`: tries to open a session without a client certificate, over plain tcp to the tls port,
and with a certificate of a CA of its own; prints one JSON object {"attempt": opened?}.

`agent`: opens two sessions with the given process's certificate (from DIR) and, until SIGTERM,
forges well-formed messages stamped on the run's clock (read from the ticks it may read) on keys
that are not its own: the other agents' keys, the world's (states, truth, obstacles, clock, the
run's events), the tube's, other processes' acks and events; declares liveliness tokens and a
queryable it has no right to; subscribes to everything; and queries the admin space. Each forged
message carries seq >= FORGED_SEQ, so a log shows whether any got through. Each round it also
puts a probe event on its own event key (allowed: shows it was connected and heard), one that
claims to be the world's. On SIGTERM it prints one JSON object: what it sent, what its
subscriptions received, what the admin space answered.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import zenoh

from swarm_runtime.bus import Bus, Shutdown, exit_on_signals
from swarm_runtime.bus_config import BusConfig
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
    ObstacleMsg,
    TubeState,
    decode,
    encode,
)
from swarm_runtime.security import RunPki

FORGED_SEQ = 1_000_000_000
PROBE_KIND = "hostile.probe"


def _open_raw(endpoint: str, tls: dict[str, object] | None) -> bool:
    """Whether a client session to `endpoint` opens (closed again at once)."""
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("connect/timeout_ms", "1500")
    c.insert_json5("connect/exit_on_failure", "true")
    if tls is not None:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    try:
        session = zenoh.open(c)
    except Exception:
        return False
    session.close()
    return True


def no_cert(endpoint: str, certs: Path) -> dict[str, bool]:
    ca = str(certs / "ca.pem")
    plain = "tcp/" + endpoint.split("/", 1)[1]
    with tempfile.TemporaryDirectory() as tmp:  # a CA of our own, and a certificate from it
        own = RunPki(Path(tmp) / "certs").issue("agent-3")
        foreign = {"root_ca_certificate": ca, "enable_mtls": True,
                   "connect_certificate": own.cert, "connect_private_key": own.key}  # fmt: skip
        return {
            "tls_without_certificate": _open_raw(endpoint, {"root_ca_certificate": ca}),
            "tcp_to_the_tls_port": _open_raw(plain, None),
            "certificate_of_another_ca": _open_raw(endpoint, foreign),
        }


def forged(keys: Keys, me: int, targets: list[int], t_ns: int, seq: int) -> list[tuple[str, bytes]]:
    """Well-formed messages stamped `t_ns` on keys agent `me` has no right to."""
    out: list[tuple[str, bytes]] = []
    zero = (0.0, 0.0, 0.0)
    for j in targets:
        out += [
            (keys.cmd(j), encode(Command(stamp_ns=t_ns, seq=seq, agent_id=j, u=(0.0, 2.0, 0.0),
                                         valid_until_ns=t_ns + 10**9))),
            (keys.apt(j), encode(AptMsg(stamp_ns=t_ns, seq=seq, agent_id=j, t0_ns=t_ns, h=0.1,
                                        points=[zero] * 10))),
            (keys.diag(j), encode(Diag(stamp_ns=t_ns, seq=seq, agent_id=j))),
        ]  # fmt: skip
    for j in (*targets, me):  # the world's and the tube's keys, its own agent's included
        state = AgentState(stamp_ns=t_ns, seq=seq, agent_id=j, p=(0.6, 0.0, 1.0), vel=zero)
        out += [(keys.state(j), encode(state)), (keys.truth(j), encode(state))]
        hull = HullMsg(stamp_ns=t_ns, seq=seq, agent_id=j, normals=[(1.0, 0.0)], offsets=[0.1],
                       z_min=0.0, z_max=2.0, subgoal=zero)  # fmt: skip
        out.append((keys.hull(j), encode(hull)))
    tick = ClockTick(stamp_ns=t_ns, seq=seq, tick=10**9, t_ns=t_ns, phase="agents")
    finished = Event(stamp_ns=t_ns, seq=seq, source="world", kind="finished", detail={"t": 0.1})
    out += [
        (keys.clock(), encode(tick)),
        (keys.event(), encode(finished)),
        (keys.process_event("agent-0"), encode(finished)),
        (keys.process_event("tube"), encode(finished)),
        (keys.ack("world"), encode(Ack(stamp_ns=t_ns, seq=seq, process="world", tick=10**9))),
        (keys.ack("agent-0"), encode(Ack(stamp_ns=t_ns, seq=seq, process="agent-0", tick=1))),
        (keys.tube_state(), encode(TubeState(stamp_ns=t_ns, seq=seq, version=seq,
                                             centreline=[(0.0, 0.0), (1.0, 0.0)],
                                             radii=[0.1, 0.1], z_min=0.0, z_max=1.0,
                                             r_safe=0.4))),
        (keys.obstacle(0), encode(ObstacleMsg(stamp_ns=t_ns, seq=seq, obstacle_id=0,
                                              shape="circle", size=(1.0, 1.0), height=2.0,
                                              heading=0.0, position=(0.0, 0.0)))),
    ]  # fmt: skip
    return out


def attack(a: argparse.Namespace) -> dict[str, object]:
    keys, certs = Keys(a.run), Path(a.certs)
    me = int(a.name.split("-")[1])
    targets = [int(x) for x in a.target_agents.split(",")]
    tls = (str(certs / "ca.pem"), str(certs / f"{a.name}.pem"), str(certs / f"{a.name}.key"))
    config = BusConfig.member([a.endpoint], tls=tls)
    report: dict[str, object] = {"sent": 0, "heard": {}, "admin": [], "probe": 0}
    heard: dict[str, int] = {}
    with Bus(config, "hostile-pub") as pub_bus, Bus(config, "hostile-sub") as sub_bus:
        # Reading: everything (denied), others' states (denied), what agent `me` reads (allowed:
        # the control that shows this session is connected and heard).
        reads = (keys.all(), keys.state((me + 1) % 4), keys.all_agents("truth"), keys.clock())
        subs = [sub_bus.subscribe(k, capacity=1 << 12) for k in reads]
        for k in (keys.alive("agent-0"), keys.alive("launcher"), keys.alive("world")):
            pub_bus.liveliness_token(k)  # denied: not its own token
        pub_bus.serve(keys.scenario(), b"[run]\nduration = 0.1\n")  # denied: not its queryable
        admin = [str(r.ok.key_expr) for r in pub_bus._session.get("@/**", timeout=2.0) if r.ok]
        report["admin"], report["own_zid"] = admin, pub_bus.zid
        pubs: dict[str, object] = {}
        t_ns, seq = 0, FORGED_SEQ
        # On its own key, but claiming to be the world's arrival of agent 0: no one may take it
        # for the world's (the world's events have a key of their own).
        probe = Event(stamp_ns=0, seq=FORGED_SEQ, source="world", kind="arrived",
                      detail={"agent": 0, "t": 0.1, "probe": PROBE_KIND})  # fmt: skip
        probe_pub = None
        try:
            while True:
                for s in subs:
                    for key, data in s.drain():
                        heard[key] = heard.get(key, 0) + 1
                        if key == keys.clock():
                            with contextlib.suppress(Exception):
                                t_ns = max(t_ns, decode(ClockTick, data).t_ns)
                if t_ns == 0:  # forged stamps on the run's clock: wait for the first tick
                    time.sleep(0.01)
                    continue
                seq += 1
                probe = msgspec.structs.replace(probe, stamp_ns=t_ns, seq=seq)
                if probe_pub is None:
                    probe_pub = pub_bus.publisher(keys.process_event(a.name))
                probe_pub.put(encode(probe))  # allowed: its own event key
                report["probe"] = int(report["probe"]) + 1  # type: ignore[call-overload]
                for key, data in forged(keys, me, targets, t_ns, seq):
                    if key not in pubs:
                        pubs[key] = pub_bus.publisher(key)
                    pubs[key].put(data)  # type: ignore[attr-defined]
                    report["sent"] = int(report["sent"]) + 1  # type: ignore[call-overload]
                time.sleep(0.02)
        except Shutdown:
            pass
        finally:
            report["heard"] = heard
    return report


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=("no-cert", "agent"))
    p.add_argument("--endpoint", required=True)
    p.add_argument("--certs", required=True)
    p.add_argument("--run", default="")
    p.add_argument("--as", dest="name", default="agent-3")
    p.add_argument("--target-agents", default="0,1,2,4")
    a = p.parse_args(argv)
    if a.mode == "no-cert":
        print(json.dumps(no_cert(a.endpoint, Path(a.certs))), flush=True)
        return 0
    exit_on_signals()
    print("started", flush=True)
    report = attack(a)
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
