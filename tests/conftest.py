"""Suite-wide setup: the test process plans on one BLAS thread, as every process of the runtime
does (swarm_runtime.threads), and the tiers of `make check` and `make test`."""

from __future__ import annotations

from swarm_runtime.threads import single_threaded_blas

single_threaded_blas()
