"""The QP's layout: the horizon's constants, the constraint rows' blocks and their fixed sparsity.

Constraint rows, in this order and allocated once for the life of the planner (fixed sparsity;
unused rows get infinite bounds): velocity limits, acceleration limits, altitude band (lower,
upper), hull faces (max_hull_faces x K), collision half-spaces (max_neighbours x K). A step
writes the changing entries into a copy of the COO value buffer (`Layout.values` is the first);
`Layout.csc` gives the gather index to the solvers' CSC order.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from agents.model import Prediction, prediction_matrices
from agents.planner.limits import limit_facets, limit_matrix, static_bounds
from swarm_runtime.config.planner import PlannerConfig


@dataclass(frozen=True)
class Horizon:
    """K steps of h seconds: the prediction matrices and the time offsets a step uses."""

    K: int
    h: float
    pred: Prediction
    kh: np.ndarray  # (K+1,) offsets of t, t+h, ..., t+Kh
    steps: np.ndarray  # (K, 1) h, 2h, ..., Kh: the free response p_k = p0 + k h v0

    @property
    def n(self) -> int:
        return 3 * self.K

    @classmethod
    def of(cls, cfg: PlannerConfig) -> Horizon:
        K, h = cfg.K, cfg.h
        steps = np.arange(1, K + 1)[:, None] * h
        return cls(K, h, prediction_matrices(h, K), h * np.arange(K + 1), steps)


@dataclass
class Bounds:
    l: np.ndarray
    u: np.ndarray


class _Entries:
    """COO entries of the constraint matrix, added block by block from row 0 down."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.r0 = 0

    def add(self, block: np.ndarray) -> int:
        """A dense block's nonzeros; returns its first row."""
        coo = sp.coo_matrix(block)
        start = self.r0
        self.rows.append(coo.row + start)
        self.cols.append(coo.col)
        self.vals.append(coo.data)
        self.r0 += block.shape[0]
        return start

    def tile(
        self,
        template: tuple[np.ndarray, ...],
        count: int,
        K: int,
        value: Callable[[np.ndarray, int], np.ndarray],
    ) -> int:
        """`count` row groups of K rows from one template, group m's entries `value(coef, m)`
        (placeholders until a step writes them: nonzero, so the pattern keeps every entry);
        returns the first row."""
        start = self.r0
        t_rows, t_cols, _, t_coef = template
        for m in range(count):
            self.rows.append(t_rows + start + m * K)
            self.cols.append(t_cols)
            self.vals.append(value(t_coef, m))
        self.r0 += count * K
        return start

    def size(self) -> int:
        """How many entries so far."""
        return int(sum(v.size for v in self.vals))


class Layout:
    """Row blocks and entry templates of the constraint matrix, built once per planner."""

    def __init__(self, pred: Prediction, cfg: PlannerConfig, max_faces: int) -> None:
        K, n = pred.K, 3 * pred.K
        self.K, self.n, self.M, self.N = K, n, max_faces, cfg.max_neighbours
        self.Dv, self.rho_v = limit_facets(cfg.limit_shape, cfg.polytope_facets)
        self.box = cfg.limit_shape == "box"
        self.theta_v, self.theta_u = np.array(cfg.theta_v), np.array(cfg.theta_u)
        e = _Entries()
        self.vel_rows = limit_matrix(pred.B_vel, self.theta_v, K, self.Dv, self.box)
        self.acc_rows = limit_matrix(np.eye(n), self.theta_u, K, self.Dv, self.box)
        self.r_vel = e.add(self.vel_rows)
        self.r_acc = e.add(self.acc_rows)
        Bz = pred.B_pos[2::3]
        self.r_alt_lo = e.add(Bz)
        self.r_alt_hi = e.add(Bz)
        n_static = e.size()
        # Hull and collision blocks: templates of one face / one neighbour slot, tiled.
        self.hull_t = self._template(pred, axes=(0, 1))
        self.coll_t = self._template(pred, axes=(0, 1, 2))
        self.r_hull = e.tile(
            self.hull_t, max_faces, K, lambda c, m: c * (1.0 if m % 2 == 0 else -1.0)
        )
        self.r_coll = e.tile(self.coll_t, self.N, K, lambda c, m: c / math.sqrt(3.0))
        self.m = e.r0
        self.rows, self.cols = np.concatenate(e.rows), np.concatenate(e.cols)
        self.values = np.concatenate(e.vals)
        self.hull_slice = slice(n_static, n_static + max_faces * self.hull_t[0].size)
        self.coll_start = self.hull_slice.stop
        self.coll_len = self.coll_t[0].size
        self._blocks()
        self.l0, self.u0 = static_bounds(self, cfg)

    def _blocks(self) -> None:
        """Row slices of each block, for the bounds."""
        K = self.K
        self.vel = slice(self.r_vel, self.r_vel + self.vel_rows.shape[0])
        self.acc = slice(self.r_acc, self.r_acc + self.acc_rows.shape[0])
        self.alt_lo = slice(self.r_alt_lo, self.r_alt_lo + K)
        self.alt_hi = slice(self.r_alt_hi, self.r_alt_hi + K)
        self.hull = slice(self.r_hull, self.r_hull + self.M * K)
        self.coll = slice(self.r_coll, self.r_coll + self.N * K)

    @staticmethod
    def _template(pred: Prediction, axes: tuple[int, ...]) -> tuple[np.ndarray, ...]:
        """Entries of one row group (K rows): local row k, column, axis, B_pos coefficient."""
        K = pred.K
        r, c, a, v = [], [], [], []
        for k in range(K):
            for m in range(k + 1):
                for ax in axes:
                    r.append(k)
                    c.append(3 * m + ax)
                    a.append(ax)
                    v.append(pred.B_pos[3 * k + ax, 3 * m + ax])
        return np.array(r), np.array(c), np.array(a), np.array(v)

    def csc(self) -> tuple[sp.csc_matrix, np.ndarray]:
        """CSC matrix of the pattern and the permutation from the COO buffer to CSC data order.

        Tagging every entry with its COO position and letting scipy sort them gives the gather
        index once; each step then costs one `values[perm]`.
        """
        shape = (self.m, self.n)
        tag_values = np.arange(1, self.rows.size + 1, dtype=float)
        tag = sp.csc_matrix((tag_values, (self.rows, self.cols)), shape=shape)
        tag.sort_indices()
        perm = tag.data.astype(np.intp) - 1
        A = sp.csc_matrix((self.values[perm], tag.indices.copy(), tag.indptr.copy()), shape=shape)
        return A, perm
