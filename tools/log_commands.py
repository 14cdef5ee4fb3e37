"""`swarm info | replay | analyze | plot`: the commands that work on a recorded run.

`register(app)` adds them to the `swarm` typer app. Every command maps a bad log (missing, empty,
truncated header, not MCAP, another format version, no usable run metadata) and bad options to
one line on stderr and exit code 2, never a traceback. `swarm analyze` is
tools.analyze_command (what it computes, tools.analyze's `analyze_log`), which runs without
typer; this module reads the log, renders the tables and maps errors for the others.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from tools import analyze_command
from tools.analyze_command import print_error

# The reader (mcap, zstd) and msgspec are imported by the commands: `swarm --help` skips them.
if TYPE_CHECKING:
    from tools.logs import LogInfo, LogReader

_out = Console()


# -- presentation -----------------------------------------------------------------------------


def info_json(info: LogInfo) -> dict[str, Any]:
    return {
        "path": str(info.path),
        "duration_s": info.duration_s,
        "start_ns": info.start_ns,
        "end_ns": info.end_ns,
        "start": _utc(info.start_ns),
        "end": _utc(info.end_ns),
        "message_count": info.message_count,
        "truncated": info.truncated,
        "note": info.note,
        "profile": info.profile,
        "format_version": info.format_version,
        "software_version": info.software_version,
        "file_bytes": info.file_bytes,
        "chunks": {
            "count": info.chunks.count,
            "compression": info.chunks.compression,
            "compressed_bytes": info.chunks.compressed_bytes,
            "uncompressed_bytes": info.chunks.uncompressed_bytes,
        },
        "channels": [
            {"key": c.key, "schema": c.schema, "count": c.count, "rate_hz": c.rate_hz}
            for c in info.channels
        ],
        "metadata": info.metadata,
    }


def _utc(t_ns: int) -> str:
    """An epoch time as UTC to the millisecond (`mcap info` shows its start and end so)."""
    from datetime import datetime, timezone

    moment = datetime.fromtimestamp(t_ns // 1_000_000_000, tz=timezone.utc)
    return f"{moment:%Y-%m-%d %H:%M:%S}.{t_ns % 1_000_000_000 // 1_000_000:03d} UTC"


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB"


def info_overview(info: LogInfo) -> Table:
    """The log's totals, as `mcap info` gives them: times, counts, chunks and compression."""
    run = info.metadata.get("run", {})
    state = "[bold red]TRUNCATED[/]" if info.truncated else "complete"
    grid = Table.grid(padding=(0, 2))
    grid.add_column(style="bold")
    grid.add_column(overflow="fold")
    grid.add_row("log", f"{escape(info.path.name)}, {state}, {_mb(info.file_bytes)}")
    grid.add_row("run", escape(_run_line(info)))
    grid.add_row("start", _utc(info.start_ns))
    grid.add_row("end", _utc(info.end_ns))
    grid.add_row("duration", f"{info.duration_s:.2f} s {_axis(run)}")
    grid.add_row("messages", f"{info.message_count} on {len(info.channels)} channels")
    c = info.chunks
    grid.add_row(
        "chunks",
        f"{c.count} ({c.compression or 'none'}): {_mb(c.compressed_bytes)} of "
        f"{_mb(c.uncompressed_bytes)}, {c.ratio:.1f}x",
    )
    grid.add_row("faults", escape(_faults_line(info)))
    grid.add_row("writer", escape(_caption(info)))
    return grid


def _axis(run: dict[str, str]) -> str:
    """What the log's time axis is: run time (sim clock, anchored; its rates are per run
    second) or the recorder's receive time (the wall clock, where the two keep pace; older
    sim-clock logs, where they do not)."""
    if "time_anchor_ns" in run:
        return "of run time (sim clock; rates per run second)"
    if run.get("clock") == "wall":
        return "of receive time (wall clock)"
    return f"of receive time ({run.get('clock', '?')} clock, a log of format 1)"


def _run_line(info: LogInfo) -> str:
    run, scenario = info.metadata.get("run", {}), info.metadata.get("scenario", {})
    parts = [run.get("run_id", "?"), scenario.get("name", "?"), f"seed {run.get('seed', '?')}"]
    if run.get("transport"):
        parts.append(run["transport"])
    return ", ".join(parts)


def _faults_line(info: LogInfo) -> str:
    """The run's injected link faults in a line: per link pattern and kinds, what was applied."""
    profile = info.metadata.get("faults", {}).get("profile", "none")
    if profile in ("", "none"):
        return "none"
    import msgspec

    try:
        faults = msgspec.json.decode(profile)
    except msgspec.DecodeError:
        return profile
    parts = []
    for link in faults.get("links", []):
        units = {"latency": " s", "jitter": " s", "drop": ""}
        what = [f"{k} {link[k]:g}{u}" for k, u in units.items() if link.get(k)]
        where = ",".join(link.get("links", [])) + " " + ",".join(link.get("kinds", []) or ["all"])
        parts.append(f"{where}: {', '.join(what) or 'on'}")
    for name in ("partitions", "events"):
        if faults.get(name):
            parts.append(f"{len(faults[name])} {name}")
    return "; ".join(parts) or "none"


def info_table(info: LogInfo) -> Table:
    """The `swarm info` channel table: one row per key, under the run's prefix."""
    prefix = _run_prefix(info)
    table = Table(title=f"channels under {escape(prefix) or '/'}", title_justify="left")
    table.add_column("key", overflow="fold")
    table.add_column("schema")
    table.add_column("messages", justify="right")
    table.add_column("Hz", justify="right")
    for c in info.channels:
        key = c.key[len(prefix) :] if prefix and c.key.startswith(prefix) else c.key
        table.add_row(escape(key), c.schema, str(c.count), f"{c.rate_hz:.1f}")
    return table


def _run_prefix(info: LogInfo) -> str:
    """`swarm/<run>/` when every key of the log lies under it, else ""."""
    run_id = info.metadata.get("run", {}).get("run_id")
    prefix = f"swarm/{run_id}/" if run_id else ""
    keys = [c.key for c in info.channels]
    return prefix if prefix and keys and all(k.startswith(prefix) for k in keys) else ""


def _caption(info: LogInfo) -> str:
    parts = [f"tube-swarm {info.software_version or '?'}, format {info.format_version}"]
    if info.note:
        parts.append(info.note)
    return "; ".join(parts)


def _metadata_table(info: LogInfo) -> Table:
    table = Table(title="metadata", show_header=False, title_justify="left")
    table.add_column("record")
    table.add_column("field")
    table.add_column("value", overflow="fold")
    for name, values in sorted(info.metadata.items()):
        for k, v in sorted(values.items()):
            shown = v if len(v) <= 200 and "\n" not in v else f"({len(v)} chars, --json shows it)"
            table.add_row(escape(name), escape(k), escape(shown))
    return table


def _bad(message: str) -> typer.Exit:
    return typer.Exit(print_error(message))


def _open(path: str) -> LogReader:
    from tools.logs import LogError, open_log

    try:
        return open_log(path)
    except LogError as exc:
        raise _bad(str(exc)) from None


LogArg = Annotated[str, typer.Argument(help="A tube-swarm MCAP log.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]


def info(log: LogArg, as_json: JsonOpt = False) -> None:
    """Duration, channels with counts and rates, metadata; says if the log is truncated."""
    from tools.logs import LogError

    reader = _open(log)
    try:
        data = reader.info()
    except LogError as exc:
        raise _bad(str(exc)) from None
    if as_json:
        import msgspec

        print(msgspec.json.encode(info_json(data)).decode())
        return
    _out.print(info_overview(data))
    _out.print(info_table(data))
    _out.print(_metadata_table(data))
    if data.truncated:
        _out.print(f"[bold red]truncated:[/] {data.note} (read up to the last complete chunk)")


def analyze(log: LogArg, as_json: JsonOpt = False) -> None:
    """The run's metrics from its log alone (as `swarm launch` prints them), plus message loss
    and latency per key. Exit code 1 if the analysed mission failed, as for simulate; 4 if the
    log ends before the run did (truncated, no safety failure so far): verdict "incomplete"."""
    raise typer.Exit(analyze_command.run(log, as_json))


def replay(
    log: LogArg,
    rate: Annotated[float, typer.Option(help="Speed factor; 0 = as fast as possible.")] = 1.0,
    loop: Annotated[bool, typer.Option("--loop", help="Start again at the end.")] = False,
    start_offset: Annotated[float, typer.Option(help="Skip the first S seconds of the log.")] = 0.0,
    topics: Annotated[
        list[str] | None, typer.Option("--topics", help="Glob on the recorded keys (repeatable).")
    ] = None,
    run_id: Annotated[
        str | None, typer.Option("--run", help="Rewrite keys to this run id.")
    ] = None,
    connect: Annotated[
        list[str] | None, typer.Option(help="Join the bus at this endpoint (a client).")
    ] = None,
    listen: Annotated[
        list[str] | None, typer.Option(help="Be the hub, listening here (default tcp/127.0.0.1:0).")
    ] = None,
    wait: Annotated[
        float, typer.Option(help="Wait up to S seconds for a subscriber before sending.")
    ] = 5.0,
    foxglove: Annotated[
        int | None,
        typer.Option(
            metavar="PORT",
            help="Serve the log over the Foxglove WebSocket protocol on loopback at PORT "
            "instead of Zenoh (Foxglove's usual one: 8765; 0: any free port).",
        ),
    ] = None,
) -> None:
    """Republish a log onto Zenoh with its recorded timing (prints the endpoint it listens on),
    or with --foxglove serve it to Foxglove live (prints the ws:// URL)."""
    from swarm_runtime.bus import exit_on_signals
    from tools.logs import LogError
    from tools.replay import ReplayOptions, bus_config, replay_on_bus

    reader = _open(log)
    try:
        options = ReplayOptions(rate, loop, start_offset, topics or None, run_id)
        config = bus_config(connect or (), listen or ())
    except ValueError as exc:
        raise _bad(str(exc)) from None
    exit_on_signals()
    try:
        if foxglove is not None:
            stats = _replay_on_foxglove(reader, options, foxglove, wait)
        else:
            stats = replay_on_bus(reader, options, config, wait_s=wait)
    except LogError as exc:
        raise _bad(str(exc)) from None
    except Exception as exc:  # zenoh.ZError: no endpoint answered, port taken, ...
        raise _bad(f"bus: {exc}") from None
    print(replay_summary(stats, rate), file=sys.stderr)


def _replay_on_foxglove(reader: LogReader, options: Any, port: int, wait: float) -> Any:
    from swarm_runtime.live import LiveViewError
    from tools.replay import replay_on_foxglove

    if not 0 <= port <= 65535:
        raise _bad(f"--foxglove {port}: a port is 0-65535 (0: any free one)")
    try:
        return replay_on_foxglove(reader, options, port, wait_s=wait)
    except LiveViewError as exc:
        raise _bad(str(exc)) from None


def replay_summary(stats: Any, rate: float) -> str:
    """What replay did, in the words that are true: it put the messages on the bus; what a
    subscriber took in is the subscriber's to say (tools.replay, "Delivery")."""
    passes = f"{stats.loops} pass{'es' if stats.loops != 1 else ''}"
    line = f"put {stats.sent} messages on {stats.keys} keys in {stats.wall_s:.2f} s ({passes})"
    if rate == 0:
        line += (
            "; at --rate 0 a subscriber slower than the replay may not get them all "
            "(its queue overflows, puts do not wait for it): use a finite --rate for a lossless one"
        )
    return line


def plot(
    log: LogArg,
    out: Annotated[str, typer.Option("--out", help="Folder for the figures.")],
    animation: Annotated[
        bool, typer.Option("--animation/--no-animation", help="Also write flight.gif.")
    ] = True,
    frame_every: Annotated[
        float, typer.Option(help="Animation frame spacing (s of run time).")
    ] = 0.2,
) -> None:
    """The paper's figures from a log: snapshots, separation, tube clearance, solve times, GIF."""
    from tools.logs import LogError
    from tools.plot import PlotError, plot_log

    reader = _open(log)
    if not frame_every > 0:
        raise _bad("--frame-every must be > 0")
    try:
        files = plot_log(reader, Path(out), animation=animation, frame_every_s=frame_every)
    except (LogError, PlotError) as exc:
        raise _bad(str(exc)) from None
    except OSError as exc:
        raise _bad(f"cannot write to {out}: {exc.strerror or exc}") from None
    for f in files:
        _out.print(escape(str(f)), highlight=False)


def register(app: typer.Typer) -> None:
    """Add info, replay, analyze and plot to the `swarm` app."""
    app.command("info")(info)
    app.command("replay")(replay)
    app.command("analyze")(analyze)
    app.command("plot")(plot)
