"""Deadlock detection and right-hand-rule resolution (docs/METHOD.md, "Deadlock").

After Chen, Guo and Li (IEEE TAC 2024, IMPC-DR): an agent is in deadlock when its plan's
terminal point has stopped approaching the sub-goal over a window while the rows of a
neighbour in the way are imposed (in_the_way: one coming our way, parked at its exit slot or
silent; not one in a queue) and it is still away from the sub-goal. Resolution moves the cost's
target to the right of the agent's way to its sub-goal, by more each window the deadlock lasts
(the adaptive part), and for the first window of each level aims from a point a little back
from where the agent is: a jam of agents pressed against each other has no room to turn in
until it loosens. Each window of progress takes a level off again, so a pair that has begun to
pass keeps to its side until it has. Only the cost changes: every hard row (tube, limits,
separation) is the same, so the ladder and the recursive-feasibility argument are untouched.
Two agents that meet head-on both turn to their own right and pass each other, as in road
traffic.

Pure functions on a frozen state; the planner keeps the state in PlanState.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from agents.apt import APT
from swarm_runtime.config.planner import PlannerConfig


@dataclass(frozen=True)
class Deadlock:
    """What detection keeps between steps."""

    gaps: tuple[float, ...] = ()  # terminal point's horizontal distance to the sub-goal, last W
    level: int = 0  # windows the current deadlock has lasted; 0: no deadlock
    stuck_for: int = 0  # steps since the current deadlock's last level change
    retreating: bool = False  # the first window after the level rose: backing off

    @property
    def active(self) -> bool:
        return self.level > 0


def in_the_way(
    cfg: PlannerConfig,
    position: np.ndarray,
    subgoal: np.ndarray,
    neighbours: Sequence[APT],
    imposed: np.ndarray,
    t: float,
) -> bool:
    """Whether a neighbour agent whose rows were imposed stands in our way and will not clear
    it by going on: near (within 2 r') and ahead of us towards the sub-goal, and coming our way
    (its way to its own sub-goal turns back against ours), or parked at its exit slot (within
    deadlock_distance of a sub-goal that is its slot, APT.final), or not cooperating (silent or
    dead). A neighbour ahead that goes our way, or waits where its sub-goal is (a queue held
    before a blocked stretch), is a queue, not a deadlock: it clears the way as its own clears,
    and turning out of a queue only crowds the tube. One that does not say where it is going
    (APT.subgoal None) is taken as going our way."""
    here = np.asarray(position, dtype=float)[:2]
    way = np.asarray(subgoal, dtype=float)[:2] - here
    length = float(np.linalg.norm(way))
    if length <= cfg.deadlock_distance:
        return False
    ours = way / length
    ids = {int(j) for j in imposed if j >= 0}
    for apt in neighbours:
        if apt.agent_id not in ids:
            continue
        there = apt.at(np.array([t]))[0, :2]
        ahead = there - here
        if float(np.linalg.norm(ahead)) > 2.0 * cfg.r_safe or float(ahead @ ours) <= 0.0:
            continue
        if not apt.cooperative:
            return True
        if apt.subgoal is None:
            continue
        theirs = np.asarray(apt.subgoal, dtype=float)[:2] - there
        there_already = float(np.linalg.norm(theirs)) <= cfg.deadlock_distance
        if there_already and apt.final:  # parked at its exit slot for good
            return True
        if not there_already and float(theirs @ ours) <= 0.0:  # coming our way
            return True
    return False


def window_steps(cfg: PlannerConfig) -> int:
    """The detection window in planning steps (at least 2)."""
    return max(2, math.ceil(cfg.deadlock_window_s / cfg.h - 1e-9))


def update(
    cfg: PlannerConfig,
    dl: Deadlock,
    terminal: np.ndarray,
    subgoal: np.ndarray,
    in_the_way: bool | Callable[[], bool],
) -> Deadlock:
    """The state after a solved plan: its terminal point, the sub-goal it was planned for, and
    whether a neighbour in the way had its rows imposed (asked only when it matters)."""
    W = window_steps(cfg)
    gap = float(np.linalg.norm(np.asarray(terminal)[:2] - np.asarray(subgoal)[:2]))
    gaps = (*dl.gaps, gap)[-W:]
    progress = gaps[0] - gaps[-1] if len(gaps) == W else math.inf
    if gap <= cfg.deadlock_distance:
        return Deadlock(gaps=gaps if not dl.active else (gap,))
    if progress >= cfg.deadlock_progress and not dl.active:
        return Deadlock(gaps=gaps)
    blocked = in_the_way() if callable(in_the_way) else in_the_way
    if not blocked or progress >= cfg.deadlock_progress:
        # Where it wanted to be, free of its neighbours, or moving on: the deadlock winds down
        # one level per window (at once when free or there), so that a pair that has just
        # begun to pass keeps to its side until it has.
        if not dl.active:
            return Deadlock(gaps=gaps)
        if gap <= cfg.deadlock_distance or not blocked:
            return Deadlock(gaps=(gap,))
        if dl.stuck_for + 1 >= W:
            return Deadlock(gaps=gaps, level=dl.level - 1)
        return Deadlock(gaps=gaps, level=dl.level, stuck_for=dl.stuck_for + 1)
    if not dl.active:
        return Deadlock(gaps=gaps, level=1, retreating=True)
    if dl.stuck_for + 1 >= W:  # a whole window more without progress: turn further
        level = min(dl.level + 1, cfg.deadlock_max_level)
        return Deadlock(gaps=gaps, level=level, retreating=level > dl.level)
    return Deadlock(gaps=gaps, level=dl.level, stuck_for=dl.stuck_for + 1, retreating=dl.retreating)


def target(
    cfg: PlannerConfig, dl: Deadlock, position: np.ndarray, subgoal: np.ndarray
) -> np.ndarray:
    """The cost's target: the sub-goal, or, in deadlock, the sub-goal moved to the right of the
    way there by deadlock_shift per level (horizontal; the altitude is the sub-goal's)."""
    g = np.asarray(subgoal, dtype=float)
    if not dl.active or cfg.deadlock_resolution == "off":
        return g
    way = g[:2] - np.asarray(position, dtype=float)[:2]
    length = float(np.linalg.norm(way))
    if length < 1e-9:
        return g
    unit = way / length
    right = np.array([unit[1], -unit[0]])
    moved = g.copy()
    if dl.retreating and cfg.deadlock_retreat > 0.0:  # back off and to the right of here
        moved[:2] = np.asarray(position, dtype=float)[:2] - unit * cfg.deadlock_retreat
    moved[:2] += right * cfg.deadlock_shift * dl.level
    return moved
