"""The simulator's logic without ROS: ``SimulatorStepper`` with fake ports and a fake clock.

Every hand-shake, hold, push rule and status level of the simulator node is
here, exactly (the state after each step is known to the last bit, the clock
is the test's).  ``test_bad_input.py`` keeps what needs the wire: malformed
messages refused by the real node over DDS.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict

import numpy as np
import pytest

from quad2d_sim.errors import InvalidInputError, InvalidParameterError
from quad2d_sim.model import OMEGA, VX, VY, QuadrotorParams, euler_step, hover_state
from quad2d_sim.simulator_params import simulator_config
from quad2d_sim.stepper import LEVEL_ERROR, LEVEL_OK, LEVEL_WARN, SimulatorStepper

PARAMS = QuadrotorParams()
HOVER = np.full(2, PARAMS.hover_thrust)


class FakeClock:
    """Monotonic seconds that move only when the test says so."""

    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class FakePorts:
    """Matched counts the test sets; every state and status the stepper sends, recorded."""

    def __init__(self, stepper_ref: list, state_readers: int = 1, thrust_writers: int = 1):
        self._stepper = stepper_ref
        self.readers, self.writers = state_readers, thrust_writers
        self.push_writers = 0
        self.sent: list[tuple[int, np.ndarray, bool]] = []  # (step, state, resend)
        self.statuses: list[tuple[int, str, dict]] = []

    def state_readers(self) -> int:
        return self.readers

    def thrust_writers(self) -> int:
        return self.writers

    def disturbance_writers(self) -> int:
        return self.push_writers

    def send_state(self, resend: bool) -> None:
        core = self._stepper[0].core
        self.sent.append((core.step_index, core.state.copy(), resend))

    def send_status(self) -> None:
        self.statuses.append(self._stepper[0].report())

    def steps(self, resend: bool | None = None) -> list[int]:
        return [k for k, _, r in self.sent if resend is None or r == resend]


def make(mode: str, readers: int = 1, writers: int = 1, **params):
    """A started stepper (state 0 sent) with its ports and clock."""
    ref: list = []
    ports = FakePorts(ref, readers, writers)
    clock = FakeClock()
    stepper = SimulatorStepper(simulator_config(mode=mode, **params), ports, clock=clock)
    ref.append(stepper)
    return stepper, ports, clock


def start(stepper: SimulatorStepper) -> None:
    tick = stepper.lockstep_watchdog if stepper.lockstep else stepper.realtime_tick
    tick()
    assert stepper.started


def answer(stepper: SimulatorStepper, u) -> bool:
    """Lockstep: the command for the state out, then the node's advance."""
    assert stepper.on_command(np.array(u, dtype=float))
    return stepper.advance()


# ----------------------------------------------------------------- commands
def test_lockstep_steps_once_per_valid_command_and_clamps_out_of_bounds():
    sim, ports, _ = make("lockstep")
    start(sim)
    assert ports.steps() == [0]
    for _ in range(4):
        sim.reject_command(InvalidInputError("thrust message: NaN"))
    assert sim.core.counters.rejected_commands == 4
    assert sim.core.step_index == 0 and sim.answer is None and ports.steps() == [0]

    def command_and_expect(u, applied):
        before = sim.core.state.copy()
        assert answer(sim, u)
        expected = euler_step(before, np.array(applied), PARAMS)
        np.testing.assert_array_equal(sim.core.state, expected)
        np.testing.assert_array_equal(ports.sent[-1][1], expected)
        np.testing.assert_array_equal(sim.applied, applied)

    command_and_expect([3.0, 2.0], [3.0, 2.0])
    assert sim.core.counters.clamped_commands == 0
    command_and_expect([-1.0, 15.0], [0.0, 10.0])  # rotor saturation [0, 10]
    command_and_expect([1e300, -1e300], [10.0, 0.0])
    command_and_expect([0.0, 10.0], [0.0, 10.0])  # on the bounds: not clamped
    assert sim.core.counters.clamped_commands == 2
    assert ports.steps() == [0, 1, 2, 3, 4] and not any(r for _, _, r in ports.sent)

    # A second command for the same state is unexpected and steps nothing.
    assert sim.on_command(HOVER) and not sim.on_command(HOVER)
    assert sim.unexpected_commands == 1
    level, _, values = sim.report()
    assert level == LEVEL_OK and values["rejected_commands"] == 4
    assert values["clamped_commands"] == 2 and values["stale_ticks"] == 0


def test_realtime_holds_the_last_valid_command_and_warns_without_one():
    sim, ports, clock = make("realtime", command_warn_timeout=0.3, command_error_timeout=1.0)
    start(sim)
    u_a = np.array([2.5, 2.4])
    sim.on_command(u_a)
    for _ in range(3):
        sim.reject_command(InvalidInputError("bad"))
    np.testing.assert_array_equal(sim.held_command, u_a)
    for _ in range(6):  # one fresh command, then five ticks holding it
        before = sim.core.state.copy()
        clock.now += PARAMS.dt
        sim.realtime_tick()
        np.testing.assert_array_equal(sim.core.state, euler_step(before, u_a, PARAMS))
    assert sim.stale_ticks == 5 and sim.last_stale_step == 5
    # Refused commands do not reset the timeout: WARN after 0.3 s, ERROR after 1 s.
    assert sim.status()[0] == LEVEL_OK  # 0.24 s since u_a
    clock.now += 0.1
    sim.realtime_tick()
    assert sim.status()[0] == LEVEL_WARN
    clock.now += 1.0
    sim.realtime_tick()
    assert sim.status() == (LEVEL_ERROR, f"no valid command for {sim.command_age():.2f} s")
    assert [s[0] for s in ports.statuses][-2:] == [LEVEL_WARN, LEVEL_ERROR]  # on each change
    sim.on_command(np.array([2.45, 2.45]))
    clock.now += PARAMS.dt
    sim.realtime_tick()
    np.testing.assert_array_equal(sim.applied, [2.45, 2.45])
    assert ports.statuses[-1][0] == LEVEL_OK
    _, _, values = sim.report()
    assert {k: values[f"model.{k}"] for k in asdict(PARAMS)} == asdict(PARAMS)


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_steps_lowered_below_the_current_step_finishes_where_it_is(mode):
    sim, ports, clock = make(mode)
    assert math.isnan(sim.real_time_factor())  # not started
    start(sim)
    for _ in range(8):
        clock.now += PARAMS.dt
        if mode == "lockstep":
            answer(sim, HOVER)
        else:
            sim.on_command(HOVER)
            sim.realtime_tick()
    assert sim.core.step_index == 8
    assert sim.real_time_factor() == pytest.approx(1.0, rel=1e-12)
    sim.reconfigure(simulator_config(mode=mode, steps=3))
    clock.now += PARAMS.dt
    if mode == "lockstep":
        assert sim.on_command(HOVER) and not sim.advance()
    else:
        sim.realtime_tick()
    assert sim.finished and sim.core.step_index == 8
    level, message, values = ports.statuses[-1]
    assert (level, message) == (LEVEL_OK, "finished after 8 steps") and values["finished"]
    rtf = sim.real_time_factor()
    clock.now += 5.0
    sim.lockstep_watchdog() if mode == "lockstep" else sim.realtime_tick()
    assert sim.core.step_index == 8 and sim.real_time_factor() == rtf  # frozen


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_wait_for_controller_holds_state_0_until_a_thrust_writer_and_its_command(mode):
    sim, ports, clock = make(
        mode,
        writers=0,
        wait_for_controller=True,
        start_resend_period=0.05,
        lockstep_resend_period=0.05,
    )
    tick = sim.lockstep_watchdog if sim.lockstep else sim.realtime_tick
    for _ in range(5):
        clock.now += 0.02
        tick()
    assert not sim.started and ports.sent == []
    assert sim.status() == (LEVEL_OK, "waiting for subscribers and a controller")
    ports.writers = 1
    for _ in range(10):
        clock.now += 0.02
        tick()
    assert set(ports.steps()) == {0} and sim.resent_states >= 3
    assert sim.stale_ticks == 0 and sim.core.step_index == 0
    u = np.array([3.0, 2.0])
    if mode == "lockstep":
        answer(sim, u)
    else:
        sim.on_command(u)
        clock.now += PARAMS.dt
        sim.realtime_tick()
    assert ports.steps(resend=False) == [0, 1]
    np.testing.assert_array_equal(sim.core.state, euler_step(hover_state(), u, PARAMS))


def test_state_0_waits_for_its_readers():
    sim, ports, clock = make("realtime", readers=1, wait_for_subscribers=2)
    sim.realtime_tick()
    assert not sim.started and ports.sent == []
    ports.readers = 2
    sim.realtime_tick()
    assert ports.steps() == [0]


def test_a_realtime_simulator_waits_for_a_controller_by_default():
    assert simulator_config()["wait_for_controller"]
    sim, ports, clock = make("realtime", writers=0)
    for _ in range(3):
        clock.now += PARAMS.dt
        sim.realtime_tick()
    assert not sim.started and ports.sent == []
    ports.writers = 1
    sim.realtime_tick()
    clock.now += PARAMS.dt
    sim.realtime_tick()  # state 0 is held: no command yet
    assert ports.steps(resend=False) == [0] and sim.core.step_index == 0


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_the_start_is_ok_until_start_warn_timeout_then_names_what_is_missing(mode):
    sim, ports, clock = make(mode, writers=0, command_warn_timeout=0.2, start_warn_timeout=3.0)
    tick = sim.lockstep_watchdog if sim.lockstep else sim.realtime_tick
    clock.now += 2.0
    tick()
    assert sim.status() == (LEVEL_OK, "waiting for subscribers and a controller")
    clock.now += 1.5
    level, message = sim.status()
    assert level == LEVEL_WARN and "no publisher on quad2d/thrust: start the MPC" in message
    ports.writers = 1
    tick()
    assert sim.started
    clock.now += 1.0  # past command_warn_timeout: still the start, not "no valid command"
    assert sim.status() == (
        LEVEL_OK,
        "state 0 out, waiting 1.00 s for the controller's first command",
    )
    clock.now += 2.5
    level, message = sim.status()
    assert level == LEVEL_WARN and "has not answered state 0" in message
    # after the first command the loop's own timeouts apply
    if sim.lockstep:
        answer(sim, HOVER)
    else:
        sim.on_command(HOVER)
        tick()
    assert sim.status()[0] == LEVEL_OK
    clock.now += 0.3
    assert sim.status() == (LEVEL_WARN, "no valid command for 0.30 s")


def test_realtime_holds_state_0_for_the_first_push_while_a_disturbance_writer_is_matched():
    sim, ports, clock = make("realtime", start_push_timeout=1.0)
    ports.push_writers = 1
    start(sim)
    push = np.array([0.1, -0.2, 0.3])
    sim.on_command(HOVER)
    for _ in range(3):
        clock.now += PARAMS.dt
        sim.realtime_tick()
    assert sim.core.step_index == 0 and sim.status()[0] == LEVEL_OK
    sim.on_push(0, push)
    clock.now += PARAMS.dt
    sim.realtime_tick()
    expected = euler_step(hover_state(), HOVER, PARAMS)
    expected[[VX, VY, OMEGA]] += push
    np.testing.assert_array_equal(sim.core.state, expected)  # applied after step 0, not late
    assert sim.late_disturbances == 0
    # a disturbance node that sends nothing (enabled false) holds the start at most 1 s
    sim, ports, clock = make("realtime", start_push_timeout=1.0)
    ports.push_writers = 1
    start(sim)
    sim.on_command(HOVER)
    for _ in range(24):
        clock.now += PARAMS.dt
        sim.realtime_tick()
    assert sim.core.step_index == 0
    clock.now += 2 * PARAMS.dt
    sim.realtime_tick()
    assert sim.core.step_index == 1


def test_two_controllers_sending_are_logged_once_and_warn_while_they_last(caplog):
    sim, ports, clock = make("realtime")
    start(sim)

    def run(steps: int, answers: int) -> tuple[int, str, dict]:
        for _ in range(steps):
            for _ in range(answers):
                sim.on_command(HOVER)
            clock.now += PARAMS.dt
            sim.realtime_tick()
        return sim.report()

    assert run(12, 1)[0] == LEVEL_OK
    ports.writers = 2  # a killed controller's writer stays matched for a while: no warning
    level, _, values = run(12, 1)
    assert level == LEVEL_OK and not values["second_controller"]
    assert values["thrust_writers"] == values["max_thrust_writers"] == 2
    with caplog.at_level(logging.WARNING, logger="quad2d.simulator"):
        level, message, values = run(12, 2)  # both answer every state
        run(12, 2)
    assert level == LEVEL_WARN and message.startswith("2 publishers on quad2d/thrust, both")
    assert values["second_controller"]
    assert sum("two controllers" in r.message for r in caplog.records) == 1
    ports.writers = 1
    level, _, values = run(12, 1)
    assert level == LEVEL_OK and values["second_controller"]  # latched for the run
    assert len(values["run_id"]) == 12


def test_two_controllers_that_skip_states_under_load_are_still_named():
    sim, ports, clock = make("realtime")
    start(sim)
    ports.writers = 2
    for step in range(30):  # each MPC answers only every other state's command twice
        for _ in range(2 if step % 2 else 1):
            sim.on_command(HOVER)
        clock.now += PARAMS.dt
        sim.realtime_tick()
    assert sim.report()[2]["second_controller"]


# ------------------------------------------------------------------- pushes
def push_step(sim: SimulatorStepper, u, push=None) -> None:
    """Lockstep step with ``u``; the state after it is exactly Euler (+ the push)."""
    before = sim.core.state.copy()
    assert answer(sim, u)
    expected = euler_step(before, np.array(u), PARAMS)
    if push is not None:
        expected[[VX, VY, OMEGA]] += push
    np.testing.assert_array_equal(sim.core.state, expected)


def test_bad_pushes_are_refused_and_good_ones_applied_after_their_step():
    sim, _, _ = make("lockstep", max_push=2.0)
    start(sim)
    bad = [
        (math.nan, 0.0, 0.0),
        (0.0, math.inf, 0.0),
        (0.0, 0.0, -math.inf),
        (0.0, 0.0, 2.5),  # beyond max_push
        (-1e300, 0.0, 0.0),
    ]
    for dv in bad:
        assert sim.on_push(0, np.array(dv))  # lockstep looks again: the push came
    assert sim.core.counters.rejected_disturbances == len(bad) and not sim.pushes
    push_step(sim, HOVER)  # not pushed
    assert sim.core.counters.disturbances_applied == 0

    good = np.array([0.5, -2.0, 1.0])  # on the bound
    sim.on_push(1, good)
    push_step(sim, HOVER, good)
    # Two different pushes for one step add up beyond max_push: both apply.
    sim.on_push(2, np.array([1.5, 0.0, 0.0]))
    sim.on_push(2, np.array([1.25, 0.0, 0.0]))
    np.testing.assert_array_equal(sim.pushes[2], [2.75, 0.0, 0.0])
    push_step(sim, HOVER, np.array([2.75, 0.0, 0.0]))
    # max_push lowered after a push was accepted: the queued push still applies.
    sim.on_push(3, np.array([0.0, 1.0, 0.0]))
    sim.reconfigure(simulator_config(mode="lockstep", max_push=0.5))
    push_step(sim, HOVER, np.array([0.0, 1.0, 0.0]))
    sim.on_push(4, np.array([0.0, 1.0, 0.0]))  # the new bound refuses it
    assert sim.core.counters.rejected_disturbances == len(bad) + 1
    push_step(sim, HOVER)
    assert sim.core.counters.disturbances_applied == 3

    # Ahead: waits for its step.  Late: applied after the next step, counted.
    ahead = np.array([0.0, 0.0, 0.3])
    sim.on_push(7, ahead)
    push_step(sim, HOVER)  # 5 -> 6
    push_step(sim, HOVER)  # 6 -> 7
    push_step(sim, HOVER, ahead)  # 7 -> 8
    late = np.array([0.2, 0.0, 0.0])
    sim.on_push(4, late)
    push_step(sim, HOVER, late)
    assert sim.late_disturbances == 1 and sim.core.counters.disturbances_applied == 5
    assert sim.report()[2]["late_disturbances"] == 1

    # The same push again is taken once; one stamped > 10 s of sim time ahead
    # (a wall-clock stamp) is refused.
    again = np.array([0.0, 0.1, 0.0])
    assert sim.on_push(9, again) and not sim.on_push(9, again)
    sim.on_push(int(1.7e9 / PARAMS.dt), again)
    assert sim.core.counters.rejected_disturbances == len(bad) + 2
    push_step(sim, HOVER, again)  # once, not twice
    assert not sim.pushes and np.all(np.isfinite(sim.core.state))


def test_a_push_re_sent_after_its_refusal_is_not_counted_twice():
    sim, _, _ = make("lockstep", max_push=1.0)
    start(sim)
    assert sim.on_push(0, np.array([5.0, 0.0, 0.0]))
    assert not sim.on_push(0, np.array([5.0, 0.0, 0.0]))
    assert sim.core.counters.rejected_disturbances == 1


def test_a_push_that_could_not_be_read_is_refused_with_its_reason(caplog):
    sim, _, _ = make("lockstep")
    start(sim)
    error = InvalidInputError("disturbance message: non-finite value(s): twist.linear.x=nan")
    with caplog.at_level(logging.WARNING, logger="quad2d.simulator"):
        assert sim.on_push(0, np.array([math.nan, 0.0, 0.0]), error)
        assert not sim.on_push(0, np.array([math.nan, 0.0, 0.0]), error)  # once
    assert caplog.text.count("disturbance rejected") == 1 and "twist.linear.x=nan" in caplog.text
    assert sim.core.counters.rejected_disturbances == 1 and not sim.pushes
    assert sim.advance() is False and sim.core.step_index == 0  # no command yet


def test_lockstep_hand_shake_takes_a_refused_or_re_sent_push_as_arrived():
    sim, _, clock = make(
        "lockstep", max_push=1.0, lockstep_disturbance_period=2, command_warn_timeout=0.2
    )
    start(sim)
    x0 = sim.core.state.copy()
    assert sim.on_command(HOVER) and not sim.advance()  # holding it: push 0 has not come
    assert sim.awaited_push() == 0 and sim.core.step_index == 0
    clock.now += 0.5
    level, message = sim.status()
    assert level == LEVEL_WARN and "waiting 0.50 s for the push stamped 0.000 s" in message
    assert sim.on_push(0, np.array([5.0, 0.0, 0.0]))  # > max_push: refused, yet arrived
    assert sim.advance()
    np.testing.assert_array_equal(sim.core.state, euler_step(x0, HOVER, PARAMS))
    push_step(sim, HOVER)  # step 1 is no period step
    x2 = sim.core.state.copy()
    assert sim.on_command(HOVER) and not sim.advance()
    push = np.array([0.0, 0.5, 0.0])
    assert sim.on_push(2, push) and not sim.on_push(2, push)  # a re-send counts once
    assert sim.advance()
    expected = euler_step(x2, HOVER, PARAMS)
    expected[[VX, VY, OMEGA]] += push
    np.testing.assert_array_equal(sim.core.state, expected)
    assert sim.core.counters.rejected_disturbances == 1
    assert sim.core.counters.disturbances_applied == 1


def test_lockstep_re_sends_an_unanswered_state():
    sim, ports, clock = make("lockstep", lockstep_resend_period=0.5)
    start(sim)
    clock.now += 0.4
    sim.lockstep_watchdog()
    assert ports.steps(resend=True) == []
    clock.now += 0.2
    sim.lockstep_watchdog()
    assert ports.steps(resend=True) == [0] and sim.resent_states == 1


# ------------------------------------------------------------------- config
def test_the_configuration_refuses_what_a_node_refuses():
    with pytest.raises(InvalidParameterError, match="command_error_timeout"):
        simulator_config(command_warn_timeout=2.0, command_error_timeout=1.0)
    with pytest.raises(InvalidParameterError, match="mode"):
        simulator_config(mode="fast")
    with pytest.raises(InvalidParameterError, match="no such parameter"):
        simulator_config(stepz=3)
    with pytest.raises(InvalidParameterError, match="initial_state"):
        simulator_config(ground_enabled=True, initial_state=[0.0, 0.0, -1.0, 0.0, 0.0, 0.0])


def test_levels_are_the_diagnostic_msgs_levels():
    msgs_util = pytest.importorskip("quad2d_msgs_util")
    assert (LEVEL_OK, LEVEL_WARN, LEVEL_ERROR) == (
        msgs_util.LEVEL_OK,
        msgs_util.LEVEL_WARN,
        msgs_util.LEVEL_ERROR,
    )


def test_the_stepper_runs_without_rclpy():
    import subprocess
    import sys

    code = (
        "import sys, quad2d_sim.stepper, quad2d_sim.simulator_params;"
        "sys.exit(int(any(m.split('.')[0] == 'rclpy' for m in sys.modules)))"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_realtime_counts_commands_superseded_before_a_step_held_them():
    # Two commands in one period: the thrust has no stamp, so the simulator cannot
    # tell a late answer from an early one; the newest is held and the other counted.
    sim, ports, clock = make("realtime")
    start(sim)
    u_late, u_new = np.array([2.0, 2.1]), np.array([2.6, 2.5])
    sim.on_command(u_late)
    sim.on_command(u_new)
    before = sim.core.state.copy()
    clock.now += PARAMS.dt
    sim.realtime_tick()
    np.testing.assert_array_equal(sim.core.state, euler_step(before, u_new, PARAMS))
    assert sim.superseded_commands == 1 and sim.stale_ticks == 0
    sim.on_command(u_late)  # one per period: nothing superseded
    clock.now += PARAMS.dt
    sim.realtime_tick()
    assert sim.superseded_commands == 1
    assert sim.report()[2]["superseded_commands"] == 1
