"""Time from starting ``<prefix>/lib/quad2d/mpc`` (what ``ros2 run quad2d mpc`` execs) to its
first command on /quad2d/thrust, in a shell whose PATH lacks the install's venv.

A lockstep simulator from the same prefix waits first; this process (its rclpy: run it with
the install's Python) reads the thrust topic.  Prints, per start, when the MPC printed its
first line, the compile notice (if any), "mpc ready" and its first command, in s.

    <venv>/bin/python tools/first_command.py --prefix <venv> [--starts 2] [--fresh-cache]

``--fresh-cache`` deletes the kernels' numba cache first (a fresh install's state).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

COMPILE_NOTICE = "compiling the solver's kernels"
CLEAN_PATH = "/usr/local/bin:/usr/bin:/bin"


def node_env(prefix: Path, domain: int, home: Path) -> dict[str, str]:
    """A shell without the venv: only the ROS variables and AMENT_PREFIX_PATH."""
    env = {k: v for k, v in os.environ.items() if k in ("HOME", "LANG", "USER", "TERM")}
    env.update(
        PATH=CLEAN_PATH,
        AMENT_PREFIX_PATH=str(prefix),
        ROS_DOMAIN_ID=str(domain),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        ROS_HOME=str(home),
        ROS_LOG_DIR=str(home / "log"),
        PYTHONUNBUFFERED="1",
    )
    if "NUMBA_CACHE_DIR" in os.environ:
        env["NUMBA_CACHE_DIR"] = os.environ["NUMBA_CACHE_DIR"]
    return env


class Lines:
    """A child's merged output, each line with the time it arrived (s after ``start``)."""

    def __init__(self, proc: subprocess.Popen, start: float):
        self.lines: list[tuple[float, str]] = []
        self._thread = threading.Thread(target=self._read, args=(proc, start), daemon=True)
        self._thread.start()

    def _read(self, proc, start) -> None:
        for raw in proc.stdout:
            self.lines.append((time.monotonic() - start, raw.rstrip()))

    def first(self, text: str | None = None) -> float | None:
        return next((t for t, line in self.lines if text is None or text in line), None)


def clear_kernel_cache(prefix: Path) -> int:
    """Delete the numba cache files under the prefix's quad2d_mpc; returns how many."""
    removed = 0
    for path in prefix.glob("lib/python3*/site-packages/quad2d_mpc/**/__pycache__/*.nb[ic]"):
        path.unlink()
        removed += 1
    return removed


def one_start(prefix: Path, domain: int, timeout: float) -> dict:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray  # the MPC's thrust message

    from quad2d_sim.ros.common import CONTROL_QOS, THRUST_TOPIC

    home = Path(tempfile.mkdtemp(prefix="quad2d-first-command-"))
    env = node_env(prefix, domain, home)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain, args=[])
    node = rclpy.create_node("first_command_probe", context=ctx)
    first: list[float] = []
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    arrived = lambda _msg: first.append(time.monotonic())  # noqa: E731
    node.create_subscription(Float64MultiArray, THRUST_TOPIC, arrived, CONTROL_QOS)
    sim = subprocess.Popen(
        [str(prefix / "lib/quad2d/simulator"), "--ros-args", "-p", "mode:=lockstep",
         "-p", "steps:=5"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd="/",
    )  # fmt: skip
    sim_lines = Lines(sim, time.monotonic())
    while sim_lines.first("simulator ready") is None and sim.poll() is None:
        executor.spin_once(timeout_sec=0.05)
    start = time.monotonic()
    mpc = subprocess.Popen(
        [str(prefix / "lib/quad2d/mpc"), "--ros-args", "-p", "lockstep:=true"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd="/",
    )  # fmt: skip
    mpc_lines = Lines(mpc, start)
    while not first and mpc.poll() is None and time.monotonic() - start < timeout:
        executor.spin_once(timeout_sec=0.01)
    result = {
        "first_line_s": mpc_lines.first(),
        "compile_notice_s": mpc_lines.first(COMPILE_NOTICE),
        "ready_s": mpc_lines.first("mpc ready"),
        "first_command_s": first[0] - start if first else None,
    }
    for proc in (mpc, sim):
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for proc in (mpc, sim):
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
    if result["first_command_s"] is None:
        result["mpc_output"] = [line for _, line in mpc_lines.lines][-20:]
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    shutil.rmtree(home, ignore_errors=True)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prefix", type=Path, default=Path(sys.prefix))
    parser.add_argument("--starts", type=int, default=2, help="starts in a row (1st: fresh)")
    parser.add_argument("--fresh-cache", action="store_true", help="delete numba's cache first")
    parser.add_argument("--domain", type=int, default=None, help="DDS domain (default from PID)")
    parser.add_argument("--timeout", type=float, default=180.0)
    args = parser.parse_args()
    prefix = args.prefix.absolute()
    # the benchmarks' domains, 88..101 (bench/common.py)
    domain = args.domain if args.domain is not None else 88 + os.getpid() % 14
    removed = clear_kernel_cache(prefix) if args.fresh_cache else 0
    results = []
    for i in range(args.starts):
        results.append({"start": i + 1, **one_start(prefix, domain, args.timeout)})
        print(json.dumps(results[-1]), flush=True)
    print(json.dumps({
        "prefix": str(prefix), "cache_files_removed": removed,
        "load_average": os.getloadavg(), "cpus": os.cpu_count(),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
    }))  # fmt: skip
    return 0 if all(r["first_command_s"] is not None for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
