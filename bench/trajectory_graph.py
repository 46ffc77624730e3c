"""Trajectories flown by the graph as OS processes (``ros2 run`` wrappers), lockstep.

Three runs, each with its own DDS domain, observed by an rclpy client here:

- ``climb``: MPC (``reference:=topic``) + simulator; the client publishes once,
  before the simulator starts, a trajectory at rest at (0, 0) for 1 s, then a
  minimum-jerk 3 s climb to (1, 2), then held.  Final distance to (1, 2) and
  the RMSE of (px, py) to the trajectory sampled at dt.
- ``nan``: the same, and at step 40 a trajectory with a NaN: the MPC's WARN
  on /diagnostics and the final state against the ``climb`` run's.
- ``planner``: ``planner`` + MPC (``reference:=topic``) + simulator started at
  once, no pushes (the MPC holds state 0 for the plan: ``trajectory_wait``):
  the RMSE of the states to the published plan's positions and theta at the
  plan's end against the plan's.

    python -m bench.trajectory_graph --out docs/results
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import header_lines, output_dir, private_ros_env, write_outputs

CLIMB_STEPS, PLAN_EXTRA_STEPS, NAN_STEP = 150, 25, 40
CLIMB_END = (1.0, 2.0)
NAME = "trajectory_graph"


def climb():
    """At rest at (0, 0) for 1 s, then a minimum-jerk 3 s climb to CLIMB_END (then held)."""
    from quad2d_sim.trajectory import Trajectory

    t = np.round(np.arange(0.0, 4.0001, 0.1), 10)
    tau = np.clip((t - 1.0) / 3.0, 0.0, 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / 3.0
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / 9.0
    end = np.array([*CLIMB_END, 0.0])
    return Trajectory(t, np.outer(s, end), np.outer(ds, end), np.outer(dds, end))


def start(exe: str, args: list[str], env: dict, log: Path) -> subprocess.Popen:
    """``ros2 run quad2d <exe>`` as the editable install has it (lib/quad2d/<exe>)."""
    path = Path(sys.prefix) / "lib" / "quad2d" / exe
    out = log.open("w")
    return subprocess.Popen([str(path), "--ros-args", *args], env=env, stdout=out, stderr=out)


def fly(case: str, steps: int, domain: int, logs: Path) -> dict:
    env = private_ros_env(domain)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from quad2d_mpc.ros.trajectory_topic import TRAJECTORY_QOS
    from quad2d_msgs_util import diagnostic_level, odometry_to_state, trajectory_to_msg
    from quad2d_msgs_util.topics import DIAGNOSTICS_TOPIC, STATE_TOPIC, TRAJECTORY_TOPIC
    from quad2d_sim.ros.common import CONTROL_QOS

    procs = []
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("trajectory_bench_client", context=ctx)
    states, warnings, plans = [], [], []
    node.create_subscription(Odometry, STATE_TOPIC, states.append, CONTROL_QOS)

    def diag(msg):
        for st in msg.status:
            if st.name.endswith("mpc") and st.message.startswith("trajectory"):
                warnings.append((diagnostic_level(st), st.message))

    node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, diag, QoSProfile(depth=1000))
    pub = node.create_publisher(MultiDOFJointTrajectory, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
    node.create_subscription(
        MultiDOFJointTrajectory, TRAJECTORY_TOPIC, plans.append, TRAJECTORY_QOS
    )
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)

    def spin_until(cond, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not cond():
            executor.spin_once(timeout_sec=0.05)
        return cond()

    try:
        mpc_args = ["-p", "lockstep:=true", "-p", "reference:=topic"]
        procs.append(start("mpc", mpc_args, env, logs / f"{case}_mpc.log"))
        if case == "planner":  # the three started at once: state 0 waits for the plan
            procs.append(start("planner", [], env, logs / f"{case}_planner.log"))
        else:
            assert spin_until(lambda: pub.get_subscription_count() >= 2, 120.0), "no MPC"
            pub.publish(trajectory_to_msg(climb()))
            assert spin_until(
                lambda: any(m.startswith("trajectory accepted") for _, m in warnings), 120
            )
        sim_args = [
            "-p",
            "mode:=lockstep",
            "-p",
            f"steps:={steps}",
            "-p",
            "wait_for_subscribers:=2",
        ]
        procs.append(start("simulator", sim_args, env, logs / f"{case}_simulator.log"))
        if case == "nan":
            assert spin_until(lambda: len(states) > NAN_STEP, 120.0)
            bad = trajectory_to_msg(climb())
            bad.points[3].transforms[0].translation.x = math.nan
            pub.publish(bad)

        def steps_seen() -> int:
            return len({(m.header.stamp.sec, m.header.stamp.nanosec) for m in states})

        assert spin_until(lambda: steps_seen() >= steps + 1, 600.0), f"stalled at {steps_seen()}"
        by_stamp = {(m.header.stamp.sec, m.header.stamp.nanosec): m for m in states}
        hint, x = 0.0, []
        for msg in (by_stamp[k] for k in sorted(by_stamp)):  # a state re-sent: once
            x.append(odometry_to_state(msg, theta_hint=hint))
            hint = x[-1][4]
        return {"x": np.array(x), "diag": warnings, "plans": plans}
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def main(argv: list[str] | None = None) -> int:
    from quad2d_mpc.closed_loop import tracking_rmse
    from quad2d_mpc.reference import TrajectoryReference
    from quad2d_msgs_util import msg_to_trajectory
    from quad2d_sim.model import PX, PY, THETA, QuadrotorParams

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None)
    parser.add_argument(
        "--domain",
        type=int,
        default=None,
        help="DDS domain of the runs, one after the other (default: private_ros_env's)",
    )
    args = parser.parse_args(argv)
    command = "python -m bench.trajectory_graph " + " ".join(argv or sys.argv[1:])
    header = header_lines("Trajectories flown by the graph (processes, lockstep)", command)
    logs = Path(tempfile.mkdtemp(prefix="trajectory_graph_"))
    climb_run = fly("climb", CLIMB_STEPS, args.domain, logs)
    nan_run = fly("nan", CLIMB_STEPS, args.domain, logs)
    plan_run = fly("planner", 150 + PLAN_EXTRA_STEPS, args.domain, logs)
    x = climb_run["x"]
    reference = TrajectoryReference(climb(), QuadrotorParams()).states(0, x.shape[0])
    plan, _ = msg_to_trajectory(plan_run["plans"][0], theta_hint=0.0)
    xp = plan_run["x"][: len(plan)]
    d = xp[:, [PX, PY]] - plan.poses[:, :2]
    results = {
        "climb_final_distance_m": math.dist(x[-1, [PX, PY]], CLIMB_END),
        "climb_rmse_m": tracking_rmse(x, reference),
        "nan_refusals": [m for level, m in nan_run["diag"] if level == 1],
        "nan_final_difference": float(np.max(np.abs(nan_run["x"][-1] - x[-1]))),
        "plan_rmse_m": float(np.sqrt(np.mean(np.sum(d * d, axis=1)))),
        "plan_theta_end_error_rad": float(abs(xp[-1, THETA] - plan.poses[-1, 2])),
        "plan_points": len(plan),
    }
    lines = [
        *header,
        "",
        "| run | figure | value | bar |",
        "|---|---|---|---|",
        f"| climb | final distance to (1, 2) | {results['climb_final_distance_m']:.4f} m "
        "| < 0.05 |",
        f"| climb | RMSE to the trajectory | {results['climb_rmse_m']:.4f} m | < 0.15 |",
        f"| nan at step {NAN_STEP} | WARN statuses | {len(results['nan_refusals'])}: "
        f"{'; '.join(results['nan_refusals'])} | ≥ 1 |",
        f"| nan at step {NAN_STEP} | final state − climb's (max abs) | "
        f"{results['nan_final_difference']:.1e} | same end point |",
        f"| planner | RMSE to the plan's positions ({len(plan)} points) | "
        f"{results['plan_rmse_m']:.4f} m | < 0.05 |",
        f"| planner | theta at the plan's end − plan's | "
        f"{results['plan_theta_end_error_rad']:.4f} rad | < 0.1 |",
    ]
    write_outputs(output_dir(args.out, NAME), NAME, results, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
