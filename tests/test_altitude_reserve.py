"""The altitude reserve (bench.crash_avoidability) against the physics it must reproduce."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quad2d_sim.model import PY, THETA, VY, QuadrotorParams, euler_step

pytest.importorskip("casadi")

HORIZON = 40


@pytest.fixture(scope="module")
def reserve():
    from bench.casadi_models import AltitudeReserve

    return AltitudeReserve(QuadrotorParams(), HORIZON)


def full_thrust_floor(x0: np.ndarray, params: QuadrotorParams) -> float:
    """Upright with both rotors at their maximum: the largest upward acceleration at every step."""
    x, lowest = x0.copy(), math.inf
    for _ in range(HORIZON):
        x = euler_step(x, np.full(2, params.thrust_max), params)
        lowest = min(lowest, x[PY])
    return lowest


def starts(params: QuadrotorParams) -> list[np.ndarray]:
    return [np.full((HORIZON, 2), params.hover_thrust), np.zeros((HORIZON, 2))]


def test_an_upright_fall_is_stopped_by_full_thrust_and_no_better(reserve):
    params = QuadrotorParams()
    x0 = np.array([0.0, 0.0, 1.0, -4.0, 0.0, 0.0])
    floor, u = reserve.floor(x0, starts(params))
    expected = full_thrust_floor(x0, params)
    assert expected < 1.0 + params.dt * x0[VY]  # the fall goes on after the first step
    # Ipopt's tolerance is 1e-6; the floor is a real sequence's, so never above the optimum
    assert floor == pytest.approx(expected, abs=1e-5)
    assert floor <= expected + 1e-9
    assert np.all((u >= params.thrust_min - 1e-9) & (u <= params.thrust_max + 1e-9))


def test_rising_the_reserve_is_the_altitude_after_the_first_step(reserve):
    params = QuadrotorParams()
    x0 = np.array([0.0, 0.0, 1.0, 0.3, 0.0, 0.0])
    floor, _ = reserve.floor(x0, starts(params))
    # py_1 = py_0 + dt vy_0 is fixed by the state; from there the body can climb
    assert floor == pytest.approx(x0[PY] + params.dt * x0[VY], abs=1e-6)


def test_upside_down_the_same_fall_goes_lower(reserve):
    params = QuadrotorParams()
    upright = np.array([0.0, 0.0, 1.0, -4.0, 0.0, 0.0])
    inverted = upright.copy()
    inverted[THETA] = math.pi
    floor_upright, _ = reserve.floor(upright, starts(params))
    floor_inverted, _ = reserve.floor(inverted, starts(params))
    # it has to turn over before thrust can stop the fall
    assert floor_inverted < floor_upright - 0.5
    assert floor_inverted < 0.0
