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


def make_backend(solver: str) -> QPBackend:
    """A QP backend by name: a persistent workspace, or a qpsolvers solver."""
    if solver in PERSISTENT_BACKENDS:
        return PERSISTENT_BACKENDS[solver]()
    if solver not in qpsolvers.available_solvers:
        raise InvalidParameterError(
            "solver", f"{solver!r} is not one of {', '.join(solver_choices())}"
        )
    return QpsolversBackend(solver)
