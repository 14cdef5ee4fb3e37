"""`swarm info` and `swarm analyze` on real and synthetic logs; bad input for every log command.

The end-to-end check: `swarm analyze --json` of a launch's log gives exactly the launch's own
summary for every metric that is not a wall-time figure of the launch itself.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from swarm_runtime.keys import Keys
from swarm_runtime.recording import FORMAT_METADATA_NAME, PROFILE, LogWriter
from tools.analyze import LinkTracker, analyze_log
from tools.bench.analyze import write_synthetic_log
from tools.logs import open_log

SWARM = [sys.executable, "-m", "tools.entry"]  # the `swarm` command
WALL_FIELDS = {"ended", "died", "wall_s", "startup_s", "realtime_factor", "log"}
# What the launcher alone knows: the log's completeness, refused messages, processes that came
# back, the transport it set up.
WALL_FIELDS |= {"log_complete", "log_problem", "rejected", "rejoined", "transport"}


def _swarm(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SWARM, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def launched(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One real launch of corridor-swap-2 (every process, Zenoh, the recorder), with --json."""
    folder = tmp_path_factory.mktemp("launch")
    log = folder / "run.mcap"
    r = subprocess.run(
        [*SWARM, "launch", "corridor-swap-2", "--json", "--out", str(log)],
        capture_output=True, text=True, timeout=120, cwd=folder,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    return log, json.loads(r.stdout.strip().splitlines()[-1])


def test_analyze_of_a_launch_log_equals_the_launch_summary(launched: tuple[Path, dict]) -> None:
    log, summary = launched
    r = _swarm("analyze", str(log), "--json")
    assert r.returncode == 0, r.stderr
    analysed = json.loads(r.stdout)
    compared = {k: v for k, v in summary.items() if k not in WALL_FIELDS}
    assert len(compared) >= 20
    assert {k: analysed[k] for k in compared} == compared
    links = analysed["links"]
    assert links["clock"] == "sim" and links["offset_ns"] is None
    assert set(links["apt_loss"]) == {"0", "1"}
    assert all(v["missing"] == 0 for v in links["apt_loss"].values())
    kinds = links["per_kind"]
    assert {"apt", "truth", "hull", "diag", "clock"} <= set(kinds)
    # a sim-clock log's time is run time: no receive times, so no latency figures
    assert links["latency"].startswith("none") and all(k["p50_ms"] is None for k in kinds.values())


def test_info_json_lists_channels_metadata_and_the_scene(launched: tuple[Path, dict]) -> None:
    log, summary = launched
    r = _swarm("info", str(log), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["truncated"] is False and info["format_version"] == "2"
    assert info["message_count"] == sum(c["count"] for c in info["channels"])
    run_id = info["metadata"]["run"]["run_id"]
    # The log's axis is run time (sim clock): its duration is the flight's, not the wall's.
    assert abs(info["duration_s"] - summary["t_end_s"]) <= 0.2
    assert info["start_ns"] == int(info["metadata"]["run"]["time_anchor_ns"])
    # Topics carry no run id (a saved Foxglove layout fits every run); the reader's keys do.
    with log.open("rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert "/scene" in topics and "/agent/0/state" in topics
    assert not any(run_id in t for t in topics)
    assert info["metadata"]["scenario"]["name"] == "corridor-swap-2"
    by_key = {c["key"]: c for c in info["channels"]}
    scene = by_key[f"swarm/{run_id}/scene"]
    assert scene["schema"] == "foxglove.SceneUpdate"
    assert scene["count"] >= summary["t_end_s"] / 0.2  # at least 5 Hz of run time
    # One APT per step: each solved step's, and the first step's announcement (no solve).
    assert by_key[f"swarm/{run_id}/agent/0/apt"]["count"] == summary["solves"] // 2 + 1
    table = _swarm("info", str(log))
    assert table.returncode == 0 and "complete" in table.stdout and "scenario" in table.stdout


def test_recorded_scene_equals_a_rebuild_from_the_launch_log(launched: tuple[Path, dict]) -> None:
    from tools.scene_replay import recorded_scenes, run_context, scenes

    reader = open_log(launched[0])
    ctx = run_context(reader)
    recorded = [
        (m.publish_time_ns, m.log_time_ns, m.data) for m in recorded_scenes(reader, ctx.keys)
    ]
    assert recorded and recorded == list(scenes(reader, ctx))


def test_the_launch_logs_safety_channel_agrees_with_its_summary(
    launched: tuple[Path, dict],
) -> None:
    """The recorder's per-tick figures (topic /safety): their minima are the run's d_min and min
    boundary clearance, as the launch and `swarm analyze` report them."""
    import msgspec

    from swarm_runtime.messages import SafetyFigures

    log, summary = launched
    reader = open_log(log)
    figures = [
        msgspec.json.decode(m.data, type=SafetyFigures)
        for m in reader.messages([f"{reader.key_prefix}/safety"])
    ]
    assert len(figures) >= summary["t_end_s"] / 0.2  # one per tick of true states
    d_min = min(f.d_min_m for f in figures if f.d_min_m is not None)
    clearance = min(f.clearance_min_m for f in figures if f.clearance_min_m is not None)
    assert d_min == pytest.approx(summary["d_min_m"], abs=1e-12)
    assert clearance == pytest.approx(summary["min_boundary_clearance_m"], abs=1e-12)


def test_a_truncated_log_still_reads_and_says_so(
    launched: tuple[Path, dict], tmp_path: Path
) -> None:
    data = launched[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = _swarm("info", str(cut), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["truncated"] is True and info["note"] and info["message_count"] > 0
    assert "truncated" in _swarm("info", str(cut)).stdout.lower()
    a = _swarm("analyze", str(cut), "--json")
    assert a.returncode == 4, a.stderr  # the run went on after the log's end: incomplete
    analysed = json.loads(a.stdout)
    assert analysed["truncated"] is True and analysed["verdict"] == "incomplete"


def _raw_mcap(path: Path, fmt_version: str) -> None:
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile=PROFILE, library="test")
        w.add_metadata(FORMAT_METADATA_NAME, {"format_version": fmt_version})
        w.finish()


def _bad_logs(tmp: Path) -> dict[str, Path]:
    good = tmp / "good.mcap"
    write_synthetic_log(good, agents=1, duration_s=0.4, run_id="bad-t")
    files = {
        "missing": tmp / "missing.mcap",
        "empty": tmp / "empty.mcap",
        "header": tmp / "header.mcap",
        "not-mcap": tmp / "text.mcap",
        "version": tmp / "v99.mcap",
        "no-scenario": tmp / "nometa.mcap",
    }
    files["empty"].write_bytes(b"")
    files["header"].write_bytes(good.read_bytes()[:5])
    files["not-mcap"].write_text("this is not a log\n" * 20)
    _raw_mcap(files["version"], "99")
    with LogWriter(files["no-scenario"], {"run": {"run_id": "x"}}) as w:
        w.write("swarm/x/clock", "ClockTick", {}, b"{}", 1, 1)
    return files


@pytest.fixture(scope="module")
def bad_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return _bad_logs(tmp_path_factory.mktemp("bad"))


def _invoke(*args: str) -> tuple[int, str]:
    """Run a command in this process (fast): exit code and stderr."""
    from typer.testing import CliRunner

    from tools.cli import app

    r = CliRunner().invoke(app, list(args))
    return r.exit_code, r.stderr


@pytest.mark.parametrize("what", ["missing", "empty", "header", "not-mcap", "version"])
@pytest.mark.parametrize("command", ["info", "analyze", "plot", "replay"])
def test_bad_logs_give_one_line_and_exit_2(
    bad_logs: dict[str, Path], what: str, command: str, tmp_path: Path
) -> None:
    extra = ["--out", str(tmp_path / "figs")] if command == "plot" else []
    code, err = _invoke(command, str(bad_logs[what]), *extra)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err and str(bad_logs[what].name) in lines[0]


@pytest.mark.parametrize("command", ["analyze", "plot"])
def test_a_log_without_run_metadata_is_bad_input(
    bad_logs: dict[str, Path], command: str, tmp_path: Path
) -> None:
    extra = ["--out", str(tmp_path / "figs")] if command == "plot" else []
    code, err = _invoke(command, str(bad_logs["no-scenario"]), *extra)
    assert code == 2 and "no scenario" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("command", ["info", "analyze"])
def test_a_log_path_with_brackets_is_named_as_written(tmp_path: Path, command: str) -> None:
    """Rich markup would eat `[[agents]]` in the message: it is escaped."""
    path = tmp_path / "[[agents]].mcap"
    code, err = _invoke(command, str(path))
    assert code == 2 and f"{path}: no such log file" in err, err


def test_bad_input_from_the_real_entry_point_has_no_traceback(bad_logs: dict[str, Path]) -> None:
    r = _swarm("info", str(bad_logs["version"]))
    assert r.returncode == 2 and "format version" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_loss_is_counted_per_sender_from_the_seq_range(tmp_path: Path) -> None:
    log = write_synthetic_log(tmp_path / "lossy.mcap", agents=3, duration_s=4.0, drop_apt=0.2,
                              seed=3, run_id="lossy")  # fmt: skip
    result = analyze_log(open_log(log.path))
    steps = log.steps + 1
    for agent, loss in result.apt_loss.items():
        dropped = log.dropped_apts.get(agent, [])
        inner = [s for s in dropped if 1 < s < steps]  # a gap at either end is not seen
        assert loss["missing"] == len(inner)
        assert loss["recorded"] == steps - len(dropped)
    assert sum(len(v) for v in log.dropped_apts.values()) > 0
    assert result.kinds["apt"]["missing"] == sum(v["missing"] for v in result.apt_loss.values())
    assert result.kinds["truth"]["missing"] == 0


def test_wall_clock_latency_is_reported_above_the_smallest_offset(tmp_path: Path) -> None:
    log = write_synthetic_log(tmp_path / "wall.mcap", agents=2, duration_s=2.0, clock="wall",
                              run_id="wall-t")  # fmt: skip
    result = analyze_log(open_log(log.path))
    assert result.clock == "wall"
    delays = np.asarray(log.delays_ns, dtype=float)
    assert result.offset_ns == 1_700_000_000_000_000_000 + int(delays.min())
    above = (delays - delays.min()) * 1e-6
    links = {s.key: s for s in result.links}
    everything = [links[k] for k in links if not k.endswith("/scene")]
    assert max(s.latency_max_ms for s in everything) == pytest.approx(above.max(), abs=1e-6)
    truth = links["swarm/wall-t/agent/0/truth"]
    assert 0 <= truth.latency_p50_ms <= truth.latency_p99_ms <= truth.latency_max_ms <= 3.0


def test_link_tracker_counts_duplicates_and_ignores_foreign_keys() -> None:
    keys = Keys("dup")
    t = LinkTracker(keys, "sim")
    for seq in (1, 2, 2, 5):
        t.add(keys.apt(0), json.dumps({"seq": seq, "stamp_ns": seq}).encode(), seq)
    t.add("swarm/dup/scene", b"{}", 9)
    t.add(keys.apt(1), b"not json", 9)
    _, _, links, kinds = t.result()
    (link,) = links
    assert (link.count, link.seq_first, link.seq_last, link.missing, link.duplicates) == (
        4, 1, 5, 2, 1)  # fmt: skip
    assert kinds["apt"]["missing"] == 2


def test_each_sender_numbers_its_own_messages() -> None:
    """Events of several sources on one key (older logs) and a restarted sender (a new session,
    seq from 1 again) are no duplicates; a gap in one sender's numbers is still a loss."""
    keys = Keys("src")
    t = LinkTracker(keys, "sim")
    for source in ("world", "agent-0", "agent-1"):
        for seq in (1, 2, 3):
            t.add(keys.event(), json.dumps({"seq": seq, "source": source}).encode(), seq)
    for session, seqs in ((11, (1, 2, 3)), (12, (1, 3))):
        for seq in seqs:
            t.add(keys.apt(0), json.dumps({"seq": seq, "session": session}).encode(), seq)
    _, _, links, _ = t.result()
    by_key = {s.key: s for s in links}
    event, apt = by_key[keys.event()], by_key[keys.apt(0)]
    assert (event.count, event.senders, event.duplicates, event.missing) == (9, 3, 0, 0)
    assert (apt.count, apt.senders, apt.duplicates, apt.missing, apt.expected) == (5, 2, 0, 1, 6)


def test_a_cut_log_is_incomplete_with_its_own_exit_code(tmp_path: Path) -> None:
    """A log that ends before its run did is no failed mission: verdict "incomplete", exit 4,
    the metrics up to where it ends."""
    log = write_synthetic_log(tmp_path / "whole.mcap", agents=2, duration_s=3.0, run_id="cut-t")
    data = log.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    whole = analyze_log(open_log(log.path))
    assert whole.verdict == "success" and not whole.incomplete
    result = analyze_log(open_log(cut))
    assert result.truncated and result.verdict == "incomplete"
    assert 0 < result.metrics.t_end_s < whole.metrics.t_end_s
    code, err = _invoke("analyze", str(cut))
    assert code == 4, err


def test_info_reads_at_80_columns_with_chunk_figures(tmp_path: Path) -> None:
    from rich.console import Console

    from tools.log_commands import info_json, info_overview, info_table

    log = write_synthetic_log(tmp_path / "info.mcap", agents=2, duration_s=1.0, run_id="info-t")
    info = open_log(log.path).info()
    console = Console(width=80, record=True)
    console.print(info_overview(info))
    console.print(info_table(info))
    text = console.export_text()
    assert max(len(line) for line in text.splitlines()) <= 80
    assert "channels under swarm/info-t/" in text and "│ agent/1/truth " in text
    assert "zstd" in text and "UTC" in text and "duration" in text
    figures = info_json(info)["chunks"]
    assert figures["count"] >= 1 and figures["compression"] == "zstd"
    assert 0 < figures["compressed_bytes"] < figures["uncompressed_bytes"]
    assert info_json(info)["file_bytes"] == log.path.stat().st_size


def test_the_log_tools_import_neither_the_planner_nor_scipy() -> None:
    """`swarm --help` and `swarm analyze` stay fast (BENCHMARKS.md): what they import."""
    heavy = ["scipy", "agents", "tools.simulate", "tube_service.core", "matplotlib", "zenoh"]
    code = (
        "import json, sys, tools.cli, tools.analyze, tools.scene_replay, tools.report\n"
        f"print(json.dumps([m for m in {heavy!r} if m in sys.modules]))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and json.loads(r.stdout) == [], r.stderr
    help_only = "import sys, tools.cli\nprint('numpy' in sys.modules, 'mcap' in sys.modules)\n"
    r = subprocess.run(
        [sys.executable, "-c", help_only], capture_output=True, text=True, timeout=60
    )
    assert r.stdout.split() == ["False", "False"], r.stderr


def test_analyze_by_hand_loads_no_typer(tmp_path: Path) -> None:
    """`swarm analyze LOG` (tools.entry) analyses without importing typer or the other
    commands: a tenth of its 1 s budget (BENCHMARKS.md)."""
    log = write_synthetic_log(tmp_path / "run.mcap", agents=2, duration_s=0.4).path
    code = (
        "import sys\nfrom tools.analyze_command import direct\n"
        f"code = direct(['analyze', {str(log)!r}, '--json'])\n"
        "print(code, 'typer' in sys.modules, 'tools.cli' in sys.modules, file=sys.stderr)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stderr.split()[-3:] == ["0", "False", "False"], r.stderr
    assert json.loads(r.stdout)["verdict"] == "success"


def test_the_shipped_foxglove_layout_names_topics_every_run_has(tmp_path: Path) -> None:
    """docs/foxglove/tube-swarm-layout.json opens any run: it names topics, not run ids."""
    import re

    layout = Path(__file__).parent.parent / "docs" / "foxglove" / "tube-swarm-layout.json"
    text = layout.read_text()
    config = json.loads(text)
    named = {t for t in config["configById"]["3D!scene"]["topics"]}
    named |= {m.group(1) for m in re.finditer(r'"(/[a-z_]+(?:/[0-9a-z_]+)*)(?:\.|")', text)}
    log = write_synthetic_log(tmp_path / "any.mcap", agents=4, duration_s=0.4, run_id="layout-t")
    with log.path.open("rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {"/scene", "/agent/0/diag", "/agent/3/truth", "/event"} <= named
    assert named <= topics, named - topics


def test_analyze_parsed_by_hand_is_analyze_parsed_by_typer(tmp_path: Path) -> None:
    """`swarm analyze LOG [--json]` skips typer (tools.analyze_command.direct); `--` sends
    the same command through typer: the same output and exit code. Other shapes go to typer."""
    from tools.analyze_command import direct

    for argv in (["analyze"], ["analyze", "--help"], ["analyze", "a", "b"], ["analyze", "-x"],
                 ["analyze", "--", "a"], ["info", "a"], []):  # fmt: skip
        assert direct(argv) is None, argv
    log = write_synthetic_log(tmp_path / "run.mcap", agents=3, duration_s=1.0).path
    for flags in ([], ["--json"]):
        by_hand = _swarm("analyze", str(log), *flags)
        by_typer = _swarm("analyze", *flags, "--", str(log))
        assert by_hand.returncode == by_typer.returncode and by_hand.returncode in (0, 1)
        assert by_hand.stdout == by_typer.stdout and by_hand.stdout
    missing = [_swarm("analyze", str(tmp_path / "none.mcap")), _swarm("analyze", "--", "none")]
    assert [r.returncode for r in missing] == [2, 2] and "no such log file" in missing[0].stderr


@pytest.mark.parametrize(("raised", "code"), [(KeyboardInterrupt, 130), (BrokenPipeError, 1)])
def test_analyze_parsed_by_hand_ends_as_typer_would(
    monkeypatch: pytest.MonkeyPatch, raised: type[BaseException], code: int
) -> None:
    """Interrupted (Ctrl-C) or its reader gone (`| head`): typer's exit codes, no traceback."""
    import tools.analyze_command as command

    def interrupted(log: str, as_json: bool = False) -> int:
        raise raised

    monkeypatch.setattr(command, "run", interrupted)
    assert command.direct(["analyze", "run.mcap"]) == code
