"""Bad input on the wire: the real nodes in one process on a private context.

A test node publishes raw messages (NaN, inf, wrong lengths, missing layouts,
absurd pushes, stamps going backwards) and watches what the nodes publish.
Each test asserts that the node stayed up (an exception escaping a callback
would leave ``spin_once``), what it published, and its counters both in the
node and in ``/diagnostics``.  The simulator runs in lockstep wherever the
assertions must be exact: then it steps only on a valid command, so the
state after each command is known to the last bit.
"""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

from builtin_interfaces.msg import Time  # noqa: E402
from geometry_msgs.msg import TwistStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from quad2d_mpc.ros.mpc_node import MpcNode, build_ticker, mpc_param_specs  # noqa: E402
from quad2d_msgs_util import (  # noqa: E402
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    disturbance_to_msg,
    msg_to_thrust,
    nanoseconds_to_time,
    odometry_to_state,
    state_to_odometry,
    thrust_to_msg,
    time_to_nanoseconds,
)
from quad2d_sim.model import OMEGA, VX, VY, QuadrotorParams, euler_step, hover_state  # noqa: E402
from quad2d_sim.ros.common import (  # noqa: E402
    CONTROL_QOS,
    STATE_TOPIC,
    THRUST_TOPIC,
)
from quad2d_sim.ros.simulator_node import SimulatorNode  # noqa: E402
from tests.ros_helpers import Observer, ros_context, spin_until  # noqa: E402

PARAMS = QuadrotorParams()
DT_NS = 40_000_000
MATCH_TIMEOUT = 15.0
WAIT = 10.0


def raw_thrust(data, dims=((2, 2),), offset: int = 0) -> Float64MultiArray:
    """A thrust message built field by field, nothing checked."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="rotor", size=s, stride=t) for s, t in dims]
    msg.layout.data_offset = offset
    msg.data = [float(v) for v in data]
    return msg


# Each is refused by the simulator (and counted); none may step it.
BAD_THRUSTS = {
    "nan": raw_thrust([math.nan, 2.0]),
    "inf": raw_thrust([2.0, math.inf]),
    "-inf": raw_thrust([-math.inf, -math.inf]),
    "one value": raw_thrust([2.0], dims=((1, 1),)),
    "three values": raw_thrust([2.0, 2.0, 2.0], dims=((3, 3),)),
    "no values": raw_thrust([], dims=()),
    "empty layout": raw_thrust([2.0, 2.0], dims=()),
    "layout of 3": raw_thrust([2.0, 2.0], dims=((3, 3),)),
    "two dims": raw_thrust([2.0, 2.0], dims=((2, 2), (1, 1))),
    "data offset": raw_thrust([2.0, 2.0], offset=1),
}


def make_simulator(ctx, mode: str, **params) -> SimulatorNode:
    overrides = {
        "mode": mode,
        "wait_for_subscribers": 1,  # the tester
        "diagnostics_period": 1,  # diagnostics with every state: counters seen at once
        "publish_markers": False,
        "wait_for_controller": False,  # realtime: steps on hover thrust until the tester sends
        **params,
    }
    if mode == "lockstep":
        overrides.setdefault("lockstep_resend_period", 600.0)  # no re-sent states in the record
    return SimulatorNode(
        context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]
    )


class Graph:
    """Executor with the tester and the nodes under test; spin helpers that fail loudly."""

    def __init__(self, ctx, *nodes: Node):
        self.tester = Observer("bad_input_tester", publishers=True, context=ctx)
        self.nodes = (self.tester, *nodes)
        self.executor = SingleThreadedExecutor(context=ctx)
        for node in self.nodes:
            self.executor.add_node(node)

    def until(self, condition, what: str, timeout: float = WAIT) -> None:
        # An exception raised in any node's callback propagates out of spin_once.
        assert spin_until(self.executor, condition, timeout), f"timed out waiting for {what}"

    def close(self) -> None:
        self.executor.shutdown()
        for node in self.nodes:
            node.destroy_node()

    def simulator_at_state_0(self) -> None:
        """The tester's push and thrust publishers matched, and state 0 received."""
        t = self.tester
        self.until(lambda: t.push_pub.get_subscription_count() >= 1, "push match", MATCH_TIMEOUT)
        self.until(
            lambda: t.thrust_pub.get_subscription_count() >= 1, "thrust match", MATCH_TIMEOUT
        )
        self.until(lambda: 0 in t.steps_seen(), "state 0")


@pytest.fixture
def ctx():
    with ros_context() as context:
        yield context


def sim_diag_with(tester: Observer, **expected) -> bool:
    return any(
        all(values.get(k) == str(v) for k, v in expected.items())
        for values in (d.values for d in tester.sim_diag)
    )


# ------------------------------------------------------------------ simulator: thrust
# The simulator's logic (holds, clamping, hand-shakes, push rules) is tested without
# ROS in test_stepper.py; here the node's side: what a malformed message does on the wire.
def test_simulator_refuses_malformed_thrust_and_steps_on_a_valid_one(ctx):
    sim = make_simulator(ctx, "lockstep")
    g = Graph(ctx, sim)
    t = g.tester
    try:
        g.until(lambda: t.thrust_pub.get_subscription_count() >= 1, "thrust match", MATCH_TIMEOUT)
        g.until(lambda: 0 in t.steps_seen(), "state 0")
        x0 = sim.core.state.copy()

        # Every malformed command is refused; none steps the simulator.
        for msg in BAD_THRUSTS.values():
            t.thrust_pub.publish(msg)
        n_bad = len(BAD_THRUSTS)
        g.until(lambda: sim.core.counters.rejected_commands == n_bad, "all refusals")
        assert sim.core.step_index == 0 and sim.core.counters.steps == 0
        np.testing.assert_array_equal(sim.core.state, x0)
        g.until(lambda: sim_diag_with(t, rejected_commands=n_bad, step=0), "diagnostics")

        # A refused command before a valid one changes nothing: the valid one steps,
        # out of bounds it is clamped, and the state published is the core's, exactly.
        t.thrust_pub.publish(BAD_THRUSTS["nan"])
        t.thrust_pub.publish(thrust_to_msg(np.array([-1.0, 15.0])))
        g.until(lambda: 1 in t.steps_seen(), "state 1")
        expected = euler_step(x0, np.array([0.0, 10.0]), PARAMS)
        published = [m for m in t.state_log if t.step_of(m.header.stamp) == 1]
        assert published == [state_to_odometry(expected, PARAMS.dt)]
        g.until(
            lambda: sim_diag_with(t, step=1, clamped_commands=1, rejected_commands=n_bad + 1),
            "diagnostics after clamping",
        )
        first = next(d for d in t.sim_diag if d.values["step"] == "1")
        level, values = first.level, first.values
        assert level == LEVEL_OK and values["unexpected_commands"] == "0"
        # every status names the model stepped (a bag's reader needs no defaults)
        assert {k: float(values[f"model.{k}"]) for k in asdict(PARAMS)} == asdict(PARAMS)
    finally:
        g.close()


def test_steps_lowered_at_run_time_finishes_the_realtime_run(ctx):
    """`steps` set through ROS below the step reached: the run finishes where it is."""
    sim = make_simulator(ctx, "realtime", command_error_timeout=30.0)
    g = Graph(ctx, sim)
    t = g.tester
    try:
        g.until(lambda: sim.core.step_index >= 8, "eight steps")
        k_set = sim.core.step_index  # (nothing spins during the call below)
        assert sim.set_parameters([Parameter("steps", value=3)])[0].successful
        g.until(lambda: sim.stepper.finished, "finished")
        assert sim.core.step_index == k_set  # not one step more
        g.until(lambda: sim_diag_with(t, finished=True, step=k_set), "the finished status")
        assert abs(sim.stepper.real_time_factor() - 1.0) < 0.25  # stepping at 1/dt until then
    finally:
        g.close()


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_wait_for_controller_holds_state_0_until_a_thrust_writer_and_its_command(ctx, mode):
    """No state before a thrust publisher has matched; then state 0, re-sent (realtime)
    until the first command, and the first step uses that command: the MPC's view of the
    match may lag the simulator's, and nothing of the run is lost to it."""
    sim = make_simulator(
        ctx, mode, wait_for_controller=True, start_resend_period=0.05, lockstep_resend_period=0.05
    )
    listener = Node("listener", context=ctx)
    states: list[Odometry] = []
    listener.create_subscription(Odometry, STATE_TOPIC, states.append, CONTROL_QOS)
    executor = SingleThreadedExecutor(context=ctx)
    for node in (sim, listener):
        executor.add_node(node)
    try:
        assert spin_until(executor, lambda: sim.state_pub.get_subscription_count() >= 1, 15.0)
        spin_until(executor, lambda: False, 0.5)  # state readers are matched: still nothing
        assert not sim.stepper.started and states == []
        thrust_pub = listener.create_publisher(Float64MultiArray, THRUST_TOPIC, CONTROL_QOS)
        assert spin_until(executor, lambda: len(states) >= 3, 15.0)  # state 0, re-sent
        assert {time_to_nanoseconds(m.header.stamp) for m in states} == {0}
        assert sim.core.step_index == 0 and sim.stepper.stale_ticks == 0
        assert sim.stepper.resent_states >= 2
        assert spin_until(executor, lambda: thrust_pub.get_subscription_count() >= 1, 15.0)
        u = np.array([3.0, 2.0])
        thrust_pub.publish(thrust_to_msg(u))
        assert spin_until(
            executor, lambda: any(time_to_nanoseconds(m.header.stamp) > 0 for m in states), 15.0
        )
        first = next(m for m in states if time_to_nanoseconds(m.header.stamp) > 0)
        assert time_to_nanoseconds(first.header.stamp) == DT_NS
        expected = euler_step(hover_state(), u, PARAMS)  # from x0 = 0
        np.testing.assert_allclose(odometry_to_state(first), expected, atol=1e-12)
    finally:
        executor.shutdown()
        sim.destroy_node()
        listener.destroy_node()


# ------------------------------------------------------------------ simulator: pushes
def raw_push(dv, step: int) -> TwistStamped:
    msg = TwistStamped()
    msg.header.stamp = nanoseconds_to_time(step * DT_NS)
    msg.header.frame_id = "world"
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.angular.z = (float(v) for v in dv)
    return msg


def test_simulator_refuses_bad_push_messages_and_applies_a_stamped_one(ctx):
    max_push = 2.0
    sim = make_simulator(ctx, "lockstep", max_push=max_push)
    g = Graph(ctx, sim)
    t = g.tester
    hover = np.full(2, PARAMS.hover_thrust)
    try:
        g.simulator_at_state_0()

        def step_with(u, step, push=None):
            before = sim.core.state.copy()
            t.thrust_pub.publish(thrust_to_msg(u))
            g.until(lambda: step in t.steps_seen(), f"state {step}")
            expected = euler_step(before, u, PARAMS)
            if push is not None:
                expected[[VX, VY, OMEGA]] += push
            np.testing.assert_array_equal(sim.core.state, expected)

        bad = [
            raw_push((math.nan, 0.0, 0.0), 0),
            raw_push((0.0, math.inf, 0.0), 0),
            raw_push((0.0, 0.0, 2.5), 0),  # beyond max_push
            disturbance_to_msg(np.array([0.0, 0.1, 0.0]), 1.7e9),  # a wall-clock stamp
        ]
        for msg in bad:
            t.push_pub.publish(msg)
        g.until(lambda: sim.core.counters.rejected_disturbances == len(bad), "push refusals")
        step_with(hover, 1)  # the state is not pushed
        g.until(lambda: sim_diag_with(t, step=1, rejected_disturbances=len(bad)), "diagnostics")

        # A valid push is applied after the step its stamp (sim time) names.
        good = np.array([0.5, -2.0, 1.0])
        t.push_pub.publish(disturbance_to_msg(good, PARAMS.dt))
        g.until(lambda: 1 in sim.stepper.pushes, "valid push queued")
        step_with(hover, 2, good)
        g.until(lambda: sim_diag_with(t, step=2, disturbances_applied=1), "push counted")
    finally:
        g.close()


# ------------------------------------------------------------------ MPC: states
def odometry(x, step: int | None = None, stamp: Time | None = None) -> Odometry:
    msg = state_to_odometry(x, 0.0)
    msg.header.stamp = stamp if stamp is not None else nanoseconds_to_time(step * DT_NS)
    return msg


def with_field(msg: Odometry, path: str, value: float) -> Odometry:
    obj = msg
    *parents, leaf = path.split(".")
    for name in parents:
        obj = getattr(obj, name)
    setattr(obj, leaf, value)
    return msg


def test_mpc_refuses_bad_states_and_restarts_cold_on_a_time_jump(ctx):
    mpc = MpcNode(context=ctx, parameter_overrides=[Parameter("lockstep", value=True)])
    g = Graph(ctx, mpc)
    t = g.tester
    x = hover_state(0.0, 0.0)
    try:
        g.until(lambda: t.state_pub.get_subscription_count() >= 1, "state match", MATCH_TIMEOUT)
        g.until(lambda: mpc.thrust_pub.get_subscription_count() >= 1, "thrust match", MATCH_TIMEOUT)
        mpc_diag = t.mpc_diag

        def send_and_expect_answer(msg, what):
            n_thrust, n_diag = len(t.thrusts), len(mpc_diag)
            t.state_pub.publish(msg)
            g.until(lambda: len(t.thrusts) == n_thrust + 1 and len(mpc_diag) > n_diag, what)
            u = msg_to_thrust(t.thrusts[-1])
            assert np.all(np.isfinite(u)) and u.min() >= 0.0 and u.max() <= 10.0
            return u, (mpc_diag[-1].level, mpc_diag[-1].values)

        send_and_expect_answer(odometry(x, 0), "answer to state 0")

        bad = [
            ("pose.pose.position.x", math.nan),
            ("pose.pose.position.y", math.inf),
            ("twist.twist.linear.y", -math.inf),
            ("twist.twist.angular.z", math.nan),
            ("pose.pose.orientation.w", math.nan),
        ]
        for i, (path, value) in enumerate(bad, start=1):
            # one at a time: the MPC answers the newest state, so a burst would be coalesced
            n_thrust, n_diag = len(t.thrusts), len(mpc_diag)
            t.state_pub.publish(with_field(odometry(x, i), path, value))
            g.until(lambda n=n_diag: len(mpc_diag) > n, f"diagnostics for bad state {i}")
            level, values = mpc_diag[-1].level, mpc_diag[-1].values
            assert level == LEVEL_ERROR, (path, values)
            assert values["rejected_states"] == str(i)
            assert values["ticks"] == "1"
            assert mpc.ticker.counters.rejected_states == i
            assert len(t.thrusts) == n_thrust  # nothing published for it
        # A zero quaternion has no angle; a negative stamp has no reference step.
        zero_q = odometry(x, len(bad) + 1)
        zero_q.pose.pose.orientation.w = 0.0
        for i, msg in enumerate([zero_q, odometry(x, stamp=Time(sec=-1, nanosec=0))]):
            n_thrust, n_diag = len(t.thrusts), len(mpc_diag)
            t.state_pub.publish(msg)
            g.until(lambda n=n_diag: len(mpc_diag) > n, "diagnostics for a bad state")
            level, values = mpc_diag[-1].level, mpc_diag[-1].values
            assert level == LEVEL_ERROR
            assert values["rejected_states"] == str(len(bad) + 1 + i)
            assert len(t.thrusts) == n_thrust
        n_rejected = len(bad) + 2
        assert mpc.ticker.counters.time_jumps == 0

        # The MPC answers the next good state, warm-started as before.
        _, (level, values) = send_and_expect_answer(odometry(x, 40), "answer to state 40")
        assert level != LEVEL_ERROR
        assert values["step"] == "40" and values["ticks"] == "2"
        assert values["rejected_states"] == str(n_rejected) and values["time_jumps"] == "0"

        # A state a few steps older than the newest (late): not answered, counted, WARN.
        n_thrust, n_diag = len(t.thrusts), len(mpc_diag)
        t.state_pub.publish(odometry(x, 30))
        g.until(lambda n=n_diag: len(mpc_diag) > n, "diagnostics for a late state")
        level, values = mpc_diag[-1].level, mpc_diag[-1].values
        assert level == LEVEL_WARN and values["late_states"] == "1", values
        assert values["ticks"] == "2" and values["time_jumps"] == "0"
        assert len(t.thrusts) == n_thrust

        # A stamp further back (a simulator restart): counted, warm start reset,
        # answered -- with exactly the command a fresh controller gives.
        x5 = hover_state(0.1, 0.2)
        u, (level, values) = send_and_expect_answer(odometry(x5, 5), "answer to state 5")
        assert values["time_jumps"] == "1" and values["step"] == "5" and values["ticks"] == "3"
        assert level in (LEVEL_OK, LEVEL_WARN)
        fresh_values = {s.name: s.default for s in mpc_param_specs()} | {"lockstep": True}
        fresh = build_ticker(fresh_values)
        cold = fresh.on_state(5 * DT_NS, odometry_to_state(odometry(x5, 5), fresh.theta_hint(5)))
        np.testing.assert_allclose(u, cold.output.command, rtol=0, atol=1e-9)

        # ... and then goes on from there.
        _, (level, values) = send_and_expect_answer(odometry(x5, 6), "answer to state 6")
        assert values["time_jumps"] == "1" and values["step"] == "6"
        assert values["fallbacks"] == "0" and values["rejected_states"] == str(n_rejected)
        assert mpc.ticker.counters.duplicates == 0
    finally:
        g.close()


def test_mpc_holds_a_state_until_its_thrust_readers_match_then_answers_it(ctx):
    """``wait_for_subscribers: 2``: with one thrust reader the first state is held, not
    answered; when a second reader matches, the held state is answered without a new
    one (the MPC's retry timer, which runs only while a state waits)."""
    mpc = MpcNode(
        context=ctx,
        parameter_overrides=[
            Parameter("lockstep", value=True),
            Parameter("wait_for_subscribers", value=2),
        ],
    )
    g = Graph(ctx, mpc)
    t = g.tester
    second = None
    try:
        g.until(lambda: t.state_pub.get_subscription_count() >= 1, "state match", MATCH_TIMEOUT)
        g.until(lambda: mpc.thrust_pub.get_subscription_count() >= 1, "thrust match", MATCH_TIMEOUT)
        t.state_pub.publish(odometry(hover_state(0.0, 0.0), 0))
        g.until(lambda: mpc._pending is not None, "the state taken and held")
        spin_until(g.executor, lambda: False, 0.3)
        assert t.thrusts == [] and mpc.ticker.counters.ticks == 0
        second = Node("second_thrust_reader", context=ctx)
        second.create_subscription(Float64MultiArray, THRUST_TOPIC, lambda m: None, CONTROL_QOS)
        g.executor.add_node(second)
        g.until(lambda: len(t.thrusts) == 1, "the held state answered", MATCH_TIMEOUT)
        assert mpc.ticker.counters.ticks == 1 and mpc._pending is None
    finally:
        if second is not None:
            g.executor.remove_node(second)
            second.destroy_node()
        g.close()
