"""Helpers for tests that launch real processes: start `swarm launch`, find its process ids in
launch.json, and make sure none of them is left running (killed by pid if one is)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tools.bench.runtime import pinned_cli

SWARM = [sys.executable, "-m", "tools.cli"]


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


def launch_info(cwd: Path, run: str, timeout: float = 30.0) -> dict[str, Any]:
    path = cwd / "runs" / run / "launch.json"
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline:
            raise AssertionError(f"{path} never appeared")
        time.sleep(0.05)
    time.sleep(0.05)
    return json.loads(path.read_text())


def children_gone(info: dict[str, Any], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    left = [p for p in info["pids"].values() if alive(p)]
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = [p for p in info["pids"].values() if alive(p)]
    for pid in left:  # never leave them behind, even when the assertion fails
        os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left running: {left}"


def start(
    cwd: Path, *args: str, env: dict[str, str] | None = None, cpus: set[int] | None = None
) -> subprocess.Popen[str]:
    swarm = SWARM if cpus is None else pinned_cli(cpus)
    return subprocess.Popen(
        [*swarm, "launch", *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, env=env,
    )  # fmt: skip


@contextmanager
def busy_processes(n: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    """`n` processes that spin on a core each at normal priority; on leaving they are gone."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
            p.wait()


def finish(proc: subprocess.Popen[str], timeout: float = 120.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()  # by its own pid; its children watch it and follow
            proc.communicate()
    return proc.returncode, out, err


@dataclass
class Launch:
    """A running `swarm launch --json` and its launch.json."""

    proc: subprocess.Popen[str]
    info: dict[str, Any] = field(default_factory=dict)

    def finish(self, timeout: float = 120.0) -> tuple[int, dict[str, Any]]:
        """Wait for the launch to end: (exit code, its JSON summary)."""
        code, out, err = finish(self.proc, timeout)
        assert out.strip(), f"no summary; stderr: {err[-2000:]}"
        return code, json.loads(out.strip().splitlines()[-1])


@contextmanager
def launched(
    cwd: Path,
    run: str,
    *args: str,
    env: dict[str, str] | None = None,
    cpus: set[int] | None = None,
) -> Iterator[Launch]:
    """`swarm launch ARGS --run RUN --json` in cwd (in env, default this process's; pinned to
    `cpus` if given); on leaving, it and every process it started are gone (killed by pid if
    need be, and the test fails if any was left running)."""
    launch = Launch(start(cwd, *args, "--run", run, "--json", env=env, cpus=cpus))
    try:
        launch.info = launch_info(cwd, run)
        yield launch
    finally:
        if launch.proc.poll() is None:
            launch.proc.kill()
            launch.proc.communicate()
        if launch.info:
            children_gone(launch.info)


@contextmanager
def hand_started_agent(cwd: Path, *args: str) -> Iterator[subprocess.Popen[bytes]]:
    """`swarm agent ARGS` started by hand; on leaving it is gone (killed by pid if need be)."""
    agent = subprocess.Popen([*SWARM, "agent", *args], cwd=cwd)
    try:
        yield agent
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
