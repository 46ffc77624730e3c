"""Rotor thrust and velocity-kick disturbance <-> their ROS messages.

``quad2d/thrust`` is ``std_msgs/msg/Float64MultiArray`` with ``data = [u1, u2]``
in N and a one-dimensional layout ``dim[0] = (label="rotor", size=2,
stride=2)``, ``data_offset = 0`` -- the ros2_control forward-command
convention.

``quad2d/disturbance`` is ``geometry_msgs/msg/TwistStamped`` carrying an
instantaneous velocity change ``dv = (dvx, dvy, domega)`` in (m/s, m/s,
rad/s), expressed in ``world``: ``twist.linear.x = dvx``, ``twist.linear.y =
dvy``, ``twist.angular.z = domega`` (other components zero and ignored).
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import TwistStamped
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from quad2d_msgs_util._validate import check_finite, finite_vector
from quad2d_msgs_util.stamps import seconds_to_time
from quad2d_msgs_util.state import WORLD_FRAME
from quad2d_sim.errors import InvalidInputError
from quad2d_sim.model import CONTROL_DIM, CONTROL_NAMES

THRUST_LABEL = "rotor"
DISTURBANCE_DIM = 3
DISTURBANCE_NAMES = ("dvx", "dvy", "domega")

__all__ = [
    "DISTURBANCE_DIM",
    "DISTURBANCE_NAMES",
    "THRUST_LABEL",
    "disturbance_to_msg",
    "msg_to_disturbance",
    "disturbance_values",
    "msg_to_thrust",
    "thrust_to_msg",
]


def thrust_to_msg(u: np.ndarray) -> Float64MultiArray:
    """``quad2d/thrust`` message of a control ``u = [u1, u2]`` (N), shape (2,).

    Raises:
        InvalidInputError: wrong shape or non-finite entries.
    """
    u = finite_vector(u, CONTROL_DIM, "thrust u = [u1, u2]")
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=THRUST_LABEL, size=CONTROL_DIM, stride=CONTROL_DIM)]
    msg.layout.data_offset = 0
    msg.data = [float(v) for v in u]
    return msg


def msg_to_thrust(msg: Float64MultiArray, require_layout: bool = True) -> np.ndarray:
    """Control ``u = [u1, u2]`` (N), shape (2,), of a ``quad2d/thrust`` message.

    The layout follows ``std_msgs/MultiArrayLayout``: one dimension of
    ``size == 2`` (design §6: labelled ``rotor``), after ``data_offset`` padding
    values at the front of ``data``.  What a one-dimensional array does not
    need is not checked: the label and the stride (publishers often leave it
    0).  With ``require_layout`` (the default, per the spec) a layout without
    dimensions is refused; without it ``data`` must be exactly the 2 values.
    Every value must be finite.

    Raises:
        InvalidInputError: any check fails; the message says which.
    """
    data = np.array(msg.data, dtype=float).reshape(-1)
    dims = list(msg.layout.dim)
    offset = int(msg.layout.data_offset)
    if not dims:
        offset = 0  # an offset without a dimension means nothing
    else:
        if len(dims) != 1:
            raise InvalidInputError(
                f"thrust message: malformed layout, expected 1 dimension, got {len(dims)}"
            )
        if dims[0].size != CONTROL_DIM:
            raise InvalidInputError(
                f"thrust message: malformed layout, expected dim[0].size == {CONTROL_DIM}, "
                f"got size={dims[0].size} (label={dims[0].label!r})"
            )
    if data.size != offset + CONTROL_DIM:
        raise InvalidInputError(
            f"thrust message: expected {CONTROL_DIM} data values [u1, u2]"
            + (f" after data_offset {offset}" if offset else "")
            + f", got {data.size} values"
        )
    if not dims and require_layout:
        raise InvalidInputError(
            "thrust message: layout is missing (layout.dim is empty); expected "
            f"dim[0] = (label={THRUST_LABEL!r}, size={CONTROL_DIM})"
        )
    data = data[offset:]
    check_finite(data, "thrust message", CONTROL_NAMES)
    return data


def disturbance_to_msg(dv: np.ndarray, stamp_s: float, frame_id: str = WORLD_FRAME) -> TwistStamped:
    """``quad2d/disturbance`` message of a velocity kick.

    Args:
        dv: ``(dvx, dvy, domega)`` in (m/s, m/s, rad/s), shape (3,).
        stamp_s: time of the kick, s (>= 0).
        frame_id: frame the kick is expressed in.

    Raises:
        InvalidInputError: wrong shape, non-finite entries, or a bad stamp.
    """
    dv = finite_vector(dv, DISTURBANCE_DIM, "disturbance dv = (dvx, dvy, domega)")
    msg = TwistStamped()
    msg.header.stamp = seconds_to_time(stamp_s)
    msg.header.frame_id = frame_id
    msg.twist.linear.x = float(dv[0])
    msg.twist.linear.y = float(dv[1])
    msg.twist.angular.z = float(dv[2])
    return msg


def disturbance_values(msg: TwistStamped) -> np.ndarray:
    """``(twist.linear.x, twist.linear.y, twist.angular.z)`` as read, shape (3,), unchecked."""
    tw = msg.twist
    return np.array([tw.linear.x, tw.linear.y, tw.angular.z], dtype=float)


def msg_to_disturbance(msg: TwistStamped) -> np.ndarray:
    """Velocity kick ``(dvx, dvy, domega)`` (m/s, m/s, rad/s), shape (3,), of a message.

    Only ``twist.linear.x``, ``twist.linear.y`` and ``twist.angular.z`` are read.

    Raises:
        InvalidInputError: one of those is NaN/inf.
    """
    dv = disturbance_values(msg)
    check_finite(dv, "disturbance message", ("twist.linear.x", "twist.linear.y", "twist.angular.z"))
    return dv
