"""The flight digest (`python -m tools.bench digest`) is a function of the flight alone: two runs
in one process give the same digests. Its values are not pinned: they differ across CPU vendors
(docs/ARCHITECTURE.md, Determinism)."""

from __future__ import annotations

from tools.bench.digest import digest


def test_two_runs_in_one_process_have_one_digest() -> None:
    sets = ("run.duration=1.6",)
    first, second = digest("corridor-swap-2", sets), digest("corridor-swap-2", sets)
    first.pop("wall_s"), second.pop("wall_s")
    assert first == second and first["apts"] > 0
