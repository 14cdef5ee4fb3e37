"""The double-integrator model and its condensed prediction over a horizon.

x = [p; v] in R^6, u (acceleration) in R^3, step h:

    x[k+1] = A x[k] + B u[k],   A = [[I, h I], [0, I]],   B = [[h^2/2 I], [h I]]

Stacking K steps with U = [u_0; ...; u_{K-1}] gives P = A_pos x0 + B_pos U, V = A_vel x0 + B_vel U
(rows k = 1..K). The planner maps every cost term and constraint through these matrices, so they are
built once per planner and never per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

I3 = np.eye(3)


def double_integrator(h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of the 3-D double integrator: A (6x6), B (6x3)."""
    A = np.block([[I3, h * I3], [np.zeros((3, 3)), I3]])
    B = np.vstack([0.5 * h * h * I3, h * I3])
    return A, B


@dataclass(frozen=True)
class Prediction:
    """Stacked prediction over K steps: P = A_pos x0 + B_pos U, V = A_vel x0 + B_vel U."""

    A_pos: np.ndarray  # (3K, 6)
    B_pos: np.ndarray  # (3K, 3K), block lower triangular
    A_vel: np.ndarray  # (3K, 6)
    B_vel: np.ndarray  # (3K, 3K), block lower triangular

    @property
    def K(self) -> int:
        return self.B_pos.shape[0] // 3


def prediction_matrices(h: float, K: int) -> Prediction:
    """A_pos/B_pos/A_vel/B_vel: row block k (1..K) is Psi A^k, block (k, m) Psi A^(k-1-m) B."""
    if K < 1 or not h > 0:
        raise ValueError("need K >= 1 and h > 0")
    A, B = double_integrator(h)
    powers = [np.eye(6)]
    for _ in range(K):
        powers.append(A @ powers[-1])
    A_stack = np.vstack(powers[1:])  # (6K, 6): A^1..A^K
    B_stack = np.zeros((6 * K, 3 * K))
    for k in range(1, K + 1):
        for m in range(k):
            B_stack[6 * (k - 1) : 6 * k, 3 * m : 3 * (m + 1)] = powers[k - 1 - m] @ B
    pos_rows = (np.arange(6 * K) % 6) < 3  # Psi selects the first three rows of every state
    return Prediction(
        A_pos=A_stack[pos_rows].copy(),
        B_pos=B_stack[pos_rows].copy(),
        A_vel=A_stack[~pos_rows].copy(),
        B_vel=B_stack[~pos_rows].copy(),
    )


def rollout(x0: np.ndarray, U: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Apply the inputs step by step from x0: positions and velocities p_1..p_K, v_1..v_K (K, 3).

    `U` may be (K, 3) or flat (3K,). This is the reference the condensed matrices are tested
    against, and the plant the synchronous test loops apply.
    """
    A, B = double_integrator(h)
    inputs = np.asarray(U, dtype=float).reshape(-1, 3)
    x = np.asarray(x0, dtype=float).reshape(6).copy()
    P = np.empty((inputs.shape[0], 3))
    V = np.empty((inputs.shape[0], 3))
    for k, u in enumerate(inputs):
        x = A @ x + B @ u
        P[k], V[k] = x[:3], x[3:]
    return P, V
