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
_HASWELL_2_4_6: dict[str, tuple[str, str, str]] = {
    # recorded on AMD EPYC (2 vCPUs, the project's python class), 2026-12-18
    "paper-dynamic-12": (
        "5c59f1f71cc67203559e28f6d6c1a3ba0d531e62f98825eef87aa1ec41d0f98a",
        "958add268ada91c4516a9fd7e0df247628efeb11f2974d864550a9ad1fbdacea",
        "7620fe5cc7cc5fb7e71705e8903e5136fc7ca1be18d127e2ec624df4b099f613",
    ),
    "paper-static-10": (
        "232b6cf15e36692c5341127fce7b724ac27defd21bdb99bc0a2f47123c183164",
        "1b861f47b41878c36c5f52a7a18c2eccec3b2d68a9c9d82adfc43db9bc432ded",
        "c9a99b9538d24d5de2a9dd836df245a0f276fea493699a4b438e7793f857da37",
    ),
    "paper-dynamic-12-faulted": (
        "bdb980f8de7e352a0d02a33951a3e7bc5dc87d02403afdc7d8ab1187486e4c9f",
        "a940716fbb68771d67223427403b28eb46ad81d60b4b336d5f21ba4137120c5a",
        "cf9f3cc716759d2f25a3d0e51c6d1bcc5a13e1f0c50437138805695bec6cfcca",
    ),
}
PINNED: dict[tuple[str, str, str], dict[str, tuple[str, str, str]]] = {
    ("Haswell", "AVX2", "2.4.6"): _HASWELL_2_4_6,
    # an AMD EPYC whose numpy reports AVX-512 (2026-12-24): numpy's wider loops left every
    # digest as it was
    ("Haswell", "AVX512F", "2.4.6"): _HASWELL_2_4_6,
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
