"""The simulator's logic without ROS: hand-shakes, holds, pushes and status.

``SimulatorStepper`` owns a ``SimulatorCore`` and decides when to step it, with
which command and which pushes, and what the status is.  The simulator node
(``quad2d_sim.ros.simulator_node``) only converts messages, runs the timers
and publishes; it reaches the stepper through four calls (``on_command``,
``on_push``, ``realtime_tick`` / ``lockstep_watchdog``, ``advance``) and the
stepper reaches the node back through ``SimulatorPorts``.

Modes (``mode``):

* ``realtime``: every ``dt`` of wall time (the node's timer) one step with a
  zero-order hold of the latest valid command (hover thrust until the first
  one arrives); ticks without a fresh command are counted as stale.
* ``lockstep``: state k is sent, then the stepper waits for the command
  answering it (the first valid command after state k) and, when
  ``lockstep_disturbance_period`` P > 0 and k % P == 0, for the push stamped
  k dt; only then does it step, apply that push and send state k+1.  An
  unanswered state is re-sent every ``lockstep_resend_period`` s.

In both modes a push stamped k dt is applied right after the step from k to
k + 1; one that arrives later is applied after the next step and counted
(``late_disturbances``), one stamped ahead waits for its step.  Nothing is
sent until the ports report ``wait_for_subscribers`` state readers and (with
``wait_for_controller``, the default) a thrust writer; a realtime run with
``wait_for_controller`` then re-sends state 0 every ``start_resend_period``
s and steps only once the first valid command has arrived and, while a
disturbance writer is matched, the push stamped 0 too (at most
``start_push_timeout`` s after that command): no discovery order loses the
start of a run.  Waiting for the first command is the start, not a fault: the
status stays OK for ``start_warn_timeout`` s, then goes WARN naming what is
missing.  Two controllers on one graph (more than one matched thrust writer
while more than ``EXTRA_COMMANDS_RATIO`` commands arrive per step) are logged
once and make the status WARN while they last; a second writer alone is not
enough, since a killed controller's writer stays matched until its DDS lease
runs out.

``run_id`` names this simulator run in every status (a random hex string), so a
report can tell the runs of a bag apart.

With ``ground_enabled`` the core keeps the quadrotor above ``ground_height``
and counts touchdowns and crashes (docs/ground.md); a crash makes the status
ERROR for the rest of the run, and with ``after_crash`` ``stop`` stepping
stops as if ``steps`` were done (``finished`` and ``stopped_by_crash``).
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict
from typing import Any, Protocol

import numpy as np

from quad2d_sim.errors import InvalidInputError
from quad2d_sim.ground import CrashedError
from quad2d_sim.simulation import SimulatorCore, validate_disturbance

__all__ = [
    "LEVEL_ERROR",
    "LEVEL_OK",
    "LEVEL_WARN",
    "MAX_PUSH_LEAD_S",
    "PUSH_MEMORY_STEPS",
    "SimulatorPorts",
    "SimulatorStepper",
]

# Status levels, the values of diagnostic_msgs/DiagnosticStatus (OK, WARN, ERROR).
LEVEL_OK, LEVEL_WARN, LEVEL_ERROR = 0, 1, 2
# A push stamped further ahead of the state than this (sim time) is refused:
# nothing waits that long, and a wall-clock stamp would never come due.
MAX_PUSH_LEAD_S = 10.0
# Re-sent pushes are recognised for this many steps after their stamp.
PUSH_MEMORY_STEPS = 1000
# Two controllers: with a second thrust writer matched, more commands per step than
# this over at least CONTROLLER_WINDOW_STEPS steps after step 0 (one controller sends
# one per state; two that each skip a state now and then, under load, still send more).
EXTRA_COMMANDS_RATIO = 1.25
CONTROLLER_WINDOW_STEPS = 10


class SimulatorPorts(Protocol):
    """What the stepper needs from the node that carries it."""

    def state_readers(self) -> int:
        """Matched readers of the state topic."""

    def thrust_writers(self) -> int:
        """Matched writers of the thrust topic."""

    def disturbance_writers(self) -> int:
        """Matched writers of the disturbance topic."""

    def send_state(self, resend: bool) -> None:
        """Publish the core's current state (``resend``: the same state again)."""

    def send_status(self) -> None:
        """Publish the status now (its level changed, or the run finished or crashed)."""


class SimulatorStepper:
    """Steps a ``SimulatorCore`` by the hand-shake of ``config["mode"]``.

    Args:
        config: the simulator configuration (``quad2d_sim.simulator_params``);
            ``reconfigure`` replaces it at run time.
        ports: the node side (matched counts, publishing).
        log: where warnings and errors go (a ``logging.Logger`` or rclpy's logger).
        clock: monotonic wall time, s (``time.monotonic``; a test passes its own).
    """

    def __init__(
        self,
        config: dict[str, Any],
        ports: SimulatorPorts,
        log: Any = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.config = config
        self.ports = ports
        self.log = log if log is not None else logging.getLogger("quad2d.simulator")
        self.clock = clock
        hover = np.full(2, config["params"].hover_thrust)
        self.core = SimulatorCore(
            config["params"], np.array(config["initial_state"]), ground=config["ground"]
        )
        self.lockstep = config["mode"] == "lockstep"
        self.held_command = hover.copy()  # realtime: the command every step holds
        self.fresh_command = False  # realtime: a command came since the last step
        self.applied = hover.copy()  # the last command stepped with (after saturation)
        self.stale_ticks = 0
        self.last_stale_step = -1
        # realtime: commands replaced by a newer one before any step held them (two
        # in one period: the thrust has no stamp, so one of them was late, or bunched)
        self.superseded_commands = 0
        self.unexpected_commands = 0
        self.resent_states = 0
        self.late_disturbances = 0  # pushes applied after a later step than their stamp
        self.run_id = uuid.uuid4().hex[:12]
        self.started = False  # state 0 is out
        self.commanded = False  # a valid command has arrived since the start
        self.stepping = False  # realtime: the start hand-shake is over
        self.thrust_writer_count = 0  # matched thrust writers at the last look
        self.max_thrust_writers = 0
        self.valid_commands = 0
        self._window = (0, 0)  # (valid commands, step) where the commands-per-step window began
        self._extra_commands = False  # the last window had more than one controller sends
        self.two_controllers = False  # now: a second writer that sends
        self.second_controller = False  # latched: two controllers were seen in this run
        self.finished = False
        self.awaiting = False  # lockstep: a state is out, its answer not yet in
        self.answer: np.ndarray | None = None  # lockstep: the command for the state out
        self.pushes: dict[int, np.ndarray] = {}  # stamped step -> push (summed), not applied
        self._received_pushes: set[tuple[int, bytes]] = set()  # (stamped step, raw values)
        self._refused_push_steps: set[int] = set()
        now = clock()
        self._created = now  # for start_warn_timeout before state 0 is out
        self._first_command_wall = math.nan
        self.last_command_wall = now
        self._sent_at = 0.0
        self._start_wall = 0.0  # wall time and sim time at the start, for the real-time factor
        self._start_sim_time = 0.0
        self._finish_wall = 0.0
        self._last_level = LEVEL_OK

    def reconfigure(self, config: dict[str, Any]) -> None:
        """Take a changed configuration (only the parameters that are not read-only change)."""
        self.config = config
        self.core.params = config["params"]
        self.core.ground = config["ground"]  # only the crash limits and friction may change

    # -------------------------------------------------------------- inputs
    def reject_command(self, error: InvalidInputError) -> None:
        """A command that could not be read: counted, the last valid one kept."""
        self.core.counters.rejected_commands += 1
        self.log.warning(f"thrust command rejected, last valid one kept: {error}")

    def on_command(self, u: np.ndarray) -> bool:
        """A valid command ``u = [u1, u2]`` (N), shape (2,); True when lockstep may step now."""
        self.last_command_wall = self.clock()
        self.valid_commands += 1
        if self.started and not self.commanded:
            self.commanded = True
            self._first_command_wall = self.last_command_wall
        if self.lockstep:
            if self.awaiting and self.answer is None:
                self.answer = np.array(u, dtype=float)
                return True
            self.unexpected_commands += 1
            return False
        self.superseded_commands += int(self.fresh_command)
        self.held_command = np.array(u, dtype=float)
        self.fresh_command = True
        return False

    def on_push(
        self, step: int, dv: np.ndarray, read_error: InvalidInputError | None = None
    ) -> bool:
        """A push ``dv = (dvx, dvy, domega)`` stamped for ``step``, as read (unchecked).

        ``read_error``: why the message could not be read (it names the field),
        refused with that reason.  The same push again (re-sent for a re-sent
        state) is taken, or refused, once.  Returns True when the lockstep
        hand-shake should look again (the push arrived, taken or refused).
        """
        raw = np.asarray(dv, dtype=float).reshape(-1)
        key = (step, raw.tobytes())
        if key in self._received_pushes:
            return False
        self._received_pushes.add(key)
        try:
            if read_error is not None:
                raise read_error
            push = validate_disturbance(raw, self.config["max_push"])
            lead = step - self.core.step_index
            if lead * self.core.params.dt > MAX_PUSH_LEAD_S:
                raise InvalidInputError(
                    f"push stamped {lead} steps ahead of the state (more than "
                    f"{MAX_PUSH_LEAD_S:g} s of sim time: a wall-clock stamp?)"
                )
        except InvalidInputError as exc:
            self.core.counters.rejected_disturbances += 1
            self.log.warning(f"disturbance rejected: {exc}")
            self._refused_push_steps.add(step)  # it came: the hand-shake need not wait
            return self.lockstep
        self.pushes[step] = self.pushes[step] + push if step in self.pushes else push
        self._forget_old_pushes()
        return self.lockstep

    def _forget_old_pushes(self) -> None:
        """Re-send bookkeeping only for recent stamps (bounded memory on long runs)."""
        oldest = self.core.step_index - PUSH_MEMORY_STEPS
        if len(self._received_pushes) > 64:
            self._received_pushes = {k for k in self._received_pushes if k[0] >= oldest}
            self._refused_push_steps = {k for k in self._refused_push_steps if k >= oldest}

    # ------------------------------------------------------------- stepping
    def realtime_tick(self) -> None:
        """One period of the realtime timer: start, re-send state 0, or step with the hold."""
        if not self.started:
            if self.ready():
                self._mark_started()
                self._send_state()
            return
        if self._finish_if_done():
            return
        if self.holding_start():
            if self.clock() - self._sent_at >= self.config["start_resend_period"]:
                self._resend_state()
            self.check_command_age()
            return
        if not self.fresh_command:
            self.stale_ticks += 1
            self.last_stale_step = self.core.step_index
        self.fresh_command = False
        self._step_and_send(self.held_command, self._due_pushes())
        self.check_command_age()  # WARN / ERROR / OK go out when the level changes

    def lockstep_watchdog(self) -> None:
        """The lockstep timer: start, and re-send a state left unanswered too long."""
        if self.finished:
            return
        if not self.awaiting:
            if self.ready():
                self.awaiting = True
                self._mark_started()
                self._send_state()
            return
        if self.clock() - self._sent_at > self.config["lockstep_resend_period"]:
            self._resend_state()
        self.check_command_age()

    def advance(self) -> bool:
        """Lockstep: step once the answer (and any push awaited) is in; True if it stepped."""
        if not self.awaiting or self.answer is None or self._finish_if_done():
            return False
        k = self.core.step_index
        period = self.config["lockstep_disturbance_period"]
        arrived = k in self.pushes or k in self._refused_push_steps
        if period > 0 and k % period == 0 and not arrived:
            return False  # the push for this step is still on its way
        u, self.answer = self.answer, None
        # The new state (also the last one, when finished) awaits its answer.
        self._step_and_send(u, self._due_pushes())
        return True

    def ready(self) -> bool:
        """State 0 may go out: its readers (and, if asked for, a controller) are matched."""
        if self.ports.state_readers() < self.config["wait_for_subscribers"]:
            return False
        return not self.config["wait_for_controller"] or self.ports.thrust_writers() > 0

    def holding_start(self) -> bool:
        """Realtime with wait_for_controller: state 0 is held (and re-sent) until the first
        command and, while a disturbance writer is matched, the push stamped 0 (at most
        ``start_push_timeout`` s after that command) have come; latched once over."""
        if self.lockstep or self.stepping or not self.config["wait_for_controller"]:
            return False
        if not self.commanded or self._awaiting_first_push():
            return True
        self.stepping = True
        # the real-time factor from here: the step about to be taken is this period's
        self._start_wall = self.clock() - self.core.params.dt
        # the hold for the first push was ours: the command it held is not stale
        self.last_command_wall = max(self.last_command_wall, self.clock() - self.core.params.dt)
        return False

    def _awaiting_first_push(self) -> bool:
        if 0 in self.pushes or 0 in self._refused_push_steps or self.core.step_index > 0:
            return False
        waited = self.clock() - self._first_command_wall
        return waited < self.config["start_push_timeout"] and self.ports.disturbance_writers() > 0

    def _done(self) -> bool:
        if self.core.stopped:
            return True  # crashed, after_crash stop
        steps = self.config["steps"]
        return steps > 0 and self.core.step_index >= steps

    def _due_pushes(self) -> list[np.ndarray]:
        """The pushes to apply after the step from k to k + 1: those stamped k dt, and
        late ones stamped earlier (applied now, counted); later stamps wait for their step."""
        k = self.core.step_index
        due = sorted(step for step in self.pushes if step <= k)
        late = [step for step in due if step < k]
        if late:
            self.late_disturbances += len(late)
            self.log.warning(
                f"push stamped for step(s) {late} arrived after them: applied after step {k}"
            )
        return [self.pushes.pop(step) for step in due]

    def _step_and_send(self, u: np.ndarray, pushes: list[np.ndarray]) -> None:
        crashes = self.core.counters.crashes
        self.core.step(u)  # validated already; saturation counted in the core
        self.applied, _ = self.core.saturate(u)
        for push in pushes:
            # Checked against max_push on arrival (the bound may have changed since,
            # and two pushes for one step add up); the core still refuses a push
            # that would make the state non-finite, or comes after a crash that
            # stopped it (counted there).
            try:
                self.core.apply_disturbance(push)
            except (InvalidInputError, CrashedError) as exc:
                self.log.warning(f"disturbance not applied: {exc}")
        crashed = self.core.counters.crashes > crashes
        if crashed:
            self.log.error(
                f"crash at step {self.core.step_index}: {self.core.ground_state.last_crash_reason}"
                + ("; stepping stops (after_crash stop)" if self.core.stopped else "")
            )
        self._send_state()
        if not self._finish_if_done() and crashed:
            self._send_status()  # ERROR goes out with the crash

    def _finish_if_done(self) -> bool:
        """Stop stepping once ``steps`` are done (also when ``steps`` was lowered
        below the current step at run time); True when finished."""
        if not self.finished and self._done():
            self.finished = True
            self._finish_wall = self.clock()
            if not self.core.stopped:  # a crash that stops it was logged as an error
                self.log.info(f"finished: {self.core.step_index} steps, stepping stops")
            self._send_status()
        return self.finished

    def _send_state(self) -> None:
        self.ports.send_state(resend=False)
        self._sent_at = self.clock()

    def _resend_state(self) -> None:
        """The unanswered state again (the MPC answers a stamp once; a reader that
        matched late gets it now instead of at the writer's next heartbeat)."""
        self.ports.send_state(resend=True)
        self._sent_at = self.clock()
        self.resent_states += 1

    def _send_status(self) -> None:
        self.ports.send_status()

    def _mark_started(self) -> None:
        self.started = True
        self.last_command_wall = self._start_wall = self.clock()
        self._start_sim_time = self.core.time

    def real_time_factor(self) -> float:
        """Sim time stepped per wall second since the start (nan before it).

        1 in realtime while the wall timer keeps up; below 1 when the machine
        is too loaded for 1/dt (rcl's timer skips periods that are already
        past, as Gazebo runs at a factor below 1, instead of catching up).
        In lockstep: how much faster (or slower) than real time the loop runs.
        Frozen when the run finishes.
        """
        end = self._finish_wall if self.finished else self.clock()
        wall = end - self._start_wall
        if not self.started or wall <= 0.0:
            return math.nan
        return (self.core.time - self._start_sim_time) / wall

    # --------------------------------------------------------------- status
    def command_age(self) -> float:
        """Wall seconds since the last valid command (since the start before one; 0 before it)."""
        return self.clock() - self.last_command_wall if self.started else 0.0

    def awaited_push(self) -> int | None:
        """Lockstep: the step whose push the stepper waits for (its command is in), or None."""
        if self.lockstep and self.awaiting and self.answer is not None and not self.finished:
            return self.core.step_index
        return None

    def status(self, age: float | None = None) -> tuple[int, str]:
        """Level and message (``age``: of the last valid command, s; now if None).

        A crash is ERROR, whatever else holds; it leads the message.
        """
        level, message = self._flight_status(self.command_age() if age is None else age)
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
        """Level and message: the start, two controllers, or the command's age / the push."""
        level, message = self._loop_status(age)
        if self.two_controllers and not self.finished:
            extra = (
                f"{self.thrust_writer_count} publishers on quad2d/thrust, both sending: "
                "two controllers; stop all but one"
            )
            return max(level, LEVEL_WARN), f"{extra}; {message}"
        return level, message

    def _start_status(self, age: float) -> tuple[int, str]:
        """Before the first command: OK (the start), WARN past start_warn_timeout,
        naming what is missing."""
        cfg = self.config
        late = (age if self.started else self.clock() - self._created) > cfg["start_warn_timeout"]
        missing = []
        readers, wanted = self.ports.state_readers(), cfg["wait_for_subscribers"]
        if readers < wanted:
            missing.append(f"{readers} of {wanted} subscribers on quad2d/state")
        if self.ports.thrust_writers() == 0:
            missing.append(
                "no publisher on quad2d/thrust: start the MPC (same ROS_DOMAIN_ID and "
                "namespace)" + (", or wait_for_controller:=false" if not self.started else "")
            )
        elif self.started:
            missing.append("the thrust publisher has not answered state 0")
        if not self.started:
            message = "waiting for subscribers" + (
                " and a controller" if cfg["wait_for_controller"] else ""
            )
        elif self.lockstep or cfg["wait_for_controller"]:
            message = f"state 0 out, waiting {age:.2f} s for the controller's first command"
        else:
            message = f"stepping on hover thrust, no command for {age:.2f} s since the start"
        if late and missing:
            return LEVEL_WARN, f"{message}: {'; '.join(missing)}"
        return LEVEL_OK, message

    def _loop_status(self, age: float) -> tuple[int, str]:
        """Level and message: by the seconds since the last valid command, or the push awaited."""
        cfg = self.config
        if self.finished:
            return LEVEL_OK, f"finished after {self.core.step_index} steps"
        if not self.started or not self.commanded:
            return self._start_status(age)
        if not self.lockstep and not self.stepping and cfg["wait_for_controller"]:
            return LEVEL_OK, "first command in; waiting for the push stamped 0.000 s"
        push_step = self.awaited_push()
        if push_step is not None:
            # The hand-shake waits for the disturbance node by design: WARN, naming it.
            if age > cfg["command_warn_timeout"]:
                stamp = push_step * self.core.params.dt
                return LEVEL_WARN, (
                    f"command in; waiting {age:.2f} s for the push stamped {stamp:.3f} s "
                    f"(lockstep_disturbance_period {cfg['lockstep_disturbance_period']})"
                )
            return LEVEL_OK, "stepping"
        if age > cfg["command_error_timeout"]:
            return LEVEL_ERROR, f"no valid command for {age:.2f} s"
        if age > cfg["command_warn_timeout"]:
            return LEVEL_WARN, f"no valid command for {age:.2f} s"
        return LEVEL_OK, "stepping"

    def check_controllers(self) -> None:
        """Two controllers: a second matched thrust writer while the commands per step
        exceed EXTRA_COMMANDS_RATIO (logged once per run)."""
        n = self.ports.thrust_writers()
        self.thrust_writer_count = n
        self.max_thrust_writers = max(self.max_thrust_writers, n)
        commands, step = self.valid_commands, self.core.step_index
        if step == 0:  # the start's answers to a re-sent state 0 are one controller's
            self._window = (commands, step)
        steps = step - self._window[1]
        if steps >= CONTROLLER_WINDOW_STEPS:
            self._extra_commands = commands - self._window[0] > EXTRA_COMMANDS_RATIO * steps
            self._window = (commands, step)
        self.two_controllers = n > 1 and self._extra_commands
        if self.two_controllers and not self.second_controller:
            self.log.warning(
                f"{n} publishers on quad2d/thrust send commands to this simulator: two "
                "controllers (an MPC left running?); stop all but one"
            )
        self.second_controller |= self.two_controllers

    def check_command_age(self) -> None:
        """Send the status when its level changed since the last one sent."""
        level, _ = self.status()
        if level != self._last_level:
            self._send_status()

    def report(self) -> tuple[int, str, dict[str, Any]]:
        """Level, message and the key values of the status about to be sent."""
        age = self.command_age()  # one reading: the message and the value agree
        self.check_controllers()
        level, message = self.status(age)
        self._last_level = level
        push_step = self.awaited_push()
        c = self.core.counters
        values = {
            "run_id": self.run_id,
            "mode": self.config["mode"],
            "step": self.core.step_index,
            "sim_time_s": self.core.time,
            "real_time_factor": self.real_time_factor(),
            "stale_ticks": self.stale_ticks,
            "last_stale_step": self.last_stale_step,
            "superseded_commands": self.superseded_commands,
            "clamped_commands": c.clamped_commands,
            "rejected_commands": c.rejected_commands,
            "unexpected_commands": self.unexpected_commands,
            "resent_states": self.resent_states,
            "started": self.started,
            "thrust_writers": self.thrust_writer_count,
            "max_thrust_writers": self.max_thrust_writers,
            "second_controller": self.second_controller,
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
        return level, message, values

    def _ground_values(self) -> dict[str, Any]:
        """Touchdowns, crashes and the ground model (``ground.<field>``)."""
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
