"""MCAP recording: writer core (swarm_runtime.recording) and reader (tools.logs).

Covers the round trip (bytes, order, channels, schemas, sequences, metadata), the refusals of
open_log (missing, empty, random, other profile or format version), truncation at every kind of
offset (hypothesis), damage inside a finished log, and a recorder process killed with SIGKILL.
"""

from __future__ import annotations

import fnmatch
import io
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer
from rich.console import Console

import swarm_runtime
from swarm_runtime.bus import Shutdown
from swarm_runtime.keys import Keys
from swarm_runtime.messages import Event, decode, encode
from swarm_runtime.recorder import DRAIN_MAX_S, Recording, record
from swarm_runtime.recording import FORMAT_METADATA_NAME, FORMAT_VERSION, PROFILE, LogWriter
from tools.log_commands import info_overview, info_table
from tools.logs import LogError, LogMessage, open_log

STATE_SCHEMA = {"type": "object", "properties": {"seq": {"type": "integer"}}}
APT_SCHEMA = {"type": "object", "properties": {"points": {"type": "array"}}}
REPO = Path(__file__).resolve().parents[1]


def _payload(i: int) -> bytes:
    """Deterministic, varied message bytes so that any loss or mix-up shows."""
    rng = random.Random(i)
    body = {"seq": i, "p": [rng.uniform(-5, 5) for _ in range(3)], "pad": "x" * rng.randrange(60)}
    return json.dumps(body).encode()


def _key(i: int) -> tuple[str, str, dict]:
    """Message i goes to one of 3 state keys or 2 apt keys."""
    if i % 5 < 3:
        return f"swarm/t/agent/{i % 5}/state", "tube_swarm.State", STATE_SCHEMA
    return f"swarm/t/agent/{i % 5}/apt", "tube_swarm.Apt", APT_SCHEMA


def _write_log(path: Path, n: int, chunk_size: int = 2048, **meta: dict[str, str]) -> list[tuple]:
    """Write n messages at strictly increasing log times; return what was written."""
    written = []
    metadata = meta or {"scenario": {"name": "static10", "agents": "10"}, "run": {"seed": "7"}}
    with LogWriter(path, metadata, chunk_size=chunk_size, max_chunk_age_s=None) as w:
        for i in range(n):
            key, name, schema = _key(i)
            t = 1_000_000_000 + i * 10_000_000
            w.write(key, name, schema, _payload(i), t, t - 1000)
            written.append((key, name, _payload(i), t, t - 1000))
    return written


def _as_tuples(msgs: list[LogMessage]) -> list[tuple]:
    return [(m.key, m.schema_name, m.data, m.log_time_ns, m.publish_time_ns) for m in msgs]


# -- round trip -------------------------------------------------------------------------------


def test_round_trip_bytes_order_channels_and_metadata(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    written = _write_log(path, 500)
    log = open_log(path)
    assert not log.truncated
    msgs = list(log.messages())
    assert _as_tuples(msgs) == written
    for key in {w[0] for w in written}:  # the sequence counts per key: 1, 2, 3, ...
        seqs = [m.sequence for m in msgs if m.key == key]
        assert seqs == list(range(1, len(seqs) + 1))
    info = log.info()
    assert info.message_count == 500 and not info.truncated and info.profile == PROFILE
    assert info.start_ns == written[0][3] and info.end_ns == written[-1][3]
    assert info.duration_s == pytest.approx(499 * 0.01)
    assert {c.key: c.count for c in info.channels} == {
        f"swarm/t/agent/{k}/{'state' if k < 3 else 'apt'}": 100 for k in range(5)
    }
    assert all(c.rate_hz == pytest.approx(100 / info.duration_s) for c in info.channels)
    assert info.metadata["run"] == {"seed": "7"}
    assert info.metadata["scenario"]["name"] == "static10"
    fmt = info.metadata[FORMAT_METADATA_NAME]
    assert fmt["software_version"] == swarm_runtime.__version__
    assert fmt["format_version"] == FORMAT_VERSION


def test_one_channel_per_key_one_schema_per_name_encodings(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_log(path, 50)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    names = sorted(s.name for s in summary.schemas.values())
    assert names == ["tube_swarm.Apt", "tube_swarm.State"]
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    schema = json.loads(summary.schemas[1].data)
    # every schema declares its dialect (a validator that is not told guesses, and wrongly)
    assert schema.pop("$schema") == "https://json-schema.org/draft/2020-12/schema"
    assert schema in (STATE_SCHEMA, APT_SCHEMA)
    assert len(summary.channels) == 5
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert {c.topic for c in summary.channels.values()} == {_key(i)[0] for i in range(5)}
    assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
    assert len(summary.chunk_indexes) >= 3  # small chunk size: several chunks


def test_messages_come_in_log_time_order_and_topics_are_globs(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    times = [i * 1000 for i in range(300)]
    random.Random(3).shuffle(times)  # the recorder may receive out of order
    with LogWriter(path, {}, chunk_size=1024) as w:
        for i, t in enumerate(times):
            w.write(f"swarm/t/agent/{i % 3}/state", "S", STATE_SCHEMA, _payload(i), t, t)
    log = open_log(path)
    got = [m.log_time_ns for m in log.messages()]
    assert got == sorted(times)
    only1 = list(log.messages(["swarm/*/agent/1/*"]))
    assert len(only1) == 100 and {m.key for m in only1} == {"swarm/t/agent/1/state"}
    assert [m.log_time_ns for m in only1] == sorted(m.log_time_ns for m in only1)
    assert len(list(log.messages(["*/0/*", "*/2/state"]))) == 200
    assert list(log.messages(["nothing/*"])) == []


def test_topic_filter_skips_chunks_and_keeps_order(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path, {}, chunk_size=1024) as w:  # phases: chunks hold one key or the other
        for i in range(600):
            key = "swarm/t/obstacle/0" if (i // 100) % 2 else "swarm/t/agent/0/state"
            w.write(key, "S", STATE_SCHEMA, _payload(i), i, i)
    log = open_log(path)
    everything = list(log.messages())
    for pattern in ("*/obstacle/*", "*/agent/*", "swarm/t/*"):
        got = list(log.messages([pattern]))
        assert got == [m for m in everything if fnmatch.fnmatchcase(m.key, pattern)]
        assert got  # the patterns do match something


def test_truncated_log_with_overlapping_chunks_is_still_in_log_time_order(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    times = [i * 1000 for i in range(400)]
    random.Random(5).shuffle(times)
    with LogWriter(path, {}, chunk_size=1024) as w:
        for i, t in enumerate(times):
            w.write("swarm/t/agent/0/state", "S", STATE_SCHEMA, _payload(i), t, t)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    log = open_log(cut)
    got = [m.log_time_ns for m in log.messages()]
    assert log.truncated and 0 < len(got) < 400
    assert got == sorted(got) and set(got) <= set(times)


def test_writer_close_is_idempotent_and_refuses_misuse(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    w = LogWriter(path, {})
    w.write("a", "S", STATE_SCHEMA, b"{}", 1, 1)
    with pytest.raises(ValueError, match="schema"):
        w.write("a", "Other", STATE_SCHEMA, b"{}", 2, 2)  # one key, one message type
    with pytest.raises(ValueError, match="another definition"):
        w.write("b", "S", APT_SCHEMA, b"{}", 2, 2)
    with pytest.raises(ValueError, match=">= 0"):
        w.write("a", "S", STATE_SCHEMA, b"{}", -1, 0)
    with pytest.raises(ValueError, match="reserved"):
        w.add_metadata(FORMAT_METADATA_NAME, {"format_version": "9"})
    with pytest.raises(TypeError):
        w.add_metadata("bad", {"seed": 7})  # type: ignore[dict-item]
    w.add_metadata("late", {"outcome": "goal"})
    w.close()
    w.close()
    with pytest.raises(ValueError, match="closed"):
        w.write("a", "S", STATE_SCHEMA, b"{}", 3, 3)
    assert w.messages_written == 1 == w.messages_flushed
    info = open_log(path).info()
    assert info.message_count == 1 and info.metadata["late"] == {"outcome": "goal"}
    with pytest.raises(FileExistsError):
        LogWriter(path, {})  # never clobber an earlier log


def test_context_manager_finishes_the_log_on_an_exception(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError), LogWriter(path, {}) as w:
        w.write("a", "S", STATE_SCHEMA, b"{}", 5, 5)
        raise RuntimeError("boom")
    log = open_log(path)
    assert not log.truncated and [m.data for m in log.messages()] == [b"{}"]


def test_chunk_age_limit_hands_quiet_messages_to_the_os(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path, {}, max_chunk_age_s=0.05) as w:
        w.write("a", "S", STATE_SCHEMA, b"{}", 1, 1)
        assert w.messages_flushed == 0 and not w.maybe_flush()
        time.sleep(0.06)
        assert w.maybe_flush() and w.messages_flushed == 1
        size = path.stat().st_size  # already on disk, before close
        assert size > 0
        cut = path.read_bytes()
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(cut)
    log = open_log(copy)
    assert log.truncated and [m.data for m in log.messages()] == [b"{}"]


def test_info_table_renders_keys_counts_and_truncation(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_log(path, 50)
    console = Console(record=True, width=140, file=io.StringIO())
    console.print(info_overview(open_log(path).info()), info_table(open_log(path).info()))
    text = console.export_text()
    assert "swarm/t/agent/3/apt" in text and "tube_swarm.Apt" in text and "complete" in text
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 100])
    console.print(info_overview(open_log(cut).info()))
    assert "TRUNCATED" in console.export_text()


# -- refusals ---------------------------------------------------------------------------------


def test_missing_empty_and_directory_are_log_errors(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such"):
        open_log(tmp_path / "nope.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        open_log(tmp_path / "empty.mcap")
    with pytest.raises(LogError, match="not a regular file"):
        open_log(tmp_path)


@settings(max_examples=100, deadline=None)
@given(st.binary(min_size=1, max_size=3000), st.booleans())
def test_random_bytes_are_log_errors(blob: bytes, with_magic: bool) -> None:
    if with_magic:  # get past the magic check so the record parsing is exercised
        blob = b"\x89MCAP0\r\n" + blob
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "junk.mcap"
        path.write_bytes(blob)
        with pytest.raises(LogError):
            open_log(path)


def _raw_log(path: Path, profile: str, fmt: dict[str, str] | None) -> None:
    """A valid MCAP that is not (quite) a tube-swarm log of this version."""
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile=profile, library="test")
        if fmt is not None:
            w.add_metadata(FORMAT_METADATA_NAME, fmt)
        sid = w.register_schema("S", "jsonschema", b"{}")
        cid = w.register_channel("a", "json", sid)
        w.add_message(cid, 1, b"{}", 1, 1)
        w.finish()


def test_other_version_profile_or_writer_is_refused(tmp_path: Path) -> None:
    newer = tmp_path / "newer.mcap"
    _raw_log(newer, PROFILE, {"format_version": "9", "software_version": "9.0.0"})
    with pytest.raises(LogError, match=r"format version '9'.*9\.0\.0"):
        open_log(newer)
    ros = tmp_path / "ros.mcap"
    _raw_log(ros, "ros2", {"format_version": FORMAT_VERSION})
    with pytest.raises(LogError, match="profile 'ros2'"):
        open_log(ros)
    other = tmp_path / "other.mcap"
    _raw_log(other, PROFILE, None)
    with pytest.raises(LogError, match="not written by tube-swarm"):
        open_log(other)
    same = tmp_path / "same.mcap"  # the control: the same file with our version is read
    _raw_log(same, PROFILE, {"format_version": FORMAT_VERSION})
    assert [m.data for m in open_log(same).messages()] == [b"{}"]


def test_damage_inside_a_finished_log_is_a_log_error(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_log(path, 300)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[2]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length - 5] ^= 0xFF  # inside compressed data
    path.write_bytes(bytes(data))
    log = open_log(path)
    assert not log.truncated  # the summary is intact ...
    with pytest.raises(LogError, match="damaged"):
        list(log.messages())  # ... but the chunk fails its CRC or decompression


# -- truncation -------------------------------------------------------------------------------


class GoodLog(tuple):
    """(bytes, written, chunk ends) with a short repr: hypothesis prints its arguments."""

    def __repr__(self) -> str:
        return f"GoodLog({len(self[0])} bytes, {len(self[1])} messages)"


@pytest.fixture(scope="module")
def good_log(tmp_path_factory: pytest.TempPathFactory) -> GoodLog:
    """A finished log, what was written to it, and (chunk end offset, messages so far) pairs."""
    path = tmp_path_factory.mktemp("good") / "run.mcap"
    written = _write_log(path, 400)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    ends, total = [], 0
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        # the number of messages in this chunk, from its message indexes
        with path.open("rb") as f:
            total += sum(
                1
                for _ in make_reader(f).iter_messages(
                    starting_at=ci.message_start_time, ending_at=ci.message_end_time
                )
            )
        ends.append((ci.chunk_start_offset + ci.chunk_length, total))
    assert total == 400 and len(ends) > 20
    return GoodLog((path.read_bytes(), written, ends))


def _expected_count(ends: list[tuple[int, int]], cut: int) -> int:
    """Messages in the chunks that lie wholly before `cut`."""
    return max([n for end, n in ends if end <= cut], default=0)


def _data_start(data: bytes) -> int:
    """Offset just past the header and the format record: before it nothing can be checked."""
    pos = 8
    for _ in range(2):
        pos += 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
    return pos


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.data())
def test_a_log_cut_anywhere_reads_back_its_complete_chunks(good_log, data) -> None:
    blob, written, ends = good_log
    # half the examples near the interesting places: chunk ends, the header, the summary
    cut = data.draw(
        st.one_of(
            st.integers(0, len(blob)),
            st.sampled_from([e for e, _ in ends]).flatmap(lambda e: st.integers(e - 2, e + 2)),
            st.integers(len(blob) - 200, len(blob)),
        )
    )
    cut = min(max(cut, 0), len(blob))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cut.mcap"
        path.write_bytes(blob[:cut])
        if cut < _data_start(blob):
            with pytest.raises(LogError):
                open_log(path)
            return
        log = open_log(path)
        assert log.truncated == (cut < len(blob))
        got = _as_tuples(list(log.messages()))
        n = _expected_count(ends, cut) if log.truncated else len(written)
        assert got == written[:n]
        info = log.info()
        assert info.message_count == n and info.truncated == log.truncated
        assert FORMAT_METADATA_NAME in info.metadata


def test_a_log_cut_after_its_data_section_keeps_every_message(good_log, tmp_path: Path) -> None:
    blob, written, ends = good_log
    path = tmp_path / "cut.mcap"
    path.write_bytes(blob[: ends[-1][0] + 200])  # past the last chunk, inside the summary
    log = open_log(path)
    assert log.truncated and log.note
    assert _as_tuples(list(log.messages())) == written
    assert log.info().metadata["run"] == {"seed": "7"}


# -- a recorder killed with SIGKILL -----------------------------------------------------------

CHILD = r"""
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[2])
from tests.test_recording import _key, _payload
from swarm_runtime.recording import LogWriter

w = LogWriter(Path(sys.argv[1]), {"run": {"seed": "1"}}, chunk_size=4096, max_chunk_age_s=None)
reported = 0
i = 0
while True:
    key, name, schema = _key(i)
    t = 1_000_000_000 + i * 10_000_000
    w.write(key, name, schema, _payload(i), t, t - 1000)
    i += 1
    if w.messages_flushed != reported:  # a chunk reached the OS: say how many messages it holds
        reported = w.messages_flushed
        print(reported, flush=True)
"""


def test_a_recorder_killed_with_sigkill_leaves_a_readable_log(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), str(REPO)],
        stdout=subprocess.PIPE,
        text=True,
    )
    reported = 0
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 30
        while reported < 3000 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            reported = int(line)
        # kill mid-run: by now the child has written further, into a chunk still in memory
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    assert reported >= 3000, "the child did not get far enough"
    log = open_log(path)
    assert log.truncated
    msgs = list(log.messages())
    assert len(msgs) >= reported  # every message of every chunk it said was written
    expected = []
    for i in range(len(msgs)):
        key, name, _ = _key(i)
        t = 1_000_000_000 + i * 10_000_000
        expected.append((key, name, _payload(i), t, t - 1000))
    assert _as_tuples(msgs) == expected  # in order, bytes identical, nothing invented
    info = log.info()
    assert info.message_count == len(msgs) and info.truncated
    assert info.metadata["run"] == {"seed": "1"}
    assert info.software_version == swarm_runtime.__version__


# -- a recorder stopped while the last messages are still on their way -------------------------


class _LateBus:
    """A subscriber whose samples come in on a schedule (s after the first drain); the stop
    (SIGTERM, as `Shutdown`) comes at `stop_at`, before the last samples have arrived."""

    def __init__(self, schedule: list[tuple[float, str, bytes]], stop_at: float) -> None:
        self.schedule, self.stop_at, self.t0 = list(schedule), stop_at, None
        self.stopped = False

    def drain(self) -> list[tuple[str, bytes]]:
        now = time.monotonic()
        self.t0 = now if self.t0 is None else self.t0
        if not self.stopped and now - self.t0 >= self.stop_at:
            self.stopped = True
            raise Shutdown(128 + signal.SIGTERM)
        due = [(k, d) for t, k, d in self.schedule if now - self.t0 >= t]
        self.schedule = [s for s in self.schedule if now - self.t0 < s[0]]
        return due


def test_a_stopped_recorder_keeps_what_is_still_arriving(tmp_path: Path) -> None:
    """The launcher stops the recorder last, once every other process has ended; their last
    messages can still be in the router then (a world's last two `arrived` events were
    missing from a log on a busy machine). Stopped, the recorder records until the bus is quiet."""
    keys = Keys("late")
    events = [
        encode(
            Event(stamp_ns=i + 1, seq=i + 1, source="world", kind="arrived", detail={"agent": i})
        )
        for i in range(4)
    ]
    schedule = [(0.0, keys.event(), events[0]), (0.05, keys.event(), events[1]),
                (0.15, keys.event(), events[2]), (0.3, keys.event(), events[3])]  # fmt: skip
    bus = _LateBus(schedule, stop_at=0.1)
    path = tmp_path / "late.mcap"
    recording = Recording(LogWriter(path, {"run": {"seed": "1"}}), keys)
    node = type("_Node", (), {"check_launcher": lambda self: None})()
    with pytest.raises(Shutdown):
        record(node, bus, recording)  # type: ignore[arg-type]
    seqs = [decode(Event, m.data).seq for m in open_log(path).messages([keys.event()])]
    assert seqs == [1, 2, 3, 4]
    # and it does not wait for ever: a bus that goes on talking is cut off after DRAIN_MAX_S
    chatty = [(0.01 * i, keys.event(), events[0]) for i in range(1000)]
    start = time.monotonic()
    with pytest.raises(Shutdown):
        record(node, _LateBus(chatty, 0.0), Recording(LogWriter(tmp_path / "c.mcap", {}), keys))  # type: ignore[arg-type]
    assert time.monotonic() - start < DRAIN_MAX_S + 1.0
