"""A persistent OSQP workspace: values-only updates, warm-started, time-limited."""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee

from quad2d_mpc.qp.result import QPBackend, QPResult
from quad2d_mpc.qp_data import Multipliers, QPData

# The MPC's own OSQP settings (docs/qp_solvers.md).  No duality-gap test: with the
# slack's exact penalty (w1 = 1e4, design §4) the gap's terms are 1e4 times the
# rest and ADMM would run thousands of iterations to satisfy it; the loose
# residual test only has to find the active set, which the polish below makes exact.
PERSISTENT_OSQP_SETTINGS = {
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "polishing": False,  # ours instead (ActiveSetPolish)
    "check_dualgap": False,
    "check_termination": 5,
    "max_iter": 20000,
    "rho": 0.1,
    "adaptive_rho": True,
    "verbose": False,
}
NO_TIME_LIMIT = 1e10  # s, OSQP's own default
# When OSQP's polish is rejected: continue ADMM this many rounds of ROUND_ITERATIONS,
# each at a tolerance ten times tighter, and polish the iterate again (ours).
POLISH_ROUNDS = 5
ROUND_ITERATIONS = 100
# Corrections of the guessed active set within one polish (violated rows added,
# wrong-sign multipliers dropped), and the tolerances of its KKT test.
POLISH_CORRECTIONS = 30
POLISH_FEASIBILITY = 1e-7  # relative to 1 + |bound|
POLISH_SIGN = 1e-7  # relative to 1 + max |multiplier|


class OsqpBackend(QPBackend):
    """One persistent ``osqp.OSQP`` workspace for a fixed sparsity pattern.

    Set up on the first QP; every later QP with the same pattern only updates
    the constraint values, ``q``, ``l`` and ``u`` (no new workspace, no
    re-analysis of the pattern) and warm-starts from the previous duals.
    Rows: the equalities, the general inequalities, then one row per variable
    that has a finite bound.  A QP with a different pattern re-runs the set-up.

    The primal warm start is zero (an SQP's next step is much shorter than the
    last one), the dual one the last multipliers in the rewritten form the
    exact-Hessian QP expects (``QPData.eq_multiplier_shift``).  OSQP's polish
    keeps its answer only when both residuals fall below ADMM's, which fails here
    whenever ADMM already holds the dynamics to 1e-10; so a rejected polish is
    redone here (:class:`ActiveSetPolish`): the equality-constrained QP on the active
    set ADMM suggests, accepted only when it is a KKT point of the QP.
    """

    solver = "osqp-persistent"

    def __init__(self, settings: dict | None = None, polish: bool = True):
        """``settings``: OSQP's, over PERSISTENT_OSQP_SETTINGS; ``polish``: ours (below)."""
        self.settings = {**PERSISTENT_OSQP_SETTINGS, **(settings or {})}
        self.polish = polish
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
        self._stacked = stacked
        self._upper = _upper_mask(qp.P)
        self._workspace = osqp.OSQP()
        self._workspace.setup(
            P=sp.triu(qp.P, format="csc"), q=qp.g, A=stacked, l=self._l, u=self._u, **self.settings
        )
        self._key = (n, qp.P.nnz, qp.A.nnz, None if qp.G is None else qp.G.nnz)
        self._y = np.zeros(stacked.shape[0])
        self._P = qp.P
        self._polisher = ActiveSetPolish(qp.P, stacked, self._n_eq)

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
        """Solve one QP, warm-started from the duals (``warm_step`` is not used).

        The duals come from ``warm_multipliers`` when given (e.g. the shifted
        multipliers of the previous tick), else from this workspace's last QP.
        ``time_limit`` (s) caps OSQP's run time for this solve (and skips the
        further rounds a rejected polish would take).
        """
        start = time.perf_counter()
        key = (qp.g.size, qp.P.nnz, qp.A.nnz, None if qp.G is None else qp.G.nnz)
        if self._workspace is None or self._key != key:
            self._setup(qp)
        else:
            self._fill(qp)
            # new curvature values come with the same pattern: one update, one refactorization
            p_new = {} if qp.P is self._P else {"Px": qp.P.data[self._upper]}
            self._P = qp.P
            self._workspace.update(
                q=qp.g, l=self._l, u=self._u, Ax=self._values[self._perm], **p_new
            )
        ne, ni = self._n_eq, self._n_ineq
        if warm_multipliers is not None:
            self._y[:ne] = warm_multipliers.eq
            self._y[ne : ne + ni] = warm_multipliers.ineq
            self._y[ne + ni :] = warm_multipliers.box[self._bounded]
        # the duals are kept in the QP's original form; a zero primal start needs no shift
        self._workspace.warm_start(x=np.zeros(qp.g.size), y=self._y)
        # OSQP keeps settings between solves, so the limit is always set.
        limit = NO_TIME_LIMIT if time_limit is None else max(time_limit, 1e-4)
        if limit != self._time_limit:
            self._workspace.update_settings(time_limit=limit)
            self._time_limit = limit
        res = self._workspace.solve(raise_error=False)
        iterations, rounds = int(res.info.iter), 0
        x, y = res.x, res.y
        polished = res.info.status_polish == 1
        own = None

        def polish(r):
            a_values = self._values[self._perm]
            return self._polisher.polish(qp.P, qp.g, a_values, self._l, self._u, r.x, r.y)

        if res.info.status_val == 1 and not polished and self.polish:
            own = polish(res)
            eps = {k: self.settings[k] for k in ("eps_abs", "eps_rel")}
            while own is None and rounds < POLISH_ROUNDS and time_limit is None:
                rounds += 1
                self._workspace.update_settings(
                    max_iter=ROUND_ITERATIONS, **{k: v * 0.1**rounds for k, v in eps.items()}
                )
                res = self._workspace.solve(raise_error=False)  # continues from the last iterate
                iterations += int(res.info.iter)
                if res.info.status_val not in (1, 2, -2):  # solved, inaccurate, max_iter
                    break
                if res.info.status_polish == 1:
                    polished = True
                    break
                own = polish(res)
            if rounds:
                self._workspace.update_settings(max_iter=self.settings["max_iter"], **eps)
            x, y = own if own is not None else (res.x, res.y)
            if own is not None:
                self._workspace.warm_start(x=x, y=y)
        elapsed = time.perf_counter() - start
        status = str(res.info.status)
        found = (res.info.status_val == 1 or polished or own is not None) and bool(
            np.all(np.isfinite(x))
        )
        if not found:
            self._y[:] = 0.0
            return QPResult(False, None, None, status, elapsed, iterations)
        self._y = y.copy()
        if qp.eq_multiplier_shift is not None:  # back to the original form (QPData)
            self._y[:ne] = qp.original_multipliers(x, Multipliers(y[:ne], y[:0], x)).eq
        box = np.zeros(qp.g.size)
        box[self._bounded] = y[ne + ni :]
        multipliers = Multipliers(eq=y[:ne].copy(), ineq=y[ne : ne + ni].copy(), box=box)
        return QPResult(
            True,
            x.copy(),
            multipliers,
            status,
            elapsed,
            iterations,
            {
                "polish": 1 if polished else (2 if own is not None else -1),
                "rounds": rounds,
            },
        )


class ActiveSetPolish:
    """OSQP's solution polishing with a KKT test of its own, for one sparsity pattern.

    OSQP keeps its polished point only when both residuals fall below ADMM's,
    which fails on these QPs whenever ADMM already holds the dynamics to 1e-10;
    this one keeps the equality-constrained QP's solution on the guessed active
    set when it is a KKT point of the QP (feasible, multipliers of the right
    sign), and otherwise corrects the guess (violated rows in, wrong-sign rows
    out) up to POLISH_CORRECTIONS times.  Rows in OSQP's form ``l <= A x <= u``,
    the first ``n_eq`` of them equalities.
    """

    def __init__(self, P: sp.csc_matrix, A: sp.csc_matrix, n_eq: int):
        self._n_eq = n_eq
        self._A = A.copy()
        # The KKT matrix ``[[P, Aᵀ], [D A, D - I]]`` (D: the active rows) is a
        # band: a reverse Cuthill-McKee order of the full pattern makes it banded.
        n, m = P.shape[0], A.shape[0]
        p_cols = np.repeat(np.arange(n), np.diff(P.indptr))
        a_cols = np.repeat(np.arange(n), np.diff(A.indptr))
        self._a_rows = A.indices
        rows = np.concatenate([P.indices, a_cols, n + A.indices, n + np.arange(m)])
        cols = np.concatenate([p_cols, n + A.indices, a_cols, n + np.arange(m)])
        pattern = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n + m, n + m))
        order = reverse_cuthill_mckee(pattern, symmetric_mode=True)
        inverse = np.empty_like(order)
        inverse[order] = np.arange(order.size)
        r, c = inverse[rows], inverse[cols]
        self._band = (int((r - c).max()), int((c - r).max()))
        self._band_index = (self._band[1] + r - c, c)
        self._order, self._inverse = order, inverse

    def polish(self, P, g, a_values, l, u, x, y):
        """(x, y) of the equality-constrained QP on the rows ADMM's ``x`` (n,), ``y`` (m,)
        suggest are active (OSQP's own guess: Stellato et al. 2020, "solution polishing"),
        corrected up to POLISH_CORRECTIONS times; None when no KKT point of the QP comes out.

        ``P`` (n, n) and the values ``a_values`` of A (CSC, the set-up pattern), ``g`` (n,),
        ``l``, ``u`` (m,) are the QP's.
        """
        A = self._A
        A.data = a_values
        z = A @ x
        ne, n = self._n_eq, g.size
        lower = z - l < -y
        upper = (u - z < y) & ~lower
        lower[:ne], upper[:ne] = True, False
        band = np.zeros((sum(self._band) + 1, n + l.size))
        for _ in range(POLISH_CORRECTIONS + 1):
            d = (lower | upper).astype(float)
            a_active = A.data * d[self._a_rows]
            band[self._band_index] = np.concatenate([P.data, a_active, a_active, d - 1.0])
            rhs = np.concatenate([-g, np.where(upper, u, np.where(lower, l, 0.0))])
            try:
                sol = sla.solve_banded(self._band, band, rhs[self._order], check_finite=False)
            except (np.linalg.LinAlgError, ValueError):
                return None
            sol = sol[self._inverse]
            if not np.all(np.isfinite(sol)):
                return None
            xp, yp = sol[:n], sol[n:]
            zp = A @ xp
            below = zp < l - POLISH_FEASIBILITY * (1.0 + np.abs(l))
            above = zp > u + POLISH_FEASIBILITY * (1.0 + np.abs(u))
            sign = POLISH_SIGN * (1.0 + float(np.max(np.abs(yp))))
            wrong = (lower & (yp > sign)) | (upper & (yp < -sign))
            wrong[:ne] = False
            if not (below.any() or above.any() or wrong.any()):
                return xp, yp
            lower = (lower & ~wrong) | below
            upper = (upper & ~wrong) | above
        return None


def stacked_rows(qp: QPData) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray, np.ndarray]:
    """The QP's rows in OSQP's form ``l <= A x <= u``: equalities, general inequalities,
    then one row per bounded variable; returns (A, l, u, the bounded variables)."""
    n = qp.g.size
    bounded = np.flatnonzero(np.isfinite(qp.lb) | np.isfinite(qp.ub))
    box = sp.csc_matrix(
        (np.ones(bounded.size), (np.arange(bounded.size), bounded)), (bounded.size, n)
    )
    A = sp.vstack([qp.A] + ([qp.G] if qp.G is not None else []) + [box], format="csc")
    n_ineq = 0 if qp.h is None else qp.h.size
    l = np.concatenate([qp.b, np.full(n_ineq, -np.inf), qp.lb[bounded]])
    u = np.concatenate([qp.b, np.zeros(0) if qp.h is None else qp.h, qp.ub[bounded]])
    return A, l, u, bounded


def _upper_mask(P: sp.csc_matrix) -> np.ndarray:
    """Which of P's CSC entries lie on or above the diagonal (OSQP takes triu(P))."""
    cols = np.repeat(np.arange(P.shape[1]), np.diff(P.indptr))
    return P.indices <= cols
