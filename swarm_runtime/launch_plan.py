"""What a launch starts: every child process, its name, its argv, in spawn order (`LaunchPlan`).

Plain data and pure functions of it (no process is started here: swarm_runtime.launcher does
that). It names no module above the base layer: which children there are, in which order and
under which names comes from their declarations (swarm_runtime.nodes.CHILDREN), and the module
each kind runs from the entry table the caller passes in (`LaunchPlan.entries`,
tools.launch.ENTRIES). The arguments are the process mains' (swarm_runtime.node.base_parser and
each main's own).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from swarm_runtime.nodes import AGENT, CHILDREN, RECORDER, TUBE, VEHICLE, WORLD, NodeDecl
from swarm_runtime.ports import free_udp_port
from swarm_runtime.priority import range_problem
from swarm_runtime.security import TlsFiles

VEHICLE_MODES = ("world", "mavlink-sim", "mavlink")
# The PX4 multi-vehicle SITL convention (agents.vehicles.mavlink_bridge.DEFAULT_URL_TEMPLATE):
# agent i talks to the vehicle listening on UDP 14540 + i.
DEFAULT_MAVLINK_URL = "udpout:127.0.0.1:{port}"


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    argv: list[str]
    link_url: str | None = None  # a vehicle's: the URL its agent connects to


@dataclass(frozen=True)
class LaunchPlan:
    run_id: str
    scenario_path: Path  # explicit, resolved scenario (every agent's start and exit)
    agents: int
    entries: Mapping[str, str]  # process kind (swarm_runtime.nodes) -> the module it runs
    clock: str = "sim"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    record: Path | None = None
    timeout_s: float = 600.0  # wall-clock limit of the whole run
    lease_ms: int = 1000
    command_line: str = ""
    faults: str = ""
    external_agents: tuple[int, ...] = ()  # not spawned: they join by hand (`swarm agent`)
    extra_world_args: tuple[str, ...] = ()
    recorder_args: tuple[str, ...] = ()  # e.g. the live view's --foxglove PORT
    run_dir: Path | None = None  # launch.json (endpoints, pids) and logs/ (children's stderr)
    # Wall clock: agent i's timer starts i x this late, so the agents' planning steps (and their
    # solves on few cores) spread over the period instead of all landing on one measurement.
    phase_step_s: float = 0.0
    # Who flies the agents: the world's plants ("world"), MAVLink point-mass vehicles spawned
    # here ("mavlink-sim"), or MAVLink vehicles already running at `mavlink_url` ("mavlink").
    vehicles: str = "world"
    mavlink_url: str = DEFAULT_MAVLINK_URL  # template: {port} = 14540 + i, {id} = i, {sysid}
    vehicle_starts: tuple[tuple[float, float, float], ...] = ()  # mavlink-sim: agent i's start
    vehicle_limits: tuple[float, float] = (1.0, 2.0)  # mavlink-sim: v_max, a_max
    # Wall clock: the state-to-command path under SCHED_RR (swarm_runtime.priority): the agents
    # at this priority, the message carriers (router, world, vehicles) one above it, the rest at
    # normal priority; 0: all normal.
    rt_priority: int = 0
    # Mutual TLS with a per-run CA and access control by certificate (swarm_runtime.security);
    # False (`swarm launch --insecure`): plain tcp, anyone who reaches the router may do anything.
    secure: bool = True

    def __post_init__(self) -> None:
        if self.vehicles not in VEHICLE_MODES:
            raise ValueError(f"vehicles must be one of {', '.join(VEHICLE_MODES)}")
        if self.vehicles != "world" and self.clock != "wall":
            raise ValueError(
                f"--vehicles {self.vehicles} needs --clock wall (MAVLink is real time)"
            )
        if self.vehicles == "mavlink-sim" and len(self.vehicle_starts) != self.agents:
            raise ValueError("mavlink-sim needs a start position for every agent")
        if self.rt_priority and self.clock != "wall":
            raise ValueError("--rt-priority needs --clock wall (a sim-clock run never sleeps)")
        if self.rt_priority and (problem := range_problem(self.rt_priority, headroom=1)):
            raise ValueError(problem)

    @property
    def mavlink(self) -> bool:
        return self.vehicles != "world"

    def common(self, endpoint: str) -> list[str]:
        return [
            "--run", self.run_id, "--connect", endpoint, "--scenario", str(self.scenario_path),
            "--clock", self.clock, "--lease-ms", str(self.lease_ms),
        ]  # fmt: skip

    @property
    def carrier_priority(self) -> int:
        """The router's, the world's and the vehicles' priority: above the agents', so a message
        in flight never waits behind a solve (they do little per message; a solve takes ms)."""
        return self.rt_priority + 1 if self.rt_priority else 0

    def realtime(self, carrier: bool) -> list[str]:
        """Arguments of a process on the state-to-command path."""
        priority = self.carrier_priority if carrier else self.rt_priority
        return ["--rt-priority", str(priority)] if priority else []

    def bus_members(self) -> list[str]:
        """Every process that joins the bus, hand-joined agents included (each gets a
        certificate); vehicles speak MAVLink only."""
        kinds = [d for d in CHILDREN if d.on_bus and (d is not RECORDER or self.record is not None)]
        return [name for d in kinds for name in d.names(self.agents)]

    def processes(
        self, endpoint: str, credentials: dict[str, TlsFiles] | None = None
    ) -> list[ProcessSpec]:
        """Every process to spawn; with `credentials` (name -> its TLS files) each bus member
        is given its own."""
        specs = self._processes(endpoint)
        for spec in specs:
            if credentials and spec.name in credentials:
                spec.argv.extend(credentials[spec.name].argv())
        return specs

    def run_module(self, decl: NodeDecl) -> list[str]:
        """`python -m MODULE` of a process kind, from the entry table."""
        if decl.kind not in self.entries:
            raise ValueError(f"no module for process kind {decl.kind!r} in the entry table")
        return [sys.executable, "-m", self.entries[decl.kind]]

    def _processes(self, endpoint: str) -> list[ProcessSpec]:
        """The children in their declared spawn order (swarm_runtime.nodes.CHILDREN)."""
        common = self.common(endpoint)
        urls = self.vehicle_urls()
        build = {
            RECORDER.kind: lambda: self._recorder(common),
            TUBE.kind: lambda: [ProcessSpec(TUBE.name, [*self.run_module(TUBE), *common])],
            VEHICLE.kind: lambda: self._vehicles(urls),
            AGENT.kind: lambda: self._agents(common, urls),
            WORLD.kind: lambda: [ProcessSpec(WORLD.name, self._world(common))],
        }
        return [spec for decl in CHILDREN for spec in build[decl.kind]()]

    def _recorder(self, common: list[str]) -> list[ProcessSpec]:
        if self.record is None:
            return []
        argv = [*self.run_module(RECORDER), *common, "--out", str(self.record),
                "--command-line", self.command_line, "--faults", self.faults,
                *self.recorder_args]  # fmt: skip
        return [ProcessSpec(RECORDER.name, argv)]

    def _agents(self, common: list[str], urls: dict[int, str]) -> list[ProcessSpec]:
        specs: list[ProcessSpec] = []
        for i in (i for i in range(self.agents) if i not in self.external_agents):
            extra = ["--vehicle-url", urls[i]] if self.mavlink else []
            extra += self.realtime(carrier=False)
            if self.clock == "wall" and self.phase_step_s > 0:
                extra += ["--phase", f"{i * self.phase_step_s:.6f}"]
            argv = [*self.run_module(AGENT), *common, "--id", str(i), *extra]
            specs.append(ProcessSpec(AGENT.process(i), argv))
        return specs

    def _world(self, common: list[str]) -> list[str]:
        extra = [*self.extra_world_args, *self.realtime(carrier=True)]
        if self.record is not None:
            extra += ["--wait-for", RECORDER.name]
        if self.mavlink:
            extra += ["--vehicles", "external"]
        return [*self.run_module(WORLD), *common, *extra]

    def vehicle_urls(self) -> dict[int, str]:
        """Each agent's MAVLink URL; with mavlink-sim a fresh loopback UDP port per agent
        (hand-joined agents included: they need a vehicle too)."""
        if self.vehicles == "mavlink":
            return {i: self.mavlink_url for i in range(self.agents)}  # the agent fills it in
        if self.vehicles != "mavlink-sim":
            return {}
        return {i: f"udpout:127.0.0.1:{free_udp_port()}" for i in range(len(self.vehicle_starts))}

    def _vehicles(self, urls: dict[int, str]) -> list[ProcessSpec]:
        """mavlink-sim: one vehicle process per agent on its agent's port, system id i + 1,
        starting where the scenario starts agent i."""
        if self.vehicles != "mavlink-sim":
            return []
        v_max, a_max = self.vehicle_limits
        specs: list[ProcessSpec] = []
        for i, start in enumerate(self.vehicle_starts):
            port = urls[i].rsplit(":", 1)[1]
            argv = [
                *self.run_module(VEHICLE), "--url", f"udpin:127.0.0.1:{port}",
                "--id", str(i + 1), "--start=" + ",".join(repr(float(c)) for c in start),
                "--v-max", repr(float(v_max)), "--a-max", repr(float(a_max)), "--exit-with-parent",
                *self.realtime(carrier=True),
            ]  # fmt: skip
            specs.append(ProcessSpec(VEHICLE.process(i), argv, link_url=urls[i]))
        return specs
