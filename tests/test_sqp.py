import math
import time
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.ocp_config import CostWeights
from quad2d_mpc.planner import PlanConfig, build_plan_problem, plan_backend, plan_loop
from quad2d_mpc.qp import QPBackend, QpsolversBackend
from quad2d_mpc.qp.active_set import ActiveSetBackend
from quad2d_mpc.sqp import Filter, SQPSettings, SQPStatus, solve_sqp
from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import PY, THETA, QuadrotorParams


def test_filter_accepts_improvement_in_either_measure():
    f = Filter()
    assert f.acceptable(100.0, 10.0)  # empty filter: anything finite
    f.add(100.0, 10.0)
    assert f.acceptable(99.0, 50.0)  # lower cost
    assert f.acceptable(500.0, 9.0)  # lower violation
    assert not f.acceptable(100.0, 10.0)  # equal in both is not an improvement
    assert not f.acceptable(101.0, 11.0)  # worse in both
    f.add(90.0, 20.0)
    assert len(f) == 2
    assert f.acceptable(95.0, 15.0)  # beats (100, 10) on cost and (90, 20) on violation
    assert not f.acceptable(95.0, 25.0)  # dominated by (90, 20)
    assert f.acceptable(95.0, 5.0)  # beats both pairs on violation
    assert f.acceptable(80.0, 15.0)  # beats both on cost
    assert not f.acceptable(float("nan"), 0.0)


def test_filter_drops_dominated_pairs():
    f = Filter()
    f.add(100.0, 10.0)
    f.add(90.0, 20.0)
    f.add(80.0, 5.0)  # dominates both
    assert len(f) == 1
    assert not f.acceptable(85.0, 6.0)


def test_settings_refuse_bad_values():
    for kwargs, name in [
        ({"rho": 1.0}, "rho"),
        ({"rho": 0.0}, "rho"),
        ({"alpha_min": 0.0}, "alpha_min"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"tolerance": float("nan")}, "tolerance"),
        ({"time_budget": -1.0}, "time_budget"),
        ({"gauss_newton_start": -1}, "gauss_newton_start"),
        ({"gauss_newton_start": 1.5}, "gauss_newton_start"),
        ({"gauss_newton_start": True}, "gauss_newton_start"),
        ({"indefinite": "mirror"}, "indefinite"),
    ]:
        with pytest.raises(InvalidParameterError, match=name):
            SQPSettings(**kwargs)


@pytest.fixture(scope="module")
def loop_plan():
    return plan_loop(PlanConfig())


def test_loop_plan_converges_to_a_feasible_loop(loop_plan):
    r = loop_plan.sqp
    assert r.status is SQPStatus.CONVERGED
    assert r.violation < 1e-4 and r.stationarity < 1e-4
    assert r.u.min() >= -1e-6 and r.u.max() <= 10.0 + 1e-6
    assert r.x[:, PY].min() >= -1e-6
    assert r.x[-1, THETA] > 2 * math.pi  # it completes the flip
    h = r.history_arrays()
    assert len(h["alpha"]) == r.iterations and np.all((h["alpha"] > 0) & (h["alpha"] <= 1))
    assert h["violation"][-1] == pytest.approx(r.violation)


def test_loop_plan_is_a_kkt_point(loop_plan):
    """Multipliers fitted independently of the SQP's (bounded least squares)."""
    problem, z = loop_plan.problem, loop_plan.sqp.z
    grad = problem.gradient(z)
    A = problem.eq_jacobian(z).toarray()
    tol = 1e-6
    lower = np.flatnonzero(z - problem.lb_qp < tol)
    upper = np.flatnonzero(problem.ub_qp - z < tol)
    cols = [A.T]
    lo, hi = [np.full(A.shape[0], -np.inf)], [np.full(A.shape[0], np.inf)]
    for idx, sign in ((lower, -1.0), (upper, 1.0)):
        E = np.zeros((problem.n_z, idx.size))
        E[idx, np.arange(idx.size)] = 1.0
        cols.append(E)
        lo.append(np.full(idx.size, -np.inf if sign < 0 else 0.0))
        hi.append(np.full(idx.size, 0.0 if sign < 0 else np.inf))
    M = np.hstack(cols)
    fit = lsq_linear(
        M, -grad, bounds=(np.concatenate(lo), np.concatenate(hi)), method="bvls", lsmr_tol="auto"
    )
    residual = np.max(np.abs(M @ fit.x + grad))
    assert residual < 1e-4
    assert np.max(np.abs(grad)) > 1.0  # not trivially stationary: constraints carry the load


def test_loop_plan_matches_ipopt(loop_plan):
    pytest.importorskip("casadi")
    # the CasADi model is written from design §2, not from our QP assembly
    from bench.casadi_models import solve_plan_with_ipopt

    cost, z = solve_plan_with_ipopt(loop_plan.problem, np.zeros(loop_plan.problem.n_z))
    assert loop_plan.sqp.cost == pytest.approx(cost, rel=1e-3)
    assert z[loop_plan.problem.state_index[-1, THETA]] > 2 * math.pi


def test_one_gauss_newton_step_first_puts_the_exact_plan_on_the_loop(loop_plan):
    """From y = 0 the exact Hessian alone converges to the minimum that stops at θ ≈ 3.7
    rad; after one Gauss-Newton iteration (the planner's default) it flies the loop, to
    the same optimum as the default plan (OSQP) within the SQP's tolerance."""
    problem = build_plan_problem(PlanConfig())
    z0 = problem.initial_guess("zero")
    alone = solve_sqp(
        problem, z0, SQPSettings(max_iterations=500, hessian="exact"), plan_backend("active-set")
    )
    started = solve_sqp(
        problem, z0, PlanConfig(solver="active-set").sqp, plan_backend("active-set")
    )
    assert alone.converged and started.converged
    assert alone.x[-1, THETA] < 2 * math.pi < started.x[-1, THETA]
    assert started.cost < alone.cost
    assert started.cost == pytest.approx(loop_plan.sqp.cost, rel=1e-4)
    hessians = [h.hessian for h in started.history]
    assert hessians[0] == "gauss-newton" and "exact" in hessians[1:]
    # where the reduced Hessian was indefinite the iteration took the shifted exact QP
    # (the planner's inertia correction with the active set), not the Gauss-Newton QP
    assert PlanConfig(solver="active-set").sqp.indefinite == "shift"
    assert PlanConfig(solver="osqp").sqp.indefinite == "gauss-newton"  # OSQP: faster that way
    # (an exact QP the planner's active set cannot factor, now that it hands no QP to
    # PIQP early, takes the SQP's Gauss-Newton retry: rare)
    assert hessians[1:].count("gauss-newton") <= 0.1 * len(hessians)
    assert any(h.hessian_shift > 0.0 for h in started.history)


def test_the_plan_takes_corrected_full_steps_where_the_filter_rejects_full_ones(loop_plan):
    """Without the second-order correction the filter cuts many of the exact plan's
    steps to α = 1/2 and 1/4 (the Maratos effect); with it those are full steps."""
    problem = build_plan_problem(PlanConfig())
    z0 = problem.initial_guess("zero")
    settings = PlanConfig(solver="active-set").sqp
    assert settings.second_order_correction
    runs = {
        soc: solve_sqp(
            problem, z0, replace(settings, second_order_correction=soc), plan_backend("active-set")
        )
        for soc in (True, False)
    }
    for r in runs.values():
        assert r.converged and r.cost == pytest.approx(loop_plan.sqp.cost, rel=1e-4)
    assert not any(h.second_order_correction for h in runs[False].history)
    corrected = [h for h in runs[True].history if h.second_order_correction]
    assert corrected
    # the correction QP's solve counts as QP time, not as line search
    for r in runs.values():
        assert all(h.line_search_time >= 0.0 and h.qp_time > 0.0 for h in r.history)

    def cut(r):
        return sum(h.alpha < 1.0 for h in r.history)

    assert cut(runs[True]) < cut(runs[False]) / 2, (cut(runs[True]), cut(runs[False]))


def test_identity_weights_and_hover_guess_also_converge():
    r = plan_loop(PlanConfig(weights="identity", initial_guess="hover", horizon=60)).sqp
    assert r.status is SQPStatus.CONVERGED and r.violation < 1e-4


def test_failed_qp_is_a_status_with_the_last_good_iterate():
    problem = build_plan_problem(PlanConfig(horizon=40))
    z0 = problem.initial_guess("zero")
    starved = QpsolversBackend("osqp", {"max_iter": 5, "polishing": False})
    r = solve_sqp(problem, z0, SQPSettings(max_iterations=5), starved)
    assert r.status is SQPStatus.QP_FAILED
    assert r.iterations == 0
    np.testing.assert_array_equal(r.z, z0)  # nothing half-updated
    assert np.isfinite(r.cost) and r.violation == pytest.approx(problem.violation(z0))


def test_max_iterations_status():
    problem = build_plan_problem(PlanConfig(horizon=40))
    r = solve_sqp(problem, problem.initial_guess("zero"), SQPSettings(max_iterations=3))
    assert r.status is SQPStatus.MAX_ITERATIONS and r.iterations == 3


class SlowBackend(QPBackend):
    """An active-set backend whose every QP takes at least ``delay`` s."""

    def __init__(self, delay: float):
        self.inner, self.delay = ActiveSetBackend(), delay

    def solve(self, qp, *args):
        time.sleep(self.delay)
        return self.inner.solve(qp, *args)


def test_budget_starts_no_iteration_that_would_pass_it():
    """20 ms iterations, a 55 ms budget: the third would end past it, so it never starts."""
    problem = build_plan_problem(PlanConfig(horizon=40))
    # one QP per iteration: Gauss-Newton steps, no correction QP
    settings = SQPSettings(
        max_iterations=50,
        time_budget=0.055,
        hessian="gauss-newton",
        second_order_correction=False,
    )
    r = solve_sqp(problem, problem.initial_guess("zero"), settings, SlowBackend(0.02))
    assert r.status is SQPStatus.BUDGET_EXHAUSTED
    assert r.iterations == 2
    assert r.wall_time < 0.055


def test_equilibrium_problem_converges_at_once():
    """Hover on a hover reference, with no control cost, is optimal: no step to take."""
    params = QuadrotorParams()
    problem = TrajectoryProblem(params, 10, CostWeights(control=(0.0, 0.0)))
    problem.set_reference(np.tile([0, 0, 1.0, 0, 0, 0], (11, 1)))
    problem.set_initial_state([0, 0, 1.0, 0, 0, 0])
    r = solve_sqp(problem, problem.initial_guess("hover"))
    assert r.converged and r.iterations == 0
    np.testing.assert_allclose(r.u, params.hover_thrust, atol=1e-9)
    assert r.cost == pytest.approx(0.0, abs=1e-12)
