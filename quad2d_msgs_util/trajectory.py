"""Trajectory <-> ``trajectory_msgs/msg/MultiDOFJointTrajectory`` (the ``quad2d/trajectory`` topic).

One joint (the body, ``quad2d/base_link``); per point, in the ``world`` frame
of :mod:`quad2d_msgs_util.state` (x right, y up)::

    transforms[0].translation     = (px, py, 0)
    transforms[0].rotation        = theta about +z
    velocities[0].linear          = (vx, vy, 0)       angular = (0, 0, omega)
    accelerations[0].linear       = (ax, ay, 0)       angular = (0, 0, alpha)   (optional)
    time_from_start               = s after header.stamp

theta is unwrapped along the trajectory: each point's angle is taken nearest
the previous one (successive points must differ by less than pi), the first
nearest ``theta_hint``.  A zero ``header.stamp`` means "from the next tick".
``header.frame_id`` is not read: the points are in the fixed frame the states
are in (``world``; a ``map`` or ``odom`` a sender names is taken as that).
Points without velocities (all of them) get the slopes of the positions;
accelerations are all there or all absent.  Invalid messages raise
:class:`~quad2d_sim.errors.InvalidInputError` naming the reason.
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Transform, Twist
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

from quad2d_msgs_util._validate import finite_scalar
from quad2d_msgs_util.stamps import (
    NS_PER_S,
    nanoseconds_to_time,
    seconds_to_nanoseconds,
    time_to_nanoseconds,
)
from quad2d_msgs_util.state import (
    BASE_FRAME,
    WORLD_FRAME,
    quaternion_to_yaw,
    unwrap_to_hint,
    yaw_to_quaternion,
)
from quad2d_sim.errors import InvalidInputError
from quad2d_sim.trajectory import Trajectory

__all__ = ["TRAJECTORY_JOINT", "msg_to_trajectory", "trajectory_to_msg"]

TRAJECTORY_JOINT = BASE_FRAME  # the one joint: the body


def _twist(values) -> Twist:
    t = Twist()
    t.linear.x, t.linear.y = float(values[0]), float(values[1])
    t.angular.z = float(values[2])
    return t


def trajectory_to_msg(
    trajectory: Trajectory,
    stamp_ns: int = 0,
    frame_id: str = WORLD_FRAME,
    joint_name: str = TRAJECTORY_JOINT,
) -> MultiDOFJointTrajectory:
    """The message of ``trajectory`` starting at sim time ``stamp_ns`` (int ns, 0: next tick).

    ``time_from_start`` of point i is ``trajectory.times[i]`` rounded to the ns.
    """
    msg = MultiDOFJointTrajectory()
    msg.header.stamp = nanoseconds_to_time(stamp_ns)
    msg.header.frame_id = frame_id
    msg.joint_names = [joint_name]
    acc = trajectory.accelerations
    points = []
    for i, t in enumerate(trajectory.times.tolist()):
        px, py, theta = trajectory.poses[i].tolist()
        transform = Transform()
        transform.translation.x, transform.translation.y = px, py
        transform.rotation = yaw_to_quaternion(theta)
        sec, nanosec = divmod(seconds_to_nanoseconds(t), NS_PER_S)
        point = MultiDOFJointTrajectoryPoint(
            transforms=[transform],
            velocities=[_twist(trajectory.velocities[i])],
            accelerations=[] if acc is None else [_twist(acc[i])],
            time_from_start=Duration(sec=sec, nanosec=nanosec),
        )
        points.append(point)
    msg.points = points
    return msg


def _one(items, i: int, what: str, optional: bool = False) -> bool:
    """Whether point ``i`` has its one ``what``; refuses none (unless optional) or several."""
    if len(items) == 1:
        return True
    if len(items) == 0 and optional:
        return False
    if len(items) == 0:
        raise InvalidInputError(f"point {i}: missing {what} (one joint: {what}s[0])")
    raise InvalidInputError(f"size mismatch: point {i} has {len(items)} {what}s for one joint")


def msg_to_trajectory(
    msg: MultiDOFJointTrajectory, theta_hint: float | None = None
) -> tuple[Trajectory, int]:
    """The trajectory of a message and its ``header.stamp`` in int ns (0: from the next tick).

    Args:
        msg: the message (see the module's convention).
        theta_hint: rad; the first point's angle is unwrapped nearest it (without
            it, wrapped to (-pi, pi]).

    Raises:
        InvalidInputError: more than one joint, a missing transform, velocities
            or accelerations on some points only, a non-finite value, a zero
            quaternion, fewer than two points, times not increasing (the message
            names the point).
    """
    if len(msg.joint_names) > 1:
        raise InvalidInputError(f"one joint expected, got {len(msg.joint_names)}")
    n = len(msg.points)
    times, poses = np.empty(n), np.empty((n, 3))
    velocities, accelerations = np.zeros((n, 3)), np.zeros((n, 3))
    has_velocity, has_acceleration = np.zeros(n, bool), np.zeros(n, bool)
    hint = None if theta_hint is None else finite_scalar(theta_hint, "theta_hint (rad)")
    for i, point in enumerate(msg.points):
        _one(point.transforms, i, "transform")
        tr = point.transforms[0]
        position = np.array([tr.translation.x, tr.translation.y])
        for name, value in zip(("x", "y"), position.tolist()):
            if not math.isfinite(value):
                raise InvalidInputError(f"point {i} translation: non-finite {name} = {value}")
        theta = quaternion_to_yaw(tr.rotation, f"point {i} rotation")
        if hint is not None:
            theta = unwrap_to_hint(theta, hint)
        hint = theta
        poses[i] = (position[0], position[1], theta)
        d = point.time_from_start
        times[i] = (int(d.sec) * NS_PER_S + int(d.nanosec)) / NS_PER_S
        for items, out, flags, what in (
            (point.velocities, velocities, has_velocity, "velocity"),
            (point.accelerations, accelerations, has_acceleration, "acceleration"),
        ):
            if _one(items, i, what, optional=True):
                out[i] = (items[0].linear.x, items[0].linear.y, items[0].angular.z)
                flags[i] = True
    for flags, what in ((has_velocity, "velocities"), (has_acceleration, "accelerations")):
        if flags.any() and not flags.all():
            missing = int(np.flatnonzero(~flags)[0])
            raise InvalidInputError(
                f"size mismatch: {what} on some points only (not point {missing})"
            )
    if n >= 2 and not has_velocity.any() and np.all(np.diff(times) > 0):
        velocities = np.gradient(poses, times, axis=0)  # position-only: the positions' slopes
    trajectory = Trajectory(
        times, poses, velocities, accelerations if has_acceleration.any() else None
    )
    return trajectory, time_to_nanoseconds(msg.header.stamp)
