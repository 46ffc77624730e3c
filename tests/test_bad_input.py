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
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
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
    diagnostic_level,
    diagnostic_values,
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
    DEFAULT_QOS,
    DIAGNOSTICS_TOPIC,
    DISTURBANCE_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
)
from quad2d_sim.ros.simulator_node import SimulatorNode  # noqa: E402
from tests.ros_helpers import ros_context, spin_until  # noqa: E402

PARAMS = QuadrotorParams()
DT_NS = 40_000_000
MATCH_TIMEOUT = 15.0
WAIT = 10.0


class Prober(Node):
    """Publishes raw states, thrusts and pushes; records states, thrusts and diagnostics."""

    def __init__(self, **kwargs):
        super().__init__("bad_input_tester", **kwargs)
        self.states: list[Odometry] = []
        self.thrusts: list[Float64MultiArray] = []
        self.diag: dict[str, list] = {"simulator": [], "mpc": []}
        self.state_pub = self.create_publisher(Odometry, STATE_TOPIC, CONTROL_QOS)
        self.thrust_pub = self.create_publisher(Float64MultiArray, THRUST_TOPIC, CONTROL_QOS)
        self.push_pub = self.create_publisher(TwistStamped, DISTURBANCE_TOPIC, CONTROL_QOS)
        self.create_subscription(Odometry, STATE_TOPIC, self.states.append, CONTROL_QOS)
        self.create_subscription(Float64MultiArray, THRUST_TOPIC, self.thrusts.append, CONTROL_QOS)
        self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._diag, DEFAULT_QOS)

    def _diag(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            self.diag[status.name].append((diagnostic_level(status), diagnostic_values(status)))

    def steps_seen(self) -> set[int]:
        return {time_to_nanoseconds(m.header.stamp) // DT_NS for m in self.states}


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
        self.tester = Prober(context=ctx)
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


def sim_diag_with(tester: Prober, **expected) -> bool:
    return any(
        all(values.get(k) == str(v) for k, v in expected.items())
        for _, values in tester.diag["simulator"]
    )


# ------------------------------------------------------------------ simulator: thrust
def test_simulator_refuses_malformed_thrust_and_clamps_out_of_bounds(ctx):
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
        assert sim.unexpected_commands == 0
        g.until(lambda: sim_diag_with(t, rejected_commands=n_bad, step=0), "diagnostics")

        # A valid command still works, and steps exactly once.
        def command_and_expect(data, expected_input, step):
            before = sim.core.state.copy()
            t.thrust_pub.publish(thrust_to_msg(np.array(data)))
            g.until(lambda: step in t.steps_seen(), f"state {step}")
            expected = euler_step(before, np.array(expected_input), PARAMS)
            np.testing.assert_array_equal(sim.core.state, expected)
            published = [
                m for m in t.states if time_to_nanoseconds(m.header.stamp) // DT_NS == step
            ]
            assert len(published) == 1
            assert published[0] == state_to_odometry(expected, step * PARAMS.dt)

        command_and_expect([3.0, 2.0], [3.0, 2.0], 1)

        # A refused command between valid ones changes nothing: the next valid one steps.
        before = sim.core.state.copy()
        t.thrust_pub.publish(BAD_THRUSTS["nan"])
        t.thrust_pub.publish(thrust_to_msg(np.array([4.0, 4.0])))
        g.until(lambda: 2 in t.steps_seen(), "state 2")
        np.testing.assert_array_equal(
            sim.core.state, euler_step(before, np.array([4.0, 4.0]), PARAMS)
        )
        assert sim.core.counters.rejected_commands == n_bad + 1

        # Out of bounds: clamped into [0, 10] (rotor saturation), counted, stepped with.
        assert sim.core.counters.clamped_commands == 0
        command_and_expect([-1.0, 15.0], [0.0, 10.0], 3)
        assert sim.core.counters.clamped_commands == 1
        command_and_expect([1e300, -1e300], [10.0, 0.0], 4)
        assert sim.core.counters.clamped_commands == 2
        command_and_expect([0.0, 10.0], [0.0, 10.0], 5)  # on the bounds: not clamped
        assert sim.core.counters.clamped_commands == 2

        g.until(
            lambda: sim_diag_with(t, step=5, clamped_commands=2, rejected_commands=n_bad + 1),
            "diagnostics after clamping",
        )
        level, values = next(d for d in t.diag["simulator"] if d[1]["step"] == "5")
        assert level == LEVEL_OK and values["unexpected_commands"] == "0"
        assert values["stale_ticks"] == "0"
    finally:
        g.close()


def test_realtime_simulator_keeps_the_last_valid_command(ctx):
    """Realtime: refused commands leave the held command in place; every step uses it."""
    sim = make_simulator(ctx, "realtime", command_warn_timeout=0.3, command_error_timeout=30.0)
    g = Graph(ctx, sim)
    t = g.tester
    try:
        g.until(lambda: t.thrust_pub.get_subscription_count() >= 1, "thrust match", MATCH_TIMEOUT)
        g.until(lambda: sim.started, "simulator start")
        u_a = np.array([2.5, 2.4])
        t.thrust_pub.publish(thrust_to_msg(u_a))
        g.until(lambda: np.array_equal(sim.held_command, u_a), "first command held")
        k_held = sim.core.step_index  # every step from this state on uses u_a
        for msg in BAD_THRUSTS.values():
            t.thrust_pub.publish(msg)
        n_bad = len(BAD_THRUSTS)
        g.until(lambda: sim.core.counters.rejected_commands == n_bad, "all refusals")
        np.testing.assert_array_equal(sim.held_command, u_a)

        # From here no valid command comes: the next steps all hold u_a.
        stale0, k_rejected = sim.stale_ticks, sim.core.step_index
        g.until(lambda: set(range(k_held, k_rejected + 7)) <= t.steps_seen(), "six more states")
        by_step = {time_to_nanoseconds(m.header.stamp) // DT_NS: m for m in t.states}
        for k in range(k_held, k_rejected + 6):
            a, b = (odometry_to_state(by_step[j], theta_hint=0.0) for j in (k, k + 1))
            np.testing.assert_allclose(b, euler_step(a, u_a, PARAMS), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(sim._applied, u_a)
        assert sim.stale_ticks >= stale0 + 5  # refused commands are not fresh ones
        # ... nor do they count as commands for the timeout: WARN, with the counters.
        g.until(
            lambda: any(
                lvl == LEVEL_WARN and v["rejected_commands"] == str(n_bad)
                for lvl, v in t.diag["simulator"]
            ),
            "WARN without a valid command",
        )

        # A valid command takes over again and the level returns to OK.
        u_b = np.array([2.45, 2.45])
        t.thrust_pub.publish(thrust_to_msg(u_b))
        g.until(lambda: np.array_equal(sim._applied, u_b), "second command applied")
        n_diag = len(t.diag["simulator"])
        g.until(lambda: any(lvl == LEVEL_OK for lvl, _ in t.diag["simulator"][n_diag:]), "OK again")
        assert sim.core.counters.rejected_commands == n_bad
        assert np.all(np.isfinite(sim.core.state))
        # every status names the model stepped (a bag's reader needs no defaults)
        _, values = t.diag["simulator"][-1]
        assert {k: float(values[f"model.{k}"]) for k in asdict(PARAMS)} == asdict(PARAMS)
    finally:
        g.close()


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_steps_lowered_below_the_current_step_finishes_the_run(ctx, mode):
    """`steps` set at run time below the step reached: the run finishes where it is
    (no further step, a finished status), and its real_time_factor is frozen."""
    sim = make_simulator(ctx, mode, command_error_timeout=30.0)
    assert math.isnan(sim.real_time_factor())  # not started
    g = Graph(ctx, sim)
    t = g.tester
    try:
        g.until(lambda: t.thrust_pub.get_subscription_count() >= 1, "thrust match", MATCH_TIMEOUT)
        hover = thrust_to_msg(np.full(2, PARAMS.hover_thrust))
        answered: set[int] = set()

        def answer_and_count() -> int:
            # lockstep steps on answers; realtime steps anyway (hover held)
            if mode == "lockstep" and sim.core.step_index not in answered and sim.started:
                answered.add(sim.core.step_index)
                t.thrust_pub.publish(hover)
            return sim.core.step_index

        g.until(lambda: answer_and_count() >= 8, "eight steps")
        k_set = sim.core.step_index  # (nothing spins during the call below)
        assert sim.set_parameters([Parameter("steps", value=3)])[0].successful
        t.thrust_pub.publish(hover)  # (lockstep: an answer that must not step it)
        g.until(lambda: sim.finished, "finished")
        k_end = sim.core.step_index
        assert k_end == k_set  # not one step more
        rtf = sim.real_time_factor()
        assert 0.0 < rtf and math.isfinite(rtf)
        spin_until(g.executor, lambda: False, 0.3)  # (no condition: time passes)
        assert sim.core.step_index == k_end  # no further step
        assert sim.real_time_factor() == rtf  # frozen at the finish
        g.until(lambda: sim_diag_with(t, finished=True, step=k_end), "the finished status")
        if mode == "realtime":  # stepping at 1/dt until then
            assert abs(rtf - 1.0) < 0.25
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
        assert not sim.started and states == []
        thrust_pub = listener.create_publisher(Float64MultiArray, THRUST_TOPIC, CONTROL_QOS)
        assert spin_until(executor, lambda: len(states) >= 3, 15.0)  # state 0, re-sent
        assert {time_to_nanoseconds(m.header.stamp) for m in states} == {0}
        assert sim.core.step_index == 0 and sim.stale_ticks == 0 and sim.resent_states >= 2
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


def test_simulator_refuses_bad_pushes(ctx):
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
            (math.nan, 0.0, 0.0),
            (0.0, math.inf, 0.0),
            (0.0, 0.0, -math.inf),
            (0.0, 0.0, 2.5),  # beyond max_push
            (-1e300, 0.0, 0.0),
        ]
        for dv in bad:
            t.push_pub.publish(raw_push(dv, 0))
        g.until(lambda: sim.core.counters.rejected_disturbances == len(bad), "push refusals")
        assert not sim._pushes  # nothing queued
        step_with(hover, 1)  # the state is not pushed
        assert sim.core.counters.disturbances_applied == 0
        g.until(lambda: sim_diag_with(t, step=1, rejected_disturbances=len(bad)), "diagnostics")

        # A valid push (on the bound) is applied after the step it is stamped with.
        good = np.array([0.5, -2.0, 1.0])
        t.push_pub.publish(disturbance_to_msg(good, PARAMS.dt))
        g.until(lambda: 1 in sim._pushes, "valid push queued")
        step_with(hover, 2, good)
        assert sim.core.counters.disturbances_applied == 1

        # Two different valid pushes for the same step add up beyond max_push: both
        # were accepted, so both are applied (this used to raise inside the callback).
        t.push_pub.publish(disturbance_to_msg(np.array([1.5, 0.0, 0.0]), 2 * PARAMS.dt))
        t.push_pub.publish(disturbance_to_msg(np.array([1.25, 0.0, 0.0]), 2 * PARAMS.dt))
        g.until(lambda: np.array_equal(sim._pushes.get(2, 0.0), [2.75, 0.0, 0.0]), "two pushes")
        step_with(hover, 3, np.array([2.75, 0.0, 0.0]))

        # max_push lowered after a push was accepted: the queued push still applies.
        t.push_pub.publish(disturbance_to_msg(np.array([0.0, 1.0, 0.0]), 3 * PARAMS.dt))
        g.until(lambda: 3 in sim._pushes, "push queued")
        assert sim.set_parameters([Parameter("max_push", value=0.5)])[0].successful
        step_with(hover, 4, np.array([0.0, 1.0, 0.0]))
        t.push_pub.publish(disturbance_to_msg(np.array([0.0, 1.0, 0.0]), 4 * PARAMS.dt))
        g.until(lambda: sim.core.counters.rejected_disturbances == len(bad) + 1, "new bound")
        step_with(hover, 5)
        assert sim.core.counters.disturbances_applied == 3
        g.until(
            lambda: sim_diag_with(
                t, step=5, rejected_disturbances=len(bad) + 1, disturbances_applied=3
            ),
            "diagnostics after the pushes",
        )

        # A push stamped ahead waits for its step; one for a step already taken
        # is applied after the next step and counted as late.
        ahead = np.array([0.0, 0.0, 0.3])
        t.push_pub.publish(disturbance_to_msg(ahead, 7 * PARAMS.dt))
        g.until(lambda: 7 in sim._pushes, "push for step 7 queued")
        step_with(hover, 6)  # 5 -> 6: not yet
        step_with(hover, 7)
        step_with(hover, 8, ahead)  # 7 -> 8: now
        late = np.array([0.2, 0.0, 0.0])
        t.push_pub.publish(disturbance_to_msg(late, 4 * PARAMS.dt))
        g.until(lambda: 4 in sim._pushes, "late push queued")
        step_with(hover, 9, late)
        assert sim.late_disturbances == 1 and sim.core.counters.disturbances_applied == 5
        g.until(lambda: sim_diag_with(t, step=9, late_disturbances=1), "late push counted")

        # The same push again (re-sent for a re-sent state) is taken once; a push
        # stamped more than 10 s of sim time ahead (a wall-clock stamp) is refused.
        again = np.array([0.0, 0.1, 0.0])
        t.push_pub.publish(disturbance_to_msg(again, 9 * PARAMS.dt))
        t.push_pub.publish(disturbance_to_msg(again, 9 * PARAMS.dt))
        t.push_pub.publish(disturbance_to_msg(again, 1.7e9))
        n_rejected = len(bad) + 2
        g.until(lambda: sim.core.counters.rejected_disturbances == n_rejected, "far stamp refused")
        step_with(hover, 10, again)  # once, not twice
        assert not sim._pushes
        assert np.all(np.isfinite(sim.core.state))
    finally:
        g.close()


def test_lockstep_hand_shake_takes_a_refused_or_re_sent_push_as_arrived(ctx):
    """With lockstep_disturbance_period the simulator waits for each period step's push;
    a refused one also ends the wait (nothing would ever come), applied as nothing."""
    sim = make_simulator(ctx, "lockstep", max_push=1.0, lockstep_disturbance_period=2)
    g = Graph(ctx, sim)
    t = g.tester
    hover = np.full(2, PARAMS.hover_thrust)
    try:
        g.simulator_at_state_0()
        x0 = sim.core.state.copy()
        t.thrust_pub.publish(thrust_to_msg(hover))
        g.until(lambda: sim._answer is not None, "the command for state 0")
        assert sim.core.step_index == 0  # holding it: push 0 has not come
        t.push_pub.publish(disturbance_to_msg(np.array([5.0, 0.0, 0.0]), 0.0))  # > max_push
        g.until(lambda: 1 in t.steps_seen(), "state 1 after the refused push")
        np.testing.assert_array_equal(sim.core.state, euler_step(x0, hover, PARAMS))
        t.thrust_pub.publish(thrust_to_msg(hover))  # step 1 is no period step
        g.until(lambda: 2 in t.steps_seen(), "state 2")
        x2 = sim.core.state.copy()
        t.thrust_pub.publish(thrust_to_msg(hover))
        push = np.array([0.0, 0.5, 0.0])
        for _ in range(2):  # a re-send of the same push counts once
            t.push_pub.publish(disturbance_to_msg(push, 2 * PARAMS.dt))
        g.until(lambda: 3 in t.steps_seen(), "state 3")
        expected = euler_step(x2, hover, PARAMS)
        expected[[VX, VY, OMEGA]] += push
        np.testing.assert_array_equal(sim.core.state, expected)
        assert sim.core.counters.rejected_disturbances == 1
        assert sim.core.counters.disturbances_applied == 1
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
        mpc_diag = t.diag["mpc"]

        def send_and_expect_answer(msg, what):
            n_thrust, n_diag = len(t.thrusts), len(mpc_diag)
            t.state_pub.publish(msg)
            g.until(lambda: len(t.thrusts) == n_thrust + 1 and len(mpc_diag) > n_diag, what)
            u = msg_to_thrust(t.thrusts[-1])
            assert np.all(np.isfinite(u)) and u.min() >= 0.0 and u.max() <= 10.0
            return u, mpc_diag[-1]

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
            level, values = mpc_diag[-1]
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
            level, values = mpc_diag[-1]
            assert level == LEVEL_ERROR
            assert values["rejected_states"] == str(len(bad) + 1 + i)
            assert len(t.thrusts) == n_thrust
        n_rejected = len(bad) + 2
        assert mpc.ticker.counters.time_jumps == 0

        # The MPC answers the next good state, warm-started as before.
        _, (level, values) = send_and_expect_answer(odometry(x, 20), "answer to state 20")
        assert level != LEVEL_ERROR
        assert values["step"] == "20" and values["ticks"] == "2"
        assert values["rejected_states"] == str(n_rejected) and values["time_jumps"] == "0"

        # A stamp going backwards (a simulator restart): counted, warm start reset,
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
