"""The safety channel (swarm_runtime.safety_figures): per-tick minimum distance and clearance in
a recorded log, agreeing with `swarm analyze`, and the Foxglove layout's plots that show them."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from swarm_runtime.config.scenario import resolve
from swarm_runtime.messages import AgentState, SafetyFigures, TubeState
from swarm_runtime.safety_figures import EffectiveTube, SafetyMonitor
from tools.bench.analyze import write_synthetic_log
from tools.logs import open_log
from tube_service.layout import build_layout
from tube_service.runner import tube_state_msg

LAYOUT = Path(__file__).parent.parent / "docs" / "foxglove" / "tube-swarm-layout.json"
TOL = 1e-12


def _figures(path: Path) -> list[SafetyFigures]:
    reader = open_log(path)
    return [
        msgspec.json.decode(m.data, type=SafetyFigures)
        for m in reader.messages([f"{reader.key_prefix}/safety"])
    ]


def test_a_recorded_logs_safety_channel_agrees_with_swarm_analyze(tmp_path: Path) -> None:
    """One figure per tick of true states, whose minima are analyze's d_min and clearance."""
    log = write_synthetic_log(tmp_path / "run.mcap", agents=6, duration_s=3.0, drop_apt=0.2)
    figures = _figures(log.path)
    assert [f.stamp_ns for f in figures] == [k * 200_000_000 for k in range(log.steps + 1)]
    assert [f.seq for f in figures] == list(range(1, log.steps + 2))
    assert all(f.agents == 6 and f.d_min_pair is not None for f in figures)
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "analyze", str(log.path), "--json"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode in (0, 1), r.stderr  # the synthetic flight's verdict is not tested
    analysed = json.loads(r.stdout)
    assert min(f.d_min_m for f in figures) == pytest.approx(analysed["d_min_m"], abs=TOL)
    clearances = [f.clearance_min_m for f in figures if f.clearance_min_m is not None]
    assert len(clearances) == len(figures)  # the tube state comes with the first tick
    assert min(clearances) == pytest.approx(analysed["min_boundary_clearance_m"], abs=TOL)


def test_a_tick_is_measured_against_the_tube_in_force_and_closed_by_a_later_state() -> None:
    monitor = SafetyMonitor(theta_z=2.0)
    tube = TubeState(stamp_ns=0, seq=1, version=0, centreline=[(0.0, 0.0), (10.0, 0.0)],
                     radii=[1.0, 1.0], z_min=0.5, z_max=1.5, r_safe=0.4)  # fmt: skip

    def state(t: int, i: int, p: tuple[float, float, float]) -> AgentState:
        return AgentState(stamp_ns=t, seq=t + 1, agent_id=i, p=p, vel=(0.0, 0.0, 0.0))

    assert monitor.feed("truth", state(0, 0, (1.0, 0.0, 1.0))) == []  # no tube yet at t = 0
    assert monitor.feed("tube_state", tube) == []
    assert monitor.feed("truth", state(0, 1, (1.0, 0.0, 1.6))) == []  # the tick still open
    assert monitor.feed("state", state(1, 0, (9.0, 0.0, 1.0))) == []  # measured: not the truth
    (first,) = monitor.feed("truth", state(1, 0, (2.0, 0.7, 1.0)))
    # vertical 0.6 m at theta_z 2: 0.3; agent 1 is 0.1 m above the band
    assert first.d_min_m == pytest.approx(0.3) and first.d_min_pair == (0, 1)
    assert first.clearance_agent == 1 and first.clearance_min_m == pytest.approx(-0.1)
    (last,) = monitor.close()
    assert last.agents == 1 and last.d_min_m is None and last.seq == 2
    assert last.clearance_min_m == pytest.approx(0.8 - 0.7)  # effective radius 1 - 0.2


@pytest.mark.parametrize("name", ["paper-static-10", "paper-dynamic-12", "hw-static-4"])
def test_the_effective_tube_clears_exactly_as_the_tube_service_does(name: str) -> None:
    """One definition of clearance: the base layer's region is the tube service's, to the bit."""
    tube = build_layout(resolve(name)).tube
    bent = tube.with_centreline(tube.centreline + np.outer(np.sin(tube.cum_length), [0.0, 0.2]), 1)
    rng = np.random.default_rng(0)
    for t in (tube, bent):
        region = EffectiveTube(tube_state_msg(t, [], 0, 1))
        lo, hi = t.centreline.min(axis=0) - 1.5, t.centreline.max(axis=0) + 1.5
        for p in rng.uniform(lo, hi, size=(200, 2)):
            assert region.clearance(p) == t.clearance(p)


def test_the_layouts_plots_name_fields_of_recorded_topics(tmp_path: Path) -> None:
    """Every Plot path of the shipped layout is `<topic>.<field>[index]` of a channel a log has,
    the field one its schema declares; the safety figures are among them."""
    config = json.loads(LAYOUT.read_text())["configById"]
    plotted = [p for k, v in config.items() if k.startswith("Plot!") for p in v["paths"]]
    paths = [p["value"] for p in plotted]
    assert {"/safety.d_min_m", "/safety.clearance_min_m"} <= set(paths)
    # Foxglove orders a plot by "receiveTime" (the log time: run time under the sim clock) or
    # "headerStamp" (a header.stamp field, which these messages do not have)
    assert {p["timestampMethod"] for p in plotted} == {"receiveTime"}
    log = write_synthetic_log(tmp_path / "any.mcap", agents=4, duration_s=0.4, run_id="plots")
    info = open_log(log.path).info()
    schemas = {c.key.removeprefix(f"swarm/{log.run_id}"): c.schema for c in info.channels}
    for path in paths:
        m = re.fullmatch(r"(/[a-z0-9_/]+)\.([a-z_]+)(\[\d+\])?", path)
        assert m is not None, path
        topic, field = m.group(1), m.group(2)
        assert topic in schemas, path
        declared = _schema_fields(log.path, topic)
        assert field in declared, (path, sorted(declared))


def _schema_fields(path: Path, topic: str) -> set[str]:
    """The properties the JSON schema embedded with a topic's channel declares."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    (channel,) = [c for c in summary.channels.values() if c.topic == topic]
    schema = json.loads(summary.schemas[channel.schema_id].data)
    body = schema["$defs"][schema["$ref"].rsplit("/", 1)[-1]] if "$ref" in schema else schema
    return set(body["properties"])
