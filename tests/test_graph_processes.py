"""The three executables as separate OS processes over DDS, realtime mode.

Isolated domain, localhost discovery only; the test's own node observes.
"""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from quad2d_msgs_util import diagnostic_values, time_to_nanoseconds  # noqa: E402
from quad2d_sim.ros.common import (  # noqa: E402
    CONTROL_QOS,
    DEFAULT_QOS,
    DIAGNOSTICS_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
)
from quad2d_sim.ros.processes import ProcessGroup, ros_env  # noqa: E402
from tests.ros_helpers import arrival_rate_hz, fresh_domain_id, ros_context, spin_until  # noqa: E402

STEPS = 260  # 10.4 s of sim time at dt = 0.04
DT = 0.04


class Observer(Node):
    def __init__(self, **kwargs):
        super().__init__("test_observer", **kwargs)
        self.state_times: list[float] = []
        self.state_steps: list[int] = []
        self.thrusts = 0
        self.mpc_diag: list[dict[str, str]] = []
        self.sim_diag: list[dict[str, str]] = []
        self.create_subscription(Odometry, STATE_TOPIC, self._state, CONTROL_QOS)
        self.create_subscription(Float64MultiArray, THRUST_TOPIC, self._thrust, CONTROL_QOS)
        self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._diag, DEFAULT_QOS)

    def _state(self, msg):
        self.state_times.append(time.monotonic())
        self.state_steps.append(round(time_to_nanoseconds(msg.header.stamp) / (DT * 1e9)))

    def _thrust(self, msg):
        self.thrusts += 1

    def _diag(self, msg):
        for status in msg.status:
            target = self.mpc_diag if status.name.endswith("mpc") else self.sim_diag
            target.append(diagnostic_values(status))


def test_realtime_graph_over_dds(tmp_path):
    domain = fresh_domain_id()
    procs = ProcessGroup(ros_env(domain, tmp_path), tmp_path)
    with ros_context(domain) as ctx:
        observer = Observer(context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(observer)
        try:
            procs.start("mpc", "quad2d_mpc.ros.mpc_node")
            procs.start("disturbance", "quad2d_sim.ros.disturbance_node")
            assert spin_until(
                executor, lambda: observer.count_subscribers(STATE_TOPIC) >= 3, 60.0
            ), "mpc and disturbance did not come up"
            # the simulator starts stepping once mpc, disturbance and observer listen
            procs.start(
                "simulator",
                "quad2d_sim.ros.simulator_node",
                "--ros-args",
                "-p",
                f"steps:={STEPS}",
                "-p",
                "wait_for_subscribers:=3",
            )
            finished = spin_until(
                executor,
                lambda: any(d.get("finished") == "True" for d in observer.sim_diag),
                timeout=STEPS * DT + 60.0,
            )
            # the last state and its answer, each over its own path
            spin_until(
                executor,
                lambda: (
                    observer.state_steps[-1:] == [STEPS]
                    and any(d.get("step") == str(STEPS) for d in observer.mpc_diag)
                ),
                10.0,
            )
            died = procs.died()
            assert died is None, f"{died.name} died:\n{died.log()}"
        finally:
            codes = procs.stop_all()
            executor.shutdown()
            observer.destroy_node()
    assert finished, "the simulator never reported finishing"
    for name, code in codes.items():
        log = procs[name].log()
        assert code == 0, f"{name} did not shut down cleanly on SIGINT ({code}):\n{log}"

    # The simulator stepped at 1/dt (its real-time factor, start to finish, within
    # 2 %), and the states arrived here at that rate: the median gap, as a burst of
    # late-repaired samples (a reliable reader delivers in order, so a sample lost
    # once holds back the ones after it) shortens the first-to-last span.
    times, steps = observer.state_times, observer.state_steps
    assert steps == list(range(STEPS + 1))
    sim_last = observer.sim_diag[-1]
    assert sim_last["finished"] == "True"
    assert abs(float(sim_last["real_time_factor"]) - 1.0) <= 0.02, sim_last
    rate = arrival_rate_hz(times)
    assert abs(rate - 1.0 / DT) <= 0.02 / DT, f"state rate {rate:.3f} Hz"

    # Every state answered once, in order, within its deadline -- up to the
    # stalls of this VM: a CPU-only loop here sees pauses of 20-90 ms a few
    # times in 10 s (bench/jitter.py), and a state that arrives while the MPC
    # is paused is superseded by the next one.  Allow 5 % for that (with other
    # load on the 2 cores, 2 % was exceeded in about half the runs).
    answered = [int(d["step"]) for d in observer.mpc_diag if "step" in d]
    solve_ms = sorted(float(d["solve_time_ms"]) for d in observer.mpc_diag if "step" in d)
    print("MPC solve time ms: median", solve_ms[len(solve_ms) // 2], "max", solve_ms[-1])
    assert answered[0] <= 2, "the MPC took too long to start answering"
    assert answered == sorted(set(answered)), "a state was answered twice or out of order"
    assert answered[-1] == STEPS
    allowance = int(0.05 * (STEPS + 1))
    assert len(answered) >= STEPS + 1 - allowance
    last = observer.mpc_diag[-1]
    assert int(last["deadline_misses"]) <= allowance
    assert int(last["fallbacks"]) == 0
    # ticks without a fresh command: the answers that came late or were superseded,
    # counted on the simulator's side, where its own timer also stalls
    assert int(sim_last["stale_ticks"]) <= 2 * allowance
    assert int(sim_last["rejected_commands"]) == 0
