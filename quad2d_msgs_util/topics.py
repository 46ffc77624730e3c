"""The graph's topics: names and message types, once (no rclpy, no QoS).

Names are relative, so ``--ros-args -r __ns:=/robot1`` moves them all; the
two global ones (``/clock``, ``/diagnostics``) are absolute.  Types are the
``pkg/msg/Name`` strings of the ROS 2 type system (what rosbag2 writes).
"""

from __future__ import annotations

STATE_TOPIC = "quad2d/state"
THRUST_TOPIC = "quad2d/thrust"
DISTURBANCE_TOPIC = "quad2d/disturbance"
PLAN_TOPIC = "quad2d/plan"
REFERENCE_TOPIC = "quad2d/reference"
TRAJECTORY_TOPIC = "quad2d/trajectory"
MARKER_TOPIC = "quad2d/markers"
CLOCK_TOPIC = "/clock"
DIAGNOSTICS_TOPIC = "/diagnostics"

ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
THRUST_TYPE = "std_msgs/msg/Float64MultiArray"
DISTURBANCE_TYPE = "geometry_msgs/msg/TwistStamped"
PATH_TYPE = "nav_msgs/msg/Path"
TRAJECTORY_TYPE = "trajectory_msgs/msg/MultiDOFJointTrajectory"
MARKER_TYPE = "visualization_msgs/msg/MarkerArray"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"

# Every topic the stack publishes, with its type.
TOPIC_TYPES: dict[str, str] = {
    STATE_TOPIC: ODOMETRY_TYPE,
    THRUST_TOPIC: THRUST_TYPE,
    DISTURBANCE_TOPIC: DISTURBANCE_TYPE,
    PLAN_TOPIC: PATH_TYPE,
    REFERENCE_TOPIC: PATH_TYPE,
    TRAJECTORY_TOPIC: TRAJECTORY_TYPE,
    MARKER_TOPIC: MARKER_TYPE,
    CLOCK_TOPIC: CLOCK_TYPE,
    DIAGNOSTICS_TOPIC: DIAGNOSTICS_TYPE,
}


# The ones the control loop runs on (the nodes publish them with a deeper, reliable QoS).
CONTROL_TOPICS = (STATE_TOPIC, THRUST_TOPIC, DISTURBANCE_TOPIC)


def our_topic(resolved_name: str) -> str | None:
    """Which of our topics a fully qualified name is (``/robot1/quad2d/state`` ->
    ``quad2d/state``), or None for someone else's."""
    if resolved_name in TOPIC_TYPES:
        return resolved_name
    for name in TOPIC_TYPES:
        if not name.startswith("/") and resolved_name.endswith("/" + name):
            return name
    return None
