"""`swarm analyze LOG [--json]`, the one hot command, without typer: its body, its tables and its
exit codes, and `direct` (the command line parsed by hand, tools.entry).

Why without typer: importing typer, its vendored click and its pydantic coercion is a tenth of
the command's 1 s budget (docs/BENCHMARKS.md); the typer command (tools.log_commands.analyze)
runs the same `run`, so what the command does is the same either way.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.markup import escape
from rich.table import Table

# The reader (mcap, zstd), the analysis and msgspec are imported by `run`.
if TYPE_CHECKING:
    from tools.analyze import LogAnalysis

EXIT_BAD_INPUT = 2
EXIT_INCOMPLETE = 4  # the log ends before its run did (a truncated log)
VERDICT_CODES = {"success": 0, "failed": 1, "incomplete": EXIT_INCOMPLETE}
_out = Console()
_err = Console(stderr=True)


def print_error(message: str) -> int:
    """One line on stderr; the bad-input exit code."""
    # escaped: paths and log contents are text, not rich markup (`[x].mcap`, `[[agents]]`)
    _err.print(f"[red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return EXIT_BAD_INPUT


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


def run(log: str, as_json: bool) -> int:
    """Analyse the log, print its metrics and links (or one JSON object); the exit code: 0
    success, 1 a failed mission, 2 a bad log, 4 a log that ends before its run did."""
    from tools.analyze import analyze_log
    from tools.logs import LogError, open_log
    from tools.report import metrics_table

    try:
        result = analyze_log(open_log(log))
    except LogError as exc:
        return print_error(str(exc))
    if as_json:
        import msgspec

        print(msgspec.json.encode(result.to_json()).decode())
    else:
        m = result.metrics
        note = "  [red](truncated log)[/]" if result.truncated else ""
        title = f"{escape(m.scenario)}  {escape(Path(log).name)}{note}"
        ends = f"the log ends at t = {m.t_end_s:.2f} s, before the run did"
        why = ends if result.incomplete else ""
        _out.print(metrics_table(m, title=title, incomplete=why))
        _out.print(links_table(result))
    return VERDICT_CODES[result.verdict]


def direct(argv: Sequence[str]) -> int | None:
    """`swarm analyze LOG [--json]` run without typer's parsing, its exit code; None for any
    other command line, which typer parses as usual. Only these two shapes are taken, the log a
    plain path; `--help`, other options, `--` and a path that starts with `-` go through typer."""
    if not argv or argv[0] != "analyze":
        return None
    rest = list(argv[1:])
    as_json = "--json" in rest
    if as_json:
        rest.remove("--json")
    if len(rest) != 1 or rest[0].startswith("-"):
        return None
    try:
        return run(rest[0], as_json)
    except KeyboardInterrupt:
        return 130  # as typer: interrupted, no traceback
    except BrokenPipeError:  # `swarm analyze LOG | head`: as typer, exit 1 without a traceback
        _quiet_stdout()
        return 1


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that flushing it at exit raises no second BrokenPipeError."""
    import contextlib
    import os

    # stdout that is no file (captured) has nothing to flush into a pipe
    with contextlib.suppress(OSError, ValueError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
