"""How far ahead of its measurement a wall-clock agent plans: its command lead, and its speed.

A plan is made from the state measured at run time t and takes effect when its command lands
at the vehicle, R later: the measurement's trip to the agent, the wait behind other processes,
the solve, the command's trip back. Planned as if it took effect at t, it would be flown from
wherever the previous plan has meanwhile taken the vehicle, with inputs meant for R earlier;
on a busy computer R is tens of milliseconds and grows, and the tube rows, which the plan keeps
to within millimetres, are met by the plan and missed by the vehicle.

So the agent plans for t + D, its lead: from the state the previous plan brings the vehicle to
by then (the vehicle flies the previous command's schedule meanwhile, `swarm_runtime.world.fly`)
and with a command that says it starts at t + D (`Command.start_ns`). A command that lands by
then is flown exactly as planned; one that lands later is flown from when it lands, by time.
D follows the agent's response as its vehicle measures it (each measured state says when the
agent's newest command landed, `AgentState.cmd_response_ns`: exact on the run clock, whatever the
two processes' clocks, and however far a busy world falls behind the wall clock): its
`lead_quantile` over the last `lead_window` commands plus `lead_guard_ms`, rounded up to
`lead_grid_ms` so that consecutive plans stay whole steps apart (the state observer compares a
plan with the previous one at the same time), raised at once, lowered one grid step at a time
after a whole window that needs less, and at most `lead_max_share` of the planning step h.

An agent whose R needs more lead than that cannot keep up: it slows down. Its speed limit is
v_max D_max / R_q (never below `min_speed_share` v_max), so the distance it covers between the
measurement it planned from and the moment its plan takes effect stays within v_max D_max, what
the hull's wall look-ahead and the neighbours' margins are built for; the limit moves by at
most a_max h / 2 per step, so the velocity rows stay reachable from the current speed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from swarm_runtime.config.agent import AgentConfig


@dataclass
class CommandLead:
    """The lead D and the speed share of one agent from its commands' responses (pure)."""

    h: float
    v_max: float
    a_max: float
    config: AgentConfig = field(default_factory=AgentConfig)
    lead_s: float = 0.0
    speed_share: float = 1.0
    late_steps: int = 0  # commands that landed later than the lead they were planned with
    last_response_s: float = 0.0
    _responses: deque[float] = field(default_factory=deque)
    _leads: dict[int, float] = field(default_factory=dict)  # seq -> the lead it was planned with
    _heard: int = 0  # the newest command seq whose landing was told
    _calm: int = 0  # consecutive responses that needed one grid step less

    @property
    def max_lead_s(self) -> float:
        return self.config.lead_max_share * self.h

    def planned(self, seq: int, lead_s: float) -> None:
        """Command `seq` was planned with lead `lead_s`."""
        self._leads[seq] = lead_s
        for old in [s for s in self._leads if s < seq - 2 * self.config.lead_window]:
            del self._leads[old]

    def landed(self, seq: int, response_s: float) -> None:
        """The vehicle says command `seq` landed `response_s` after the measurement it was
        planned from; each command counts once. Sets the lead and the speed for what follows."""
        if seq <= self._heard or not math.isfinite(response_s):
            return
        self._heard = seq
        c = self.config
        response = max(response_s, 0.0)
        self.last_response_s = response
        if response > self._leads.get(seq, self.lead_s) + 1e-9:
            self.late_steps += 1
        self._responses.append(response)
        while len(self._responses) > c.lead_window:
            self._responses.popleft()
        need = float(np.quantile(list(self._responses), c.lead_quantile)) + c.lead_guard_ms * 1e-3
        self._set_lead(need)
        self._set_speed(need)

    def _set_lead(self, need: float) -> None:
        grid = self.config.lead_grid_ms * 1e-3
        want = min(math.ceil(need / grid - 1e-9) * grid, self.max_lead_s)
        if want > self.lead_s + 1e-12:
            self.lead_s, self._calm = want, 0
        elif want < self.lead_s - 1e-12:
            self._calm += 1
            if self._calm >= self.config.lead_window:
                self.lead_s, self._calm = max(self.lead_s - grid, 0.0), 0
        else:
            self._calm = 0

    def _set_speed(self, need: float) -> None:
        c = self.config
        target = 1.0 if need <= self.max_lead_s else max(self.max_lead_s / need, c.min_speed_share)
        step = 0.5 * self.a_max * self.h / self.v_max  # a_max h / 2, as a share of v_max
        self.speed_share = min(max(target, self.speed_share - step), self.speed_share + step, 1.0)
