"""The simulator's parameters, from its settings dataclass, and its configuration dict.

The simulator node declares them; ``SimulatorStepper`` and its unit tests build
the same configuration with ``simulator_config(**overrides)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.ground import GroundConfig
from quad2d_sim.model import PY, STATE_DIM
from quad2d_sim.params import (
    LoopReliability,
    ParamSpec,
    config_from,
    model_param_specs,
    params_from,
)
from quad2d_sim.settings import check_settings, param_specs, setting, settings_from_values


class SimulatorMode(StrEnum):
    """How the simulator steps."""

    REALTIME = "realtime"  # a wall-clock timer, one step per dt
    LOCKSTEP = "lockstep"  # each step waits for the command answering the last state


@dataclass(frozen=True)
class SimulatorSettings:
    """The simulator node's own settings (the model's and the ground's are their
    dataclasses'); each field is a node parameter of the same name."""

    initial_state: tuple[float, ...] = setting(
        (0.0,) * STATE_DIM, description="x0 = [px, vx, py, vy, theta, omega]", low=-1e6,
        high=1e6, read_only=True,
    )  # fmt: skip
    mode: SimulatorMode = setting(
        SimulatorMode.REALTIME, description="realtime (wall timer) or lockstep (waits for "
        "commands)", choices=SimulatorMode, read_only=True,
    )  # fmt: skip
    steps: int = setting(
        0, description="stop stepping after this many steps (0: run until stopped)", low=0,
        high=10**9,
    )  # fmt: skip
    command_warn_timeout: float = setting(
        0.2, description="s without a valid command before WARN", low=1e-3, high=3600.0
    )
    command_error_timeout: float = setting(
        1.0, description="s without a valid command before ERROR", low=1e-3, high=3600.0
    )
    lockstep_disturbance_period: int = setting(
        0, description="lockstep: wait for the push stamped k dt when k % period == 0 "
        "(0: none)", low=0, high=10**6, read_only=True,
    )  # fmt: skip
    max_push: float = setting(
        10.0, description="largest accepted |velocity increment| of a push", low=0.0, high=1e6
    )
    lockstep_resend_period: float = setting(
        1.0, description="lockstep: re-send an unanswered state after, s", low=1e-3,
        high=3600.0,
    )  # fmt: skip
    wait_for_subscribers: int = setting(
        1, description="publish state 0 and start only once quad2d/state has this many "
        "matched subscribers", low=0, high=1000,
    )  # fmt: skip
    wait_for_controller: bool = setting(
        True, description="publish state 0 only once a thrust publisher has matched, and "
        "(realtime) step only once its first command has arrived (false: fly on hover thrust "
        "without a controller)", read_only=True,
    )  # fmt: skip
    start_resend_period: float = setting(
        0.25, description="wait_for_controller: re-send state 0 until the first command, "
        "every, s", low=1e-3, high=3600.0,
    )  # fmt: skip
    start_push_timeout: float = setting(
        1.0, description="realtime, wait_for_controller: with a disturbance publisher "
        "matched, hold state 0 after the first command until the push stamped 0 came, at "
        "most, s", low=0.0, high=3600.0,
    )  # fmt: skip
    start_warn_timeout: float = setting(
        5.0, description="s without the first command (from the node's start) before WARN "
        "naming what is missing", low=1e-3, high=3600.0,
    )  # fmt: skip
    command_reliability: LoopReliability = setting(
        LoopReliability.AUTO, description="quad2d/thrust reader: auto (reliable in lockstep, "
        "best effort in realtime), reliable or best_effort", choices=LoopReliability,
        read_only=True,
    )  # fmt: skip
    publish_markers: bool = setting(
        True, description="publish quad2d/markers (body, rotors, thrusts)"
    )
    diagnostics_period: int = setting(
        25, description="steps between diagnostics messages", low=1, high=10**6
    )
    events_executor: bool = setting(
        True, description="realtime: spin on rclpy's EventsExecutor (rclpy.experimental; "
        "about half the CPU of the SingleThreadedExecutor); lockstep always uses the latter",
        read_only=True,
    )  # fmt: skip

    def __post_init__(self) -> None:
        check_settings(self)


def simulator_param_specs(state_topic: str = "the state topic") -> list[ParamSpec]:
    """Every simulator parameter, derived from the settings dataclasses: the model's,
    :class:`SimulatorSettings`' and the ground's (``state_topic`` is not used: the
    descriptions name the topics without their namespace)."""
    return model_param_specs() + param_specs(SimulatorSettings()) + ground_param_specs()


def ground_param_specs() -> list[ParamSpec]:
    """The ground model's parameters, from :class:`GroundConfig`'s fields (off by
    default: the plain Euler model of design §1)."""
    return param_specs(GroundConfig())


def ground_from(values: dict[str, Any]) -> GroundConfig:
    """The GroundConfig of a node's parameter values; errors name the ROS parameter."""
    return settings_from_values(GroundConfig(), values)


def build_simulator_config(values: dict[str, Any]) -> dict[str, Any]:
    """The stepper's configuration: the values, checked by the settings dataclasses,
    with the model (``params``) and the ground (``ground``)."""
    params = params_from(values)
    settings_from_values(SimulatorSettings(), values)  # its own checks, by parameter name
    if values["command_error_timeout"] < values["command_warn_timeout"]:
        raise InvalidParameterError("command_error_timeout", "must be >= command_warn_timeout")
    ground = ground_from(values)
    if ground.enabled and values["initial_state"][PY] < ground.ground_height:
        raise InvalidParameterError(
            "initial_state",
            f"py {values['initial_state'][PY]!r} is below ground_height {ground.ground_height!r}",
        )
    return {**values, "params": params, "ground": ground}


def simulator_config(**overrides: Any) -> dict[str, Any]:
    """The configuration a simulator node with these parameter values runs (defaults else)."""
    return config_from(simulator_param_specs(), build_simulator_config, **overrides)
