"""`swarm`: list scenarios, simulate in one process, launch, replay, analyse and plot runs.

Exit codes: 0 success, 1 a failed mission (collision, violation, not all arrived), 2 bad input,
3 a runtime fault. Bad input gets one line on stderr, never a traceback.
"""

from __future__ import annotations

from enum import Enum, IntEnum
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

# What a command needs is imported in the command: `swarm --help` and the log commands load
# neither the scenario machinery nor the planner, the simulation or scipy (BENCHMARKS.md).
if TYPE_CHECKING:
    from swarm_runtime.config import scenario as scenarios

app = typer.Typer(
    name="swarm",
    help="UAV swarms through persistent virtual tubes: dynamic tube-based distributed MPC.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # plain help: rich's help panels import rich.markdown and markdown_it, half of `--help`
    rich_markup_mode=None,
)
scenarios_app = typer.Typer(
    help="List and show the built-in scenarios.",
    invoke_without_command=True,
    rich_markup_mode=None,
)
app.add_typer(scenarios_app, name="scenarios")

console = Console()
errors = Console(stderr=True)


class Exit(IntEnum):
    OK = 0
    MISSION_FAILED = 1
    BAD_INPUT = 2
    RUNTIME_FAULT = 3


class Activation(str, Enum):
    risk = "risk"
    always = "always"


def fail(message: str, code: Exit = Exit.BAD_INPUT) -> typer.Exit:
    # escaped: a message quoting `[[agents]]` or `[geometry]` is text, not rich markup
    errors.print(f"[red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(int(code))


def load_scenario(
    source: str, overrides: list[str] | None = None, **named: Any
) -> scenarios.Scenario:
    """Resolve built-in defaults -> scenario file -> `--set` overrides -> named flags; then lay
    the swarm out in the tube, so that a slot outside it is named with the file too."""
    from swarm_runtime.config import scenario as scenarios
    from tube_service.layout import build_layout

    items = list(overrides or [])
    items += [f"{key}={_toml_literal(value)}" for key, value in named.items() if value is not None]
    try:
        s = scenarios.resolve(source, items)
    except scenarios.ScenarioError as exc:
        raise fail(str(exc)) from exc
    try:
        build_layout(s)
    except scenarios.ScenarioError as exc:
        raise fail(f"{source}: {exc}") from exc
    return s


def _toml_literal(value: Any) -> str:
    import json  # here: `swarm --help` does not need it

    if isinstance(value, Enum):
        value = value.value
    return json.dumps(value) if isinstance(value, str) else str(value).lower()


LatencyOption = Annotated[
    str | None, typer.Option(help="Latency on every agent-to-agent APT link, e.g. 100ms.")
]
JitterOption = Annotated[str | None, typer.Option(help="Uniform jitter added, e.g. 20ms.")]
DropOption = Annotated[str | None, typer.Option(help="Bernoulli drop probability, e.g. 0.1.")]
RtPriorityOption = Annotated[
    int,
    typer.Option(
        help="Wall clock: run the state-to-command path under SCHED_RR, agents at this priority "
        "(1-98), router, world and vehicles one above (needs root, CAP_SYS_NICE or ulimit -r); "
        "0: normal scheduling."
    ),
]


def with_fault_flags(
    s: scenarios.Scenario, latency: str | None, jitter: str | None, drop: str | None
) -> scenarios.Scenario:
    """The scenario's [faults] with the command-line shorthand layered on top."""
    import msgspec

    from swarm_runtime.config.faults import FaultConfig

    try:
        flags = FaultConfig.from_flags(latency, jitter, drop)
    except ValueError as exc:
        raise fail(str(exc)) from exc
    return msgspec.structs.replace(s, faults=s.faults.overridden_by(flags))


FoxgloveOption = Annotated[
    int | None,
    typer.Option(
        metavar="PORT",
        help="Serve the run live over the Foxglove WebSocket protocol on loopback at PORT "
        "(Foxglove's usual one: 8765; 0: any free port); the same channels as the log.",
    ),
]
SetOption = Annotated[
    list[str] | None,
    typer.Option(
        "--set", help="Override any scenario field, e.g. --set planner.K=20 (repeatable)."
    ),
]


@scenarios_app.callback()
def scenarios_list(ctx: typer.Context) -> None:
    """List the built-in scenarios (a path to your own TOML works wherever a name does)."""
    if ctx.invoked_subcommand is not None:
        return
    from rich.table import Table

    from swarm_runtime.config import scenario as scenarios

    table = Table(title="built-in scenarios")
    table.add_column("name")
    table.add_column("agents", justify="right")
    table.add_column("description")
    for name in scenarios.builtin_names():
        s = scenarios.resolve(name)
        table.add_row(name, str(s.swarm.agents), s.description)
    console.print(table)


@scenarios_app.command("show")
def scenarios_show(
    name: Annotated[str, typer.Argument(help="A built-in name or a path to a TOML file.")],
    overrides: SetOption = None,
) -> None:
    """Print the fully resolved scenario as TOML."""
    from swarm_runtime.config import scenario as scenarios

    print(scenarios.to_toml(load_scenario(name, overrides)), end="")


@scenarios_app.command("generate")
def scenarios_generate(
    family: Annotated[
        str, typer.Option(help="curved, bottleneck, altitude, crossing, stopping, opposite, mixed.")
    ],
    seed: Annotated[int, typer.Option(help="Generator seed: a family and a seed name a scenario.")],
    out: Annotated[
        str | None, typer.Option(help="Write the TOML here (default: print it).")
    ] = None,
) -> None:
    """Write a generated scenario of a family (docs/SCENARIOS.md, "Generated scenarios")."""
    from pathlib import Path

    from tools.generate import GenerationError, generate_toml

    if seed < 0:
        raise fail(f"--seed must be >= 0, not {seed}")
    try:
        text = generate_toml(family, seed)
    except GenerationError as exc:
        raise fail(str(exc)) from exc
    if out is None:
        print(text, end="")
        return
    try:
        Path(out).write_text(text)
    except OSError as exc:
        raise fail(f"cannot write {out}: {exc}") from exc
    errors.print(f"wrote {escape(out)}", highlight=False)


@app.command()
def simulate(
    scenario: Annotated[str, typer.Argument(help="Built-in scenario name or TOML path.")],
    seed: Annotated[int | None, typer.Option(help="Seed of noise and faults.")] = None,
    agents: Annotated[int | None, typer.Option(help="Number of agents.")] = None,
    activation: Annotated[Activation | None, typer.Option(help="Collision activation.")] = None,
    latency: LatencyOption = None,
    jitter: JitterOption = None,
    drop: DropOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    overrides: SetOption = None,
) -> None:
    """Run a scenario in one process (the paper's synchronous scheme) and print its metrics."""
    import msgspec

    from swarm_runtime.config import scenario as scenarios
    from tools.report import metrics_table
    from tools.simulate import simulate as run_simulation

    s = load_scenario(
        scenario,
        overrides,
        **{"run.seed": seed, "swarm.agents": agents, "planner.activation": activation},
    )
    s = with_fault_flags(s, latency, jitter, drop)
    try:
        result = run_simulation(s)
    except scenarios.ScenarioError as exc:
        raise fail(str(exc)) from exc
    m = result.metrics
    if as_json:
        print(msgspec.json.encode(m).decode())
    else:
        console.print(metrics_table(m))
    raise typer.Exit(int(Exit.OK if m.success else Exit.MISSION_FAILED))


class Clock(str, Enum):
    sim = "sim"
    wall = "wall"


class Vehicles(str, Enum):
    world = "world"
    mavlink_sim = "mavlink-sim"
    mavlink = "mavlink"


@app.command()
def launch(
    scenario: Annotated[str, typer.Argument(help="Built-in scenario name or TOML path.")] = (
        "paper-dynamic-12"
    ),
    clock: Annotated[Clock, typer.Option(help="sim: deterministic lockstep; wall: real time.")] = (
        Clock.sim
    ),
    agents: Annotated[int | None, typer.Option(help="Number of agents.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of noise and faults.")] = None,
    activation: Annotated[Activation | None, typer.Option(help="Collision activation.")] = None,
    stop_after: Annotated[
        float | None, typer.Option(help="Stop after this many seconds of run time.")
    ] = None,
    out: Annotated[str | None, typer.Option(help="MCAP log (default runs/<run>.mcap).")] = None,
    no_record: Annotated[bool, typer.Option("--no-record", help="Do not record.")] = False,
    listen: Annotated[
        list[str] | None, typer.Option(help="Zenoh endpoint to listen on (repeatable).")
    ] = None,
    external_agent: Annotated[
        list[int] | None,
        typer.Option(help="Agent id not to spawn: it joins by hand with `swarm agent`."),
    ] = None,
    run_id: Annotated[str | None, typer.Option("--run", help="Run id (default: new).")] = None,
    timeout: Annotated[float, typer.Option(help="Wall-clock limit of the run (s).")] = 600.0,
    latency: LatencyOption = None,
    jitter: JitterOption = None,
    drop: DropOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    overrides: SetOption = None,
    vehicles: Annotated[
        Vehicles,
        typer.Option(
            help="world: the world's plants; mavlink-sim: spawn a MAVLink point-mass vehicle per "
            "agent; mavlink: connect to vehicles already running (both need --clock wall)."
        ),
    ] = Vehicles.world,
    mavlink_url: Annotated[
        str | None,
        typer.Option(
            help="--vehicles mavlink: URL template, {port} = 14540 + i, {id} = i, {sysid} = i + 1 "
            "(default udpout:127.0.0.1:{port})."
        ),
    ] = None,
    rt_priority: RtPriorityOption = 0,
    insecure: Annotated[
        bool,
        typer.Option(
            "--insecure",
            help="Plain tcp, no certificates, no access control (anyone who reaches the router "
            "may publish anything). Default: mutual TLS with a per-run CA and per-process rights.",
        ),
    ] = False,
    foxglove: FoxgloveOption = None,
) -> None:
    """Launch the swarm: every agent its own OS process over Zenoh, with world, tube, recorder."""
    from tools.launch import launch_run

    s = load_scenario(
        scenario,
        overrides,
        **{
            "run.seed": seed,
            "swarm.agents": agents,
            "planner.activation": activation,
            "run.duration": stop_after,
        },
    )
    s = with_fault_flags(s, latency, jitter, drop)
    code = launch_run(
        s,
        clock=clock.value,
        record=not no_record,
        out=out,
        listen=tuple(listen or ["tcp/127.0.0.1:0" if insecure else "tls/127.0.0.1:0"]),
        external_agents=tuple(external_agent or ()),
        run_id=run_id,
        timeout=timeout,
        as_json=as_json,
        console=console,
        errors=errors,
        vehicles=vehicles.value,
        mavlink_url=mavlink_url,
        rt_priority=rt_priority,
        insecure=insecure,
        foxglove=foxglove,
    )
    raise typer.Exit(code)


@app.command()
def agent(
    connect: Annotated[list[str], typer.Option(help="Zenoh endpoint of the launch to join.")],
    run_id: Annotated[str, typer.Option("--run", help="Run id of the launch.")],
    agent_id: Annotated[int, typer.Option("--id", help="Agent id (0-based).")],
    clock: Annotated[Clock, typer.Option(help="The launch's clock.")] = Clock.sim,
    scenario: Annotated[
        str | None, typer.Option(help="Explicit scenario file (default: ask the launcher).")
    ] = None,
    vehicle_url: Annotated[
        str | None,
        typer.Option(
            help="Fly this MAVLink vehicle (a URL, or a template with {port}, {id}, {sysid});"
            " needs --clock wall and a launch with --vehicles mavlink."
        ),
    ] = None,
    autopilot: Annotated[
        str | None, typer.Option(help="px4 or ardupilot, if the heartbeat is unclear.")
    ] = None,
    phase: Annotated[float, typer.Option(help="Wall clock: timer offset (s).")] = 0.0,
    rt_priority: Annotated[
        int,
        typer.Option(
            help="Wall clock: run under SCHED_RR at this priority, 1-99 (a launch with "
            "--rt-priority N runs its agents at N); 0: normal scheduling."
        ),
    ] = 0,
    cert: Annotated[
        str | None,
        typer.Option(help="This agent's certificate (runs/<run>/certs/agent-<id>.pem)."),
    ] = None,
    key: Annotated[
        str | None, typer.Option(help="Its private key (runs/<run>/certs/agent-<id>.key).")
    ] = None,
    ca: Annotated[
        str | None, typer.Option(help="The launch's CA certificate (runs/<run>/certs/ca.pem).")
    ] = None,
    certs: Annotated[
        str | None,
        typer.Option(
            help="A folder with ca.pem, agent-<id>.pem and agent-<id>.key: the launch's "
            "runs/<run>/certs, or a copy of those three files on another host. Default for a "
            "tls/ endpoint without --cert: runs/<run>/certs here, if it exists."
        ),
    ] = None,
) -> None:
    """Run one agent process by hand and join a running launch (e.g. from another host)."""
    from agents.__main__ import main as agent_main
    from tools.launch import realtime_problem_for, vehicles_problem

    if vehicle_url is not None:
        if clock is not Clock.wall:
            raise fail("--vehicle-url needs --clock wall: MAVLink vehicles fly in real time")
        problem = vehicles_problem("mavlink", clock.value, vehicle_url)
        if problem:
            raise fail(problem.replace("--mavlink-url", "--vehicle-url"))
    if autopilot not in (None, "px4", "ardupilot"):
        raise fail(f"--autopilot must be px4 or ardupilot, not {autopilot!r}")
    if problem := realtime_problem_for(rt_priority, clock.value, headroom=0):
        raise fail(problem)
    argv = ["--run", run_id, "--id", str(agent_id), "--clock", clock.value]
    for endpoint in connect:
        argv += ["--connect", endpoint]
    if scenario:
        argv += ["--scenario", scenario]
    if vehicle_url is not None:
        argv += ["--vehicle-url", vehicle_url]
    if autopilot is not None:
        argv += ["--autopilot", autopilot]
    if phase:
        argv += ["--phase", str(phase)]
    if rt_priority:
        argv += ["--rt-priority", str(rt_priority)]
    tls = (cert, key, ca)
    if certs is not None or (
        tls == (None, None, None) and any(e.startswith("tls/") for e in connect)
    ):
        tls = _credentials(certs, run_id, agent_id, tls)
    for flag, path in zip(("--cert", "--key", "--ca"), tls, strict=True):
        if path is not None:
            argv += [flag, path]
    raise typer.Exit(agent_main(argv))


def _credentials(
    certs: str | None, run_id: str, agent_id: int, given: tuple[str | None, ...]
) -> tuple[str | None, ...]:
    """(cert, key, ca) from a certificate folder: `certs`, or the launch's runs/<run>/certs here
    if it exists (else `given`); what is given explicitly wins."""
    from pathlib import Path

    from swarm_runtime.keys import agent_process
    from swarm_runtime.security import credentials_in

    folder = Path(certs) if certs is not None else Path("runs") / run_id / "certs"
    if certs is None and not folder.is_dir():
        return given
    found = credentials_in(folder, agent_process(agent_id))
    if isinstance(found, str):
        raise fail(found)
    cert, key, ca = given
    return cert or found.cert, key or found.key, ca or found.ca


@app.command()
def demo() -> None:
    """Launch the default scenario end to end and print its table (what `make demo` does).

    Exits 0 when the run itself went through, whatever its verdict (the table says it); bad
    input and runtime faults keep their codes 2 and 3."""
    try:
        launch()
    except typer.Exit as done:
        went_through = done.exit_code in (Exit.OK, Exit.MISSION_FAILED)
        raise typer.Exit(0 if went_through else done.exit_code) from None


log_commands = __import__("tools.log_commands").log_commands
log_commands.register(app)  # info, replay, analyze, plot


def main() -> None:
    """`python -m tools.cli`: as the `swarm` command (tools.entry), typer already loaded."""
    from tools.entry import main as swarm

    swarm()


if __name__ == "__main__":
    main()
