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
            "da646118ae936de92e5c916933953300ea6cf2be8428efa7b994664308b7de39",
            "4fb2e05985f6425d69a9d34a758af0485fd19952f044a4c2f05dfb03e8ad0540",
            "37f4c3bc0a0873e71fe498cd286d0787ac13152a9084a9efb26513fa225e8c98",
        ),
        "paper-static-10": (
            "85bc3f5e196f9da96459c80e925f1335468bb7a9986a986340d4a1297c8b47b9",
            "1b861f47b41878c36c5f52a7a18c2eccec3b2d68a9c9d82adfc43db9bc432ded",
            "c9a99b9538d24d5de2a9dd836df245a0f276fea493699a4b438e7793f857da37",
        ),
        "paper-dynamic-12-faulted": (
            "21338d421d4c5b38ac6636cdb3dfec20e26f93435e16149815444508783a4517",
            "6fe0e9dc0741eb7817d02ad979ce1efe26b9ba69f222569f540c4cdc21ae4ad5",
            "9e4f0693466173644d7589ce208f311b4fc08db376c832d9b34aed6684c5f58d",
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
