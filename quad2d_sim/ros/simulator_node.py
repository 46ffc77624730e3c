"""``simulator`` node: integrates the quadrotor and publishes ``quad2d/state`` and ``/clock``.

A thin adapter: it declares the parameters (``quad2d_sim.simulator_params``),
reads ``quad2d/thrust`` and ``quad2d/disturbance``, runs the wall timers and
publishes the state, ``/clock``, markers and ``/diagnostics``.  When to step,
with which command and pushes, and the status are ``SimulatorStepper``'s
(``quad2d_sim/stepper.py``, whose docstring describes the realtime and
lockstep hand-shakes).
"""

from __future__ import annotations

import sys
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

from quad2d_msgs_util import (
    clock_msg,
    diagnostic_array,
    diagnostic_status,
    disturbance_values,
    msg_to_disturbance,
    msg_to_thrust,
    quadrotor_markers,
    state_to_odometry,
    time_to_nanoseconds,
)
from quad2d_sim.errors import InvalidInputError
from quad2d_sim.ros.common import (
    CLOCK_TOPIC,
    CONTROL_QOS,
    DEFAULT_QOS,
    DIAGNOSTICS_TOPIC,
    DISTURBANCE_TOPIC,
    MARKER_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
    ParameterSet,
    has_readers,
    loop_reader_qos,
    run_node,
)
from quad2d_sim.simulation import step_of_stamp
from quad2d_sim.simulator_params import build_simulator_config, simulator_param_specs
from quad2d_sim.stepper import SimulatorStepper


class SimulatorNode(Node):
    """The ROS side of a ``SimulatorStepper``: parameters, messages, timers, publishing."""

    def __init__(self, **kwargs):
        super().__init__("simulator", **kwargs)
        self._params = ParameterSet(
            self, simulator_param_specs(STATE_TOPIC), build_simulator_config, self._reconfigure
        )
        cfg = self._params.config
        self.state_pub = self.create_publisher(Odometry, STATE_TOPIC, CONTROL_QOS)
        self.clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, DEFAULT_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DEFAULT_QOS)
        self.marker_pub = self.create_publisher(MarkerArray, MARKER_TOPIC, DEFAULT_QOS)
        thrust_qos = loop_reader_qos(
            cfg["command_reliability"], cfg["mode"] == "lockstep", CONTROL_QOS.depth
        )
        self.thrust_sub = self.create_subscription(
            Float64MultiArray, THRUST_TOPIC, self._on_thrust, thrust_qos
        )
        self.disturbance_sub = self.create_subscription(
            TwistStamped, DISTURBANCE_TOPIC, self._on_disturbance, CONTROL_QOS
        )
        self.stepper = SimulatorStepper(cfg, self, log=self.get_logger())
        # lockstep steps on a guard condition (EventsExecutor refuses them: run_node)
        self._advance_gc = (
            self.create_guard_condition(self.stepper.advance) if self.stepper.lockstep else None
        )
        dt = cfg["params"].dt
        # Diagnostics also go out at 1 Hz of wall time (the diagnostic_updater
        # convention), so a late subscriber still learns the state, e.g. finished.
        self.create_timer(1.0, self.send_status)
        if self.stepper.lockstep:
            self.create_timer(0.02, self.stepper.lockstep_watchdog)
        else:
            self.create_timer(dt, self.stepper.realtime_tick)
        waits = f"{cfg['wait_for_subscribers']} subscriber(s) on {STATE_TOPIC}"
        if cfg["wait_for_controller"]:
            waits += f" and a publisher on {THRUST_TOPIC}"
            if not self.stepper.lockstep:
                waits += "; stepping starts with its first command"
        self.get_logger().info(
            f"simulator ready: {cfg['mode']}, dt {dt} s, steps {cfg['steps'] or 'unbounded'}, "
            f"run {self.stepper.run_id}; state 0 goes out with {waits}"
        )

    @property
    def core(self):
        """The stepper's ``SimulatorCore`` (state, counters, ground)."""
        return self.stepper.core

    @property
    def cfg(self) -> dict[str, Any]:
        return self._params.config

    def _reconfigure(self, cfg: dict[str, Any]) -> None:
        self.stepper.reconfigure(cfg)  # ParameterSet calls it for changes after __init__ only

    # -------------------------------------------------------------- inputs
    def _on_thrust(self, msg: Float64MultiArray) -> None:
        try:
            u = msg_to_thrust(msg)
        except InvalidInputError as exc:
            self.stepper.reject_command(exc)
            return
        if self.stepper.on_command(u):  # True in lockstep only
            self._advance_gc.trigger()

    def _on_disturbance(self, msg: TwistStamped) -> None:
        step = step_of_stamp(time_to_nanoseconds(msg.header.stamp), self.core.params.dt)
        read_error = None
        try:
            msg_to_disturbance(msg)  # refuses a non-finite field by its name
        except InvalidInputError as exc:
            read_error = exc
        if self.stepper.on_push(step, disturbance_values(msg), read_error):  # lockstep only
            self._advance_gc.trigger()

    # ------------------------------------------------- SimulatorPorts (out)
    def state_readers(self) -> int:
        return self.state_pub.get_subscription_count()

    def thrust_writers(self) -> int:
        return self.thrust_sub.get_publisher_count()

    def disturbance_writers(self) -> int:
        return self.disturbance_sub.get_publisher_count()

    def send_state(self, resend: bool) -> None:
        t = self.core.time
        odometry = state_to_odometry(self.core.state, t)
        if resend:
            self.state_pub.publish(odometry)
            return
        self.clock_pub.publish(clock_msg(t))
        self.state_pub.publish(odometry)
        if self.cfg["publish_markers"] and has_readers(self.marker_pub):
            self.marker_pub.publish(
                quadrotor_markers(self.core.state, self.stepper.applied, self.core.params, t)
            )
        if self.core.step_index % self.cfg["diagnostics_period"] == 0:
            self.send_status()

    def send_status(self) -> None:
        level, message, values = self.stepper.report()
        name = f"{self.get_namespace().rstrip('/')}/{self.get_name()}".lstrip("/")
        status = diagnostic_status(name, level, message, values, hardware_id="quad2d")
        self.diag_pub.publish(diagnostic_array([status], self.core.time))


def main(args: list[str] | None = None) -> int:
    return run_node(SimulatorNode, args, events_executor=uses_events_executor)


def uses_events_executor(node: SimulatorNode) -> bool:
    """Realtime with ``events_executor`` on (docs/reliability.md: the simulator's CPU)."""
    return bool(node.cfg["events_executor"]) and not node.stepper.lockstep


if __name__ == "__main__":
    sys.exit(main())
