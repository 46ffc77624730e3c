"""Node parameters as plain data: one ``ParamSpec`` per ROS parameter, no rclpy.

The ROS side (``quad2d_sim.ros.common``) turns a spec into a parameter
descriptor and declares it; the logic behind a node (e.g. the simulator's
``SimulatorStepper``) builds its configuration from the same specs, so a unit
test gets exactly the defaults and checks a node would.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import QuadrotorParams

__all__ = [
    "ParamSpec",
    "config_from",
    "model_param_specs",
    "params_from",
    "wait_for_subscribers_spec",
]


@dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter: default (its Python type is the parameter type), range, doc.

    Use float literals for double parameters: an int default makes an integer
    parameter and a float range would not apply.
    """

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    read_only: bool = False
    choices: tuple[str, ...] | None = None
    length: int | None = None  # exact length of an array parameter

    def check(self, value: Any) -> Any:
        """The value as a plain Python object, or InvalidParameterError naming the field."""
        if isinstance(self.default, bool):
            if not isinstance(value, bool):
                raise InvalidParameterError(self.name, f"expected a bool, got {value!r}")
            return value
        if isinstance(self.default, str):
            if not isinstance(value, str):
                raise InvalidParameterError(self.name, f"expected a string, got {value!r}")
            if self.choices and value not in self.choices:
                raise InvalidParameterError(
                    self.name, f"{value!r} is not one of {', '.join(self.choices)}"
                )
            return value
        if isinstance(self.default, (int, float)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InvalidParameterError(self.name, f"expected a number, got {value!r}")
            if isinstance(self.default, int) and not isinstance(value, int):
                raise InvalidParameterError(self.name, f"expected an integer, got {value!r}")
            self._check_range(float(value))
            return value
        values = [float(v) for v in value]  # double arrays
        if self.length is not None and len(values) != self.length:
            raise InvalidParameterError(
                self.name, f"expected {self.length} values, got {len(values)}"
            )
        for v in values:
            self._check_range(v)
        return values

    def _check_range(self, v: float) -> None:
        if not math.isfinite(v):
            raise InvalidParameterError(self.name, f"must be finite, got {v!r}")
        if self.low is not None and v < self.low:
            raise InvalidParameterError(self.name, f"must be >= {self.low}, got {v!r}")
        if self.high is not None and v > self.high:
            raise InvalidParameterError(self.name, f"must be <= {self.high}, got {v!r}")


def params_from(values: dict[str, Any]) -> QuadrotorParams:
    """The model parameters among a node's parameter values."""
    return QuadrotorParams(
        mass=values["mass"],
        inertia=values["inertia"],
        arm_length=values["arm_length"],
        gravity=values["gravity"],
        dt=values["dt"],
        thrust_min=values["thrust_min"],
        thrust_max=values["thrust_max"],
    )


def wait_for_subscribers_spec(
    topic: str, what: str, read_only: bool = True, low: int = 1
) -> ParamSpec:
    """``wait_for_subscribers``: publish on ``topic`` only once it has this many matched
    subscribers (the writer's side of the match: a sample written then reaches them)."""
    return ParamSpec(
        "wait_for_subscribers",
        1,
        f"{what} only once {topic} has this many matched subscribers",
        low,
        1000,
        read_only=read_only,
    )


# The control loop's own readers: "auto" is reliable in lockstep, best effort in
# realtime (quad2d_sim.ros.common.loop_reader_qos; why: docs/two_hosts.md).
LOOP_RELIABILITY_CHOICES = ("auto", "reliable", "best_effort")


def loop_reliability_spec(name: str, topic: str) -> ParamSpec:
    """The read-only reliability choice of the node's ``topic`` reader."""
    return ParamSpec(
        name,
        "auto",
        f"{topic} reader: auto (reliable in lockstep, best effort in realtime), "
        "reliable or best_effort",
        choices=LOOP_RELIABILITY_CHOICES,
        read_only=True,
    )


def model_param_specs() -> list[ParamSpec]:
    """The physical parameters every node that models the quadrotor declares."""
    d = QuadrotorParams()
    return [
        ParamSpec("mass", d.mass, "mass, kg", low=1e-6),
        ParamSpec("inertia", d.inertia, "moment of inertia, kg m^2", low=1e-9),
        ParamSpec("arm_length", d.arm_length, "centre of mass to rotor, m", low=1e-6),
        ParamSpec("gravity", d.gravity, "gravity, m/s^2", low=0.0),
        ParamSpec("dt", d.dt, "time step, s (structural)", low=1e-4, high=1.0, read_only=True),
        ParamSpec("thrust_min", d.thrust_min, "lower rotor thrust bound, N"),
        ParamSpec("thrust_max", d.thrust_max, "upper rotor thrust bound, N"),
    ]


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
