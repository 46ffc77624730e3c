"""SQP with the filter line search of design §2 (the report's Algorithm 1, fixed).

Fixes over the report's algorithm: the step length restarts at 1 every
iteration; the filter keeps the best cost and the best violation *seen so
far* and accepts a trial point that improves either; the stop needs both a
small violation and a small KKT stationarity (or a small scaled step), not
feasibility alone.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from quad2d_mpc.newton import LOW_CONVEXIFY_SHIFT
from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.qp import QPBackend, QPResult, QpsolversBackend
from quad2d_mpc.qp_data import Multipliers, QPData
from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.settings import check_settings, setting


class SQPStatus(StrEnum):
    """How an SQP run ended."""

    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    LINE_SEARCH_FAILED = "line_search_failed"
    QP_FAILED = "qp_failed"
    BUDGET_EXHAUSTED = "budget_exhausted"  # stopped by the caller's time budget


class Hessian(StrEnum):
    """The QP's Hessian (:attr:`SQPSettings.hessian`)."""

    GAUSS_NEWTON = "gauss-newton"  # the cost's P (design §2)
    THETA_CURVATURE = "theta-curvature"  # P plus the dynamics' curvature on the θ diagonal
    EXACT = "exact"  # the Lagrangian's, its reduced Hessian made positive definite


class Indefinite(StrEnum):
    """What an exact-Hessian iteration does where the reduced Hessian on the free
    thrusts is not positive definite (:attr:`SQPSettings.indefinite`)."""

    GAUSS_NEWTON = "gauss-newton"  # that iteration's Gauss-Newton QP
    LIFT = "lift"  # the low pivots lifted: their steps shrink by |l| / lift
    SHIFT = "shift"  # Ipopt's inertia correction: + δ I (Wächter & Biegler 2006, §3.1)


@dataclass(frozen=True)
class SQPSettings:
    """Iteration, Hessian and line-search settings of :func:`solve_sqp`.

    The defaults are the MPC's per-tick method (exact Hessian, inertia
    correction, second-order correction); :class:`~quad2d_mpc.mpc.MPCConfig`
    and the planner change only the iteration cap, the step tolerance and
    the first Gauss-Newton steps.  Each field's ``description`` says what it
    does; design §2 gives the method.

    Attributes:
        max_iterations: SQP iteration cap (>= 1).
        tolerance: bound on the total violation V and on the stationarity.
        step_tolerance: the scaled step ``||d||_inf / (1 + ||z||_inf)`` that
            also counts as stationary once V < tolerance.
        rho: step reduction factor of the line search, in (0, 1).
        alpha_min: smallest step tried before the line search gives up.
        time_budget: wall-clock seconds within which the SQP returns its
            current iterate (``None``: no limit): no iteration starts once the
            time spent plus the last iteration's would pass it (the first
            always runs), and the QP gets what is left.
        hessian: the QP's Hessian (:class:`Hessian`); ``exact`` falls back to
            a Gauss-Newton QP for an iteration where it fails.  The stopping
            rule is the same, so all end at the same KKT points.
        regularization: the floor of the exact Hessian's reduced-Hessian
            pivots (a pivot's eigenvalue l below it becomes max(floor, |l|)).
        indefinite: an exact-Hessian iteration whose reduced Hessian is not
            positive definite (:class:`Indefinite`).
        gauss_newton_start: the first this many iterations take the
            Gauss-Newton QP whatever ``hessian`` says (the same filter goes on).
        low_margin: exact: where the convexification's margin w diag(Q) alone
            makes the reduced Hessian's test fail, test again with the margin
            LOW_CONVEXIFY_SHIFT before lifting or shifting.
        second_order_correction: where the full step's point is rejected and
            its violation is no lower than the current point's, first try the
            full step corrected for the dynamics' curvature (one more QP, the
            same matrices) before backtracking (Wächter & Biegler 2006, §2.4).
    """

    max_iterations: int = setting(
        100, description="SQP iterations per solve (a safety bound)", param="max_sqp_iterations",
        low=1, high=10_000,
    )  # fmt: skip
    tolerance: float = setting(
        1e-4, description="violation and KKT stationarity tolerance", param="sqp_tolerance",
        low=0.0, high=1.0, positive=True,
    )  # fmt: skip
    step_tolerance: float = setting(
        1e-6, description="scaled step ||d|| / (1 + ||z||) that counts as stationary",
        param="sqp_step_tolerance", low=0.0, high=1.0, positive=True,
    )  # fmt: skip
    rho: float = setting(
        0.5, description="step reduction factor of the line search, in (0, 1)",
        param="line_search_rho", low=0.0, high=0.999, positive=True,
    )  # fmt: skip
    alpha_min: float = setting(
        1e-6, description="smallest step length tried, in (0, 1)",
        param="line_search_alpha_min", low=0.0, high=0.5, positive=True,
    )  # fmt: skip
    time_budget: float | None = setting(
        None, description="wall-clock budget of one solve, s (None: none)",
        low=0.0, positive=True, optional=True,
    )  # fmt: skip
    hessian: Hessian = setting(
        Hessian.EXACT, description="QP Hessian: exact (Newton steps, reduced Hessian made "
        "positive definite), gauss-newton (the cost's, design §2) or theta-curvature",
        choices=Hessian,
    )  # fmt: skip
    regularization: float = setting(
        1e-3, description="exact Hessian: floor of the reduced-Hessian pivots",
        param="hessian_regularization", low=0.0, high=1e6, positive=True,
    )  # fmt: skip
    indefinite: Indefinite = setting(
        Indefinite.SHIFT, description="exact Hessian, reduced Hessian not positive definite: "
        "shift (Ipopt's inertia correction), gauss-newton (that iteration's Gauss-Newton QP) "
        "or lift", choices=Indefinite,
    )  # fmt: skip
    gauss_newton_start: int = setting(
        0, description="the first this many SQP iterations take the Gauss-Newton QP",
        low=0, high=10_000,
    )  # fmt: skip
    low_margin: bool = setting(
        True, description="exact Hessian: retest a failed convexification with the low margin "
        "before shifting",
    )  # fmt: skip
    second_order_correction: bool = setting(
        True, description="where the filter rejects a full step, try it corrected for the "
        "dynamics' curvature (one more QP) before backtracking",
    )  # fmt: skip

    def __post_init__(self) -> None:
        check_settings(self)


class Filter:
    """The set of (cost, violation) pairs accepted so far.

    A trial point is acceptable when, against every stored pair, it has a
    lower cost or a lower violation, i.e. no point seen so far is at least as
    good in both.  (Keeping only the componentwise minimum of all pairs, a
    stricter reading, rejects almost every Gauss-Newton step once an early
    infeasible iterate has a low cost: the SQP then crawls with tiny steps.)
    """

    def __init__(self) -> None:
        self._costs: list[float] = []
        self._violations: list[float] = []

    def acceptable(self, cost: float, violation: float) -> bool:
        if not (math.isfinite(cost) and math.isfinite(violation)):
            return False
        return all(cost < c or violation < v for c, v in zip(self._costs, self._violations))

    def add(self, cost: float, violation: float) -> None:
        """Store an accepted pair, dropping the pairs it dominates."""
        keep = [(c, v) for c, v in zip(self._costs, self._violations) if c < cost or v < violation]
        keep.append((cost, violation))
        self._costs = [c for c, _ in keep]
        self._violations = [v for _, v in keep]

    def __len__(self) -> int:
        return len(self._costs)

    def pairs(self) -> list[tuple[float, float]]:
        """The stored (cost, violation) pairs."""
        return list(zip(self._costs, self._violations))


@dataclass
class IterationRecord:
    """One SQP iteration: step length taken, the new point's figures, QP timing."""

    alpha: float
    cost: float
    violation: float
    stationarity: float
    step_norm: float
    qp_time: float
    qp_iterations: int
    assembly_time: float
    line_search_time: float
    hessian: str = ""  # the Hessian this iteration's QP had (exact falls back to gauss-newton)
    lifted_stages: int = 0  # exact: stages whose reduced-Hessian pivot was lifted
    hessian_shift: float = 0.0  # exact, indefinite "shift": the δ of the δ I added
    second_order_correction: bool = False  # the step taken was the corrected full step


@dataclass
class SQPResume:
    """What a run leaves to continue it on the same problem: the filter's (cost,
    violation) pairs, the last δ of the inertia correction, the last step (n_z,)."""

    filter_pairs: list[tuple[float, float]]
    hessian_shift: float
    warm_step: np.ndarray | None


@dataclass
class SQPResult:
    """What :func:`solve_sqp` returns; ``z`` is always a complete, finite iterate."""

    status: SQPStatus
    z: np.ndarray
    x: np.ndarray  # (N+1, 6)
    u: np.ndarray  # (N, 2)
    cost: float
    violation: float
    stationarity: float
    iterations: int
    multipliers: Multipliers
    wall_time: float
    qp_status: str
    history: list[IterationRecord] = field(default_factory=list)
    resume: SQPResume | None = None  # to continue this run (solve_sqp's ``resume``)

    @property
    def converged(self) -> bool:
        return self.status is SQPStatus.CONVERGED

    def history_arrays(self) -> dict[str, np.ndarray]:
        """The per-iteration history as arrays keyed by field name."""
        names = [n for n in IterationRecord.__dataclass_fields__ if n != "hessian"]
        out = {n: np.array([getattr(r, n) for r in self.history], dtype=float) for n in names}
        out["hessian"] = np.array([r.hessian for r in self.history], dtype=object)
        return out


class _Clock:
    """The wall-clock budget of one run (``seconds`` None: no limit)."""

    def __init__(self, seconds: float | None):
        self.seconds, self.start = seconds, time.perf_counter()

    def left(self) -> float | None:
        """Seconds left (None: no limit)."""
        return None if self.seconds is None else self.seconds - (time.perf_counter() - self.start)

    def spent(self) -> bool:
        return self.seconds is not None and time.perf_counter() - self.start >= self.seconds


@dataclass
class _Step:
    """One iteration's QP step: the QP, the Hessian it had, the solver's result."""

    qp: QPData
    hessian: Hessian
    result: QPResult


@dataclass
class _Trial:
    """What the line search accepted (``accepted`` False: nothing, the run ends)."""

    accepted: bool
    point: np.ndarray | None = None
    cost: float = math.nan
    violation: float = math.nan
    alpha: float = 0.0
    corrected: bool = False  # the point is the corrected full step's (design §2)
    correction: QPResult | None = None  # the correction QP's result, if one was solved


def solve_sqp(
    problem: TrajectoryProblem,
    z0: np.ndarray,
    settings: SQPSettings | None = None,
    backend: QPBackend | None = None,
    multipliers: Multipliers | None = None,
    resume: SQPResume | None = None,
) -> SQPResult:
    """Run the SQP from ``z0`` on ``problem`` (its reference and x_init already set).

    Each iteration: the QP at the current point with the chosen Hessian
    (:func:`_step_qp`), its solve (:func:`_solve_step`), the stopping test on
    the step, the filter line search with the second-order correction
    (:func:`_filter_line_search`), the stopping test at the new point.

    Args:
        problem: the NLP.
        z0: initial guess, shape (problem.n_z,).
        settings: iteration settings.
        backend: QP solver; qpsolvers + OSQP when omitted.
        multipliers: initial multiplier estimate (warm start), zeros if omitted.
        resume: continue an earlier run on the same problem (its ``result.resume``,
            with its ``z`` and multipliers): its filter, δ and last step carry on.

    A failed QP or line search ends the run with that status and the last
    accepted iterate; no exception escapes for a numerical failure.
    """
    settings = settings or SQPSettings()
    backend = backend or QpsolversBackend()
    clock = _Clock(settings.time_budget)
    z = np.array(z0, dtype=float)
    if z.shape != (problem.n_z,) or not np.all(np.isfinite(z)):
        raise InvalidParameterError("z0", f"must be {problem.n_z} finite numbers")
    lam = multipliers if multipliers is not None else problem.zero_multipliers()
    cost, violation, stationarity = problem.cost(z), problem.violation(z), math.inf
    filt = Filter()
    history: list[IterationRecord] = []
    status, qp_status = SQPStatus.MAX_ITERATIONS, "not run"
    warm_step, shift = None, 0.0  # the last step; the last δ of the inertia correction
    if resume is not None:
        for pair in resume.filter_pairs:
            filt.add(*pair)
        shift, warm_step = resume.hessian_shift, resume.warm_step
    warm_duals = lam if warm_step is None else None
    last_iteration = 0.0  # s, the budget's estimate of the next iteration

    for _ in range(settings.max_iterations):
        t0 = time.perf_counter()
        time_limit = clock.left()
        if time_limit is not None and (time_limit <= 0.0 or time_limit < last_iteration):
            status = SQPStatus.BUDGET_EXHAUSTED
            break
        qp, hessian, shift = _step_qp(problem, z, lam, settings, len(history), shift)
        t1 = time.perf_counter()
        step = _solve_step(problem, backend, qp, hessian, z, warm_step, warm_duals, clock)
        qp_status, res = step.result.status, step.result
        if not res.found:
            status = SQPStatus.BUDGET_EXHAUSTED if clock.spent() else SQPStatus.QP_FAILED
            break
        warm_step = res.step
        step_norm = float(np.max(np.abs(res.step))) / (1.0 + float(np.max(np.abs(z))))
        if violation < settings.tolerance and _stationary_step(problem, step, step_norm, settings):
            # no step from z: z is a KKT point and the QP's multipliers are its multipliers
            lam = res.multipliers
            stationarity = problem.stationarity(z, lam)
            status = SQPStatus.CONVERGED
            break
        t2 = time.perf_counter()
        trial = _filter_line_search(problem, backend, filt, z, step, violation, settings, clock)
        t3 = time.perf_counter()
        if not trial.accepted:
            status = SQPStatus.LINE_SEARCH_FAILED
            break
        correction = trial.correction
        soc_time = correction.solve_time if correction is not None else 0.0
        if trial.corrected:
            correction.iterations += res.iterations
            res = correction
            warm_step = correction.step
        filt.add(trial.cost, trial.violation)
        z, cost, violation = trial.point, trial.cost, trial.violation
        lam = lam.blend(res.multipliers, trial.alpha)
        stationarity = problem.stationarity(z, lam)
        # successive steps are alike: the last one is the next QP's primal warm start;
        # after a correction QP that failed (its backend may keep no active set) the
        # multipliers are the dual one
        warm_duals = lam if correction is not None and not correction.found else None
        last_iteration = time.perf_counter() - t0
        history.append(IterationRecord(
            alpha=trial.alpha, cost=cost, violation=violation, stationarity=stationarity,
            step_norm=step_norm, qp_time=step.result.solve_time + soc_time,
            qp_iterations=res.iterations, assembly_time=t1 - t0,
            line_search_time=t3 - t2 - soc_time, hessian=step.hessian.value,
            lifted_stages=step.qp.lifted_stages, hessian_shift=step.qp.hessian_shift,
            second_order_correction=trial.corrected,
        ))  # fmt: skip
        if violation < settings.tolerance and stationarity < settings.tolerance:
            status = SQPStatus.CONVERGED
            break

    x, u = problem.split(z)
    return SQPResult(
        status=status, z=z, x=x, u=u, cost=cost, violation=violation,
        stationarity=stationarity, iterations=len(history), multipliers=lam,
        wall_time=time.perf_counter() - clock.start, qp_status=qp_status, history=history,
        resume=SQPResume(filt.pairs(), shift, warm_step),
    )  # fmt: skip


def _step_qp(
    problem: TrajectoryProblem,
    z: np.ndarray,
    lam: Multipliers,
    settings: SQPSettings,
    iteration: int,
    hessian_shift: float,
) -> tuple[QPData, Hessian, float]:
    """This iteration's QP, the Hessian it has, and the δ of the inertia correction
    to remember (the next shift starts from it).

    The first ``gauss_newton_start`` iterations take the Gauss-Newton QP; an exact
    Hessian whose reduced Hessian is indefinite on the free thrusts is shifted
    (``indefinite`` shift), lifted (lift) or replaced by the Gauss-Newton QP
    for this iteration only (gauss-newton, and where the exact QP cannot be built).
    """
    hessian = Hessian.GAUSS_NEWTON if iteration < settings.gauss_newton_start else settings.hessian
    if hessian is Hessian.EXACT:
        qp = problem.exact_qp(
            z, lam, settings.regularization,
            shift_from=hessian_shift if settings.indefinite is Indefinite.SHIFT else None,
            low_shift=LOW_CONVEXIFY_SHIFT if settings.low_margin else None,
        )  # fmt: skip
        if qp is not None and qp.hessian_shift > 0.0:
            hessian_shift = qp.hessian_shift
        if qp is not None and (not qp.lifted_stages or settings.indefinite is Indefinite.LIFT):
            return qp, hessian, hessian_shift
        hessian = Hessian.GAUSS_NEWTON
    curvature = lam if hessian is Hessian.THETA_CURVATURE else None
    return problem.qp(z, curvature), hessian, hessian_shift


def _solve_step(problem, backend, qp, hessian, z, warm_step, warm_duals, clock) -> _Step:
    """Solve the step's QP in the time left; where an exact-Hessian QP fails, the
    Gauss-Newton QP of this iteration (the defined fallback).  The multipliers are
    mapped back to the original constraints."""
    res = backend.solve(qp, warm_step, warm_duals, clock.left())
    if not res.found and hessian is Hessian.EXACT:
        hessian, qp = Hessian.GAUSS_NEWTON, problem.qp(z)
        left = clock.left()
        res = backend.solve(qp, warm_step, warm_duals, None if left is None else max(left, 1e-6))
    if res.found:
        res.multipliers = qp.original_multipliers(res.step, res.multipliers)
    return _Step(qp, hessian, res)


def _stationary_step(problem, step: _Step, step_norm: float, settings: SQPSettings) -> bool:
    """The scaled step is below the step tolerance, and no thrust pinned at its bound
    (exact Hessian) moves: a pinned thrust's step is shrunk by its pin, so it says
    nothing about stationarity."""
    if step_norm >= settings.step_tolerance:
        return False
    pinned = step.qp.pinned
    thrust_step = step.result.step[problem.control_index]
    return pinned is None or not np.any(np.abs(thrust_step[pinned]) > settings.step_tolerance)


def _filter_line_search(
    problem, backend, filt, z, step: _Step, violation, settings, clock
) -> _Trial:
    """Backtrack from the full step (α = 1, ρ α, ...) until the filter accepts the
    point (design §2); where it rejects the full step's point and that point's
    violation is no lower than the current one's, first try the corrected full step
    (one more QP, :func:`_second_order_correction`)."""
    direction = step.result.step
    alpha, correction = 1.0, None
    while alpha >= settings.alpha_min:
        trial = z + alpha * direction
        trial_cost, trial_violation = problem.cost(trial), problem.violation(trial)
        if filt.acceptable(trial_cost, trial_violation):
            return _Trial(True, trial, trial_cost, trial_violation, alpha, False, correction)
        if alpha == 1.0 and settings.second_order_correction and trial_violation >= violation:
            corrected, correction = _second_order_correction(
                problem, backend, step.qp, trial, direction, filt, clock.left()
            )
            if corrected is not None:
                return _Trial(True, *corrected, 1.0, True, correction)
        alpha *= settings.rho
    return _Trial(False, correction=correction)


def _second_order_correction(problem, backend, qp, trial, step, filt, time_limit):
    """The corrected full step's point where the full step's point was rejected.

    Solves :meth:`TrajectoryProblem.correction_qp` (the same QP, the dynamics'
    residual at the rejected point taken off its right side; warm-started at
    the step, so the active set usually needs one correction).  Returns
    ((point, cost, violation) or None when the QP fails or the filter rejects
    the point: the line search then backtracks on the step, its QP result or
    None when no time was left).
    """
    if time_limit is not None and time_limit <= 0.0:
        return None, None
    soc_qp = problem.correction_qp(qp, trial)
    res = backend.solve(soc_qp, step, None, time_limit)
    if not res.found:
        return None, res
    res.multipliers = soc_qp.original_multipliers(res.step, res.multipliers)
    corrected = qp.point + res.step
    cost, violation = problem.cost(corrected), problem.violation(corrected)
    if not filt.acceptable(cost, violation):
        return None, res
    return (corrected, cost, violation), res
