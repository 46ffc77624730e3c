import math

import numpy as np
import pytest

from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import (
    CONTROL_DIM,
    OMEGA,
    PX,
    PY,
    STATE_DIM,
    THETA,
    VX,
    VY,
    QuadrotorParams,
    continuous_jacobians,
    discrete_jacobians,
    euler_step,
    hover_state,
    vector_field,
)


def test_hover_is_an_equilibrium():
    params = QuadrotorParams()
    x = hover_state(0.3, 2.0)
    u = np.full(CONTROL_DIM, params.hover_thrust)
    assert params.hover_thrust == pytest.approx(2.4525)
    np.testing.assert_allclose(vector_field(x, u, params), 0.0, atol=1e-15)
    np.testing.assert_allclose(euler_step(x, u, params), x, atol=1e-15)


def test_vector_field_signs():
    params = QuadrotorParams()
    x = np.zeros(STATE_DIM)
    x[THETA] = 0.5
    x[VX], x[VY], x[OMEGA] = 1.0, -2.0, 3.0
    u = np.array([3.0, 1.0])
    f = vector_field(x, u, params)
    assert f[PX] == 1.0 and f[PY] == -2.0 and f[THETA] == 3.0
    assert f[VX] == pytest.approx(-4.0 * math.sin(0.5) / 0.5)  # tilting left pushes to -x
    assert f[VY] == pytest.approx(4.0 * math.cos(0.5) / 0.5 - 9.81)
    assert f[OMEGA] == pytest.approx(0.15 * 2.0 / 0.1)  # u1 > u2 spins counter-clockwise


def test_euler_step_matches_definition():
    params = QuadrotorParams(dt=0.01)
    rng = np.random.default_rng(1)
    x, u = rng.normal(size=STATE_DIM), rng.uniform(0, 10, CONTROL_DIM)
    np.testing.assert_allclose(euler_step(x, u, params), x + 0.01 * vector_field(x, u, params))


def test_jacobians_match_finite_differences_over_a_horizon():
    params = QuadrotorParams()
    rng = np.random.default_rng(42)
    x = rng.normal(size=(20, STATE_DIM)) * 2.0
    u = rng.uniform(0.0, 10.0, size=(20, CONTROL_DIM))
    a, b = continuous_jacobians(x, u, params)
    assert a.shape == (20, 6, 6) and b.shape == (20, 6, 2)
    eps = 1e-6
    for i in range(STATE_DIM):
        d = np.zeros(STATE_DIM)
        d[i] = eps
        fd = (vector_field(x + d, u, params) - vector_field(x - d, u, params)) / (2 * eps)
        np.testing.assert_allclose(a[:, :, i], fd, atol=1e-7)
    for j in range(CONTROL_DIM):
        d = np.zeros(CONTROL_DIM)
        d[j] = eps
        fd = (vector_field(x, u + d, params) - vector_field(x, u - d, params)) / (2 * eps)
        np.testing.assert_allclose(b[:, :, j], fd, atol=1e-7)
    ad, bd = discrete_jacobians(x, u, params)
    np.testing.assert_allclose(ad, np.eye(6) + params.dt * a)
    np.testing.assert_allclose(bd, params.dt * b)


@pytest.mark.parametrize(
    "field, value",
    [
        ("mass", 0.0),
        ("mass", -1.0),
        ("dt", 0.0),
        ("inertia", -0.1),
        ("arm_length", 0.0),
        ("gravity", -9.81),
        ("mass", float("nan")),
        ("dt", float("inf")),
        ("thrust_max", 0.0),
        ("thrust_max", -1.0),
        ("mass", "heavy"),
    ],
)
def test_invalid_parameters_name_the_field(field, value):
    with pytest.raises(InvalidParameterError, match=field) as info:
        QuadrotorParams(**{field: value})
    assert info.value.field == field


def test_thrust_bounds_order_is_checked():
    with pytest.raises(InvalidParameterError, match="thrust_max"):
        QuadrotorParams(thrust_min=5.0, thrust_max=5.0)
    QuadrotorParams(thrust_min=1.0, thrust_max=5.0)  # a valid pair is accepted
