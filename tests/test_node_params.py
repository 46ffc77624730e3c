"""Parameters of the real nodes: refused at start with the name, refused at run time
with the old value kept.  rclpy over a private context, no mocks."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")

import rclpy.exceptions  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from quad2d_mpc.ros.mpc_node import MpcNode  # noqa: E402
from quad2d_sim.errors import InvalidParameterError  # noqa: E402
from quad2d_sim.ros.disturbance_node import DisturbanceNode  # noqa: E402
from quad2d_sim.ros.simulator_node import SimulatorNode  # noqa: E402
from tests.ros_helpers import ros_context  # noqa: E402

START_ERRORS = (
    InvalidParameterError,
    rclpy.exceptions.ParameterException,
    rclpy.exceptions.InvalidParameterTypeException,
)

BAD_AT_START = [
    (SimulatorNode, "mass", 0.0),
    (SimulatorNode, "mass", math.nan),
    (SimulatorNode, "dt", -0.04),
    (SimulatorNode, "thrust_max", -1.0),
    (SimulatorNode, "mode", "fast"),
    (SimulatorNode, "initial_state", [0.0, 1.0]),
    (SimulatorNode, "steps", -5),
    (SimulatorNode, "mass", "heavy"),
    (MpcNode, "horizon", 1),
    (MpcNode, "state_weights", [1.0, 1.0, 1.0, 1.0, 1.0, -1.0]),
    (MpcNode, "control_weights", [1.0, math.inf]),
    (MpcNode, "line_search_rho", 1.5),
    (MpcNode, "reference_mode", "loop"),
    (MpcNode, "solver", "not-a-solver"),
    (MpcNode, "trajectory_file", "/nonexistent/trajectory.npz"),
    (MpcNode, "tick_budget_fraction", 0.0),
    (MpcNode, "qp_max_iterations", -1),
    (DisturbanceNode, "period_steps", 0),
    (DisturbanceNode, "amplitude", -1.0),
    (DisturbanceNode, "enabled", "yes"),
]


@pytest.mark.parametrize("node_cls, name, value", BAD_AT_START)
def test_bad_value_at_start_is_refused_by_name(node_cls, name, value):
    with ros_context() as ctx:
        with pytest.raises(START_ERRORS) as info:
            node = node_cls(context=ctx, parameter_overrides=[Parameter(name, value=value)])
            node.destroy_node()
        assert name in str(info.value)


@pytest.mark.parametrize(
    "node_cls, name, bad, good",
    [
        (SimulatorNode, "thrust_max", 0.0, 9.0),  # 0 <= thrust_min
        (SimulatorNode, "mass", math.nan, 0.6),
        (SimulatorNode, "max_push", -1.0, 5.0),
        (MpcNode, "state_weights", [1.0] * 5, [2.0] * 6),
        (MpcNode, "max_sqp_iterations", 0, 12),
        (MpcNode, "qp_max_iterations", -1, 5),
        (MpcNode, "sqp_tolerance", math.inf, 1e-3),
        (DisturbanceNode, "amplitude", math.nan, 2.0),
    ],
)
def test_bad_value_at_run_time_keeps_the_old_one(node_cls, name, bad, good):
    with ros_context() as ctx:
        node = node_cls(context=ctx)
        try:
            old = node.get_parameter(name).value
            result = node.set_parameters([Parameter(name, value=bad)])[0]
            assert not result.successful and name in result.reason
            assert node.get_parameter(name).value == old
            assert node.set_parameters([Parameter(name, value=good)])[0].successful
            assert node.get_parameter(name).value == good
        finally:
            node.destroy_node()


def test_read_only_structural_parameters():
    with ros_context() as ctx:
        node = MpcNode(context=ctx)
        try:
            for name, value in (("horizon", 20), ("dt", 0.02)):
                result = node.set_parameters([Parameter(name, value=value)])[0]
                assert not result.successful
            assert node.get_parameter("horizon").value == 50
        finally:
            node.destroy_node()


def test_run_time_change_rebuilds_the_controller():
    with ros_context() as ctx:
        node = MpcNode(context=ctx)
        try:
            before = node.ticker
            assert node.set_parameters([Parameter("control_weights", value=[2.0, 2.0])])[
                0
            ].successful
            assert node.ticker is not before
            assert node.ticker.controller.config.weights.control == (2.0, 2.0)
        finally:
            node.destroy_node()


def test_qp_iteration_limit_replaces_the_solver_and_keeps_the_warm_start():
    from quad2d_mpc.qp import make_backend

    with ros_context() as ctx:
        # PIQP needs about a dozen iterations per QP, so a limit of 1 fails every QP
        node = MpcNode(
            context=ctx, parameter_overrides=[Parameter("solver", value="piqp-persistent")]
        )
        try:
            ticker, backend = node.ticker, node.ticker.controller.backend
            ticker.on_state(0, np.zeros(6))
            plan = ticker.controller._last_z.copy()
            assert node.set_parameters([Parameter("qp_max_iterations", value=1)])[0].successful
            assert node.ticker is ticker  # not rebuilt: warm start and fallback plan kept
            assert node.ticker.controller.backend is not backend
            assert node.ticker.controller.backend.settings["max_iter"] == 1
            failed = ticker.on_state(40_000_000, np.zeros(6)).output
            assert failed.fallback and "qp_failed" in failed.reason
            _, us = ticker.controller.problem.split(plan)
            np.testing.assert_array_equal(failed.command, us[1])  # the plan, one step on
            assert node.set_parameters([Parameter("qp_max_iterations", value=0)])[0].successful
            assert not ticker.on_state(80_000_000, np.zeros(6)).output.fallback
        finally:
            node.destroy_node()
    with pytest.raises(InvalidParameterError, match="solver"):
        make_backend("not-a-solver", 3)
    with pytest.raises(InvalidParameterError, match="max_iterations"):
        make_backend("active-set", -1)
    # the active-set solver: at most 3 banded factorizations, then PIQP with 3 iterations
    limited = make_backend("active-set", 3)
    assert limited.max_iterations == 3 and limited.fallback.settings["max_iter"] == 3


def test_rebuilt_controller_unwraps_the_angle_against_the_last_state():
    """The quadrotor lags the reference by more than pi at step 61 (theta 0.2 rad against
    3.83): after a rebuild the angle must still be unwrapped against its own last value."""
    with ros_context() as ctx:
        node = MpcNode(context=ctx)
        try:
            x = np.zeros(6)
            x[4] = 0.2
            node.ticker.on_state(60 * 40_000_000, x)
            hint = node.ticker.theta_hint(61)
            assert node.set_parameters([Parameter("control_weights", value=[2.0, 2.0])])[
                0
            ].successful
            assert node.ticker.theta_hint(61) == hint == pytest.approx(0.2)
            assert node.ticker.is_duplicate(60 * 40_000_000)
        finally:
            node.destroy_node()


# ------------------------------------------------------------ every parameter, swept
def bad_values(spec) -> list:
    """Values ``spec`` must refuse: the wrong type, non-finite, out of range, bad choice/length."""
    d = spec.default
    if isinstance(d, bool):
        return ["yes", 1]
    if isinstance(d, str):
        return [3.0] + (["not-a-choice"] if spec.choices else [])
    if isinstance(d, int):
        out = [1.5, "many"]
        out += [int(spec.low) - 1] if spec.low is not None else []
        out += [int(spec.high) + 1] if spec.high is not None else []
        return out
    if isinstance(d, float):
        out = [math.nan, math.inf, -math.inf, "fast"]
        out += [spec.low - 1e-3 * max(1.0, abs(spec.low))] if spec.low is not None else []
        out += [spec.high + 1e-3 * max(1.0, abs(spec.high))] if spec.high is not None else []
        return out
    # double arrays
    good = [float(v) for v in d]
    out = [["a"] * len(good), good[:-1] + [math.nan]]
    out += [good + [good[-1]]] if spec.length is not None else []
    if spec.low is not None:
        out.append([spec.low - 1.0] + good[1:])
    if spec.high is not None:
        out.append(good[:-1] + [spec.high + 1.0])
    return out


def _sweep():
    from quad2d_mpc.ros.mpc_node import mpc_param_specs
    from quad2d_sim.ros.disturbance_node import disturbance_param_specs
    from quad2d_sim.simulator_params import simulator_param_specs

    for node_cls, specs in (
        (SimulatorNode, simulator_param_specs()),
        (MpcNode, mpc_param_specs()),
        (DisturbanceNode, disturbance_param_specs()),
    ):
        for spec in specs:
            yield node_cls, spec, bad_values(spec)


SWEEP = list(_sweep())


@pytest.mark.parametrize(
    "node_cls, spec, values", SWEEP, ids=[f"{c.__name__}.{s.name}" for c, s, _ in SWEEP]
)
def test_every_parameter_refuses_bad_values_at_start_and_at_run_time(node_cls, spec, values):
    assert values, "no bad value generated"
    with ros_context() as ctx:
        for value in values:
            with pytest.raises(START_ERRORS) as info:
                node = node_cls(
                    context=ctx, parameter_overrides=[Parameter(spec.name, value=value)]
                )
                node.destroy_node()
            assert spec.name in str(info.value), (value, str(info.value))
        node = node_cls(context=ctx)
        try:
            old = node.get_parameter(spec.name).value
            for value in values:
                try:
                    result = node.set_parameters([Parameter(spec.name, value=value)])[0]
                    assert not result.successful, value
                except START_ERRORS:
                    pass  # rclpy refuses a type change before our check sees it
                now = node.get_parameter(spec.name).value
                assert now == old or (isinstance(old, float) and math.isnan(old)), (value, now)
        finally:
            node.destroy_node()

