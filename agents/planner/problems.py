"""The ladder's two QPs, allocated once: the hard problem (rung 1) and the slack problem (rung 2),
their constraint matrix in the solvers' CSC order and as a dense copy, and the slack prices.

The solvers are workspaces, not planner state: what they keep from one solve to the next
(factorisations, DAQP's working set, OSQP's iterates) is a warm start. The matrix they are
handed follows the values of the state being stepped (`Problems.hold`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from agents.planner.layout import Layout
from agents.planner.limits import INF
from agents.qp import QPSettings, QPSolver, SoftRows, make_solver
from swarm_runtime.config.planner import PlannerConfig


def slack_rows(lay: Layout, cfg: PlannerConfig) -> SoftRows:
    """Rung 2's soft rows: every tube and collision row, one slack each, and its price."""
    rows = [np.arange(sl.start, sl.stop) for sl in (lay.alt_lo, lay.coll, lay.alt_hi, lay.hull)]
    lower = [
        np.ones(rows[0].size + rows[1].size, bool),
        np.zeros(rows[2].size + rows[3].size, bool),
    ]
    rows_all = np.concatenate(rows)
    # Tube and collision rows are priced alike by default (collision_slack_factor 1):
    # neighbours share a violated separation, the wall does not move out of the way.
    weight = np.full(rows_all.size, cfg.slack_weight)
    is_coll = np.isin(rows_all, np.arange(lay.coll.start, lay.coll.stop))
    weight[is_coll] *= cfg.collision_slack_factor
    # Step-1 separation rows: the step the command flies and the planned distance is
    # judged at; later steps are planned again before they are flown.
    first = is_coll & ((rows_all - lay.coll.start) % lay.K == 0)
    weight[first] *= cfg.first_step_collision_price
    return SoftRows(rows_all, np.concatenate(lower), weight)


def unbounded(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of m rows that bind nothing: what a problem is set up with."""
    return np.full(m, -INF), np.full(m, INF)


class Problems:
    """The hard and the slack QP of one planner, and the constraint matrix they share."""

    def __init__(self, lay: Layout, H: np.ndarray, cfg: PlannerConfig) -> None:
        n = lay.n
        self.m, self.n = lay.m, n
        settings = QPSettings(cfg.osqp_eps_abs, cfg.osqp_eps_rel, cfg.osqp_max_iter)
        self.A, self.perm = lay.csc()
        # Dense copy for the violation check (a dense 45-column matvec beats scipy's overhead).
        cols = np.repeat(np.arange(n), np.diff(self.A.indptr))
        self._dense_flat = self.A.indices.astype(np.intp) * n + cols
        self.A_dense = np.ascontiguousarray(self.A.toarray())
        self._held = lay.values  # the value buffer A and A_dense hold
        P = sp.csc_matrix(np.triu(H))
        q = np.zeros(n)
        l1, u1 = unbounded(lay.m)
        self.hard: QPSolver = make_solver(cfg.solver, P, q, self.A, l1, u1, settings)
        # Rung 2: the same problem with every tube and collision row soft (one slack per row).
        soft = slack_rows(lay, cfg)
        self.slack: QPSolver = make_solver(cfg.solver, P, q, self.A, l1, u1, settings, soft)
        # The same soft problem for OSQP, made on first need (slack_backup).
        self._slack_problem = (P, settings, soft)
        self._slack_backup: QPSolver | None = None

    def hold(self, values: np.ndarray) -> None:
        """A and A_dense from the COO value buffer `values` (a state's), unless they hold it.

        A step writes new entries into a new buffer, so holding another buffer is what
        "changed" means: the gather is done only then, as before a solve that needs it.
        """
        if values is self._held:
            return
        self.A.data[:] = values[self.perm]
        self.A_dense.ravel()[self._dense_flat] = self.A.data
        self._held = values

    def slack_backup(self) -> QPSolver:
        """The slack problem for OSQP, made on first need (agents.planner.ladder)."""
        if self._slack_backup is None:
            P, settings, soft = self._slack_problem
            l1, u1 = unbounded(self.m)
            q = np.zeros(self.n)
            self._slack_backup = make_solver("osqp", P, q, self.A, l1, u1, settings, soft)
        return self._slack_backup
