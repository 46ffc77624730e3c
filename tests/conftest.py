"""Test-wide environment: DDS stays on this machine, logs go to a temp folder.

Set before anything imports rclpy.  Each pytest process takes its own
``ROS_DOMAIN_ID`` (from its PID) so parallel runs never see each other.
"""

import os
import tempfile

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
_ros_home = tempfile.mkdtemp(prefix="quad2d-test-ros-")
os.environ.setdefault("ROS_HOME", _ros_home)
os.environ.setdefault("ROS_LOG_DIR", os.path.join(_ros_home, "log"))
os.environ.setdefault("MPLBACKEND", "Agg")

# The SQP's numba kernels: compiled (or loaded from their cache) once here, so
# no test's MPC process, and no timed tick, pays for the compilation.
from quad2d_mpc.compiled import warm_up  # noqa: E402

warm_up()
