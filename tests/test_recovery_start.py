"""The MPC's altitude options: the recovery start, the plain formulation, their parameters."""

from dataclasses import replace

import numpy as np
import pytest

from quad2d_mpc.closed_loop import run_closed_loop
from quad2d_mpc.mpc import (
    MPCConfig,
    MPCController,
    RecoveryStart,
    better_result,
    righting_rollout,
)
from quad2d_mpc.ocp_config import PLAIN_ALTITUDE, AltitudeConstraint, AltitudeMode
from quad2d_mpc.sqp import SQPResult, SQPStatus
from quad2d_mpc.tick import MPCTicker
from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import OMEGA, PY, THETA, VY, QuadrotorParams, euler_step
from quad2d_sim.simulation import disturbance_schedule


def fake_result(cost: float, converged: bool) -> SQPResult:
    status = SQPStatus.CONVERGED if converged else SQPStatus.MAX_ITERATIONS
    z = np.zeros(4)
    return SQPResult(status, z, z, z, cost, 0.0, 0.0, 3, None, 0.0, "solved")


def test_better_result_prefers_converged_then_lower_cost():
    cheap, dear = fake_result(1.0, True), fake_result(2.0, True)
    assert better_result(cheap, dear) is cheap
    assert better_result(dear, cheap) is cheap
    unconverged_cheaper = fake_result(0.5, False)
    assert better_result(unconverged_cheaper, dear) is dear
    assert better_result(dear, unconverged_cheaper) is dear
    tie = fake_result(1.0, True)
    assert better_result(tie, cheap) is cheap  # a tie keeps the incumbent


def test_righting_rollout_is_dynamically_consistent_and_levels_the_body():
    params = QuadrotorParams()
    x0 = np.array([0.3, 1.0, 0.5, -1.5, 2.0 * np.pi + 1.0, -3.0])
    xs, us = righting_rollout(x0, 50, params)
    assert xs.shape == (51, 6) and us.shape == (50, 2)
    np.testing.assert_array_equal(xs[0], x0)
    for k in range(50):
        np.testing.assert_allclose(xs[k + 1], euler_step(xs[k], us[k], params), atol=1e-12)
    assert us.min() >= params.thrust_min and us.max() <= params.thrust_max
    # upright means the multiple of 2 pi nearest to the start, and the fall stopped
    assert abs(xs[-1, THETA] - 2.0 * np.pi) < 0.05 and abs(xs[-1, OMEGA]) < 0.1
    assert abs(xs[-1, VY]) < 0.1


def pushed_tick(config: MPCConfig, push_vy: float = -2.0):
    """Ten undisturbed ticks from rest, then a push on vy: the tick answering it."""
    controller = MPCController(QuadrotorParams(), config)
    x = np.zeros(6)
    for k in range(10):
        out = controller.step(x, k)
        assert not out.recovery_start  # no push, no second start
        x = euler_step(x, out.command, controller.params)
    x = x.copy()
    x[VY] += push_vy
    return controller, controller.step(x, 10)


@pytest.mark.parametrize("guess", [g for g in RecoveryStart if g is not RecoveryStart.OFF])
def test_recovery_start_keeps_the_better_of_the_two_solutions(guess):
    base = MPCConfig(horizon=30)
    _, plain = pushed_tick(base)
    _, both = pushed_tick(replace(base, recovery_start=guess))
    assert not plain.recovery_start
    assert both.recovery_start
    # the first start is the same in both; the kept one is never worse
    assert better_result(both.result, plain.result) is both.result or (
        both.result.cost == plain.result.cost
    )
    if both.result.converged and plain.result.converged:
        assert both.result.cost <= plain.result.cost
    if not both.recovery_won:
        np.testing.assert_allclose(both.command, plain.command)


def test_small_push_runs_no_recovery_start():
    config = MPCConfig(horizon=30, recovery_start="righting", recovery_threshold=0.5)
    _, out = pushed_tick(config, push_vy=-0.3)
    assert not out.recovery_start


def test_plain_is_the_formulation_before_issue_13():
    plain = MPCConfig.plain()
    assert plain.altitude == PLAIN_ALTITUDE
    assert plain.altitude == AltitudeConstraint(
        mode=AltitudeMode.SOFT, py_min=0.0, l1_penalty=300.0, l2_penalty=30.0
    )
    assert plain.recovery_start == "off"
    # everything else is the default
    default = MPCConfig()
    assert (
        replace(plain, altitude=default.altitude, recovery_start=default.recovery_start) == default
    )
    assert MPCConfig.plain(mode="rti").mode == "rti"


def test_plain_never_runs_a_second_start():
    _, out = pushed_tick(replace(MPCConfig.plain(), horizon=30), push_vy=-3.0)
    assert not out.recovery_start and not out.recovery_won


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("recovery_start", "sometimes"),
        ("recovery_threshold", 0.0),
        ("recovery_threshold", -1.0),
        ("recovery_threshold", float("nan")),
        ("recovery_threshold", True),
    ],
)
def test_bad_recovery_settings_are_refused_by_name(field, value):
    with pytest.raises(InvalidParameterError, match=field):
        MPCConfig(**{field: value})


def test_fallback_plan_state_is_not_a_push():
    """A tick right after a cold start has no shifted plan: no second start."""
    controller = MPCController(QuadrotorParams(), MPCConfig(horizon=20, recovery_start="hover"))
    x = np.zeros(6)
    x[PY], x[VY] = 1.0, -3.0
    assert not controller.step(x, 0).recovery_start


def test_the_exact_penalty_keeps_seed_8_above_the_ground_where_plain_does_not():
    """Amplitude 1 (the report's pushes), seed 8, ground model off: the push at
    step 75 takes the plain formulation (w1 = 300, py_min 0) below -0.05 m by
    step 100; the default (the exact penalty w1 = 1e4, docs/ground.md) keeps it above."""
    pushes = disturbance_schedule(100, 8, 1.0)

    def lowest(config: MPCConfig) -> float:
        run = run_closed_loop(MPCController(QuadrotorParams(), config), np.zeros(6), 100, pushes)
        return float(run.x[:, PY].min())

    assert lowest(MPCConfig.plain()) < -0.05
    assert lowest(MPCConfig()) >= -0.05


def test_the_ticker_counts_recovery_starts_and_wins():
    controller = MPCController(QuadrotorParams(), MPCConfig(horizon=30, recovery_start="hover"))
    ticker = MPCTicker(controller, lockstep=True)
    dt_ns = int(round(controller.params.dt * 1e9))
    x = np.zeros(6)
    for k in range(6):
        if k == 5:
            x = x.copy()
            x[VY] -= 2.0  # a push
        out = ticker.on_state(k * dt_ns, x).output
        x = euler_step(x, out.command, controller.params)
    assert ticker.counters.recovery_starts == 1
    assert ticker.counters.recovery_wins == int(out.recovery_won)
