"""The horizon-N optimal control problem and its QP data with a fixed sparsity.

Decision vector ``z = [y; s]`` with ``y = [x0, u0, x1, u1, ..., x(N-1), u(N-1), xN]``
(``8N + 6`` entries, design §2) and, only when the altitude constraint is soft,
one slack ``s_j >= 0`` per constrained step (``py_k + s_j >= py_min``).

Cost (the ½ applies to every term)::

    J(z) = ½ Σ_k (x_k - xr_k)ᵀ Q (x_k - xr_k) + ½ Σ_k (u_k - ur_k)ᵀ R (u_k - ur_k)
         + ½ (x_N - xr_N)ᵀ Q_N (x_N - xr_N) + w1 Σ s + ½ w2 Σ s²

so ``J = ½ (z - zr)ᵀ diag(p) (z - zr) + w1 Σ s``: the Hessian is constant and
diagonal.  Equality constraints ``c0 = x0 - x_init``,
``c(k+1) = x(k+1) - x(k) - dt f(x(k), u(k))``.

The constraint Jacobian is assembled as a CSC matrix whose pattern is made
once; each SQP iteration only overwrites its ``data`` with values computed in
one vectorized call over the horizon.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import scipy.sparse as sp

from quad2d_mpc.dynamics_kernels import (
    add_jacobian_transpose_product,
    bound_and_row_violation,
    euler_jacobians,
    euler_residuals,
    euler_step_into,
    jacobian_csc_values,
    model_constants,
    same_values,
)
from quad2d_mpc.newton import (
    CONVEXIFY_SHIFT,
    LOW_CONVEXIFY_SHIFT,
    block_values,
    riccati_convexify,
    stage_hessian_blocks,
)
from quad2d_mpc.ocp_config import AltitudeConstraint, AltitudeMode, CostWeights
from quad2d_mpc.qp_data import Multipliers, QPData
from quad2d_sim.errors import InvalidInputError, InvalidParameterError
from quad2d_sim.model import (
    CONTROL_DIM,
    PY,
    STATE_DIM,
    THETA,
    VX,
    VY,
    QuadrotorParams,
    discrete_jacobians,
)

NO_INDEX = np.zeros(0, dtype=np.int64)

STAGE_DIM = STATE_DIM + CONTROL_DIM  # one (x_k, u_k) block of y

# Ipopt's inertia-correction constants for δ_w (Wächter & Biegler 2006, §3.1)
SHIFT_FIRST, SHIFT_MIN, SHIFT_MAX = 1e-4, 1e-20, 1e40


def jacobian_pattern(params: QuadrotorParams) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks of the structural nonzeros of the discrete Jacobians.

    Evaluated at a generic point where no entry vanishes by accident
    (sin and cos nonzero, unequal nonzero thrusts).
    """
    x = np.zeros(STATE_DIM)
    x[THETA] = 0.7
    u = np.array([1.3, 2.9])
    ad, bd = discrete_jacobians(x, u, params)
    return ad != 0.0, bd != 0.0


class TrajectoryProblem:
    """The NLP of design §2 (and §4 with a soft altitude constraint) for one horizon.

    Args:
        params: model parameters (dt, mass, thrust bounds, ...).
        horizon: number of steps N (>= 2); there are N controls and N+1 states.
        weights: cost diagonals.
        altitude: the ``py >= py_min`` constraint.

    The reference (``set_reference``) and the initial state
    (``set_initial_state``) are inputs that may change between solves without
    changing any sparsity pattern.
    """

    def __init__(
        self,
        params: QuadrotorParams,
        horizon: int,
        weights: CostWeights | None = None,
        altitude: AltitudeConstraint | None = None,
    ):
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 2:
            raise InvalidParameterError("horizon", f"must be an integer >= 2, got {horizon!r}")
        self.params = params
        self._model_constants = model_constants(params)
        self.horizon = N = int(horizon)
        self.weights = weights or CostWeights()
        self.altitude = altitude or AltitudeConstraint()

        self.n_y = STAGE_DIM * N + STATE_DIM
        self.state_index = (
            np.arange(N + 1)[:, None] * STAGE_DIM + np.arange(STATE_DIM)[None, :]
        )  # (N+1, 6) position of x_k[i] in z
        self.control_index = (
            np.arange(N)[:, None] * STAGE_DIM + STATE_DIM + np.arange(CONTROL_DIM)[None, :]
        )  # (N, 2)
        # py at steps 0 and 1 is fixed by x_init (py1 = py0 + dt vy0): rows on
        # them are redundant or unsatisfiable, so only steps 2..N get one.
        mode = self.altitude.mode
        self.altitude_steps = np.arange(2, N + 1) if mode is not AltitudeMode.OFF else np.arange(0)
        self.n_slack = self.altitude_steps.size if mode is AltitudeMode.SOFT else 0
        self.slack_index = self.n_y + np.arange(self.n_slack)
        self.n_z = self.n_y + self.n_slack
        self.n_eq = STATE_DIM * (N + 1)
        self.n_ineq = self.n_slack

        self._build_cost()
        self._build_bounds()
        self._build_eq_pattern()
        self._build_ineq()
        self.x_init = np.zeros(STATE_DIM)
        self._constraints_at = None
        self.set_reference(np.zeros((N + 1, STATE_DIM)))

    # ------------------------------------------------------------------ set-up
    def _build_cost(self) -> None:
        p = np.zeros(self.n_z)
        p[self.state_index[:-1]] = self.weights.state
        p[self.state_index[-1]] = self.weights.terminal
        p[self.control_index] = self.weights.control
        p[self.slack_index] = self.altitude.l2_penalty
        self.hessian_diag = p
        # every diagonal entry stored (zeros too): a QP with other curvature
        # values has the same pattern, so persistent workspaces only update them
        n = self.n_z
        self.P = sp.csc_matrix((p, np.arange(n), np.arange(n + 1)), shape=(n, n))
        # P's values are never written in place (a backend tells new values by a new
        # object), and hessian_diag is P.data: neither is ever modified after this.
        self.hessian_diag.flags.writeable = False
        self.linear_cost = np.zeros(self.n_z)
        self.linear_cost[self.slack_index] = self.altitude.l1_penalty

    def _build_bounds(self) -> None:
        lb = np.full(self.n_z, -np.inf)
        ub = np.full(self.n_z, np.inf)
        lb[self.control_index] = self.params.thrust_min
        ub[self.control_index] = self.params.thrust_max
        lb[self.slack_index] = 0.0
        # Bounds the QP carries; the violation also counts the hard py bound
        # at steps 0 and 1 (design §2: every bound), which no step can change.
        self.lb_qp, self.ub_qp = lb.copy(), ub
        if self.altitude.mode is AltitudeMode.HARD:
            self.lb_qp[self.state_index[self.altitude_steps, PY]] = self.altitude.py_min
            lb[self.state_index[:, PY]] = self.altitude.py_min
        self.lb_violation = lb

    def _build_eq_pattern(self) -> None:
        N = self.horizon
        mask_a, mask_b = jacobian_pattern(self.params)
        # contiguous copies: the compiled Jacobian fill takes them (np.nonzero's are views)
        self._a_rows, self._a_cols = (np.ascontiguousarray(i) for i in np.nonzero(mask_a))
        self._b_rows, self._b_cols = (np.ascontiguousarray(i) for i in np.nonzero(mask_b))
        k = np.arange(N)[:, None]
        row0 = STATE_DIM * (k + 1)
        eye = np.arange(STATE_DIM)[None, :]
        rows = [
            np.arange(STATE_DIM),  # c0 = x0 - x_init
            (row0 + eye).ravel(),  # +I on x(k+1)
            (row0 + self._a_rows[None, :]).ravel(),  # -Ad on x(k)
            (row0 + self._b_rows[None, :]).ravel(),  # -Bd on u(k)
        ]
        cols = [
            np.arange(STATE_DIM),
            self.state_index[1:].ravel(),
            (self.state_index[:-1, :][:, self._a_cols]).ravel(),
            (self.control_index[:, self._b_cols]).ravel(),
        ]
        rows_all = np.concatenate(rows)
        cols_all = np.concatenate(cols)
        nnz = rows_all.size
        # Tag every COO entry with its position, convert once, and keep the
        # map so later updates write straight into the CSC data array.
        tagged = sp.coo_matrix(
            (np.arange(1, nnz + 1, dtype=float), (rows_all, cols_all)),
            shape=(self.n_eq, self.n_z),
        ).tocsc()
        if tagged.nnz != nnz:
            raise AssertionError("duplicate entries in the constraint Jacobian pattern")
        position = np.empty(nnz, dtype=np.int64)  # COO entry -> its place in the CSC data
        position[tagged.data.astype(np.int64) - 1] = np.arange(nnz)
        start_a = STATE_DIM + N * STATE_DIM  # after c0's and the +I entries, which stay 1
        start_b = start_a + N * self._a_rows.size
        self._eq_a_position = position[start_a:start_b].reshape(N, self._a_rows.size)
        self._eq_b_position = position[start_b:].reshape(N, self._b_rows.size)
        self.A_eq = tagged
        self.A_eq.data = np.zeros(nnz)
        self._jacobian_at: np.ndarray | None = None

    def _build_ineq(self) -> None:
        if self.n_ineq == 0:
            self.G = None
            return
        j = np.arange(self.n_slack)
        py_cols = self.state_index[self.altitude_steps, PY]
        self._ineq_py_cols = py_cols
        # -(py + dpy) - (s + ds) <= -py_min  <=>  py + s >= py_min
        self.G = sp.csc_matrix(
            (np.full(2 * self.n_slack, -1.0), (np.r_[j, j], np.r_[py_cols, self.slack_index])),
            shape=(self.n_ineq, self.n_z),
        )

    # ------------------------------------------------------------------ inputs
    def set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray | None = None) -> None:
        """Desired states (N+1, 6) and controls (N, 2, default 0) for the horizon."""
        x_ref = np.asarray(x_ref, dtype=float)
        N = self.horizon
        if x_ref.shape != (N + 1, STATE_DIM):
            raise InvalidInputError(
                f"x_ref must have shape {(N + 1, STATE_DIM)}, got {x_ref.shape}"
            )
        z_ref = np.zeros(self.n_z)
        z_ref[self.state_index] = x_ref
        if u_ref is not None:
            u_ref = np.asarray(u_ref, dtype=float)
            if u_ref.shape != (N, CONTROL_DIM):
                raise InvalidInputError(
                    f"u_ref must have shape {(N, CONTROL_DIM)}, got {u_ref.shape}"
                )
            z_ref[self.control_index] = u_ref
        if not np.all(np.isfinite(z_ref)):
            raise InvalidInputError("reference contains non-finite values")
        self.x_ref = x_ref.copy()
        self.z_ref = z_ref
        residual = -self.hessian_diag * z_ref
        self._cost_constant = 0.5 * float(np.dot(self.hessian_diag * z_ref, z_ref))
        self._q = residual + self.linear_cost  # J = ½ zᵀPz + qᵀz + const

    def set_initial_state(self, x_init: np.ndarray) -> None:
        """The measured state that ``c0 = x0 - x_init`` pins, shape (6,)."""
        x_init = np.asarray(x_init, dtype=float).reshape(-1)
        if x_init.shape != (STATE_DIM,) or not np.all(np.isfinite(x_init)):
            raise InvalidInputError(f"x_init must be 6 finite numbers, got {x_init!r}")
        self.x_init = x_init.copy()

    # --------------------------------------------------------------- functions
    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (N+1, 6) and controls (N, 2) of a decision vector."""
        return z[self.state_index], z[self.control_index]

    def pack(self, x: np.ndarray, u: np.ndarray, slack: np.ndarray | None = None) -> np.ndarray:
        """Inverse of :meth:`split`; slacks default to the smallest feasible ones."""
        z = np.zeros(self.n_z)
        z[self.state_index] = x
        z[self.control_index] = u
        if self.n_slack:
            if slack is None:
                slack = np.maximum(
                    0.0, self.altitude.py_min - z[self.state_index[self.altitude_steps, PY]]
                )
            z[self.slack_index] = slack
        return z

    def cost(self, z: np.ndarray) -> float:
        """J(z) including its constant term."""
        return float(
            0.5 * np.dot(self.hessian_diag * z, z) + np.dot(self._q, z) + self._cost_constant
        )

    def gradient(self, z: np.ndarray) -> np.ndarray:
        return self.hessian_diag * z + self._q

    def constraints(self, z: np.ndarray) -> np.ndarray:
        """Equality residuals c(z), shape (6 (N+1),).

        The SQP evaluates each accepted trial point twice (its violation in
        the line search, then the next QP), so the last point's values are
        kept (returned read-only).
        """
        cached = self._constraints_at
        if (
            cached is not None
            and same_values(cached[1], self.x_init)
            and same_values(cached[0], z)
        ):
            return cached[2]
        c = np.empty((self.horizon + 1, STATE_DIM))
        euler_residuals(z, self.x_init, self.horizon, self._model_constants, c)
        c = c.ravel()
        c.flags.writeable = False
        self._constraints_at = (np.array(z, copy=True), self.x_init.copy(), c)
        return c

    def inequalities(self, z: np.ndarray) -> np.ndarray:
        """General inequality values ``G z`` (their bound is ``-py_min``)."""
        if self.n_ineq == 0:
            return np.zeros(0)
        return -(z[self.state_index[self.altitude_steps, PY]] + z[self.slack_index])

    def violation(self, z: np.ndarray) -> float:
        """Total violation ``||c||_1 + Σ max(0, bound excess)`` (design §2)."""
        c = self.constraints(z).reshape(self.horizon + 1, STATE_DIM)
        py_cols, slack_cols = (
            (self._ineq_py_cols, self.slack_index) if self.n_ineq else (NO_INDEX, NO_INDEX)
        )
        return float(
            bound_and_row_violation(
                z,
                c,
                self.lb_violation,
                self.ub_qp,
                py_cols,
                slack_cols,
                float(self.altitude.py_min),
            )
        )

    def eq_jacobian(self, z: np.ndarray) -> sp.csc_matrix:
        """∇c(z) as CSC, a matrix of its own (the index arrays, never written, are shared).

        The SQP asks for it twice at each accepted point (stationarity, then
        the next QP), so the last point's matrix is kept.  A new point gets a
        new matrix: a QPData kept from an earlier call stays consistent with
        its own stage Jacobians.
        """
        if self._jacobian_at is not None and same_values(self._jacobian_at, z):
            return self.A_eq
        self._jacobian_at = np.array(z, copy=True)
        N = self.horizon
        ad, bd = np.empty((N, STATE_DIM, STATE_DIM)), np.empty((N, STATE_DIM, CONTROL_DIM))
        euler_jacobians(z, N, self._model_constants, ad, bd)
        self._stage_jacobians = (ad, bd)
        data = np.ones(self.A_eq.data.size)
        jacobian_csc_values(
            ad, bd, self._a_rows, self._a_cols, self._eq_a_position,
            self._b_rows, self._b_cols, self._eq_b_position, data,
        )  # fmt: skip
        # a matrix of its own; the index arrays (never written) are shared, which
        # skips scipy's format checks
        self.A_eq = copy.copy(self.A_eq)
        self.A_eq.data = data
        return self.A_eq

    def theta_curvature(self, z: np.ndarray, eq_multipliers: np.ndarray) -> np.ndarray:
        """``∂²/∂θ_k² (λᵀ c)`` at z for k < N, clipped at 0, shape (N,).

        The dynamics' curvature that the Gauss-Newton Hessian drops, on the
        only diagonal entries it has (the thrust tilt ``sin θ``, ``cos θ`` in
        the velocity rows): ``-dt T_k (λ_vx sin θ_k - λ_vy cos θ_k) / m`` with
        λ the multipliers of ``c(k+1)`` and T_k the total thrust.  The θ-u cross
        terms are left out (the Hessian stays diagonal) and a negative value
        is dropped (it stays positive definite).
        """
        x, u = self.split(z)
        lam = np.asarray(eq_multipliers, dtype=float).reshape(self.horizon + 1, STATE_DIM)[1:]
        theta = x[:-1, THETA]
        total = u[:, 0] + u[:, 1]
        curvature = (
            -self.params.dt
            * total
            * (lam[:, VX] * np.sin(theta) - lam[:, VY] * np.cos(theta))
            / self.params.mass
        )
        return np.maximum(curvature, 0.0)

    def qp(self, z: np.ndarray, curvature_multipliers: Multipliers | None = None) -> QPData:
        """The SQP subproblem at z.

        Gauss-Newton (design §2): the Hessian is the cost's P.  With
        ``curvature_multipliers`` (the current multiplier estimate) the θ
        diagonal also gets :meth:`theta_curvature`.
        """
        A = self.eq_jacobian(z)
        hessian_diag, P = self.hessian_diag, self.P
        curvature = (
            None
            if curvature_multipliers is None
            else self.theta_curvature(z, curvature_multipliers.eq)
        )
        if curvature is not None and np.any(curvature):
            hessian_diag = hessian_diag.copy()
            hessian_diag[self.state_index[:-1, THETA]] += curvature
            # a matrix of its own with these values; the index arrays (never
            # written) are shared, which skips scipy's format checks
            P = copy.copy(P)
            P.data = hessian_diag
        if self.n_ineq:
            h = -self.inequalities(z) - self.altitude.py_min
        else:
            h = None
        return QPData(
            P=P,
            g=self.gradient(z),
            A=A,
            b=-self.constraints(z),
            G=self.G,
            h=h,
            lb=self.lb_qp - z,
            ub=self.ub_qp - z,
            hessian_diag=hessian_diag,
            stage_jacobians=self._stage_jacobians,
            layout=self,
            point=z,
            curvature_multipliers=curvature_multipliers,
        )

    def exact_stage_hessians(
        self, z: np.ndarray, eq_multipliers: np.ndarray, delta: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """``∇²_yy L`` at z as stage blocks: (N, 8, 8) of (x_k, u_k) and (6, 6) of x_N.

        ``L = J + λᵀc`` (the stationarity's sign): the cost's diagonal plus the
        dynamics' curvature on each stage's (θ_k, u1_k, u2_k)
        (:func:`~quad2d_mpc.newton.stage_hessian_blocks`); ``delta`` is added
        on every state and thrust.
        """
        N = self.horizon
        if not hasattr(self, "_stage_cost_diag"):  # the cost's part never changes
            self._stage_cost_diag = self.hessian_diag[: STAGE_DIM * N].reshape(N, STAGE_DIM)
            self._terminal_cost_diag = self.hessian_diag[self.state_index[-1]]
            self._shift_weights = np.maximum(
                self.hessian_diag[self.state_index], 1e-6 * (1.0 + float(self.hessian_diag.max()))
            )
        hs = np.empty((N, STAGE_DIM, STAGE_DIM))
        ht = np.empty((STATE_DIM, STATE_DIM))
        stage_hessian_blocks(
            z, np.asarray(eq_multipliers, dtype=float), self._stage_cost_diag,
            self._terminal_cost_diag, self.params.dt / self.params.mass, float(delta), hs, ht,
        )  # fmt: skip
        return hs, ht

    def _block_pattern(self) -> None:
        """CSC pattern of a P with full stage blocks, and the map from the blocks' values."""
        N = self.horizon
        k = np.arange(N)[:, None, None] * STAGE_DIM
        i = np.arange(STAGE_DIM)
        rows = [np.broadcast_to(k + i[None, :, None], (N, STAGE_DIM, STAGE_DIM)).ravel()]
        cols = [np.broadcast_to(k + i[None, None, :], (N, STAGE_DIM, STAGE_DIM)).ravel()]
        t = STAGE_DIM * N + np.arange(STATE_DIM)
        rows.append(np.repeat(t, STATE_DIM))
        cols.append(np.tile(t, STATE_DIM))
        rows.append(self.slack_index)
        cols.append(self.slack_index)
        rows_all, cols_all = np.concatenate(rows), np.concatenate(cols)
        nnz = rows_all.size
        tagged = sp.coo_matrix(
            (np.arange(1, nnz + 1, dtype=float), (rows_all, cols_all)), shape=(self.n_z, self.n_z)
        ).tocsc()
        self._block_perm = tagged.data.astype(np.int64) - 1
        self._block_P = tagged

    def exact_qp(
        self,
        z: np.ndarray,
        multipliers: Multipliers,
        floor: float = 1e-3,
        shift: float = CONVEXIFY_SHIFT,
        project: bool = False,
        shift_from: float | None = None,
        low_shift: float | None = LOW_CONVEXIFY_SHIFT,
    ) -> QPData | None:
        """The SQP subproblem at z with the exact Lagrangian Hessian, made convex.

        The reduced Hessian's Riccati pivots below ``floor`` are lifted and the
        QP is rewritten with positive definite stage blocks and the same
        solution (:func:`~quad2d_mpc.newton.riccati_convexify`, ``shift`` its
        margin w).  Where that margin alone makes a pivot low, the sweep runs
        again with the margin ``low_shift`` (None: no second sweep), and the
        lifts and the shift below use it.  With ``shift_from`` (the last δ used, 0 for none yet), a
        reduced Hessian that needs a lift is instead shifted: the Hessian plus
        δ I on every state and thrust (not the slacks), δ from Ipopt's
        inertia-correction sequence (Wächter & Biegler 2006, §3.1: 1e-4, then
        x100; after a δ_last, δ_last / 3, then x8), the first that needs no
        lift (``hessian_shift``).
        ``None`` when that fails (the caller takes a Gauss-Newton step instead).
        """
        base = self.qp(z)
        ad, bd = base.stage_jacobians
        N = self.horizon
        b = base.b.reshape(N + 1, STATE_DIM)
        lift = np.empty((N, CONTROL_DIM, CONTROL_DIM))
        h_out = np.empty((N, STAGE_DIM, STAGE_DIM))
        ht_out = np.empty((STATE_DIM, STATE_DIM))
        p_out = np.empty((N + 1, STATE_DIM, STATE_DIM))
        g_out = np.empty((N + 1, STAGE_DIM))
        # thrusts at a bound, or with a bound multiplier: the active set expected
        u_lb, u_ub = base.lb[self.control_index], base.ub[self.control_index]
        nu = multipliers.box[self.control_index]
        nu_zero = 1e-9 * (1.0 + float(np.abs(nu).max(initial=0.0)))
        active = (u_lb > -1e-9) | (u_ub < 1e-9) | (np.abs(nu) > nu_zero)

        def convexify(delta: float, margin: float) -> int:
            hs, ht = self.exact_stage_hessians(z, multipliers.eq, delta)
            weights = self._shift_weights  # (N+1, 6): W_k's scale, the state weights
            return riccati_convexify(
                hs, ht, ad, bd, b, margin * weights, floor, active, project,
                lift, h_out, ht_out, p_out, g_out,
            )  # fmt: skip

        delta, margin = 0.0, shift
        lifted = convexify(delta, margin)
        if lifted > 0 and low_shift is not None and low_shift < shift:
            margin = low_shift
            lifted = convexify(delta, margin)
            if lifted < 0:  # a pivot the low margin cannot invert: back to the margin
                margin = shift
                lifted = convexify(delta, margin)
        if lifted > 0 and shift_from is not None:
            delta = max(SHIFT_MIN, shift_from / 3.0) if shift_from > 0.0 else SHIFT_FIRST
            grow = 8.0 if shift_from > 0.0 else 100.0
            while delta <= SHIFT_MAX and (lifted := convexify(delta, margin)) > 0:
                delta *= grow
        if lifted < 0:
            return None
        if not hasattr(self, "_block_perm"):
            self._block_pattern()
        slack_diag = self.hessian_diag[self.slack_index]
        P = copy.copy(self._block_P)  # shares the (never written) index arrays
        P.data = np.empty(self._block_perm.size)
        diag = np.empty(self.n_z)
        if not block_values(h_out, ht_out, slack_diag, self._block_perm, P.data, diag):
            return None
        g = base.g.copy()
        g[: STAGE_DIM * N] += g_out[:N].ravel()
        p_out[0] = 0.0  # the x_0 term has no gradient where c0 holds
        return QPData(
            P=P,
            g=g,
            A=base.A,
            b=base.b,
            G=base.G,
            h=base.h,
            lb=base.lb,
            ub=base.ub,
            hessian_diag=diag,
            stage_jacobians=base.stage_jacobians,
            layout=self,
            point=z,
            curvature_multipliers=multipliers,
            stage_hessians=(h_out, ht_out),
            eq_multiplier_shift=p_out,
            lifted_stages=int(lifted),
            pinned=active,
            hessian_shift=delta if lifted == 0 else 0.0,
            convexify_margin=margin,
        )

    def correction_qp(self, qp: QPData, trial: np.ndarray) -> QPData:
        """The second-order correction's QP for ``qp``'s step ending at ``trial``.

        The same QP with the equalities' right side ``b - c(trial)`` (its step
        then also cancels the dynamics' residual at the trial point, to second
        order; Nocedal & Wright, §18.3); an exact-Hessian QP's gradient gets the
        matching change of its rewrite, ``[A_k B_k]ᵀ P'_(k+1) Δb_(k+1)`` (linear
        in b, see :func:`~quad2d_mpc.newton.riccati_convexify`).
        """
        delta_b = -self.constraints(trial)
        g = qp.g
        if qp.eq_multiplier_shift is not None:
            ad, bd = qp.stage_jacobians
            N = self.horizon
            pb = np.matmul(
                qp.eq_multiplier_shift[1:], delta_b.reshape(N + 1, STATE_DIM)[1:, :, None]
            )  # (N, 6, 1): P'_(k+1) Δb_(k+1)
            g = g.copy()
            g_y = g[: STAGE_DIM * N].reshape(N, STAGE_DIM)
            g_y[:, :STATE_DIM] += np.matmul(ad.transpose(0, 2, 1), pb)[:, :, 0]
            g_y[:, STATE_DIM:] += np.matmul(bd.transpose(0, 2, 1), pb)[:, :, 0]
        return dataclasses.replace(qp, b=qp.b + delta_b, g=g)

    def stationarity(self, z: np.ndarray, multipliers: Multipliers) -> float:
        """``||∇J + ∇cᵀ λ + Gᵀ μ + ν||_∞`` at z: the KKT stationarity residual."""
        self.eq_jacobian(z)  # the stage Jacobians at z (kept for the next QP)
        r = self.gradient(z) + multipliers.box
        add_jacobian_transpose_product(*self._stage_jacobians, multipliers.eq, r)
        if self.n_ineq:
            # Gᵀμ: every row of G is -1 on one py and -1 on its slack
            r[self._ineq_py_cols] -= multipliers.ineq
            r[self.slack_index] -= multipliers.ineq
        return float(np.max(np.abs(r)))

    def zero_multipliers(self) -> Multipliers:
        return Multipliers(np.zeros(self.n_eq), np.zeros(self.n_ineq), np.zeros(self.n_z))

    # ----------------------------------------------------------- initial guess
    def initial_guess(self, kind: str = "zero") -> np.ndarray:
        """``zero`` (the report's flat guess y = 0) or ``hover`` (x = x_init, u = m g / 2)."""
        if kind == "zero":
            return np.zeros(self.n_z)
        if kind == "hover":
            x = np.repeat(self.x_init[None, :], self.horizon + 1, axis=0)
            u = np.full((self.horizon, CONTROL_DIM), self.params.hover_thrust)
            return self.pack(x, u)
        raise InvalidParameterError("initial_guess", f"{kind!r} is not one of zero, hover")

    def shift(self, z: np.ndarray, steps: int = 1) -> np.ndarray:
        """Warm start ``steps`` ticks later: drop the first stages, extend the end.

        Each new last control repeats the old one and each new last state is
        its Euler step from the old last state, so the tail stays dynamically
        consistent.  ``steps = 0`` gives a copy.
        """
        z = np.array(z, dtype=float, copy=True)
        n_y, s = self.n_y, self.slack_index
        x_next = np.empty(STATE_DIM)
        for _ in range(steps):
            # x_N's Euler step under u_(N-1), which both stay in place as the new
            # x_(N-1), u_(N-1) once stages 1..N-1 and x_N move up one stage
            euler_step_into(z, n_y - STATE_DIM, n_y - STATE_DIM - CONTROL_DIM,
                            self._model_constants, x_next)  # fmt: skip
            z[: n_y - STAGE_DIM] = z[STAGE_DIM:n_y].copy()
            z[n_y - STATE_DIM : n_y] = x_next
            if self.n_slack:
                z[s[:-1]] = z[s[1:]].copy()
        return z

    def shift_multipliers(self, m: Multipliers, steps: int = 1) -> Multipliers:
        """The multipliers matching :meth:`shift` (first stages dropped, last one repeated)."""
        eq, ineq, box = m.eq.copy(), m.ineq.copy(), m.box.copy()
        n_y, s = self.n_y, self.slack_index
        for _ in range(steps):
            eq[:-STATE_DIM] = eq[STATE_DIM:].copy()
            if self.n_ineq:
                ineq[:-1] = ineq[1:].copy()
            box[: n_y - STAGE_DIM] = box[STAGE_DIM:n_y].copy()
            if self.n_slack:
                box[s[:-1]] = box[s[1:]].copy()
        return Multipliers(eq, ineq, box)
