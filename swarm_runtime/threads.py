"""One BLAS thread per process: the runtime's processes are single-threaded by design.

numpy's OpenBLAS starts a thread pool per process and splits any product above a size threshold
across it (the planner's 540 x 45 constraint products are above it). With a swarm of processes
on two cores those pools only contend: two one-process simulations side by side planned at 6.9
ms a step instead of 0.87 (paper-static-10, this project's machines), and every agent process of
a launch keeps a pool of its own spinning. The process mains, the CLI and the benchmarks call
`single_threaded_blas()` first; the launcher passes the same limit to every child's environment.
"""

from __future__ import annotations

import os

from threadpoolctl import threadpool_limits

LIMITS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def child_environment(env: dict[str, str]) -> dict[str, str]:
    """env with one BLAS thread for a child process (a limit the caller set itself is kept)."""
    return {**LIMITS, **env}


def single_threaded_blas() -> None:
    """Limit this process's BLAS to one thread, now and for the processes it starts."""
    for name, value in LIMITS.items():
        os.environ.setdefault(name, value)
    threadpool_limits(limits=1, user_api="blas")
