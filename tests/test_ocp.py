"""The sparse QP data against a plainly written dense construction."""

import numpy as np
import pytest

from quad2d_mpc.dynamics_kernels import jacobian_product
from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.ocp_config import AltitudeConstraint, CostWeights
from quad2d_mpc.qp_data import Multipliers
from quad2d_mpc.reference import loop_reference
from quad2d_sim.errors import InvalidInputError, InvalidParameterError
from quad2d_sim.model import THETA, QuadrotorParams, discrete_jacobians, euler_step

N = 4


def dense_reference(params, weights, x_ref, x_init, z):
    """Cost, gradient, c(z) and ∇c(z) written out stage by stage with dense blocks."""
    Q, R, QN = (np.diag(w) for w in (weights.state, weights.control, weights.terminal))
    n = 8 * N + 6
    P = np.zeros((n, n))
    q = np.zeros(n)
    const = 0.0
    c = np.zeros(6 * (N + 1))
    A = np.zeros((6 * (N + 1), n))
    xs = [z[8 * k : 8 * k + 6] for k in range(N + 1)]
    us = [z[8 * k + 6 : 8 * k + 8] for k in range(N)]
    for k in range(N + 1):
        W = QN if k == N else Q
        P[8 * k : 8 * k + 6, 8 * k : 8 * k + 6] = W
        q[8 * k : 8 * k + 6] = -W @ x_ref[k]
        const += 0.5 * x_ref[k] @ W @ x_ref[k]
        if k < N:
            P[8 * k + 6 : 8 * k + 8, 8 * k + 6 : 8 * k + 8] = R
    c[:6] = xs[0] - x_init
    A[:6, :6] = np.eye(6)
    for k in range(N):
        rows = slice(6 * (k + 1), 6 * (k + 2))
        c[rows] = xs[k + 1] - euler_step(xs[k], us[k], params)
        ad, bd = discrete_jacobians(xs[k], us[k], params)
        A[rows, 8 * (k + 1) : 8 * (k + 1) + 6] = np.eye(6)
        A[rows, 8 * k : 8 * k + 6] = -ad
        A[rows, 8 * k + 6 : 8 * k + 8] = -bd
    cost = 0.5 * z @ P @ z + q @ z + const
    return P, P @ z + q, cost, c, A


@pytest.mark.parametrize(
    "weights",
    [CostWeights(), CostWeights.named("identity"), CostWeights(terminal=(5.0, 0, 5.0, 0, 1.0, 0))],
)
def test_sparse_qp_equals_dense_construction(weights):
    params = QuadrotorParams()
    problem = TrajectoryProblem(params, N, weights)
    rng = np.random.default_rng(7)
    x_ref = loop_reference(18, N + 1)
    x_init = rng.normal(size=6)
    problem.set_reference(x_ref)
    problem.set_initial_state(x_init)
    for _ in range(3):  # values refresh while the pattern stays
        z = rng.normal(size=problem.n_z) * 3
        P, grad, cost, c, A = dense_reference(params, weights, x_ref, x_init, z)
        qp = problem.qp(z)
        np.testing.assert_allclose(qp.P.toarray(), P)
        np.testing.assert_allclose(qp.g, grad, atol=1e-12)
        assert problem.cost(z) == pytest.approx(cost, rel=1e-12)
        np.testing.assert_allclose(qp.b, -c, atol=1e-12)
        np.testing.assert_allclose(qp.A.toarray(), A, atol=1e-15)
    nnz = problem.A_eq.nnz
    problem.qp(np.zeros(problem.n_z))  # sin(0) = 0 entries stay structural
    assert problem.A_eq.nnz == nnz


def test_stationarity_and_violation_equal_the_dense_formulas():
    """The compiled ∇cᵀλ, ∇c d and violation against the dense c, ∇c of the model's."""
    params = QuadrotorParams()
    weights = CostWeights()
    alt = AltitudeConstraint(mode="soft", l1_penalty=10.0, l2_penalty=4.0, py_min=0.1)
    problem = TrajectoryProblem(params, N, weights, alt)
    rng = np.random.default_rng(3)
    x_ref = loop_reference(30, N + 1)
    problem.set_reference(x_ref)
    problem.set_initial_state(rng.normal(size=6))
    for _ in range(3):
        z = rng.normal(size=problem.n_z) * 3
        z[problem.control_index] = rng.uniform(-2.0, 12.0, size=(N, 2))  # some out of bounds
        m = Multipliers(
            rng.normal(size=problem.n_eq),
            rng.normal(size=problem.n_ineq),
            rng.normal(size=problem.n_z),
        )
        _, _, _, c, A = dense_reference(params, weights, x_ref, problem.x_init, z[: problem.n_y])
        grad = problem.gradient(z)
        r = grad + m.box
        r[: problem.n_y] += A.T @ m.eq
        py = z[problem._ineq_py_cols]
        r[problem._ineq_py_cols] -= m.ineq
        r[problem.slack_index] -= m.ineq
        assert problem.stationarity(z, m) == pytest.approx(np.abs(r).max(), rel=1e-12)
        d = rng.normal(size=problem.n_z)
        product = np.empty(problem.n_eq)
        jacobian_product(d, *problem._stage_jacobians, product)
        np.testing.assert_allclose(product, A @ d[: problem.n_y], rtol=1e-12, atol=1e-12)
        u = z[problem.control_index]
        s = z[problem.slack_index]
        expected = (
            np.abs(c).sum()
            + np.maximum(0.0, params.thrust_min - u).sum()
            + np.maximum(0.0, u - params.thrust_max).sum()
            + np.maximum(0.0, -s).sum()
            + np.maximum(0.0, 0.1 - py - s).sum()
        )
        assert problem.violation(z) == pytest.approx(expected, rel=1e-12)
    z[problem.slack_index[0]] = np.nan  # NaN is not hidden by the bound terms
    assert np.isnan(problem.violation(z))


def test_bounds_skip_the_steps_fixed_by_x_init():
    params = QuadrotorParams()
    problem = TrajectoryProblem(params, N)
    z = np.zeros(problem.n_z)
    qp = problem.qp(z)
    py = problem.state_index[:, 2]
    assert np.all(np.isinf(qp.lb[py[:2]]))  # py0, py1: no QP row
    np.testing.assert_array_equal(qp.lb[py[2:]], 0.0)
    np.testing.assert_array_equal(qp.lb[problem.control_index], params.thrust_min)
    np.testing.assert_array_equal(qp.ub[problem.control_index], params.thrust_max)


def test_violation_counts_every_bound_and_the_dynamics():
    params = QuadrotorParams()
    problem = TrajectoryProblem(params, N)
    x = np.zeros((N + 1, 6))
    u = np.full((N, 2), params.hover_thrust)
    z = problem.pack(x, u)
    assert problem.violation(z) == pytest.approx(0.0, abs=1e-12)  # hover at the origin
    z2 = z.copy()
    z2[problem.control_index[1, 0]] = 11.0  # 1 N above the bound + dynamics residual
    c = problem.constraints(z2)
    assert problem.violation(z2) == pytest.approx(1.0 + np.abs(c).sum())
    z3 = z.copy()
    z3[problem.state_index[0, 2]] = -0.5  # py0 below ground: bound and c0 both count
    assert problem.violation(z3) == pytest.approx(0.5 + np.abs(problem.constraints(z3)).sum())


def test_soft_altitude_slack_penalty_and_violation():
    params = QuadrotorParams()
    alt = AltitudeConstraint(mode="soft", l1_penalty=10.0, l2_penalty=4.0)
    problem = TrajectoryProblem(params, N, altitude=alt)
    assert problem.n_slack == N - 1 and problem.G.shape == (N - 1, problem.n_z)
    x = np.zeros((N + 1, 6))
    x[3, 2] = -0.2
    u = np.full((N, 2), params.hover_thrust)
    z = problem.pack(x, u)  # default slacks make py + s >= 0 hold
    s = z[problem.slack_index]
    assert s[1] == pytest.approx(0.2) and np.count_nonzero(s) == 1
    hard = TrajectoryProblem(params, N)
    base = hard.cost(hard.pack(x, u))
    assert problem.cost(z) == pytest.approx(base + 10.0 * 0.2 + 0.5 * 4.0 * 0.04)
    v_dyn = np.abs(problem.constraints(z)).sum()
    assert problem.violation(z) == pytest.approx(v_dyn)
    z[problem.slack_index[1]] = 0.0
    assert problem.violation(z) == pytest.approx(v_dyn + 0.2)


def test_shift_drops_the_first_stage():
    problem = TrajectoryProblem(QuadrotorParams(), N)
    z = np.arange(problem.n_z, dtype=float)
    x, u = problem.split(problem.shift(z))
    x0, u0 = problem.split(z)
    np.testing.assert_array_equal(x[:-1], x0[1:])
    # the new last state is the Euler step of the old last state and control
    np.testing.assert_allclose(x[-1], euler_step(x0[-1], u0[-1], problem.params))
    np.testing.assert_array_equal(u[:-1], u0[1:])
    np.testing.assert_array_equal(u[-1], u0[-1])


def test_bad_inputs_refused():
    problem = TrajectoryProblem(QuadrotorParams(), N)
    with pytest.raises(InvalidInputError):
        problem.set_initial_state([0, 0, np.nan, 0, 0, 0])
    with pytest.raises(InvalidInputError):
        problem.set_reference(np.zeros((N, 6)))
    with pytest.raises(InvalidParameterError, match="horizon"):
        TrajectoryProblem(QuadrotorParams(), 1)
    with pytest.raises(InvalidParameterError, match="state_weights"):
        CostWeights(state=(1, 1, 1, 1, 1, -1))
    with pytest.raises(InvalidParameterError, match="control_weights"):
        CostWeights(control=(1.0,))
    with pytest.raises(InvalidParameterError, match="weights"):
        CostWeights.named("heavy")
    with pytest.raises(InvalidParameterError, match="mode.*not one of hard, soft, off"):
        AltitudeConstraint(mode="sometimes")


def test_constraint_cache_follows_x_init_and_is_read_only():
    problem = TrajectoryProblem(QuadrotorParams(), 5)
    z = problem.initial_guess("hover")
    c = problem.constraints(z)
    assert not c.flags.writeable
    problem.x_init[:] = 1.0  # changed in place, not through set_initial_state
    np.testing.assert_allclose(problem.constraints(z)[:6], z[:6] - 1.0)


def test_theta_curvature_is_the_lagrangian_second_derivative_on_theta():
    """∂²(λᵀc)/∂θ_k² by central differences of c, clipped at 0, on every stage k < N."""
    params = QuadrotorParams()
    problem = TrajectoryProblem(params, N)
    rng = np.random.default_rng(11)
    z = rng.normal(size=problem.n_z)
    z[problem.control_index] = rng.uniform(0.5, 6.0, size=(N, 2))
    lam = rng.normal(scale=20.0, size=problem.n_eq)
    h = 1e-4

    def lagrangian_c(zz):
        return float(lam @ problem.constraints(zz))

    expected = []
    for k in range(N):
        i = problem.state_index[k, THETA]
        up, down = z.copy(), z.copy()
        up[i] += h
        down[i] -= h
        second = (lagrangian_c(up) - 2 * lagrangian_c(z) + lagrangian_c(down)) / h**2
        expected.append(max(second, 0.0))
    got = problem.theta_curvature(z, lam)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert np.any(got > 0.0) and np.any(np.array(expected) == 0.0)  # both cases seen

    # the QP carries it on the θ diagonal, nothing else changes
    base = problem.qp(z)
    curved = problem.qp(z, Multipliers(lam, np.zeros(problem.n_ineq), np.zeros(problem.n_z)))
    added = curved.hessian_diag - base.hessian_diag
    np.testing.assert_allclose(added[problem.state_index[:-1, THETA]], got, atol=1e-12)
    added[problem.state_index[:-1, THETA]] = 0.0
    assert not np.any(added)
    np.testing.assert_array_equal(curved.P.diagonal(), curved.hessian_diag)
    np.testing.assert_array_equal(base.P.diagonal(), problem.hessian_diag)  # P itself kept
