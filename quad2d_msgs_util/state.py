"""Quadrotor state <-> ``nav_msgs/msg/Odometry`` and state trajectory <-> ``nav_msgs/msg/Path``.

Frame convention: the quadrotor flies in a vertical plane, which is mapped
onto the x-y plane of the ROS ``world`` frame with **x horizontal (right) and
y up** (gravity points along -y), z out of the plane.  The pitch angle theta
of the planar model is a rotation about +z (counter-clockwise positive, so a
positive theta tilts the thrust towards -x), and ``omega`` is the angular
rate about +z.

Field mapping for ``x = [px, vx, py, vy, theta, omega]`` (m, m/s, m, m/s,
rad, rad/s)::

    pose.pose.position      = (px, py, 0)
    pose.pose.orientation   = (x=0, y=0, z=sin(theta/2), w=cos(theta/2))
    twist.twist.linear      = (vx, vy, 0)        # expressed in world,
    twist.twist.angular     = (0, 0, omega)      # not in child_frame_id

Note that REP 105 expresses ``Odometry.twist`` in ``child_frame_id``; this
project's spec deliberately uses world-frame velocities, so no rotation is
applied.  Covariances are left at zero (the simulator publishes ground truth).

A quaternion cannot carry whole turns, so the angle read back is wrapped to
(-pi, pi]; pass ``theta_hint`` to recover the unwrapped angle nearest the hint.
"""

from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import PoseStamped, Quaternion
from nav_msgs.msg import Odometry, Path

from quad2d_msgs_util._validate import check_finite, finite_scalar, finite_vector
from quad2d_msgs_util.stamps import seconds_to_time, time_to_seconds
from quad2d_sim.errors import InvalidInputError
from quad2d_sim.model import OMEGA, PX, PY, STATE_DIM, THETA, VX, VY

WORLD_FRAME = "world"
BASE_FRAME = "quad2d/base_link"

__all__ = [
    "BASE_FRAME",
    "WORLD_FRAME",
    "odometry_to_state",
    "path_to_states",
    "quaternion_to_yaw",
    "state_to_odometry",
    "states_to_path",
    "unwrap_to_hint",
    "wrap_angle",
    "yaw_to_quaternion",
]


def wrap_angle(theta: float) -> float:
    """Wrap an angle (rad) to the half-open interval (-pi, pi]."""
    wrapped = math.remainder(theta, math.tau)  # exact, in [-pi, pi]
    return math.pi if wrapped <= -math.pi else wrapped


def unwrap_to_hint(theta: float, hint: float) -> float:
    """``theta + 2 pi k`` for the integer ``k`` that brings it nearest ``hint`` (rad)."""
    return theta + math.tau * round((hint - theta) / math.tau)


def yaw_to_quaternion(theta: float) -> Quaternion:
    """Unit quaternion of a rotation by ``theta`` (rad) about +z."""
    half = 0.5 * theta
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def quaternion_to_yaw(q: Quaternion, what: str = "orientation quaternion") -> float:
    """Rotation angle about +z (rad, wrapped to (-pi, pi]) of a quaternion.

    Uses the yaw of the z-y-x Euler decomposition, which does not require the
    quaternion to be normalized; for a pure z rotation it is exactly the
    rotation angle.  Any tilt out of the plane (x, y components) is ignored.

    Args:
        q: the quaternion (any non-zero norm).
        what: names the quaternion in error messages.

    Raises:
        InvalidInputError: a component is non-finite, or the quaternion is zero.
    """
    comps = np.array([q.x, q.y, q.z, q.w], dtype=float)
    check_finite(comps, what, ("x", "y", "z", "w"))
    x, y, z, w = comps
    if not np.any(comps):
        raise InvalidInputError(f"{what}: all components are zero")
    siny = 2.0 * (w * z + x * y)
    cosy = w * w + x * x - y * y - z * z
    return wrap_angle(math.atan2(siny, cosy))


# Message field read for each state index (for error messages).
_ODOM_FIELDS = tuple(
    {
        PX: "pose.pose.position.x",
        VX: "twist.twist.linear.x",
        PY: "pose.pose.position.y",
        VY: "twist.twist.linear.y",
        THETA: "pose.pose.orientation",
        OMEGA: "twist.twist.angular.z",
    }[i]
    for i in range(STATE_DIM)
)


def _state(x: object) -> np.ndarray:
    return finite_vector(x, STATE_DIM, "state x = [px, vx, py, vy, theta, omega]")


def state_to_odometry(
    x: np.ndarray,
    stamp_s: float,
    frame_id: str = WORLD_FRAME,
    child_frame_id: str = BASE_FRAME,
) -> Odometry:
    """Odometry message of one state (the ``quad2d/state`` topic).

    Args:
        x: state, shape (6,), ``[px, vx, py, vy, theta, omega]`` in
            (m, m/s, m, m/s, rad, rad/s).
        stamp_s: sim time of the state, s (>= 0); becomes ``header.stamp``.
        frame_id: ``header.frame_id``, the frame of pose and twist.
        child_frame_id: the body frame.

    Raises:
        InvalidInputError: wrong shape, non-finite entries, or a bad stamp.
    """
    x = _state(x)
    msg = Odometry()
    msg.header.stamp = seconds_to_time(stamp_s)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    pos = msg.pose.pose.position
    pos.x, pos.y, pos.z = float(x[PX]), float(x[PY]), 0.0
    msg.pose.pose.orientation = yaw_to_quaternion(float(x[THETA]))
    msg.twist.twist.linear.x = float(x[VX])
    msg.twist.twist.linear.y = float(x[VY])
    msg.twist.twist.angular.z = float(x[OMEGA])
    return msg


def odometry_to_state(msg: Odometry, theta_hint: float | None = None) -> np.ndarray:
    """State of an Odometry message (inverse of :func:`state_to_odometry`).

    Only the fields of the mapping are read (position x/y, the orientation,
    linear x/y, angular z); the others and the frame ids are ignored.

    Args:
        msg: the message.
        theta_hint: rad.  Without it theta is wrapped to (-pi, pi]; with it,
            theta is the value ``wrapped + 2 pi k`` nearest the hint (e.g. the
            previous unwrapped angle), as needed across multi-turn loops.

    Returns:
        State, shape (6,), ``[px, vx, py, vy, theta, omega]``.

    Raises:
        InvalidInputError: a read field is NaN/inf, the quaternion is zero, or
            the hint is not finite.
    """
    pose, twist = msg.pose.pose, msg.twist.twist
    x = np.empty(STATE_DIM)
    x[PX], x[PY] = pose.position.x, pose.position.y
    x[VX], x[VY] = twist.linear.x, twist.linear.y
    x[OMEGA] = twist.angular.z
    x[THETA] = 0.0  # read from the quaternion below
    check_finite(x, "Odometry", _ODOM_FIELDS)
    theta = quaternion_to_yaw(pose.orientation, "Odometry pose.pose.orientation")
    if theta_hint is not None:
        theta = unwrap_to_hint(theta, finite_scalar(theta_hint, "theta_hint (rad)"))
    x[THETA] = theta
    return x


def states_to_path(
    x: np.ndarray,
    t0_s: float,
    dt: float,
    frame_id: str = WORLD_FRAME,
    into: Path | None = None,
) -> Path:
    """Path message of a state trajectory (``quad2d/plan``, ``quad2d/reference``).

    Row ``k`` becomes a PoseStamped (position ``(px, py, 0)``, orientation of
    theta about z) stamped ``t0_s + k * dt`` (rounded to the ns) in
    ``frame_id``.  Velocities are not carried by a Path.

    Args:
        x: states, shape (T, 6), T >= 0.
        t0_s: time of row 0, s (>= 0); also the Path's ``header.stamp``.
        dt: spacing of the rows, s (> 0).
        frame_id: frame of the Path and of every pose.
        into: a Path to overwrite and return instead of a new one (its poses are
            reused: a publisher that builds a Path every tick saves building
            T PoseStamped messages; publish serializes, so reuse is safe).

    Raises:
        InvalidInputError: wrong shape, non-finite entries, bad ``t0_s``/``dt``.
    """
    try:
        x = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"states: not convertible to a float array ({exc})") from exc
    if x.ndim != 2 or x.shape[1] != STATE_DIM:
        raise InvalidInputError(f"states: expected shape (T, {STATE_DIM}), got {x.shape}")
    check_finite(x, "states")
    t0_s = finite_scalar(t0_s, "t0_s (s)")
    dt = finite_scalar(dt, "dt (s)")
    if dt <= 0.0:
        raise InvalidInputError(f"dt (s): must be > 0, got {dt!r}")
    msg = Path() if into is None else into
    msg.header.stamp = seconds_to_time(t0_s)
    msg.header.frame_id = frame_id
    poses = list(msg.poses[: x.shape[0]])
    poses += [PoseStamped() for _ in range(x.shape[0] - len(poses))]
    # Each pose's sub-messages are filled in place (as yaw_to_quaternion would
    # fill a new quaternion): building messages dominates a Path's cost.
    for k, (ps, px, py, theta) in enumerate(
        zip(poses, x[:, PX].tolist(), x[:, PY].tolist(), x[:, THETA].tolist())
    ):
        ps.header.stamp = seconds_to_time(t0_s + k * dt)
        ps.header.frame_id = frame_id
        position, orientation = ps.pose.position, ps.pose.orientation
        position.x, position.y, position.z = px, py, 0.0
        orientation.x, orientation.y = 0.0, 0.0
        orientation.z, orientation.w = math.sin(0.5 * theta), math.cos(0.5 * theta)
    msg.poses = poses
    return msg


def path_to_states(
    msg: Path, theta_hint: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Times, positions and angles of a Path (for tests and reports).

    The angle is unwrapped along the path: each pose's angle is taken nearest
    the previous one (so consecutive poses must differ by less than pi), and
    the first one nearest ``theta_hint`` (wrapped to (-pi, pi] without it).

    Returns:
        ``(t, px, py, theta)``, each of shape (T,): stamps of the poses in s,
        positions in m, angles in rad.

    Raises:
        InvalidInputError: a position or orientation is NaN/inf, a quaternion
            is zero, or the hint is not finite.
    """
    n = len(msg.poses)
    t, px, py, theta = (np.empty(n) for _ in range(4))
    hint = None if theta_hint is None else finite_scalar(theta_hint, "theta_hint (rad)")
    for k, ps in enumerate(msg.poses):
        t[k] = time_to_seconds(ps.header.stamp)
        px[k], py[k] = ps.pose.position.x, ps.pose.position.y
        check_finite(np.array([px[k], py[k]]), f"Path pose {k}", ("position.x", "position.y"))
        angle = quaternion_to_yaw(ps.pose.orientation, f"Path pose {k} orientation")
        if hint is not None:
            angle = unwrap_to_hint(angle, hint)
        theta[k] = hint = angle
    return t, px, py, theta
