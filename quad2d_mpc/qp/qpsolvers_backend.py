"""QP solves through qpsolvers, with the solver always named explicitly."""

from __future__ import annotations

import time
import warnings

import numpy as np
import qpsolvers

from quad2d_mpc.qp.result import QPBackend, QPResult
from quad2d_mpc.qp_data import Multipliers, QPData
from quad2d_sim.errors import InvalidParameterError

# OSQP settings chosen for these SQP subproblems: tight tolerances so the
# multipliers are good enough for a 1e-4 KKT test, polishing for an
# active-set-accurate answer, and a fixed rho schedule (OSQP's default
# adaptive rho stalled for thousands of iterations on the MPC QPs, design §4).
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


class QpsolversBackend(QPBackend):
    """Solves :class:`QPData` with ``qpsolvers.solve_problem``.

    Args:
        solver: a qpsolvers solver name (``osqp`` by default).
        settings: keyword arguments forwarded to the solver (merged over the
            defaults above for that solver).
    """

    def __init__(self, solver: str = "osqp", settings: dict | None = None):
        if solver not in qpsolvers.available_solvers:
            raise InvalidParameterError(
                "solver",
                f"{solver!r} is not a qpsolvers solver here "
                f"({', '.join(qpsolvers.available_solvers)})",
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
