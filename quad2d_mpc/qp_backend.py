"""QP solves through qpsolvers, with the solver always named explicitly."""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import qpsolvers
import scipy.sparse as sp

from quad2d_mpc.ocp import Multipliers, QPData
from quad2d_sim.errors import InvalidParameterError

# OSQP settings chosen for these SQP subproblems: tight tolerances so the
# multipliers are good enough for a 1e-4 KKT test, polishing for an
# active-set-accurate answer, and a fixed rho schedule (OSQP's default
# adaptive rho stalled for thousands of iterations on the MPC QPs, SPEC §4).
DEFAULT_SOLVER_SETTINGS: dict[str, dict] = {
    "osqp": {
        "eps_abs": 1e-5,
        "eps_rel": 1e-5,
        "polishing": True,
        "max_iter": 20000,
        "rho": 10.0,
        "adaptive_rho": True,
        "verbose": False,
    },
}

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


@dataclass
class QPResult:
    """Outcome of one QP: ``found`` is False when the solver gave no usable step."""

    found: bool
    step: np.ndarray | None
    multipliers: Multipliers | None
    status: str
    solve_time: float
    iterations: int = -1
    extras: dict = field(default_factory=dict)


class QPBackend(Protocol):
    """What the SQP asks of a QP solver (every backend here has this shape).

    ``solve`` returns the step and the multipliers in qpsolvers' sign
    convention (``P d + g + Aᵀy + Gᵀz + z_box = 0``, ``z >= 0``, ``z_box``
    negative at a lower bound and positive at an upper one); ``warm_step`` and
    ``warm_multipliers`` are hints a solver may ignore; ``time_limit`` (s)
    caps the solve where the solver supports it.  ``reset`` forgets any warm
    start carried between solves.
    """

    solver: str

    def solve(
        self,
        qp: QPData,
        warm_step: np.ndarray | None = None,
        warm_multipliers: Multipliers | None = None,
        time_limit: float | None = None,
    ) -> QPResult: ...

    def reset(self) -> None: ...


class QpsolversBackend:
    """Solves :class:`QPData` with ``qpsolvers.solve_problem``.

    Args:
        solver: a qpsolvers solver name (``osqp`` by default).
        settings: keyword arguments forwarded to the solver (merged over the
            defaults above for that solver).
    """

    def __init__(self, solver: str = "osqp", settings: dict | None = None):
        if solver not in qpsolvers.available_solvers:
            raise InvalidParameterError(
                "solver", f"{solver!r} is not one of {', '.join(solver_choices())}"
            )
        self.solver = solver
        self.settings = {**DEFAULT_SOLVER_SETTINGS.get(solver, {}), **(settings or {})}

    def reset(self) -> None:
        """Nothing is carried between solves."""

    def solve(
        self,
        qp: QPData,
        warm_step: np.ndarray | None = None,
        warm_multipliers: Multipliers | None = None,
        time_limit: float | None = None,
    ) -> QPResult:
        """Solve one QP; qpsolvers takes only a primal warm start.

        ``time_limit`` (s) is passed to OSQP; other solvers ignore it.
        """
        settings = dict(self.settings)
        if time_limit is not None and self.solver == "osqp":
            settings["time_limit"] = max(time_limit, 1e-4)
        problem = qpsolvers.Problem(qp.P, qp.g, qp.G, qp.h, qp.A, qp.b, qp.lb, qp.ub)
        start = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = qpsolvers.solve_problem(
                    problem, solver=self.solver, initvals=warm_step, **settings
                )
        except Exception as exc:  # a solver crash is a failed QP, reported as a status
            return QPResult(False, None, None, f"exception: {exc}", time.perf_counter() - start)
        elapsed = time.perf_counter() - start
        info = sol.extras.get("info") if sol.extras else None
        status = str(getattr(info, "status", "solved" if sol.found else "failed"))
        iterations = int(getattr(info, "iter", -1)) if info is not None else -1
        if not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
            return QPResult(False, None, None, status, elapsed, iterations)
        n_ineq = 0 if qp.h is None else qp.h.size
        multipliers = Multipliers(
            eq=np.asarray(sol.y, dtype=float),
            ineq=np.asarray(sol.z, dtype=float) if n_ineq else np.zeros(0),
            box=np.asarray(sol.z_box, dtype=float),
        )
        return QPResult(
            True, np.asarray(sol.x, dtype=float), multipliers, status, elapsed, iterations
        )


class OsqpBackend:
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


class PiqpBackend:
    """One persistent PIQP (sparse interior point) workspace for a fixed pattern.

    Set up on the first QP; later QPs only update the vectors and the
    constraint values (PIQP re-uses the symbolic factorization).  Interior
    point methods do not warm-start, but their iteration count barely moves
    (about 12 here), which gives a tight tail and KKT-accurate steps.
    """

    solver = "piqp-persistent"

    def __init__(self, settings: dict | None = None):
        self.settings = {"eps_abs": 1e-8, "eps_rel": 1e-9, **(settings or {})}
        self._workspace = None
        self._key = None
        self._parked: dict = {}

    def reset(self) -> None:
        """Nothing to forget: each solve starts from PIQP's own initial point."""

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


def _active_set_backend():
    from quad2d_mpc.active_set import ActiveSetBackend

    return ActiveSetBackend()


PERSISTENT_BACKENDS = {
    "active-set": _active_set_backend,
    "osqp-persistent": OsqpBackend,
    "piqp-persistent": PiqpBackend,
}


def solver_choices() -> tuple[str, ...]:
    """Every name :func:`make_backend` accepts."""
    return (*PERSISTENT_BACKENDS, *qpsolvers.available_solvers)


def make_backend(solver: str) -> QPBackend:
    """A QP backend by name: a persistent workspace, or a qpsolvers solver."""
    if solver in PERSISTENT_BACKENDS:
        return PERSISTENT_BACKENDS[solver]()
    return QpsolversBackend(solver)
