"""Pure conversions between quad2d's numpy arrays and ROS 2 messages.

No rclpy here, only message classes and numpy (in the spirit of
``sensor_msgs_py.point_cloud2``), so every function is testable without a
running ROS graph.  Invalid inputs raise
:class:`quad2d_sim.errors.InvalidInputError`.

Frame convention: the vertical flight plane is mapped onto the x-y plane of
the ``world`` frame with x horizontal and **y up**; theta is a rotation about
+z.  See :mod:`quad2d_msgs_util.state` for the exact field mapping.
"""

from quad2d_msgs_util.commands import (
    DISTURBANCE_DIM,
    DISTURBANCE_NAMES,
    THRUST_LABEL,
    disturbance_to_msg,
    disturbance_values,
    msg_to_disturbance,
    msg_to_thrust,
    thrust_to_msg,
)
from quad2d_msgs_util.diagnostics import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_STALE,
    LEVEL_WARN,
    DiagnosticValue,
    diagnostic_array,
    diagnostic_level,
    diagnostic_status,
    diagnostic_values,
    format_value,
)
from quad2d_msgs_util.markers import quadrotor_markers
from quad2d_msgs_util.stamps import (
    NS_PER_S,
    clock_msg,
    nanoseconds_to_time,
    seconds_to_nanoseconds,
    seconds_to_time,
    time_to_nanoseconds,
    time_to_seconds,
)
from quad2d_msgs_util.state import (
    BASE_FRAME,
    WORLD_FRAME,
    odometry_to_state,
    path_to_states,
    quaternion_to_yaw,
    state_to_odometry,
    states_to_path,
    unwrap_to_hint,
    wrap_angle,
    yaw_to_quaternion,
)
from quad2d_msgs_util.trajectory import TRAJECTORY_JOINT, msg_to_trajectory, trajectory_to_msg

__all__ = [
    "BASE_FRAME",
    "DISTURBANCE_DIM",
    "DISTURBANCE_NAMES",
    "LEVEL_ERROR",
    "LEVEL_OK",
    "LEVEL_STALE",
    "LEVEL_WARN",
    "NS_PER_S",
    "THRUST_LABEL",
    "TRAJECTORY_JOINT",
    "WORLD_FRAME",
    "DiagnosticValue",
    "clock_msg",
    "diagnostic_array",
    "diagnostic_level",
    "diagnostic_status",
    "diagnostic_values",
    "disturbance_to_msg",
    "disturbance_values",
    "format_value",
    "msg_to_disturbance",
    "msg_to_thrust",
    "msg_to_trajectory",
    "nanoseconds_to_time",
    "odometry_to_state",
    "path_to_states",
    "quadrotor_markers",
    "quaternion_to_yaw",
    "seconds_to_nanoseconds",
    "seconds_to_time",
    "state_to_odometry",
    "states_to_path",
    "thrust_to_msg",
    "time_to_nanoseconds",
    "time_to_seconds",
    "trajectory_to_msg",
    "unwrap_to_hint",
    "wrap_angle",
    "yaw_to_quaternion",
]
