"""The planner's typed configuration, with the paper's Table 1 defaults (Drones 2026, 10, 177).

The paper publishes no cost weights; ours are chosen so the reference scenarios finish no slower
than the paper's and are documented in docs/REPRODUCTION.md.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import msgspec

from swarm_runtime.config.constraints import (
    NonNegative,
    NonNegativeInt,
    Positive,
    PriceFactor,
    Share,
    check_fields,
)

MAX_K = 200  # horizon steps: the QP grows as K^2 (K = 10000 ran every agent out of memory)
MAX_H = 10.0  # s: a planning step beyond this is no step (h = 1e300 overflowed the world)


class PlannerConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    # Model and horizon.
    h: Annotated[float, msgspec.Meta(gt=0.0, le=MAX_H)] = 0.2  # planning step (s)
    K: Annotated[int, msgspec.Meta(ge=2, le=MAX_K)] = 15  # horizon length (steps)
    # Safety geometry.
    r_phy: Positive = 0.1  # physical radius (m)
    r_min: Positive = 0.2  # deterministic separation, 2 r_phy (m)
    sigma: NonNegative = 0.03  # localisation standard deviation (m)
    # Collision probability threshold.
    delta: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] = 0.0027
    # "derived" gives r'_min = r_min + 2 eps from sigma and delta; the paper sets 0.4 m directly.
    r_min_prime: Positive | Literal["derived"] = 0.4
    theta_z: Positive = 2.0  # vertical scaling of the collision ellipsoid
    # Kinematic limits, with diagonal weighting Theta_v, Theta_u.
    v_max: Positive = 1.0
    a_max: Positive = 2.0
    theta_v: tuple[Positive, Positive, Positive] = (1.0, 1.0, 1.0)
    theta_u: tuple[Positive, Positive, Positive] = (1.0, 1.0, 1.0)
    # "box": per-axis |.| <= limit; "polytope": a polytope inscribed in the norm ball.
    limit_shape: Literal["box", "polytope"] = "box"
    # Facets around z for the polytope approximation.
    polytope_facets: Annotated[int, msgspec.Meta(ge=4)] = 8
    # Cost weights (stage, terminal, effort, input variation).
    w_stage: NonNegative = 1.0
    w_terminal: NonNegative = 10.0
    w_u: NonNegative = 0.05
    w_d: NonNegative = 0.5
    # Collision constraint activation: the paper's risk rule or the always-on BVC baseline.
    activation: Literal["risk", "always"] = "risk"
    # Added to r'_min in the activation test; 0 is the paper. Not the paper's default: a pair
    # inactive at r'_min exactly has no rows, so its next plans may close in to below r'_min
    # (each agent moves its plan by up to ~0.1 m per step): the margin activates it first.
    activation_margin: NonNegative = 0.2
    # Widen each pair's activation threshold by how far the pair's plans moved per step
    # between their last two versions (the neighbour's APT and our own). A pair tested against
    # a fixed margin activates late when its plans move more than that per step (a crowd
    # pushed against a wall, the start): the new rows ask the pair to separate within a step or
    # two, the hard QP is infeasible and the slack plan comes closer than r'_min. Not the
    # paper's default: it fixes 11 of 12 such generated failures (docs/BENCHMARKS.md).
    activation_drift: bool = True
    # A neighbour heard last more than 1.5 steps ago: its plane is drawn from the last pair of
    # plans the two exchanged ("shared": our plan it last heard, its plan we last heard; both
    # sides draw the same plane and keep to their halves, imposed whatever the activation
    # test says) or from our latest plan ("latest": the pair's planes differ, nothing holds
    # them apart while they cannot hear each other). Only under faults: synchronous APTs are
    # one step old, where both are the paper's pair.
    stale_plane: Literal["shared", "latest"] = "shared"
    # Rows of an active neighbour are imposed from step max(1, k_risk - risk_lead); 0 is the
    # paper (from k_risk). Not the paper's default: rows before k_risk are absent, so the new
    # plans may cross there, and the next step finds the conflict at k_risk = 1 or 2, too late
    # to resolve within a_max (the infeasible hard QPs behind the slack fallbacks). Rows before
    # k_risk are satisfied by the shifted APTs (they are apart there), so imposing them costs
    # no feasibility.
    risk_lead: NonNegativeInt = 15
    # Direction of the separating half-spaces: "per_step" is the paper's (Chen et al.) p_bar_i,k -
    # p_bar_j,k at every step; "held" keeps, on steps where the APTs overlap, the direction of
    # the last step where they were apart (see agents.collision.held_directions). Not the
    # paper's default: APTs that pass through each other flip the per-step direction within the
    # horizon, which no plan can satisfy.
    normals: Literal["per_step", "held"] = "held"
    # Held directions are turned by this much (rad) so that a symmetric pair does not lock
    # side by side (both turn alike: the halves stay complementary). 0 with "per_step".
    normal_twist: float = 0.2
    # Horizontal collision normals: True, False (the paper), or "auto": when the hull's altitude
    # band, less the altitude rows' margins, is lower than theta_z (r'_min + 2 collision_buffer),
    # where no vertical separation the rows ask for fits (Planner._planar).
    planar_normals: bool | Literal["auto"] = "auto"
    # Deadlock (agents.planner.deadlock, after Chen et al.'s IMPC-DR): a plan whose terminal
    # point came less than deadlock_progress (m) nearer its sub-goal over deadlock_window_s,
    # farther than deadlock_distance (m) from it, with the rows of a neighbour in the way
    # imposed (ahead, and coming our way, parked at its exit slot or not cooperating; one
    # going our way or waiting is a queue), is in deadlock. "right_hand" then aims the cost
    # deadlock_shift (m) per level to the right of the way to the sub-goal, for the first
    # window of each level from a point deadlock_retreat (m) back from where the agent is; the
    # level rises each window without progress (up to deadlock_max_level) and falls each window
    # with. Only the cost changes: every hard row is kept. "off": detected and reported, not
    # resolved.
    deadlock_resolution: Literal["off", "right_hand"] = "right_hand"
    deadlock_window_s: Positive = 1.0
    deadlock_progress: Positive = 0.05
    deadlock_distance: NonNegative = 0.3
    deadlock_shift: NonNegative = 0.25
    deadlock_retreat: NonNegative = 0.5
    deadlock_max_level: Annotated[int, msgspec.Meta(ge=1)] = 4
    comm_range: Positive = 5.0  # neighbours farther than this are ignored (m)
    max_neighbours: NonNegativeInt = 12  # collision rows allocated once for this many neighbours
    # State estimate: gain of the observer that corrects the previous plan's prediction by the
    # measurement (1 = plan from the raw measurement, the paper), and the deviation (m) beyond
    # which it resets to the measurement. Not the paper's default: see Planner._estimate.
    state_filter_gain: Share = 0.2
    state_reset: Positive = 0.3
    # Solver.
    # DAQP (dense active set) is the default: OSQP misses the per-step time targets of
    # `python -m tools.bench planner`; OSQP stays supported behind agents/qp.py.
    solver: Literal["osqp", "daqp"] = "daqp"
    time_budget_ms: Positive = 100.0  # over budget the ladder falls to its last rung
    osqp_eps_abs: float = 1e-4
    osqp_eps_rel: float = 1e-4
    osqp_max_iter: int = 4000
    slack_weight: Positive = 1e4  # penalty on slack of tube rows (rung 2)
    # Collision rows cost this many times more to violate than tube rows. 1: neither gives way
    # first. Collision rows much dearer than the wall make a block of agents meeting a narrowing
    # push its wall-side members out of the effective tube: neighbours can share a violated
    # separation, the wall does not move out of the way (measured: docs/REPRODUCTION.md).
    collision_slack_factor: Positive = 1.0
    # ... except against a neighbour whose APT is stale (older than 1.5 steps) or who does not
    # cooperate (silent, dead): its rows cost this many times more (linear part; the rows are
    # scaled). Such a neighbour may not be where, or avoid us as, we assume, so its separation
    # gives way after the tube (measured: docs/BENCHMARKS.md, "Faults").
    stale_collision_price: PriceFactor = 10.0
    # On the slack rung of an agent outside its tube, also solve with the non-cooperative
    # neighbours' rows linearised along their direction to the agent's current position (any
    # direction is valid when the agent keeps the whole separation) and keep the plan that
    # violates its rows less: the previous plan's side can lock an agent against a closing wall
    # beside a frozen neighbour (Planner._relinearised). Never used without a non-cooperative
    # neighbour. False: one solve.
    noncooperative_relinearise: bool = True
    # An agent on the slack rung sends with its APT, per neighbour and point, how far its plan
    # falls short of its half of their separation (AptMsg.shortfalls); that neighbour keeps as
    # much more at the same times on its next step (if the APT is fresh), so a pair's plans
    # still add up to r'_min when one of them could not keep its half. False: the paper.
    shortfall_margin: bool = True
    # The moving obstacles the hull names (HullMsg.obstacles: those whose keep-out region holds
    # the agent, and where each will be) are non-cooperative neighbours: the agent keeps their
    # disc plus r'_min / 2 at every step of its plan, with horizontal normals, priced as a stale
    # neighbour on the slack rung. A hull keeps an agent out of where an obstacle will be only
    # while the agent is outside that region; one the obstacle runs onto had no constraint from
    # it at all. False: the paper (obstacles only through the tube).
    obstacle_rows: bool = True
    # An agent's first step after a (re)start publishes a braking plan (a hover, from rest)
    # instead of solving: it has no neighbour's APT yet, and a plan made without them may close
    # in on a neighbour it has not heard from (docs/REPRODUCTION.md). False: the paper's start,
    # where every agent knows the others' positions.
    announce_first_step: bool = True
    # Step-1 separation rows cost this many times more to violate than the rest: step 1 is
    # flown before the next plan and the planned separation is judged there; a later step's
    # shortfall can still be planned away (and is sent to the neighbour, above).
    first_step_collision_price: PriceFactor = 10.0
    # Rows of later steps cost first_step_collision_price / k^step_price_exponent (at least 1)
    # against a fresh cooperative neighbour: what a step-k shortfall leaves is flown k - 1 steps
    # later, when little can repair it (agents.planner.collision_rows.reach_price_factors).
    # At the default step-1 price, 4 or more leaves step 1 alone priced up (10 / 2^4 < 1).
    step_price_exponent: NonNegative = 2.0
    # Tube and collision rows are tightened by this much (m) so that a solution within the
    # solver's tolerance (OSQP stops at ~1e-4 relative residual) still keeps the true constraint.
    constraint_backoff: NonNegative = 1e-3
    # Tube rows (hull faces and altitude band) are tightened by this much (m), "eps" for the
    # uncertainty margin eps (3 sigma). The paper tightens only the inter-agent distance
    # (r'_min = r_min + 2 eps); without this the true centre of an agent planning along the
    # boundary from a noisy measurement is outside the effective tube about half of the time.
    # 0 is the paper. The altitude band keeps at least 1 mm of room.
    tube_margin: NonNegative | Literal["eps"] = "eps"
    altitude_margin_share: float = 0.25  # the band is tightened by at most this share of its height
    # Collision rows from step 2 on keep this much (m) more than r'_min/2: at the next step they
    # are the step-1 rows, which the new, noisy measurement must still be able to satisfy (an
    # infeasible step 1 sends the step to the slack QP and the planned distance below r'_min;
    # measured: docs/REPRODUCTION.md). 0 is the paper.
    collision_buffer: float = 0.02

    def __post_init__(self) -> None:
        check_fields(self)  # the bounds are on the fields; none spans several fields

    def paper_rules(self) -> PlannerConfig:
        """This config with every safety rule as the paper defines it (where our defaults differ):
        activation at r'_min exactly, rows from k_risk, per-step normals with a z component, no
        tube tightening, no collision buffer, planning from the raw measurement."""
        return msgspec.structs.replace(
            self,
            activation_margin=0.0,
            activation_drift=False,
            deadlock_resolution="off",
            risk_lead=0,
            normals="per_step",
            normal_twist=0.0,
            planar_normals=False,
            tube_margin=0.0,
            collision_buffer=0.0,
            state_filter_gain=1.0,
            shortfall_margin=False,
            announce_first_step=False,
            obstacle_rows=False,
        )

    @property
    def eps(self) -> float:
        """Uncertainty margin eps = sqrt(2) sigma erfinv(1 - delta) (3 sigma at delta = 0.0027)."""
        from scipy.special import erfinv  # here: reading a scenario needs no scipy

        return math.sqrt(2.0) * self.sigma * float(erfinv(1.0 - self.delta))

    @property
    def r_safe(self) -> float:
        """r'_min: the separation the planner enforces (set directly, or r_min + 2 eps)."""
        if self.r_min_prime == "derived":
            return self.r_min + 2.0 * self.eps
        return float(self.r_min_prime)

    @property
    def braking_feasible(self) -> bool:
        """The paper's recursive-feasibility condition K > v_max / (a_max h)."""
        return self.K > self.v_max / (self.a_max * self.h)
