"""The QP backends: every solver takes a :class:`QPData` and returns a :class:`QPResult`.

``make_backend(name)`` builds one by name: ``active-set`` (our banded active-set
solver, :mod:`quad2d_mpc.qp.active_set`), ``piqp-persistent`` and
``osqp-persistent`` (persistent workspaces), or any qpsolvers solver name.
One module per backend; this package only names them.  ``budget_warning``
(:mod:`quad2d_mpc.qp.budget`) says when a solver's measured tick misses a budget.
"""

from __future__ import annotations

import qpsolvers

from quad2d_mpc.qp.active_set import ActiveSetBackend
from quad2d_mpc.qp.budget import MEASURED_TICKS, budget_warning
from quad2d_mpc.qp.osqp_backend import OsqpBackend
from quad2d_mpc.qp.piqp_backend import PiqpBackend
from quad2d_mpc.qp.qpsolvers_backend import DEFAULT_SOLVER_SETTINGS, QpsolversBackend
from quad2d_mpc.qp.result import QPBackend, QPResult
from quad2d_sim.errors import InvalidParameterError

__all__ = [
    "DEFAULT_SOLVER_SETTINGS",
    "MEASURED_TICKS",
    "PERSISTENT_BACKENDS",
    "ActiveSetBackend",
    "OsqpBackend",
    "PiqpBackend",
    "QPBackend",
    "QPResult",
    "QpsolversBackend",
    "budget_warning",
    "make_backend",
    "solver_choices",
]

PERSISTENT_BACKENDS = {
    "active-set": ActiveSetBackend,
    "osqp-persistent": OsqpBackend,
    "piqp-persistent": PiqpBackend,
}


def solver_choices() -> tuple[str, ...]:
    """Every name :func:`make_backend` accepts."""
    return (*PERSISTENT_BACKENDS, *qpsolvers.available_solvers)


def make_backend(solver: str, max_iterations: int = 0) -> QPBackend:
    """A QP backend by name: a persistent workspace, or a qpsolvers solver.

    Args:
        solver: one of :func:`solver_choices`.
        max_iterations: iteration limit of each QP (0: the solver's own); for the
            active set, corrections per QP, and its PIQP fallback gets the same
            limit.  A QP that hits it fails.

    Raises:
        InvalidParameterError: an unknown solver, or a limit for a solver that
            takes none.
    """
    if solver not in solver_choices():
        raise InvalidParameterError(
            "solver", f"{solver!r} is not one of {', '.join(solver_choices())}"
        )
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int):
        raise InvalidParameterError("max_iterations", f"must be an integer, got {max_iterations!r}")
    if max_iterations < 0:
        raise InvalidParameterError("max_iterations", f"must be >= 0, got {max_iterations}")
    if max_iterations == 0:
        if solver in PERSISTENT_BACKENDS:
            return PERSISTENT_BACKENDS[solver]()
        return QpsolversBackend(solver)
    limit = {"max_iter": max_iterations}  # the name OSQP and PIQP both use
    if solver == "active-set":
        return ActiveSetBackend(max_iterations, fallback=PiqpBackend(limit))
    if solver == "piqp-persistent":
        return PiqpBackend(limit)
    if solver == "osqp-persistent":
        return OsqpBackend(limit)
    if solver in ("osqp", "piqp"):
        return QpsolversBackend(solver, limit)
    raise InvalidParameterError(
        "max_iterations", f"no iteration limit for solver {solver!r}: must be 0"
    )
