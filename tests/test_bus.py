"""The Zenoh bus: config, in-process pub/sub, and two real processes over a loopback endpoint."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarm_runtime.bus import Bus, poll
from swarm_runtime.bus_config import BusConfig
from swarm_runtime.keys import Keys, new_run_id
from swarm_runtime.messages import AgentState, Command, Event, decode, encode
from swarm_runtime.ports import free_tcp_endpoint

PEER_SCRIPT = Path(__file__).with_name("bus_peer.py")
JOIN_TIMEOUT = 15.0  # a cold child imports numpy, msgspec and zenoh on a shared 2-core machine

# Timeouts measured on the wall clock (bounded loosely enough for a busy machine): one worker.
pytestmark = [pytest.mark.timeout(60), pytest.mark.xdist_group("timed")]


# ------------------------------------------------------------------ config


def test_config_validation_and_json_round_trip() -> None:
    with pytest.raises(ValueError):
        BusConfig(mode="client", listen=("tcp/127.0.0.1:0",), connect=("tcp/127.0.0.1:1",))
    with pytest.raises(ValueError):
        BusConfig(mode="client")  # a client with nowhere to connect
    with pytest.raises(ValueError):
        BusConfig(mode="mesh")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        BusConfig.hub(lease_ms=10)
    cfg = BusConfig.member(["tcp/10.0.0.7:7447"], mode="peer", lease_ms=500)
    assert BusConfig.from_json(cfg.to_json()) == cfg
    assert cfg.listen == ("tcp/127.0.0.1:0",)


def test_zenoh_config_is_explicit() -> None:
    z = BusConfig.member(["tcp/127.0.0.1:7447"], lease_ms=750).zenoh_config()
    assert json.loads(z.get_json("mode")) == "client"
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(z.get_json("listen/endpoints")) == []
    assert json.loads(z.get_json("transport/link/tx/lease")) == 750
    hub = BusConfig.hub().zenoh_config()
    assert json.loads(hub.get_json("mode")) == "router"
    assert json.loads(hub.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(hub.get_json("scouting/multicast/enabled")) is False


def test_free_tcp_endpoint_is_bindable() -> None:
    ep = free_tcp_endpoint()
    host, port = ep.removeprefix("tcp/").rsplit(":", 1)
    assert host == "127.0.0.1" and 0 < int(port) < 65536
    with socket.socket() as s:
        s.bind((host, int(port)))


# ------------------------------------------------------------------ in-process


@pytest.fixture
def hub() -> Iterator[Bus]:
    with Bus(BusConfig.hub(), "launcher") as bus:
        yield bus


def test_locators_report_the_bound_port(hub: Bus) -> None:
    locs = hub.locators()
    assert len(locs) == 1 and locs[0].startswith("tcp/127.0.0.1:")
    assert not locs[0].endswith(":0")
    port = int(locs[0].rsplit(":", 1)[1])
    with socket.create_connection(("127.0.0.1", port), timeout=2):
        pass


def test_local_pub_sub_ring_drops_oldest_and_close_is_idempotent(hub: Bus) -> None:
    keys = Keys(new_run_id())
    sub = hub.subscribe(keys.all_agents("state"), capacity=3)
    pub = hub.publisher(keys.state(4))
    for seq in range(1, 8):
        pub.put(encode(AgentState(stamp_ns=seq, seq=seq, agent_id=4, p=(0, 0, 0), vel=(0, 0, 0))))
    deadline = time.monotonic() + 2.0
    got: list[tuple[str, bytes]] = []
    while time.monotonic() < deadline and (not got or decode(AgentState, got[-1][1]).seq < 7):
        got += sub.drain()
        time.sleep(0.01)
    seqs = [decode(AgentState, data).seq for _, data in got]
    assert {k for k, _ in got} == {keys.state(4)}
    assert seqs[-1] == 7 and len(seqs) <= 3, seqs  # ring of 3 keeps the newest
    assert pub.sent == 7
    hub.close()
    hub.close()
    assert hub.closed and sub.try_recv() is None
    with pytest.raises(RuntimeError):
        hub.publisher(keys.state(1))


def test_recv_times_out(hub: Bus) -> None:
    sub = hub.subscribe(Keys(new_run_id()).clock())
    t0 = time.monotonic()
    assert sub.recv(timeout=0.1) is None
    # not before the timeout; the bound above only says it returns (a busy machine is late)
    assert 0.09 <= time.monotonic() - t0 < 2.0


def test_peer_mode_sessions_exchange() -> None:
    keys = Keys(new_run_id())
    with (
        Bus(BusConfig(mode="peer", listen=("tcp/127.0.0.1:0",)), "a") as a,
        Bus(BusConfig.member(a.locators(), mode="peer"), "b") as b,
    ):
        sub = a.subscribe(keys.event(), fifo=True)
        pub = b.publisher(keys.event())
        got = None
        for i in range(100):  # until the subscription has propagated to b
            pub.put(encode(Event(stamp_ns=i, seq=i, source="b", kind="start")))
            got = sub.recv(timeout=0.02)
            if got is not None:
                break
        assert got is not None and decode(Event, got[1]).source == "b"


# ------------------------------------------------------------------ two processes


def _spawn(hub: Bus, run_id: str, name: str, *extra: str) -> subprocess.Popen[str]:
    cfg = BusConfig.member(hub.locators())
    cmd = [sys.executable, str(PEER_SCRIPT), "--config", cfg.to_json(), "--run", run_id]
    cmd += ["--name", name, *extra]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _end(proc: subprocess.Popen[str]) -> None:
    """Kill the child by its pid if it is still running, and reap it."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=10)


def test_two_processes_exchange_and_liveliness_sees_sigkill(hub: Bus) -> None:
    run_id = new_run_id()
    keys = Keys(run_id)
    watch = hub.watch_liveliness(keys.all_alive())
    hello = hub.subscribe(keys.event(), fifo=True)
    replies = hub.subscribe(keys.state(0), fifo=True)
    cmd_pub = hub.publisher(keys.cmd(0))
    proc = _spawn(hub, run_id, "peer-a")
    try:
        assert watch.wait_for(keys.alive("peer-a"), True, JOIN_TIMEOUT) is not None
        got = hello.recv(timeout=JOIN_TIMEOUT)  # child -> test process
        assert got is not None and decode(Event, got[1]).source == "peer-a"
        reply = None
        for seq in range(1, 200):  # test process -> child -> test process
            u = (float(seq), 2.0, 3.0)
            cmd_pub.put(encode(Command(stamp_ns=seq, seq=seq, agent_id=0, u=u, valid_until_ns=1)))
            got = poll([replies], timeout=0.05)
            if got is not None:
                reply = decode(AgentState, got[1][1])
                break
        assert reply is not None and reply.p == (float(reply.seq), 2.0, 3.0)
        t_kill = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        left = watch.wait_for(keys.alive("peer-a"), False, 1.0)
        assert left is not None, "liveliness did not see the SIGKILLed child leave within 1 s"
        assert left.t_mono - t_kill < 1.0
        assert keys.alive("peer-a") not in watch.alive
    finally:
        _end(proc)


def test_child_exits_promptly_on_sigterm_with_session_closed(hub: Bus) -> None:
    run_id = new_run_id()
    keys = Keys(run_id)
    watch = hub.watch_liveliness(keys.all_alive())
    proc = _spawn(hub, run_id, "peer-b")
    try:
        assert watch.wait_for(keys.alive("peer-b"), True, JOIN_TIMEOUT) is not None
        t0 = time.monotonic()
        os.kill(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=5)
        assert time.monotonic() - t0 < 3.0
        assert proc.returncode == 128 + signal.SIGTERM, err  # exited by itself, not killed
        assert out.strip().splitlines()[-1] == "closed", (out, err)
        # The token was undeclared (or the link closed): the watch sees the child leave.
        assert watch.wait_for(keys.alive("peer-b"), False, 2.0) is not None
    finally:
        _end(proc)


def test_child_exits_after_normal_return_without_explicit_close(hub: Bus) -> None:
    run_id = new_run_id()
    keys = Keys(run_id)
    watch = hub.watch_liveliness(keys.all_alive())
    proc = _spawn(hub, run_id, "peer-c", "--exit-after", "0.5", "--no-with")
    try:
        assert watch.wait_for(keys.alive("peer-c"), True, JOIN_TIMEOUT) is not None
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert time.monotonic() - t0 < 5.0  # the atexit hook closed the session, no hang
        assert watch.wait_for(keys.alive("peer-c"), False, 2.0) is not None
    finally:
        _end(proc)


def test_a_full_ring_drops_the_oldest_and_counts_it() -> None:
    with Bus(BusConfig.hub(), "hub") as hub:
        endpoint = hub.locators()[0]
        with Bus(BusConfig.member([endpoint]), "sub") as member:
            sub = member.subscribe("ring/test", capacity=3)
            pub = hub.publisher("ring/test", block=True)
            deadline = time.monotonic() + 10.0  # the subscription has reached the router
            while not sub.drain() and time.monotonic() < deadline:  # once a probe gets through
                pub.put(b"probe")
                member.wait(0.05)
            assert time.monotonic() < deadline, "the subscription never reached the router"
            time.sleep(0.1)  # probes still in flight arrive before the test's messages
            sub.drain()
            before = sub.overflowed  # probes the ring let go while the test waited
            for k in range(5):
                pub.put(str(k).encode())
            deadline = time.monotonic() + 5.0
            while member.overflowed < before + 2 and time.monotonic() < deadline:
                member.wait(0.05)
            assert [data for _key, data in sub.drain()] == [b"2", b"3", b"4"]
            assert sub.overflowed - before == member.overflowed - before == 2
