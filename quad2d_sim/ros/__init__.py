"""The simulator side's ROS 2 adapters: the simulator, disturbance and recorder nodes.

Everything that imports rclpy on this side lives here; the physics is in the
pure modules one level up.
"""
