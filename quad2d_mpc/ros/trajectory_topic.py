"""The QoS of ``quad2d/trajectory``, shared by its writer (the planner) and reader (the MPC)."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Reliable and transient local, depth 1: a reader that joins late (an MPC started
# after the planner) still gets the last trajectory, as a latched topic did in ROS 1.
TRAJECTORY_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
