"""Planar quadrotor model and simulator core (no ROS imports outside *_node modules)."""
