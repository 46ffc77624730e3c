"""What every quad2d node shares: topic names, QoS, parameter handling, ``main``.

Only node modules import this (it imports rclpy); the algorithm does not.
"""

from __future__ import annotations

import difflib
import gc
import math
import signal
import sys
import time
from collections.abc import Callable, Sequence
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
from rclpy.experimental import EventsExecutor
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
from quad2d_sim.params import (  # noqa: F401 - the nodes take them from here
    LOOP_RELIABILITY_CHOICES,
    ParamSpec,
    model_param_specs,
    params_from,
)

# State, thrust and disturbance: reliable and deep enough that a lockstep
# hand-shake never loses a message and a recorder keeps up; volatile, since a
# late joiner must not act on old states or commands.
CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=50,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# The control loop's own readers (the MPC's state reader, the simulator's thrust
# reader): reliable in lockstep, where a lost sample would stall the hand-shake;
# best effort in realtime, where a lost sample is superseded by the next one 40 ms
# later anyway, while a reliable reader holds every later sample back until the
# lost one is repaired -- on a lossy link between two hosts that took up to
# seconds and crashed the loop (docs/two_hosts.md).  Either matches our reliable
# writers.  ``reliability``: "auto" (by the mode), "reliable" or "best_effort".


def loop_reader_qos(reliability: str, lockstep: bool, depth: int) -> QoSProfile:
    """The QoS of a control-loop reader (see LOOP_RELIABILITY_CHOICES)."""
    if reliability not in LOOP_RELIABILITY_CHOICES:
        raise ValueError(f"reliability must be one of {LOOP_RELIABILITY_CHOICES}")
    reliable = lockstep if reliability == "auto" else reliability == "reliable"
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


# /clock, /diagnostics, paths: the ROS defaults (reliable, depth 10); a
# best-effort /clock subscriber (rclpy's time source) is compatible.
DEFAULT_QOS = QoSProfile(depth=10)


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """The ROS parameter descriptor of ``spec``: its description, range and constraints."""
    d = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    constraints = []
    if spec.low is not None or spec.high is not None:
        low = -math.inf if spec.low is None else spec.low
        high = math.inf if spec.high is None else spec.high
        if isinstance(spec.default, bool):
            pass
        elif isinstance(spec.default, int):
            d.integer_range = [
                IntegerRange(
                    from_value=int(max(low, -(2**62))), to_value=int(min(high, 2**62)), step=0
                )
            ]
        elif isinstance(spec.default, float):
            d.floating_point_range = [
                FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)
            ]
        else:  # arrays: the range applies to every element
            constraints.append(f"every element in [{low}, {high}]")
    if spec.choices:
        constraints.append("one of " + ", ".join(spec.choices))
    if spec.length is not None:
        constraints.append(f"exactly {spec.length} values")
    d.additional_constraints = "; ".join(constraints)
    return d


class ParameterSet:
    """Declares ``specs`` on ``node`` and validates every change, at start and at run time.

    ``build`` turns a full ``{name: value}`` dict into the node's configuration
    object and raises InvalidParameterError for values that are wrong together
    (e.g. thrust_max <= thrust_min).  At start each value is checked against its
    spec as it is declared and ``build`` runs once, on all of them (an MPC's build
    compiles and primes its solvers); at run time every change is built.  A
    rejected change leaves the previous values and configuration in place;
    ``on_change`` sees accepted ones.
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
        self._declaring = True
        node.add_on_set_parameters_callback(self._on_set)
        for spec in specs:
            node.declare_parameter(spec.name, spec.default, descriptor(spec))
        self._declaring = False
        self.config = build(self.values)
        self._on_change = on_change

    def _on_set(self, params) -> SetParametersResult:
        candidate = dict(self.values)
        try:
            for p in params:
                spec = self._specs.get(p.name)
                if spec is not None:
                    candidate[p.name] = spec.check(p.value)
            if self._declaring:  # built once, when every parameter is declared
                self.values = candidate
                return SetParametersResult(successful=True)
            config = self._build(candidate)
        except InvalidParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        except Exception as exc:  # noqa: BLE001 - a set-parameters callback must not raise
            names = ", ".join(p.name for p in params)
            return SetParametersResult(
                successful=False, reason=f"cannot apply {names}: {type(exc).__name__}: {exc}"
            )
        self.values, self.config = candidate, config
        if self._on_change is not None:
            self._on_change(config)
        return SetParametersResult(successful=True)


def undeclared_overrides(node: Node) -> list[str]:
    """The parameters given to ``node`` at start (``--ros-args -p``, a params file) that it
    does not declare: rclpy drops them silently and the node runs its default."""
    overrides = getattr(node, "_parameter_overrides", {})  # rclpy has no public getter
    return sorted(name for name in overrides if not node.has_parameter(name))


def unknown_parameters_warning(node: Node) -> str | None:
    """The start-up warning naming ``node``'s undeclared overrides (None: there are none)."""
    unknown = undeclared_overrides(node)
    if not unknown:
        return None
    declared = node.list_parameters([], 0).names
    named = []
    for name in unknown:
        close = difflib.get_close_matches(name, declared, n=1)
        named.append(f"{name} (did you mean {close[0]}?)" if close else name)
    return (
        f"ignoring unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(named)}: "
        f"this node runs its default instead; `ros2 param list {node.get_fully_qualified_name()}`"
        " lists the parameters it has"
    )


def warn_unknown_parameters(node: Node) -> None:
    """Log :func:`unknown_parameters_warning` as a WARN, if there is one (a node's start)."""
    warning = unknown_parameters_warning(node)
    if warning is not None:
        node.get_logger().warn(warning)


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


def run_node(
    make_node: Callable[[], Node],
    args: list[str] | None = None,
    events_executor: Callable[[Node], bool] | None = None,
) -> int:
    """Spin one node until SIGINT / SIGTERM; a bad parameter exits 2 with a message.

    ``events_executor(node)`` True: spin on rclpy's ``EventsExecutor`` (C++, fewer
    wake-up costs; it refuses guard conditions), else a ``SingleThreadedExecutor``.
    """
    flag = SignalFlag()
    flag.install()
    node = executor = None
    code = 0
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = make_node()
        warn_unknown_parameters(node)
        # The start-up objects (rclpy, numpy, scipy, numba's registries) out of the
        # collector's scans: a full collection of them took 13-58 ms (docs/reliability.md).
        gc.collect()
        gc.freeze()
        if events_executor is not None and events_executor(node):
            executor = EventsExecutor()
        else:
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


def enough_subscribers(publisher, wanted: int, published_before: bool) -> bool:
    """Whether ``publisher`` may publish: ``wanted`` matched readers before its first
    message (the start hand-shake), one afterwards (a reader that leaves later, e.g.
    a recorder, must not stop the control loop)."""
    return publisher.get_subscription_count() >= (1 if published_before else wanted)


def has_readers(publisher) -> bool:
    """Whether any reader has matched ``publisher``: the visualization topics (markers,
    plan, reference) are built only for someone (docs/ros_graph.md)."""
    return publisher.get_subscription_count() > 0
