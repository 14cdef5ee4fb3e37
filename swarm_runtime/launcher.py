"""The launcher: spawns a run's processes, watches them, stops them all, leaves no orphan.

It opens the hub of the bus (a Zenoh router on a loopback port), starts the recorder, the world,
the tube service and one process per agent (`python -m ...`, spawned with subprocess, never
forked), with `vehicles="mavlink-sim"` also one MAVLink point-mass vehicle per agent before the
agents, follows the run on the bus, and stops everything when the world says the run finished,
on timeout, on Ctrl-C/SIGTERM, or when a child dies unexpectedly. Children also watch their
parent and exit if it disappears, so even a SIGKILLed launcher leaves no orphan for long.
What it starts, with which arguments, is the plan's (swarm_runtime.launch_plan.LaunchPlan): the
launcher carries it out, with the bus, the processes and their faults.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from swarm_runtime.bus import Bus, Shutdown, exit_on_signals
from swarm_runtime.bus_config import BusConfig
from swarm_runtime.config.faults import ProcessEvent
from swarm_runtime.config.scenario import resolve
from swarm_runtime.keys import Keys
from swarm_runtime.launch_plan import LaunchPlan, ProcessSpec
from swarm_runtime.messages import AgentState, ClockTick, Event, Rejections
from swarm_runtime.nodes import LAUNCHER
from swarm_runtime.priority import set_normal, set_realtime
from swarm_runtime.security import (
    TlsFiles,
    access_control,
    run_credentials,
    secure_endpoint,
)
from swarm_runtime.threads import child_environment
from swarm_runtime.validate import Guard, count

STOP_GRACE_S = 5.0
# Without these the run cannot go on; an agent, the tube service or the recorder that dies is
# reported and the swarm flies on (the world drops a dead agent from the lock-step barrier).
FATAL = frozenset({"world"})


@dataclass
class LaunchOutcome:
    reason: str  # "finished" | "timeout" | "interrupted" | "child-died" | "start-failed"
    finished: Event | None = None
    died: dict[str, int] = field(default_factory=dict)  # unexpected exits: name -> code
    faulted: dict[str, str] = field(default_factory=dict)  # injected process faults: name -> what
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    startup_s: float = 0.0
    rejected: int = 0
    # "tls" (mutual TLS, access control by certificate) or "insecure" (plain tcp, --insecure)
    transport: str = ""
    # Messages refused by each process ("rejected" events, and the launcher's own), per
    # "<key> <reason>" (swarm_runtime.validate).
    rejected_msgs: dict[str, dict[str, int]] = field(default_factory=dict)
    log_problem: str = ""  # why the log is incomplete ("disk full"), "" when it is not
    rejoined: list[str] = field(default_factory=list)  # processes that came back (frozen)


class ProcessFaults:
    """The scenario's process events as the launcher carries them out.

    Under the sim clock processes kill and freeze themselves at tick times (swarm_runtime.node.
    run_lockstep) and the launcher only respawns restarted ones; under the wall clock it sends
    the signals itself when the run time (the world's newest stamp) reaches each event.
    """

    def __init__(self, events: Sequence[ProcessEvent], h: float) -> None:
        self.events = sorted(events, key=lambda e: e.at)
        self.h = h
        self.done: dict[str, str] = {}
        self._fired: set[tuple[int, str, str]] = set()
        self._known: list[str] = []  # the launch's process names (set once they are spawned)

    def caused(self, name: str, t: float) -> bool:
        """Whether the death of `name` around run time t is an injected kill or restart."""
        hit = any(
            e.applies_to(name) and e.action in ("kill", "restart") and e.at <= t + 2 * self.h
            for e in self.events
        )
        if hit:
            self.done[name] = "killed"
        return hit

    def due(self, t: float, wall: bool) -> list[tuple[str, str]]:
        out: list[tuple[str, str]] = []
        for idx, e in enumerate(self.events):
            for name in self._names(e):
                if wall:
                    if e.at <= t and self._once(idx, name, "start"):
                        out.append(("kill" if e.action != "freeze" else "stop", name))
                    if e.action == "freeze" and e.ends_at <= t and self._once(idx, name, "end"):
                        out.append(("cont", name))
                if (
                    e.action == "restart"
                    and e.ends_at - self.h <= t + 1e-9
                    and name in self.done
                    and self._once(idx, name, "respawn")
                ):
                    self.done[name] = "restarted"
                    out.append(("respawn", name))
        return out

    def _names(self, e: ProcessEvent) -> list[str]:
        return sorted(n for n in self._known if e.applies_to(n))

    def know(self, names: Sequence[str]) -> None:
        self._known = list(names)

    def _once(self, idx: int, name: str, what: str) -> bool:
        key = (idx, name, what)
        if key in self._fired:
            return False
        self._fired.add(key)
        return True


@dataclass
class Progress:
    sim_time_s: float = 0.0
    arrived: int = 0
    wall_s: float = 0.0


class Launcher:
    """Run one plan; `run()` returns how it ended. Always stops every child it started."""

    def __init__(
        self,
        plan: LaunchPlan,
        on_message: Callable[[str, bytes], None] | None = None,
        on_progress: Callable[[Progress], None] | None = None,
    ) -> None:
        self.plan = plan
        self.keys = Keys(plan.run_id)
        self.on_message = on_message
        self.on_progress = on_progress
        self.children: dict[str, subprocess.Popen[bytes]] = {}
        self.endpoint = ""
        self.endpoints: list[str] = []
        self.specs: dict[str, ProcessSpec] = {}
        scenario = resolve(plan.scenario_path)
        self.faults = ProcessFaults(scenario.faults.events, scenario.planner.h)
        self.guard = Guard.for_scenario(scenario, plan.clock, self.keys)
        self.rejected_msgs: dict[str, dict[str, int]] = {}
        self.log_problem = ""
        self.rejoined: list[str] = []
        self.expected_exit: set[str] = set()
        self.vehicle_urls: dict[int, str] = {}  # agent id -> its MAVLink URL (mavlink modes)
        self._log_files: list[object] = []
        self.credentials: dict[str, TlsFiles] = {}  # secure: every bus member's TLS files
        self.certs_dir: Path | None = None
        self._temp_certs = False

    def run(self) -> LaunchOutcome:
        exit_on_signals()
        t0 = time.monotonic()
        outcome = LaunchOutcome(reason="start-failed")
        try:
            hub = self._hub_config()
            with self._open_hub(hub) as bus:
                self.endpoints = bus.locators()
                self.endpoint = self.endpoints[0]
                bus.serve(self.keys.scenario(), self.plan.scenario_path.read_bytes())
                bus.liveliness_token(self.keys.alive("launcher"))
                (everything,) = LAUNCHER.inputs  # raw: the caller's analyzer reads it all
                sub = bus.subscribe(everything.key(self.keys), capacity=1 << 16, fifo=True)
                self._spawn_all()
                self.faults.know(list(self.specs))
                self._write_launch_file()
                outcome = self._watch(sub, t0)
        except Shutdown:
            outcome = LaunchOutcome(reason="interrupted")
        except KeyboardInterrupt:
            outcome = LaunchOutcome(reason="interrupted")
        finally:
            self.stop_all()
        outcome.wall_s = time.monotonic() - t0
        outcome.transport = "tls" if self.plan.secure else "insecure"
        return outcome

    def _hub_config(self) -> BusConfig:
        """Insecure: a router on the plan's endpoints. Secure: a per-run CA and certificates
        under runs/<run>/certs (keys 0600), the router on tls/ only, verifying every client's
        certificate, and access control that gives each certificate's common name only what
        that process does."""
        plan = self.plan
        if not plan.secure:
            return BusConfig.hub(plan.listen, lease_ms=plan.lease_ms)
        if plan.run_dir is not None:
            self.certs_dir = plan.run_dir / "certs"
        else:
            self.certs_dir = Path(tempfile.mkdtemp(prefix=f"swarm-{plan.run_id}-certs-"))
            self._temp_certs = True
        listen = tuple(secure_endpoint(e) for e in plan.listen)
        members = plan.bus_members()
        router, self.credentials = run_credentials(self.certs_dir, members, listen)
        rules = access_control(self.keys, members, mavlink=plan.mavlink)
        return BusConfig.hub(
            listen, lease_ms=plan.lease_ms, tls=(router.ca, router.cert, router.key),
            access_control=json.dumps(rules),
        )  # fmt: skip

    def _open_hub(self, hub: BusConfig) -> Bus:
        """The router's threads real-time, this thread (analysis, progress) and the children it
        spawns normal: the session's threads are created as it opens and inherit the policy of
        the thread that opens it, so the main thread holds the priority only while it does."""
        if not self.plan.rt_priority:
            return Bus(hub, "launcher")
        set_realtime(self.plan.carrier_priority)
        try:
            return Bus(hub, "launcher")
        finally:
            set_normal()

    # -- processes -------------------------------------------------------------------------------

    def _write_launch_file(self) -> None:
        """launch.json in the run folder: where to join the run, and who is running."""
        if self.plan.run_dir is None:
            return
        info = {
            "run": self.plan.run_id,
            "endpoints": self.endpoints,
            "pids": {name: proc.pid for name, proc in self.children.items()},
            "launcher_pid": os.getpid(),
            "secure": self.plan.secure,
            "certs": str(self.certs_dir) if self.certs_dir and self.plan.run_dir else None,
            "vehicles": self.plan.vehicles,
            "vehicle_urls": {str(i): url for i, url in sorted(self.vehicle_urls.items())},
        }
        (self.plan.run_dir / "launch.json").write_text(json.dumps(info, indent=2))

    def _spawn_all(self) -> None:
        specs = self.plan.processes(self.endpoint, self.credentials)
        # Every agent's vehicle, hand-joined agents' included (they are told where theirs is).
        self.vehicle_urls = {
            int(spec.name.split("-")[1]): spec.argv[spec.argv.index("--vehicle-url") + 1]
            for spec in specs
            if spec.name.startswith("agent-") and "--vehicle-url" in spec.argv
        }
        self.vehicle_urls.update(
            (int(spec.name.split("-")[1]), spec.link_url)
            for spec in specs
            if spec.name.startswith("vehicle-") and spec.link_url is not None
        )
        for spec in specs:
            self.specs[spec.name] = spec
            self.spawn(spec)

    def spawn(self, spec: ProcessSpec) -> None:
        stderr = None
        if self.plan.run_dir is not None:
            logs = self.plan.run_dir / "logs"
            logs.mkdir(parents=True, exist_ok=True)
            stderr = open(logs / f"{spec.name}.log", "wb")  # noqa: SIM115
            self._log_files.append(stderr)
        env = child_environment(dict(os.environ, PYTHONUNBUFFERED="1"))
        self.children[spec.name] = subprocess.Popen(  # spawned (posix_spawn/vfork+exec), no fork
            spec.argv, env=env, stdin=subprocess.DEVNULL, stderr=stderr
        )

    def stop_all(self) -> None:
        """SIGTERM every child (the recorder last, so it sees everything), then SIGKILL."""
        order = sorted(self.children, key=lambda n: n == "recorder")
        for name in order:
            if name == "recorder":  # it takes what is still on its way until the bus is quiet
                self._wait_exit([c for n, c in self.children.items() if n != "recorder"])
            self._terminate(self.children[name])
        self._wait_exit(list(self.children.values()))
        for proc in self.children.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        for f in self._log_files:
            f.close()  # type: ignore[attr-defined]
        if self._temp_certs and self.certs_dir is not None:
            shutil.rmtree(self.certs_dir, ignore_errors=True)  # no run folder to keep them in

    @staticmethod
    def _terminate(proc: subprocess.Popen[bytes]) -> None:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)

    @staticmethod
    def _wait_exit(procs: list[subprocess.Popen[bytes]], timeout: float = STOP_GRACE_S) -> None:
        deadline = time.monotonic() + timeout
        for proc in procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    # -- watching --------------------------------------------------------------------------------

    def _watch(self, sub: object, t0: float) -> LaunchOutcome:
        progress = Progress()
        rejections = Rejections()
        self.rejections = rejections
        first_tick_at: float | None = None
        clock_key, event_key = self.keys.clock(), self.keys.event()
        last_report = 0.0
        deaths: dict[str, int] = {}
        guard = self.guard

        def admitted(key: str, msg: object) -> bool:
            if msg is None:
                return False
            reason = guard.admit(key, msg)  # type: ignore[arg-type]
            if reason is not None:
                count(rejections, key, reason)
            return reason is None

        while True:
            for key, data in sub.drain():  # type: ignore[attr-defined]
                if self.on_message is not None:
                    self.on_message(key, data)
                if key == clock_key:
                    tick = rejections.decode(key, ClockTick, data)
                    if tick is not None and admitted(key, tick):
                        progress.sim_time_s = tick.t_ns * 1e-9
                        first_tick_at = first_tick_at or time.monotonic()
                elif key.endswith("/truth") and self.plan.clock == "wall":
                    state = rejections.decode(key, AgentState, data)
                    if state is not None and admitted(key, state):
                        progress.sim_time_s = max(progress.sim_time_s, state.stamp_ns * 1e-9)
                        first_tick_at = first_tick_at or time.monotonic()
                elif key == event_key or key.startswith(event_key + "/"):
                    # event: the world's, the run's; event/<name>: another process's own (the
                    # run's access control lets no one else put on the world's key).
                    ev = rejections.decode(key, Event, data)
                    if ev is None or not admitted(key, ev):
                        continue
                    world = (
                        key == event_key
                        and ev.source == "world"
                        and ev.session == guard.world_session
                    )
                    if ev.kind == "arrived" and world:
                        progress.arrived += 1
                    elif ev.kind == "finished" and world:
                        out = self._outcome("finished", ev, progress, t0, first_tick_at)
                        out.died, out.faulted = deaths, dict(self.faults.done)
                        return self._reported(out)
                    else:
                        self._on_event(ev)
            self._apply_process_faults(progress.sim_time_s)
            for name, code in self._dead_children().items():
                self.expected_exit.add(name)  # report once
                if self.faults.caused(name, progress.sim_time_s):
                    continue
                deaths[name] = code
                if name in FATAL or (self.plan.mavlink and first_tick_at is None):
                    # With MAVLink vehicles the world starts the run clock only once every agent
                    # is connected to its vehicle: a death before that (no vehicle at the URL,
                    # a vehicle that refused offboard) means the run cannot start.
                    started = name in FATAL or first_tick_at is not None
                    reason = "child-died" if started else "start-failed"
                    out = self._outcome(reason, None, progress, t0, first_tick_at)
                    out.died = deaths
                    return self._reported(out)
            now = time.monotonic()
            if now - t0 > self.plan.timeout_s:
                out = self._outcome("timeout", None, progress, t0, first_tick_at)
                return self._reported(out)
            if self.on_progress is not None and now - last_report > 0.1:
                progress.wall_s = now - t0
                self.on_progress(progress)
                last_report = now
            time.sleep(0.002)

    def _on_event(self, ev: Event) -> None:
        """What the launcher reports of other processes' events: their rejected messages, a
        full disk under the log, a frozen process that came back."""
        if ev.kind == "rejected":
            self.rejected_msgs[ev.source] = {
                k: int(v) for k, v in ev.detail.items() if isinstance(v, int)
            }
        elif ev.kind == "disk_full" and ev.source == "recorder":
            self.log_problem = "disk full"
        elif ev.kind == "process.rejoined":
            name = str(ev.detail.get("process", ev.source))
            if name not in self.rejoined:
                self.rejoined.append(name)

    def _reported(self, out: LaunchOutcome) -> LaunchOutcome:
        out.rejected_msgs = dict(self.rejected_msgs)
        rejections = getattr(self, "rejections", None)
        if rejections is not None and rejections.by_kind:
            head = self.keys.prefix + "/"
            out.rejected_msgs["launcher"] = {
                f"{key.removeprefix(head)} {kind}": n
                for (key, kind), n in sorted(rejections.by_kind.items())
            }
        out.rejected = sum(sum(v.values()) for v in out.rejected_msgs.values())
        out.log_problem = self.log_problem
        out.rejoined = list(self.rejoined)
        return out

    def _apply_process_faults(self, t: float) -> None:
        """Wall clock: signal processes at their events' times. Both clocks: respawn restarted
        processes when they are due (under the sim clock the world waits for them)."""
        for action, name in self.faults.due(t, wall=self.plan.clock == "wall"):
            proc = self.children.get(name)
            if action == "respawn":
                self.expected_exit.discard(name)
                self.spawn(self.specs[name])
            elif proc is not None and proc.poll() is None:
                sig = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT}
                proc.send_signal(sig[action])

    def _dead_children(self) -> dict[str, int]:
        return {
            name: code
            for name, proc in self.children.items()
            if (code := proc.poll()) is not None and name not in self.expected_exit
        }

    @staticmethod
    def _outcome(
        reason: str, ev: Event | None, p: Progress, t0: float, first_tick: float | None
    ) -> LaunchOutcome:
        return LaunchOutcome(
            reason=reason,
            finished=ev,
            sim_time_s=p.sim_time_s,
            startup_s=(first_tick - t0) if first_tick else 0.0,
        )
