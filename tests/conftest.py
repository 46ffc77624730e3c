"""Test-wide environment: DDS stays on this machine, logs go to a temp folder.

Set before anything imports rclpy.  Each pytest process takes its own
``ROS_DOMAIN_ID`` (from its PID) so parallel runs never see each other.
"""

import os
import tempfile

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 87))  # tests/ros_helpers.py
_ros_home = tempfile.mkdtemp(prefix="quad2d-test-ros-")
os.environ.setdefault("ROS_HOME", _ros_home)
os.environ.setdefault("ROS_LOG_DIR", os.path.join(_ros_home, "log"))
os.environ.setdefault("MPLBACKEND", "Agg")

# The SQP's numba kernels: compiled (or loaded from their cache) once here, so
# no test's MPC process, and no timed tick, pays for the compilation.
from quad2d_mpc.compiled import warm_up  # noqa: E402

warm_up()


def pytest_configure(config):
    """Under `colcon test` (colcon sets COLCON) without a `-m`: the tests without DDS or
    processes, the quick selection; `colcon test --pytest-args -m dds` runs the rest."""
    if os.environ.get("COLCON") and not config.option.markexpr:
        config.option.markexpr = "not dds"
