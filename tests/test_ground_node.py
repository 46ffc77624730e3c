"""The simulator node with the ground on, over real DDS on a private context.

A tester node answers the lockstep simulator's states with hover thrust; the
initial state is 5 cm up, falling at 3 m/s, so the first step is a touchdown
faster than the default crash_speed (2.5 m/s).  The crash must show in
/diagnostics as ERROR with its counters, and after_crash decides whether the
simulator steps on.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from quad2d_msgs_util import (  # noqa: E402
    LEVEL_ERROR,
    odometry_to_state,
    thrust_to_msg,
)
from quad2d_sim.model import PY, VY, QuadrotorParams  # noqa: E402
from quad2d_sim.ros.simulator_node import SimulatorNode  # noqa: E402
from tests.ros_helpers import Observer, ros_context, spin_until  # noqa: E402

PARAMS = QuadrotorParams()
DT_NS = 40_000_000
MATCH_TIMEOUT = 15.0
WAIT = 10.0
FALLING = [0.0, 0.0, 0.05, -3.0, 0.0, 0.0]  # 5 cm up, 3 m/s down


def hover(tester: Observer, scale: float = 1.0) -> None:
    tester.thrust_pub.publish(thrust_to_msg(np.full(2, scale * PARAMS.hover_thrust)))


def start(ctx, **params):
    overrides = {
        "mode": "lockstep",
        "wait_for_subscribers": 1,
        "diagnostics_period": 1,
        "publish_markers": False,
        "lockstep_resend_period": 600.0,
        "command_error_timeout": 600.0,
        "ground_enabled": True,
        "initial_state": FALLING,
        "wait_for_controller": False,  # realtime: falls on hover thrust, no controller
        **params,
    }
    sim = SimulatorNode(
        context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]
    )
    tester = Observer("ground_tester", thrusts=False, publishers=True, context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(sim)
    executor.add_node(tester)

    def until(condition, what: str, timeout: float = WAIT) -> None:
        assert spin_until(executor, condition, timeout), f"timed out waiting for {what}"

    until(lambda: tester.thrust_pub.get_subscription_count() >= 1, "thrust match", MATCH_TIMEOUT)
    until(lambda: 0 in tester.state_msgs, "state 0")
    return sim, tester, executor, until


def close(executor, *nodes) -> None:
    executor.shutdown()
    for node in nodes:
        node.destroy_node()


def crash_status(tester: Observer):
    return next(
        ((d.level, d.message, d.values) for d in tester.sim_diag if d.values.get("crashes") == "1"),
        None,
    )


@pytest.fixture
def ctx():
    with ros_context() as context:
        yield context


def test_a_crash_is_an_error_in_diagnostics_and_stop_stops_stepping(ctx):
    sim, tester, executor, until = start(ctx, after_crash="stop")
    try:
        hover(tester)
        until(lambda: 1 in tester.state_msgs, "state 1")
        x1 = odometry_to_state(tester.state_msgs[1], theta_hint=0.0)
        assert x1[PY] == 0.0 and x1[VY] == 0.0  # on the ground, not in it
        until(lambda: crash_status(tester) is not None, "the crash in /diagnostics")
        level, message, values = crash_status(tester)
        assert level == LEVEL_ERROR
        assert "crashed at step 1" in message and "touchdown at 3.000 m/s" in message
        assert "stepping stopped" in message
        assert values["touchdowns"] == "1" and values["crashed"] == "True"
        assert values["crash_step"] == "1" and values["stopped_by_crash"] == "True"
        # finished-like (a demo or bench stops waiting): the status of the stop says so
        until(lambda: tester.sim_diag[-1].values["finished"] == "True", "the finished status")
        last = tester.sim_diag[-1]
        level, message, values = last.level, last.message, last.values
        assert level == LEVEL_ERROR and "stepping stopped after 1 steps" in message
        assert values["ground.enabled"] == "True" and values["ground.after_crash"] == "stop"
        assert float(values["max_touchdown_speed"]) == pytest.approx(3.0, abs=1e-9)

        # A further command is taken in, but nothing steps any more.
        hover(tester)
        until(lambda: sim.stepper.answer is not None, "the second command")
        spin_until(executor, lambda: 2 in tester.state_msgs, timeout=0.5)
        assert 2 not in tester.state_msgs and sim.core.step_index == 1
        # The 1 Hz status keeps saying so for a late subscriber.
        n = len(tester.sim_diag)
        until(lambda: len(tester.sim_diag) > n, "the periodic status", timeout=3.0)
        assert tester.sim_diag[-1].level == LEVEL_ERROR
    finally:
        close(executor, sim, tester)


def test_after_crash_continue_steps_on_with_the_error_kept(ctx):
    sim, tester, executor, until = start(ctx, after_crash="continue")
    try:
        hover(tester)
        until(lambda: 1 in tester.state_msgs, "state 1")
        until(lambda: crash_status(tester) is not None, "the crash in /diagnostics")
        level, message, values = crash_status(tester)
        assert level == LEVEL_ERROR and values["finished"] == "False"
        assert values["stopped_by_crash"] == "False"
        hover(tester, 0.9)  # too little to lift it: it rests
        until(lambda: 2 in tester.state_msgs, "state 2")
        until(lambda: any(d.values["step"] == "2" for d in tester.sim_diag), "status of step 2")
        two = next(d for d in tester.sim_diag if d.values["step"] == "2")
        level, message, values = two.level, two.message, two.values
        assert level == LEVEL_ERROR and message.startswith("crashed at step 1")
        assert values["crashes"] == "1" and values["touching_ground"] == "True"
    finally:
        close(executor, sim, tester)


def test_ground_parameters_have_descriptors_and_refuse_bad_values(ctx):
    sim = SimulatorNode(context=ctx)
    try:
        assert sim.get_parameter("ground_enabled").value is False  # design §4's model by default
        for name in ("ground_enabled", "ground_height", "after_crash"):
            assert sim.describe_parameter(name).read_only
        tilt = sim.describe_parameter("crash_tilt").floating_point_range[0]
        assert tilt.to_value == pytest.approx(math.pi)
        bad = sim.set_parameters([Parameter("crash_speed", value=0.0)])[0]
        assert not bad.successful
        good = sim.set_parameters([Parameter("crash_speed", value=4.0)])[0]
        assert good.successful and sim.core.ground.crash_speed == 4.0
        assert not sim.core.ground.enabled
    finally:
        sim.destroy_node()


def test_an_initial_state_below_the_ground_is_refused_by_name(ctx):
    with pytest.raises(Exception, match="initial_state"):
        SimulatorNode(
            context=ctx,
            parameter_overrides=[
                Parameter("ground_enabled", value=True),
                Parameter("initial_state", value=[0.0, 0.0, -0.5, 0.0, 0.0, 0.0]),
            ],
        )


def test_realtime_stops_stepping_after_a_crash_too(ctx):
    """Realtime steps on its own (hover held): the first step crashes, then the timer stops."""
    sim, tester, executor, until = start(ctx, mode="realtime", after_crash="stop")
    try:
        until(lambda: sim.stepper.finished, "the crash to stop the simulator")
        assert sim.core.step_index == 1 and sim.core.counters.crashes == 1
        until(
            lambda: tester.sim_diag and tester.sim_diag[-1].values["finished"] == "True", "status"
        )
        assert tester.sim_diag[-1].level == LEVEL_ERROR
        spin_until(executor, lambda: 2 in tester.state_msgs, timeout=0.3)  # ~7 timer periods
        assert 2 not in tester.state_msgs and sim.core.step_index == 1
    finally:
        close(executor, sim, tester)
