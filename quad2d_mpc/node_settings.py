"""The ``mpc`` node's parameters and the ticker they build, without rclpy.

:class:`MpcNodeSettings` is what the node adds to :class:`~quad2d_mpc.mpc.MPCConfig`
(timing, the hand-shake, the reference, spinning); :func:`mpc_param_specs`
derives every node parameter from the settings dataclasses and
:func:`build_ticker` builds the node's :class:`~quad2d_mpc.tick.MPCTicker` from
their values.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from quad2d_mpc.mpc import MPCConfig, MPCController, trajectory_reference
from quad2d_mpc.qp import make_backend
from quad2d_mpc.reference import HoverReference, LoopReference, Reference, ReferenceSource
from quad2d_mpc.tick import MPCTicker, budget_from_fraction
from quad2d_mpc.trajectory_input import TrajectoryInput
from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.params import LoopReliability, model_param_specs, params_from
from quad2d_sim.settings import (
    ParamSpec,
    check_settings,
    param_specs,
    setting,
    settings_from_values,
)

# Fields of MPCConfig (dotted paths) that are not node parameters, and why.
CONFIG_FIELDS_NOT_PARAMETERS = {
    "sqp.time_budget": "set per tick from tick_budget_fraction (realtime) or none (lockstep)",
}


@dataclass(frozen=True)
class MpcNodeSettings:
    """The ``mpc`` node's own settings (the controller's are :class:`MPCConfig`'s)."""

    reference: ReferenceSource = setting(
        ReferenceSource.LOOP, description="what the MPC tracks: loop (design §3, reference_mode), "
        "file (trajectory_file), hover (hover_point) or topic (hover where it is until a "
        "quad2d/trajectory arrives, then fly it)", choices=ReferenceSource,
    )  # fmt: skip
    trajectory_file: str = setting(
        "", description="reference file (or loop, as before): track this quad2d-plan "
        "trajectory.npz, its states and its thrusts fed forward",
    )  # fmt: skip
    trajectory_wait: float = setting(
        5.0, description="reference topic, lockstep: hold state 0 up to this long (wall s) for "
        "the first trajectory, so one published at start-up is flown from step 0 (0: no wait)",
        low=0.0, high=3600.0,
    )  # fmt: skip
    hover_point: tuple[float, float] = setting(
        (0.0, 0.0), description="reference hover: the point held at rest, [px, py] m; reference "
        "topic: hovered at until the first state", low=-1e6, high=1e6,
    )  # fmt: skip
    qp_max_iterations: int = setting(
        0, description="iteration limit of each QP solve (0: the solver's own); a QP that hits "
        "it fails and the fallback command answers; changed at run time, the warm start stays",
        low=0, high=10**6,
    )  # fmt: skip
    lockstep: bool = setting(
        False, description="budget in SQP iterations only (deterministic results)"
    )
    prepare_next: bool = setting(
        True, description="realtime, mode sqp: once a command is out, solve the next step's tick "
        "at the state the model predicts; a state that matches it is answered at once, any other "
        "starts from that solution (lockstep: off)",
    )  # fmt: skip
    events_executor: bool = setting(
        True, description="spin on rclpy's EventsExecutor (rclpy.experimental; less CPU per "
        "tick than the SingleThreadedExecutor)", read_only=True,
    )  # fmt: skip
    tick_budget_fraction: float = setting(
        0.35, description="realtime wall-clock budget per tick, fraction of dt (leaves room for "
        "the OS)", low=0.01, high=1.0,
    )  # fmt: skip
    wait_for_subscribers: int = setting(
        1, description="answer states only once quad2d/thrust has this many matched "
        "subscribers", low=1, high=1000, read_only=True,
    )  # fmt: skip
    state_reliability: LoopReliability = setting(
        LoopReliability.AUTO, description="quad2d/state reader: auto (reliable in lockstep, "
        "best effort in realtime), reliable or best_effort", choices=LoopReliability,
        read_only=True,
    )  # fmt: skip

    def __post_init__(self) -> None:
        check_settings(self)


def mpc_param_specs() -> list[ParamSpec]:
    """The MPC node's parameters, derived from the settings dataclasses (one source):
    the model's, :class:`MPCConfig`'s (but CONFIG_FIELDS_NOT_PARAMETERS) and
    :class:`MpcNodeSettings`'; the defaults are theirs."""
    return (
        model_param_specs()
        + param_specs(MPCConfig(), exclude=CONFIG_FIELDS_NOT_PARAMETERS)
        + param_specs(MpcNodeSettings())
    )


def build_ticker(values: dict[str, Any]) -> MPCTicker:
    """A ticker from the node's parameter values; InvalidParameterError names the bad one."""
    params = params_from(values)
    config = settings_from_values(MPCConfig(), values, exclude=CONFIG_FIELDS_NOT_PARAMETERS)
    node = settings_from_values(MpcNodeSettings(), values)
    reference = node_reference(node, config, params)
    budget = budget_from_fraction(params.dt, node.tick_budget_fraction)
    try:
        backend = make_backend(config.qp_solver, node.qp_max_iterations)
    except InvalidParameterError as exc:
        raise InvalidParameterError("qp_max_iterations", str(exc).split(": ", 1)[-1]) from None
    controller = MPCController(params, config, reference, backend)
    reference_input = None
    if node.reference is ReferenceSource.TOPIC:
        reference_input = TrajectoryInput(controller, node.hover_point)
    return MPCTicker(
        controller, lockstep=node.lockstep, tick_budget=budget, reference_input=reference_input
    )


def node_reference(node: MpcNodeSettings, config: MPCConfig, params) -> Reference:
    """The reference the node's settings choose (``topic``: hover, until a trajectory)."""
    source = node.reference
    if source is ReferenceSource.LOOP and node.trajectory_file:
        source = ReferenceSource.FILE  # trajectory_file alone chooses the file, as before
    if node.trajectory_file and source is not ReferenceSource.FILE:
        raise InvalidParameterError("trajectory_file", f"is not read with reference {source}")
    if source is ReferenceSource.FILE:
        if not node.trajectory_file:
            raise InvalidParameterError("trajectory_file", "reference file needs a file")
        try:
            return trajectory_reference(node.trajectory_file, config.reference_mode, params)
        except OSError as exc:
            raise InvalidParameterError("trajectory_file", str(exc)) from None
    if source is ReferenceSource.LOOP:
        return LoopReference(config.reference_mode)
    return HoverReference(*node.hover_point, params)
