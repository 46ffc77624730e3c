"""One SQP subproblem as data (``QPData``) and the KKT multipliers (``Multipliers``).

What the QP backends (``quad2d_mpc.qp``) take and give back; the horizon
problem (``quad2d_mpc.ocp.TrajectoryProblem``) builds it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

if TYPE_CHECKING:
    from quad2d_mpc.ocp import TrajectoryProblem


@dataclass
class QPData:
    """One SQP subproblem in the step ``d`` (qpsolvers' convention).

    minimize ½ dᵀ P d + gᵀ d  s.t.  A d = b,  G d <= h,  lb <= d <= ub.
    ``G``/``h`` are ``None`` when there is no general inequality.

    Structure for solvers that exploit it (``None`` for a generic QP):
    ``hessian_diag`` is P's diagonal (P is diagonal), ``stage_jacobians`` the
    discrete Jacobians (A_k (N, 6, 6), B_k (N, 6, 2)) behind the rows of A,
    ``layout`` the problem that says where each stage's variables are,
    ``point`` the linearization point z and ``curvature_multipliers`` the
    multiplier estimate that curvature terms of the Hessian came from.
    """

    P: sp.csc_matrix
    g: np.ndarray
    A: sp.csc_matrix
    b: np.ndarray
    G: sp.csc_matrix | None
    h: np.ndarray | None
    lb: np.ndarray
    ub: np.ndarray
    hessian_diag: np.ndarray | None = None
    stage_jacobians: tuple[np.ndarray, np.ndarray] | None = None
    layout: TrajectoryProblem | None = None
    point: np.ndarray | None = None  # the z the QP is taken at (the caller's, not copied)
    curvature_multipliers: Multipliers | None = None  # behind a non-Gauss-Newton Hessian
    # The exact-Hessian QP (TrajectoryProblem.exact_qp): P's stage blocks ((N, 8, 8) of (x_k, u_k),
    # (6, 6) of x_N; the slacks' curvature stays in hessian_diag), and P'_k (N+1, 6, 6)
    # that map its dynamics multipliers back: λ_(k) = λ'_(k) - P'_k d_(x_k).
    stage_hessians: tuple[np.ndarray, np.ndarray] | None = None
    eq_multiplier_shift: np.ndarray | None = None
    lifted_stages: int = 0  # stages whose reduced-Hessian pivot was lifted
    hessian_shift: float = 0.0  # δ of the δ I added to the exact Hessian (inertia correction)
    convexify_margin: float = 0.0  # w of the margin W_k = w diag(Q_k) the sweep used (0: none)
    pinned: np.ndarray | None = None  # (N, 2) thrusts given curvature as expected at a bound

    def original_multipliers(self, step: np.ndarray, m: Multipliers) -> Multipliers:
        """The multipliers of the QP before convexification (the NLP's estimate)."""
        if self.eq_multiplier_shift is None:
            return m
        dx = step[self.layout.state_index]  # (N+1, 6)
        shift = np.matmul(self.eq_multiplier_shift, dx[:, :, None])[:, :, 0]
        return Multipliers(m.eq - shift.ravel(), m.ineq, m.box)


@dataclass
class Multipliers:
    """KKT multipliers: ``eq`` (n_eq,), ``ineq`` (n_ineq,) >= 0, ``box`` (n_z,)."""

    eq: np.ndarray
    ineq: np.ndarray
    box: np.ndarray

    def blend(self, other: Multipliers, alpha: float) -> Multipliers:
        """``self + alpha (other - self)``: the multipliers after a step of length alpha."""
        return Multipliers(
            self.eq + alpha * (other.eq - self.eq),
            self.ineq + alpha * (other.ineq - self.ineq),
            self.box + alpha * (other.box - self.box),
        )
