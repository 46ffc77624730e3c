"""A primal-dual active-set QP solver for the horizon problem's stage structure.

The SQP subproblems of :class:`~quad2d_mpc.ocp.TrajectoryProblem` have a
diagonal, positive Hessian (Gauss-Newton: the cost's ``P``), equality rows
that couple only neighbouring stages (``x(k+1) = A_k x(k) + B_k u(k) + ...``),
bounds on single variables (the thrusts, a hard ``py`` bound) and, with the
soft altitude constraint, one row ``py_k + s_k >= py_min`` per step with its own
slack.  For a guess of which bounds are active, the QP is an equality-
constrained one whose multipliers solve ``S λ = r`` with ``S = A D Aᵀ``
(``D`` = the inverse Hessian on the free variables): block tridiagonal, so a
banded Cholesky factorization costs O(N).  The guess is then corrected from
the signs of the multipliers and the bounds violated (Hintermüller, Ito and
Kunisch's primal-dual active-set method) until it is consistent.

Within an SQP and from one MPC tick to the next the active set barely moves,
so a solve is usually one or two banded factorizations, against PIQP's dozen.
When the structure does not apply (a zero Hessian entry on the states or
thrusts, a QP without stage data), the active-set iteration does not settle,
the banded factorization fails or the settled answer misses ``A d = b`` (a
nearly singular system: typically an infeasible QP), the QP goes to the PIQP
workspace instead; its answer (or its report that the QP is infeasible) is
returned.

Per constrained step the soft altitude pair ``(py, s)`` is in one of three
states, because at the optimum ``s = max(0, py_min - py)``:

``ABOVE``
    ``py >= py_min``, the slack is at 0 (its bound active), the row inactive;
``BELOW``
    ``py < py_min``, the row active, ``s = py_min - py`` (the penalty acts on py);
``AT``
    ``py = py_min`` exactly, ``s = 0``: the kink of the exact penalty.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.linalg.lapack import dpbtrf, dpbtrs

from quad2d_mpc.dynamics_kernels import add_jacobian_transpose_product, jacobian_product
from quad2d_mpc.newton import new_stage_cache
from quad2d_mpc.ocp import jacobian_pattern
from quad2d_mpc.qp.block_pdas import (  # the states' codes are defined once, there
    ABOVE,
    AT,
    AT_LOWER,
    AT_UPPER,
    BELOW,
    BOUND_FLUX,
    EQUALITY_FAILED,
    FACTOR_FAILED,
    FLOOR_FLUX,
    FREE,
    NOT_SETTLED,
    PRIMAL_MARGIN,
    SOLVED,
    block_pdas_solve,
    deepest_of_runs,
)
from quad2d_mpc.qp.piqp_backend import PiqpBackend
from quad2d_mpc.qp.result import QPBackend, QPResult
from quad2d_mpc.qp_data import Multipliers, QPData
from quad2d_sim.model import CONTROL_DIM, PY, STATE_DIM

STAGE_DIM = STATE_DIM + CONTROL_DIM


# Multipliers below this times (1 + the largest one) mark an inactive constraint.
MULTIPLIER_ZERO = 1e-6

EMPTY = np.zeros(0)

# Accepted residual of A d = b, times (1 + max |b|); a well-posed active set gives ~1e-12.
EQUALITY_TOLERANCE = 1e-8


def _limit(changes: int | None) -> int:
    """An in-flux limit for the compiled loop (-1: none)."""
    return -1 if changes is None else int(changes)


class ActiveSetBackend(QPBackend):
    """Primal-dual active-set solves on the banded KKT system, PIQP as fallback.

    Args:
        max_iterations: active-set corrections per QP before the fallback.
        fallback: the backend for QPs this one cannot take (default: a
            persistent PIQP workspace).
        floor_changes_to_fallback: when the first correction moves at least
            this many soft-altitude pairs, the QP goes to the fallback at once
            (a floor segment in flux takes PDAS one or two pairs per
            correction; ``None``: never).
        bound_changes_to_fallback: the same for bounds: a first correction that
            moves this many is far from the answer (a QP from a flat guess, not a
            warm-started tick's; ``None``: never).
    """

    solver = "active-set"

    # Up to max_iterations warm-started corrections cost less than one PIQP solve; a QP
    # that needs more is a floor segment in flux, where PIQP is cheaper (design.md).
    def __init__(
        self,
        max_iterations: int = 10,
        fallback=None,
        floor_changes_to_fallback: int | None = 3,
        bound_changes_to_fallback: int | None = 55,
    ):
        self.max_iterations = max_iterations
        self.floor_changes_to_fallback = floor_changes_to_fallback
        self.bound_changes_to_fallback = bound_changes_to_fallback
        self.fallback = fallback or PiqpBackend()
        self.fallbacks = 0  # QPs handed to the fallback, for diagnostics and tests
        self.fallback_reason = ""
        self._layout_key = None
        self._work: dict | None = None  # the compiled correction's arrays, per set-up
        self._bound_state: np.ndarray | None = None
        self._altitude_state: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the active set (cold start on the next QP)."""
        self._bound_state = None
        self._altitude_state = None
        self.fallback.reset()

    def prime(self, qp: QPData) -> None:
        """Set up the fallback's workspace for ``qp``'s pattern (PIQP's first solve
        of a pattern costs several ms); counts no fallback."""
        self.fallback.prime(qp)

    # ------------------------------------------------------------------ set-up
    def _setup(self, qp: QPData) -> None:
        layout = qp.layout
        n_blocks = layout.horizon + 1
        n = STATE_DIM * n_blocks
        self._n = n
        self._state_index = layout.state_index
        self._control_index = layout.control_index
        # Only the structural nonzeros of S's blocks are stored: S_jj[a, b] where
        # rows a and b of [A B] share a column, S_j,j+1[i, k] where A_j[k, i] != 0.
        # They set the band: the diagonal blocks reach distance 4 (B couples vx,
        # vy and omega), and S_j,j+1 holds D_xj A_jᵀ, whose identity part sits at
        # distance 6 and the rest closer (A_j is upper triangular in this state
        # order) — so 6, not the 11 of dense 6 x 6 blocks.
        mask_a, mask_b = jacobian_pattern(layout.params)
        stage = np.hstack([mask_a, mask_b]).astype(int)
        diag_nz = (stage @ stage.T > 0) | np.eye(STATE_DIM, dtype=bool)
        a, b = np.nonzero(np.triu(diag_nz))
        oa, ob = np.nonzero(mask_a.T)
        kd = max(int((b - a).max()), int((STATE_DIM + ob - oa).max()))
        self._kd = kd
        # Positions in LAPACK's upper banded storage ab[kd + i - j, j] = S[i, j],
        # kept in Fortran order (column j's entries are contiguous) for dpbtrf.
        width = kd + 1
        blocks = STATE_DIM * np.arange(n_blocks)[:, None]
        rows, cols = (blocks + a[None, :]).ravel(), (blocks + b[None, :]).ravel()
        self._diag_pos = cols * width + (kd + rows - cols)
        self._diag_ab = (a, b)
        self._off_ab = (oa, ob)
        rows = (blocks[:-1] + oa[None, :]).ravel()
        cols = (blocks[:-1] + STATE_DIM + ob[None, :]).ravel()
        self._off_pos = cols * width + (kd + rows - cols)
        self._ab = np.zeros((width, n), order="F")
        self._factor = np.zeros((width, n), order="F")
        self._ab_flat = self._ab.T.reshape(-1)  # a view: writes land in _ab
        assert np.shares_memory(self._ab_flat, self._ab)
        self._bounded = np.flatnonzero(np.isfinite(qp.lb) | np.isfinite(qp.ub))
        self._slack = np.asarray(layout.slack_index)
        self._bounded = np.setdiff1d(self._bounded, self._slack)
        self._alt_py = layout.state_index[layout.altitude_steps, PY]
        if self._slack.size == 0:
            self._alt_py = self._alt_py[:0]
        self._layout_key = self._key_of(qp)
        self._work = None  # sized by this problem's bounds and slacks
        self._bound_state = None
        self._altitude_state = None

    @staticmethod
    def _key_of(qp: QPData) -> tuple:
        """What the set-up depends on: the problem, its sizes, which variables are bounded."""
        bounded = np.isfinite(qp.lb) | np.isfinite(qp.ub)
        return (id(qp.layout), qp.g.size, qp.b.size, bounded.tobytes())

    def _applicable(self, qp: QPData) -> bool:
        layout = qp.layout
        if layout is None or qp.stage_jacobians is None or qp.hessian_diag is None:
            return False
        if layout.n_slack and qp.h is None:
            return False
        if qp.stage_hessians is not None:
            return True  # full stage blocks (the exact Hessian's, convexified: PD)
        # the slacks never enter the banded system (a zero quadratic penalty is fine)
        return bool(np.all(qp.hessian_diag[: layout.n_y] > 0.0))

    # ------------------------------------------------------------- warm start
    def _states_from_multipliers(self, m: Multipliers) -> None:
        """Active set from multipliers (e.g. the previous tick's, shifted).

        Ours are exactly zero on inactive constraints, an interior point's (a
        fallback's) only small, so multipliers below MULTIPLIER_ZERO relative
        to the largest count as zero.
        """
        box = m.box[self._bounded]
        # relative to the bounds' own multipliers: the slacks' (about the L1 penalty,
        # 1e4) would make every thrust's look like zero
        zero = MULTIPLIER_ZERO * (1.0 + float(np.abs(box).max(initial=0.0)))
        self._bound_state = np.where(
            box < -zero, AT_LOWER, np.where(box > zero, AT_UPPER, FREE)
        ).astype(np.int64)
        if self._slack.size:
            mu, nu_s = m.ineq, m.box[self._slack]
            zero = MULTIPLIER_ZERO * (1.0 + float(np.abs(mu).max(initial=0.0)))
            self._altitude_state = np.where(
                mu > zero, np.where(nu_s < -zero, AT, BELOW), ABOVE
            ).astype(np.int64)

    def _informative(self, qp: QPData, m: Multipliers) -> bool:
        """Multipliers of this QP's shape that say something (a cold start's are zeros)."""
        if m.box.shape != qp.g.shape or m.ineq.shape != (self._slack.size,):
            return False
        return bool(np.any(m.box) or np.any(m.ineq))

    def _states_from_step(self, qp: QPData, step: np.ndarray) -> None:
        """Active set read off a primal solution (e.g. an interior point one)."""
        d_b = step[self._bounded]
        lb, ub = qp.lb[self._bounded], qp.ub[self._bounded]
        tol = 1e-6
        self._bound_state = np.where(
            d_b <= lb + tol, AT_LOWER, np.where(d_b >= ub - tol, AT_UPPER, FREE)
        ).astype(np.int64)
        if self._slack.size:
            # py + s - py_min after the step, and the slack after it
            row = step[self._alt_py] + step[self._slack] + qp.h
            s_new = step[self._slack] - qp.lb[self._slack]
            above = row - s_new > tol  # py above the floor
            self._altitude_state = np.where(above, ABOVE, np.where(s_new > tol, BELOW, AT)).astype(
                np.int64
            )

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        qp: QPData,
        warm_step: np.ndarray | None = None,
        warm_multipliers: Multipliers | None = None,
        time_limit: float | None = None,
    ):
        """Solve one QP; ``warm_multipliers`` (if given) seed the active set."""
        start = time.perf_counter()
        if not self._applicable(qp):
            self.fallback_reason = "no stage structure or a zero Hessian entry"
            return self._to_fallback(qp, warm_step, warm_multipliers, time_limit)
        if self._layout_key != self._key_of(qp):
            self._setup(qp)
        if warm_multipliers is not None and self._informative(qp, warm_multipliers):
            self._states_from_multipliers(warm_multipliers)
        if self._bound_state is None:
            self._bound_state = np.zeros(self._bounded.size, dtype=np.int64)
        if self._altitude_state is None:
            self._altitude_state = np.zeros(self._slack.size, dtype=np.int64)

        prepared = self._prepare(qp)
        if prepared["blocks"] is not None:
            return self._solve_blocks(qp, prepared, start, warm_step, warm_multipliers, time_limit)
        self._visited = {self._bound_state.tobytes() + self._altitude_state.tobytes()}
        self._single_change = False
        # the states before the first correction, for the in-flux rules
        altitude_before, bounds_before = self._altitude_state.copy(), self._bound_state.copy()
        for iteration in range(1, self.max_iterations + 1):
            solved = self._solve_active_set(qp, prepared)
            if solved is None and np.any(self._altitude_state == AT):
                # Pinning py at many steps at once can over-determine the dynamics
                # (S singular); BELOW pins nothing, and the next correction sorts it out.
                self._altitude_state[self._altitude_state == AT] = BELOW
                continue
            if solved is None:  # S not positive definite: let the IPM decide
                self.fallback_reason = "banded factorization failed"
                break
            step, multipliers, changed = solved
            if not changed and not self._satisfies_equalities(qp, step, prepared):
                # A nearly singular system for this active set (an infeasible QP, or
                # one pinned at too many bounds): its answer cannot be trusted.
                self.fallback_reason = "equality residual too large (QP infeasible?)"
                break
            if iteration == 1 and self._in_flux(altitude_before, bounds_before):
                break
            if not changed:
                self.fallback_reason = ""
                return QPResult(
                    True,
                    step,
                    multipliers,
                    "solved",
                    time.perf_counter() - start,
                    iteration,
                    {"fallback": False},
                )
        else:
            self.fallback_reason = f"active set not settled in {self.max_iterations} corrections"
        self._bound_state = None
        self._altitude_state = None
        return self._to_fallback(qp, warm_step, warm_multipliers, time_limit)

    def _solve_blocks(self, qp, prep, start, warm_step, warm_multipliers, time_limit):
        """:meth:`solve` for full stage blocks: the whole active-set loop in one
        compiled call (:func:`~quad2d_mpc.qp.block_pdas.block_pdas_solve`)."""
        w = prep["work"]
        nbd, na = self._bounded.size, self._slack.size
        rows = self.max_iterations + 1
        info = np.zeros(3, dtype=np.int64)
        code = block_pdas_solve(
            prep["blocks"], prep["g_blocks"].reshape(-1, STAGE_DIM), prep["ad"], prep["bd"],
            prep["b_blocks"], prep["lb_blocks"], prep["ub_blocks"], self._bounded,
            self._bound_state, self._alt_py, prep.get("floor", EMPTY), prep.get("s_lb", EMPTY),
            prep.get("p_s", EMPTY), prep.get("g_s", EMPTY), self._altitude_state, prep["tol"],
            w["step"], w["lam"], w["resid"], w["nu_b"], w["mu"], w["d_s"], w["nu_s"],
            w["new_b"], w["new_a"], w["single"], w["cache"], self.max_iterations,
            _limit(self.floor_changes_to_fallback), _limit(self.bound_changes_to_fallback),
            EQUALITY_TOLERANCE, np.empty((rows, nbd), dtype=np.int64),
            np.empty((rows, na), dtype=np.int64), info,
        )  # fmt: skip
        corrections, moved = int(info[0]), int(info[1])
        self._single_change = bool(info[2])
        if code == SOLVED:
            self.fallback_reason = ""
            n_y = qp.layout.n_y
            step = np.empty(qp.g.size)
            step[:n_y] = w["step"].reshape(-1)[:n_y]
            box = np.zeros(qp.g.size)
            box[self._bounded] = w["nu_b"]
            if na:
                step[self._slack] = w["d_s"]
                box[self._slack] = w["nu_s"]
            multipliers = Multipliers(w["lam"].reshape(-1).copy(), w["mu"].copy(), box)
            return QPResult(
                True, step, multipliers, "solved", time.perf_counter() - start, corrections,
                {"fallback": False},
            )  # fmt: skip
        self._bound_state = None
        self._altitude_state = None
        if code == FACTOR_FAILED:
            # a convexified exact-Hessian QP this ill-conditioned costs PIQP its
            # iteration cap; the SQP's Gauss-Newton retry is the cheaper way on
            self.fallback_reason = "banded factorization failed"
            return QPResult(
                False, None, None, self.fallback_reason, time.perf_counter() - start, corrections
            )
        self.fallback_reason = {
            EQUALITY_FAILED: "equality residual too large (QP infeasible?)",
            FLOOR_FLUX: f"{moved} altitude pairs moved in the first correction",
            BOUND_FLUX: f"{moved} bounds moved in the first correction",
            NOT_SETTLED: f"active set not settled in {self.max_iterations} corrections",
        }[code]
        return self._to_fallback(qp, warm_step, warm_multipliers, time_limit)

    def _in_flux(self, altitude_before: np.ndarray, bounds_before: np.ndarray) -> bool:
        """True (and the reason set) when a correction moved too many altitude pairs or bounds."""
        altitude = (self.floor_changes_to_fallback, altitude_before, self._altitude_state)
        bounds = (self.bound_changes_to_fallback, bounds_before, self._bound_state)
        for (limit, before, after), what in ((altitude, "altitude pairs"), (bounds, "bounds")):
            moved = int(np.count_nonzero(before != after))
            if limit is not None and moved >= limit:
                self.fallback_reason = f"{moved} {what} moved in the first correction"
                return True
        return False

    def _to_fallback(self, qp, warm_step, warm_multipliers, time_limit):
        self.fallbacks += 1
        res = self.fallback.solve(qp, warm_step, warm_multipliers, time_limit)
        res.extras = {**res.extras, "fallback": True}
        if res.found and self._layout_key is not None and self._applicable(qp):
            self._states_from_step(qp, res.step)
        return res

    def _satisfies_equalities(self, qp: QPData, step: np.ndarray, prep: dict) -> bool:
        residual = np.abs(self._apply_a(step, prep["ad"], prep["bd"]) - qp.b).max()
        return float(residual) <= EQUALITY_TOLERANCE * (1.0 + float(np.abs(qp.b).max()))

    @staticmethod
    def _apply_a(v: np.ndarray, ad: np.ndarray, bd: np.ndarray) -> np.ndarray:
        """``A v`` from the stage blocks: rows c0 = x0, c(k+1) = x(k+1) - A_k x(k) - B_k u(k)."""
        out = np.empty(STATE_DIM * (ad.shape[0] + 1))
        jacobian_product(v, ad, bd, out)
        return out

    @staticmethod
    def _apply_a_transpose(lam, ad, bd, n_z: int) -> np.ndarray:
        """``Aᵀ λ`` from the stage blocks (zero on the slacks)."""
        out = np.zeros(n_z)
        add_jacobian_transpose_product(ad, bd, np.ascontiguousarray(lam).reshape(-1), out)
        return out

    def _prepare(self, qp: QPData) -> dict:
        """What every active-set correction of this QP shares."""
        ad, bd = qp.stage_jacobians
        n_stages = ad.shape[0]
        prep = {
            "ad": ad,
            "bd": bd,
            "lb_b": qp.lb[self._bounded],
            "ub_b": qp.ub[self._bounded],
            "tol": 1e-10 * (1.0 + float(np.abs(qp.g).max())),
            "n_stages": n_stages,
            "blocks": None,
        }
        if qp.stage_hessians is not None:
            hs, ht = qp.stage_hessians
            hb = np.zeros((n_stages + 1, STAGE_DIM, STAGE_DIM))
            hb[:-1] = hs
            hb[-1, :STATE_DIM, :STATE_DIM] = ht
            hb[-1, STATE_DIM:, STATE_DIM:] = np.eye(CONTROL_DIM)  # x_N has no controls
            prep["blocks"] = hb
            n_pad = STAGE_DIM * (n_stages + 1)
            prep["g_blocks"] = np.zeros(n_pad)
            prep["g_blocks"][: qp.layout.n_y] = qp.g[: qp.layout.n_y]
            prep["b_blocks"] = qp.b.reshape(n_stages + 1, STATE_DIM)
            n_y = qp.layout.n_y
            for name, bound in (("lb_blocks", qp.lb), ("ub_blocks", qp.ub)):
                padded = np.zeros(n_pad)
                padded[:n_y] = bound[:n_y]
                prep[name] = padded.reshape(n_stages + 1, STAGE_DIM)
            prep["work"] = self._block_work(n_stages + 1)
            prep["work"]["cache"][-1][:] = False  # new blocks: no stage factor carries over
        else:
            a, b = self._diag_ab
            # S_jj's upper entries are linear in the stage's inverse curvatures:
            # S_jj[a, b] = Σ_i D_i M_i[a] M_i[b] over the columns i of M = [A_j, B_j].
            m = np.concatenate([ad, bd], axis=2)  # (N, 6, 8)
            outer = m[:, a, :] * m[:, b, :]  # (N, pairs, 8), pairs = S_jj's stored entries
            prep["outer_t"] = outer.transpose(0, 2, 1).copy()  # (N, 8, pairs)
            prep["minus_ad_t"] = -ad.transpose(0, 2, 1)[:, self._off_ab[0], self._off_ab[1]]
            prep["diag_mask"] = a == b
        if self._slack.size:
            prep["floor"] = -qp.h  # d_py + d_s >= floor
            prep["s_lb"] = qp.lb[self._slack]  # d_s >= s_lb
            prep["p_s"] = qp.hessian_diag[self._slack]
            prep["g_s"] = qp.g[self._slack]
        return prep

    def _block_work(self, nb: int) -> dict:
        """The compiled correction's output arrays, kept until the next set-up."""
        work = self._work
        if work is None:
            na, nbd = self._slack.size, self._bounded.size
            work = {
                "step": np.zeros((nb, STAGE_DIM)),
                "lam": np.zeros((nb, STATE_DIM)),
                "resid": np.zeros((nb, STAGE_DIM)),
                "nu_b": np.zeros(nbd),
                "mu": np.zeros(na),
                "d_s": np.zeros(na),
                "nu_s": np.zeros(na),
                "new_b": np.zeros(nbd, dtype=np.int64),
                "new_a": np.zeros(na, dtype=np.int64),
                "single": np.zeros(3, dtype=np.int64),
                "cache": new_stage_cache(nb),
            }
            self._work = work
        return work

    def _solve_active_set(self, qp: QPData, prep: dict):
        """One equality-constrained solve for the current states, then their update.

        Returns (step, multipliers, changed) or None when the factorization fails.
        """
        h = qp.hessian_diag
        g = qp.g.copy()
        curvature = h.copy()
        step = np.zeros(qp.g.size)
        free = np.ones(qp.g.size, dtype=bool)

        bounded, bstate = self._bounded, self._bound_state
        lower, upper = bstate == AT_LOWER, bstate == AT_UPPER
        fixed_b = bounded[lower | upper]
        step[bounded] = np.where(lower, prep["lb_b"], np.where(upper, prep["ub_b"], 0.0))
        free[fixed_b] = False

        slack, py, astate = self._slack, self._alt_py, self._altitude_state
        if slack.size:
            floor, s_lb, p_s, g_s = prep["floor"], prep["s_lb"], prep["p_s"], prep["g_s"]
            free[slack] = False
            step[slack] = s_lb  # ABOVE and AT: s = 0
            below, at = astate == BELOW, astate == AT
            # BELOW: d_s = floor - d_py, so the slack's cost acts on py.
            curvature[py] += np.where(below, p_s, 0.0)
            g[py] += np.where(below, -p_s * floor - g_s, 0.0)
            py_at = py[at]
            step[py_at] = (floor - s_lb)[at]
            free[py_at] = False

        solved = self._diagonal_solve(qp, prep, h, curvature, g, step, free)
        if solved is None:
            return None
        step, lam, residual = solved
        box = np.zeros(qp.g.size)
        tol = prep["tol"]
        # Candidate corrections of the active set: (kind, index, new state, score);
        # a primal one (a bound or floor crossed, score = by how much) or a dual one
        # (a multiplier of the wrong sign, score = its size).
        primal, dual = [], []
        if bounded.size:
            d_b = step[bounded]
            nu = -residual[bounded]
            box[fixed_b] = nu[lower | upper]
            lb_b, ub_b = prep["lb_b"], prep["ub_b"]
            free_b = ~(lower | upper)
            crossed_lb = np.where(free_b, lb_b - d_b, -np.inf)
            crossed_ub = np.where(free_b, d_b - ub_b, -np.inf)
            wrong_sign = np.where(lower, nu, np.where(upper, -nu, -np.inf))
            eps = 1e-12 * (1.0 + np.abs(np.where(free_b, d_b, 0.0)))
            primal.append((0, crossed_lb, AT_LOWER, eps))
            primal.append((0, crossed_ub, AT_UPPER, eps))
            dual.append((0, wrong_sign, FREE, tol))
        mu = np.zeros(slack.size)
        if slack.size:
            above = astate == ABOVE
            d_py = step[py]
            d_s = np.where(below, floor - d_py, s_lb)
            step[slack] = d_s
            mu = np.where(above, 0.0, residual[py])
            nu_s = np.where(below, 0.0, mu - (h[slack] * d_s + qp.g[slack]))
            box[slack] = nu_s
            # ABOVE: py must stay above the floor; BELOW: the slack must stay >= 0;
            # AT: 0 <= μ (else the row is inactive), ν_s <= 0 (else the slack leaves 0).
            floor_crossed = np.where(above, floor - s_lb - d_py, -np.inf)
            deepest_of_runs(floor_crossed, PRIMAL_MARGIN)
            primal.append((1, floor_crossed, AT, PRIMAL_MARGIN))
            primal.append((1, np.where(below, s_lb - d_s, -np.inf), AT, PRIMAL_MARGIN))
            dual.append((1, np.where(at, -mu, -np.inf), ABOVE, tol))
            dual.append((1, np.where(at, nu_s, -np.inf), BELOW, tol))
        changed = self._correct(primal, dual)
        return step, Multipliers(lam, mu, box), changed

    def _diagonal_solve(self, qp, prep, h, curvature, g, step, free):
        """The equality-constrained solve with a diagonal Hessian ``curvature``.

        Returns (step, λ, the stationarity residual without Gᵀμ + ν) or None.
        """
        inv = np.zeros_like(curvature)
        np.divide(1.0, curvature, out=inv, where=free)  # fixed ones (incl. slacks) stay 0
        n = prep["n_stages"]
        stage_inv = inv[: STAGE_DIM * n].reshape(n, STAGE_DIM)  # (N, 8): D of (x_k, u_k)
        d_x = inv[self._state_index]  # (N+1, 6)
        # S = A D Aᵀ in 6 x 6 blocks: S_00 = D_x0, S_jj = [A B] D [A B]ᵀ + D_xj,
        # S_j,j+1 = -D_xj A_jᵀ
        upper_entries = np.empty((n + 1, prep["outer_t"].shape[2]))
        upper_entries[0] = 0.0
        np.matmul(stage_inv[:, None, :], prep["outer_t"], out=upper_entries[1:, None, :])
        upper_entries[:, prep["diag_mask"]] += d_x
        ab_flat = self._ab_flat
        ab_flat[self._diag_pos] = upper_entries.ravel()
        ab_flat[self._off_pos] = (prep["minus_ad_t"] * d_x[:-1, self._off_ab[0]]).ravel()
        # dpbtrf fills the band in place; the template keeps the structural zeros
        np.copyto(self._factor, self._ab)
        factor, info = dpbtrf(self._factor, lower=0, overwrite_ab=1)
        if info != 0:
            return None
        ad, bd = prep["ad"], prep["bd"]
        rhs = self._apply_a(step - inv * g, ad, bd)
        rhs -= qp.b
        lam, info = dpbtrs(factor, rhs, lower=0)
        if info != 0:
            return None
        at_lam = self._apply_a_transpose(lam, ad, bd, qp.g.size)
        step = np.where(free, -inv * (g + at_lam), step)

        # Multipliers in the QP's own terms: P d + g + Aᵀλ + Gᵀμ + ν = 0.
        residual = h * step + qp.g + at_lam
        return step, lam, residual

    def _correct(self, primal: list, dual: list) -> bool:
        """Apply the corrections (every one, or one at a time once the states cycle).

        Each entry is (0 for a bound / 1 for an altitude pair, scores per
        constraint, the state it moves to, the score it must exceed).
        """
        states = (self._bound_state, self._altitude_state)
        if not self._single_change:
            new = [states[0].copy(), states[1].copy()]
            # a floor pin whose multiplier has the wrong sign distorts the whole step:
            # release those alone first (block_pdas does the same)
            release = [e for e in dual if e[0] == 1 and np.any(e[1] > e[3])]
            for kind, score, target, threshold in release or primal + dual:
                new[kind][score > threshold] = target
            if np.array_equal(new[0], states[0]) and np.array_equal(new[1], states[1]):
                return False
            key = new[0].tobytes() + new[1].tobytes()
            if key not in self._visited:
                self._visited.add(key)
                self._bound_state, self._altitude_state = new
                return True
            # Back to an active set seen in this solve: the all-at-once updates cycle.
            self._single_change = True
        # One change: the worst crossed bound first, else the worst multiplier sign.
        for group in (primal, dual):
            best = None
            for kind, score, target, threshold in group:
                if score.size == 0:
                    continue
                k = int(np.argmax(score))
                excess = score[k] - (threshold[k] if np.ndim(threshold) else threshold)
                if excess > 0.0 and (best is None or score[k] > best[0]):
                    best = (score[k], kind, k, target)
            if best is not None:
                _, kind, k, target = best
                states[kind][k] = target
                return True
        return False
