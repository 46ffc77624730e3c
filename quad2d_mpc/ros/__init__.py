"""The controller's ROS 2 adapter: the MPC node (the only module here that imports rclpy)."""
