"""The run's clock on an agent's host, followed from the world's wall ticks.

With its own MAVLink vehicle an agent no longer receives states stamped by the world, yet its
state, APT and plan must be stamped in the run's time, which the tube service and the other
agents share. Under the wall clock the world publishes a ClockTick (phase "wall") every loop;
this object turns those ticks into "run time now" on the local monotonic clock.

A tick stamped t and received at local time r says the run time was at least t at r (it was sent
before it arrived). The offset t - r is largest for the tick that was delayed least, so the
estimate is the largest offset seen in the last `window` seconds: robust to a tick this process
pumped late because it was busy planning, and still following a host clock that drifts. The
estimate never runs backwards.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable


class RunClock:
    def __init__(self, window: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        if window <= 0:
            raise ValueError("window must be > 0")
        self.window = window
        self._clock = clock
        self._offsets: deque[tuple[float, float]] = deque()  # (received at, t - received at)
        self._last = 0.0

    @property
    def started(self) -> bool:
        """True once a tick has been heard: before that there is no run time yet."""
        return bool(self._offsets)

    def observe(self, t_ns: int, received: float | None = None) -> None:
        """A wall tick stamped t_ns (run clock) arrived at local time `received` (default now)."""
        r = self._clock() if received is None else received
        offset = t_ns * 1e-9 - r
        while self._offsets and self._offsets[-1][1] <= offset:
            self._offsets.pop()  # dominated: older and not larger (a monotone deque of maxima)
        self._offsets.append((r, offset))
        while len(self._offsets) > 1 and self._offsets[0][0] < r - self.window:
            self._offsets.popleft()

    def now_s(self) -> float:
        """Run time now (s); 0.0 before the first tick (the run has not started)."""
        if not self._offsets:
            return 0.0
        self._last = max(self._last, self._clock() + self._offsets[0][1])
        return self._last

    def now_ns(self) -> int:
        return round(self.now_s() * 1e9)
