from dataclasses import replace

import numpy as np
import pytest

from quad2d_mpc.closed_loop import run_closed_loop, tracking_rmse
from quad2d_mpc.mpc import MPCConfig, MPCController, clamp_command, trajectory_reference
from quad2d_mpc.qp import OsqpBackend
from quad2d_mpc.qp.active_set import ActiveSetBackend
from quad2d_mpc.reference import loop_reference
from quad2d_sim.errors import InvalidInputError, InvalidParameterError
from quad2d_sim.model import QuadrotorParams


def test_rti_takes_one_qp_per_tick_and_tracks():
    params = QuadrotorParams()
    controller = MPCController(params, MPCConfig(mode="rti"))
    run = run_closed_loop(controller, np.zeros(6), 100)
    assert np.all(run.sqp_iterations == 1)
    assert run.fallbacks == 0
    assert tracking_rmse(run.x, run.x_ref) < 0.85  # one loop, corners included
    assert run.u.min() >= 0.0 and run.u.max() <= 10.0


def test_failed_solve_falls_back_to_the_shifted_plan_and_recovers():
    params = QuadrotorParams()
    controller = MPCController(params, MPCConfig(horizon=20))
    x = np.zeros(6)
    first = controller.step(x, 0)
    assert not first.fallback
    good_backend = controller.backend
    controller.backend = OsqpBackend({"max_iter": 1, "polishing": False})  # cannot solve
    failed = controller.step(x, 1)
    assert failed.fallback and "qp_failed" in failed.reason
    # the previous plan's control for step 1, within bounds
    np.testing.assert_allclose(failed.command, clamp_command(first.result.u[1], params))
    controller.backend = good_backend
    recovered = controller.step(x, 2)
    assert not recovered.fallback and recovered.result.iterations > 0


def test_no_plan_yet_falls_back_to_hover():
    params = QuadrotorParams()
    controller = MPCController(params, MPCConfig(horizon=20))
    controller.backend = OsqpBackend({"max_iter": 1, "polishing": False})
    out = controller.step(np.zeros(6), 0)
    assert out.fallback
    np.testing.assert_allclose(out.command, params.hover_thrust)


def test_bad_states_and_modes_refused():
    controller = MPCController(QuadrotorParams(), MPCConfig(horizon=10))
    with pytest.raises(InvalidInputError):
        controller.step([0, 0, np.nan, 0, 0, 0], 0)
    with pytest.raises(InvalidInputError):
        controller.step(np.zeros(5), 0)
    with pytest.raises(InvalidParameterError, match="mode"):
        MPCConfig(mode="fast")


def test_clamp_command_never_returns_out_of_bounds_or_nan():
    params = QuadrotorParams()
    u = clamp_command([np.nan, 12.0], params)
    assert u[0] == params.hover_thrust and u[1] == params.thrust_max
    assert clamp_command([-3.0, np.inf], params).tolist() == [0.0, params.hover_thrust]


def test_trajectory_file_reference(tmp_path):
    x = loop_reference(0, 101)
    path = tmp_path / "trajectory.npz"
    np.savez(path, x=x)
    hold = trajectory_reference(path, "hold")
    np.testing.assert_array_equal(hold(95, 10)[-1], x[-1])
    repeat = trajectory_reference(path, "repeat")
    np.testing.assert_allclose(repeat(100, 101), loop_reference(100, 101))
    np.savez(tmp_path / "bad.npz", y=x)
    with pytest.raises(InvalidParameterError, match="trajectory_file"):
        trajectory_reference(tmp_path / "bad.npz")


def test_auto_solver_resolves_per_mode():
    assert MPCConfig().solver == "auto"
    assert MPCConfig().qp_solver == "active-set"
    assert MPCConfig(mode="rti").qp_solver == "active-set"
    assert MPCConfig(mode="rti", solver="piqp-persistent").qp_solver == "piqp-persistent"
    controller = MPCController(QuadrotorParams(), MPCConfig(mode="rti"))
    assert isinstance(controller.backend, ActiveSetBackend)
    controller = MPCController(QuadrotorParams(), MPCConfig(mode="rti", solver="piqp-persistent"))
    assert controller.backend.solver == "piqp-persistent"


def test_a_tick_after_skipped_states_starts_from_the_plan_shifted_that_far():
    """Realtime answers only the newest state: three steps on, the last plan is still the start."""
    params = QuadrotorParams()
    every_tick = run_closed_loop(MPCController(params), np.zeros(6), 31)
    skipping = MPCController(params)
    run_closed_loop(skipping, np.zeros(6), 28)  # ticks 0..27: the same states as above
    x30 = every_tick.x[30]
    from_plan = skipping.step(x30, 30)  # states 28 and 29 never reached it
    from_hover = MPCController(params).step(x30, 30)
    assert from_plan.result.converged and from_hover.result.converged
    assert from_plan.result.iterations < from_hover.result.iterations
    np.testing.assert_allclose(from_plan.command, every_tick.u[30], atol=1e-3)
    # beyond the horizon the old plan says nothing: a cold start, as a new controller's
    later = 30 + skipping.config.horizon + 1
    beyond, fresh = skipping.step(x30, later), MPCController(params).step(x30, later)
    assert beyond.result.iterations == fresh.result.iterations
    np.testing.assert_allclose(beyond.command, fresh.command, atol=1e-9)


def test_theta_curvature_hessian_reaches_the_same_loop_in_fewer_iterations():
    """The stop rule is the Lagrangian's, so the Hessian changes the path, not the answer."""
    params = QuadrotorParams()
    runs = {}
    for hessian in ("gauss-newton", "theta-curvature"):
        config = MPCConfig()
        # at the cap of 30 that this comparison was made at: Gauss-Newton hits it
        config = replace(config, sqp=replace(config.sqp, hessian=hessian, max_iterations=30))
        runs[hessian] = run_closed_loop(MPCController(params, config), np.zeros(6), 100)
    gn, curved = runs["gauss-newton"], runs["theta-curvature"]
    assert curved.sqp_iterations.sum() < 0.85 * gn.sqp_iterations.sum()  # 995 vs 1271 here
    assert curved.converged.mean() > gn.converged.mean()
    both = gn.converged & curved.converged
    # converged ticks from the same state answer alike; the loops stay within mm
    np.testing.assert_allclose(curved.x, gn.x, atol=5e-3)
    assert both.sum() > 80
    assert abs(tracking_rmse(curved.x, curved.x_ref) - tracking_rmse(gn.x, gn.x_ref)) < 1e-3


def test_the_qp_fallbacks_workspaces_are_set_up_before_the_first_tick():
    """PIQP's first solve of a pattern costs several ms: prime_solvers sets up both
    patterns (exact and Gauss-Newton), so the run's fallbacks (seed 3 has one at
    tick 1) set up nothing, and the priming itself leaves no warm start or count."""
    from quad2d_mpc.qp import PiqpBackend
    from quad2d_sim.simulation import disturbance_schedule

    class CountingPiqp(PiqpBackend):
        setups = 0

        def _setup(self, qp, lb, ub):
            CountingPiqp.setups += 1
            super()._setup(qp, lb, ub)

    controller = MPCController(QuadrotorParams())
    controller.backend = ActiveSetBackend(fallback=CountingPiqp())
    controller.prime_solvers()
    assert CountingPiqp.setups == 2
    assert controller.backend.fallbacks == 0 and controller._last_z is None
    run = run_closed_loop(controller, np.zeros(6), 30, disturbance_schedule(30, 3))
    assert controller.backend.fallbacks > 0 and run.converged.all()
    assert CountingPiqp.setups == 2


def test_the_node_defaults_build_the_controllers_default_sqp():
    from quad2d_mpc.node_settings import build_ticker, mpc_param_specs

    values = {s.name: s.default for s in mpc_param_specs()}
    assert build_ticker(values).controller.config.sqp == MPCConfig().sqp
    other = {"indefinite": "lift", "second_order_correction": False}
    changed = build_ticker(values | other).controller.config.sqp
    assert (changed.indefinite, changed.second_order_correction) == ("lift", False)


def test_every_mpc_setting_is_a_node_parameter_with_the_same_default():
    """One source: the node's parameters are derived from the config dataclasses, so a
    field added to MPCConfig (or its nested settings) reaches ``ros2 param`` by itself."""
    from quad2d_mpc.node_settings import (
        CONFIG_FIELDS_NOT_PARAMETERS,
        MpcNodeSettings,
        mpc_param_specs,
    )
    from quad2d_sim.settings import leaf_settings, param_name

    specs = {s.name: s for s in mpc_param_specs()}
    assert len(specs) == len(mpc_param_specs())  # no name declared twice
    for config in (MPCConfig(), MpcNodeSettings(), QuadrotorParams()):
        for path, field, value in leaf_settings(config):
            if path in CONFIG_FIELDS_NOT_PARAMETERS:
                continue
            spec = specs.pop(param_name(path, field))
            expected = [float(v) for v in value] if isinstance(value, tuple) else value
            assert spec.default == expected and type(spec.default) is type(
                getattr(expected, "value", expected)
            ), path
            assert spec.description, path
    assert not specs  # every node parameter is a settings field


def test_node_values_build_the_config_they_describe():
    from quad2d_mpc.node_settings import build_ticker, mpc_param_specs

    values = {s.name: s.default for s in mpc_param_specs()}
    assert build_ticker(values).controller.config == MPCConfig()
    changed = values | {
        "hessian": "gauss-newton",
        "hessian_regularization": 0.01,
        "gauss_newton_start": 2,
        "low_margin": False,
        "sqp_step_tolerance": 1e-5,
        "altitude_l1_penalty": 300.0,
        "recovery_start": "righting",
    }
    config = build_ticker(changed).controller.config
    assert config.sqp.hessian == "gauss-newton" and config.sqp.regularization == 0.01
    assert config.sqp.gauss_newton_start == 2 and config.sqp.low_margin is False
    assert config.sqp.step_tolerance == 1e-5 and config.sqp.tolerance == MPCConfig().sqp.tolerance
    assert config.altitude.l1_penalty == 300.0 and config.recovery_start == "righting"
    # a value the dataclass refuses is refused under the node parameter's name
    with pytest.raises(InvalidParameterError, match="sqp_tolerance"):
        build_ticker(values | {"sqp_tolerance": 0.0})
