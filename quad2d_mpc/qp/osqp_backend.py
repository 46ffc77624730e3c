"""A persistent OSQP workspace: values-only updates, warm-started, time-limited."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from quad2d_mpc.qp.qpsolvers_backend import DEFAULT_SOLVER_SETTINGS
from quad2d_mpc.qp.result import QPBackend, QPResult
from quad2d_mpc.qp_data import Multipliers, QPData

# The persistent workspace is warm-started, so it stops early (every 5
# iterations is checked) at a loose tolerance and relies on polishing for
# the accurate active-set solution; when polishing fails it refines the same
# solve to REFINE_EPS instead.
PERSISTENT_OSQP_SETTINGS = {
    **DEFAULT_SOLVER_SETTINGS["osqp"],
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "check_termination": 5,
}
REFINE_EPS = 1e-4
NO_TIME_LIMIT = 1e10  # s, OSQP's own default


class OsqpBackend(QPBackend):
    """One persistent ``osqp.OSQP`` workspace for a fixed sparsity pattern.

    Set up on the first QP; every later QP with the same pattern only updates
    the constraint values, ``q``, ``l`` and ``u`` (no new workspace, no
    re-analysis of the pattern) and warm-starts from the previous duals.
    Rows: the equalities, the general inequalities, then one row per variable
    that has a finite bound.  A QP with a different pattern re-runs the set-up.
    """

    solver = "osqp-persistent"

    def __init__(self, settings: dict | None = None):
        self.settings = {**PERSISTENT_OSQP_SETTINGS, **(settings or {})}
        self._workspace = None
        self._key = None
        self._time_limit = NO_TIME_LIMIT

    def _setup(self, qp: QPData) -> None:
        import osqp

        n = qp.g.size
        self._bounded = np.flatnonzero(np.isfinite(qp.lb) | np.isfinite(qp.ub))
        n_box = self._bounded.size
        box = sp.csc_matrix((np.ones(n_box), (np.arange(n_box), self._bounded)), shape=(n_box, n))
        blocks = [qp.A] + ([qp.G] if qp.G is not None else []) + [box]
        # Tag each block's data with its position in the concatenated value
        # vector, so one gather maps fresh values onto the stacked CSC data.
        offsets = np.cumsum([0] + [b.nnz for b in blocks])
        tagged = [
            sp.csc_matrix(
                (np.arange(o, o + b.nnz, dtype=float) + 1.0, b.indices, b.indptr), b.shape
            )
            for b, o in zip(blocks, offsets[:-1])
        ]
        stacked = sp.vstack(tagged, format="csc")
        self._perm = stacked.data.astype(np.int64) - 1
        self._values = np.empty(offsets[-1])
        self._box_values = np.ones(n_box)
        self._n_eq = qp.b.size
        self._n_ineq = 0 if qp.h is None else qp.h.size
        self._l = np.empty(stacked.shape[0])
        self._u = np.empty(stacked.shape[0])
        self._fill(qp)
        stacked.data = self._values[self._perm]
        self._workspace = osqp.OSQP()
        self._workspace.setup(
            P=sp.triu(qp.P, format="csc"), q=qp.g, A=stacked, l=self._l, u=self._u, **self.settings
        )
        self._key = (
            n,
            qp.P.nnz,
            qp.A.nnz,
            None if qp.G is None else qp.G.nnz,
            tuple(self._bounded[:3]),
        )
        self._y = np.zeros(stacked.shape[0])
        self._P = qp.P

    def _fill(self, qp: QPData) -> None:
        ne, ni = self._n_eq, self._n_ineq
        parts = [qp.A.data] + ([qp.G.data] if qp.G is not None else []) + [self._box_values]
        np.concatenate(parts, out=self._values)
        self._l[:ne] = qp.b
        self._u[:ne] = qp.b
        if ni:
            self._l[ne : ne + ni] = -np.inf
            self._u[ne : ne + ni] = qp.h
        self._l[ne + ni :] = qp.lb[self._bounded]
        self._u[ne + ni :] = qp.ub[self._bounded]

    def reset(self) -> None:
        """Forget the warm start (e.g. after a jump in the problem data)."""
        if self._workspace is not None:
            self._y[:] = 0.0

    def solve(
        self,
        qp: QPData,
        warm_step: np.ndarray | None = None,
        warm_multipliers: Multipliers | None = None,
        time_limit: float | None = None,
    ) -> QPResult:
        """Solve one QP, warm-started from ``warm_step`` (primal) and the duals.

        The duals come from ``warm_multipliers`` when given (e.g. the shifted
        multipliers of the previous tick), else from this workspace's last QP.
        ``time_limit`` (s) caps OSQP's run time for this solve.
        """
        start = time.perf_counter()
        key = (qp.g.size, qp.P.nnz, qp.A.nnz, None if qp.G is None else qp.G.nnz)
        if self._workspace is None or self._key[:4] != key:
            self._setup(qp)
        else:
            self._fill(qp)
            # new curvature values come with the same pattern: one update, one refactorization
            p_new = {} if qp.P is self._P else {"Px": sp.triu(qp.P, format="csc").data}
            self._P = qp.P
            self._workspace.update(
                q=qp.g, l=self._l, u=self._u, Ax=self._values[self._perm], **p_new
            )
        x0 = np.zeros(qp.g.size) if warm_step is None else warm_step
        if warm_multipliers is not None:
            ne, ni = self._n_eq, self._n_ineq
            self._y[:ne] = warm_multipliers.eq
            self._y[ne : ne + ni] = warm_multipliers.ineq
            self._y[ne + ni :] = warm_multipliers.box[self._bounded]
        self._workspace.warm_start(x=x0, y=self._y)
        # OSQP keeps settings between solves, so the limit is always set.
        limit = NO_TIME_LIMIT if time_limit is None else max(time_limit, 1e-4)
        if limit != self._time_limit:
            self._workspace.update_settings(time_limit=limit)
            self._time_limit = limit
        res = self._workspace.solve(raise_error=False)
        refined = False
        if (
            res.info.status_val == 1
            and self.settings.get("polishing")
            and res.info.status_polish != 1
            and time_limit is None  # under a deadline the unpolished answer stands
        ):
            refined = True
            self._workspace.update_settings(eps_abs=REFINE_EPS, eps_rel=REFINE_EPS)
            res = self._workspace.solve(raise_error=False)  # continues from the last iterate
            self._workspace.update_settings(
                eps_abs=self.settings["eps_abs"], eps_rel=self.settings["eps_rel"]
            )
        elapsed = time.perf_counter() - start
        status = str(res.info.status)
        found = res.info.status_val == 1 and np.all(np.isfinite(res.x))  # OSQP_SOLVED
        if not found:
            self._y[:] = 0.0
            return QPResult(False, None, None, status, elapsed, int(res.info.iter))
        self._y = res.y.copy()
        ne, ni = self._n_eq, self._n_ineq
        box = np.zeros(qp.g.size)
        box[self._bounded] = res.y[ne + ni :]
        multipliers = Multipliers(eq=res.y[:ne].copy(), ineq=res.y[ne : ne + ni].copy(), box=box)
        return QPResult(
            True,
            res.x.copy(),
            multipliers,
            status,
            elapsed,
            int(res.info.iter),
            {"polish": int(res.info.status_polish), "refined": refined},
        )
