"""Helpers for tests that run real rclpy nodes over real DDS (no mocks)."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry, Path
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

from quad2d_msgs_util import (
    diagnostic_level,
    diagnostic_values,
    msg_to_disturbance,
    time_to_nanoseconds,
)
from quad2d_sim.ros.common import (
    CONTROL_QOS,
    DIAGNOSTICS_TOPIC,
    DISTURBANCE_TOPIC,
    MARKER_TOPIC,
    PLAN_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
)

_domain_counter = itertools.count()

# DDS domains stay in 0..101, the ones ROS 2 calls safe on Linux (higher ones take ports
# from the ephemeral range): tests 1..87 (make, CI and conftest seed ROS_DOMAIN_ID there
# from the PID), the benchmarks 88..101 (bench/common.py), the demo 30..99.
TEST_DOMAIN_FIRST = 1
TEST_DOMAIN_COUNT = 87


def fresh_domain_id() -> int:
    """A DDS domain for one test: distinct per test within this process (87 in a row) and
    per process (from the process's ROS_DOMAIN_ID)."""
    base = int(os.environ.get("ROS_DOMAIN_ID", "1"))
    step = 7 * (next(_domain_counter) + 1)  # 7 and 87 are coprime: a full cycle
    return TEST_DOMAIN_FIRST + (base - TEST_DOMAIN_FIRST + step) % TEST_DOMAIN_COUNT


@contextmanager
def ros_context(domain_id: int | None = None):
    """A private rclpy Context (rclpy's own tests do the same), shut down afterwards."""
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id if domain_id is not None else fresh_domain_id())
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def spin_until(
    executor: SingleThreadedExecutor,
    condition: Callable[[], bool],
    timeout: float,
    step: float = 0.05,
) -> bool:
    """Spin until ``condition()`` holds or ``timeout`` s pass; True if it held."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=step)
    return condition()


def arrival_rate_hz(times) -> float:
    """Messages per second as a subscriber sees them: 1 / the median gap of the
    arrival times, s.  (A reliable reader delivers in order, so a sample lost once
    holds back the ones after it; such a burst shortens a first-to-last span.)"""
    return 1.0 / float(np.median(np.diff(np.asarray(times, dtype=float))))


@dataclass
class Diag:
    """One status of a /diagnostics message as it arrived."""

    wall: float  # monotonic s at arrival
    level: int
    values: dict[str, str]
    message: str = ""
    name: str = ""


class Observer(Node):
    """What the graph publishes, as one outside reader sees it (wall arrival, step).

    Subscribes to the states and /diagnostics always, to the thrusts, pushes,
    markers and plans on request (a thrust reader can matter: the MPC waits for
    ``wait_for_subscribers`` on its thrust writer), and with ``publishers`` also
    writes raw states, thrusts and pushes.  Deep readers where a writer can
    burst (diagnostics, plans, markers): a keep-last-10 reader that falls
    behind would overwrite what a test counts.
    """

    def __init__(
        self,
        name: str = "test_observer",
        *,
        thrusts: bool = True,
        pushes: bool = False,
        markers: bool = False,
        plans: bool = False,
        publishers: bool = False,
        dt: float = 0.04,
        **kwargs,
    ):
        super().__init__(name, **kwargs)
        self.dt_ns = round(dt * 1e9)
        self.states: list[tuple[float, int]] = []  # (wall time, step), in arrival order
        self.state_log: list[Odometry] = []  # every state message, in arrival order
        self.state_msgs: dict[int, Odometry] = {}  # step -> its (last) state message
        self.thrusts: list[Float64MultiArray] = []
        self.pushes: list[tuple[int, np.ndarray]] = []  # (step of the stamp, push)
        self.push_stamps_ns: list[int] = []  # the pushes' exact stamps, in arrival order
        self.markers: dict[int, MarkerArray] = {}  # step -> markers sent with that state
        self.marker_steps: list[int] = []  # the step of every marker array, in arrival order
        self.plans: dict[int, Path] = {}  # step of the state answered -> the plan
        self.sim_diag: list[Diag] = []
        self.mpc_diag: list[Diag] = []
        self.other_diag: list[Diag] = []
        deep = QoSProfile(depth=1000)
        self.create_subscription(Odometry, STATE_TOPIC, self._state, CONTROL_QOS)
        self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._diag, deep)
        if thrusts:
            self.create_subscription(
                Float64MultiArray, THRUST_TOPIC, self.thrusts.append, CONTROL_QOS
            )
        if pushes:
            self.create_subscription(TwistStamped, DISTURBANCE_TOPIC, self._push, CONTROL_QOS)
        if markers:
            self.create_subscription(MarkerArray, MARKER_TOPIC, self._markers, deep)
        if plans:
            self.create_subscription(Path, PLAN_TOPIC, self._plan, deep)
        if publishers:
            self.state_pub = self.create_publisher(Odometry, STATE_TOPIC, CONTROL_QOS)
            self.thrust_pub = self.create_publisher(Float64MultiArray, THRUST_TOPIC, CONTROL_QOS)
            self.push_pub = self.create_publisher(TwistStamped, DISTURBANCE_TOPIC, CONTROL_QOS)

    def step_of(self, stamp) -> int:
        return round(time_to_nanoseconds(stamp) / self.dt_ns)

    def _state(self, msg: Odometry) -> None:
        step = self.step_of(msg.header.stamp)
        self.states.append((time.monotonic(), step))
        self.state_log.append(msg)
        self.state_msgs[step] = msg

    def _push(self, msg: TwistStamped) -> None:
        self.pushes.append((self.step_of(msg.header.stamp), msg_to_disturbance(msg)))
        self.push_stamps_ns.append(time_to_nanoseconds(msg.header.stamp))

    def _markers(self, msg: MarkerArray) -> None:
        step = self.step_of(msg.markers[0].header.stamp)
        self.markers[step] = msg
        self.marker_steps.append(step)

    def _plan(self, msg: Path) -> None:
        self.plans[self.step_of(msg.header.stamp)] = msg

    def _diag(self, msg: DiagnosticArray) -> None:
        now = time.monotonic()
        for status in msg.status:
            node = status.name.rsplit("/", 1)[-1]
            target = {"simulator": self.sim_diag, "mpc": self.mpc_diag}.get(node, self.other_diag)
            target.append(
                Diag(
                    now,
                    diagnostic_level(status),
                    diagnostic_values(status),
                    status.message,
                    status.name,
                )
            )

    def steps_seen(self) -> set[int]:
        return {step for _, step in self.states}

    def state_steps(self) -> list[int]:
        """The states' steps in arrival order, a run's state 0 once: the simulator re-sends
        it until the first command comes (the start hand-shake, wait_for_controller)."""
        steps: list[int] = []
        for _, step in self.states:
            if not (step == 0 and steps and steps[-1] == 0):
                steps.append(step)
        return steps

    def last_step(self) -> int:
        return self.states[-1][1] if self.states else -1

    def has_state(self, step: int) -> bool:
        return step in self.state_msgs

    def answered(self, since: int = 0) -> list[int]:
        """Steps the MPC answered, from its diagnostics (index ``since`` on)."""
        return [int(d.values["step"]) for d in self.mpc_diag[since:] if "step" in d.values]

    def has_last(self, step: int) -> bool:
        """State ``step`` and the MPC's answer to it both arrived here.

        They come over different paths (simulator -> here, simulator -> MPC -> here),
        and a reliable sample lost once is repaired only later (CI once saw the
        answer to the last state while the state itself had not yet arrived here).
        """
        return step in self.answered() and self.has_state(step)
