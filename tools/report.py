"""The run summary: the paper's Table 2 beside this run's figures, as a rich table."""

from __future__ import annotations

from rich.markup import escape
from rich.table import Table

from swarm_runtime.metrics import Metrics

# Table 2 of the paper (Drones 2026, 10, 177) and its hardware section, for the scenarios that
# reconstruct them: t_finish (s), mean and max solve time (ms), d_min (m).
PAPER: dict[str, dict[str, float]] = {
    "paper-static-10": {"t_finish_s": 42.20, "solve_mean_ms": 0.97, "solve_max_ms": 226.32,
                        "d_min_m": 0.4985, "s_margin_pct": 24.62},
    "paper-dynamic-12": {"t_finish_s": 49.20, "solve_mean_ms": 2.95, "solve_max_ms": 43.82,
                         "d_min_m": 0.4062, "s_margin_pct": 1.55},
    "hw-static-4": {"t_finish_s": 45.0, "d_min_m": 0.5399},
    "hw-dynamic-3": {"t_finish_s": 34.0, "d_min_m": 0.4996, "min_obstacle_distance_m": 0.6096},
}  # fmt: skip

ROWS: list[tuple[str, str, str]] = [
    ("t_finish_s", "t_finish", "{:.2f} s"),
    ("solve_mean_ms", "t_solve mean", "{:.3f} ms"),
    ("solve_p50_ms", "t_solve p50", "{:.3f} ms"),
    ("solve_p99_ms", "t_solve p99", "{:.3f} ms"),
    ("solve_max_ms", "t_solve max", "{:.3f} ms"),
    ("d_min_m", "d_min (true)", "{:.4f} m"),
    ("d_min_planned_m", "d_min (planned)", "{:.4f} m"),
    ("s_margin_pct", "s_margin", "{:.2f} %"),
    ("min_boundary_clearance_m", "min tube clearance", "{:.4f} m"),
    ("min_obstacle_distance_m", "min obstacle distance", "{:.4f} m"),
    ("collisions", "collisions (< r_min)", "{}"),
    ("obstacle_collisions", "obstacle collisions (< r_min/2)", "{}"),
    ("planned_separation_violations", "planned pairs < r'_min", "{}"),
    ("tube_violations", "tube violations", "{}"),
    ("mean_live_rows", "live rows (mean)", "{:.1f}"),
]


def _fmt(value: object, pattern: str) -> str:
    if value is None:
        return "-"
    return pattern.format(value)


def metrics_table(m: Metrics, title: str | None = None, incomplete: str = "") -> Table:
    """The summary table; `incomplete`: why the verdict is "incomplete" (a log that ends before
    its run did), "" for a run that ended."""
    paper = PAPER.get(m.scenario, {})
    # the scenario name is the user's text, not rich markup
    table = Table(title=title or f"{escape(m.scenario)}  seed {m.seed}  activation {m.activation}")
    table.add_column("metric")
    table.add_column("this run", justify="right")
    table.add_column("paper", justify="right")
    table.add_row("arrived", f"{m.arrived}/{m.agents}", "")
    for key, label, pattern in ROWS:
        table.add_row(label, _fmt(getattr(m, key), pattern), _fmt(paper.get(key), pattern))
    fallbacks = ", ".join(f"rung {k}: {v}" for k, v in sorted(m.fallbacks.items())) or "none"
    table.add_row("fallbacks", fallbacks, "")
    if m.deadlocks:
        deadlocks = f"{m.deadlocks}, {m.deadlocks_resolved} resolved, {m.deadlock_s:.1f} agent-s"
        table.add_row("deadlocks", deadlocks, "")
    for i in m.holding:
        table.add_row(f"not arrived: {i}", m.holding_why.get(str(i), ""), "")
    failed = m.failed
    verdict = "[green]success[/]" if not failed else "[red]failed:[/] " + ", ".join(failed)
    if incomplete:
        verdict = f"[yellow]incomplete:[/] {escape(incomplete)}"
    elif not m.synchronous and not m.planned_ok:
        verdict += " (planned separation not required: faults or the wall clock)"
    table.add_row("verdict", verdict, "")
    return table
