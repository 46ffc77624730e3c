"""Trajectory <-> MultiDOFJointTrajectory: the convention, the round trip, the refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("trajectory_msgs")

from geometry_msgs.msg import Transform, Twist  # noqa: E402
from trajectory_msgs.msg import MultiDOFJointTrajectory  # noqa: E402

from quad2d_msgs_util import msg_to_trajectory, trajectory_to_msg  # noqa: E402
from quad2d_sim.errors import InvalidInputError  # noqa: E402
from quad2d_sim.trajectory import Trajectory  # noqa: E402


def flip(n: int = 41, accelerations: bool = True) -> Trajectory:
    """One full turn (theta 0 -> 2 pi) while moving up, over 1.6 s."""
    t = 0.04 * np.arange(n)
    theta = 2 * math.pi * t / t[-1]
    poses = np.column_stack([np.sin(t), t**2, theta])
    v = np.column_stack([np.cos(t), 2 * t, np.full(n, 2 * math.pi / t[-1])])
    a = np.column_stack([-np.sin(t), np.full(n, 2.0), np.zeros(n)])
    return Trajectory(t, poses, v, a if accelerations else None)


def test_the_field_convention():
    traj = flip()
    msg = trajectory_to_msg(traj, stamp_ns=1_500_000_000)
    assert msg.header.frame_id == "world" and msg.joint_names == ["quad2d/base_link"]
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 500_000_000)
    p = msg.points[10]
    tr, vel, acc = p.transforms[0], p.velocities[0], p.accelerations[0]
    assert (tr.translation.x, tr.translation.y, tr.translation.z) == (
        traj.poses[10, 0],
        traj.poses[10, 1],
        0.0,
    )
    theta = traj.poses[10, 2]
    assert tr.rotation.z == pytest.approx(math.sin(theta / 2))
    assert tr.rotation.w == pytest.approx(math.cos(theta / 2))
    assert (vel.linear.x, vel.linear.y, vel.angular.z) == tuple(traj.velocities[10])
    assert (acc.linear.x, acc.linear.y, acc.angular.z) == tuple(traj.accelerations[10])
    assert (p.time_from_start.sec, p.time_from_start.nanosec) == (0, 400_000_000)


def test_round_trip_unwraps_theta_along_the_trajectory():
    traj = flip()
    back, stamp_ns = msg_to_trajectory(trajectory_to_msg(traj, stamp_ns=7))
    assert stamp_ns == 7
    np.testing.assert_array_equal(np.round(back.times * 1e9), np.round(traj.times * 1e9))  # to ns
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-12)  # theta ends at 2 pi
    np.testing.assert_array_equal(back.velocities, traj.velocities)
    np.testing.assert_array_equal(back.accelerations, traj.accelerations)
    shifted, _ = msg_to_trajectory(trajectory_to_msg(traj), theta_hint=4 * math.pi)
    np.testing.assert_allclose(shifted.poses[:, 2], traj.poses[:, 2] + 4 * math.pi, atol=1e-12)


def test_accelerations_optional_and_positions_alone_get_their_slopes():
    back, _ = msg_to_trajectory(trajectory_to_msg(flip(accelerations=False)))
    assert back.accelerations is None
    msg = trajectory_to_msg(flip(accelerations=False))
    for p in msg.points:
        p.velocities = []
    back, _ = msg_to_trajectory(msg)
    np.testing.assert_allclose(back.velocities[20], flip().velocities[20], rtol=1e-2)


def _bad(edit):
    msg = trajectory_to_msg(flip())
    edit(msg)
    return msg


@pytest.mark.parametrize(
    "edit, reason",
    [
        (lambda m: setattr(m.points[3].transforms[0].translation, "x", math.nan), "non-finite"),
        (lambda m: setattr(m.points[3].velocities[0].linear, "y", math.inf), "non-finite vy"),
        (lambda m: setattr(m.points[3].transforms[0].rotation, "w", math.nan), "rotation"),
        (lambda m: setattr(m, "points", m.points[:1]), "fewer than two"),
        (lambda m: setattr(m.points[5], "time_from_start", m.points[4].time_from_start), "times"),
        (lambda m: setattr(m.points[2], "transforms", []), "missing transform"),
        (lambda m: m.points[2].transforms.append(Transform()), "size mismatch"),
        (lambda m: setattr(m.points[2], "accelerations", []), "size mismatch"),
        (lambda m: m.points[2].velocities.append(Twist()), "size mismatch"),
        (lambda m: setattr(m, "joint_names", ["a", "b"]), "one joint"),
    ],
)
def test_bad_messages_are_refused_with_the_reason(edit, reason):
    with pytest.raises(InvalidInputError, match=reason):
        msg_to_trajectory(_bad(edit))


def test_an_empty_message_is_refused():
    with pytest.raises(InvalidInputError, match="fewer than two"):
        msg_to_trajectory(MultiDOFJointTrajectory())
