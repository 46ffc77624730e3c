"""The controller's ROS 2 adapters: the MPC node, the planner node and their trajectory QoS
(the only modules of quad2d_mpc, with cli/, that import rclpy)."""
