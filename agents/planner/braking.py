"""Braking (rungs 0 and 3): the braking plan a first step announces, and the fallback, the
previous plan shifted by the elapsed steps with a braking tail that stops within the limits."""

from __future__ import annotations

import numpy as np

from agents.model import double_integrator
from agents.planner.estimator import shifted_inputs
from agents.planner.layout import Horizon, Layout
from agents.planner.state import Plan
from swarm_runtime.config.planner import PlannerConfig


class Braking:
    """The braking plans of one planner."""

    def __init__(self, cfg: PlannerConfig, lay: Layout, hz: Horizon) -> None:
        self.cfg, self.lay, self.hz = cfg, lay, hz

    def fallback_inputs(self, plan: Plan | None, x0: np.ndarray, t: float) -> np.ndarray:
        """Rung 3's inputs (3K,): the previous plan shifted, then brake within the limits."""
        K = self.hz.K
        prefix = shifted_inputs(plan, self.hz, t).reshape(K, 3)
        keep = K - 1 if plan is not None else 0
        return self.braking_plan(x0, prefix[:keep]).ravel()

    def brake_accel(self, v: np.ndarray) -> np.ndarray:
        """Deceleration along -v, as large as the acceleration limits allow, stopping exactly."""
        speed = float(np.linalg.norm(v))
        if speed < 1e-12:
            return np.zeros(3)
        d = -v / speed
        lay = self.lay
        reach = float(np.max(lay.Dv @ (lay.theta_u * d)))
        alpha = self.cfg.a_max * lay.rho_v / reach
        return d * min(alpha, speed / self.hz.h)

    def braking_plan(self, x0: np.ndarray, prefix: np.ndarray) -> np.ndarray:
        """The longest prefix of the shifted plan after which braking still stops within K."""
        K = self.hz.K
        A, B = double_integrator(self.hz.h)
        for j in range(prefix.shape[0], -1, -1):
            x = x0.copy()
            for k in range(j):
                x = A @ x + B @ prefix[k]
            tail = []
            while len(tail) + j < K:
                a = self.brake_accel(x[3:])
                tail.append(a)
                x = A @ x + B @ a
            if np.linalg.norm(x[3:]) < 1e-9 or j == 0:
                return np.vstack([prefix[:j], *tail]) if tail else prefix[:j].copy()
        return np.zeros((K, 3))  # pragma: no cover - j == 0 always returns
