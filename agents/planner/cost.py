"""The cost (docs/METHOD.md, "Cost") condensed to 1/2 U'HU + f'U, and evaluated directly.

    F = sum_{k<K} W_k |p_k - g|^2 + W_K |p_K - g|^2 + W_u sum |u_k|^2
        + W_d (|u_0 - u_prev|^2 + sum_{k>=1} |u_k - u_{k-1}|^2)

H is constant and f = F_z [x0; g; u_prev].
"""

from __future__ import annotations

import numpy as np

from agents.model import Prediction, rollout
from swarm_runtime.config.planner import PlannerConfig


def cost_matrices(pred: Prediction, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """H (3K x 3K) and F_z (3K x 12) with f = F_z [x0; g; u_prev], cost = 1/2 U'HU + f'U + c."""
    K = pred.K
    n = 3 * K
    w = np.full(n, cfg.w_stage)
    w[-3:] = cfg.w_terminal
    Bw = pred.B_pos.T * w  # B_pos' W_pos
    R = np.eye(n) - np.eye(n, k=-3)  # (R U)_0 = u_0, (R U)_k = u_k - u_{k-1}
    H = 2.0 * (Bw @ pred.B_pos + cfg.w_u * np.eye(n) + cfg.w_d * R.T @ R)
    S = np.tile(np.eye(3), (K, 1))  # stacks g over the horizon
    F_x = 2.0 * Bw @ pred.A_pos
    F_g = -2.0 * Bw @ S
    F_u = -2.0 * cfg.w_d * R.T[:, :3]
    return 0.5 * (H + H.T), np.hstack([F_x, F_g, F_u])


def cost_value(
    U: np.ndarray, x0: np.ndarray, g: np.ndarray, u_prev: np.ndarray, cfg: PlannerConfig
) -> float:
    """F evaluated directly from a rollout (the reference the condensed cost is tested against)."""
    P, _ = rollout(x0, U, cfg.h)
    inputs = np.asarray(U, float).reshape(-1, 3)
    err = np.sum((P - g) ** 2, axis=1)
    diffs = np.diff(np.vstack([u_prev, inputs]), axis=0)
    return float(
        cfg.w_stage * err[:-1].sum()
        + cfg.w_terminal * err[-1]
        + cfg.w_u * np.sum(inputs**2)
        + cfg.w_d * np.sum(diffs**2)
    )


def linear_term(F_z: np.ndarray, x0: np.ndarray, g: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
    """f = F_z [x0; g; u_prev]: the step's linear cost term."""
    return F_z @ np.concatenate([x0, g, u_prev])
