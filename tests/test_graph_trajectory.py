"""Trajectories on quad2d/trajectory flown by the MPC (reference topic), lockstep, real DDS.

A climb published once before the simulator starts; bad messages refused
mid-run while the flight goes on; a hover point replacing the climb from its
stamp; the planner node's loop.  Each run equals the offline closed loop
(the same ticker offered the same messages) to 1e-9.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

from geometry_msgs.msg import Transform  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from trajectory_msgs.msg import MultiDOFJointTrajectory  # noqa: E402

from bench.trajectory_graph import CLIMB_END, climb  # noqa: E402
from quad2d_mpc.closed_loop import tracking_rmse  # noqa: E402
from quad2d_mpc.reference import TrajectoryReference  # noqa: E402
from quad2d_mpc.ros.mpc_node import MpcNode  # noqa: E402
from quad2d_mpc.ros.planner_node import PlannerNode  # noqa: E402
from quad2d_mpc.ros.trajectory_topic import TRAJECTORY_QOS  # noqa: E402
from quad2d_msgs_util import (  # noqa: E402
    LEVEL_OK,
    LEVEL_WARN,
    msg_to_thrust,
    msg_to_trajectory,
    trajectory_to_msg,
)
from quad2d_msgs_util.topics import TRAJECTORY_TOPIC  # noqa: E402
from quad2d_sim.model import PX, PY, THETA, QuadrotorParams  # noqa: E402
from quad2d_sim.ros.simulator_node import SimulatorNode  # noqa: E402
from quad2d_sim.trajectory import Trajectory  # noqa: E402
from tests.ros_helpers import Observer, ros_context, spin_until  # noqa: E402
from tests.scenarios import offline_run, unwrapped_states  # noqa: E402

DT = QuadrotorParams().dt
HOVER_POINT, HOVER_STEP = (-0.5, 1.5), 110  # the replacement and the step it starts at


def hover(point) -> Trajectory:
    return Trajectory([0.0, 1.0], [[*point, 0.0]] * 2, np.zeros((2, 3)))


def bad_messages() -> list[tuple[MultiDOFJointTrajectory, str]]:
    """One message per way to be wrong, with the reason the MPC must give."""

    def edited(edit) -> MultiDOFJointTrajectory:
        msg = trajectory_to_msg(hover(HOVER_POINT))
        edit(msg)
        return msg

    return [
        (edited(lambda m: setattr(m.points[1].transforms[0].translation, "y", math.nan)), "nan"),
        (edited(lambda m: setattr(m, "points", m.points[:1])), "fewer than two points"),
        (
            edited(lambda m: setattr(m.points[1], "time_from_start", m.points[0].time_from_start)),
            "times not increasing",
        ),  # fmt: skip
        (edited(lambda m: setattr(m.points[0], "transforms", [])), "missing transform"),
        (edited(lambda m: m.points[0].transforms.append(Transform())), "size mismatch"),
        (edited(lambda m: setattr(m.header.stamp, "sec", 1_700_000_000)), "ahead of the states"),
    ]


class TrajectoryWriter(Node):
    """Publishes trajectories and keeps every one it reads (the planner's too)."""

    def __init__(self, **kwargs):
        super().__init__("test_trajectory_writer", **kwargs)
        self.pub = self.create_publisher(MultiDOFJointTrajectory, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
        self.read: list[MultiDOFJointTrajectory] = []
        self.create_subscription(
            MultiDOFJointTrajectory, TRAJECTORY_TOPIC, self.read.append, TRAJECTORY_QOS
        )


def fly(steps: int, first: list, later=None, planner_cls=None) -> dict:
    """Lockstep MPC (reference topic) + simulator; ``first`` messages are published (each
    taken) before the simulator starts, ``later(writer, spin, observer, mpc)`` mid-run;
    ``planner_cls``: a planner node started once state 0 is out (the MPC holds it for
    the first trajectory: trajectory_wait)."""
    with ros_context() as ctx:
        observer = Observer(context=ctx)
        writer = TrajectoryWriter(context=ctx)
        overrides = [Parameter("lockstep", value=True), Parameter("reference", value="topic")]
        mpc = MpcNode(context=ctx, parameter_overrides=overrides)
        nodes = [observer, writer, mpc]
        executor = SingleThreadedExecutor(context=ctx)
        for node in nodes:
            executor.add_node(node)
        counters = mpc.ticker.counters

        def spin(condition, what: str, timeout: float = 60.0) -> None:
            assert spin_until(executor, condition, timeout), f"timed out: {what}"

        try:
            spin(lambda: writer.pub.get_subscription_count() >= 1, "the MPC matched")
            for i, msg in enumerate(first):
                writer.pub.publish(msg)
                spin(lambda i=i: counters.trajectories_accepted == i + 1, "a trajectory taken")
            sim = SimulatorNode(
                context=ctx,
                parameter_overrides=[
                    Parameter("mode", value="lockstep"),
                    Parameter("steps", value=steps),
                    Parameter("wait_for_subscribers", value=2),
                ],
            )
            nodes.append(sim)
            executor.add_node(sim)
            if planner_cls is not None:  # after the simulator: state 0 waits for the plan
                spin(lambda: observer.has_state(0), "state 0")
                nodes.append(planner_cls(context=ctx))
                executor.add_node(nodes[-1])
                spin(lambda: counters.trajectories_accepted == len(first) + 1, "the plan taken")
            if later is not None:
                later(writer, spin, observer, mpc)
            spin(
                lambda: sim.stepper.finished and len(observer.thrusts) >= steps + 1,
                f"lockstep run stalled at step {sim.core.step_index}",
                timeout=600.0,
            )
            spin_until(executor, lambda: False, timeout=0.3)  # let stragglers arrive
            return {
                # by step: a state 0 that waited for the plan was re-sent meanwhile
                "x": unwrapped_states(
                    [observer.state_msgs[k] for k in sorted(observer.state_msgs)]
                ),
                "u": np.array([msg_to_thrust(m) for m in observer.thrusts]),
                "diag": list(observer.mpc_diag),
                "counters": counters,
                "trajectories": list(writer.read),
            }
        finally:
            executor.shutdown()
            for node in nodes:
                node.destroy_node()


def offline(steps: int, messages: list) -> tuple[np.ndarray, np.ndarray]:
    """The offline closed loop whose MPC was offered ``messages`` before state 0."""

    def offer(ticker) -> None:
        for msg in messages:
            trajectory, stamp_ns = msg_to_trajectory(msg, theta_hint=ticker.theta_hint(0))
            ticker.reference_input.offer(trajectory, stamp_ns)

    return offline_run(seed=None, steps=steps, mpc_values={"reference": "topic"}, before=offer)


CLIMB_STEPS = 150


@pytest.fixture(scope="module")
def climb_run():
    return fly(CLIMB_STEPS, [trajectory_to_msg(climb())])


def test_a_climb_published_before_the_start_is_flown(climb_run):
    x = climb_run["x"]
    assert x.shape == (CLIMB_STEPS + 1, 6)
    assert math.dist(x[-1, [PX, PY]], CLIMB_END) < 0.05
    reference = TrajectoryReference(climb(), QuadrotorParams()).states(0, CLIMB_STEPS + 1)
    assert tracking_rmse(x, reference) < 0.15
    x_off, u_off = offline(CLIMB_STEPS, [trajectory_to_msg(climb())])
    np.testing.assert_allclose(x, x_off, atol=1e-9, rtol=0)
    np.testing.assert_allclose(climb_run["u"], u_off, atol=1e-9, rtol=0)


def test_bad_trajectories_are_refused_mid_run_and_a_replacement_takes_over(climb_run):
    bad = bad_messages()
    replacement = trajectory_to_msg(hover(HOVER_POINT), stamp_ns=round(HOVER_STEP * DT * 1e9))

    def later(writer, spin, observer, mpc):
        counters = mpc.ticker.counters
        spin(lambda: observer.last_step() >= 30, "step 30")
        for i, (msg, _) in enumerate(bad):
            writer.pub.publish(msg)
            spin(lambda i=i: counters.trajectories_refused == i + 1, "a refusal")
        writer.pub.publish(replacement)
        spin(lambda: counters.trajectories_accepted == 2, "the replacement taken")
        assert mpc.ticker.last_step < HOVER_STEP  # taken before it starts

    steps = 200
    run = fly(steps, [trajectory_to_msg(climb())], later)
    refusals = [d for d in run["diag"] if d.message.startswith("trajectory refused")]
    assert [d.level for d in refusals] == [LEVEL_WARN] * len(bad)
    for d, (_, reason) in zip(refusals, bad):
        assert reason in d.message.lower(), d.message
    accepted = [d for d in run["diag"] if d.message.startswith("trajectory accepted")]
    assert [d.level for d in accepted] == [LEVEL_OK, LEVEL_OK]
    assert accepted[1].values["trajectory_start_step"] == str(HOVER_STEP)
    x = run["x"]
    # the refused ones changed nothing: the climb is flown as without them until the
    # MPC previews the replacement (its horizon, 50 steps, before HOVER_STEP)
    np.testing.assert_allclose(x[: HOVER_STEP - 50], climb_run["x"][: HOVER_STEP - 50], atol=1e-9)
    assert math.dist(x[-1, [PX, PY]], HOVER_POINT) < 0.05
    x_off, u_off = offline(steps, [trajectory_to_msg(climb()), replacement])
    np.testing.assert_allclose(x, x_off, atol=1e-9, rtol=0)
    np.testing.assert_allclose(run["u"], u_off, atol=1e-9, rtol=0)


def test_the_planner_nodes_loop_is_flown_with_its_thrusts_fed_forward():
    steps = 175  # the plan (one loop, 50 steps of rest) and 25 steps more
    run = fly(steps, [], planner_cls=PlannerNode)
    (plan_msg,) = run["trajectories"]
    plan, stamp_ns = msg_to_trajectory(plan_msg, theta_hint=0.0)
    assert stamp_ns == 0 and plan.accelerations is not None and len(plan) == 151
    assert run["counters"].ticks == steps + 1  # state 0 was answered once the plan was in
    x = run["x"]
    d = x[: len(plan), [PX, PY]] - plan.poses[:, :2]
    assert float(np.sqrt(np.mean(np.sum(d * d, axis=1)))) < 0.05
    assert abs(x[len(plan) - 1, THETA] - plan.poses[-1, 2]) < 0.1
    x_off, u_off = offline(steps, [plan_msg])
    np.testing.assert_allclose(x, x_off, atol=1e-9, rtol=0)
    np.testing.assert_allclose(run["u"], u_off, atol=1e-9, rtol=0)
