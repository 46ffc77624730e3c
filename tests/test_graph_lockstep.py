"""The three nodes in one process on an executor, lockstep, the report's scenario.

Real rclpy over real DDS (isolated domain, localhost only), no launch files.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from quad2d_mpc.closed_loop import tracking_rmse  # noqa: E402
from quad2d_mpc.reference import loop_reference  # noqa: E402
from quad2d_mpc.ros.mpc_node import MpcNode  # noqa: E402
from quad2d_msgs_util import (  # noqa: E402
    msg_to_thrust,
    time_to_nanoseconds,
)
from quad2d_sim.ground import GroundConfig  # noqa: E402
from quad2d_sim.model import PY, THETA  # noqa: E402
from quad2d_sim.ros.disturbance_node import DisturbanceNode  # noqa: E402
from quad2d_sim.ros.simulator_node import SimulatorNode  # noqa: E402
from tests.ros_helpers import Observer, ros_context, spin_until  # noqa: E402
from tests.scenarios import SEED, STEPS, offline_run, unwrapped_states  # noqa: E402


def run_graph(
    seed: int = SEED, steps: int = STEPS, amplitude: float = 1.0, sim_params: dict | None = None
):
    with ros_context() as ctx:
        recorder = Observer(pushes=True, markers=True, context=ctx)
        mpc = MpcNode(context=ctx, parameter_overrides=[Parameter("lockstep", value=True)])
        dist = DisturbanceNode(
            context=ctx,
            parameter_overrides=[
                Parameter("seed", value=seed),
                Parameter("amplitude", value=amplitude),
            ],
        )
        sim_params = {
            "mode": "lockstep",
            "steps": steps,
            "lockstep_disturbance_period": 25,
            "wait_for_subscribers": 3,
            **(sim_params or {}),
        }
        sim = SimulatorNode(
            context=ctx,
            parameter_overrides=[Parameter(k, value=v) for k, v in sim_params.items()],
        )
        executor = SingleThreadedExecutor(context=ctx)
        for node in (recorder, mpc, dist, sim):
            executor.add_node(node)
        try:
            done = spin_until(
                executor,
                # a crash with after_crash stop finishes the run early
                lambda: sim.stepper.finished and len(recorder.thrusts) >= sim.core.step_index + 1,
                timeout=600.0,
            )
            assert done, f"lockstep run stalled at step {sim.core.step_index}"
            spin_until(executor, lambda: False, timeout=0.3)  # let stragglers arrive
            counters = mpc.ticker.counters
            result = {
                "stamps": [time_to_nanoseconds(m.header.stamp) for m in recorder.state_log],
                "states": list(recorder.state_log),
                "thrusts": np.array([msg_to_thrust(m) for m in recorder.thrusts]),
                "pushes": recorder.pushes,
                "sim_state": sim.core.state.copy(),
                "sim_counters": sim.core.counters,
                "sim_ground_state": sim.core.ground_state,
                "unexpected": sim.stepper.unexpected_commands,
                "mpc_counters": counters,
                "markers": dict(recorder.markers),
                "marker_steps": list(recorder.marker_steps),
                "push_stamps_ns": list(recorder.push_stamps_ns),
            }
        finally:
            executor.shutdown()
            for node in (recorder, mpc, dist, sim):
                node.destroy_node()
    return result


@pytest.fixture(scope="module")
def graph_run():
    return run_graph()


def test_every_state_answered_once_and_commands_in_bounds(graph_run):
    stamps = graph_run["stamps"]
    assert len(stamps) == STEPS + 1  # states 0..300, none re-sent
    assert stamps == [int(round(k * 0.04 * 1e9)) for k in range(STEPS + 1)]
    u = graph_run["thrusts"]
    assert u.shape == (STEPS + 1, 2)  # exactly one answer per state
    assert graph_run["unexpected"] == 0 and graph_run["mpc_counters"].duplicates == 0
    assert np.all(np.isfinite(u)) and u.min() >= 0.0 and u.max() <= 10.0
    # The disturbance node answers state 300 too; that push is never applied.
    expected = [int(round(k * 0.04e9)) for k in range(0, STEPS + 1, 25)]
    assert graph_run["push_stamps_ns"] == expected  # the answered state's stamp, exactly
    assert graph_run["sim_counters"].disturbances_applied == STEPS // 25


def test_graph_equals_offline_simulation(graph_run):
    x_off, u_off = offline_run()
    x_graph = unwrapped_states(graph_run["states"])
    np.testing.assert_allclose(x_graph, x_off, atol=1e-9, rtol=0)
    np.testing.assert_allclose(graph_run["thrusts"], u_off, atol=1e-9, rtol=0)


def test_closed_loop_flies_three_loops(graph_run):
    x = unwrapped_states(graph_run["states"])
    x_ref = loop_reference(0, STEPS + 1)
    assert abs(x[-1, THETA] - 6 * math.pi) < math.pi  # three full flips
    assert tracking_rmse(x, x_ref) <= 0.85
    assert x[:, PY].min() >= -0.05
    for loop in range(3):  # a broken controller fails some loop badly
        part = slice(100 * loop, 100 * loop + 100)
        assert tracking_rmse(x[part], x_ref[part]) < 1.0


def test_two_runs_are_identical(graph_run):
    again = run_graph()
    np.testing.assert_array_equal(again["thrusts"], graph_run["thrusts"])
    np.testing.assert_array_equal(
        unwrapped_states(again["states"]), unwrapped_states(graph_run["states"])
    )


def test_markers_show_the_applied_thrusts(graph_run):
    from quad2d_msgs_util.markers import THRUST1_ID, THRUST2_ID
    from quad2d_sim.geometry import THRUST_ARROW_SCALE

    markers, u = graph_run["markers"], graph_run["thrusts"]
    assert graph_run["marker_steps"] == list(range(STEPS + 1))  # one array per state
    for k in (1, 57, 200):  # the markers of state k show the command from state k-1
        arrows = {m.id: m for m in markers[k].markers}
        for marker_id, thrust in ((THRUST1_ID, u[k - 1, 0]), (THRUST2_ID, u[k - 1, 1])):
            start, end = arrows[marker_id].points
            length = math.hypot(end.x - start.x, end.y - start.y)
            assert length == pytest.approx(THRUST_ARROW_SCALE * thrust, abs=1e-12)


# With the MPC's defaults (the exact altitude penalty) seed 8 at amplitude 1 no longer
# touches the ground in 120 steps; seed 0 at amplitude 2 touches down fast near
# step 111: above crash_speed 2.5, a crash, and after_crash stop ends the run there.
GROUND_SEED, GROUND_AMPLITUDE, GROUND_STEPS, GROUND_CRASH_SPEED = 0, 2.0, 120, 2.5


def test_graph_equals_offline_simulation_with_the_ground_on():
    ground = GroundConfig(enabled=True, crash_speed=GROUND_CRASH_SPEED, after_crash="stop")
    run = run_graph(
        GROUND_SEED,
        GROUND_STEPS,
        GROUND_AMPLITUDE,
        sim_params={
            "ground_enabled": True,
            "crash_speed": GROUND_CRASH_SPEED,
            "after_crash": "stop",
        },
    )
    cores: list = []
    x_off, u_off = offline_run(
        GROUND_SEED, GROUND_STEPS, GROUND_AMPLITUDE, ground=ground, core=cores
    )
    x_graph = unwrapped_states(run["states"])
    assert x_graph.shape == x_off.shape and x_off.shape[0] < GROUND_STEPS + 1  # stopped early
    np.testing.assert_allclose(x_graph, x_off, atol=1e-9, rtol=0)
    np.testing.assert_allclose(run["thrusts"], u_off, atol=1e-9, rtol=0)
    assert x_graph[:, PY].min() >= 0.0  # never below the ground
    counters, ground_state = run["sim_counters"], run["sim_ground_state"]
    assert counters.crashes == 1 and ground_state.crashed
    assert counters == cores[0].counters and ground_state == cores[0].ground_state
    assert ground_state.crash_step == x_off.shape[0] - 1  # the last state is the crashed one
