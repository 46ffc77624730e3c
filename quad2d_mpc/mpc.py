"""Receding-horizon MPC on the SQP (the report's Part 2, design §4).

Pure numpy: no middleware.  One :meth:`MPCController.step` per tick takes the
measured state and the step index of the reference and returns a command that
is always finite and within the thrust bounds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from quad2d_mpc.compiled import warm_up
from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.ocp_config import PLAIN_ALTITUDE, AltitudeConstraint, AltitudeMode, CostWeights
from quad2d_mpc.qp import make_backend, solver_choices
from quad2d_mpc.reference import (
    FileReference,
    LoopReference,
    Reference,
    ReferenceFn,
    ReferenceMode,
    as_reference,
)
from quad2d_mpc.sqp import SQPResult, SQPSettings, SQPStatus, solve_sqp
from quad2d_sim.errors import InvalidInputError
from quad2d_sim.model import (
    CONTROL_DIM,
    OMEGA,
    STATE_DIM,
    THETA,
    VX,
    VY,
    QuadrotorParams,
    euler_step,
)
from quad2d_sim.settings import check_settings, setting


class MPCMode(StrEnum):
    """What one tick solves (:attr:`MPCConfig.mode`)."""

    SQP = "sqp"  # the report's method: iterate to the tolerance or the budget
    RTI = "rti"  # the real-time iteration: one QP around the shifted previous solution


class RecoveryStart(StrEnum):
    """The second start of a tick a push moved far from the shifted plan."""

    OFF = "off"
    HOVER = "hover"  # every state the measured one, hover thrust
    RIGHTING = "righting"  # a rollout of a level-and-stop-the-fall feedback (righting_rollout)


# solver "auto": the active set in both modes (its warm-started corrections carry
# the QPs over within and between ticks; docs/benchmarks.md compares the backends).
AUTO_SOLVER = {MPCMode.SQP: "active-set", MPCMode.RTI: "active-set"}

# The righting rollout's feedback: attitude to the nearest upright angle
# (1/s², 1/s) and vertical speed to zero (1/s).
RIGHTING_GAINS = (40.0, 10.0, 4.0)

# A prepared tick answers a measured state this close to the predicted one (max abs
# difference over the six entries): θ comes through a quaternion, ~1e-16 off.
PREPARED_STATE_TOLERANCE = 1e-9


def _mpc_sqp_settings() -> SQPSettings:
    # The iteration cap is a safety bound, not a truncation: every tick is solved
    # to design §2's stopping rule, as an NMPC solved by Ipopt is.
    return SQPSettings(max_iterations=500, step_tolerance=1e-4)


@dataclass(frozen=True)
class MPCConfig:
    """MPC settings; every field (nested ones included) is an ``mpc`` node parameter.

    Attributes:
        horizon: H, steps predicted (H controls, H+1 states).
        weights: Q, R and the terminal weight (default Q; the report had none).
        altitude: ``py >= py_min``, soft by default (exact L1 + quadratic
            penalty): after a downward push near the ground the hard version
            has no solution at the first predicted steps (design §4).
        reference_mode: :class:`~quad2d_mpc.reference.ReferenceMode` after the first loop.
        sqp: SQP settings per tick; ``time_budget`` is the wall-clock budget
            (None in lockstep; the node sets it from its tick budget).
        solver: ``auto`` (:data:`AUTO_SOLVER` of the mode), ``active-set``,
            ``piqp-persistent``, ``osqp-persistent`` or a qpsolvers solver name
            (:func:`quad2d_mpc.qp.solver_choices`).
        mode: :class:`MPCMode`.
        recovery_start: :class:`RecoveryStart`: on a tick whose measured state
            is far from the shifted plan's (a push), run the SQP a second time
            from this guess and keep the better result (:func:`better_result`).
        recovery_threshold: "far": the largest difference in vx, vy (m/s) or
            omega (rad/s) between the measured state and the shifted plan's
            first state, > 0.
    """

    horizon: int = setting(
        50, description="prediction horizon H, steps (structural)", low=2, high=500,
        read_only=True,
    )  # fmt: skip
    weights: CostWeights = field(default_factory=CostWeights)
    altitude: AltitudeConstraint = field(
        default_factory=lambda: AltitudeConstraint(mode=AltitudeMode.SOFT)
    )
    reference_mode: ReferenceMode = setting(
        ReferenceMode.REPEAT, description="the loop reference after the first loop: repeat or "
        "hold", choices=ReferenceMode,
    )  # fmt: skip
    sqp: SQPSettings = field(default_factory=_mpc_sqp_settings)
    solver: str = setting(
        "auto", description="QP solver: auto (active-set, both modes), a persistent workspace "
        "(active-set, piqp-persistent, osqp-persistent) or a qpsolvers solver name",
        choices=("auto", *solver_choices()),
    )  # fmt: skip
    mode: MPCMode = setting(
        MPCMode.SQP, description="sqp (iterate to tolerance or budget) or rti (one QP per tick)",
        choices=MPCMode, read_only=True,
    )  # fmt: skip
    recovery_start: RecoveryStart = setting(
        RecoveryStart.OFF, description="after a push (the state far from the shifted plan) also "
        "run the SQP from this guess and keep the better result: off, hover or righting",
        choices=RecoveryStart,
    )  # fmt: skip
    recovery_threshold: float = setting(
        0.5, description="a push: the largest gap in vx, vy (m/s) or omega (rad/s) between the "
        "measured state and the shifted plan's", low=0.0, high=100.0, positive=True,
    )  # fmt: skip

    def __post_init__(self) -> None:
        check_settings(self)

    @classmethod
    def plain(cls, mode: MPCMode | str = MPCMode.SQP) -> MPCConfig:
        """The report's soft altitude penalty (w1 = 300, w2 = 30: PLAIN_ALTITUDE) with
        every other setting the default: the formulation the benchmarks and the
        independent NMPC cross-checks compare against."""
        return cls(altitude=PLAIN_ALTITUDE, mode=mode, recovery_start=RecoveryStart.OFF)

    @property
    def qp_solver(self) -> str:
        """The QP solver used: ``solver``, with ``auto`` resolved for the mode."""
        return AUTO_SOLVER[self.mode] if self.solver == "auto" else self.solver


@dataclass
class MPCOutput:
    """One tick's answer.

    Attributes:
        command: thrusts [u1, u2] in N, finite and within bounds.
        plan: predicted states (H+1, 6) behind the command.
        reference: the reference window (H+1, 6).
        result: the SQP result (None when the solve raised before starting).
        fallback: True when the command comes from the previous plan (or hover).
        reason: why a fallback was used, or "".
        solve_time: wall time of the tick, s.
        clamped: True when the command had to be clamped into bounds.
        recovery_start: True when the SQP also ran from the recovery guess.
        recovery_won: True when that second start's result was kept.
        prepared: True when the answer was solved ahead (:meth:`MPCController.prepare`)
            at the state the model predicted and the measured state matched it:
            ``result`` is that solve's, ``solve_time`` only this call's.
        prepare_time: wall time of the solve ahead this tick started from, s
            (0 when there was none); ``prepare_iterations`` its SQP iterations.
    """

    command: np.ndarray
    plan: np.ndarray
    reference: np.ndarray
    result: SQPResult | None
    fallback: bool
    reason: str
    solve_time: float
    clamped: bool
    recovery_start: bool = False
    recovery_won: bool = False
    prepared: bool = False
    prepare_time: float = 0.0
    prepare_iterations: int = 0


@dataclass
class PreparedTick:
    """A tick solved ahead: step, the predicted state (6,), the SQP result, s spent."""

    step: int
    state: np.ndarray
    result: SQPResult
    solve_time: float
    warm_start: bool = True  # False: it only answers a matching state (the step-0 solve)

    def matches(self, x: np.ndarray) -> bool:
        """The measured state ``x`` is the predicted one (PREPARED_STATE_TOLERANCE)."""
        return bool(np.max(np.abs(x - self.state)) <= PREPARED_STATE_TOLERANCE)


class MPCController:
    """SQP-based MPC with a warm start shifted from the previous tick."""

    def __init__(
        self,
        params: QuadrotorParams,
        config: MPCConfig | None = None,
        reference: Reference | ReferenceFn | None = None,
        backend=None,
    ):
        """``reference``: what to track (default the loop, :class:`LoopReference` of the
        config's ``reference_mode``; a plain function gives states only);
        ``backend``: the QP backend (default: ``make_backend`` of the config's solver)."""
        self.params = params
        self.config = config or MPCConfig()
        self.problem = TrajectoryProblem(
            params, self.config.horizon, self.config.weights, self.config.altitude
        )
        self.reference: Reference = as_reference(
            reference or LoopReference(self.config.reference_mode)
        )
        self.backend = backend or make_backend(self.config.qp_solver)
        warm_up()  # compile (or load) the numba kernels before the first tick
        self.prime_solvers()

    @property
    def backend(self):
        """The QP backend; replacing it drops a solve ahead made with the old one."""
        return self._backend

    @backend.setter
    def backend(self, backend) -> None:
        self._backend = backend
        self._prepared = None

    def prime_solvers(self) -> None:
        """Pay the first-call costs before the first tick.

        Sets up the QP backend's workspaces for both QP patterns the SQP uses
        (the exact Hessian's block one and Gauss-Newton's diagonal one: a
        PIQP workspace's first solve costs several ms) and solves step 0 at
        rest at the reference's start, kept as a solve ahead (:meth:`prepare`):
        a first state there is answered with it; any other starts cold, as
        without it (a plan from elsewhere is no start for it).  Call it again
        after replacing ``backend``; :meth:`reset` forgets the step-0 solve.
        """
        p = self.problem
        x = self.reference(0, 1)[0].copy()
        x[[VX, VY, OMEGA]] = 0.0
        self._pose(x, 0)
        z = p.initial_guess("hover")
        self.reset()
        for qp in (p.qp(z), p.exact_qp(z, p.zero_multipliers())):
            if qp is not None:
                self.backend.prime(qp)
        out = self.step(x, 0)
        self.backend.reset_counts()  # the priming tick is not one of the run's
        # the backend keeps the active set this solve ended with, as after a tick 0
        self._forget_warm_start()
        if not out.fallback:
            self._prepared = PreparedTick(0, x, out.result, out.solve_time, warm_start=False)

    def set_reference(self, reference: Reference | ReferenceFn) -> None:
        """Track ``reference`` from the next tick on; the warm start stays (the plan is
        the best start there is), a solve ahead made for the old reference is dropped.
        Before the first tick, :meth:`prime_solvers` solves step 0 of the new reference
        ahead again; a caller off the tick's path calls it (it is a whole SQP solve)."""
        self.reference = as_reference(reference)
        self._prepared = None

    def reset(self) -> None:
        """Forget the warm start and any solve ahead (cold start on the next tick)."""
        self._forget_warm_start()
        self.backend.reset()

    def _forget_warm_start(self) -> None:
        self._last_z: np.ndarray | None = None
        self._last_multipliers = None
        self._last_step: int | None = None
        self._last_state: np.ndarray | None = None
        self._last_command: np.ndarray | None = None
        self._prepared: PreparedTick | None = None

    def _steps_since_last(self, step: int) -> int | None:
        """Steps from the last solved tick to ``step`` when its plan still covers it.

        In realtime the MPC answers only the newest state, so a tick may come
        several steps after the last one: its plan, shifted that far, is still
        the best start.
        """
        if self._last_z is None or self._last_step is None:
            return None
        gap = step - self._last_step
        return gap if 0 <= gap <= self.problem.horizon else None

    def _warm_start(self, x: np.ndarray, step: int) -> np.ndarray:
        p = self.problem
        gap = self._steps_since_last(step)
        self._predicted_state = None
        if gap is not None:
            z0 = p.shift(self._last_z, gap)
            self._predicted_state = z0[p.state_index[0]].copy()
        else:
            xs = np.repeat(x[None, :], p.horizon + 1, axis=0)
            us = np.full((p.horizon, CONTROL_DIM), self.params.hover_thrust)
            z0 = p.pack(xs, us)
            self.backend.reset()  # an active set from another plan says nothing here
        z0[p.state_index[0]] = x  # the measured state satisfies c0 exactly
        return z0

    def _warm_multipliers(self, step: int):
        gap = self._steps_since_last(step)
        if gap is None or gap == 0 or self._last_multipliers is None:
            return None
        return self.problem.shift_multipliers(self._last_multipliers, gap)

    def _fallback(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Previous plan shifted by the steps elapsed, or hover if there is none."""
        p = self.problem
        if self._last_z is not None and self._last_step is not None and step >= self._last_step:
            xs, us = p.split(p.shift(self._last_z, min(step - self._last_step, p.horizon)))
            return us[0].copy(), xs
        hover = np.full(CONTROL_DIM, self.params.hover_thrust)
        return hover, np.zeros((p.horizon + 1, STATE_DIM))

    def _pose(self, x: np.ndarray, step: int) -> np.ndarray:
        """Set the problem's reference window for ``step`` and its initial state ``x`` (6,);
        returns the window (H+1, 6)."""
        horizon = self.problem.horizon
        reference = self.reference.states(step, horizon + 1)
        self.problem.set_reference(reference, self.reference.controls(step, horizon))
        self.problem.set_initial_state(x)
        return reference

    def _usable(self, result: SQPResult) -> bool:
        """The SQP's iterate can be answered with: finite, and not a failure before any
        accepted step (a budget that ran out first still leaves the warm start, the best
        iterate there is: its first control is the shifted plan's)."""
        out_of_time = result.status is SQPStatus.BUDGET_EXHAUSTED and self._last_z is not None
        started = result.iterations > 0 or result.converged or out_of_time
        return started and bool(np.all(np.isfinite(result.z)))

    def step(self, x: np.ndarray, step: int, settings: SQPSettings | None = None) -> MPCOutput:
        """Solve the horizon problem at measured state ``x`` (6,) for reference step ``step``.

        After :meth:`prepare`, a state within PREPARED_STATE_TOLERANCE of the one it
        predicted for this step is answered with the solve ahead's converged result
        (no SQP here); any other state's SQP starts from that result.

        Raises:
            InvalidInputError: ``x`` is not 6 finite numbers or ``step`` < 0;
                the controller's state is unchanged.
        """
        start = time.perf_counter()
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (STATE_DIM,) or not np.all(np.isfinite(x)):
            raise InvalidInputError(f"state must be 6 finite numbers, got {x!r}")
        if step < 0:
            raise InvalidInputError(f"step must be >= 0, got {step}")
        p = self.problem
        reference = self._pose(x, step)
        settings = settings or self.config.sqp
        if self.config.mode is MPCMode.RTI:
            # one QP per tick: no correction QP (its fresh filter takes the full step anyway)
            settings = replace(settings, max_iterations=1, second_order_correction=False)
        prepared, self._prepared = self._prepared, None
        if prepared is not None and prepared.step != step:
            prepared = None
        answered_ahead = prepared is not None and prepared.matches(x) and prepared.result.converged
        if prepared is not None and not answered_ahead and not prepared.warm_start:
            prepared = None
        recovery_start = recovery_won = False
        if answered_ahead:
            result = prepared.result
        else:
            resume = None
            if prepared is not None:
                # the solve ahead ended at the predicted state: the best start there is;
                # at that very state (it ran out of time) its run goes on
                z0 = prepared.result.z.copy()
                z0[p.state_index[0]] = x
                multipliers = prepared.result.multipliers
                self._predicted_state = prepared.state
                resume = prepared.result.resume if prepared.matches(x) else None
            else:
                z0 = self._warm_start(x, step)
                multipliers = self._warm_multipliers(step)
            result = solve_sqp(p, z0, settings, self.backend, multipliers, resume)
        if not answered_ahead and self._wants_recovery_start(x):
            remaining = None
            if settings.time_budget is not None:
                remaining = settings.time_budget - (time.perf_counter() - start)
            if remaining is None or remaining > 0.0:
                recovery_start = True
                # an active set from another plan says nothing about this start
                self.backend.reset()
                alternative = solve_sqp(
                    p,
                    self._recovery_guess(x),
                    replace(settings, time_budget=remaining),
                    self.backend,
                )
                self.backend.reset()
                if better_result(alternative, result) is alternative:
                    result, recovery_won = alternative, True
        _, us = p.split(result.z)
        reason = ""
        if self._usable(result):
            command, plan = us[0].copy(), result.x
            self._last_z, self._last_step = result.z.copy(), step
            self._last_multipliers = result.multipliers
            self._last_state = x.copy()
            fallback = False
        else:
            reason = f"SQP {result.status.value} ({result.qp_status})"
            command, plan = self._fallback(step)
            fallback = True
            self._last_multipliers = None
            self.backend.reset()
        clamped_command = clamp_command(command, self.params)
        self._last_command = None if fallback else clamped_command.copy()
        return MPCOutput(
            command=clamped_command,
            plan=plan,
            reference=reference,
            result=result,
            fallback=fallback,
            reason=reason,
            solve_time=time.perf_counter() - start,
            clamped=bool(np.any(clamped_command != command)),
            recovery_start=recovery_start,
            recovery_won=recovery_won,
            prepared=answered_ahead,
            prepare_time=prepared.solve_time if prepared is not None else 0.0,
            prepare_iterations=prepared.result.iterations if prepared is not None else 0,
        )

    def prepare(self, settings: SQPSettings | None = None) -> bool:
        """Solve the next step's tick ahead, at the state the model predicts.

        The state is the Euler step of the last tick's state under its command
        (what the simulator computes when nothing pushes it); the SQP runs from
        the warm start :meth:`step` would take there, with ``settings`` (default
        the config's, no time budget; no recovery start), and the result is kept
        for the next :meth:`step` at the next step: a measured state that
        matches the prediction is answered with it at once, any other state
        starts its SQP from it; a tick at another step (states skipped) drops
        it.  Only in ``sqp`` mode and after a tick that was not a fallback;
        returns whether a result was kept.  The advanced-step idea of Zavala &
        Biegler (2009), without the sensitivity update.
        """
        self._prepared = None
        not_sqp = self.config.mode is not MPCMode.SQP
        if not_sqp or self._last_command is None or self._last_state is None:
            return False
        start = time.perf_counter()
        step = self._last_step + 1
        x = euler_step(self._last_state, self._last_command, self.params)
        if not np.all(np.isfinite(x)):
            return False
        self._pose(x, step)
        z0 = self._warm_start(x, step)
        result = solve_sqp(
            self.problem, z0, settings or self.config.sqp, self.backend,
            self._warm_multipliers(step),
        )  # fmt: skip
        if not self._usable(result):
            return False
        self._prepared = PreparedTick(step, x, result, time.perf_counter() - start)
        return True

    def _wants_recovery_start(self, x: np.ndarray) -> bool:
        """A recovery start is on and the measured velocities left the predicted ones
        (the shifted plan's first state, or the solve ahead's predicted state)."""
        if self.config.recovery_start is RecoveryStart.OFF or self._predicted_state is None:
            return False
        velocities = [VX, VY, OMEGA]
        gap = np.abs(x[velocities] - self._predicted_state[velocities])
        return bool(np.max(gap) > self.config.recovery_threshold)

    def _recovery_guess(self, x: np.ndarray) -> np.ndarray:
        """The second start: ``hover`` or the ``righting`` rollout from ``x``."""
        p = self.problem
        if self.config.recovery_start is RecoveryStart.HOVER:
            return p.initial_guess("hover")
        return p.pack(*righting_rollout(x, p.horizon, self.params))


def better_result(candidate: SQPResult, incumbent: SQPResult) -> SQPResult:
    """The result to keep of two SQP runs on the same tick's problem.

    A converged result beats one that did not converge; of two converged
    ones (or two that did not), the one with the lower cost (the soft
    problem's, altitude penalty included) wins; a tie keeps ``incumbent``.
    """
    if candidate.converged != incumbent.converged:
        return candidate if candidate.converged else incumbent
    if not np.all(np.isfinite(candidate.z)):
        return incumbent
    return candidate if candidate.cost < incumbent.cost else incumbent


def righting_rollout(
    x0: np.ndarray, horizon: int, params: QuadrotorParams
) -> tuple[np.ndarray, np.ndarray]:
    """States (H+1, 6) and thrusts (H, 2) of a feedback that levels the body and stops the fall.

    The attitude goes to the nearest upright angle (a multiple of 2 pi) and
    the vertical speed to zero, with the gains of RIGHTING_GAINS; the
    thrusts are clipped into their bounds, so the rollout is dynamically
    consistent (every Euler step holds exactly).
    """
    k_theta, k_omega, k_vy = RIGHTING_GAINS
    xs = np.empty((horizon + 1, STATE_DIM))
    us = np.empty((horizon, CONTROL_DIM))
    xs[0] = x0
    m, inertia, r = params.mass, params.inertia, params.arm_length
    for k in range(horizon):
        x = xs[k]
        upright = 2.0 * math.pi * round(x[THETA] / (2.0 * math.pi))
        torque = inertia * (-k_theta * (x[THETA] - upright) - k_omega * x[OMEGA])
        tilt = max(math.cos(x[THETA]), 0.2)
        total = m * (params.gravity - k_vy * x[VY]) / tilt
        difference = torque / r
        u = np.array([0.5 * (total + difference), 0.5 * (total - difference)])
        us[k] = np.clip(u, params.thrust_min, params.thrust_max)
        xs[k + 1] = euler_step(x, us[k], params)
    return xs, us


def clamp_command(u: np.ndarray, params: QuadrotorParams) -> np.ndarray:
    """Thrusts clipped into [thrust_min, thrust_max]; non-finite entries become hover."""
    u = np.asarray(u, dtype=float).copy()
    u[~np.isfinite(u)] = params.hover_thrust
    return np.clip(u, params.thrust_min, params.thrust_max)


def trajectory_reference(
    path, reference_mode: str = "hold", params: QuadrotorParams | None = None
) -> FileReference:
    """The reference of a ``quad2d-plan`` ``trajectory.npz``: its states ``x`` and its
    planned thrusts ``u`` fed forward (:class:`~quad2d_mpc.reference.FileReference`).

    Beyond the file's last state the reference holds that state (``hold``) or
    repeats the loop shape (``repeat``: positions periodic, theta advanced by
    the file's total turn per period).  ``params``: the model (default
    :class:`QuadrotorParams`), for the thrusts of resting after the end.
    """
    return FileReference.load(path, params or QuadrotorParams(), reference_mode)
