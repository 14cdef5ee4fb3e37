"""The live view: `swarm replay --foxglove` serves a log's channels over the Foxglove WebSocket
protocol; a client subscribes to the scene and the safety figures and decodes a SceneUpdate and
a SafetyFigures (loopback only)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgspec
from mcap.reader import make_reader

from swarm_runtime.messages import SafetyFigures
from tests.foxglove_client import FoxgloveClient
from tools.bench.analyze import write_synthetic_log


def _replay(log: Path, *extra: str) -> subprocess.Popen[str]:
    """`swarm replay LOG --foxglove 0` on a port of its choosing, as a child this test ends."""
    argv = [sys.executable, "-m", "tools.cli", "replay", str(log), "--foxglove", "0", *extra,
            "--wait", "20"]  # fmt: skip
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _connect(proc: subprocess.Popen[str]) -> FoxgloveClient:
    """A Foxglove client on the URL the replay prints first."""
    assert proc.stdout is not None
    url = proc.stdout.readline().strip()
    assert url.startswith("ws://127.0.0.1:"), proc.stderr.read() if proc.stderr else url
    return FoxgloveClient(int(url.rsplit(":", 1)[1]))


def _end(proc: subprocess.Popen[str]) -> None:
    """End the replay this test started, by its own process id."""
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


def test_replay_serves_the_logs_channels_to_a_foxglove_client(tmp_path: Path) -> None:
    log = write_synthetic_log(tmp_path / "live.mcap", agents=3, duration_s=1.0, run_id="live-t")
    with log.path.open("rb") as f:
        summary = make_reader(f).get_summary()
    recorded = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    proc = _replay(log.path, "--loop")
    try:
        client = _connect(proc)
        channels = {c["topic"]: c for c in client.next_json("advertise")["channels"]}
        # the same channels and schemas as the log: topics without the run id
        assert set(channels) == set(recorded)
        for topic, ch in channels.items():
            assert ch["schemaName"] == recorded[topic].name and ch["encoding"] == "json"
            assert json.loads(ch["schema"]) == json.loads(recorded[topic].data), topic
        scene_channel = channels["/scene"]["id"]
        client.send_json(
            {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": scene_channel}]}
        )
        _, payload = client.next_message(7)
        scene = json.loads(payload)
        ids = {e["id"] for e in scene["entities"]}
        assert {"tube", "agent/0", "agent/2", "hull/1"} <= ids
        label = next(e for e in scene["entities"] if e["id"] == "agent/1")["texts"][0]
        assert label["text"] == "1"
        # the layout's plots: the safety figures of a tick, typed as the log holds them
        safety = channels["/safety"]
        assert safety["schemaName"] == "SafetyFigures"
        client.send_json(
            {"op": "subscribe", "subscriptions": [{"id": 8, "channelId": safety["id"]}]}
        )
        _, payload = client.next_message(8)
        figures = msgspec.json.decode(payload, type=SafetyFigures)
        assert figures.agents == 3 and figures.d_min_m is not None
        assert figures.clearance_min_m is not None
        client.close()
    finally:
        _end(proc)


def test_replay_makes_the_safety_figures_of_a_log_recorded_without_them(tmp_path: Path) -> None:
    """A log from before the recorder wrote /safety: served live, it has the channel anyway,
    with the figures the recorder would have written (the same log recorded with them)."""
    from tools.logs import open_log

    old = write_synthetic_log(tmp_path / "old.mcap", agents=3, duration_s=1.0, safety=False)
    new = write_synthetic_log(tmp_path / "new.mcap", agents=3, duration_s=1.0)
    assert all(c.schema != "SafetyFigures" for c in open_log(old.path).info().channels)
    reader = open_log(new.path)
    recorded = [m.data for m in reader.messages([f"{reader.key_prefix}/safety"])]
    proc = _replay(old.path)
    try:
        client = _connect(proc)
        channels = {c["topic"]: c for c in client.next_json("advertise")["channels"]}
        assert channels["/safety"]["schemaName"] == "SafetyFigures"
        client.send_json(
            {
                "op": "subscribe",
                "subscriptions": [{"id": 9, "channelId": channels["/safety"]["id"]}],
            }
        )
        served = [client.next_message(9)[1] for _ in recorded]
        assert served == recorded
        client.close()
    finally:
        _end(proc)
