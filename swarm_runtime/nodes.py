"""Every process kind's inputs and outputs, declared once (after dora-rs's dataflow nodes).

A declaration (`NodeDecl`) names a process kind, its process name (`agent-{i}`), and the keys it
reads and puts as key pattern -> message type, relative to `swarm/<run>/`: `{i}` is the agent's
own number, `{name}` the process's own name, `*` any one chunk, `**` everything. An input or
output that only some modes have says when (`when`/`unless` a mode flag, e.g. `CLOCK`). From
these declarations come, and nowhere else is written:

- each process's subscriptions (`subscribe_inputs`, called by every shell's `subscribe_inputs`;
  the recorder and the launcher subscribe to their one raw input, everything, themselves),
- the type each key carries (`KIND_TYPES`: the recorder's channels and schemas, the analysis),
- the launcher's children (`CHILDREN`: which kinds it spawns, in that order, under which names,
  and which of them join the bus).

The module each kind runs is not here: the base layer names no module above it. The CLI layer
hands the launcher its entry table (`tools.launch.ENTRIES`: kind -> module).
The access-control rules (swarm_runtime.security.rights) are written there by hand, key by key,
for review; tests/test_nodes.py checks that they allow exactly what is declared here.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from swarm_runtime.keys import Keys, index, validate_name
from swarm_runtime.messages import (
    Ack,
    AgentState,
    AptMsg,
    ClockTick,
    Command,
    Diag,
    Event,
    HullMsg,
    Message,
    ObstacleMsg,
    TubeState,
)

if TYPE_CHECKING:  # a type only: the log tools read KIND_TYPES without the port's imports
    from swarm_runtime.port import Port

# Mode flags an input or output may depend on.
CLOCK = "clock"  # the process follows the world's ClockTicks (sim clock; own MAVLink vehicle)
SIM = "sim"  # the sim clock: lockstep, the world the master collecting acks
VEHICLES = "vehicles"  # the agents fly their own MAVLink vehicles and measure their own state

EVERYTHING = "**"


@dataclass(frozen=True)
class Io:
    """One declared input or output: a key pattern under `swarm/<run>/` and what it carries
    (None: raw bytes of every kind, decoded by the key's declared type)."""

    pattern: str
    type: type[Message] | None
    when: str = ""  # only in this mode
    unless: str = ""  # never in this mode

    def applies(self, modes: Iterable[str]) -> bool:
        on = set(modes)
        return (not self.when or self.when in on) and (not self.unless or self.unless not in on)

    def key(self, keys: Keys, i: int | None = None, name: str | None = None) -> str:
        """The key expression for agent number `i` / process `name` of this run."""
        tail = self.pattern
        if "{i}" in tail:
            tail = tail.replace("{i}", str(index(i)))  # type: ignore[arg-type]
        if "{name}" in tail:
            tail = tail.replace("{name}", validate_name(name))  # type: ignore[arg-type]
        return f"{keys.prefix}/{tail}"

    def kind(self, keys: Keys) -> str:
        """The key kind (swarm_runtime.keys) of every key the pattern matches."""
        sample = self.pattern.replace("{i}", "0").replace("{name}", "0").replace("*", "0")
        return keys.parse(f"{keys.prefix}/{sample}").kind


@dataclass(frozen=True)
class NodeDecl:
    """A process kind: its process name, what it reads and what it puts."""

    kind: str
    name: str  # the process name; `{i}` for one process per agent
    inputs: tuple[Io, ...] = ()
    outputs: tuple[Io, ...] = ()
    on_bus: bool = True  # False: a MAVLink vehicle, which speaks MAVLink to its agent only

    def process(self, i: int | None = None) -> str:
        return self.name.replace("{i}", str(index(i))) if "{i}" in self.name else self.name

    def names(self, agents: int) -> list[str]:
        """Its processes in a run of `agents` agents."""
        if "{i}" in self.name:
            return [self.process(i) for i in range(agents)]
        return [self.name]


OWN_EVENTS = Io("event/{name}", Event)  # injected faults, rebuilds, rejections: its own key
OWN_ACK = Io("clock/ack/{name}", Ack, when=SIM)

AGENT = NodeDecl(
    "agent",
    "agent-{i}",  # swarm_runtime.keys.agent_process
    inputs=(
        Io("agent/{i}/state", AgentState, unless=VEHICLES),  # its vehicle measures it then
        Io("agent/{i}/hull", HullMsg),
        Io("agent/*/apt", AptMsg),
        Io("clock", ClockTick, when=CLOCK),
    ),
    outputs=(
        Io("agent/{i}/apt", AptMsg),
        Io("agent/{i}/cmd", Command),
        Io("agent/{i}/diag", Diag),
        Io("agent/{i}/state", AgentState, when=VEHICLES),
        OWN_EVENTS,
        OWN_ACK,
    ),
)

TUBE = NodeDecl(
    "tube",
    "tube",
    inputs=(
        Io("agent/*/state", AgentState),
        Io("obstacle/*", ObstacleMsg),
        Io("clock", ClockTick, when=CLOCK),
    ),
    outputs=(Io("agent/*/hull", HullMsg), Io("tube/state", TubeState), OWN_EVENTS, OWN_ACK),
)

WORLD = NodeDecl(
    "world",
    "world",
    inputs=(
        Io("clock/ack/*", Ack, when=SIM),
        Io("agent/*/state", AgentState, when=VEHICLES),  # republished as truth
        Io("agent/*/cmd", Command),
        Io("agent/*/hull", HullMsg),  # the exit slots the tube service hands out
    ),
    outputs=(
        Io("agent/*/state", AgentState, unless=VEHICLES),  # measured
        Io("agent/*/truth", AgentState),
        Io("obstacle/*", ObstacleMsg),
        Io("clock", ClockTick),
        Io("event", Event),  # the run's own events: arrived, finished, latency, left
    ),
)

RECORDER = NodeDecl(
    "recorder",
    "recorder",
    inputs=(Io(EVERYTHING, None),),  # raw, written as sent: one channel per key
    outputs=(OWN_EVENTS,),  # only to say that its disk is full
)

VEHICLE = NodeDecl("vehicle", "vehicle-{i}", on_bus=False)

LAUNCHER = NodeDecl(
    "launcher",
    "launcher",
    # Raw, to the analyzer of the run; it decodes the clock, truth and events itself.
    inputs=(Io(EVERYTHING, None),),
)

# The launcher's children in spawn order: the recorder first (it records from the start), the
# vehicles before the agents that connect to them, the world last (it waits for every member).
CHILDREN = (RECORDER, TUBE, VEHICLE, AGENT, WORLD)
NODES = (*CHILDREN, LAUNCHER)


def carried_types(decls: Iterable[NodeDecl], keys: Keys) -> dict[str, type[Message]]:
    """Key kind -> the message type its keys carry, from every declared output."""
    table: dict[str, type[Message]] = {}
    for decl in decls:
        for io in decl.outputs:
            if io.type is None:
                continue
            kind = io.kind(keys)
            if table.setdefault(kind, io.type) is not io.type:
                raise ValueError(f"{kind} declared as {table[kind]} and {io.type}")
    return table


# The struct each kind of key carries (kinds as swarm_runtime.keys parses them): one map for every
# reader that decodes by key (recorder, analysis). The run id does not change a key's kind.
KIND_TYPES: Mapping[str, type[Message]] = carried_types(NODES, Keys("kinds"))


def subscribe_inputs(
    port: Port, decl: NodeDecl, modes: Iterable[str] = (), i: int | None = None
) -> None:
    """Subscribe `port` to the declared inputs of `decl` that apply in `modes`, in their order."""
    on = tuple(modes)
    for io in decl.inputs:
        if io.applies(on):
            assert io.type is not None, "raw inputs are subscribed by the process itself"
            port.subscribe(io.key(port.keys, i), io.type)
