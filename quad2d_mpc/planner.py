"""Offline optimization of the looping trajectory (the report's Part 1)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import StrEnum

import numpy as np

from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.ocp_config import AltitudeConstraint, AltitudeMode, CostWeights
from quad2d_mpc.qp import ActiveSetBackend, QPBackend, make_backend, solver_choices
from quad2d_mpc.reference import N_WAVE, ReferenceMode, loop_reference
from quad2d_mpc.sqp import Indefinite, SQPResult, SQPSettings, solve_sqp
from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import OMEGA, PX, PY, STATE_DIM, THETA, VX, VY, QuadrotorParams
from quad2d_sim.params import model_param_specs
from quad2d_sim.settings import (
    ParamSpec,
    check_settings,
    param_specs,
    setting,
    settings_from_values,
)
from quad2d_sim.trajectory import Trajectory

# Active-set corrections per QP for the plan (the MPC's default is 10): the plan's
# first QPs from y = 0 move many bounds at once (docs/exact_hessian.md).
PLAN_ACTIVE_SET_CORRECTIONS = 20


def plan_backend(solver: str) -> QPBackend:
    """The QP backend the planner uses for ``solver``: the active set without the
    MPC's early hand-over of a QP in flux to PIQP (every plan QP settles, so each
    SQP step is the QP's exact solution)."""
    if solver == "active-set":
        return ActiveSetBackend(
            PLAN_ACTIVE_SET_CORRECTIONS,
            floor_changes_to_fallback=None,
            bound_changes_to_fallback=None,
        )
    return make_backend(solver)


class WeightSet(StrEnum):
    """The cost weights of the plan (design §2)."""

    TUNED = "tuned"  # the report's tuned Q, R; Q_N = Q
    IDENTITY = "identity"  # Q = I6, R = I2


class InitialGuess(StrEnum):
    """Where the plan's SQP starts (:meth:`TrajectoryProblem.initial_guess`)."""

    ZERO = "zero"  # the report's flat guess y = 0
    HOVER = "hover"


# Fields of PlanConfig (dotted paths) that are no option of quad2d-plan, and why.
PLAN_FIELDS_NOT_OPTIONS = {
    "sqp.time_budget": "the offline plan runs to its stopping rule",
    "hold_after": "PlanConfig.loops sets it (the planner node's loops and hold_steps)",
}


@dataclass(frozen=True)
class PlanConfig:
    """Everything that defines one planning run; each field (nested ones included) is
    an option of ``quad2d-plan`` (:func:`plan_specs`).

    Attributes:
        horizon: number of steps N (N controls, N+1 states).
        weights: :class:`WeightSet`.
        initial_guess: :class:`InitialGuess`.
        altitude: enforce ``py >= 0`` as a hard constraint (the default) or not.
        solver: a QP solver of :func:`quad2d_mpc.qp.solver_choices`.
        x_init: initial state, 6 numbers (m, m/s, m, m/s, rad, rad/s).
        reference_mode: :class:`ReferenceMode` beyond the first loop.
        params: the model.
        sqp: the SQP settings; ``None`` takes :func:`plan_settings` of ``solver``
            when the config is built (``dataclasses.replace`` keeps the resolved ones).
        hold_after: from this step on the reference holds its state there (the
            loop's end after whole loops: the plan ends at rest); None: never.
    """

    horizon: int = setting(
        100, description="number of steps N (N controls, N+1 states)", low=2, high=100_000
    )
    weights: WeightSet = setting(
        WeightSet.TUNED, description="cost weights: tuned (the report's Q, R) or identity",
        choices=WeightSet,
    )  # fmt: skip
    initial_guess: InitialGuess = setting(
        InitialGuess.ZERO, description="SQP start: the flat guess y = 0 or hover",
        choices=InitialGuess,
    )  # fmt: skip
    altitude: bool = setting(True, description="the hard constraint py >= 0")
    solver: str = setting(
        "active-set", description="QP solver: a persistent workspace (active-set, "
        "osqp-persistent, piqp-persistent) or a qpsolvers solver (osqp: the report's; the "
        "same plan, slower: docs/qp_solvers.md)", choices=solver_choices(),
    )  # fmt: skip
    x_init: tuple[float, ...] = setting(
        (0.0,) * STATE_DIM, description="initial state [px, vx, py, vy, theta, omega]",
        param="initial_state", low=-1e6, high=1e6,
    )  # fmt: skip
    reference_mode: ReferenceMode = setting(
        ReferenceMode.REPEAT, description="the loop reference beyond the first loop: repeat or "
        "hold", choices=ReferenceMode,
    )  # fmt: skip
    params: QuadrotorParams = field(default_factory=QuadrotorParams)
    sqp: SQPSettings | None = None  # None: plan_settings(solver)
    hold_after: int | None = setting(
        None, description="from this step on the reference holds its state there (none: never)",
        low=0, high=100_000, optional=True,
    )  # fmt: skip

    @classmethod
    def loops(cls, loops: int = 1, hold_steps: int = 0, **kwargs) -> PlanConfig:
        """``loops`` loops of design §3 (each a full flip), then ``hold_steps`` steps
        held at their end, (0, 0) at theta = 2 pi loops."""
        if loops < 1 or hold_steps < 0:
            raise InvalidParameterError(
                "loops", f"need loops >= 1, hold_steps >= 0: {loops}, {hold_steps}"
            )
        horizon = loops * N_WAVE + hold_steps
        return cls(horizon=horizon, hold_after=loops * N_WAVE if hold_steps else None, **kwargs)

    def __post_init__(self) -> None:
        check_settings(self)
        x_init = tuple(float(v) for v in np.asarray(self.x_init, dtype=float).reshape(-1))
        if len(x_init) != STATE_DIM or not all(np.isfinite(x_init)):
            raise InvalidParameterError("x_init", f"must be {STATE_DIM} finite numbers")
        object.__setattr__(self, "x_init", x_init)
        if self.sqp is None:
            object.__setattr__(self, "sqp", plan_settings(self.solver))

    def as_dict(self) -> dict:
        d = asdict(self)
        d["x_init"] = list(self.x_init)
        return d


def plan_specs(config: PlanConfig | None = None) -> list[ParamSpec]:
    """The options (and planner parameters) of a plan: :class:`PlanConfig`'s fields,
    nested ones included, with ``config``'s values (default ``PlanConfig()``) as defaults."""
    return param_specs(config or PlanConfig(), exclude=PLAN_FIELDS_NOT_OPTIONS)


def plan_config_from(given: dict) -> PlanConfig:
    """The PlanConfig of the options ``given`` (by parameter name); what is not given
    is the default, the SQP's as :func:`plan_settings` of the solver chosen."""
    base = PlanConfig(solver=given.get("solver", PlanConfig().solver))
    values = {s.name: s.default for s in plan_specs(base)} | dict(given)
    return settings_from_values(base, values, exclude=PLAN_FIELDS_NOT_OPTIONS)


# The solvers whose QPs keep the inertia-corrected exact steps cheap; OSQP's ADMM
# needs more iterations on them (docs/exact_hessian.md, "Offline plan").
SHIFT_SOLVERS = ("active-set", "piqp-persistent")


def plan_settings(solver: str) -> SQPSettings:
    """The planner's SQP settings: :class:`SQPSettings`' defaults (the exact Hessian,
    the low margin, the second-order correction) after one Gauss-Newton step (from
    y = 0 the exact Hessian alone ends at the minimum that stops), and an
    indefinite iteration shifted (Ipopt's inertia correction) or, with the solvers
    outside SHIFT_SOLVERS, the Gauss-Newton QP for that iteration."""
    indefinite = Indefinite.SHIFT if solver in SHIFT_SOLVERS else Indefinite.GAUSS_NEWTON
    return SQPSettings(max_iterations=500, gauss_newton_start=1, indefinite=indefinite)


@dataclass
class PlanResult:
    """One plan: its config, the problem it solved, the SQP's result (``sqp.x`` (N+1, 6)
    states, ``sqp.u`` (N, 2) thrusts in N, cost, status, history), the times ``t``
    (N+1,) in s and the loop reference ``x_ref`` (N+1, 6)."""

    config: PlanConfig
    problem: TrajectoryProblem
    sqp: SQPResult
    t: np.ndarray  # (N+1,) s
    x_ref: np.ndarray  # (N+1, 6)


def build_plan_problem(config: PlanConfig) -> TrajectoryProblem:
    """The loop NLP of design §2 for ``config`` (reference and x_init set)."""
    altitude = AltitudeConstraint(mode=AltitudeMode.HARD if config.altitude else AltitudeMode.OFF)
    problem = TrajectoryProblem(
        config.params, config.horizon, CostWeights.named(config.weights.value), altitude
    )
    reference = loop_reference(0, config.horizon + 1, config.reference_mode)
    if config.hold_after is not None:
        reference[config.hold_after :] = reference[config.hold_after]
    problem.set_reference(reference)
    problem.set_initial_state(np.asarray(config.x_init, dtype=float))
    return problem


def plan_loop(config: PlanConfig | None = None, backend=None) -> PlanResult:
    """Optimize the loop; never raises for a numerical failure (see ``result.sqp.status``)."""
    config = config or PlanConfig()
    problem = build_plan_problem(config)
    backend = backend or plan_backend(config.solver)
    result = solve_sqp(problem, problem.initial_guess(config.initial_guess), config.sqp, backend)
    t = config.params.dt * np.arange(config.horizon + 1)
    return PlanResult(config, problem, result, t, problem.x_ref.copy())


def plan_trajectory(result: PlanResult) -> Trajectory:
    """The plan as a :class:`Trajectory`: its states at ``result.t`` and the accelerations
    its thrusts give on the Euler model, (v(k+1) - v(k)) / dt, so that
    :func:`~quad2d_sim.trajectory.feed_forward_thrusts` gives back the planned
    thrusts; zero at the last point (at rest after it)."""
    x, dt = result.sqp.x, result.config.params.dt
    velocities = x[:, [VX, VY, OMEGA]]
    accelerations = np.zeros_like(velocities)
    accelerations[:-1] = np.diff(velocities, axis=0) / dt
    return Trajectory(result.t, x[:, [PX, PY, THETA]], velocities, accelerations)


@dataclass(frozen=True)
class PlannerNodeSettings:
    """The ``planner`` node's parameters (the plan of quad2d-plan: tuned weights, y = 0)."""

    loops: int = setting(1, description="loops of design §3 to plan, each a full flip", low=1,
                         high=100)  # fmt: skip
    hold_steps: int = setting(
        50, description="steps after the loops whose reference holds their end, (0, 0) upright: "
        "the plan ends at rest, where the MPC holds it after the last point", low=0, high=10**5,
    )  # fmt: skip
    weights: WeightSet = setting(
        WeightSet.TUNED, description="cost weights: tuned or identity (design §2)",
        choices=WeightSet,
    )  # fmt: skip
    initial_guess: InitialGuess = setting(
        InitialGuess.ZERO, description="SQP start: zero (y = 0) or hover", choices=InitialGuess
    )
    solver: str = setting(
        "active-set", description="QP solver of the plan (quad2d-plan --solver; active-set: the "
        "same plan as osqp, faster)", choices=solver_choices(),
    )  # fmt: skip
    start_time: float = setting(
        0.0, description="sim time the trajectory starts at, s (its header.stamp); 0: the MPC's "
        "next tick", low=0.0, high=1e9,
    )  # fmt: skip

    def __post_init__(self) -> None:
        check_settings(self)

    def plan_config(self, params: QuadrotorParams) -> PlanConfig:
        return PlanConfig.loops(
            self.loops, self.hold_steps, weights=self.weights, initial_guess=self.initial_guess,
            solver=self.solver, params=params,
        )  # fmt: skip


def planner_param_specs() -> list[ParamSpec]:
    """The ``planner`` node's parameters: the model's and :class:`PlannerNodeSettings`'."""
    return model_param_specs() + param_specs(PlannerNodeSettings())
