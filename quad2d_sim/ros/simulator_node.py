"""``simulator`` node: integrates the quadrotor and publishes ``quad2d/state`` and ``/clock``.

Modes (read-only parameter ``mode``):

* ``realtime``: a wall-clock timer steps every ``dt`` with a zero-order hold of
  the latest valid command (hover thrust until the first one arrives); ticks
  without a fresh command are counted as stale.
* ``lockstep``: state k is published, then the simulator waits for the
  command answering it (the first valid thrust message after state k) and,
  when ``lockstep_disturbance_period`` P > 0 and k % P == 0, for the
  disturbance stamped k dt; only then does it step, apply that push and
  publish state k+1.  An unanswered state is re-sent every
  ``lockstep_resend_period`` s (the MPC answers a stamp only once).  A run
  is therefore reproducible exactly, however fast the controller is.

In both modes a push stamped k dt is applied right after the step from k to
k + 1; one that arrives later is applied after the next step and counted
(``late_disturbances``), one stamped ahead waits for its step.

In both modes nothing happens until the state topic has
``wait_for_subscribers`` matched subscribers (default 1, 0 = start at once)
and, with ``wait_for_controller`` (default off, so a bare simulator runs on
its own), until a thrust publisher has matched the simulator's thrust
subscription: then state 0 goes out.  Matching is asymmetric in DDS (the
simulator can see the MPC's reader before the MPC sees the simulator's
writer), so with ``wait_for_controller`` a realtime simulator also re-sends
state 0 every ``start_resend_period`` s and steps only once the first valid
command has arrived (lockstep waits for it anyway): no discovery order
loses the start of a run.

With ``ground_enabled`` (off by default) the core keeps the quadrotor above
``ground_height`` and counts touchdowns and crashes (docs/ground.md); a crash
makes the status ERROR for the rest of the run, and with ``after_crash``
``stop`` the simulator stops stepping as if its ``steps`` were done
(``finished`` and ``stopped_by_crash`` in /diagnostics).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

from quad2d_msgs_util import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    clock_msg,
    diagnostic_array,
    diagnostic_status,
    msg_to_disturbance,
    msg_to_thrust,
    quadrotor_markers,
    state_to_odometry,
    time_to_nanoseconds,
)
from quad2d_sim.errors import InvalidInputError, InvalidParameterError
from quad2d_sim.ground import AFTER_CRASH, CrashedError, GroundConfig
from quad2d_sim.model import PY, STATE_DIM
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
    ParamSpec,
    model_param_specs,
    params_from,
    run_node,
    wait_for_subscribers_spec,
)
from quad2d_sim.simulation import SimulatorCore, step_of_stamp, validate_disturbance

# A push stamped further ahead of the state than this (sim time) is refused:
# nothing waits that long, and a wall-clock stamp would never come due.
MAX_PUSH_LEAD_S = 10.0
# Re-sent pushes are recognised for this many steps after their stamp.
PUSH_MEMORY_STEPS = 1000


def simulator_param_specs() -> list[ParamSpec]:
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
        wait_for_subscribers_spec(
            STATE_TOPIC, "publish state 0 and start", read_only=False, low=0
        ),
        ParamSpec(
            "wait_for_controller",
            False,
            "publish state 0 only once a thrust publisher has matched, and (realtime) "
            "step only once its first command has arrived",
            read_only=True,
        ),
        ParamSpec(
            "start_resend_period",
            0.1,
            "wait_for_controller: re-send state 0 until the first command, every, s",
            1e-3,
            3600.0,
        ),
        ParamSpec("publish_markers", True, "publish quad2d/markers (body, rotors, thrusts)"),
        ParamSpec("diagnostics_period", 25, "steps between diagnostics messages", 1, 10**6),
        *ground_param_specs(),
    ]


# ROS parameter -> GroundConfig field (quad2d_sim.ground).
GROUND_PARAMS = {
    "ground_enabled": "enabled",
    "ground_height": "ground_height",
    "crash_speed": "crash_speed",
    "crash_tilt": "crash_tilt",
    "ground_friction": "friction",
    "after_crash": "after_crash",
}


def ground_param_specs() -> list[ParamSpec]:
    """The ground model's parameters (off by default: the plain Euler model of design §1)."""
    d = GroundConfig()
    return [
        ParamSpec(
            "ground_enabled",
            d.enabled,
            "a ground at ground_height: no penetration, touchdowns, crashes",
            read_only=True,
        ),
        ParamSpec("ground_height", d.ground_height, "ground level, m", -1e6, 1e6, read_only=True),
        ParamSpec(
            "crash_speed", d.crash_speed, "a touchdown faster than this crashes, m/s", 1e-6, 1e3
        ),
        ParamSpec(
            "crash_tilt",
            d.crash_tilt,
            "on the ground tilted past this (|theta| wrapped to (-pi, pi]) crashes, rad",
            1e-6,
            math.pi,
        ),
        ParamSpec(
            "ground_friction", d.friction, "Coulomb friction of the contact on vx, omega", 0.0, 1e3
        ),
        ParamSpec(
            "after_crash",
            d.after_crash,
            "stop (stepping stops, like finished) or continue",
            choices=AFTER_CRASH,
            read_only=True,
        ),
    ]


def ground_from(values: dict[str, Any]) -> GroundConfig:
    """The GroundConfig of a node's parameter values; errors name the ROS parameter."""
    try:
        return GroundConfig(**{field: values[name] for name, field in GROUND_PARAMS.items()})
    except InvalidParameterError as exc:
        name = next(n for n, f in GROUND_PARAMS.items() if f == exc.field)
        raise InvalidParameterError(name, str(exc).split(": ", 1)[-1]) from None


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


class SimulatorNode(Node):
    def __init__(self, **kwargs):
        super().__init__("simulator", **kwargs)
        self._params = ParameterSet(
            self, simulator_param_specs(), build_simulator_config, self._reconfigure
        )
        cfg = self._params.config
        self.core = SimulatorCore(
            cfg["params"], np.array(cfg["initial_state"]), ground=cfg["ground"]
        )
        self.lockstep = cfg["mode"] == "lockstep"
        self.held_command = np.full(2, cfg["params"].hover_thrust)
        self.fresh_command = False
        self.stale_ticks = 0
        self.last_stale_step = -1
        self.unexpected_commands = 0
        self.resent_states = 0
        self.finished = False
        self._last_command_wall = time.monotonic()
        self._pushes: dict[int, np.ndarray] = {}  # stamped step -> push (summed), not yet applied
        self._received_pushes: set[tuple[int, bytes]] = set()  # (stamped step, values)
        self._refused_push_steps: set[int] = set()
        self.late_disturbances = 0  # pushes applied after a later step than their stamp
        self._awaiting: bool = False  # lockstep: a state is out, its answer not yet in
        self._answer: np.ndarray | None = None
        self._sent_at = 0.0
        self._last_level = LEVEL_OK

        self.state_pub = self.create_publisher(Odometry, STATE_TOPIC, CONTROL_QOS)
        self.clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, DEFAULT_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DEFAULT_QOS)
        self.marker_pub = self.create_publisher(MarkerArray, MARKER_TOPIC, DEFAULT_QOS)
        self._applied = np.full(2, cfg["params"].hover_thrust)  # the last command stepped with
        self.thrust_sub = self.create_subscription(
            Float64MultiArray, THRUST_TOPIC, self._on_thrust, CONTROL_QOS
        )
        self.create_subscription(TwistStamped, DISTURBANCE_TOPIC, self._on_disturbance, CONTROL_QOS)
        self._advance_gc = self.create_guard_condition(self._advance)
        dt = cfg["params"].dt
        self.started = False  # state 0 is out
        self.commanded = False  # a valid command has arrived since the start
        self._start_wall = 0.0  # monotonic s, and the sim time then, for the real-time factor
        self._start_sim_time = 0.0
        self._finish_wall = 0.0
        # Diagnostics also go out at 1 Hz of wall time (the diagnostic_updater
        # convention), so a late subscriber still learns the state, e.g. finished.
        self.create_timer(1.0, self._publish_diagnostics)
        if self.lockstep:
            self.create_timer(0.02, self._lockstep_watchdog)
        else:
            self.create_timer(dt, self._realtime_tick)
        self.get_logger().info(
            f"simulator ready: {cfg['mode']}, dt {dt} s, steps {cfg['steps'] or 'unbounded'}"
        )

    # ---------------------------------------------------------------- params
    def _reconfigure(self, cfg: dict[str, Any]) -> None:
        self.core.params = cfg["params"]
        self.core.ground = cfg["ground"]  # only the crash limits and friction may change

    @property
    def cfg(self) -> dict[str, Any]:
        return self._params.config

    # -------------------------------------------------------------- inputs
    def _on_thrust(self, msg: Float64MultiArray) -> None:
        try:
            u = msg_to_thrust(msg)
        except InvalidInputError as exc:
            self.core.counters.rejected_commands += 1
            self.get_logger().warn(f"thrust command rejected, last valid one kept: {exc}")
            return
        self._last_command_wall = time.monotonic()
        if self.started and not self.commanded:
            self.commanded = True
            if self.cfg["wait_for_controller"]:
                self._start_wall = self._last_command_wall  # stepping starts now
        if self.lockstep:
            if self._awaiting and self._answer is None:
                self._answer = u
                self._advance_gc.trigger()
            else:
                self.unexpected_commands += 1
            return
        self.held_command = u
        self.fresh_command = True

    def _on_disturbance(self, msg: TwistStamped) -> None:
        step = step_of_stamp(time_to_nanoseconds(msg.header.stamp), self.core.params.dt)
        raw = (msg.twist.linear.x, msg.twist.linear.y, msg.twist.angular.z)
        key = (step, np.array(raw, dtype=float).tobytes())
        if key in self._received_pushes:
            return  # the same push again (re-sent for a re-sent state): taken, or refused, once
        self._received_pushes.add(key)
        try:
            push = validate_disturbance(msg_to_disturbance(msg), self.cfg["max_push"])
            lead = step - self.core.step_index
            if lead * self.core.params.dt > MAX_PUSH_LEAD_S:
                raise InvalidInputError(
                    f"push stamped {lead} steps ahead of the state (more than "
                    f"{MAX_PUSH_LEAD_S:g} s of sim time: a wall-clock stamp?)"
                )
        except InvalidInputError as exc:
            self.core.counters.rejected_disturbances += 1
            self.get_logger().warn(f"disturbance rejected: {exc}")
            self._refused_push_steps.add(step)  # it came: the hand-shake need not wait
            self._trigger_advance()
            return
        if step in self._pushes:
            self._pushes[step] = self._pushes[step] + push
        else:
            self._pushes[step] = push
        self._forget_old_pushes()
        self._trigger_advance()

    def _trigger_advance(self) -> None:
        if self.lockstep:
            self._advance_gc.trigger()

    def _forget_old_pushes(self) -> None:
        """Re-send bookkeeping only for recent stamps (bounded memory on long runs)."""
        oldest = self.core.step_index - PUSH_MEMORY_STEPS
        if len(self._received_pushes) > 64:
            self._received_pushes = {k for k in self._received_pushes if k[0] >= oldest}
            self._refused_push_steps = {k for k in self._refused_push_steps if k >= oldest}

    # ------------------------------------------------------------- stepping
    def _done(self) -> bool:
        if self.core.stopped:
            return True  # crashed, after_crash stop
        return self.cfg["steps"] > 0 and self.core.step_index >= self.cfg["steps"]

    def _due_pushes(self) -> list[np.ndarray]:
        """The pushes to apply after the step from k to k + 1: those stamped k dt, and
        late ones stamped earlier (applied now, counted); later stamps wait for their step."""
        k = self.core.step_index
        due = sorted(step for step in self._pushes if step <= k)
        late = [step for step in due if step < k]
        if late:
            self.late_disturbances += len(late)
            self.get_logger().warn(
                f"push stamped for step(s) {late} arrived after them: applied after step {k}"
            )
        return [self._pushes.pop(step) for step in due]

    def _step_and_publish(self, u: np.ndarray, pushes: list[np.ndarray]) -> None:
        crashes = self.core.counters.crashes
        self.core.step(u)  # validated already; saturation counted in the core
        self._applied, _ = self.core.saturate(u)
        for push in pushes:
            # Checked against max_push on arrival (the bound may have changed since,
            # and two pushes for one step add up); the core still refuses a push
            # that would make the state non-finite, or comes after a crash that
            # stopped it (counted there).
            try:
                self.core.apply_disturbance(push)
            except (InvalidInputError, CrashedError) as exc:
                self.get_logger().warn(f"disturbance not applied: {exc}")
        crashed = self.core.counters.crashes > crashes
        if crashed:
            self.get_logger().error(
                f"crash at step {self.core.step_index}: {self.core.ground_state.last_crash_reason}"
                + ("; stepping stops (after_crash stop)" if self.core.stopped else "")
            )
        self._publish_state()
        if not self._finish_if_done() and crashed:
            self._publish_diagnostics(force=True)  # ERROR goes out with the crash

    def _finish_if_done(self) -> bool:
        """Stop stepping once ``steps`` are done (also when ``steps`` was lowered
        below the current step at run time); True when finished."""
        if not self.finished and self._done():
            self.finished = True
            self._finish_wall = time.monotonic()
            if not self.core.stopped:  # a crash that stops it was logged as an error
                self.get_logger().info(f"finished: {self.core.step_index} steps, stepping stops")
            self._publish_diagnostics(force=True)
        return self.finished

    def _publish_state(self) -> None:
        t = self.core.time
        self.clock_pub.publish(clock_msg(t))
        self.state_pub.publish(state_to_odometry(self.core.state, t))
        self._sent_at = time.monotonic()
        if self.cfg["publish_markers"]:
            self.marker_pub.publish(
                quadrotor_markers(self.core.state, self._applied, self.core.params, t)
            )
        if self.core.step_index % self.cfg["diagnostics_period"] == 0:
            self._publish_diagnostics()

    def _subscribers_ready(self) -> bool:
        """State 0 may go out: its readers (and, if asked for, a controller) are matched."""
        if self.state_pub.get_subscription_count() < self.cfg["wait_for_subscribers"]:
            return False
        return not self.cfg["wait_for_controller"] or self.thrust_sub.get_publisher_count() > 0

    def _waiting_for_first_command(self) -> bool:
        """Realtime with wait_for_controller: state 0 is out, no command has answered it."""
        return self.cfg["wait_for_controller"] and not self.commanded

    def _mark_started(self) -> None:
        self.started = True
        self._last_command_wall = self._start_wall = time.monotonic()
        self._start_sim_time = self.core.time

    def real_time_factor(self) -> float:
        """Sim time stepped per wall second since the start (nan before it).

        1 in realtime while the wall timer keeps up; below 1 when the machine
        is too loaded for 1/dt (rcl's timer skips periods that are already
        past, as Gazebo runs at a factor below 1, instead of catching up).
        In lockstep: how much faster (or slower) than real time the loop runs.
        Frozen when the run finishes.
        """
        end = self._finish_wall if self.finished else time.monotonic()
        wall = end - self._start_wall
        if not self.started or wall <= 0.0:
            return math.nan
        return (self.core.time - self._start_sim_time) / wall

    def _realtime_tick(self) -> None:
        if not self.started:
            if self._subscribers_ready():
                self._mark_started()
                self._publish_state()
            return
        if self._finish_if_done():
            return
        if self._waiting_for_first_command():
            if time.monotonic() - self._sent_at >= self.cfg["start_resend_period"]:
                self._resend_state()
            return
        if not self.fresh_command:
            self.stale_ticks += 1
            self.last_stale_step = self.core.step_index
        self.fresh_command = False
        self._step_and_publish(self.held_command, self._due_pushes())
        self._check_command_age()  # WARN / ERROR / OK go out when the level changes

    def _lockstep_watchdog(self) -> None:
        if self.finished:
            return
        if not self._awaiting:
            if self._subscribers_ready():
                self._awaiting = True
                self._mark_started()
                self._publish_state()
            return
        if time.monotonic() - self._sent_at > self.cfg["lockstep_resend_period"]:
            self._resend_state()
        self._check_command_age()

    def _resend_state(self) -> None:
        """The unanswered state again (the MPC answers a stamp once; a reader that
        matched late gets it now instead of at the writer's next heartbeat)."""
        self.state_pub.publish(state_to_odometry(self.core.state, self.core.time))
        self._sent_at = time.monotonic()
        self.resent_states += 1

    def _advance(self) -> None:
        if not self._awaiting or self._answer is None or self._finish_if_done():
            return
        k = self.core.step_index
        period = self.cfg["lockstep_disturbance_period"]
        arrived = k in self._pushes or k in self._refused_push_steps
        if period > 0 and k % period == 0 and not arrived:
            return  # the push for this step is still on its way
        u, self._answer = self._answer, None
        # The new state (also the last one, when finished) awaits its answer.
        self._step_and_publish(u, self._due_pushes())

    # --------------------------------------------------------- diagnostics
    def _awaited_push(self) -> int | None:
        """Lockstep: the step whose push the simulator waits for (its command is in), or None."""
        if self.lockstep and self._awaiting and self._answer is not None and not self.finished:
            return self.core.step_index
        return None

    def _status(self, age: float) -> tuple[int, str]:
        """Level and message: a crash is ERROR, whatever else holds; it leads the message."""
        level, message = self._flight_status(age)
        g = self.core.ground_state
        if not g.crashed:
            return level, message
        first = f"crashed at step {g.crash_step}: {g.crash_reason}"
        n = self.core.counters.crashes
        if n > 1:
            first = f"{n} crashes; first {first}"
        if self.core.stopped:
            return LEVEL_ERROR, f"{first}; stepping stopped after {self.core.step_index} steps"
        return LEVEL_ERROR, f"{first}; {message}"

    def _flight_status(self, age: float) -> tuple[int, str]:
        """Level and message: by the seconds since the last valid command, or the push awaited."""
        if self.finished:
            return LEVEL_OK, f"finished after {self.core.step_index} steps"
        if not self.started:
            return LEVEL_OK, "waiting for subscribers" + (
                " and a controller" if self.cfg["wait_for_controller"] else ""
            )
        if not self.lockstep and self._waiting_for_first_command():
            # the hand-shake waits by design: WARN (not ERROR) once it takes long
            level = LEVEL_WARN if age > self.cfg["command_warn_timeout"] else LEVEL_OK
            return level, f"state 0 out, waiting {age:.2f} s for the controller's first command"
        push_step = self._awaited_push()
        if push_step is not None:
            # The hand-shake waits for the disturbance node by design: WARN, naming it.
            if age > self.cfg["command_warn_timeout"]:
                stamp = push_step * self.core.params.dt
                return LEVEL_WARN, (
                    f"command in; waiting {age:.2f} s for the push stamped {stamp:.3f} s "
                    f"(lockstep_disturbance_period {self.cfg['lockstep_disturbance_period']})"
                )
            return LEVEL_OK, "stepping"
        if age > self.cfg["command_error_timeout"]:
            return LEVEL_ERROR, f"no valid command for {age:.2f} s"
        if age > self.cfg["command_warn_timeout"]:
            return LEVEL_WARN, f"no valid command for {age:.2f} s"
        return LEVEL_OK, "stepping"

    def _check_command_age(self) -> None:
        level, _ = self._status(time.monotonic() - self._last_command_wall)
        if level != self._last_level:
            self._publish_diagnostics(force=True)

    def _publish_diagnostics(self, force: bool = False) -> None:
        age = time.monotonic() - self._last_command_wall if self.started else 0.0
        level, message = self._status(age)
        self._last_level = level
        push_step = self._awaited_push()
        c = self.core.counters
        values = {
            "mode": self.cfg["mode"],
            "step": self.core.step_index,
            "sim_time_s": self.core.time,
            "real_time_factor": self.real_time_factor(),
            "stale_ticks": self.stale_ticks,
            "last_stale_step": self.last_stale_step,
            "clamped_commands": c.clamped_commands,
            "rejected_commands": c.rejected_commands,
            "unexpected_commands": self.unexpected_commands,
            "resent_states": self.resent_states,
            "started": self.started,
            "disturbances_applied": c.disturbances_applied,
            "rejected_disturbances": c.rejected_disturbances,
            "late_disturbances": self.late_disturbances,
            "seconds_since_command": age,
            "awaited_push_step": -1 if push_step is None else push_step,
            "finished": self.finished,
            **self._ground_values(),
            # the model this run steps, so a bag's reader needs no copy of our defaults
            **{f"model.{k}": v for k, v in asdict(self.core.params).items()},
        }
        name = f"{self.get_namespace().rstrip('/')}/{self.get_name()}".lstrip("/")
        status = diagnostic_status(name, level, message, values, hardware_id="quad2d")
        self.diag_pub.publish(diagnostic_array([status], self.core.time))

    def _ground_values(self) -> dict[str, Any]:
        """Touchdowns, crashes and the ground model (``ground.<field>``) for /diagnostics."""
        c, g = self.core.counters, self.core.ground_state
        return {
            "touchdowns": c.touchdowns,
            "crashes": c.crashes,
            "crashed": g.crashed,
            "crash_step": g.crash_step,
            "crash_reason": g.crash_reason,
            "stopped_by_crash": self.core.stopped,
            "touching_ground": g.touching,
            "last_touchdown_speed": g.last_touchdown_speed,
            "max_touchdown_speed": g.max_touchdown_speed,
            **{f"ground.{k}": v for k, v in asdict(self.core.ground).items()},
        }


def main(args: list[str] | None = None) -> int:
    return run_node(SimulatorNode, args)


if __name__ == "__main__":
    sys.exit(main())
