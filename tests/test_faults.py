"""The fault model: reproducible draws, loss and delay statistics, patterns, partitions, config."""

from __future__ import annotations

import itertools
import json
import math
import os
import random
import subprocess
import sys

import msgspec
import numpy as np
import pytest
import tomllib
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_runtime.config.faults import (
    FaultConfig,
    GilbertElliott,
    LinkFault,
    Partition,
    ProcessEvent,
    parse_duration,
    split_link_pattern,
)
from swarm_runtime.faults import FaultModel, FaultStats, Verdict

A, B = "agent-1", "agent-2"


def model(seed: int = 1, **link: object) -> FaultModel:
    return FaultModel(FaultConfig(links=[LinkFault(**link)]), run_seed=seed)  # type: ignore[arg-type]


def run(m: FaultModel, n: int, period: float = 0.1, kind: str = "apt") -> list[float | None]:
    return [m.delivery(A, B, kind, seq, seq * period) for seq in range(n)]


def lost_runs(lost: list[bool]) -> list[int]:
    """Lengths of the runs of consecutive losses."""
    runs, current = [], 0
    for x in lost:
        if x:
            current += 1
        elif current:
            runs.append(current)
            current = 0
    return runs + ([current] if current else [])


BURSTY = dict(
    latency=0.05,
    jitter=0.03,
    drop=0.05,
    burst=GilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.3, drop_in_good=0.01),
)

# --- determinism ----------------------------------------------------------------------------------


def test_two_instances_agree_and_seeds_differ() -> None:
    for reorder in (True, False):
        first = run(model(7, reorder=reorder, **BURSTY), 3000)
        second = run(model(7, reorder=reorder, **BURSTY), 3000)
        assert first == second
        assert first != run(model(8, reorder=reorder, **BURSTY), 3000)


def test_config_seed_overrides_the_run_seed() -> None:
    cfg = FaultConfig(seed=42, links=[LinkFault(**BURSTY)])  # type: ignore[arg-type]
    assert (
        run(FaultModel(cfg, 1), 500)
        == run(FaultModel(cfg, 2), 500)
        == run(model(42, **BURSTY), 500)
    )
    assert FaultModel(cfg, 1).seed == 42


def test_draws_are_keyed_per_link_and_kind() -> None:
    m = model(3, drop=0.5)
    ab = [m.delivery(A, B, "apt", s, 0.0) is None for s in range(400)]
    ba = [m.delivery(B, A, "apt", s, 0.0) is None for s in range(400)]
    other_kind = [m.delivery(A, B, "hull", s, 0.0) is None for s in range(400)]
    assert ab != ba and ab != other_kind
    # Roughly independent: about half of the messages agree.
    assert 150 < sum(x == y for x, y in zip(ab, ba, strict=True)) < 250


def test_query_order_does_not_matter_with_reordering_on() -> None:
    """With reorder on, a verdict is a pure function of the message, Gilbert-Elliott state too
    (out-of-order seqs go back to a checkpoint)."""
    forward = model(5, **BURSTY)
    expected = {s: forward.delivery(A, B, "apt", s, s * 0.1) for s in range(5000)}
    shuffled = model(5, **BURSTY)
    seqs = list(range(5000))
    random.Random(0).shuffle(seqs)
    assert {s: shuffled.delivery(A, B, "apt", s, s * 0.1) for s in seqs} == expected
    # A receiver that joins late sees the same verdicts for the seqs it does get.
    late = model(5, **BURSTY)
    assert [late.delivery(A, B, "apt", s, s * 0.1) for s in range(4000, 5000)] == [
        expected[s] for s in range(4000, 5000)
    ]


_SUBPROCESS = """
import json, sys
from swarm_runtime.config.faults import FaultConfig
from swarm_runtime.faults import FaultModel
import msgspec
cfg = msgspec.json.decode(sys.argv[1].encode(), type=FaultConfig)
m = FaultModel(cfg, run_seed=11)
out = [m.delivery(src, dst, kind, seq, seq * 0.1)
       for src, dst in (("agent-1", "agent-2"), ("world", "agent-1"))
       for kind in ("apt", "state") for seq in range(300)]
print(json.dumps([None if t is None else t.hex() for t in out]))
"""


def test_a_subprocess_agrees_bit_for_bit() -> None:
    cfg = FaultConfig(links=[LinkFault(reorder=False, **BURSTY)])  # type: ignore[arg-type]
    m = FaultModel(cfg, run_seed=11)
    here = [
        m.delivery(src, dst, kind, seq, seq * 0.1)
        for src, dst in ((A, B), ("world", A))
        for kind in ("apt", "state")
        for seq in range(300)
    ]
    arg = msgspec.json.encode(cfg).decode()
    for hash_seed in ("1", "987"):  # Python's own hash() differs; our draws must not
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        done = subprocess.run(
            [sys.executable, "-c", _SUBPROCESS, arg],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        )
        there = json.loads(done.stdout)
        assert there == [None if t is None else t.hex() for t in here]
    assert any(t is None for t in here) and any(t is not None for t in here)


# --- rates and bounds -----------------------------------------------------------------------------


@pytest.mark.parametrize("p", [0.02, 0.1, 0.5])
def test_bernoulli_drop_rate_within_three_sigma(p: float) -> None:
    n = 20_000
    lost = sum(t is None for t in run(model(2, drop=p), n))
    assert abs(lost - n * p) < 3 * math.sqrt(n * p * (1 - p))


def test_drop_extremes() -> None:
    assert all(t is None for t in run(model(drop=1.0), 500))
    assert all(t is not None for t in run(model(drop=0.0, latency=0.1), 500))


def test_gilbert_elliott_matches_its_stationary_values() -> None:
    ge = GilbertElliott(p_good_to_bad=0.02, p_bad_to_good=0.25)  # lose all in bad, none in good
    n = 20_000
    lost = [t is None for t in run(model(4, burst=ge), n)]
    loss = sum(lost) / n
    assert ge.stationary_loss == pytest.approx(0.02 / 0.27)
    assert loss == pytest.approx(ge.stationary_loss, rel=0.15)
    bursts = lost_runs(lost)
    assert np.mean(bursts) == pytest.approx(1 / ge.p_bad_to_good, rel=0.15)
    # The point of the model: at the same loss rate, Bernoulli losses come (nearly) alone.
    bernoulli = lost_runs([t is None for t in run(model(4, drop=loss), n)])
    assert np.mean(bernoulli) < 1.2 < np.mean(bursts)


def test_gilbert_elliott_loss_in_both_states() -> None:
    ge = GilbertElliott(p_good_to_bad=0.1, p_bad_to_good=0.2, drop_in_bad=0.6, drop_in_good=0.05)
    expected = (1 / 3) * 0.6 + (2 / 3) * 0.05
    assert ge.stationary_loss == pytest.approx(expected)
    lost = sum(t is None for t in run(model(9, burst=ge), 20_000)) / 20_000
    assert lost == pytest.approx(expected, rel=0.1)


def test_a_chain_that_never_leaves_good_loses_nothing() -> None:
    ge = GilbertElliott(p_good_to_bad=0.0, p_bad_to_good=0.0)
    assert ge.stationary_bad == 0.0
    assert all(t is not None for t in run(model(burst=ge), 2000))


def test_latency_and_jitter_bounds() -> None:
    m = model(6, latency=0.05, jitter=0.02)
    delays = np.array([t - s * 0.1 for s, t in enumerate(run(m, 5000))])
    assert delays.min() >= 0.05 and delays.max() < 0.07
    # Uniform on [0, jitter]: mean and spread of a uniform distribution.
    assert delays.mean() == pytest.approx(0.06, abs=0.0005)
    assert np.quantile(delays, 0.1) == pytest.approx(0.052, abs=0.0005)
    fixed = model(6, latency=0.2)
    assert all(t == pytest.approx(s * 0.1 + 0.2) for s, t in enumerate(run(fixed, 100)))


def test_reorder_off_never_inverts_order() -> None:
    """Jitter larger than the send period reorders messages unless reorder is off."""
    kwargs = dict(latency=0.01, jitter=0.5, drop=0.2)
    on = run(model(3, **kwargs), 2000, period=0.05)
    delivered_on = [t for t in on if t is not None]
    assert any(b < a for a, b in itertools.pairwise(delivered_on))
    off = run(model(3, reorder=False, **kwargs), 2000, period=0.05)
    delivered_off = [t for t in off if t is not None]
    assert all(b >= a for a, b in itertools.pairwise(delivered_off))
    # Same draws: the same messages are lost, and a held message waits exactly for the latest
    # earlier delivered one (a lost message holds nothing back).
    assert [t is None for t in on] == [t is None for t in off]
    latest = -math.inf
    for own, held in zip(on, off, strict=True):
        if own is not None:
            assert held == max(own, latest)
            latest = max(latest, held)


@settings(max_examples=60, deadline=None)
@given(
    gaps=st.lists(st.floats(0.0, 0.3), min_size=1, max_size=80),
    latency=st.floats(0.0, 0.2),
    jitter=st.floats(0.0, 1.0),
    drop=st.floats(0.0, 0.5),
    seed=st.integers(-(2**70), 2**70),
)
def test_reorder_off_property(
    gaps: list[float], latency: float, jitter: float, drop: float, seed: int
) -> None:
    m = model(seed, latency=latency, jitter=jitter, drop=drop, reorder=False)
    sent = np.cumsum(gaps)
    out = [(m.delivery(A, B, "cmd", i, float(t)), float(t)) for i, t in enumerate(sent)]
    delivered = [(t, s) for t, s in out if t is not None]
    assert all(t >= s + latency for t, s in delivered)
    times = [t for t, _ in delivered]
    assert times == sorted(times)


def test_reorder_off_out_of_order_queries_are_stable() -> None:
    m = model(1, latency=0.0, jitter=1.0, reorder=False)
    late = m.delivery(A, B, "apt", 5, 0.5)
    early = m.delivery(A, B, "apt", 2, 0.2)  # asked after a higher seq: FIFO transports don't
    assert late is not None and early is not None
    assert m.delivery(A, B, "apt", 2, 0.2) == early and m.delivery(A, B, "apt", 5, 0.5) == late
    nxt = m.delivery(A, B, "apt", 6, 0.6)
    assert nxt is not None and nxt >= max(late, early)


def test_bad_seq_is_rejected() -> None:
    with pytest.raises(ValueError, match="seq must be >= 0"):
        model().delivery(A, B, "apt", -1, 0.0)


# --- link and kind patterns -----------------------------------------------------------------------


def test_link_patterns_and_kinds() -> None:
    agents = LinkFault(links=["agent-*->agent-*"], kinds=["apt"], latency=0.1)
    tube = LinkFault(links=["tube->agent-*", "world->agent-3"], latency=0.2)
    m = FaultModel(FaultConfig(links=[agents, tube]), 0)
    assert m.link_fault(A, B, "apt") is agents
    assert m.link_fault(A, B, "diag") is None  # kinds filter
    assert m.link_fault("tube", A, "apt") is tube  # tube -> agent-1 is not agent -> agent
    assert m.link_fault("tube", A, "hull") is tube
    assert m.link_fault("world", "agent-3", "state") is tube
    assert m.link_fault("world", "agent-4", "state") is None
    assert m.link_fault(A, "tube", "apt") is None
    assert m.delivery(A, B, "apt", 0, 1.0) == pytest.approx(1.1)
    assert m.delivery("world", "agent-4", "state", 0, 1.0) == 1.0  # unmatched: untouched


def test_first_matching_fault_wins() -> None:
    specific = LinkFault(links=["world->*"], latency=0.0)
    general = LinkFault(latency=0.3)
    m = FaultModel(FaultConfig(links=[specific, general]), 0)
    assert m.delivery("world", A, "state", 0, 0.0) == 0.0
    assert m.delivery(A, B, "apt", 0, 0.0) == pytest.approx(0.3)


def test_split_link_pattern() -> None:
    assert split_link_pattern("agent-*->agent-*") == ("agent-*", "agent-*")
    assert split_link_pattern("a-->b") == ("a-", "b")  # a name may end in '-'
    for bad in ("agent-1", "a->b->c", "->b", "a->", "a>b", "a b->c"):
        with pytest.raises(ValueError, match="link pattern"):
            split_link_pattern(bad)


# --- partitions -----------------------------------------------------------------------------------


def partitioned_model(*partitions: Partition, **link: object) -> FaultModel:
    links = [LinkFault(**link)] if link else []  # type: ignore[arg-type]
    return FaultModel(FaultConfig(links=links, partitions=list(partitions)), 0)


def test_partition_groups_and_window() -> None:
    p = Partition(groups=[["agent-0", "agent-1"], ["agent-2", "agent-3"]], start=10.0, end=15.0)
    m = partitioned_model(p)
    assert m.partitioned("agent-0", "agent-2", 10.0)
    assert m.partitioned("agent-3", "agent-1", 14.99)
    assert not m.partitioned("agent-0", "agent-2", 9.99)
    assert not m.partitioned("agent-0", "agent-2", 15.0)  # [start, end)
    assert not m.partitioned("agent-0", "agent-1", 12.0)  # same group
    assert not m.partitioned("world", "agent-2", 12.0)  # in no group: not partitioned
    assert m.delivery("agent-0", "agent-2", "apt", 0, 12.0) is None
    assert m.delivery("agent-0", "agent-1", "apt", 0, 12.0) == 12.0
    assert m.delivery("agent-0", "agent-2", "apt", 1, 16.0) == 16.0
    v = m.verdict("agent-0", "agent-2", "apt", 0, 12.0)
    assert v == Verdict(None, "partition", None)


def test_partition_isolates_with_a_catch_all_group() -> None:
    m = partitioned_model(Partition(groups=[["agent-3"], ["*"]], start=0.0))  # end: run end
    assert m.partitioned("world", "agent-3", 1e6) and m.partitioned("agent-3", "tube", 0.0)
    assert not m.partitioned("world", "tube", 5.0)
    only_agents = partitioned_model(Partition(groups=[["agent-3"], ["agent-*"]]))
    assert only_agents.partitioned(A, "agent-3", 1.0)
    assert not only_agents.partitioned("world", "agent-3", 1.0)


def test_partition_cuts_messages_in_flight() -> None:
    p = Partition(groups=[[A], [B]], start=10.0, end=11.0)
    m = partitioned_model(p, latency=0.5)
    assert m.delivery(A, B, "apt", 0, 9.4) == pytest.approx(9.9)
    assert m.delivery(A, B, "apt", 1, 9.6) is None  # lands at 10.1, after the cut
    assert m.delivery(A, B, "apt", 2, 11.0) == pytest.approx(11.5)


# --- process events -------------------------------------------------------------------------------


def test_events_between_is_half_open_and_sorted() -> None:
    events = [
        ProcessEvent(at=5.0, process="agent-2", action="freeze", duration=1.5),
        ProcessEvent(at=1.0, process="agent-*", action="restart", duration=2.0),
        ProcessEvent(at=3.0, process="tube", action="kill"),
    ]
    m = FaultModel(FaultConfig(events=events), 0)
    assert [e.at for e in m.events_between(0.0, 10.0)] == [1.0, 3.0, 5.0]
    assert m.events_between(1.0, 3.0) == [events[1]]
    assert m.events_between(3.0, 5.0) == [events[2]]
    edges = [k / 10 for k in range(101)]  # consecutive windows share their edges exactly
    seen = [e for t0, t1 in itertools.pairwise(edges) for e in m.events_between(t0, t1)]
    assert sorted(e.at for e in seen) == [1.0, 3.0, 5.0]  # each exactly once
    assert events[0].ends_at == 6.5 and events[2].ends_at == 3.0
    assert events[1].applies_to("agent-7") and not events[1].applies_to("tube")


# --- CLI shorthand -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "seconds"),
    [("50ms", 0.05), ("0.2s", 0.2), ("200ms", 0.2), ("1.5", 1.5), (" 20 ms ", 0.02), ("0", 0.0),
     (".5s", 0.5), ("1e-3s", 0.001), (0.25, 0.25)],
)  # fmt: skip
def test_parse_duration(text: str | float, seconds: float) -> None:
    assert parse_duration(text) == pytest.approx(seconds)


@pytest.mark.parametrize("text", ["2m", "", "ms", "-5ms", "fast", "1.5 h", "inf", "nan", "5ms5"])
def test_parse_duration_rejects(text: str) -> None:
    with pytest.raises(ValueError, match="duration"):
        parse_duration(text)
    with pytest.raises(ValueError, match="--latency"):
        FaultConfig.from_flags(latency=text)


def test_from_flags() -> None:
    cfg = FaultConfig.from_flags(latency="50ms", jitter="20ms", drop=0.1, seed=3)
    assert cfg.seed == 3
    assert cfg.links == [
        LinkFault(links=["agent-*->agent-*"], kinds=["apt"], latency=0.05, jitter=0.02, drop=0.1)
    ]
    assert FaultConfig.from_flags(drop="0.25").links[0].drop == 0.25
    assert FaultConfig.from_flags().empty and FaultConfig.from_flags(latency="0ms").links == []
    for bad in (1.5, -0.1, "lots", "10%"):
        with pytest.raises(ValueError, match="--drop"):
            FaultConfig.from_flags(drop=bad)
    with pytest.raises(ValueError, match="--seed"):
        FaultConfig.from_flags(seed="x")  # type: ignore[arg-type]


def test_flags_override_a_scenario() -> None:
    scenario = FaultConfig(
        seed=1,
        links=[LinkFault(latency=0.3)],
        events=[ProcessEvent(at=1.0, process="agent-0", action="kill")],
    )
    merged = scenario.overridden_by(FaultConfig.from_flags(latency="10ms"))
    assert merged.seed == 1 and merged.events == scenario.events
    assert FaultModel(merged, 0).delivery(A, B, "apt", 0, 0.0) == pytest.approx(0.01)
    assert scenario.overridden_by(FaultConfig(seed=9)).seed == 9


# --- config validation ----------------------------------------------------------------------------

SCENARIO_TOML = """
[faults]
seed = 7

[[faults.links]]
links = ["agent-*->agent-*"]
kinds = ["apt"]
latency = 0.05
jitter = 0.02
drop = 0.1
burst = { p_good_to_bad = 0.01, p_bad_to_good = 0.3 }

[[faults.links]]
latency = 0

[[faults.partitions]]
groups = [["agent-0", "agent-1"], ["agent-2", "agent-3"]]
start = 10.0
end = 15.0

[[faults.events]]
at = 20.0
process = "agent-2"
action = "freeze"
duration = 1.5
"""


def test_toml_table_decodes_and_describe_round_trips() -> None:
    cfg = msgspec.convert(tomllib.loads(SCENARIO_TOML)["faults"], FaultConfig)
    assert cfg.links[0].burst == GilbertElliott(p_good_to_bad=0.01, p_bad_to_good=0.3)
    assert cfg.links[1].latency == 0.0 and cfg.partitions[0].end == 15.0
    described = FaultModel(cfg, run_seed=99).describe()
    assert described["seed"] == 7 and "blake2b" in described["rng"]
    back = msgspec.convert(json.loads(json.dumps(described["config"])), FaultConfig)
    assert back == cfg
    unseeded = FaultModel(FaultConfig(), run_seed=99).describe()
    assert unseeded["config"]["seed"] == 99 and unseeded["empty"]


@pytest.mark.parametrize(
    ("tree", "path", "message"),
    [
        ({"links": [{"drop": -0.1}]}, "$.links[0].drop", ">= 0.0"),
        ({"links": [{"drop": 1.5}]}, "$.links[0].drop", "<= 1.0"),
        ({"links": [{"latency": -1}]}, "$.links[0].latency", ">= 0.0"),
        ({"links": [{}, {"jitter": -0.01}]}, "$.links[1].jitter", ">= 0.0"),
        (
            {"links": [{"burst": {"p_good_to_bad": 0.1, "p_bad_to_good": 2}}]},
            "$.links[0].burst.p_bad_to_good",
            "<= 1.0",
        ),
        ({"links": [{"burst": {"p_good_to_bad": 0.1}}]}, "$.links[0].burst", "p_bad_to_good"),
        ({"links": [{"links": ["agent-1"]}]}, "$.links[0]", "src->dst"),
        ({"links": [{"latncy": 0.1}]}, "$.links[0]", "latncy"),
        ({"partitions": [{"groups": [["a"], ["b"]], "start": 5, "end": 2}]}, "$.partitions[0]",
         "end (2.0) must be greater than start (5.0)"),
        ({"partitions": [{"groups": [["a"]]}]}, "$.partitions[0].groups", "length >= 2"),
        ({"events": [{"at": 1, "process": "agent-1", "action": "freeze"}]}, "$.events[0]",
         "freeze needs a duration"),
        ({"events": [{"at": 1, "process": "agent-1", "action": "kill", "duration": 2}]},
         "$.events[0]", "restart"),
        ({"events": [{"at": 1, "process": "agent-1", "action": "crash"}]}, "$.events[0].action",
         "crash"),
        ({"events": [{"at": -1, "process": "agent-1", "action": "kill"}]}, "$.events[0].at",
         ">= 0.0"),
    ],
)  # fmt: skip
def test_bad_config_names_the_field(tree: dict, path: str, message: str) -> None:
    with pytest.raises(msgspec.ValidationError) as info:
        msgspec.convert(tree, FaultConfig)
    text = str(info.value)
    assert text.endswith(f"at `{path}`"), text
    assert message in text, text


def test_structs_built_in_code_are_validated_too() -> None:
    with pytest.raises(ValueError, match="drop must be in"):
        LinkFault(drop=1.5)
    with pytest.raises(ValueError, match="drop must be in"):
        LinkFault(drop=float("nan"))
    with pytest.raises(ValueError, match="latency"):
        LinkFault(latency=-0.1)
    with pytest.raises(ValueError, match="p_good_to_bad"):
        GilbertElliott(p_good_to_bad=-0.1, p_bad_to_good=0.5)
    with pytest.raises(ValueError, match="greater than start"):
        Partition(groups=[["a"], ["b"]], start=3.0, end=3.0)
    with pytest.raises(ValueError, match="process"):
        ProcessEvent(at=0.0, process="agent 1", action="kill")


# --- statistics -----------------------------------------------------------------------------------


def test_fault_stats_count_what_the_model_did() -> None:
    p = Partition(groups=[[A], [B]], start=50.0, end=60.0)
    link = LinkFault(
        links=["agent-*->agent-*"],
        latency=0.02,
        drop=0.1,
        burst=GilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.5),
    )
    m = FaultModel(FaultConfig(links=[link], partitions=[p]), 3)
    stats = FaultStats()
    verdicts = [m.verdict(A, B, "apt", s, s * 0.1) for s in range(1000)]
    for v in verdicts:
        stats.record(A, B, "apt", v)
    stats.record("world", A, "state", m.verdict("world", A, "state", 0, 0.0))
    d = stats.to_dict()
    apt = d["links"][f"{A}->{B}"]["kinds"]["apt"]
    reasons = [v.reason for v in verdicts]
    assert apt["delivered"] == reasons.count("delivered") > 0
    assert apt["dropped_random"] == reasons.count("drop") > 0
    assert apt["dropped_burst"] == reasons.count("burst") > 0
    assert apt["dropped_partition"] == reasons.count("partition") > 0
    assert apt["dropped"] == 1000 - apt["delivered"]
    assert apt["delayed"] == apt["delivered"]
    assert apt["delay_mean"] == pytest.approx(0.02) and apt["delay_max"] == pytest.approx(0.02)
    assert apt["loss"] == pytest.approx(apt["dropped"] / 1000)
    world = d["links"][f"world->{A}"]["total"]
    assert world["delivered"] == 1 and world["delayed"] == 0  # unmatched link: no injected delay
    assert d["total"]["delivered"] == apt["delivered"] + 1
    assert json.loads(json.dumps(d)) == d
    # Receivers' stats add up.
    again = FaultStats.from_dict(d)
    again.merge(stats)
    twice = again.to_dict()["links"][f"{A}->{B}"]["kinds"]["apt"]
    assert twice["delivered"] == 2 * apt["delivered"]
    assert twice["delay_max"] == apt["delay_max"]


def test_a_process_hearing_its_own_message_crosses_no_link() -> None:
    """An agent subscribed to every APT hears its own: no fault applies, none is counted."""
    from swarm_runtime.delivery import Receiver
    from swarm_runtime.keys import Keys
    from swarm_runtime.messages import AptMsg

    config = FaultConfig.from_flags(drop="1.0")
    keys = Keys("own")
    receiver = Receiver("agent-0", keys, FaultModel(config, run_seed=1))
    mine = AptMsg(
        stamp_ns=200_000_000, seq=1, agent_id=0, t0_ns=200_000_000, h=0.2, points=[(0.0, 0.0, 1.0)]
    )
    theirs = msgspec.structs.replace(mine, agent_id=1)
    assert receiver.verdict(keys.apt(0), mine) == (0.2, None)
    t, verdict = receiver.verdict(keys.apt(1), theirs)
    assert t is None and verdict is not None  # agent 1 -> agent 0 is a link: dropped
    assert set(receiver.stats.links) == {("agent-1", "agent-0", "apt")}


def test_the_shorthand_faults_reach_the_log_metadata() -> None:
    """--latency/--jitter/--drop land in the scenario's faults, which the recorder writes."""
    from swarm_runtime.config.scenario import resolve
    from tools.launch import fault_profile

    s = resolve("corridor-swap-2")
    assert fault_profile(s) == ""
    flagged = msgspec.structs.replace(s, faults=FaultConfig.from_flags("200ms", "50ms", "0.1"))
    (link,) = json.loads(fault_profile(flagged))["links"]
    assert link["links"] == ["agent-*->agent-*"] and link["latency"] == 0.2
    assert (link["jitter"], link["drop"]) == (0.05, 0.1)
