"""The flights to the bit: the digests `python -m tools.bench digest` prints, pinned.

A change meant to keep the trajectories (a refactor) keeps every digest; a change of behaviour
updates them here, in its own commit, with its reason. OpenBLAS picks its kernels by CPU and
their last bits differ (docs/ARCHITECTURE.md, Determinism), and numpy dispatches its own loops
to AVX-512 where the CPU has it, so the digests are pinned per OpenBLAS kernel architecture,
numpy's widest vector extension and numpy version; on a machine whose kernels have none
recorded the test says how to record them and is skipped.
"""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from tools.bench.digest import RUNS, digest

# (OpenBLAS architecture, numpy's widest vector extension, numpy version) -> run ->
# (apt, truth, figures) sha256
PINNED: dict[tuple[str, str, str], dict[str, tuple[str, str, str]]] = {
    ("Haswell", "AVX2", "2.4.6"): {
        # recorded on AMD EPYC (2 vCPUs, the project's python class), 2026-12-18
        "paper-dynamic-12": (
            "0e35ec4adfeda225e2133dfb9aa88683789c185e3a27abb5581b46b6e4af7030",
            "a88c275bf3ce1e0004801d5f4d0f3ccedecc676cb389fcaaa52e6d7b68d5d334",
            "a5db766ebffaf48de99f8cff81118faf73b51da1f532efbb90087b46d59847bf",
        ),
        "paper-static-10": (
            "b82201fbe8f084fc822a70338580e95c5de465ad912fb16d5e4131df35e91516",
            "5d4682b25aba6f7520dd953c4d62bcf0db4508de5b5be7c05e9a6173c7f98773",
            "acdd803f1ad9908e03f47cd7803d02fda8d9126787aff54069c5fa7e840949e8",
        ),
        "paper-dynamic-12-faulted": (
            "8884d4060c57d4b05c6f75352e246a6a579f4024a1b1bf7716f7c65473bdcc19",
            "ad158461bc29a90962ff4c2e00666d3dfd438c4a67c11af0b63431c226e4d011",
            "6c78c0926cb5ff4380c2a89402d7ef0ec710a858dc7710db725ff258adb6fee7",
        ),
    },
}


def _kernels() -> tuple[str, str, str]:
    from numpy._core._multiarray_umath import __cpu_features__ as features

    blas = [i for i in threadpool_info() if i.get("internal_api") == "openblas"]
    widest = next((f for f in ("AVX512F", "AVX2", "AVX") if features.get(f)), "none")
    return (str(blas[0].get("architecture")) if blas else "none", widest, np.__version__)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "scenario", "sets"), RUNS, ids=[r[0] for r in RUNS])
def test_the_flights_are_the_pinned_ones_to_the_bit(name: str, scenario: str, sets) -> None:
    kernels = _kernels()
    pinned = PINNED.get(kernels)
    if pinned is None:
        pytest.skip(
            f"no digest recorded for OpenBLAS {kernels[0]}, numpy {kernels[1]}: "
            "record `python -m tools.bench digest` here"
        )
    d = digest(scenario, sets)
    assert (d["apt_sha256"], d["truth_sha256"], d["figures_sha256"]) == pinned[name], name


def test_two_runs_in_one_process_have_one_digest() -> None:
    """The digest is a function of the flight alone: two runs in one process give the same."""
    sets = ("run.duration=1.6",)
    first, second = digest("corridor-swap-2", sets), digest("corridor-swap-2", sets)
    first.pop("wall_s"), second.pop("wall_s")
    assert first == second and first["apts"] > 0
