"""`swarm info | replay | analyze | plot`: the commands that work on a recorded run.

`register(app)` adds them to the `swarm` typer app. Every command maps a bad log (missing, empty,
truncated header, not MCAP, another format version, no usable run metadata) and bad options to
one line on stderr and exit code 2, never a traceback.

`analyze_log` is the analysis itself: the run's metrics by the same `RunAnalyzer` that `swarm
launch` feeds live (so both print the same figures), plus per-key loss and latency:

- loss: every message carries its sender's per-key `seq` (1, 2, ...), so the recorded count
  against the seq range says how many the recorder never got;
- latency: log_time is the recorder's wall clock, publish_time the run clock. Under the sim clock
  the two are unrelated (run time advances as fast as the lockstep allows), so what is reported
  per key kind is the receive-time spread of one tick: how long after the first message of a
  kind stamped t the last one arrived. Under the wall clock run time starts at 0 when the world
  starts, so log_time - stamp is latency plus one constant offset; the offset is estimated as the
  smallest (log_time - stamp) over all messages and latency is reported above it (a lower bound
  on the true one-way delay distribution, exact in its spread).
"""

from __future__ import annotations

import sys
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import msgspec
import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from swarm_runtime.keys import Keys
from swarm_runtime.metrics import Metrics
from tools.logs import LogError, LogInfo, LogReader, info_table, open_log

EXIT_BAD_INPUT = 2
_out = Console()
_err = Console(stderr=True)


class _Head(msgspec.Struct):
    """The two fields every message has that loss and latency need; the rest is skipped."""

    stamp_ns: int = 0
    seq: int = 0


_HEAD = msgspec.json.Decoder(_Head)


# -- analysis ---------------------------------------------------------------------------------


@dataclass
class _KeyTrack:
    kind: str
    count: int = 0
    seqs: set[int] = field(default_factory=set)
    delays_ns: list[int] = field(default_factory=list)  # log_time - stamp (offset removed later)


@dataclass(frozen=True)
class KeyStats:
    """Loss and latency of one key (one sender -> the recorder)."""

    key: str
    kind: str
    count: int
    seq_first: int
    seq_last: int
    missing: int  # seqs in [first, last] never recorded
    duplicates: int
    latency_p50_ms: float | None
    latency_p99_ms: float | None
    latency_max_ms: float | None


@dataclass(frozen=True)
class LogAnalysis:
    metrics: Metrics
    clock: str
    latency_kind: str  # what the latency figures mean under this clock
    offset_ns: int | None  # the estimated log_time - run time offset (wall clock)
    links: list[KeyStats]
    kinds: dict[str, dict[str, float | int | None]]  # per key kind: totals and latency
    apt_loss: dict[int, dict[str, int]]  # per sending agent: recorded, expected, missing
    truncated: bool
    extras: dict[str, Any] = field(default_factory=dict)  # what launch adds to Metrics

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = msgspec.to_builtins(self.metrics)
        out.update(msgspec.to_builtins(self.extras))
        out["links"] = {
            "clock": self.clock,
            "latency": self.latency_kind,
            "offset_ns": self.offset_ns,
            "per_kind": self.kinds,
            "per_key": [msgspec.to_builtins(_as_dict(s)) for s in self.links],
            "apt_loss": {str(i): v for i, v in sorted(self.apt_loss.items())},
        }
        out["truncated"] = self.truncated
        return out


def _as_dict(s: KeyStats) -> dict[str, Any]:
    return {name: getattr(s, name) for name in KeyStats.__dataclass_fields__}


def _above(delays_ns: list[int], offset: int | None) -> np.ndarray:
    """Delays minus the offset, in integers first: epoch nanoseconds (~1.7e18) do not fit a
    float64 to the nanosecond, their difference does."""
    return (np.asarray(delays_ns, dtype=np.int64) - (offset or 0)).astype(float)


def _ms(values: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(values, q)) * 1e-6, 6) if values.size else None


class LinkTracker:
    """Collects, per key, the seqs recorded and the receive times against the stamps."""

    def __init__(self, keys: Keys, clock: str) -> None:
        self.keys = keys
        self.clock = clock
        self.tracks: dict[str, _KeyTrack] = {}
        # sim clock: (kind, stamp) -> [first, last] receive time of that tick's messages
        self._ticks: dict[tuple[str, int], list[int]] = {}

    def add(self, key: str, data: bytes, log_time_ns: int) -> None:
        track = self.tracks.get(key)
        if track is None:
            try:
                kind = self.keys.parse(key).kind
            except ValueError:
                return  # the scene channel, foreign keys
            track = _KeyTrack(kind)
        try:
            head = _HEAD.decode(data)
        except msgspec.DecodeError:
            return  # not a message (the RunAnalyzer counts it as rejected)
        self.tracks.setdefault(key, track)
        track.count += 1
        track.seqs.add(head.seq)
        if self.clock == "wall":
            track.delays_ns.append(log_time_ns - head.stamp_ns)
        else:
            span = self._ticks.get((track.kind, head.stamp_ns))
            if span is None:
                self._ticks[(track.kind, head.stamp_ns)] = [log_time_ns, log_time_ns]
            else:
                span[0] = min(span[0], log_time_ns)
                span[1] = max(span[1], log_time_ns)

    def result(self) -> tuple[str, int | None, list[KeyStats], dict[str, dict[str, Any]]]:
        offset = None
        if self.clock == "wall":
            lows = [min(t.delays_ns) for t in self.tracks.values() if t.delays_ns]
            offset = min(lows) if lows else None
        links = [self._link(k, t, offset) for k, t in sorted(self.tracks.items())]
        return self._latency_kind(), offset, links, self._kinds(links, offset)

    def _latency_kind(self) -> str:
        if self.clock == "wall":
            return "log_time - stamp above the smallest such offset of the log"
        return "receive-time spread of one tick per key kind (sim clock: no one-way latency)"

    def _link(self, key: str, t: _KeyTrack, offset: int | None) -> KeyStats:
        first, last = (min(t.seqs), max(t.seqs)) if t.seqs else (0, 0)
        delays = _above(t.delays_ns, offset)
        return KeyStats(
            key=key,
            kind=t.kind,
            count=t.count,
            seq_first=first,
            seq_last=last,
            missing=(last - first + 1 - len(t.seqs)) if t.seqs else 0,
            duplicates=t.count - len(t.seqs),
            latency_p50_ms=_ms(delays, 50),
            latency_p99_ms=_ms(delays, 99),
            latency_max_ms=_ms(delays, 100),
        )

    def _kinds(self, links: list[KeyStats], offset: int | None) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        by_kind: dict[str, list[KeyStats]] = defaultdict(list)
        for s in links:
            by_kind[s.kind].append(s)
        for kind, group in sorted(by_kind.items()):
            if self.clock == "wall":
                values = _above([d for s in group for d in self.tracks[s.key].delays_ns], offset)
            else:
                values = np.asarray(
                    [b - a for (k, _), (a, b) in self._ticks.items() if k == kind], dtype=float
                )
            out[kind] = {
                "keys": len(group),
                "count": sum(s.count for s in group),
                "missing": sum(s.missing for s in group),
                "p50_ms": _ms(values, 50),
                "p99_ms": _ms(values, 99),
                "max_ms": _ms(values, 100),
            }
        return out


def _apt_loss(links: Iterable[KeyStats], keys: Keys) -> dict[int, dict[str, int]]:
    out = {}
    for s in links:
        if s.kind == "apt":
            agent = keys.parse(s.key).id
            expected = s.seq_last - s.seq_first + 1 if s.count else 0
            out[int(agent)] = {"recorded": s.count, "expected": expected, "missing": s.missing}
    return out


def analyze_log(reader: LogReader) -> LogAnalysis:
    """Metrics, loss and latency of a log (one pass over its messages)."""
    from tools.analyze import RunAnalyzer
    from tools.scene_replay import run_context

    ctx = run_context(reader)
    analyzer = RunAnalyzer(ctx.scenario, ctx.keys)
    tracker = LinkTracker(ctx.keys, ctx.clock)
    for m in reader.messages():
        analyzer.feed(m.key, m.data)
        tracker.add(m.key, m.data, m.log_time_ns)
    latency_kind, offset, links, kinds = tracker.result()
    return LogAnalysis(
        metrics=analyzer.finish(),
        clock=ctx.clock,
        latency_kind=latency_kind,
        offset_ns=offset,
        links=links,
        kinds=kinds,
        apt_loss=_apt_loss(links, ctx.keys),
        truncated=reader.truncated,
        extras=summary_extras(analyzer),
    )


def summary_extras(analyzer: Any) -> dict[str, Any]:
    """The run figures `swarm launch --json` prints beside the Metrics, taken from the same
    analyzer (the wall-clock state -> command latency event, missed planning deadlines), so the
    two summaries stay comparable key by key."""
    out: dict[str, Any] = {}
    if hasattr(analyzer, "latency"):
        out["state_to_cmd"] = analyzer.latency
    if hasattr(analyzer, "deadlines_missed"):
        out["deadlines_missed"] = analyzer.deadlines_missed
    if hasattr(analyzer, "budget"):
        out["budget"] = analyzer.budget
    return out


# -- presentation -----------------------------------------------------------------------------


def info_json(info: LogInfo) -> dict[str, Any]:
    return {
        "path": str(info.path),
        "duration_s": info.duration_s,
        "start_ns": info.start_ns,
        "end_ns": info.end_ns,
        "message_count": info.message_count,
        "truncated": info.truncated,
        "note": info.note,
        "profile": info.profile,
        "format_version": info.format_version,
        "software_version": info.software_version,
        "channels": [
            {"key": c.key, "schema": c.schema, "count": c.count, "rate_hz": c.rate_hz}
            for c in info.channels
        ],
        "metadata": info.metadata,
    }


def _metadata_table(info: LogInfo) -> Table:
    table = Table(title="metadata", show_header=False)
    table.add_column("record")
    table.add_column("field")
    table.add_column("value", overflow="fold")
    for name, values in sorted(info.metadata.items()):
        for k, v in sorted(values.items()):
            shown = v if len(v) <= 120 else f"{v[:60]!r}... ({len(v)} chars)"
            table.add_row(escape(name), escape(k), escape(shown))
    return table


def links_table(a: LogAnalysis) -> Table:
    table = Table(title=f"message loss and latency per key kind ({a.latency_kind})")
    for name, justify in (("kind", "left"), ("keys", "right"), ("messages", "right"),
                          ("missing", "right"), ("p50 ms", "right"), ("p99 ms", "right"),
                          ("max ms", "right")):  # fmt: skip
        table.add_column(name, justify=justify)  # type: ignore[arg-type]
    for kind, k in a.kinds.items():
        cells = [f"{k[q]:.3f}" if k[q] is not None else "-" for q in ("p50_ms", "p99_ms", "max_ms")]
        table.add_row(kind, str(k["keys"]), str(k["count"]), str(k["missing"]), *cells)
    lost = {i: v["missing"] for i, v in a.apt_loss.items() if v["missing"]}
    table.caption = "APT loss: " + (
        ", ".join(f"agent {i}: {n}" for i, n in sorted(lost.items())) if lost else "none"
    )
    return table


def _bad(message: str) -> typer.Exit:
    # escaped: paths and log contents are text, not rich markup (`[x].mcap`, `[[agents]]`)
    _err.print(f"[red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(EXIT_BAD_INPUT)


def _open(path: str) -> LogReader:
    try:
        return open_log(path)
    except LogError as exc:
        raise _bad(str(exc)) from None


LogArg = Annotated[str, typer.Argument(help="A tube-swarm MCAP log.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]


def info(log: LogArg, as_json: JsonOpt = False) -> None:
    """Duration, channels with counts and rates, metadata; says if the log is truncated."""
    reader = _open(log)
    try:
        data = reader.info()
    except LogError as exc:
        raise _bad(str(exc)) from None
    if as_json:
        print(msgspec.json.encode(info_json(data)).decode())
        return
    _out.print(info_table(data))
    _out.print(_metadata_table(data))
    if data.truncated:
        _out.print(f"[bold red]truncated:[/] {data.note} (read up to the last complete chunk)")


def analyze(log: LogArg, as_json: JsonOpt = False) -> None:
    """The run's metrics from its log alone (as `swarm launch` prints them), plus message loss
    and latency per key. Exit code 1 if the analysed mission failed, as for simulate."""
    from tools.report import metrics_table

    reader = _open(log)
    try:
        result = analyze_log(reader)
    except LogError as exc:
        raise _bad(str(exc)) from None
    if as_json:
        print(msgspec.json.encode(result.to_json()).decode())
    else:
        m = result.metrics
        note = "  [red](truncated log)[/]" if result.truncated else ""
        title = f"{escape(m.scenario)}  {escape(Path(log).name)}{note}"
        _out.print(metrics_table(m, title=title))
        _out.print(links_table(result))
    raise typer.Exit(0 if result.metrics.success else 1)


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
) -> None:
    """Republish a log onto Zenoh with its recorded timing (prints the endpoint it listens on)."""
    from swarm_runtime.bus import exit_on_signals
    from tools.replay import ReplayOptions, bus_config, replay_on_bus

    reader = _open(log)
    try:
        options = ReplayOptions(rate, loop, start_offset, topics or None, run_id)
        config = bus_config(connect or (), listen or ())
    except ValueError as exc:
        raise _bad(str(exc)) from None
    exit_on_signals()
    try:
        stats = replay_on_bus(reader, options, config, wait_s=wait)
    except LogError as exc:
        raise _bad(str(exc)) from None
    except Exception as exc:  # zenoh.ZError: no endpoint answered, port taken, ...
        raise _bad(f"bus: {exc}") from None
    print(
        f"replayed {stats.sent} messages on {stats.keys} keys in {stats.wall_s:.2f} s "
        f"({stats.loops} pass{'es' if stats.loops != 1 else ''})",
        file=sys.stderr,
    )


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
