"""Every runtime process plans on one BLAS thread (swarm_runtime.threads)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from swarm_runtime.threads import LIMITS, child_environment


def test_children_get_one_blas_thread_whatever_the_caller_set() -> None:
    env = child_environment({"PATH": "/bin", "OMP_NUM_THREADS": "4", "OPENBLAS_NUM_THREADS": "2"})
    assert env == {**LIMITS, "PATH": "/bin"}


def test_a_process_limits_the_blas_it_has_already_loaded() -> None:
    """numpy loaded first (as any script would), the caller's environment asking for two
    threads: the limit still applies, and to children."""
    code = (
        "import json, os, numpy\n"
        "from threadpoolctl import threadpool_info\n"
        "from swarm_runtime.threads import single_threaded_blas\n"
        "single_threaded_blas()\n"
        "blas = [p['num_threads'] for p in threadpool_info() if p['user_api'] == 'blas']\n"
        "print(json.dumps({'blas': blas, 'env': os.environ.get('OPENBLAS_NUM_THREADS')}))\n"
    )
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}  # what a caller's shell may say
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["blas"] and set(got["blas"]) == {1}
    assert got["env"] == "1"
