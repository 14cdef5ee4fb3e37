"""One BLAS thread per process: the runtime's processes are single-threaded by design.

numpy's OpenBLAS starts a thread pool per process and splits any product above a size threshold
across it (the planner's 540 x 45 constraint products are above it). With a swarm of processes
on two cores those pools only contend (two one-process simulations side by side plan several
times slower), and a product split over two threads sums in another order than on one, so its
last bits differ and closed-loop planning grows the difference. One thread everywhere is what
makes `simulate()`, `swarm simulate` and `swarm launch --clock sim` agree to the bit.

The limit is forced, whatever the caller's environment says: the process mains, the CLI and the
benchmarks call `single_threaded_blas()` first, the launcher puts `LIMITS` into every child's
environment, and `one_blas_thread()` scopes it around in-process planning (`SwarmSimulation`)
without changing the caller's setting for the rest of its program.
"""

from __future__ import annotations

import os
import sys
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported where a loaded BLAS is limited: `swarm --help` loads none
    from threadpoolctl import ThreadpoolController

LIMITS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
# The modules that bring this project's BLAS libraries (each its own OpenBLAS).
BLAS_MODULES = ("numpy", "scipy")


def child_environment(env: dict[str, str]) -> dict[str, str]:
    """env with one BLAS thread for a child process (a caller's own thread count is overridden)."""
    return {**env, **LIMITS}


def single_threaded_blas() -> None:
    """Limit this process's BLAS to one thread, now and for the processes it starts: a BLAS
    loaded later reads LIMITS from the environment as it loads, one already loaded (numpy or
    scipy imported) is limited through threadpoolctl."""
    os.environ.update(LIMITS)
    if any(name in sys.modules for name in BLAS_MODULES):
        from threadpoolctl import ThreadpoolController

        ThreadpoolController().limit(limits=1, user_api="blas")


def one_blas_thread(libraries: ThreadpoolController | None = None) -> AbstractContextManager:
    """One BLAS thread inside a `with` block, the caller's thread count restored after it.

    `libraries` is a scan of the BLAS libraries loaded (numpy and scipy each bring their own);
    a scan costs about 0.5 ms, so a caller entering the block every step keeps one, made once
    its imports are done. Without it the block scans afresh."""
    from threadpoolctl import ThreadpoolController

    return (libraries or ThreadpoolController()).limit(limits=1, user_api="blas")
