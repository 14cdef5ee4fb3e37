"""The state estimator (docs/METHOD.md, "State observer") and everything else read off the
previous plan by time: our own APT as neighbours see it, the warm start, the state when the
measurement is unusable."""

from __future__ import annotations

import math

import numpy as np

from agents.model import rollout
from agents.planner.layout import Horizon
from agents.planner.state import Plan
from swarm_runtime.config.planner import PlannerConfig


def estimate(
    cfg: PlannerConfig,
    plan: Plan | None,
    filtered: int,
    t: float,
    x_meas: np.ndarray,
    between: bool = False,
) -> tuple[np.ndarray, int]:
    """The state to plan from: the previous plan's prediction corrected by the measurement,
    and the measurements folded in since a reset (`filtered`, updated).

    The paper plans from the raw measurement, so every step re-injects the localisation
    noise: the planned step-1 point jumps by ~sigma, rows tight at step 1 become infeasible
    and the true centre leaves the region the plan kept to. A constant-gain observer
    x = x_pred + L (x_meas - x_pred) keeps the estimate's error at sigma sqrt(L / (2 - L))
    while a real deviation (disturbance, a command not flown) is still followed; a
    deviation beyond `state_reset` m resets to the measurement. L = 1 is the paper.
    """
    L = cfg.state_filter_gain
    x_pred = predicted(plan, cfg.h, t, between) if L < 1.0 else None
    if x_pred is None or np.linalg.norm(x_meas[:3] - x_pred[:3]) > cfg.state_reset:
        return x_meas, 1
    # Gain 1/n over the first measurements (the least-squares estimate of the offset the
    # first, raw measurement left), never below L: a first measurement 2.5 sigma off would
    # otherwise persist for 1/L steps and the plan would fly the true centre that far out.
    filtered += 1
    gain = max(L, 1.0 / filtered)
    return x_pred + gain * (x_meas - x_pred), filtered


def predicted(plan: Plan | None, h: float, t: float, between: bool = False) -> np.ndarray | None:
    """The previous plan's state at t, from its first step on: at one of its steps its
    planned point; with `between` (the plan is flown by time), also between two (a
    wall-clock plan made for a later moment than one step on, agents.lead), or before its
    first step (a plan made less than a step after the last: planning slots that jitter on a
    busy core): the plan's state flown on with that step's input. Without it, such a step
    planned from the raw measurement, sigma of noise at once (a true centre 5 cm off its
    estimate climbed out of a 0.2 m altitude band on one core)."""
    if plan is None:
        return None
    K = plan.inputs.shape[0]
    steps = (t - plan.t) / h
    shift = round(steps)
    if abs(steps - shift) > 1e-6:
        if not between:
            return None
        shift = math.floor(steps)
        if shift == 0 and plan.start is not None:
            at = plan.start
        elif 1 <= shift < K:
            at = np.concatenate([plan.apt.points[shift - 1], plan.velocities[shift - 1]])
        else:
            return None
        tau = t - (plan.t + shift * h)
        P, V = rollout(at, plan.inputs[shift : shift + 1], tau)
        x_pred = np.concatenate([P[0], V[0]])
        return x_pred if np.all(np.isfinite(x_pred)) else None
    if shift == 0 and plan.start is not None:
        return plan.start.copy()
    if not 1 <= shift <= K:
        return None
    x_pred = np.concatenate([plan.apt.points[shift - 1], plan.velocities[shift - 1]])
    return x_pred if np.all(np.isfinite(x_pred)) else None


def own_apt(plan: Plan | None, hz: Horizon, t: float, P0: np.ndarray) -> np.ndarray:
    """p_bar_i at t+h..t+Kh: the previous plan by time, or constant velocity on a first step."""
    if plan is None:
        return P0
    steps = (t - plan.t) / hz.h
    shift = round(steps)
    if abs(steps - shift) < 1e-9 and 0 <= shift < hz.K:  # the usual case: whole steps
        pts = plan.apt.points
        return np.concatenate([pts[shift:], np.repeat(pts[-1:], shift, axis=0)])
    return plan.apt.at(t + hz.kh[1:])


def own_now(plan: Plan | None, t: float, x0: np.ndarray) -> np.ndarray:
    """p_bar_i at t: the previous plan by time (what neighbours see), else the measurement."""
    if plan is None:
        return x0[:3]
    return plan.apt.at(np.array([t]))[0]


def shifted_inputs(plan: Plan | None, hz: Horizon, t: float) -> np.ndarray:
    """The previous inputs shifted by the elapsed steps, the last one repeated (3K,)."""
    if plan is None:
        return np.zeros(hz.n)
    shift = min(max(round((t - plan.t) / hz.h), 0), hz.K - 1)
    prev = plan.inputs
    shifted = np.vstack([prev[shift:], np.repeat(prev[-1:], shift, axis=0)])
    return shifted.ravel()


def first_state(plan: Plan | None) -> np.ndarray | None:
    """The previous plan's first predicted state, when the measurement is unusable."""
    if plan is None:
        return None
    return np.concatenate([plan.apt.points[0], plan.velocities[0]])
