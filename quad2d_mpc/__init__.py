"""Trajectory optimization and MPC for the planar quadrotor (pure numpy/scipy)."""
