"""Key expressions: build/parse round trip, validation, and runs that never overlap."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_runtime.keys import AGENT_KINDS, Keys, ParsedKey, new_run_id, validate_run_id

RUN_IDS = st.from_regex(r"[a-z0-9][a-z0-9_-]{0,39}", fullmatch=True)
NAMES = st.from_regex(r"[a-z0-9][a-z0-9_-]{0,20}", fullmatch=True)


def _every_key(k: Keys, i: int = 3, name: str = "agent-3") -> list[str]:
    return [
        *(k.agent(i, kind) for kind in AGENT_KINDS),
        k.tube_state(),
        k.obstacle(i),
        k.clock(),
        k.ack(name),
        k.event(),
        k.alive(name),
    ]


def test_design_layout() -> None:
    k = Keys("run1")
    assert k.state(0) == "swarm/run1/agent/0/state"
    assert k.truth(1) == "swarm/run1/agent/1/truth"
    assert k.cmd(2) == "swarm/run1/agent/2/cmd"
    assert k.apt(3) == "swarm/run1/agent/3/apt"
    assert k.hull(4) == "swarm/run1/agent/4/hull"
    assert k.diag(5) == "swarm/run1/agent/5/diag"
    assert k.tube_state() == "swarm/run1/tube/state"
    assert k.obstacle(7) == "swarm/run1/obstacle/7"
    assert k.clock() == "swarm/run1/clock"
    assert k.ack("world") == "swarm/run1/clock/ack/world"
    assert k.event() == "swarm/run1/event"
    assert k.all() == "swarm/run1/**"


@settings(max_examples=100, deadline=None)
@given(run=RUN_IDS, i=st.integers(0, 10**6), name=NAMES)
def test_build_parse_round_trip(run: str, i: int, name: str) -> None:
    k = Keys(run)
    for key in _every_key(k, i, name):
        parsed = k.parse(key)
        assert isinstance(parsed, ParsedKey)
        assert k.build(*parsed) == key
    assert k.parse(k.apt(i)) == ("apt", i)
    assert k.parse(k.ack(name)) == ("ack", name)
    assert k.parse(k.tube_state()) == ("tube_state", None)


@pytest.mark.parametrize(
    "tail",
    [
        "agent/01/state",
        "agent/-1/state",
        "agent/x/state",
        "agent/1/pose",
        "agent/1/state/extra",
        "agent//state",
        "obstacle/",
        "obstacle/1.5",
        "tube",
        "clock/ack",
        "clock/ack/Bad*Name",
        "unknown",
        "",
    ],
)
def test_parse_rejects_malformed_keys(tail: str) -> None:
    with pytest.raises(ValueError):
        Keys("r1").parse(f"swarm/r1/{tail}")


def test_parse_rejects_other_runs() -> None:
    with pytest.raises(ValueError):
        Keys("r1").parse(Keys("r10").state(0))
    with pytest.raises(ValueError):
        Keys("r1").parse("other/r1/agent/0/state")


@pytest.mark.parametrize(
    "bad", ["", "A", "a/b", "a*", "**", "$x", "a b", "-a", "_a", "a?b", "a#b", "x" * 41, "é"]
)
def test_invalid_run_ids(bad: str) -> None:
    with pytest.raises(ValueError):
        Keys(bad)


def test_invalid_ids_and_names() -> None:
    k = Keys("r1")
    for bad in (-1, 1.0, "1", True):
        with pytest.raises(ValueError):
            k.state(bad)  # type: ignore[arg-type]
    for bad_name in ("", "A", "a/b", "a*", "x" * 65):
        with pytest.raises(ValueError):
            k.ack(bad_name)
    with pytest.raises(ValueError):
        k.agent(0, "pose")
    with pytest.raises(ValueError):
        k.build("clock", 3)


def test_new_run_ids_are_valid_and_unique() -> None:
    ids = [new_run_id() for _ in range(2000)]
    assert len(set(ids)) == len(ids)
    for r in ids[:50]:
        assert validate_run_id(r) == r
        assert len(r) <= 40
        zenoh.KeyExpr(Keys(r).all())  # a valid (canonical) zenoh key expression


@settings(max_examples=100, deadline=None)
@given(a=RUN_IDS, b=RUN_IDS)
def test_two_runs_never_overlap(a: str, b: str) -> None:
    ka, kb = Keys(a), Keys(b)
    everything_a = zenoh.KeyExpr(ka.all())
    for key in _every_key(kb):
        assert everything_a.intersects(zenoh.KeyExpr(key)) == (a == b)
    assert everything_a.intersects(zenoh.KeyExpr(kb.all())) == (a == b)


def test_wildcards_cover_their_keys() -> None:
    k = Keys(new_run_id())
    everything = zenoh.KeyExpr(k.all())
    for key in _every_key(k):
        assert everything.includes(zenoh.KeyExpr(key))
    for kind in AGENT_KINDS:
        wild = zenoh.KeyExpr(k.all_agents(kind))
        assert wild.includes(zenoh.KeyExpr(k.agent(12, kind)))
        assert not wild.intersects(zenoh.KeyExpr(k.tube_state()))
    assert zenoh.KeyExpr(k.all_obstacles()).includes(zenoh.KeyExpr(k.obstacle(2)))
    assert zenoh.KeyExpr(k.all_acks()).includes(zenoh.KeyExpr(k.ack("world")))
    assert zenoh.KeyExpr(k.all_alive()).includes(zenoh.KeyExpr(k.alive("world")))
    assert not zenoh.KeyExpr(k.all_acks()).intersects(zenoh.KeyExpr(k.clock()))
