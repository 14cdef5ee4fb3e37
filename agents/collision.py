"""Risk-aware activation and the linearised (buffered-Voronoi) collision half-spaces.

Metric: the ellipsoidal distance |Theta_r^-1 (p_i - p_j)| with Theta_r = diag(1, 1, theta_z), which
keeps agents theta_z times farther apart vertically than horizontally (downwash). With p_bar the
APTs of i and j at step k and w = Theta_r^-1 (p_bar_i - p_bar_j), n = w / |w|, agent i imposes on
its variable p_i,k

    n' Theta_r^-1 p_i,k >= n' Theta_r^-1 (p_bar_i + p_bar_j) / 2 + r / 2 + margin    (cooperative j)
    n' Theta_r^-1 p_i,k >= n' Theta_r^-1 p_bar_j + r + margin                        (otherwise)

If i and j both satisfy their cooperative halves, n' Theta_r^-1 (p_i - p_j) >= r and so, by
Cauchy-Schwarz, |Theta_r^-1 (p_i - p_j)| >= r. A neighbour that does not cooperate (silent, dead,
an obstacle) will not move aside, so i keeps the whole separation from where j is predicted to be.
Everything here is vectorised over neighbours and steps: it runs in the planner's hot loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_DEGENERATE = 1e-9  # |w| below this has no direction: fall back to a fixed, antisymmetric one


def per_pair(own: np.ndarray) -> np.ndarray:
    """Our points for each pair: (K, 3) shared by all neighbours -> (1, K, 3); (N, K, 3) as is
    (each pair drawn from its own version of our plan: agents.planner.collision_rows)."""
    return own if own.ndim == 3 else own[None]


def theta_r_inv(theta_z: float) -> np.ndarray:
    """Diagonal of Theta_r^-1 = diag(1, 1, 1/theta_z)."""
    return np.array([1.0, 1.0, 1.0 / theta_z])


def scaled_distance(p_i: np.ndarray, p_j: np.ndarray, theta_z: float) -> np.ndarray:
    """|Theta_r^-1 (p_i - p_j)| over the last axis (broadcasting)."""
    return np.linalg.norm((np.asarray(p_i) - np.asarray(p_j)) * theta_r_inv(theta_z), axis=-1)


@dataclass(frozen=True)
class Activation:
    """Which neighbours are active and from which step (0-based index into the horizon)."""

    active: np.ndarray  # (N,) bool
    k_risk: np.ndarray  # (N,) int, 0-based first imposed step; K where inactive
    min_distance: np.ndarray  # (N,) min_k scaled distance between the APTs


def risk_activation(
    own: np.ndarray, others: np.ndarray, threshold: np.ndarray, theta_z: float
) -> Activation:
    """The paper's rule: j active iff min_k |Theta_r^-1 (p_bar_i,k - p_bar_j,k)| <= threshold_j.

    own (K, 3) or (N, K, 3), others (N, K, 3), threshold (N,). k_risk is the first step at which
    the predicted distance is inside the threshold; rows k_risk..K are then imposed.
    """
    d = scaled_distance(per_pair(own), others, theta_z)  # (N, K)
    inside = d <= threshold[:, None]
    active = inside.any(axis=1)
    K = others.shape[1]
    k_risk = np.where(active, inside.argmax(axis=1), K)
    min_d = d.min(axis=1) if d.size else np.zeros(others.shape[0])
    return Activation(active=active, k_risk=k_risk, min_distance=min_d)


def held_directions(
    own: np.ndarray,
    others: np.ndarray,
    now: np.ndarray,
    now_others: np.ndarray,
    r_safe: float,
    theta_z: float,
    twist: float = 0.0,
) -> np.ndarray:
    """Separation directions that keep each pair on the sides it is on now: (N, K, 3).

    The paper linearises at every step k along p_bar_i,k - p_bar_j,k. When two APTs pass
    through each other (plans made before the pair saw each other), that direction flips sign
    inside the horizon, and the half-spaces ask i to be on one side of j at step k and on the
    other at k + 1: no plan satisfies both, however early the conflict is seen. Here, from the
    first step where the APTs are closer than r_safe on, the direction of the last step before
    it (the current positions `now`, `now_others` if none) is held. Steps before it keep the
    paper's direction, where a safe pair of APTs satisfies its own half-spaces (recursive
    feasibility is kept). A held direction is turned by `twist` (rad, counter-clockwise about z)
    for both agents alike, which keeps the pair's halves complementary (i's is minus j's) and
    makes a symmetric head-on pair slide past each other instead of locking (right-hand rule).
    own (K, 3) or (N, K, 3), others (N, K, 3), now (3,) or (N, 3), now_others (N, 3).
    """
    inv = theta_r_inv(theta_z)
    w = np.concatenate([(now - now_others)[:, None], per_pair(own) - others], axis=1) * inv
    K1 = w.shape[1]
    close = np.linalg.norm(w, axis=-1) < r_safe  # (N, K + 1)
    first = np.where(close.any(axis=1), close.argmax(axis=1), K1)  # first overlapping step
    hold_at = np.maximum(first - 1, 0)
    steps = np.arange(K1)[None, :]
    held = steps >= first[:, None]
    src = np.where(held, hold_at[:, None], steps)
    out = np.take_along_axis(w, src[..., None], axis=1)
    if twist:
        c, s = np.cos(twist), np.sin(twist)
        x, y = out[..., 0].copy(), out[..., 1].copy()
        out[..., 0] = np.where(held, c * x - s * y, x)
        out[..., 1] = np.where(held, s * x + c * y, y)
    return out[:, 1:] / inv


def halfspaces(
    own: np.ndarray,
    others: np.ndarray,
    r_safe: float,
    theta_z: float,
    cooperative: np.ndarray,
    margin: np.ndarray,
    fallback: np.ndarray,
    directions: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces c' p_i,k >= rhs for every neighbour and step: c (N, K, 3), rhs (N, K).

    own (K, 3) or (N, K, 3) and others (N, K, 3) are APT points at the same times;
    cooperative (N,) bool;
    margin (N,) or (N, K) extra metres; fallback (N, 3) unit directions used where the APTs
    coincide (they must be antisymmetric between i and j, e.g. signed by agent id, so the halves
    still add up).
    `directions` (N, K, 3), if given, replaces p_bar_i,k - p_bar_j,k as the direction the normal
    is taken along (see held_directions); it must be antisymmetric between i and j too.
    """
    inv = theta_r_inv(theta_z)
    mine = per_pair(own)
    diff = mine - others if directions is None else directions
    w = diff * inv  # (N, K, 3)
    norm = np.linalg.norm(w, axis=-1, keepdims=True)
    degenerate = norm < _DEGENERATE
    n = np.where(degenerate, fallback[:, None, :], w / np.where(degenerate, 1.0, norm))
    c = n * inv  # n' Theta_r^-1 as a row acting on p
    coop = cooperative[:, None]
    anchor = np.where(coop[..., None], 0.5 * (mine + others), others)
    extra = margin[:, None] if margin.ndim == 1 else margin
    share = np.where(coop, 0.5 * r_safe, r_safe) + extra
    rhs = np.einsum("nkd,nkd->nk", c, anchor) + share
    return c, rhs


def fallback_normals(own_id: int, other_ids: np.ndarray) -> np.ndarray:
    """Antisymmetric directions for coincident APTs: the lower id goes to -x, the higher to +x."""
    sign = np.where(np.asarray(other_ids) > own_id, -1.0, 1.0)
    out = np.zeros((sign.shape[0], 3))
    out[:, 0] = sign
    return out
