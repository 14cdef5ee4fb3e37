"""The process declarations (swarm_runtime.nodes) agree with what is derived or written beside them:
the key types, the access-control rights, the launcher's children and the shells' subscriptions."""

from __future__ import annotations

import inspect
from pathlib import Path

import pytest

import swarm_runtime.launch_plan as launch_plan
import swarm_runtime.launcher as launcher
from swarm_runtime.keys import AGENT_KINDS, Keys, agent_process
from swarm_runtime.launch_plan import LaunchPlan
from swarm_runtime.messages import Message
from swarm_runtime.nodes import (
    AGENT,
    CHILDREN,
    CLOCK,
    KIND_TYPES,
    LAUNCHER,
    NODES,
    RECORDER,
    SIM,
    TUBE,
    VEHICLES,
    WORLD,
    Io,
    NodeDecl,
)
from swarm_runtime.port import LocalBus
from swarm_runtime.security import rights
from tools.launch import ENTRIES

KEYS = Keys("r")
ALL_MODES = (CLOCK, SIM, VEHICLES)


def keys_of(
    decl: NodeDecl, name: str, ios: tuple[Io, ...], modes: tuple[str, ...] | None
) -> set[str]:
    i = int(name.rsplit("-", 1)[1]) if "{i}" in decl.name else None
    return {io.key(KEYS, i, name) for io in ios if modes is None or io.applies(modes)}


def test_every_message_kind_has_one_declared_type() -> None:
    assert set(KIND_TYPES) == {*AGENT_KINDS, "tube_state", "obstacle", "clock", "ack", "event"}
    assert all(issubclass(t, Message) for t in KIND_TYPES.values())


@pytest.mark.parametrize("mavlink", [False, True])
def test_access_control_allows_what_is_declared(mavlink: bool) -> None:
    """The rights are written by hand for review; they must be the declarations exactly (a
    member's puts in its modes, its subscriptions in any mode)."""
    modes = ALL_MODES if mavlink else (CLOCK, SIM)
    for decl in (AGENT, TUBE, WORLD, RECORDER):
        name = decl.process(2) if "{i}" in decl.name else decl.name
        r = rights(KEYS, name, mavlink=mavlink)
        assert set(r.put) == keys_of(decl, name, decl.outputs, None if decl is WORLD else modes)
        assert set(r.subscribe) == keys_of(decl, name, decl.inputs, None)


def test_launcher_children_come_from_the_declarations(tmp_path: Path) -> None:
    plan = LaunchPlan(
        run_id="r", scenario_path=tmp_path / "s.toml", agents=2, entries=ENTRIES, clock="wall",
        record=tmp_path / "r.mcap", vehicles="mavlink-sim", vehicle_starts=((0, 0, 1), (1, 0, 1)),
    )  # fmt: skip
    specs = plan.processes("tcp/127.0.0.1:1")
    assert [s.name for s in specs] == [n for d in CHILDREN for n in d.names(2)]
    for spec in specs:
        kind = next(d for d in CHILDREN if spec.name in d.names(2))
        assert spec.argv[1:3] == ["-m", ENTRIES[kind.kind]]
    assert set(ENTRIES) == {d.kind for d in CHILDREN}
    assert AGENT.process(3) == agent_process(3)
    assert sorted(plan.bus_members()) == sorted(n for d in CHILDREN if d.on_bus for n in d.names(2))


def test_the_base_layer_launcher_names_no_module_above_it() -> None:
    source = inspect.getsource(launcher) + inspect.getsource(launch_plan)
    for upper in ('"agents"', '"tube_service"', "tools.mavlink_vehicle", '"-m", "'):
        assert upper not in source


def test_shells_subscribe_to_their_declared_inputs() -> None:
    from agents.shell import subscribe_inputs as agent_inputs
    from swarm_runtime.world_shell import subscribe_inputs as world_inputs
    from tube_service.shell import subscribe_inputs as tube_inputs

    bus = LocalBus(KEYS, None)
    agent, tube, world, sim_world = (bus.join(n) for n in ("agent-1", "tube", "world", "w2"))
    agent_inputs(agent, 1, own_state=True, clock=True)
    tube_inputs(tube, clock=False)
    world_inputs(world, vehicles=True)
    world_inputs(sim_world, sim=True)
    p = KEYS.prefix
    assert agent.subscriptions == [
        f"{p}/agent/1/state",
        f"{p}/agent/1/hull",
        f"{p}/agent/*/apt",
        f"{p}/clock",
    ]
    assert tube.subscriptions == [f"{p}/agent/*/state", f"{p}/obstacle/*"]
    assert world.subscriptions == [f"{p}/agent/*/state", f"{p}/agent/*/cmd", f"{p}/agent/*/hull"]
    assert sim_world.subscriptions == [f"{p}/clock/ack/*", f"{p}/agent/*/cmd", f"{p}/agent/*/hull"]
    assert {n.kind for n in NODES} >= {"agent", "tube", "world", "recorder", "launcher"}
    for raw in (RECORDER, LAUNCHER):  # they read everything of the run, as sent
        assert [io.key(KEYS) for io in raw.inputs] == [KEYS.all()]
