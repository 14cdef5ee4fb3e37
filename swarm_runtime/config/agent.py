"""How an agent copes with an imperfect network: the paper assumes synchronous, perfect exchange
of APTs; these settings say what an agent does when that does not hold (docs/METHOD.md,
"Non-cooperative neighbours and relinearisation").

With `delay_handling = false` the agent behaves as the paper assumes: every neighbour APT is taken
as if it were one step old and cooperative, whatever its real age.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

from swarm_runtime.config.constraints import NonNegative, Positive, Prob, Share, check_fields


class AgentConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    delay_handling: bool = True
    # Extra separation kept from a neighbour whose APT is older than one step: it may have
    # deviated from it by up to rate x extra age (bounded). Off by default: APTs evaluated by
    # time already place a late neighbour where it said it would be, and a margin that grows
    # with age widens every late pair at once, which crowds the tube (docs/BENCHMARKS.md,
    # "Faults").
    stale_margin_rate: NonNegative = 0.0  # m per s of extra age
    stale_margin_max: NonNegative = 0.3  # m
    # A neighbour silent this long is non-cooperative: it gets the whole separation, held at the
    # last point of its last APT (it may be dead, frozen or cut off).
    silent_after: Positive = 0.6  # s: three missed APTs at h = 0.2 s
    # After a (re)start an agent holds (announces a braking plan) until it has heard every
    # other agent's plan, for at most this long (s); 0: it plans from its second step on,
    # heard or not.
    start_wait: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 1.0  # s
    # No fresh measurement of our own state for this long: do not plan (the last command expires
    # and the vehicle's failsafe brakes to a hover) rather than fly blind.
    state_timeout: Positive = 0.5  # s
    # Wall clock: plan for the moment the command lands, and slow down when that moment is
    # further away than the lead allows (agents.lead). False: plan as if it landed at once.
    command_lead: bool = True
    lead_quantile: Share = 0.9  # of the measured responses the lead covers
    # Steps of responses kept (5 s at h = 0.2 s).
    lead_window: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 25
    # Added to the quantile: responses vary from step to step.
    lead_guard_ms: Annotated[float, msgspec.Meta(ge=0.0, le=1000.0)] = 2.0
    # The lead is a multiple of this.
    lead_grid_ms: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 10.0
    lead_max_share: Prob = 0.5  # of h: the most an agent leads by; beyond it, it slows down
    min_speed_share: Share = 0.3  # of v_max: the slowest it slows down to

    def __post_init__(self) -> None:
        check_fields(self)  # the bounds are on the fields; none spans several fields
