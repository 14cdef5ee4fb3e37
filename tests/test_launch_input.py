"""The launch's own bad input: exit code 2, one line on stderr naming the
option or field, no traceback, and nothing started; a full disk under the log is named and
makes the verdict say the log is incomplete."""

from __future__ import annotations

import errno
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarm_runtime.config.scenario import to_toml
from swarm_runtime.keys import Keys
from swarm_runtime.launch_plan import LaunchPlan
from swarm_runtime.launcher import Launcher, LaunchOutcome
from swarm_runtime.messages import Event
from swarm_runtime.recorder import DiskFull, Recording, record
from tools.analyze import RunAnalyzer
from tools.launch import ENTRIES, EXIT_FAULT, summary_json
from tube_service.layout import explicit_scenario

SWARM = [sys.executable, "-m", "tools.cli", "launch", "corridor-swap-2"]


@pytest.fixture(scope="module")
def busy_port() -> Iterator[int]:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield sock.getsockname()[1]


# (arguments, what the one line must name); "{busy}" is a port something listens on.
CASES = {
    "listen-busy": (["--listen", "tcp/127.0.0.1:{busy}"], "--listen"),
    "listen-unparsable": (["--listen", "nonsense"], "--listen"),
    "listen-bad-port": (["--listen", "tcp/127.0.0.1:99999"], "--listen"),
    "out-unwritable": (["--out", "{file}/run.mcap"], "--out"),
    "timeout-nan": (["--timeout", "nan"], "--timeout"),
    "duration-nan": (["--set", "run.duration=nan"], "run.duration"),
    "stop-after-nan": (["--stop-after", "nan"], "run.duration"),
    "K-huge": (["--set", "planner.K=10000"], "K"),
    "h-huge": (["--set", "planner.h=1e300"], "h"),
    "spacing-nan": (["--set", "swarm.spacing=nan"], "swarm.spacing"),
    "run-id-pattern": (["--run", "../x"], "[a-z0-9][a-z0-9_-]{0,39}"),
    "external-agent-unknown": (["--external-agent", "99"], "--external-agent 99"),
}


def _launch(cwd: Path, args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*SWARM, *args], cwd=cwd, capture_output=True, text=True, timeout=60
    )  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_launch_input_is_one_line_and_exit_2(tmp_path: Path, busy_port: int, case: str) -> None:
    args, names = CASES[case]
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    args = [a.format(busy=busy_port, file=a_file) for a in args]
    out = _launch(tmp_path, args)
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert names in lines[0], lines[0]
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_a_second_launch_never_touches_the_folder_of_an_existing_run(tmp_path: Path) -> None:
    folder = tmp_path / "runs" / "taken"
    folder.mkdir(parents=True)
    (folder / "scenario.toml").write_text("# the live run's\n")
    out = _launch(tmp_path, ["--run", "taken"])
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "--run taken" in lines[0], out.stderr
    assert (folder / "scenario.toml").read_text() == "# the live run's\n"
    assert sorted(p.name for p in folder.iterdir()) == ["scenario.toml"]


# -- disk full -----------------------------------------------------------------------------------


class _FullWriter:
    def write(self, *args: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    def maybe_flush(self) -> bool:
        raise OSError(errno.ENOSPC, "No space left on device")

    def add_metadata(self, *args: object) -> None:
        pass

    def close(self) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")


class _Sub:
    def __init__(self, items: list[tuple[str, bytes]]) -> None:
        self.items = items

    def drain(self) -> list[tuple[str, bytes]]:
        out, self.items = self.items, []
        return out


class _Node:
    def check_launcher(self) -> None:
        pass


def test_the_recorder_names_a_full_disk() -> None:
    """ENOSPC while writing (injected): DiskFull, which the recorder's main turns into one
    line, a "disk_full" event and exit code 3, instead of dying of an OSError."""
    keys = Keys("full")
    from swarm_runtime.messages import ClockTick, encode

    tick = ClockTick(stamp_ns=0, seq=1, session=5, tick=0, t_ns=0, phase="tube")
    recording = Recording(_FullWriter(), keys)  # type: ignore[arg-type]
    with pytest.raises(DiskFull):
        record(_Node(), _Sub([(keys.clock(), encode(tick))]), recording)  # type: ignore[arg-type]
    with pytest.raises(DiskFull):  # also when only the flush meets the full disk
        record(_Node(), _Sub([]), recording)  # type: ignore[arg-type]


def test_the_launcher_says_disk_full_and_the_verdict_the_log_is_incomplete(
    tmp_path: Path,
) -> None:
    from swarm_runtime.config.scenario import resolve

    s = explicit_scenario(resolve("corridor-swap-2"))
    path = tmp_path / "scenario.toml"
    path.write_text(to_toml(s))
    launcher = Launcher(LaunchPlan(run_id="full", scenario_path=path, agents=2, entries=ENTRIES))
    event = Event(stamp_ns=0, seq=1, session=3, source="recorder", kind="disk_full",
                  detail={"path": "runs/full.mcap"})  # fmt: skip
    launcher._on_event(event)
    out = launcher._reported(LaunchOutcome(reason="finished"))
    assert out.log_problem == "disk full"
    analyzer = RunAnalyzer(s, Keys("full"))
    summary = summary_json(analyzer.finish(), out, tmp_path / "x.mcap", analyzer)
    assert summary["log_complete"] is False and summary["log_problem"] == "disk full"
    assert EXIT_FAULT == 3
