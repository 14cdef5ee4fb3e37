"""The runtime benchmark's TLS figure (tools/bench/runtime.py): a difference of transports, not
of the machine's speed from one run to the next."""

from __future__ import annotations

import pytest

from tools.bench.runtime import median_overhead, speed_corrected_overhead, tls_overhead


def _run(solve_ms: float, p50_ms: float) -> dict:
    return {"solve_mean_ms": solve_ms, "state_to_cmd": {"p50_ms": p50_ms, "p99_ms": 3 * p50_ms}}


def _pairs(tls_extra_ms: float) -> list[dict]:
    """Pairs whose state-to-command is three times the run's solve time (the machine's speed),
    plus `tls_extra_ms` for TLS; the TLS runs of two pairs happened to be on a slow machine."""
    speeds = [(9.0, 5.5), (5.3, 7.5), (9.1, 6.4), (8.0, 8.2)]  # (TLS run, TCP run) solve ms
    out = []
    for tls_solve, tcp_solve in speeds:
        tls, tcp = _run(tls_solve, 3 * tls_solve + tls_extra_ms), _run(tcp_solve, 3 * tcp_solve)
        out.append({"tls": tls, "tcp": tcp, "overhead_ms": tls_overhead(tls, tcp)})
    return out


@pytest.mark.parametrize("extra", [0.0, 2.0])
def test_the_tls_figure_holds_the_machines_speed_fixed(extra: float) -> None:
    pairs = _pairs(extra)
    corrected = speed_corrected_overhead(pairs)
    assert corrected is not None
    assert corrected["p50_ms"] == pytest.approx(extra, abs=1e-6)
    assert corrected["p50_ms_residual_sd"] == pytest.approx(0.0, abs=1e-6)
    # The plain median of the pair differences counts the slow machine as TLS's.
    raw = median_overhead(pairs)
    assert raw is not None and raw["p50_ms"] > extra + 3.0


def test_too_few_runs_give_no_speed_corrected_figure() -> None:
    assert speed_corrected_overhead(_pairs(1.0)[:1]) is None
    assert speed_corrected_overhead([]) is None
