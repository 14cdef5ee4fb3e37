"""`swarm plot`: every figure is written and non-trivial, the time series are right, the GIF has
one frame per period; bad input is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tools.bench.analyze import write_synthetic_log
from tools.logs import open_log
from tools.plot import PlotError, Series, clearances, plot_log, separation
from tools.scene_replay import run_context
from tube_service.runner import tube_from_msg

DURATION_S = 4.0


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("plot") / "run.mcap"
    write_synthetic_log(path, agents=3, duration_s=DURATION_S, run_id="plot-t")
    return path


def test_every_figure_is_written_and_non_trivial(log: Path, tmp_path: Path) -> None:
    out = tmp_path / "figs"
    files = plot_log(open_log(log), out)
    names = {f.name for f in files}
    assert names == {"snapshots.png", "min_distance.png", "clearance.png", "solve_hist.png",
                     "flight.gif"}  # fmt: skip
    for f in files:
        assert f.parent == out and f.stat().st_size > 10_000, f
        with Image.open(f) as im:
            w, h = im.size
            assert w >= 400 and h >= 150
            colours = im.convert("RGB").resize((100, 100)).getcolors(10_000)
            assert colours is not None and len(colours) > 20, f"{f.name} looks blank"
    with Image.open(out / "flight.gif") as gif:
        assert gif.n_frames == round(DURATION_S / 0.2) + 1  # one per 0.2 s, the final one too
        assert gif.info["duration"] == 200  # ms: real time at the recorded speed


def test_without_animation_there_is_no_gif(log: Path, tmp_path: Path) -> None:
    files = plot_log(open_log(log), tmp_path, animation=False)
    assert "flight.gif" not in {f.name for f in files} and not (tmp_path / "flight.gif").exists()


def test_time_series_match_the_recorded_states(log: Path) -> None:
    from tools.scene_replay import frames

    reader = open_log(log)
    ctx = run_context(reader)
    series = Series()
    for _ in frames(reader, ctx, on_message=series.add):
        pass
    t, d = separation(series, ctx.scenario.planner.theta_z)
    steps = round(DURATION_S / 0.2) + 1
    assert len(t) == steps and np.all(np.diff(t) > 0)
    first = series.truth[0]
    manual = min(np.linalg.norm((first[i] - first[j]) / [1, 1, 2.0]) for i in first for j in first
                 if i < j)  # fmt: skip
    assert d[0] == pytest.approx(manual)
    clear = clearances(series)
    assert set(clear) == {0, 1, 2}
    # Straight tube of radius 1 (effective 0.8) along y = 0: lateral clearance 0.8 - |y|, and
    # the altitude band's sides, as the metrics' min tube clearance counts them.
    tube = tube_from_msg(series.tubes[0])
    p = np.array([series.truth[t_ns][0][:3] for t_ns in sorted(series.truth)])
    band = np.minimum(p[:, 2] - tube.z_min, tube.z_max - p[:, 2])
    assert clear[0][1] == pytest.approx(np.minimum(0.8 - np.abs(p[:, 1]), band), abs=1e-6)


def test_a_log_without_agent_states_has_nothing_to_plot(tmp_path: Path) -> None:
    from swarm_runtime.config.scenario import resolve, to_toml
    from swarm_runtime.recording import LogWriter

    meta = {"scenario": {"name": "x", "toml": to_toml(resolve("corridor-swap-2"))},
            "run": {"run_id": "empty-run", "clock": "sim"}}  # fmt: skip
    path = tmp_path / "nostate.mcap"
    with LogWriter(path, meta) as w:
        w.write("swarm/empty-run/clock", "ClockTick", {}, b"{}", 1, 1)
    with pytest.raises(PlotError, match="no agent states"):
        plot_log(open_log(path), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_truncated_log_is_plotted_up_to_its_end(log: Path, tmp_path: Path) -> None:
    """Every figure of a cut log is written (each marked as truncated), up to where it ends."""
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    reader = open_log(cut)
    assert reader.truncated
    files = plot_log(reader, tmp_path / "figs", animation=False)
    assert {f.name for f in files} == {"snapshots.png", "min_distance.png", "clearance.png",
                                       "solve_hist.png"}  # fmt: skip
