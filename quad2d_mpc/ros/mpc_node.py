"""``mpc`` node: answers every ``quad2d/state`` with a ``quad2d/thrust`` command.

With ``reference:=topic`` it flies the trajectories of ``quad2d/trajectory``
(:mod:`quad2d_msgs_util.trajectory`); a bad one is refused with a WARN status
naming the reason, and the last good reference goes on.

Thin adapter around :class:`quad2d_mpc.tick.MPCTicker`: parameters in,
messages converted by :mod:`quad2d_msgs_util`, one ``on_state`` per state,
command, plan, reference and diagnostics out.  The state callback solves at
once (its reader keeps only the newest state); a state that waits for the
thrust readers to match is retried by a timer.
"""

from __future__ import annotations

import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry, Path
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import MultiDOFJointTrajectory

from quad2d_mpc.mpc import MPCMode
from quad2d_mpc.node_settings import build_ticker, mpc_param_specs
from quad2d_mpc.qp import budget_warning
from quad2d_mpc.reference import step_nanoseconds
from quad2d_mpc.ros.trajectory_topic import TRAJECTORY_QOS
from quad2d_mpc.tick import MPCTicker
from quad2d_msgs_util import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    diagnostic_array,
    diagnostic_status,
    msg_to_trajectory,
    odometry_to_state,
    states_to_path,
    thrust_to_msg,
    time_to_nanoseconds,
)
from quad2d_msgs_util.topics import TRAJECTORY_TOPIC
from quad2d_sim.errors import InvalidInputError
from quad2d_sim.ros.common import (
    CONTROL_QOS,
    DEFAULT_QOS,
    DIAGNOSTICS_TOPIC,
    PLAN_TOPIC,
    REFERENCE_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
    ParameterSet,
    enough_subscribers,
    has_readers,
    loop_reader_qos,
    run_node,
)

__all__ = ["MpcNode", "build_ticker", "main", "mpc_param_specs"]

# The state reader keeps one sample: the MPC answers the newest state.  States
# queued while the node was busy or still connecting (a burst of the backlog
# arrives when a running simulator matches late) would otherwise be answered one
# by one, each command for a state long gone.  Its reliability: loop_reader_qos.


# Parameters applied to the running controller instead of rebuilding it: the
# warm start, the plan a fallback shifts and the angle unwrapping carry on.
LIVE_PARAMETERS = frozenset({"qp_max_iterations", "prepare_next"})


class MpcNode(Node):
    """Subscribes ``quad2d/state``; publishes thrust, plan, reference and diagnostics."""

    def __init__(self, **kwargs):
        super().__init__("mpc", **kwargs)
        self._params = ParameterSet(self, mpc_param_specs(), build_ticker, self._reconfigure)
        self.ticker: MPCTicker = self._params.config
        self._applied_values = dict(self._params.values)
        self._pending: Odometry | None = None
        self.thrust_pub = self.create_publisher(Float64MultiArray, THRUST_TOPIC, CONTROL_QOS)
        self.plan_pub = self.create_publisher(Path, PLAN_TOPIC, DEFAULT_QOS)
        self.reference_pub = self.create_publisher(Path, REFERENCE_TOPIC, DEFAULT_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DEFAULT_QOS)
        self._last_command = None  # realtime: sent again for a re-sent state
        self._trajectory_wait_started: float | None = None  # monotonic s
        # Overwritten every tick (building a Path's PoseStamped messages costs more
        # than publishing them: docs/benchmarks.md).
        self._plan_msg, self._reference_msg = Path(), Path()
        values = self._params.values
        state_qos = loop_reader_qos(values["state_reliability"], values["lockstep"], 1)
        self.create_subscription(Odometry, STATE_TOPIC, self._on_state, state_qos)
        self.create_subscription(
            MultiDOFJointTrajectory, TRAJECTORY_TOPIC, self._on_trajectory, TRAJECTORY_QOS
        )
        # A command published before the simulator's subscription has matched
        # would be lost and stall a lockstep run: hold the state until then.  The
        # retry timer runs only while a state waits (a 50 Hz wake-up costs CPU).
        self._retry_timer = self.create_timer(0.02, self._retry_unmatched)
        self._retry_timer.cancel()
        self.get_logger().info(
            f"mpc ready: horizon {self.ticker.controller.config.horizon}, "
            f"{'lockstep' if self.ticker.lockstep else 'realtime'}, "
            f"solver {self.ticker.controller.config.qp_solver}"
        )
        self._warn_if_over_budget()

    def _warn_if_over_budget(self) -> None:
        """Realtime: say at once when the QP solver's measured tick cannot keep the budget."""
        ticker = self.ticker
        if ticker.lockstep or ticker.tick_budget is None:
            return
        warning = budget_warning(ticker.controller.config.qp_solver, ticker.tick_budget)
        if warning is not None:
            self.get_logger().warning(warning)

    def _reconfigure(self, ticker: MPCTicker) -> None:
        values = self._params.values
        changed = {k for k, v in values.items() if v != self._applied_values.get(k)}
        self._applied_values = dict(values)
        if changed <= LIVE_PARAMETERS:  # (nothing changed: nothing to rebuild)
            if "qp_max_iterations" in changed:
                self.ticker.controller.backend = ticker.controller.backend
                self.get_logger().info(
                    f"qp_max_iterations {values['qp_max_iterations']}: QP solver replaced, "
                    "warm start kept"
                )
            if "prepare_next" in changed:
                self.get_logger().info(f"prepare_next {values['prepare_next']}")
            return
        ticker.continue_from(self.ticker)
        self.ticker = ticker
        if "solver" in changed or "tick_budget_fraction" in changed:
            self._warn_if_over_budget()
        self.get_logger().info("parameters changed: controller rebuilt, warm start reset")

    def _on_state(self, msg: Odometry) -> None:
        # Solved here, not through a guard condition: the reader keeps only the
        # newest state (depth 1), and a second executor wake per tick costs time
        # (docs/benchmarks.md).
        self._pending = msg
        self._solve_pending()

    def _retry_unmatched(self) -> None:
        self._retry_timer.cancel()  # _solve_pending starts it again if still unmatched
        self._solve_pending()

    def _solve_pending(self) -> None:
        wanted = self._params.values["wait_for_subscribers"]
        if self._pending is None:
            return
        # the first answer of every run (a restarted simulator's state 0 too) waits for
        # its readers: a recorder started for the new run must not miss command 0
        first_of_run = self.ticker.counters.ticks == 0 or self.ticker.starts_new_run(
            time_to_nanoseconds(self._pending.header.stamp)
        )
        if not enough_subscribers(self.thrust_pub, wanted, not first_of_run):
            self._retry_timer.reset()
            return
        if self._waiting_for_trajectory():
            self._retry_timer.reset()
            return
        msg, self._pending = self._pending, None
        ticker = self.ticker
        stamp_ns = time_to_nanoseconds(msg.header.stamp)
        if ticker.is_duplicate(stamp_ns):
            ticker.counters.duplicates += 1
            # Realtime: a re-sent state (state 0, until the simulator has its first
            # command) gets the same command again; with a best-effort thrust reader
            # the first one may have been lost, and the simulator would wait forever.
            # Lockstep answers a stamp once (its reliable hand-shake counts extras).
            if not self._params.values["lockstep"] and self._last_command is not None:
                ticker.counters.repeated_answers += 1
                self.thrust_pub.publish(thrust_to_msg(self._last_command))
            return
        if ticker.is_late(stamp_ns):  # not answered: a newer state's command is out already
            ticker.counters.late_states += 1
            self._publish_diagnostics(
                stamp_ns,
                LEVEL_WARN,
                f"late state (step {ticker.step_of(stamp_ns)}, newest answered "
                f"{ticker.last_step}): not answered",
                self._counter_values(),
            )
            return
        try:
            if stamp_ns < 0:  # no reference step before sim time 0
                raise InvalidInputError(f"state stamp is negative ({stamp_ns} ns)")
            x = odometry_to_state(msg, theta_hint=ticker.theta_hint(ticker.step_of(stamp_ns)))
        except InvalidInputError as exc:
            ticker.counters.rejected_states += 1
            self.get_logger().error(f"state rejected, not solving: {exc}")
            self._publish_diagnostics(
                stamp_ns, LEVEL_ERROR, f"state rejected: {exc}", self._counter_values()
            )
            return
        tick = ticker.on_state(stamp_ns, x)
        if tick is None:
            return
        out = tick.output
        self._last_command = out.command
        self.thrust_pub.publish(thrust_to_msg(out.command))
        t0 = stamp_ns * 1e-9
        dt = ticker.controller.params.dt
        if not out.fallback and has_readers(self.plan_pub):
            self.plan_pub.publish(states_to_path(out.plan, t0, dt, into=self._plan_msg))
        if has_readers(self.reference_pub):
            self.reference_pub.publish(
                states_to_path(out.reference, t0, dt, into=self._reference_msg)
            )
        self._report(tick)
        if self._params.values["prepare_next"]:
            ticker.prepare_next()

    def _waiting_for_trajectory(self) -> bool:
        """Lockstep, reference topic: state 0 waits up to trajectory_wait s for the first
        trajectory (time stands still meanwhile, as the lockstep hand-shake's does)."""
        ticker = self.ticker
        topic = ticker.reference_input
        if topic is None or topic.received or not ticker.lockstep or ticker.counters.ticks > 0:
            return False
        wait = self._params.values["trajectory_wait"]
        if self._trajectory_wait_started is None:
            self._trajectory_wait_started = time.monotonic()
            if wait > 0.0:
                self.get_logger().info(f"waiting up to {wait} s for a trajectory")
        return time.monotonic() - self._trajectory_wait_started < wait

    def _on_trajectory(self, msg: MultiDOFJointTrajectory) -> None:
        ticker = self.ticker
        c = ticker.counters
        at = 0 if ticker.last_step is None else ticker.last_step
        stamp_ns = int(step_nanoseconds(at, ticker.controller.params.dt))
        about = {
            "trajectory_stamp_ns": time_to_nanoseconds(msg.header.stamp),
            "trajectory_points": len(msg.points),
            "trajectory_frame": msg.header.frame_id,
        }
        if ticker.reference_input is None:
            message = f"trajectory ignored: reference is {self._params.values['reference']}"
            self.get_logger().warning(message)
            self._publish_diagnostics(stamp_ns, LEVEL_WARN, message, about)
            return
        try:
            hint = ticker.theta_hint(0 if ticker.last_step is None else ticker.last_step + 1)
            trajectory, start_ns = msg_to_trajectory(msg, theta_hint=hint)
            step = ticker.reference_input.offer(trajectory, start_ns, at)
        except Exception as exc:  # noqa: BLE001 - no message may stop the MPC
            c.trajectories_refused += 1
            level = LEVEL_WARN if isinstance(exc, InvalidInputError) else LEVEL_ERROR
            message = f"trajectory refused: {exc}"
            self.get_logger().warning(
                f"{message}; the last good reference goes on", throttle_duration_sec=1.0
            )
            self._publish_diagnostics(stamp_ns, level, message, {**about, **self._counter_values()})
            return
        c.trajectories_accepted += 1
        start = "the next tick" if step is None else f"step {step}"
        message = f"trajectory accepted: {len(trajectory)} points, from {start}"
        self.get_logger().info(message, throttle_duration_sec=1.0)
        values = {**about, "trajectory_start_step": -1 if step is None else step}
        self._publish_diagnostics(stamp_ns, LEVEL_OK, message, {**values, **self._counter_values()})

    def _counter_values(self) -> dict:
        c = self.ticker.counters
        return {
            "deadline_misses": c.deadline_misses,
            "fallbacks": c.fallbacks,
            "not_converged": c.not_converged,
            "time_jumps": c.time_jumps,
            "rejected_states": c.rejected_states,
            "duplicate_states": c.duplicates,
            "late_states": c.late_states,
            "repeated_answers": c.repeated_answers,
            "recovery_starts": c.recovery_starts,
            "recovery_wins": c.recovery_wins,
            "prepared_answers": c.prepared_answers,
            "trajectories_accepted": c.trajectories_accepted,
            "trajectories_refused": c.trajectories_refused,
            "ticks": c.ticks,
        }

    def _report(self, tick) -> None:
        out, r = tick.output, tick.output.result
        if out.fallback:
            level, message = LEVEL_ERROR, f"fallback command: {out.reason}"
        elif tick.deadline_missed:
            level, message = LEVEL_WARN, "deadline missed"
        elif not r.converged and self.ticker.controller.config.mode is MPCMode.SQP:
            level, message = LEVEL_WARN, f"SQP {r.status.value}, best iterate used"
        elif tick.time_jump and tick.step == 0:
            level, message = LEVEL_OK, "a new run from step 0: converged, warm start reset"
        elif tick.time_jump:
            level, message = LEVEL_WARN, "time jumped backwards: warm start reset"
        else:
            level, message = LEVEL_OK, "converged"
        values = {
            "step": tick.step,
            "state_stamp_ns": tick.stamp_ns,
            "solve_time_ms": out.solve_time * 1e3,
            "sqp_iterations": r.iterations,
            "recovery_start": out.recovery_start,
            "prepared": out.prepared,
            "prepare_time_ms": out.prepare_time * 1e3,
            "prepare_iterations": out.prepare_iterations,
            "sqp_status": r.status.value,
            "qp_status": r.qp_status,
            "cost": r.cost,
            "violation": r.violation,
            "stationarity": r.stationarity,
            "u1": float(out.command[0]),
            "u2": float(out.command[1]),
            "budget_ms": (self.ticker.tick_budget or 0.0) * 1e3,
            "solver": self.ticker.controller.config.qp_solver,
            **self._counter_values(),
        }
        values["qp_solver_fallbacks"] = self.ticker.controller.backend.fallbacks
        self._publish_diagnostics(tick.stamp_ns, level, message, values)

    def _publish_diagnostics(self, stamp_ns: int, level: int, message: str, values: dict) -> None:
        name = f"{self.get_namespace().rstrip('/')}/{self.get_name()}".lstrip("/")
        status = diagnostic_status(name, level, message, values, hardware_id="quad2d")
        self.diag_pub.publish(diagnostic_array([status], max(stamp_ns, 0) * 1e-9))


def main(args: list[str] | None = None) -> int:
    return run_node(
        MpcNode, args, events_executor=lambda node: node.get_parameter("events_executor").value
    )


if __name__ == "__main__":
    sys.exit(main())
