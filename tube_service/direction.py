"""Agents that travel a tube from its end to its start.

The hulls (tube_service.hull), the queues before blocked stretches (core.queue_starts) and the
exit rows (tube_service.exits) measure progress as arc length from the tube's start. An agent
going the other way gets the same machinery on the reversed tube (Tube.reversed: arc length
from the tube's end, the left normal flipped), so nothing in it needs a direction: its lane,
its wait and its sub-goal's station are kept in that frame, and the blocked stretches are
mirrored into it. The hull it is given is a region of the plane, the same in either frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from tube_service.hull import AgentTask
from tube_service.tube import Tube
from tube_service.wall_motion import WallMotion


def travels_from_end(tube: Tube, start_xy: Sequence[float], exit_xy: Sequence[float]) -> bool:
    """The agent's exit lies nearer the tube's start than its own start does."""
    return tube.project(exit_xy) < tube.project(start_xy)


def mirrored_task(task: AgentTask, length: float) -> AgentTask:
    """A task in the reversed tube's frame: lane offsets flip with the normal, and a wait at arc
    length s is one at length - s."""
    wait = None if task.wait_s is None else length - task.wait_s
    return AgentTask(lane=-task.lane, exit_slot=task.exit_slot, wait_s=wait)


def mirrored_blocked(
    blocked: Sequence[tuple[float, float]], length: float
) -> tuple[tuple[float, float], ...]:
    """Blocked arc-length intervals of a tube of this length, on its reversed tube."""
    return tuple(sorted((length - b, length - a) for a, b in blocked))


class DerivedTubes:
    """A tube derived from each tube asked for (`derive`), made once while it is in use.

    The elastic tube hands out the same Tube object for as long as it does not move, so a
    derived tube is kept while it is asked for: `begin_step` forgets those not asked for in the
    step before.
    """

    def __init__(self, derive: Callable[[Tube], Tube | None]) -> None:
        self._derive = derive
        self._now: dict[int, tuple[Tube, Tube | None]] = {}
        self._before: dict[int, tuple[Tube, Tube | None]] = {}

    def begin_step(self) -> None:
        self._before, self._now = self._now, {}

    def get(self, tube: Tube) -> Tube | None:
        key = id(tube)
        hit = self._now.get(key) or self._before.get(key)
        if hit is None or hit[0] is not tube:
            hit = (tube, self._derive(tube))
        self._now[key] = hit
        return hit[1]


class ReversedView:
    """Reversed tubes and wall motions (DerivedTubes of Tube.reversed); the nominal tube's
    reversal is kept for good."""

    def __init__(self, nominal: Tube) -> None:
        self._nominal = (nominal, nominal.reversed())
        self._cache = DerivedTubes(Tube.reversed)

    def begin_step(self) -> None:
        self._cache.begin_step()

    def tube(self, tube: Tube) -> Tube:
        if tube is self._nominal[0]:
            return self._nominal[1]
        out = self._cache.get(tube)
        assert out is not None  # a reversal always exists
        return out

    def motion(self, motion: WallMotion | None) -> WallMotion | None:
        return None if motion is None else motion.reversed(self.tube)
