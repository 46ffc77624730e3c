"""What every QP backend takes and returns: the protocol and the result (one place)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from quad2d_mpc.qp_data import Multipliers, QPData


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
    """What the SQP asks of a QP solver; every backend here subclasses it.

    ``solve`` returns the step and the multipliers in qpsolvers' sign
    convention (``P d + g + Aᵀy + Gᵀz + z_box = 0``, ``z >= 0``, ``z_box``
    negative at a lower bound and positive at an upper one); ``warm_step`` and
    ``warm_multipliers`` are hints a solver may ignore; ``time_limit`` (s)
    caps the solve where the solver supports it.  ``reset`` forgets any warm
    start carried between solves.  ``prime(qp)`` sets up what the first solve
    of ``qp``'s pattern would (workspaces, the structure of factorizations),
    so that no tick pays for it.  ``fallbacks`` counts the QPs the backend
    handed to another solver (0 for one that never does); ``reset_counts``
    zeroes it.
    """

    solver: str
    fallbacks: int = 0

    def solve(
        self,
        qp: QPData,
        warm_step: np.ndarray | None = None,
        warm_multipliers: Multipliers | None = None,
        time_limit: float | None = None,
    ) -> QPResult: ...

    def reset(self) -> None: ...

    def prime(self, qp: QPData) -> None:
        """Set up what a first solve of ``qp``'s pattern would (default: nothing)."""

    def reset_counts(self) -> None:
        """Zero :attr:`fallbacks`."""
        self.fallbacks = 0
