"""The world's shell: between its port on the bus (swarm_runtime.port) and the world core.

`WorldShell` publishes a world snapshot (measured states, truth, obstacles, arrivals) and takes
in what the agents and the tube service sent: the commands it latches or schedules, the exit
slots it detects arrival at. The world process (swarm_runtime.world_node) drives it as the clock
master, the one-process simulation (tools.simulate) from its in-memory bus: one path for both.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np

from swarm_runtime.messages import Command, HullMsg
from swarm_runtime.nodes import SIM, VEHICLES, WORLD
from swarm_runtime.nodes import subscribe_inputs as subscribe_declared
from swarm_runtime.port import Port
from swarm_runtime.world import World, WorldSnapshot, obstacle_msg, state_msg


class ExitTarget(Protocol):
    exit_slots: dict[int, np.ndarray]

    def set_exit(self, agent_id: int, slot: Sequence[float] | np.ndarray) -> None: ...


class WorldShell:
    """Publishes the world's snapshot and latches the agents' commands."""

    def __init__(self, node: Port, world: World, h: float = 0.2) -> None:
        self.node = node
        self.world = world
        self.keys = node.keys
        self.world_h = h  # the planning step: a command's inputs are one per step
        self._scheduled: dict[str, int] = {}  # cmd key -> seq scheduled last
        # agent -> (seq, response ns) of its newest command scheduled: told back in its state
        self.landed: dict[int, tuple[int, int]] = {}

    def publish(self, snap: WorldSnapshot, stamp_ns: int, measured: bool = True) -> None:
        """The measured states (unless the agents measure themselves), then truth and obstacles:
        the states first, as the agents wait for them to plan (state-to-command latency)."""
        k = self.keys
        kinds = [(k.state, snap.measured)] if measured else []
        for key_of, values in [*kinds, (k.truth, snap.truth)]:
            for i in sorted(values):
                key = key_of(i)
                landed = self.landed.get(i, (0, 0)) if key_of == k.state else (0, 0)
                msg = state_msg(i, values[i], stamp_ns, self.node.next_seq(key), landed)
                self.node.put(key, msg, block=True)
        for o in snap.obstacles:
            key = k.obstacle(o.obstacle_id)
            self.node.put(key, obstacle_msg(o, snap.t, stamp_ns, self.node.next_seq(key)))
        for i in snap.newly_arrived:
            self.node.event(stamp_ns, "arrived", agent=i, t=snap.t)

    def latch_exits(
        self, now: float, upto: Mapping[str, int] | None = None, target: ExitTarget | None = None
    ) -> None:
        """Take each agent's exit slot from its newest hull (the tube service assigns them)."""
        target = target or self.world
        for i in sorted(target.exit_slots):
            hull = self.node.visible(self.keys.hull(i), upto, now)
            if isinstance(hull, HullMsg) and hull.exit_slot is not None:
                target.set_exit(i, hull.exit_slot)

    def schedule_commands(self, now: float, landed: Mapping[str, tuple[int, float]]) -> None:
        """Wall clock: each agent's newest command delivered by `now`, as a schedule that takes
        effect at its start or when it landed (`landed`: key -> (seq, run time it arrived)),
        whichever is later; a command without a start takes effect when it landed. Each
        command is scheduled once."""
        h = self.world_h
        for i in self.world.agent_ids:
            key = self.keys.cmd(i)
            cmd = self.node.visible(key, None, now)
            if not isinstance(cmd, Command) or self._scheduled.get(key) == cmd.seq:
                continue
            self._scheduled[key] = cmd.seq
            seq, arrived = landed.get(key, (cmd.seq, now))
            at = arrived if seq == cmd.seq else now
            # Never after `now`: a world running behind the wall clock latches it in this step.
            at = min(max(at, self.node.inbox.delivered_at(key, cmd.seq) or 0.0), now)
            start = at if cmd.start_ns is None else cmd.start_ns * 1e-9
            inputs = np.asarray([cmd.u, *cmd.then], dtype=float)
            self.world.schedule_command(i, inputs, start, h, cmd.valid_until_ns * 1e-9, at)
            self.landed[i] = (cmd.seq, max(round(at * 1e9) - cmd.stamp_ns, 0))

    def latch_commands(self, now: float, upto: Mapping[str, int] | None = None) -> None:
        """Take each agent's newest command delivered by `now` (and announced, sim clock)."""
        for i in self.world.agent_ids:
            key = self.keys.cmd(i)
            cmd = self.node.visible(key, upto, now)
            if isinstance(cmd, Command):
                self.world.set_command(i, np.asarray(cmd.u), cmd.valid_until_ns * 1e-9)


def subscribe_inputs(node: Port, sim: bool = False, vehicles: bool = False) -> None:
    """What the world reads (declared in swarm_runtime.nodes.WORLD): every agent's command and
    hull; under the sim clock first the members' acks, with the agents' own vehicles first
    their states."""
    modes = ([SIM] if sim else []) + ([VEHICLES] if vehicles else [])
    subscribe_declared(node, WORLD, modes)
