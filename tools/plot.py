"""`swarm plot`: the paper's figures from a recorded run (matplotlib, Agg backend, PNG and GIF).

- snapshots.png: four moments of the flight, each with the tube (current wall, effective
  boundary, nominal wall), the agents' local hulls, the agents as circles of radius r'_min/2 and
  their APTs, and the obstacles' footprints;
- min_distance.png: the smallest true inter-agent distance (ellipsoidal metric) over time, with
  the r'_min and r_min lines;
- clearance.png: each agent's signed clearance to the effective tube (sideways and to the
  altitude band, as the metrics define it) over time;
- solve_hist.png: histogram of the planners' step times (total and QP alone);
- flight.gif: the whole flight, one frame per `frame_every_s` of run time (PillowWriter).

Everything is read in one pass: the frames come from tools.scene_replay (the same state the
Foxglove scene shows), the time series from every true state, tube state and diagnostic of the log.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot is imported: no display, no GUI toolkit

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Ellipse, Polygon

from swarm_runtime.messages import AgentState, Diag, Message, ObstacleMsg, TubeState
from swarm_runtime.metrics import pairwise_min, truth_clearance
from swarm_runtime.scene_builder import agent_color, boundaries
from tools.logs import LogMessage, LogReader
from tools.scene_replay import Frame, RunContext, frames, run_context
from tube_service.runner import tube_from_msg
from tube_service.tube import Tube

SNAPSHOTS = 4
MAX_GIF_FRAMES = 200
DPI = 110


class PlotError(Exception):
    """Nothing sensible to plot (one line, exit code 2 in the CLI)."""


@dataclass
class Series:
    """What the time-series figures need, collected while the frames are walked."""

    truth: dict[int, dict[int, np.ndarray]] = field(default_factory=lambda: defaultdict(dict))
    tubes: list[TubeState] = field(default_factory=list)
    diags: list[Diag] = field(default_factory=list)

    def add(self, m: LogMessage, kind: str, msg: Message) -> None:
        if kind == "truth" and isinstance(msg, AgentState):
            self.truth[msg.stamp_ns][msg.agent_id] = np.asarray(msg.p, dtype=float)
        elif isinstance(msg, TubeState):
            self.tubes.append(msg)
        elif isinstance(msg, Diag):
            self.diags.append(msg)


def _tube_at(tubes: list[TubeState]) -> Callable[[int], Tube | None]:
    """t_ns -> the Tube in force (newest state stamped at or before t), built once per state."""
    ordered = sorted(tubes, key=lambda m: (m.stamp_ns, m.seq))
    stamps = [m.stamp_ns for m in ordered]
    built: dict[int, Tube] = {}

    def at(t_ns: int) -> Tube | None:
        idx = int(np.searchsorted(stamps, t_ns, side="right")) - 1
        if idx < 0:
            return None
        if idx not in built:
            built[idx] = tube_from_msg(ordered[idx])
        return built[idx]

    return at


def separation(series: Series, theta_z: float) -> tuple[np.ndarray, np.ndarray]:
    """(t s, min ellipsoidal distance) over the ticks with at least two true states."""
    t, d = [], []
    for t_ns in sorted(series.truth):
        pts = series.truth[t_ns]
        if len(pts) >= 2:
            t.append(t_ns * 1e-9)
            d.append(pairwise_min(np.array([pts[i] for i in sorted(pts)]), theta_z))
    return np.asarray(t), np.asarray(d)


def clearances(series: Series) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per agent: (t s, signed clearance of the true centre to the effective tube), altitude
    band included: the metrics' definition (`truth_clearance`), so the curves' minimum is the
    `min tube clearance` that `swarm analyze` reports."""
    tube_at = _tube_at(series.tubes)
    out: dict[int, tuple[list[float], list[float]]] = defaultdict(lambda: ([], []))
    for t_ns in sorted(series.truth):
        tube = tube_at(t_ns)
        if tube is None:
            continue
        for i, p in series.truth[t_ns].items():
            out[i][0].append(t_ns * 1e-9)
            out[i][1].append(float(truth_clearance(tube, p[:3])))
    return {i: (np.asarray(a), np.asarray(b)) for i, (a, b) in sorted(out.items())}


# -- drawing ----------------------------------------------------------------------------------


def _draw_tube(ax: Axes, frame: Frame) -> None:
    if frame.nominal is not None and frame.nominal is not frame.tube:
        nominal = boundaries(frame.nominal)
        for side in nominal["wall"] if nominal is not None else ():
            ax.plot(side[:, 0], side[:, 1], color="0.6", lw=0.8, ls=":")
    walls = boundaries(frame.tube) if frame.tube is not None else None
    if walls is None:
        return
    for side in walls["wall"]:
        ax.plot(side[:, 0], side[:, 1], color="tab:blue", lw=1.2)
    left, right = walls["effective"]
    for side in (left, right):
        ax.plot(side[:, 0], side[:, 1], color="tab:blue", lw=0.8, ls="--")
    ax.fill(np.r_[left[:, 0], right[::-1, 0]], np.r_[left[:, 1], right[::-1, 1]],
            color="tab:blue", alpha=0.06, lw=0)  # fmt: skip


def _draw_obstacle(ax: Axes, o: ObstacleMsg, t_ns: int) -> None:
    dt = max(t_ns - o.stamp_ns, 0) * 1e-9
    x, y = o.position[0] + o.velocity[0] * dt, o.position[1] + o.velocity[1] * dt
    style = {"facecolor": "tab:red", "alpha": 0.45, "edgecolor": "darkred"}
    if o.shape == "box":
        c, s = np.cos(o.heading), np.sin(o.heading)
        hx, hy = o.size
        corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]]) @ [[c, s], [-s, c]]
        ax.add_artist(Polygon(corners + np.array([x, y]), closed=True, **style))
    else:
        ax.add_artist(
            Ellipse((x, y), 2 * o.size[0], 2 * o.size[1], angle=np.degrees(o.heading), **style)
        )


def draw_frame(ax: Axes, frame: Frame, r_safe: float) -> None:
    """One picture of the flight: tube, hulls, APTs, agents (r'_min/2 circles), obstacles."""
    _draw_tube(ax, frame)
    for i, h in sorted(frame.hulls.items()):
        if h.vertices:
            ax.add_artist(Polygon(np.asarray(h.vertices), closed=True, fill=False,
                                 edgecolor=agent_color(i)[:3], lw=0.8, alpha=0.7))  # fmt: skip
    for i, apt in sorted(frame.apts.items()):
        if apt.points:
            pts = np.asarray(apt.points)
            ax.plot(pts[:, 0], pts[:, 1], color=agent_color(i)[:3], lw=0.7, alpha=0.6)
    for i, s in sorted(frame.agents.items()):
        ax.add_artist(Circle(s.p[:2], r_safe / 2, color=agent_color(i)[:3], alpha=0.85))
    for _, o in sorted(frame.obstacles.items()):
        _draw_obstacle(ax, o, frame.t_ns)
    ax.set_aspect("equal")
    ax.set_title(f"t = {frame.t_ns * 1e-9:.1f} s", fontsize=9)


def _legend() -> list[Line2D]:
    return [
        Line2D([], [], color="tab:blue", lw=1.2, label="tube wall"),
        Line2D([], [], color="tab:blue", lw=0.8, ls="--", label="effective boundary"),
        Line2D([], [], color="0.6", lw=0.8, ls=":", label="nominal wall"),
        Line2D([], [], color="0.3", marker="o", ls="", label="agent (r'_min / 2)"),
        Line2D([], [], color="0.3", lw=0.8, label="local hull / APT"),
        Line2D([], [], color="tab:red", lw=4, alpha=0.45, label="obstacle"),
    ]


def _limits(all_frames: list[Frame]) -> tuple[tuple[float, float], tuple[float, float]]:
    """Axis limits that hold every frame's tube and agents (so the animation does not jump)."""
    pts = []
    for f in all_frames:
        walls = boundaries(f.tube) if f.tube is not None else None
        if walls is not None:
            pts.extend(np.vstack(walls["wall"]))
        pts.extend(np.asarray(s.p[:2]) for s in f.agents.values())
        for o in f.obstacles.values():  # as reported; reach of the footprint around it
            r = max(o.size)
            pts.extend([np.add(o.position, (-r, -r)), np.add(o.position, (r, r))])
    xy = np.asarray(pts).reshape(-1, 2)
    lo, hi = xy.min(axis=0) - 0.3, xy.max(axis=0) + 0.3
    return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


def _snapshot_frames(all_frames: list[Frame], n: int = SNAPSHOTS) -> list[Frame]:
    idx = np.unique(np.linspace(0, len(all_frames) - 1, n).round().astype(int))
    return [all_frames[i] for i in idx]


def _finish(fig: Figure, path: Path, note: str) -> Path:
    """Lay out, mark a truncated log's figure as such (`note`), write and close."""
    if note:
        fig.text(0.01, 0.005, note, color="tab:red", fontsize=7, ha="left", va="bottom")
    fig.tight_layout(rect=(0, 0.03 if note else 0, 1, 1))
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_snapshots(
    all_frames: list[Frame], r_safe: float, path: Path, title: str, note: str = ""
) -> Path:
    chosen = _snapshot_frames(all_frames)
    xlim, ylim = _limits(all_frames)
    wide = (xlim[1] - xlim[0]) >= (ylim[1] - ylim[0])
    shape = (len(chosen), 1) if wide else (1, len(chosen))
    fig, axes = plt.subplots(*shape, figsize=(10, 2.6 * len(chosen)) if wide else (12, 5))
    for ax, frame in zip(np.atleast_1d(axes), chosen, strict=True):
        draw_frame(ax, frame, r_safe)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_ylabel("y (m)")
    np.atleast_1d(axes)[-1].set_xlabel("x (m)")
    np.atleast_1d(axes)[0].legend(handles=_legend(), loc="upper right", fontsize=6, ncol=6)
    fig.suptitle(title)
    return _finish(fig, path, note)


def plot_separation(series: Series, ctx: RunContext, path: Path, note: str = "") -> Path:
    cfg = ctx.scenario.planner
    t, d = separation(series, cfg.theta_z)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, d, color="tab:blue", lw=1.2, label="min distance (true)")
    ax.axhline(cfg.r_safe, color="tab:orange", ls="--", label="r'_min")
    ax.axhline(cfg.r_min, color="tab:red", ls=":", label="r_min")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("min inter-agent distance (m)")
    ax.set_title("smallest true distance between agents (ellipsoidal metric)", fontsize=9)
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return _finish(fig, path, note)


def plot_clearance(series: Series, path: Path, note: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for i, (t, c) in clearances(series).items():
        ax.plot(t, c, color=agent_color(i)[:3], lw=0.9, label=f"agent {i}")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("clearance to effective tube (m)")
    ax.set_title("clearance of each agent's true centre (sideways and altitude band)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=6, ncol=max(2, len(ax.lines) // 8))
    return _finish(fig, path, note)


def plot_solve_hist(series: Series, path: Path, note: str = "") -> Path:
    total = np.array([d.total_ms for d in series.diags])
    qp = np.array([d.solve_ms for d in series.diags])
    fig, ax = plt.subplots(figsize=(7, 3.5))
    if total.size:
        bins = np.linspace(0.0, max(float(total.max()), 1e-3), 40)
        ax.hist(total, bins=bins, alpha=0.6, label=f"step (mean {total.mean():.2f} ms)")
        ax.hist(qp, bins=bins, alpha=0.6, label=f"QP alone (mean {qp.mean():.2f} ms)")
        ax.legend(fontsize=8)
    ax.set_xlabel("solve time (ms)")
    ax.set_ylabel("planning steps")
    ax.set_title("planner step times, all agents", fontsize=9)
    ax.set_yscale("log")
    return _finish(fig, path, note)


def plot_animation(
    all_frames: list[Frame], r_safe: float, path: Path, frame_every_s: float, note: str = ""
) -> Path:
    step = max(1, int(np.ceil(len(all_frames) / MAX_GIF_FRAMES)))
    chosen = all_frames[::step]
    xlim, ylim = _limits(all_frames)
    aspect = (ylim[1] - ylim[0]) / max(xlim[1] - xlim[0], 1e-9)
    fig, ax = plt.subplots(figsize=(8, max(2.5, min(8.0, 7 * aspect + 1.0))))
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.15, top=0.9)

    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(handles=_legend(), loc="upper right", fontsize=6, ncol=3)  # kept across frames
    if note:
        fig.text(0.01, 0.01, note, color="tab:red", fontsize=7, ha="left", va="bottom")
    fps = max(1, round(1.0 / (frame_every_s * step)))
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi=80):
        for frame in chosen:
            # Replace the last frame's artists rather than ax.clear(): the axes (ticks, labels,
            # limits) are set up once; one draw per frame (FuncAnimation draws twice).
            for artist in [*ax.lines, *ax.patches, *ax.collections, *ax.artists]:
                artist.remove()
            draw_frame(ax, frame, r_safe)
            ax.set_xlim(*xlim)
            ax.set_ylim(*ylim)
            writer.grab_frame()
    plt.close(fig)
    return path


def plot_log(
    reader: LogReader, out: Path, animation: bool = True, frame_every_s: float = 0.2
) -> list[Path]:
    """Write every figure of a log into `out` (created); the paths written."""
    ctx = run_context(reader)
    series = Series()
    all_frames = [
        f for f in frames(reader, ctx, round(frame_every_s * 1e9), series.add) if f.agents
    ]
    if not all_frames or not series.truth:
        raise PlotError(f"{reader.path}: no agent states in the log, nothing to plot")
    out.mkdir(parents=True, exist_ok=True)
    r_safe = ctx.scenario.planner.r_safe
    title = f"{ctx.scenario.name}  run {ctx.keys.run_id}"
    end = all_frames[-1].t_ns * 1e-9
    note = (
        f"truncated log: it ends at t = {end:.1f} s, before the run did" if reader.truncated else ""
    )
    files = [
        plot_snapshots(all_frames, r_safe, out / "snapshots.png", title, note),
        plot_separation(series, ctx, out / "min_distance.png", note),
        plot_clearance(series, out / "clearance.png", note),
        plot_solve_hist(series, out / "solve_hist.png", note),
    ]
    if animation:
        gif = out / "flight.gif"
        files.append(plot_animation(all_frames, r_safe, gif, frame_every_s, note))
    return files
