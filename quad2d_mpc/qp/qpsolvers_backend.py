"""QP solves through qpsolvers, with the solver always named explicitly."""

from __future__ import annotations

import time
import warnings

import numpy as np
import qpsolvers

from quad2d_mpc.qp.osqp_backend import ActiveSetPolish, stacked_rows
from quad2d_mpc.qp.result import QPBackend, QPResult
from quad2d_mpc.qp_data import Multipliers, QPData
from quad2d_sim.errors import InvalidParameterError

# OSQP settings chosen for these SQP subproblems: tight tolerances so the
# multipliers are good enough for a 1e-4 KKT test, polishing for an
# active-set-accurate answer, and adaptive rho started at 10 (with OSQP's
# defaults it stalled for thousands of iterations on these QPs, design §4).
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
# The first, loose pass when the answer is polished (ActiveSetPolish makes it exact):
# no duality-gap test, whose terms the exact penalty's w1 = 1e4 dominates
# (docs/qp_solvers.md); where that polish fails, a second pass from its answer at
# the tolerances above polishes again.
POLISHED_FIRST_PASS: dict[str, dict] = {
    "osqp": {
        "eps_abs": 1e-3,
        "eps_rel": 1e-3,
        "check_dualgap": False,
        "polishing": False,
        "max_iter": 4000,
    },
}


class QpsolversBackend(QPBackend):
    """Solves :class:`QPData` with ``qpsolvers.solve_problem``.

    Args:
        solver: a qpsolvers solver name (``osqp`` by default).
        settings: keyword arguments forwarded to the solver (merged over the
            defaults above for that solver).
        polish: polish the solution on the active set it suggests
            (:class:`~quad2d_mpc.qp.osqp_backend.ActiveSetPolish`); default: for OSQP.

    qpsolvers builds a new solver on every call and passes it only a primal
    start, so nothing else is carried between solves (docs/qp_solvers.md).
    """

    def __init__(
        self, solver: str = "osqp", settings: dict | None = None, polish: bool | None = None
    ):
        if solver not in qpsolvers.available_solvers:
            raise InvalidParameterError(
                "solver",
                f"{solver!r} is not a qpsolvers solver here "
                f"({', '.join(qpsolvers.available_solvers)})",
            )
        self.solver = solver
        self.settings = {**DEFAULT_SOLVER_SETTINGS.get(solver, {}), **(settings or {})}
        self.polish = solver == "osqp" if polish is None else polish
        # the loose first pass, under the caller's own settings
        first = POLISHED_FIRST_PASS.get(solver, {}) if self.polish else {}
        self._first_pass = {**self.settings, **first, **(settings or {})}
        tight = {k: self.settings[k] for k in ("eps_abs", "eps_rel") if k in self.settings}
        self._second_pass = {**self._first_pass, **tight}
        self._polishers: dict = {}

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
        start = time.perf_counter()
        result = self._run(qp, self._first_pass, warm_step, time_limit, start)
        if not self.polish or not result.found:
            return result
        x, multipliers, polished = self._polished(qp, result.step, result.multipliers)
        if polished < 0 and self._second_pass != self._first_pass:
            again = self._run(qp, self._second_pass, result.step, time_limit, start)
            if again.found:  # else the first pass's answer stands, unpolished
                x, multipliers, polished = self._polished(qp, again.step, again.multipliers)
                result.status = again.status
            result.iterations += max(again.iterations, 0)
        result.step, result.multipliers = x, multipliers
        result.solve_time = time.perf_counter() - start
        result.extras["polish"] = polished
        return result

    def _run(self, qp, settings, initvals, time_limit, start) -> QPResult:
        """One qpsolvers call with ``settings``; times from ``start``."""
        if time_limit is not None and self.solver == "osqp":
            remaining = time_limit - (time.perf_counter() - start)
            settings = {**settings, "time_limit": max(remaining, 1e-4)}
        problem = qpsolvers.Problem(qp.P, qp.g, qp.G, qp.h, qp.A, qp.b, qp.lb, qp.ub)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = qpsolvers.solve_problem(
                    problem, solver=self.solver, initvals=initvals, **settings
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

    def _polished(self, qp: QPData, x: np.ndarray, m: Multipliers):
        """(x, m, 1) from :class:`ActiveSetPolish` when the solver's answer suggests a
        KKT point, else the solver's own (x, m, -1)."""
        A, l, u, bounded = stacked_rows(qp)
        key = (qp.g.size, qp.P.nnz, A.nnz)
        if key not in self._polishers:
            self._polishers[key] = ActiveSetPolish(qp.P, A, qp.b.size)
        y = np.concatenate([m.eq, m.ineq, m.box[bounded]])
        out = self._polishers[key].polish(qp.P, qp.g, A.data, l, u, x, y)
        if out is None:
            return x, m, -1
        xp, yp = out
        ne, ni = qp.b.size, m.ineq.size
        box = np.zeros(qp.g.size)
        box[bounded] = yp[ne + ni :]
        return xp, Multipliers(yp[:ne], yp[ne : ne + ni], box), 1
