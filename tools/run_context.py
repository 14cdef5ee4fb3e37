"""What a log's metadata says about its run: the explicit scenario, the run's keys, its clock and
time axis (`run_context`). Every log tool that interprets a run's messages starts here; the
module imports no more than that needs (`swarm analyze` reads it without the scene code)."""

from __future__ import annotations

import sys
from dataclasses import dataclass

from swarm_runtime.config.scenario import Scenario, ScenarioError, from_tree
from swarm_runtime.keys import Keys
from tools.logs import LogError, LogReader

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 only
    import tomli as tomllib


@dataclass(frozen=True)
class RunContext:
    """What a log's metadata says about its run: the explicit scenario and the run's keys."""

    scenario: Scenario
    keys: Keys
    clock: str  # "sim" or "wall"
    # A sim-clock log's time axis: log_time = anchor + run time. None: log_time is receive time
    # (the wall clock, and logs of format 1).
    anchor_ns: int | None = None


def run_context(reader: LogReader) -> RunContext:
    """The scenario (metadata "scenario"/"toml") and run id ("run"/"run_id") of a log; LogError
    with one line if either is missing or unusable."""
    meta = reader.info().metadata
    toml = meta.get("scenario", {}).get("toml")
    run_id = meta.get("run", {}).get("run_id")
    if not toml:
        raise LogError(f"{reader.path}: no scenario in the log's metadata")
    if not run_id:
        raise LogError(f"{reader.path}: no run id in the log's metadata")
    label = f"{reader.path} (scenario metadata)"
    try:
        scenario = from_tree(label, tomllib.loads(toml))
        keys = Keys(run_id)
    except tomllib.TOMLDecodeError as exc:
        raise LogError(f"{label}: not valid TOML: {exc}") from exc
    except (ScenarioError, ValueError) as exc:
        raise LogError(f"{reader.path}: unusable run metadata: {exc}") from exc
    run = meta.get("run", {})
    anchor = run.get("time_anchor_ns")
    if anchor is not None and not anchor.isdigit():
        raise LogError(f"{reader.path}: unusable run metadata: time_anchor_ns {anchor!r}")
    return RunContext(scenario, keys, run.get("clock", "sim"), int(anchor) if anchor else None)
