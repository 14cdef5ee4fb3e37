"""QP backends behind one interface: min 1/2 x'Px + q'x  s.t.  l <= A x <= u.

Both are allocated once with a fixed sparsity pattern (A given as CSC; later updates pass values in
that pattern's data order) and then fed values only. Rows with l = -inf and u = +inf are inactive.

- OSQP (ADMM, sparse): `update()` of q, l, u and, only when they changed, A's values; warm start
  from a given primal guess (the shifted previous plan).
- DAQP (dual active set, dense): the dense matrix is refreshed from the same CSC values; its own
  warm start is the previous active set, which it keeps between solves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import osqp
import scipy.sparse as sp

try:  # DAQP is the second backend; the planner still works with OSQP if it is missing.
    import daqp
except ImportError:  # pragma: no cover - exercised only on installs without daqp
    daqp = None

OSQP_INF = 1e30


@dataclass(frozen=True)
class QPSettings:
    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    max_iter: int = 4000


@dataclass(frozen=True)
class SoftRows:
    """Rows that may be violated at a price: l - s <= a'x (lower) or a'x <= u + s (upper), s >= 0.

    The penalty is weight * (s + s^2) per row: the linear part makes it exact (no violation when
    the hard problem is feasible and multipliers are below the weight), the quadratic part keeps
    the problem strictly convex in s.
    """

    rows: np.ndarray  # (r,) row indices into A
    lower: np.ndarray  # (r,) bool: True relaxes the lower bound, False the upper one
    weight: np.ndarray  # (r,) price per row (> 0)


@dataclass(frozen=True)
class QPResult:
    x: np.ndarray | None  # None when no usable solution
    ok: bool  # solved to the requested accuracy
    status: str
    iterations: int
    solve_ms: float


class QPSolver:
    """Common interface; subclasses hold one allocated problem for the life of the planner."""

    name: str = "?"

    def update(
        self,
        q: np.ndarray | None = None,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
        Ax: np.ndarray | None = None,
        A_dense: np.ndarray | None = None,
    ) -> None:
        """New data; Ax the constraint values in the pattern's CSC order. `A_dense`, with Ax:
        the same matrix dense, if the caller keeps one (a dense backend then skips its scatter)."""
        raise NotImplementedError

    def warm_start(self, x: np.ndarray) -> None:
        raise NotImplementedError

    def solve(self, time_limit_s: float = 0.0) -> QPResult:
        raise NotImplementedError


class OSQPSolver(QPSolver):
    """OSQP 1.x. With soft rows, the problem is augmented once with one slack variable per row."""

    name = "osqp"

    def __init__(
        self, P_upper, q, A, l, u, settings: QPSettings, soft: SoftRows | None = None
    ) -> None:
        self.n, self.m = A.shape[1], A.shape[0]
        self._soft = soft
        P, A = sp.triu(P_upper, format="csc"), sp.csc_matrix(A)
        A.sort_indices()
        if soft is not None:
            P, A, q, l, u = self._augment(P, A, q, l, u, soft)
        self._prob = osqp.OSQP()
        self._prob.setup(
            P,
            q,
            A,
            np.maximum(l, -OSQP_INF),
            np.minimum(u, OSQP_INF),
            verbose=False,
            polishing=False,  # polishing costs a second factorisation; the back-off covers accuracy
            warm_starting=True,
            eps_abs=settings.eps_abs,
            eps_rel=settings.eps_rel,
            max_iter=settings.max_iter,
            check_termination=10,
            adaptive_rho=True,
        )
        self._time_limit = 0.0

    def _augment(self, P, A, q, l, u, soft: SoftRows):
        """[x; s]: soft row i gains +s_i (lower) or -s_i (upper); rows s >= 0 appended.

        Slack columns come after x's, so in CSC order A's own values stay first and unchanged:
        later value updates are A's values followed by these constant slack entries.
        """
        r = soft.rows.size
        sign = np.where(soft.lower, 1.0, -1.0)
        S = sp.csc_matrix((sign, (soft.rows, np.arange(r))), shape=(self.m, r))
        A_aug = sp.bmat([[A, S], [None, sp.identity(r, format="csc")]], format="csc")
        A_aug.sort_indices()
        if not np.array_equal(A_aug.data[: A.nnz], A.data):  # the layout the updates rely on
            raise ValueError("A must be CSC with sorted indices")
        self._slack_data = A_aug.data[A.nnz :].copy()
        w = np.broadcast_to(np.asarray(soft.weight, float), (r,))
        P_aug = sp.block_diag([P, sp.diags(2.0 * w)], format="csc")
        self._q_tail = w.copy()
        self._l_tail, self._u_tail = np.zeros(r), np.full(r, OSQP_INF)
        return (
            P_aug,
            A_aug,
            np.concatenate([q, self._q_tail]),
            np.concatenate([l, self._l_tail]),
            np.concatenate([u, self._u_tail]),
        )

    def update(self, q=None, l=None, u=None, Ax=None, A_dense=None) -> None:
        kwargs: dict[str, np.ndarray] = {}
        aug = self._soft is not None
        if q is not None:
            kwargs["q"] = np.concatenate([q, self._q_tail]) if aug else q
        if l is not None:
            kwargs["l"] = np.concatenate([l, self._l_tail]) if aug else l
        if u is not None:
            kwargs["u"] = np.concatenate([u, self._u_tail]) if aug else u
        if Ax is not None:
            kwargs["Ax"] = np.concatenate([Ax, self._slack_data]) if aug else Ax
        self._prob.update(**kwargs)

    def warm_start(self, x: np.ndarray) -> None:
        if self._soft is not None:
            x = np.concatenate([x, np.zeros(self._soft.rows.size)])
        self._prob.warm_start(x=x)

    def solve(self, time_limit_s: float = 0.0) -> QPResult:
        if time_limit_s != self._time_limit:
            # OSQP wants a positive limit; 0 here means none (OSQP's own default is 1e10 s).
            self._prob.update_settings(time_limit=time_limit_s if time_limit_s > 0 else 1e10)
            self._time_limit = time_limit_s
        t0 = time.perf_counter()
        res = self._prob.solve(raise_error=False)
        ms = (time.perf_counter() - t0) * 1e3
        ok = res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
        x = np.array(res.x[: self.n]) if ok else None
        if x is not None and not np.all(np.isfinite(x)):
            x, ok = None, False
        return QPResult(
            x=x, ok=ok, status=str(res.info.status), iterations=int(res.info.iter), solve_ms=ms
        )


_DAQP_STATUS = {
    1: "optimal",
    2: "soft optimal",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "nonconvex",
    -6: "overdetermined initial active set",
    -7: "time limit",
}
_DAQP_SOFT = 8  # sense flag: the row may be violated at the price set by soft_weights


class DAQPSolver(QPSolver):
    """DAQP (dense). Soft rows use DAQP's own soft constraints: no extra variables.

    DAQP works on the least-distance form: with H = R'R it keeps M = A R^-1, which it
    recomputes with a row-by-row triangular solve whenever A changes (0.2 ms for the planner's
    540 x 45 rows, most of a step's solver time). The problem is handed to it already in the
    variable z = R U instead (H = I, f_z = R^-T f, A_z = A R^-1 for the rows that changed, by
    one BLAS product); U = R^-1 z. The rows, their bounds and prices are the same.
    """

    name = "daqp"

    def __init__(
        self, P_upper, q, A, l, u, settings: QPSettings, soft: SoftRows | None = None
    ) -> None:
        if daqp is None:  # pragma: no cover
            raise RuntimeError("daqp is not installed")
        P = sp.triu(P_upper).toarray()
        self._H = np.ascontiguousarray(P + np.triu(P, 1).T)
        R = np.linalg.cholesky(self._H).T  # H = R'R, R upper triangular
        self._R_inv = np.ascontiguousarray(np.linalg.inv(R))
        # Scatter map from the CSC data order into the dense matrix, fixed with the pattern.
        A = sp.csc_matrix(A)
        cols = np.repeat(np.arange(A.shape[1]), np.diff(A.indptr))
        self._flat = A.indices.astype(np.intp) * A.shape[1] + cols
        self._A = np.ascontiguousarray(A.toarray())
        self._A_z = self._A @ self._R_inv
        self._A_last = self._A.copy()  # the A that _A_z was last computed from
        self._sense = np.zeros(A.shape[0], dtype=np.int32)
        self._model = daqp.Model()
        self._model.settings = {"iter_limit": settings.max_iter, "primal_tol": 1e-6}
        if soft is not None:
            self._sense[soft.rows] = _DAQP_SOFT
        self._setup_flag = self._model.setup(
            np.eye(self._H.shape[0]),
            self._R_inv.T @ np.asarray(q, float),
            self._A_z,
            np.asarray(u, float),
            np.asarray(l, float),
            self._sense.copy(),
        )[0]
        if soft is not None:
            # DAQP prices a violation s as s^2 / (2 rho) + w s: rho = 1/(2 weight), w = weight.
            m = A.shape[0]
            w = np.ones(m)  # rows that are not soft ignore their weights
            w[soft.rows] = soft.weight
            rho = 1.0 / (2.0 * w)
            self._model.soft_weights(rho_l=rho, rho_u=rho, w_l=w, w_u=w)
        self._time_limit = 0.0
        self._bad_update = self._setup_flag < 0

    def update(self, q=None, l=None, u=None, Ax=None, A_dense=None) -> None:
        A = None
        if Ax is not None:
            if A_dense is None:
                self._A.ravel()[self._flat] = Ax
                A_dense = self._A
            # Only the rows that changed (a step changes the active neighbours' rows, and the
            # hull's when a new one came): a third of the product, or less.
            changed = np.flatnonzero((A_dense != self._A_last).any(axis=1))
            if changed.size:
                rows = A_dense[changed]
                self._A_last[changed] = rows
                self._A_z[changed] = rows @ self._R_inv
            A = self._A_z
        f = None if q is None else self._R_inv.T @ q
        flag = self._model.update(f=f, A=A, bupper=u, blower=l)
        # A refused update leaves stale data behind: remember it so solve() reports a failure.
        self._bad_update = self._bad_update or flag < 0

    def warm_start(self, x: np.ndarray) -> None:
        # DAQP warm-starts from its previous active set, which it keeps by itself.
        return None

    def solve(self, time_limit_s: float = 0.0) -> QPResult:
        if self._bad_update:
            self._bad_update = self._setup_flag < 0
            return QPResult(x=None, ok=False, status="update refused", iterations=0, solve_ms=0.0)
        if time_limit_s != self._time_limit:
            self._model.settings = {"time_limit": max(time_limit_s, 0.0)}
            self._time_limit = time_limit_s
        t0 = time.perf_counter()
        x, _fval, flag, info = self._model.solve()
        iters = int(info.get("iterations", 0))
        ok = flag in (1, 2) and bool(np.all(np.isfinite(x)))
        if not ok:
            # A failed solve can leave the kept working set unusable (daqp 0.11 can then report
            # NaN as optimal on the next solves). Cold-start: clear the active set, retry.
            self._model.update(sense=self._sense.copy())
            x, _fval, flag, info = self._model.solve()
            iters += int(info.get("iterations", 0))
            ok = flag in (1, 2) and bool(np.all(np.isfinite(x)))
            if not ok:
                self._model.update(sense=self._sense.copy())
        ms = (time.perf_counter() - t0) * 1e3
        return QPResult(
            x=self._R_inv @ x if ok else None,
            ok=ok,
            status=_DAQP_STATUS.get(int(flag), f"exitflag {flag}"),
            iterations=iters,
            solve_ms=ms,
        )


def make_solver(
    backend: Literal["osqp", "daqp"],
    P_upper: sp.csc_matrix,
    q: np.ndarray,
    A: sp.csc_matrix,
    l: np.ndarray,
    u: np.ndarray,
    settings: QPSettings,
    soft: SoftRows | None = None,
) -> QPSolver:
    """Allocate one problem of the chosen backend (called once per planner and problem)."""
    if backend == "osqp":
        return OSQPSolver(P_upper, q, A, l, u, settings, soft)
    if backend == "daqp":
        return DAQPSolver(P_upper, q, A, l, u, settings, soft)
    raise ValueError(f"unknown QP backend {backend!r}")
