"""What every quad2d node shares: topic names, QoS, parameter handling, ``main``.

Only node modules import this (it imports rclpy); the algorithm does not.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import rclpy
import rclpy.exceptions
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy._rclpy_pybind11 import RCLError
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from quad2d_msgs_util.topics import (  # noqa: F401 - the nodes take the names from here
    CLOCK_TOPIC,
    DIAGNOSTICS_TOPIC,
    DISTURBANCE_TOPIC,
    MARKER_TOPIC,
    PLAN_TOPIC,
    REFERENCE_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
)
from quad2d_sim.errors import InvalidParameterError

# State, thrust and disturbance: reliable and deep enough that a lockstep
# hand-shake never loses a message and a recorder keeps up; volatile, since a
# late joiner must not act on old states or commands.
CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=50,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
# /clock, /diagnostics, paths: the ROS defaults (reliable, depth 10); a
# best-effort /clock subscriber (rclpy's time source) is compatible.
DEFAULT_QOS = QoSProfile(depth=10)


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

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(description=self.description, read_only=self.read_only)
        constraints = []
        if self.low is not None or self.high is not None:
            low = -math.inf if self.low is None else self.low
            high = math.inf if self.high is None else self.high
            if isinstance(self.default, bool):
                pass
            elif isinstance(self.default, int):
                d.integer_range = [
                    IntegerRange(
                        from_value=int(max(low, -(2**62))), to_value=int(min(high, 2**62)), step=0
                    )
                ]
            elif isinstance(self.default, float):
                d.floating_point_range = [
                    FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)
                ]
            else:  # arrays: the range applies to every element
                constraints.append(f"every element in [{low}, {high}]")
        if self.choices:
            constraints.append("one of " + ", ".join(self.choices))
        if self.length is not None:
            constraints.append(f"exactly {self.length} values")
        d.additional_constraints = "; ".join(constraints)
        return d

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


class ParameterSet:
    """Declares ``specs`` on ``node`` and validates every change, at start and at run time.

    ``build`` turns a full ``{name: value}`` dict into the node's configuration
    object and raises InvalidParameterError for values that are wrong together
    (e.g. thrust_max <= thrust_min).  A rejected change leaves the previous
    values and configuration in place; ``on_change`` sees accepted ones.
    """

    def __init__(
        self,
        node: Node,
        specs: Sequence[ParamSpec],
        build: Callable[[dict[str, Any]], Any],
        on_change: Callable[[Any], None] | None = None,
    ):
        self._specs = {s.name: s for s in specs}
        self._build = build
        self._on_change = None
        self.values: dict[str, Any] = {s.name: s.default for s in specs}
        node.add_on_set_parameters_callback(self._on_set)
        for spec in specs:
            node.declare_parameter(spec.name, spec.default, spec.descriptor())
        self.config = build(self.values)
        self._on_change = on_change

    def _on_set(self, params) -> SetParametersResult:
        candidate = dict(self.values)
        try:
            for p in params:
                spec = self._specs.get(p.name)
                if spec is not None:
                    candidate[p.name] = spec.check(p.value)
            config = self._build(candidate)
        except InvalidParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.values, self.config = candidate, config
        if self._on_change is not None:
            self._on_change(config)
        return SetParametersResult(successful=True)


# How long the executor waits at most before it looks at the stop flag again, s.
STOP_POLL_PERIOD = 0.1
# At a stop, how long (s, in all) a node waits for its readers to acknowledge
# what it published: a reliable sample lost once is repaired only later, and
# after destroy_node nothing can repair it (a recorder would miss the last state).
FLUSH_TIMEOUT = 1.0
FLUSH_POLL = Duration(nanoseconds=10_000_000)  # per publisher and round


def flush_publishers(node: Node, timeout: float = FLUSH_TIMEOUT) -> list[str]:
    """Wait until every reliable publisher of ``node`` is acknowledged.

    Returns the topics still not acknowledged after ``timeout`` seconds ([] when
    all are).  A reader that died without leaving the graph never acknowledges;
    the publishers are polled in turn, so one such reader (say of
    /parameter_events) does not use up the time the others get.
    """
    pending = list(node.publishers)
    deadline = time.monotonic() + timeout
    while pending:
        pending = [p for p in pending if not p.wait_for_all_acked(FLUSH_POLL)]
        if time.monotonic() >= deadline:
            break
    return [p.topic_name for p in pending]


class SignalFlag:
    """SIGINT/SIGTERM set a flag (checked between spins); a second one interrupts.

    rclpy's own handlers raise ``KeyboardInterrupt`` wherever the main thread
    happens to be; one landing inside rclpy's ``Task`` constructor leaves a
    half-built object whose ``__del__`` prints a traceback at exit.
    """

    def __init__(self):
        self.received: int | None = None
        self._previous = {}

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum, _frame) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum


def run_node(make_node: Callable[[], Node], args: list[str] | None = None) -> int:
    """Spin one node until SIGINT / SIGTERM; a bad parameter exits 2 with a message."""
    flag = SignalFlag()
    flag.install()
    node = executor = None
    code = 0
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = make_node()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while flag.received is None and rclpy.ok():
            executor.spin_once(timeout_sec=STOP_POLL_PERIOD)
        if rclpy.ok():
            try:
                unacknowledged = flush_publishers(node)
            except RCLError as exc:  # e.g. the context shut down meanwhile
                unacknowledged = [f"(flush failed: {exc})"]
            if unacknowledged:
                node.get_logger().warn(
                    f"stopping after {FLUSH_TIMEOUT} s with data not acknowledged by every "
                    f"reader on {', '.join(unacknowledged)}"
                )
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        # The context was shut down (by another thread or process) while the
        # executor was building its wait set: that is a shutdown too.
        if rclpy.ok():
            raise
    except (
        InvalidParameterError,
        rclpy.exceptions.ParameterException,
        rclpy.exceptions.InvalidParameterTypeException,
    ) as exc:
        print(f"refusing to start: {exc}", file=sys.stderr)
        code = 2
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        flag.restore()
    return code


def params_from(values: dict[str, Any]):
    """The model parameters among a node's parameter values."""
    from quad2d_sim.model import QuadrotorParams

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


def enough_subscribers(publisher, wanted: int, published_before: bool) -> bool:
    """Whether ``publisher`` may publish: ``wanted`` matched readers before its first
    message (the start hand-shake), one afterwards (a reader that leaves later, e.g.
    a recorder, must not stop the control loop)."""
    return publisher.get_subscription_count() >= (1 if published_before else wanted)


def model_param_specs() -> list[ParamSpec]:
    """The physical parameters every node that models the quadrotor declares."""
    from quad2d_sim.model import QuadrotorParams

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
