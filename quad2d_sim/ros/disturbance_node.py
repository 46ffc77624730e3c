"""``disturbance`` node: velocity pushes on ``quad2d/disturbance`` on sim time.

It follows ``quad2d/state``: for the state stamped k dt with
k % period_steps == 0 it publishes the push to apply after the step from k
to k+1, stamped k dt.  Push n (at step n * period_steps) is the n-th draw
of ``numpy.random.default_rng(seed).uniform(-amplitude, amplitude, 3)``, the
same sequence as :func:`quad2d_sim.simulation.disturbance_schedule`, however
late the node starts.  A state stamp going backwards restarts the sequence.
"""

from __future__ import annotations

import sys
from typing import Any

from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node

from quad2d_msgs_util import disturbance_to_msg, time_to_nanoseconds
from quad2d_sim.ros.common import (
    CONTROL_QOS,
    DISTURBANCE_TOPIC,
    STATE_TOPIC,
    ParameterSet,
    ParamSpec,
    enough_subscribers,
    model_param_specs,
    run_node,
)
from quad2d_sim.settings import param_specs, settings_from_values
from quad2d_sim.simulation import DisturbanceSettings, PushSequence, step_of_stamp


def disturbance_param_specs() -> list[ParamSpec]:
    """The disturbance node's parameters; ``dt`` is the model's (:class:`QuadrotorParams`)."""
    (dt,) = [s for s in model_param_specs() if s.name == "dt"]
    return [dt, *param_specs(DisturbanceSettings())]


def build_disturbance_config(values: dict[str, Any]) -> dict[str, Any]:
    """The values, checked by :class:`DisturbanceSettings`."""
    settings_from_values(DisturbanceSettings(), values)
    return dict(values)


class DisturbanceNode(Node):
    def __init__(self, **kwargs):
        super().__init__("disturbance", **kwargs)
        self._params = ParameterSet(
            self, disturbance_param_specs(), build_disturbance_config, self._reconfigure
        )
        self._sequence = self._new_sequence()
        self._last_step: int | None = None
        self.published = 0
        self._run_published = 0  # pushes of this simulator run: a new run waits for its readers
        self.pub = self.create_publisher(TwistStamped, DISTURBANCE_TOPIC, CONTROL_QOS)
        self.create_subscription(Odometry, STATE_TOPIC, self._on_state, CONTROL_QOS)
        self._unsent: list[TwistStamped] = []
        # Pushes wait until the simulator's subscription has matched (no loss).
        self.create_timer(0.02, self._flush)
        cfg = self._params.config
        self.get_logger().info(
            f"disturbance ready: seed {cfg['seed']}, amplitude {cfg['amplitude']}, a push every "
            f"{cfg['period_steps']} steps" + ("" if cfg["enabled"] else " (disabled)")
        )

    def _flush(self) -> None:
        wanted = self._params.config["wait_for_subscribers"]
        if self._unsent and enough_subscribers(self.pub, wanted, self._run_published > 0):
            for msg in self._unsent:
                self.pub.publish(msg)
            self.published += len(self._unsent)
            self._run_published += len(self._unsent)
            self._unsent.clear()

    def _new_sequence(self) -> PushSequence:
        cfg = self._params.config
        return PushSequence(cfg["seed"], cfg["amplitude"])

    def _reconfigure(self, cfg: dict[str, Any]) -> None:
        self._sequence = self._new_sequence()
        self._last_step = None

    def _on_state(self, msg: Odometry) -> None:
        cfg = self._params.config
        stamp_ns = time_to_nanoseconds(msg.header.stamp)
        step = step_of_stamp(stamp_ns, cfg["dt"])
        if self._last_step is not None and step < self._last_step:
            self._sequence = self._new_sequence()  # the simulator restarted
            self._run_published = 0
        elif step == self._last_step and self._unsent:
            return  # a re-sent state whose push still waits for a subscriber
        # A re-sent state otherwise (lockstep: the simulator still waits) gets its push
        # again: one lost to discovery is replaced, and the simulator takes a push it
        # already has only once.
        self._last_step = step
        if not cfg["enabled"] or step % cfg["period_steps"] != 0:
            return
        push = self._sequence.push(step // cfg["period_steps"])
        self._unsent.append(disturbance_to_msg(push, stamp_ns * 1e-9))
        self._flush()


def main(args: list[str] | None = None) -> int:
    return run_node(DisturbanceNode, args)


if __name__ == "__main__":
    sys.exit(main())
