"""Results a user gets: plots of states, controls and the SQP, and the report of a bag.

Reads bags with rosbags and draws with matplotlib; no rclpy.
"""
