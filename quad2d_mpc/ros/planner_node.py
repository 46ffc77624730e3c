"""``planner`` node: solves the loop plan and publishes it on ``quad2d/trajectory``.

The plan of ``quad2d-plan`` (tuned weights, y = 0 start; its parameters choose
the loops and the rest after them), as a trajectory with its accelerations:
an MPC with ``reference:=topic`` flies it with the planned thrusts fed
forward.  Published once (transient local: a late MPC still gets it) and again
after every accepted parameter change; a plan that does not converge is not
published (ERROR on /diagnostics).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from trajectory_msgs.msg import MultiDOFJointTrajectory

from quad2d_mpc.planner import (
    PlannerNodeSettings,
    PlanResult,
    plan_loop,
    plan_trajectory,
    planner_param_specs,
)
from quad2d_mpc.ros.trajectory_topic import TRAJECTORY_QOS
from quad2d_msgs_util import (
    LEVEL_ERROR,
    LEVEL_OK,
    diagnostic_array,
    diagnostic_status,
    seconds_to_nanoseconds,
    trajectory_to_msg,
)
from quad2d_msgs_util.topics import TRAJECTORY_TOPIC
from quad2d_sim.params import params_from
from quad2d_sim.ros.common import DEFAULT_QOS, DIAGNOSTICS_TOPIC, ParameterSet, run_node
from quad2d_sim.settings import settings_from_values

__all__ = ["PlannerNode", "main"]


@dataclass
class Plan:
    settings: PlannerNodeSettings
    result: PlanResult


def build_plan(values: dict[str, Any]) -> Plan:
    """The plan of the node's parameter values; InvalidParameterError names a bad one."""
    settings = settings_from_values(PlannerNodeSettings(), values)
    return Plan(settings, plan_loop(settings.plan_config(params_from(values))))


class PlannerNode(Node):
    """Publishes the plan on ``quad2d/trajectory`` and its outcome on /diagnostics."""

    def __init__(self, **kwargs):
        super().__init__("planner", **kwargs)
        self.trajectory_pub = self.create_publisher(
            MultiDOFJointTrajectory, TRAJECTORY_TOPIC, TRAJECTORY_QOS
        )
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DEFAULT_QOS)
        self._params = ParameterSet(self, planner_param_specs(), build_plan, self._publish)
        self._publish(self._params.config)

    def _publish(self, plan: Plan) -> None:
        r, s = plan.result.sqp, plan.settings
        values = {
            "sqp_status": r.status.value,
            "sqp_iterations": r.iterations,
            "cost": r.cost,
            "violation": r.violation,
            "points": r.x.shape[0],
            "loops": s.loops,
            "hold_steps": s.hold_steps,
            "solve_time_ms": r.wall_time * 1e3,
        }
        if r.converged:
            stamp_ns = seconds_to_nanoseconds(s.start_time)
            self.trajectory_pub.publish(trajectory_to_msg(plan_trajectory(plan.result), stamp_ns))
            level = LEVEL_OK
            message = (
                f"plan published: {r.x.shape[0]} points, cost {r.cost:.2f}, "
                f"{r.iterations} SQP iterations in {r.wall_time:.2f} s"
            )
            self.get_logger().info(message)
        else:
            level, message = LEVEL_ERROR, f"plan not published: SQP {r.status.value}"
            self.get_logger().error(message)
        name = f"{self.get_namespace().rstrip('/')}/{self.get_name()}".lstrip("/")
        status = diagnostic_status(name, level, message, values, hardware_id="quad2d")
        self.diag_pub.publish(diagnostic_array([status], 0.0))


def main(args: list[str] | None = None) -> int:
    return run_node(PlannerNode, args)


if __name__ == "__main__":
    sys.exit(main())
