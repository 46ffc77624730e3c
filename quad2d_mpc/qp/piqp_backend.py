"""A persistent PIQP (sparse interior point) workspace."""

from __future__ import annotations

import time

import numpy as np

from quad2d_mpc.qp.result import QPBackend, QPResult
from quad2d_mpc.qp_data import Multipliers, QPData


class PiqpBackend(QPBackend):
    """One persistent PIQP (sparse interior point) workspace for a fixed pattern.

    Set up on the first QP; later QPs only update the vectors and the
    constraint values (PIQP re-uses the symbolic factorization).  Interior
    point methods do not warm-start, but their iteration count barely moves
    (about 12 here), which gives a tight tail and KKT-accurate steps.
    """

    solver = "piqp-persistent"

    def __init__(self, settings: dict | None = None):
        # no Ruiz equilibration: these QPs are scaled by their weights already, and the
        # workspace would re-equilibrate on every update (docs/qp_solvers.md)
        self.settings = {
            "eps_abs": 1e-8,
            "eps_rel": 1e-9,
            "preconditioner_iter": 0,
            **(settings or {}),
        }
        self._workspace = None
        self._key = None
        self._parked: dict = {}

    def reset(self) -> None:
        """Nothing to forget: each solve starts from PIQP's own initial point."""

    def prime(self, qp: QPData) -> None:
        """Set up (and run once) the workspace of ``qp``'s pattern; the answer is dropped."""
        self.solve(qp)

    def _setup(self, qp: QPData, lb: np.ndarray, ub: np.ndarray) -> None:
        import piqp

        self._workspace = piqp.SparseSolver()
        self._workspace.settings.verbose = False
        for name, value in self.settings.items():
            setattr(self._workspace.settings, name, value)
        if qp.G is not None:
            self._h_lower = np.full(qp.h.size, -np.inf)
            self._workspace.setup(qp.P, qp.g, qp.A, qp.b, qp.G, self._h_lower, qp.h, lb, ub)
        else:
            self._workspace.setup(qp.P, qp.g, qp.A, qp.b, None, None, None, lb, ub)
        self._key = (qp.g.size, qp.P.nnz, qp.A.nnz, None if qp.G is None else qp.G.nnz)
        self._P = qp.P

    def solve(
        self,
        qp: QPData,
        warm_step: np.ndarray | None = None,
        warm_multipliers: Multipliers | None = None,
        time_limit: float | None = None,
    ) -> QPResult:
        """Solve one QP (the warm start arguments are accepted and unused)."""
        import piqp

        start = time.perf_counter()
        key = (qp.g.size, qp.P.nnz, qp.A.nnz, None if qp.G is None else qp.G.nnz)
        if self._workspace is not None and self._key != key:
            # one workspace per pattern: the exact Hessian's SQP alternates between
            # its block P and a Gauss-Newton iteration's diagonal one
            self._parked[self._key] = (self._workspace, self._P)
            self._workspace, self._P = self._parked.pop(key, (None, None))
            self._key = key if self._workspace is not None else None
        if self._workspace is None or self._key != key:
            self._setup(qp, qp.lb, qp.ub)
        else:
            # P only when its values changed (same pattern): PIQP refactors either way
            p_new = {} if qp.P is self._P else {"P": qp.P}
            self._P = qp.P
            if qp.G is not None:
                self._workspace.update(
                    c=qp.g, A=qp.A, b=qp.b, h_u=qp.h, x_l=qp.lb, x_u=qp.ub, **p_new
                )
            else:
                self._workspace.update(c=qp.g, A=qp.A, b=qp.b, x_l=qp.lb, x_u=qp.ub, **p_new)
        status = self._workspace.solve()
        elapsed = time.perf_counter() - start
        r = self._workspace.result
        iterations = int(r.info.iter)
        if status != piqp.PIQP_SOLVED or not np.all(np.isfinite(r.x)):
            return QPResult(False, None, None, str(status), elapsed, iterations)
        # qpsolvers' signs: G multipliers >= 0, box multipliers > 0 at the upper bound.
        multipliers = Multipliers(
            eq=np.array(r.y),
            ineq=np.array(r.z_u - r.z_l) if qp.G is not None else np.zeros(0),
            box=np.array(r.z_bu - r.z_bl),
        )
        return QPResult(True, np.array(r.x), multipliers, "solved", elapsed, iterations)
