"""The references the MPC tracks, without ROS: trajectories, hover, file, schedule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quad2d_mpc.closed_loop import run_closed_loop
from quad2d_mpc.mpc import MPCConfig, MPCController, trajectory_reference
from quad2d_mpc.planner import PlanConfig, plan_loop, plan_trajectory
from quad2d_mpc.reference import (
    FileReference,
    HoverReference,
    LoopReference,
    ScheduledReference,
    TrajectoryReference,
    loop_reference,
)
from quad2d_sim.errors import InvalidInputError
from quad2d_sim.model import OMEGA, PX, PY, THETA, VX, VY, QuadrotorParams, vector_field
from quad2d_sim.trajectory import Trajectory, feed_forward_thrusts

PARAMS = QuadrotorParams()


def line(duration=2.0, end=(1.0, 2.0), n=11, accelerations=False) -> Trajectory:
    """A straight line at constant speed from (0, 0) to ``end``."""
    t = np.linspace(0.0, duration, n)
    s = t / duration
    poses = np.column_stack([end[0] * s, end[1] * s, np.zeros(n)])
    v = np.tile([end[0] / duration, end[1] / duration, 0.0], (n, 1))
    return Trajectory(t, poses, v, np.zeros((n, 3)) if accelerations else None)


def test_feed_forward_inverts_the_model():
    rng = np.random.default_rng(0)
    theta = rng.uniform(-1.0, 1.0, 20)
    u = rng.uniform(0.5, 6.0, (20, 2))
    x = np.zeros((20, 6))
    x[:, THETA] = theta
    f = vector_field(x, u, PARAMS)
    a = f[:, [VX, VY, OMEGA]]
    np.testing.assert_allclose(feed_forward_thrusts(theta, a, PARAMS), u, atol=1e-12)


def test_hover_holds_the_point_with_hover_thrust():
    ref = HoverReference(1.0, 2.0, PARAMS)
    x = ref.states(5, 3)
    assert np.all(x[:, PX] == 1.0) and np.all(x[:, PY] == 2.0)
    assert np.all(x[:, [VX, VY, THETA, OMEGA]] == 0.0)
    np.testing.assert_allclose(ref.controls(5, 3), PARAMS.hover_thrust)


def test_a_trajectory_is_sampled_at_dt_interpolated_then_held_at_rest():
    traj = line(duration=2.0, n=3)  # points at 0, 1, 2 s: steps 0, 25, 50
    ref = TrajectoryReference(traj, PARAMS, start_ns=400_000_000)  # starts at step 10
    x = ref.states(0, 80)
    assert np.all(x[:11, PX] == 0.0)  # before and at its first point
    assert x[10 + 25, PX] == 0.5 and x[10 + 25, PY] == 1.0  # a point exactly
    np.testing.assert_allclose(x[10 + 5, [PX, PY]], [0.1, 0.2], rtol=1e-12)  # in between
    np.testing.assert_allclose(x[10 + 5, [VX, VY]], [0.5, 1.0])
    assert x[60, PX] == 1.0 and x[60, PY] == 2.0  # the last point
    np.testing.assert_array_equal(x[61:, [VX, VY, OMEGA]], 0.0)  # then at rest
    assert np.all(x[61:, PX] == 1.0) and np.all(x[61:, PY] == 2.0)
    np.testing.assert_allclose(ref.controls(0, 80), PARAMS.hover_thrust)  # no acceleration
    assert ref.first_step == 10 and ref.end_step == 61


def test_velocity_slopes_give_the_feed_forward_without_accelerations():
    t = np.array([0.0, 1.0])
    traj = Trajectory(t, np.zeros((2, 3)), [[0.0, 0.0, 0.0], [0.0, 2.0, 1.0]])
    u = TrajectoryReference(traj, PARAMS).controls(0, 1)
    expected = feed_forward_thrusts([0.0], [[0.0, 2.0, 1.0]], PARAMS)
    np.testing.assert_allclose(u, expected)


@pytest.mark.parametrize(
    "kwargs, reason",
    [
        ({"times": [0.0, np.nan]}, "non-finite"),
        ({"poses": [[0, 0, 0], [np.inf, 0, 0]]}, "non-finite px"),
        ({"times": [0.0], "poses": [[0, 0, 0]], "velocities": [[0, 0, 0]]}, "fewer than two"),
        ({"times": [0.0, 0.0]}, "times not increasing"),
        ({"poses": [[0, 0, 0], [0, 0, 3.5]]}, "theta jumps"),
        ({"velocities": [[0, 0, 0]]}, "size mismatch"),
        ({"accelerations": [[0, 0, 0]] * 3}, "size mismatch"),
        ({"times": [-1.0, 0.0]}, "< 0"),
    ],
)
def test_bad_trajectories_are_refused_with_the_reason(kwargs, reason):
    good = {"times": [0.0, 1.0], "poses": np.zeros((2, 3)), "velocities": np.zeros((2, 3))}
    with pytest.raises(InvalidInputError, match=reason):
        Trajectory(**{**good, **kwargs})


def test_a_schedule_switches_references_from_their_steps():
    sched = ScheduledReference(LoopReference())
    hover = HoverReference(0.5, 1.0, PARAMS)
    assert sched.controls(0, 5) is None
    sched.replace_from(30, hover)
    x = sched.states(25, 10)
    np.testing.assert_array_equal(x[:5], loop_reference(25, 5))
    np.testing.assert_array_equal(x[5:], hover.states(30, 5))
    u = sched.controls(25, 10)
    assert np.all(u[:5] == 0.0) and np.allclose(u[5:], PARAMS.hover_thrust)
    sched.replace_from(28, LoopReference())  # a later replacement drops what was after it
    np.testing.assert_array_equal(sched.states(25, 10), loop_reference(25, 10))
    sched.replace_from(40, hover)
    sched.drop_before(45)  # what ended before step 45 is forgotten
    assert [start for start, _ in sched.pieces] == [40]
    np.testing.assert_array_equal(sched.states(0, 47), hover.states(0, 47))


@pytest.fixture(scope="module")
def plan():
    return plan_loop(PlanConfig(solver="active-set"))


def test_a_plans_accelerations_feed_its_thrusts_forward(plan):
    ref = TrajectoryReference(plan_trajectory(plan), PARAMS)
    np.testing.assert_array_equal(ref.states(0, 101), plan.sqp.x)
    np.testing.assert_allclose(ref.controls(0, 100), plan.sqp.u, atol=1e-9)


def test_the_file_reference_feeds_the_planned_thrusts_forward(plan, tmp_path):
    path = tmp_path / "trajectory.npz"
    np.savez(path, t=plan.t, x=plan.sqp.x, u=plan.sqp.u)
    ref = trajectory_reference(path, "hold")
    assert isinstance(ref, FileReference)
    np.testing.assert_array_equal(ref.controls(0, 100), plan.sqp.u)
    rest = ref.controls(100, 3)
    total = PARAMS.mass * PARAMS.gravity * math.cos(plan.sqp.x[-1, THETA])
    np.testing.assert_allclose(rest.sum(axis=1), total)
    np.testing.assert_array_equal(ref.states(100, 3), np.repeat(plan.sqp.x[-1:], 3, axis=0))


def test_the_mpc_flies_a_plan_closer_than_the_loop(plan):
    """Tracking the plan (its states and thrusts) follows it closely; the loop does not."""
    x_plan = plan.sqp.x

    def rmse_to_plan(reference) -> float:
        run = run_closed_loop(MPCController(PARAMS, MPCConfig(), reference), np.zeros(6), 60)
        d = run.x[:, [PX, PY]] - x_plan[:61, [PX, PY]]
        return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))

    on_plan = rmse_to_plan(TrajectoryReference(plan_trajectory(plan), PARAMS))
    assert on_plan < 0.01 < rmse_to_plan(None)


def test_a_plain_function_still_works_and_the_default_is_the_loop():
    c = MPCController(PARAMS, MPCConfig(horizon=10), lambda s, n: loop_reference(s, n, "hold"))
    np.testing.assert_array_equal(c.reference(95, 10), loop_reference(95, 10, "hold"))
    assert c.reference.controls(0, 10) is None
    assert isinstance(MPCController(PARAMS, MPCConfig(horizon=10)).reference, LoopReference)


def test_the_planner_nodes_plan_without_rest_is_quad2d_plans():
    from quad2d_mpc.planner import PlannerNodeSettings

    node = plan_loop(PlannerNodeSettings(hold_steps=0).plan_config(PARAMS))
    assert node.sqp.cost == pytest.approx(2117.97, abs=0.01)
    with_rest = PlannerNodeSettings().plan_config(PARAMS)
    assert with_rest.horizon == 150 and with_rest.hold_after == 100


def test_the_node_parameters_choose_the_reference(tmp_path, plan):
    from quad2d_mpc.node_settings import build_ticker, mpc_param_specs
    from quad2d_sim.errors import InvalidParameterError

    defaults = {s.name: s.default for s in mpc_param_specs()}
    assert defaults["reference"] == "loop" and defaults["hover_point"] == [0.0, 0.0]

    def reference(**values):
        return build_ticker({**defaults, **values}).controller.reference

    assert isinstance(reference(), LoopReference)
    hover = reference(reference="hover", hover_point=[1.0, 2.0])
    assert isinstance(hover, HoverReference) and tuple(hover.state[[PX, PY]]) == (1.0, 2.0)
    path = tmp_path / "trajectory.npz"
    np.savez(path, x=plan.sqp.x, u=plan.sqp.u)
    assert isinstance(reference(trajectory_file=str(path)), FileReference)  # as before
    assert isinstance(reference(reference="file", trajectory_file=str(path)), FileReference)
    assert isinstance(reference(reference="topic"), ScheduledReference)
    for bad in ({"reference": "file"}, {"reference": "topic", "trajectory_file": str(path)}):
        with pytest.raises(InvalidParameterError, match="trajectory_file"):
            reference(**bad)


def test_the_topic_input_hovers_where_it_is_then_flies_trajectories_in_order():
    from quad2d_mpc.trajectory_input import TrajectoryInput

    controller = MPCController(PARAMS, MPCConfig(horizon=10))
    topic = TrajectoryInput(controller, (0.0, 0.0))
    x = np.zeros(6)
    x[PX], x[PY], x[THETA] = 0.5, 1.0, 2 * math.pi + 0.1
    topic.before_tick(7, x)  # the first state: hover there, upright
    np.testing.assert_array_equal(
        controller.reference(7, 1)[0, [PX, PY, THETA]], [0.5, 1, 2 * math.pi]
    )
    climb = line()
    assert topic.offer(climb, 0, now_step=7) is None  # the next tick's
    assert topic.offer(line(end=(3.0, 3.0)), round(40 * PARAMS.dt * 1e9), now_step=7) is None
    topic.before_tick(8, x)
    ref = controller.reference
    np.testing.assert_array_equal(ref(8, 1)[0, [PX, PY]], [0.0, 0.0])  # the climb from step 8
    np.testing.assert_allclose(ref(8 + 25, 1)[0, [PX, PY]], [0.5, 1.0])
    np.testing.assert_array_equal(ref(40, 1)[0, [PX, PY]], [0.0, 0.0])  # the second from 40
    with pytest.raises(InvalidInputError, match="ahead of the states' clock"):
        topic.offer(climb, 1_700_000_000 * 10**9, now_step=8)


def test_a_trajectory_file_that_is_no_npz_is_refused_by_name(tmp_path):
    from quad2d_mpc.reference import FileReference
    from quad2d_sim.errors import InvalidParameterError

    for name, content in (("text.npz", b"not a zip"), ("pickled.npy", b"\x93NUMPY")):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(InvalidParameterError, match="trajectory_file"):
            FileReference.load(path, QuadrotorParams())
