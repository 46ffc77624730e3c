"""Node parameters as plain data: one ``ParamSpec`` per ROS parameter, no rclpy.

Settings dataclasses declare their parameters in field metadata
(:mod:`quad2d_sim.settings`); the specs here are derived from them.

The ROS side (``quad2d_sim.ros.common``) turns a spec into a parameter
descriptor and declares it; the logic behind a node (e.g. the simulator's
``SimulatorStepper``) builds its configuration from the same specs, so a unit
test gets exactly the defaults and checks a node would.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from enum import StrEnum
from typing import Any

from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import QuadrotorParams
from quad2d_sim.settings import ParamSpec, param_specs, settings_from_values

__all__ = [
    "ParamSpec",
    "config_from",
    "model_param_specs",
    "params_from",
]


def params_from(values: dict[str, Any]) -> QuadrotorParams:
    """The model parameters among a node's parameter values."""
    return settings_from_values(QuadrotorParams(), values)


class LoopReliability(StrEnum):
    """The reliability of a control-loop reader (quad2d_sim.ros.common.loop_reader_qos;
    why best effort in realtime: docs/two_hosts.md)."""

    AUTO = "auto"  # reliable in lockstep, best effort in realtime
    RELIABLE = "reliable"
    BEST_EFFORT = "best_effort"


LOOP_RELIABILITY_CHOICES = tuple(m.value for m in LoopReliability)


def model_param_specs() -> list[ParamSpec]:
    """The physical parameters every node that models the quadrotor declares."""
    return param_specs(QuadrotorParams())


def config_from(
    specs: Sequence[ParamSpec], build: Callable[[dict[str, Any]], Any], **overrides: Any
) -> Any:
    """``build`` of the specs' defaults with ``overrides`` (each checked as a node checks it).

    Raises:
        InvalidParameterError: an unknown name, a value out of its spec, or values
            that ``build`` refuses together.
    """
    by_name = {s.name: s for s in specs}
    values = {s.name: s.default for s in specs}
    for name, value in overrides.items():
        if name not in by_name:
            raise InvalidParameterError(name, "no such parameter")
        values[name] = by_name[name].check(value)
    return build(values)
