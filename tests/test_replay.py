"""`swarm replay`: the schedule and sending loop (fake clock), and a real replay over Zenoh on
loopback: a subscriber in this process sees the recorded bytes, in order, under the new run id."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from swarm_runtime.bus import Bus, Subscription
from swarm_runtime.bus_config import BusConfig
from tools.bench.analyze import write_synthetic_log
from tools.logs import LogMessage, open_log
from tools.replay import ReplayOptions, replay, rewrite_key, schedule

SWARM = [sys.executable, "-m", "tools.cli"]


def _msg(t_ms: int, key: str = "swarm/a/clock", data: bytes = b"x") -> LogMessage:
    return LogMessage(key, "ClockTick", data, t_ms * 1_000_000, 0, 1)


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    write_synthetic_log(path, agents=2, duration_s=1.0, run_id="orig")
    return path


def test_schedule_follows_log_time_deltas_over_rate_and_skips_the_offset() -> None:
    msgs = [_msg(t) for t in (1000, 1100, 1500, 3000)]
    assert [at for at, _ in schedule(msgs, 1.0)] == pytest.approx([0.0, 0.1, 0.5, 2.0])
    assert [at for at, _ in schedule(msgs, 2.0)] == pytest.approx([0.0, 0.05, 0.25, 1.0])
    assert [at for at, _ in schedule(msgs, 0.0)] == [0.0] * 4
    late = list(schedule(msgs, 1.0, start_offset_s=0.2))
    assert [m.log_time_ns for _, m in late] == [1_500_000_000, 3_000_000_000]
    assert [at for at, _ in late] == pytest.approx([0.0, 1.5])


def test_rewrite_key_changes_only_the_run_chunk() -> None:
    assert rewrite_key("swarm/old/agent/3/apt", "new") == "swarm/new/agent/3/apt"
    assert rewrite_key("swarm/old/agent/3/apt", None) == "swarm/old/agent/3/apt"
    assert rewrite_key("other/old/x", "new") == "other/old/x"


@pytest.mark.parametrize(
    "kwargs", [{"rate": -1.0}, {"rate": float("nan")}, {"start_offset_s": -1}, {"run": "Bad Id"}]
)
def test_bad_options_are_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        ReplayOptions(**kwargs)


def test_replay_sends_every_byte_in_order_on_schedule(log: Path) -> None:
    reader = open_log(log)
    recorded = list(reader.messages())
    clock, sent = FakeClock(), []
    waited = []
    opts = ReplayOptions(rate=2.0, run="copy")
    stats = replay(reader, lambda k, d: sent.append((k, d, clock.now)), opts,
                   before_first=waited.append, clock=clock, sleep=clock.sleep)  # fmt: skip
    assert [(k, d) for k, d, _ in sent] == [
        (m.key.replace("swarm/orig/", "swarm/copy/"), m.data) for m in recorded
    ]
    assert waited == [sent[0][0]]
    t0 = recorded[0].log_time_ns
    for (_, _, at), m in zip(sent, recorded, strict=True):
        assert at - sent[0][2] == pytest.approx((m.log_time_ns - t0) * 1e-9 / 2.0, abs=1e-9)
    assert stats.sent == len(recorded) and stats.loops == 1


def test_replay_loops_and_filters_topics(log: Path) -> None:
    reader = open_log(log)
    apts = [m.data for m in reader.messages(["*/apt"])]
    sent: list[bytes] = []
    clock = FakeClock()
    opts = ReplayOptions(rate=0.0, loop=True, topics=["*/apt"])
    stats = replay(reader, lambda k, d: sent.append(d), opts, clock=clock, sleep=clock.sleep,
                   max_loops=3)  # fmt: skip
    assert sent == apts * 3 and stats.loops == 3 and clock.sleeps == []
    nothing = ReplayOptions(loop=True, topics=["*/nothing"])
    assert replay(reader, lambda k, d: None, nothing, clock=clock, sleep=clock.sleep).sent == 0


def _collect(sub: Subscription, n: int, timeout: float) -> list[tuple[str, bytes]]:
    got: list[tuple[str, bytes]] = []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        item = sub.recv(timeout=0.2)
        if item is not None:
            got.append(item)
    return got


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()


def test_replay_over_zenoh_delivers_the_recorded_bytes_in_order(log: Path) -> None:
    recorded = list(open_log(log).messages())
    with Bus(BusConfig.hub(), "test-sub") as bus:
        endpoint = bus.locators()[0]
        sub = bus.subscribe("swarm/copy/**", capacity=1 << 16, fifo=True)
        proc = subprocess.Popen(
            [*SWARM, "replay", str(log), "--connect", endpoint, "--rate", "0", "--run", "copy"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        try:
            got = _collect(sub, len(recorded), timeout=30)
            assert proc.wait(timeout=20) == 0
        finally:
            _stop(proc)
    expected = [(m.key.replace("swarm/orig/", "swarm/copy/"), m.data) for m in recorded]
    assert len(got) == len(expected)
    assert got == expected


@pytest.mark.xdist_group("timed")
def test_replay_as_hub_prints_its_endpoint_and_keeps_the_timing(log: Path) -> None:
    recorded = list(open_log(log).messages(["*/truth"]))
    span = (recorded[-1].log_time_ns - recorded[0].log_time_ns) * 1e-9
    rate = span / 0.6  # the 1 s synthetic run, replayed in about 0.6 s of wall time
    proc = subprocess.Popen(
        [*SWARM, "replay", str(log), "--topics", "*/truth", "--rate", str(rate), "--wait", "20"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        endpoint = proc.stdout.readline().strip()
        assert endpoint.startswith("tcp/127.0.0.1:"), proc.stderr.read() if proc.poll() else ""
        with Bus(BusConfig.member([endpoint]), "test-sub") as bus:
            sub = bus.subscribe("swarm/orig/**", capacity=1 << 16, fifo=True)
            got, stamps = [], []
            deadline = time.monotonic() + 30
            while len(got) < len(recorded) and time.monotonic() < deadline:
                item = sub.recv(timeout=0.2)
                if item is not None:
                    got.append(item)
                    stamps.append(time.monotonic())
        assert proc.wait(timeout=20) == 0
    finally:
        _stop(proc)
    assert got == [(m.key, m.data) for m in recorded]
    assert stamps[-1] - stamps[0] >= 0.8 * span / rate  # not sent all at once


@pytest.mark.parametrize(
    "args",
    [
        ["/nonexistent.mcap"],
        ["LOG", "--rate", "-2"],
        ["LOG", "--run", "Not/Valid"],
        ["LOG", "--connect", "tcp/127.0.0.1:1", "--listen", "tcp/127.0.0.1:0"],
    ],
)
def test_replay_bad_input_is_one_line_and_exit_2(log: Path, args: list[str]) -> None:
    args = [str(log) if a == "LOG" else a for a in args]
    r = subprocess.run([*SWARM, "replay", *args], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_the_summary_says_put_and_names_the_limit_of_rate_zero() -> None:
    from tools.log_commands import replay_summary
    from tools.replay import ReplayStats

    stats = ReplayStats(sent=7, loops=1, keys=3, wall_s=0.5)
    assert replay_summary(stats, 1.0) == "put 7 messages on 3 keys in 0.50 s (1 pass)"
    assert "may not get them all" in replay_summary(stats, 0.0)
