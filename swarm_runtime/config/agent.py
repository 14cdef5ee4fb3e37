"""How an agent copes with an imperfect network: the paper assumes synchronous, perfect exchange
of APTs; these settings say what an agent does when that does not hold (docs/METHOD.md,
"Non-cooperative neighbours and relinearisation").

With `delay_handling = false` the agent behaves as the paper assumes: every neighbour APT is taken
as if it were one step old and cooperative, whatever its real age.
"""

from __future__ import annotations

import msgspec


class AgentConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    delay_handling: bool = True
    # Extra separation kept from a neighbour whose APT is older than one step: it may have
    # deviated from it by up to rate x extra age (bounded). Off by default: APTs evaluated by
    # time already place a late neighbour where it said it would be, and a margin that grows
    # with age widens every late pair at once, which crowds the tube (docs/BENCHMARKS.md,
    # "Faults").
    stale_margin_rate: float = 0.0  # m per s of extra age
    stale_margin_max: float = 0.3  # m
    # A neighbour silent this long is non-cooperative: it gets the whole separation, held at the
    # last point of its last APT (it may be dead, frozen or cut off).
    silent_after: float = 0.6  # s: three missed APTs at h = 0.2 s
    # After a (re)start an agent holds (announces a braking plan) until it has heard every
    # other agent's plan, for at most this long (s); 0: it plans from its second step on,
    # heard or not.
    start_wait: float = 1.0
    # No fresh measurement of our own state for this long: do not plan (the last command expires
    # and the vehicle's failsafe brakes to a hover) rather than fly blind.
    state_timeout: float = 0.5  # s
    # Wall clock: plan for the moment the command lands, and slow down when that moment is
    # further away than the lead allows (agents.lead). False: plan as if it landed at once.
    command_lead: bool = True
    lead_quantile: float = 0.9  # of the measured responses the lead covers
    lead_window: int = 25  # steps of responses kept (5 s at h = 0.2 s)
    lead_guard_ms: float = 2.0  # added to the quantile: responses vary from step to step
    lead_grid_ms: float = 10.0  # the lead is a multiple of this
    lead_max_share: float = 0.5  # of h: the most an agent leads by; beyond it, it slows down
    min_speed_share: float = 0.3  # of v_max: the slowest it slows down to

    def __post_init__(self) -> None:
        if min(self.stale_margin_rate, self.stale_margin_max) < 0:
            raise ValueError("stale margins must be >= 0")
        if self.silent_after <= 0 or self.state_timeout <= 0:
            raise ValueError("silent_after and state_timeout must be > 0")
        if not 0 <= self.start_wait <= 60:
            raise ValueError("start_wait must be in [0, 60] s")
        if not (0 < self.lead_quantile <= 1 and 1 <= self.lead_window <= 1000):
            raise ValueError("lead_quantile must be in (0, 1] and lead_window in 1..1000")
        if not (0 <= self.lead_guard_ms <= 1000 and 0 < self.lead_grid_ms <= 1000):
            raise ValueError("lead_guard_ms must be in [0, 1000] and lead_grid_ms in (0, 1000]")
        if not (0 <= self.lead_max_share <= 1 and 0 < self.min_speed_share <= 1):
            raise ValueError("lead_max_share must be in [0, 1] and min_speed_share in (0, 1]")
