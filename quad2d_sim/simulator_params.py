"""The simulator's parameters (one ``ParamSpec`` each) and its configuration dict.

The simulator node declares them; ``SimulatorStepper`` and its unit tests build
the same configuration with ``simulator_config(**overrides)``.
"""

from __future__ import annotations

from typing import Any

from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.ground import GroundConfig
from quad2d_sim.model import PY, STATE_DIM
from quad2d_sim.params import (
    ParamSpec,
    config_from,
    loop_reliability_spec,
    model_param_specs,
    params_from,
    wait_for_subscribers_spec,
)
from quad2d_sim.settings import param_specs, settings_from_values


def simulator_param_specs(state_topic: str = "the state topic") -> list[ParamSpec]:
    """Every simulator parameter; ``state_topic`` only names the topic in a description."""
    return model_param_specs() + [
        ParamSpec(
            "initial_state",
            [0.0] * STATE_DIM,
            "x0 = [px, vx, py, vy, theta, omega]",
            -1e6,
            1e6,
            read_only=True,
            length=STATE_DIM,
        ),
        ParamSpec(
            "mode",
            "realtime",
            "realtime (wall timer) or lockstep (waits for commands)",
            choices=("realtime", "lockstep"),
            read_only=True,
        ),
        ParamSpec(
            "steps", 0, "stop stepping after this many steps (0: run until stopped)", 0, 10**9
        ),
        ParamSpec(
            "command_warn_timeout", 0.2, "s without a valid command before WARN", 1e-3, 3600.0
        ),
        ParamSpec(
            "command_error_timeout", 1.0, "s without a valid command before ERROR", 1e-3, 3600.0
        ),
        ParamSpec(
            "lockstep_disturbance_period",
            0,
            "lockstep: wait for the push stamped k dt when k % period == 0 (0: none)",
            0,
            10**6,
            read_only=True,
        ),
        ParamSpec("max_push", 10.0, "largest accepted |velocity increment| of a push", 0.0, 1e6),
        ParamSpec(
            "lockstep_resend_period",
            1.0,
            "lockstep: re-send an unanswered state after, s",
            1e-3,
            3600.0,
        ),
        wait_for_subscribers_spec(state_topic, "publish state 0 and start", read_only=False, low=0),
        ParamSpec(
            "wait_for_controller",
            True,
            "publish state 0 only once a thrust publisher has matched, and (realtime) "
            "step only once its first command has arrived (false: fly on hover thrust "
            "without a controller)",
            read_only=True,
        ),
        ParamSpec(
            "start_resend_period",
            0.25,
            "wait_for_controller: re-send state 0 until the first command, every, s",
            1e-3,
            3600.0,
        ),
        ParamSpec(
            "start_push_timeout",
            1.0,
            "realtime, wait_for_controller: with a disturbance publisher matched, hold "
            "state 0 after the first command until the push stamped 0 came, at most, s",
            0.0,
            3600.0,
        ),
        ParamSpec(
            "start_warn_timeout",
            5.0,
            "s without the first command (from the node's start) before WARN naming what "
            "is missing",
            1e-3,
            3600.0,
        ),
        loop_reliability_spec("command_reliability", "quad2d/thrust"),
        ParamSpec("publish_markers", True, "publish quad2d/markers (body, rotors, thrusts)"),
        ParamSpec("diagnostics_period", 25, "steps between diagnostics messages", 1, 10**6),
        ParamSpec(
            "events_executor",
            True,
            "realtime: spin on rclpy's EventsExecutor (rclpy.experimental; about half the "
            "CPU of the SingleThreadedExecutor); lockstep always uses the latter",
            read_only=True,
        ),
        *ground_param_specs(),
    ]


def ground_param_specs() -> list[ParamSpec]:
    """The ground model's parameters, from :class:`GroundConfig`'s fields (off by
    default: the plain Euler model of design §1)."""
    return param_specs(GroundConfig())


def ground_from(values: dict[str, Any]) -> GroundConfig:
    """The GroundConfig of a node's parameter values; errors name the ROS parameter."""
    return settings_from_values(GroundConfig(), values)


def build_simulator_config(values: dict[str, Any]) -> dict[str, Any]:
    params = params_from(values)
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
