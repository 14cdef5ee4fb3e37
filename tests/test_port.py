"""The simulation's in-memory bus (swarm_runtime.port): key expressions, routing by
subscription, delivery at the end of a phase, and a restarted process as a new session."""

from __future__ import annotations

from swarm_runtime.keys import Keys
from swarm_runtime.messages import AgentState, AptMsg
from swarm_runtime.port import LocalBus, key_matches

KEYS = Keys("sim")


def _state(seq: int) -> AgentState:
    return AgentState(stamp_ns=0, seq=seq, agent_id=0, p=(0.0, 0.0, 1.0), vel=(0.0, 0.0, 0.0))


def test_key_expressions_match_one_chunk_per_star_and_any_tail() -> None:
    assert key_matches(KEYS.all_agents("apt"), KEYS.apt(3))
    assert not key_matches(KEYS.all_agents("apt"), KEYS.cmd(3))
    assert not key_matches(KEYS.all_obstacles(), KEYS.apt(3))
    assert key_matches(KEYS.all(), KEYS.apt(3)) and key_matches(KEYS.all(), KEYS.clock())
    assert key_matches(KEYS.state(0), KEYS.state(0)) and not key_matches(
        KEYS.state(0), KEYS.state(1)
    )


def test_a_phase_is_delivered_when_it_ends_to_its_subscribers_only() -> None:
    bus = LocalBus(KEYS, None)
    world, tube, agent = bus.join("world"), bus.join("tube"), bus.join("agent-0")
    tube.subscribe(KEYS.all_agents("state"), AgentState)
    agent.subscribe(KEYS.all_agents("apt"), AptMsg)
    world.put(KEYS.state(0), _state(1))
    assert tube.visible(KEYS.state(0), None, 1.0) is None  # not before the phase ends
    bus.deliver()
    assert tube.visible(KEYS.state(0), None, 1.0) == _state(1)
    assert agent.visible(KEYS.state(0), None, 1.0) is None  # not subscribed
    assert world.next_seq(KEYS.state(0)) == 2


def test_a_restarted_process_has_an_empty_inbox_and_a_new_session() -> None:
    bus = LocalBus(KEYS, None)
    world, tube = bus.join("world"), bus.join("tube")
    tube.subscribe(KEYS.all_agents("state"), AgentState)
    world.put(KEYS.state(0), _state(1))
    bus.deliver()
    again = bus.join("tube")
    again.subscribe(KEYS.all_agents("state"), AgentState)
    assert again.session > world.session and again.session != tube.session
    assert again.visible(KEYS.state(0), None, 1.0) is None
    world.put(KEYS.state(0), _state(2))
    bus.deliver()
    assert again.visible(KEYS.state(0), None, 1.0) == _state(2)
