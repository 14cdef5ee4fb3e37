"""`swarm launch`: resolve the scenario, start every process, follow the run, print its table.

The launcher (swarm_runtime.launcher) owns the processes; this module adds what a user sees: the
explicit scenario written to the run folder, a live progress bar, the metrics computed from the
bus traffic by the same analyzer `swarm analyze` uses, and the exit code
(0 success, 1 failed mission, 2 bad input, 3 runtime fault).
"""

from __future__ import annotations

import math
import os
import shlex
import socket
import sys
import time
from pathlib import Path

import msgspec
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn

from swarm_runtime.config.scenario import Scenario, ScenarioError, to_toml
from swarm_runtime.keys import Keys, new_run_id, validate_run_id
from swarm_runtime.launch_plan import DEFAULT_MAVLINK_URL, VEHICLE_MODES, LaunchPlan
from swarm_runtime.launcher import Launcher, LaunchOutcome
from swarm_runtime.launcher import Progress as RunProgress
from swarm_runtime.metrics import Metrics
from swarm_runtime.nodes import AGENT, RECORDER, TUBE, VEHICLE, WORLD
from swarm_runtime.priority import range_problem, realtime_problem
from swarm_runtime.validate import Guard
from tools.analyze import RunAnalyzer
from tools.report import metrics_table
from tube_service.layout import explicit_scenario

EXIT_OK, EXIT_MISSION, EXIT_BAD_INPUT, EXIT_FAULT = 0, 1, 2, 3

# The module each process kind runs (`python -m MODULE`; kinds: swarm_runtime.nodes): handed to
# the launcher, which lives in the base layer and so names no module above it.
ENTRIES: dict[str, str] = {
    RECORDER.kind: "swarm_runtime.recorder",
    TUBE.kind: "tube_service",
    VEHICLE.kind: "tools.mavlink_vehicle",
    AGENT.kind: "agents",
    WORLD.kind: "swarm_runtime.world_node",
}


def prepare(
    s: Scenario, run_id: str | None, root: Path = Path("runs")
) -> tuple[str, Path, Scenario]:
    """Run id, run folder with the explicit scenario in it, and that scenario."""
    try:
        run = validate_run_id(run_id) if run_id else new_run_id()
    except ValueError as exc:
        raise ValueError(f"--run: {exc}") from None
    explicit = explicit_scenario(s)
    folder = root / run
    root.mkdir(parents=True, exist_ok=True)
    try:  # never into the folder of a run that ran or is running (its scenario, logs, certs)
        folder.mkdir()
    except FileExistsError:
        raise ValueError(
            f"--run {run}: {folder} exists (a run with this id ran or is running); "
            "choose another --run"
        ) from None
    (folder / "scenario.toml").write_text(to_toml(explicit))
    return run, folder, explicit


LISTEN_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws", "unixsock-stream")


def listen_problem(endpoint: str) -> str:
    """Why the launcher's router cannot listen on `endpoint` (one line), or "" when it can: the
    form PROTO/HOST:PORT, and for TCP a port that is free now."""
    head = f"--listen {endpoint!r}"
    proto, sep, address = endpoint.partition("/")
    address = address.split("#", 1)[0].split("?", 1)[0]
    if not sep or proto not in LISTEN_PROTOCOLS or not address:
        return f"{head}: want PROTO/HOST:PORT with PROTO one of {', '.join(LISTEN_PROTOCOLS)}"
    if proto == "unixsock-stream":
        return ""
    host, colon, port_text = address.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not colon or not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        return f"{head}: want HOST:PORT with a port in 0..65535, e.g. tcp/127.0.0.1:7447"
    try:
        infos = socket.getaddrinfo(host, int(port_text), type=socket.SOCK_STREAM)
    except (OSError, UnicodeError) as exc:
        return f"{head}: unknown host {host!r} ({exc})"
    if proto in ("tcp", "tls", "ws") and int(port_text) != 0:
        family, kind, _, _, where = infos[0]
        with socket.socket(family, kind) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(where)
            except OSError as exc:
                return f"{head}: cannot listen there: {exc.strerror or exc}"
    return ""


def out_problem(log: Path) -> str:
    """Why the log cannot be written at `log` (one line), or "" when it can: checked before
    anything starts (the recorder would only fail once the run is under way)."""
    if log.exists():
        return f"--out {log}: exists; choose another --out"
    folder = next((p for p in log.parents if p.exists()), None)
    if folder is not None and not folder.is_dir():
        return f"--out {log}: cannot write there: {folder} is not a folder"
    try:
        log.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except OSError as exc:
        return f"--out {log}: cannot write there: {exc.strerror or exc}"
    os.close(fd)
    log.unlink()
    return ""


def input_problem(
    s: Scenario,
    listen: tuple[str, ...],
    external_agents: tuple[int, ...],
    timeout: float,
    out: str | None,
) -> str:
    """The launch's own bad input, before anything is created or started (one line naming the
    option), or ""."""
    if not math.isfinite(timeout) or timeout <= 0:
        return f"--timeout: must be a finite number of seconds > 0, not {timeout!r}"
    n = s.swarm.agents
    for i in external_agents:
        if not 0 <= i < n:
            return f"--external-agent {i}: not an agent of this swarm (ids 0..{n - 1})"
    for endpoint in listen:
        if problem := listen_problem(endpoint):
            return problem
    if out is not None:
        return out_problem(Path(out))
    return ""


def real_time_line(analyzer: RunAnalyzer) -> str:
    """Wall clock: the state-to-command latency, the commands that landed after their start,
    and what the agents did about it (agents.lead); "" under the sim clock."""
    lat, budget = analyzer.latency or {}, analyzer.budget
    if not lat.get("n"):
        return ""
    line = (
        f"real time: state to command p50 {float(lat['p50_ms']):.0f} ms, "
        f"p99 {float(lat['p99_ms']):.0f} ms; {int(lat.get('late_commands', 0))} of "
        f"{int(lat['n'])} commands landed after their start"
    )
    if "late_p99_ms" in lat:
        line += f" (p99 {float(lat['late_p99_ms']):.0f} ms late)"
    if float(lat.get("clock_held_s", 0.0)) > 0.0:
        line += f"; clock held {float(lat['clock_held_s']):.1f} s for the hulls"
    if budget is not None:
        line += f"; lead up to {budget['max_lead_ms']:.0f} ms"
        if budget["min_speed_share"] < 1.0:
            line += f", slowed to {100 * budget['min_speed_share']:.0f} % of v_max"
    missed = analyzer.deadlines_missed
    return line + (f"; {missed} planning deadlines missed" if missed else "")


def summary_json(
    m: Metrics, outcome: LaunchOutcome, log: Path | None, analyzer: RunAnalyzer
) -> dict[str, object]:
    out = msgspec.to_builtins(m)
    out.update(
        state_to_cmd=analyzer.latency,
        deadlines_missed=analyzer.deadlines_missed,
        budget=analyzer.budget,
        ended=outcome.reason,
        died=outcome.died,
        wall_s=round(outcome.wall_s, 3),
        startup_s=round(outcome.startup_s, 3),
        realtime_factor=round(m.t_end_s / max(outcome.wall_s - outcome.startup_s, 1e-9), 3),
        log=str(log) if log else None,
        transport=outcome.transport,
        log_complete=not outcome.log_problem,
        log_problem=outcome.log_problem or None,
        rejected=rejected_messages(outcome, analyzer),
        rejoined=outcome.rejoined,
    )
    return out


def rejected_messages(outcome: LaunchOutcome, analyzer: RunAnalyzer) -> dict[str, dict[str, int]]:
    """Messages refused per process, per "<key> <reason>" (swarm_runtime.validate): each
    child's last "rejected" event, the launcher's own and its analyzer's."""
    out = {name: dict(v) for name, v in outcome.rejected_msgs.items()}
    head = analyzer.keys.prefix + "/"
    mine = out.setdefault("launcher", {})
    for (key, kind), n in analyzer.rejections.by_kind.items():
        tag = f"{key.removeprefix(head)} {kind}"
        mine[tag] = max(mine.get(tag, 0), n)
    return {name: dict(sorted(v.items())) for name, v in sorted(out.items()) if v}


def launch_run(
    s: Scenario,
    *,
    clock: str,
    record: bool,
    out: str | None,
    listen: tuple[str, ...],
    external_agents: tuple[int, ...] = (),
    run_id: str | None,
    timeout: float,
    as_json: bool,
    console: Console,
    errors: Console,
    vehicles: str = "world",
    mavlink_url: str | None = None,
    rt_priority: int = 0,
    insecure: bool = False,
    foxglove: int | None = None,
) -> int:
    problem = vehicles_problem(vehicles, clock, mavlink_url) or realtime_problem_for(
        rt_priority, clock
    )
    problem = problem or input_problem(s, listen, external_agents, timeout, out if record else None)
    problem = problem or foxglove_problem(foxglove, record)
    if problem:
        errors.print(f"[red]error:[/] {escape(problem)}", highlight=False, soft_wrap=True)
        return EXIT_BAD_INPUT
    try:
        run, folder, explicit = prepare(s, run_id)
    except (ScenarioError, ValueError) as exc:
        errors.print(f"[red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return EXIT_BAD_INPUT
    log = (Path(out) if out else Path("runs") / f"{run}.mcap") if record else None
    if log is not None and log.exists():
        errors.print(
            f"[red]error:[/] {escape(str(log))} exists; choose another --out", highlight=False
        )
        return EXIT_BAD_INPUT
    plan = LaunchPlan(
        run_id=run,
        scenario_path=folder / "scenario.toml",
        agents=explicit.swarm.agents,
        entries=ENTRIES,
        clock=clock,
        listen=listen,
        record=log,
        timeout_s=timeout,
        command_line=shlex.join(sys.argv),
        faults=fault_profile(explicit),
        external_agents=tuple(external_agents),
        run_dir=folder,
        phase_step_s=explicit.planner.h / explicit.swarm.agents,
        vehicles=vehicles,
        mavlink_url=mavlink_url or DEFAULT_MAVLINK_URL,
        vehicle_starts=vehicle_starts(explicit) if vehicles == "mavlink-sim" else (),
        vehicle_limits=(explicit.planner.v_max, explicit.planner.a_max),
        rt_priority=rt_priority,
        secure=not insecure,
        recorder_args=("--foxglove", str(foxglove)) if foxglove is not None else (),
    )
    keys = Keys(run)
    analyzer = RunAnalyzer(explicit, keys, guard=Guard.for_scenario(explicit, clock, keys))
    outcome = _run_with_progress(plan, analyzer, explicit, console, quiet=as_json)
    metrics = analyzer.finish()
    if as_json:
        print(msgspec.json.encode(summary_json(metrics, outcome, log, analyzer)).decode())
    else:
        title = f"{escape(explicit.name)}  run {run}  clock {clock}"
        console.print(metrics_table(metrics, title=title))
        _report(outcome, metrics, log, folder, console, analyzer)
    if outcome.reason in ("child-died", "start-failed", "timeout") or outcome.log_problem:
        return EXIT_FAULT
    if outcome.reason == "interrupted":
        return 130
    return EXIT_OK if metrics.success else EXIT_MISSION


def foxglove_problem(port: int | None, record: bool) -> str:
    """Why `--foxglove PORT` cannot be served (one line), or "" when it can (or is off)."""
    if port is None:
        return ""
    if not 0 <= port <= 65535:
        return f"--foxglove {port}: a port is 0-65535 (0: any free one)"
    if not record:
        return "--foxglove needs the recorder, which serves the live view: drop --no-record"
    return ""


def fault_profile(s: Scenario) -> str:
    """The run's injected faults as the log's metadata records them: the scenario's [faults]
    with the --latency/--jitter/--drop shorthand already layered in, as JSON ("" for none)."""
    return "" if s.faults.empty else msgspec.json.encode(s.faults).decode()


def realtime_problem_for(rt_priority: int, clock: str, headroom: int = 1) -> str:
    """Why --rt-priority cannot be honoured here (one line), or "" when it can (or is off).
    `headroom`: levels above it that are needed too (a launch's carriers run one above)."""
    if not rt_priority:
        return ""
    if clock != "wall":
        return "--rt-priority needs --clock wall: a sim-clock run never sleeps and would starve"
    return range_problem(rt_priority, headroom) or realtime_problem(rt_priority + headroom)


def vehicles_problem(vehicles: str, clock: str, mavlink_url: str | None) -> str:
    """Why this vehicle choice cannot run (one line), or "" when it can."""
    if vehicles not in VEHICLE_MODES:
        return f"--vehicles must be one of {', '.join(VEHICLE_MODES)}, not {vehicles!r}"
    if vehicles != "world" and clock != "wall":
        return f"--vehicles {vehicles} needs --clock wall: MAVLink vehicles fly in real time"
    if mavlink_url is not None and vehicles != "mavlink":
        return "--mavlink-url applies only to --vehicles mavlink"
    if mavlink_url is not None:
        try:
            mavlink_url.format(port=14540, id=0, sysid=1)
        except (KeyError, IndexError, ValueError) as exc:
            return f"--mavlink-url {mavlink_url!r}: use only {{port}}, {{id}} and {{sysid}} ({exc})"
    return ""


def vehicle_starts(s: Scenario) -> tuple[tuple[float, float, float], ...]:
    """Agent i's start position (ENU) of an explicit scenario, in agent order."""
    starts = {a.id: a.start for a in s.agents if a.start is not None}
    return tuple(tuple(float(c) for c in starts[i]) for i in range(s.swarm.agents))  # type: ignore[misc]


def _run_with_progress(
    plan: LaunchPlan, analyzer: RunAnalyzer, s: Scenario, console: Console, quiet: bool
) -> LaunchOutcome:
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("t {task.fields[sim]:6.1f} s  arrived {task.fields[arrived]}/{task.fields[n]}"),
        TextColumn("rtf {task.fields[rtf]:5.1f}"),
    )
    started = time.monotonic()
    with Progress(*columns, console=console, transient=True, disable=quiet) as bar:
        task = bar.add_task(
            escape(s.name), total=s.run.duration, sim=0.0, arrived=0, n=s.swarm.agents, rtf=0.0
        )

        def on_progress(p: RunProgress) -> None:
            rtf = p.sim_time_s / max(time.monotonic() - started, 1e-9)
            bar.update(task, completed=p.sim_time_s, sim=p.sim_time_s, arrived=p.arrived, rtf=rtf)

        return Launcher(plan, on_message=analyzer.feed, on_progress=on_progress).run()


def _report(
    outcome: LaunchOutcome,
    m: Metrics,
    log: Path | None,
    folder: Path,
    console: Console,
    analyzer: RunAnalyzer,
) -> None:
    console.print(
        f"ended: {outcome.reason}   wall {outcome.wall_s:.1f} s "
        f"(start-up {outcome.startup_s:.1f} s)"
    )
    if line := real_time_line(analyzer):
        console.print(line)
    if outcome.transport == "insecure":
        console.print(
            "[yellow]transport: INSECURE[/] (--insecure): plain tcp, no authentication and no "
            "access control; anyone who reached the router could have steered the swarm"
        )
    elif outcome.transport:
        console.print(
            f"transport: tls, mutual, one certificate per process ({folder}/certs), "
            "access control by certificate"
        )
    for name, code in sorted(outcome.died.items()):
        console.print(
            f"[red]process {name} died[/] with exit code {code}; see {folder}/logs/{name}.log"
        )
    for name in outcome.rejoined:
        console.print(f"process {name} was frozen and rejoined the run")
    for name, counts in sorted(outcome.rejected_msgs.items()):
        console.print(
            f"[yellow]{name} rejected {sum(counts.values())} messages[/]: "
            + ", ".join(f"{k} x{n}" for k, n in sorted(counts.items())[:5])
        )
    if log is not None:
        if outcome.log_problem:
            problem = escape(f"log: {log} is incomplete: {outcome.log_problem}")
            console.print(f"[red]{problem}[/]")
        else:
            console.print(f"log: {escape(str(log))}")
