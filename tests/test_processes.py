"""The one process runner (``quad2d_sim.ros.processes``) with plain Python children."""

from __future__ import annotations

import time

import pytest

from quad2d_sim.ros.processes import KILLED, ProcessGroup, log_file, ros_env


def test_ros_env_keeps_dds_local_and_private(tmp_path):
    env = ros_env(42, tmp_path, base={"PATH": "/usr/bin"}, python_path=["/repo"])
    assert env["ROS_DOMAIN_ID"] == "42" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["ROS_HOME"] == str(tmp_path) and env["ROS_LOG_DIR"] == str(tmp_path / "log")
    assert env["PYTHONPATH"] == "/repo"
    assert (
        ros_env(1, tmp_path, base={"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})[
            "ROS_AUTOMATIC_DISCOVERY_RANGE"
        ]
        == "SUBNET"
    )  # the caller's own choice (e.g. inside a test network namespace)


def test_children_log_stop_together_and_a_hung_one_is_killed(tmp_path):
    group = ProcessGroup(ros_env(42, tmp_path), tmp_path)
    ignore_sigint = "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
    group.start("robot1/talker", "json.tool", "--help")
    group.start(
        "hung",
        "timeit",
        "-n",
        "1",
        "-s",
        ignore_sigint + "print('up', flush=True)",
        "time.sleep(600)",
    )
    with pytest.raises(ValueError, match="robot1_talker.log"):
        group.start("robot1_talker", "json.tool", "--help")  # would overwrite the first log
    assert log_file(tmp_path, "robot1/talker") == tmp_path / "robot1_talker.log"
    deadline = time.monotonic() + 30.0
    while "up" not in group["hung"].log() and time.monotonic() < deadline:
        time.sleep(0.05)  # SIGINT ignored from here on
    assert group["robot1/talker"].wait(30.0) == 0 and group.died() is group["robot1/talker"]
    assert group.died(expected=["robot1/talker"]) is None
    codes = group.stop_all(timeout=3.0, together=True)
    assert codes == {"robot1/talker": 0, "hung": KILLED}
    assert "usage" in group["robot1/talker"].log().lower()
