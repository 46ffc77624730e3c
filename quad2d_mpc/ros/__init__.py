"""The controller's ROS 2 adapters: the MPC node and the planner node (only these import rclpy)."""
