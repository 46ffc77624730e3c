"""The persistent workspaces and the qpsolvers path agree on the same QPs."""

from dataclasses import replace

import numpy as np
import pytest

from quad2d_mpc.closed_loop import run_closed_loop
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.planner import PlanConfig, build_plan_problem
from quad2d_mpc.qp import (
    MEASURED_TICKS,
    QpsolversBackend,
    budget_warning,
    make_backend,
    solver_choices,
)
from quad2d_mpc.qp_data import Multipliers
from quad2d_mpc.reference import loop_reference
from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.model import QuadrotorParams
from quad2d_sim.simulation import disturbance_schedule
from tests.qp_checks import objective

# A tight reference through qpsolvers.  The QPs are nearly flat along some
# directions (objective changes of 1e-9 for step changes of 4e-4), so the
# optimal objective is compared tightly and the steps loosely.
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 400000}
TOLERANCE = {"osqp": 2e-3, "osqp-persistent": 2e-3, "piqp-persistent": 1e-3}


def assert_feasible(qp, d, tol=1e-6):
    np.testing.assert_allclose(qp.A @ d, qp.b, atol=tol)
    assert np.all(d >= qp.lb - tol) and np.all(d <= qp.ub + tol)
    if qp.G is not None:
        assert np.all(qp.G @ d <= qp.h + tol)


def mpc_qps(count=4):
    """QPs of the soft-altitude MPC problem at a few perturbed hover guesses.

    With the plain penalty (w1 = 300): at the default w1 = 1e4 OSQP's ADMM
    steps are several times less accurate (0.05 from PIQP's, against 0.008)
    and two OSQP workspaces no longer agree to the tolerance here."""
    cfg = replace(MPCConfig.plain(), horizon=20)
    problem = TrajectoryProblem(QuadrotorParams(), cfg.horizon, cfg.weights, cfg.altitude)
    rng = np.random.default_rng(5)
    out = []
    for k in range(count):
        problem.set_reference(loop_reference(10 * k, cfg.horizon + 1))
        x0 = rng.normal(scale=0.2, size=6)
        x0[2] = abs(x0[2])
        problem.set_initial_state(x0)
        z = problem.initial_guess("hover") + rng.normal(scale=0.05, size=problem.n_z)
        qp = problem.qp(z)
        out.append((problem, z, qp))
    return out


@pytest.mark.parametrize("solver", ["osqp-persistent", "piqp-persistent"])
def test_persistent_backend_matches_qpsolvers(solver):
    reference = QpsolversBackend("osqp", TIGHT)
    persistent = make_backend(solver)
    for _problem, _z, qp in mpc_qps():
        a = reference.solve(qp)
        b = persistent.solve(qp)  # the same workspace across QPs: values updated only
        assert a.found and b.found
        np.testing.assert_allclose(b.step, a.step, atol=TOLERANCE[solver])
        assert_feasible(qp, b.step)
        assert objective(qp, b.step) == pytest.approx(objective(qp, a.step), rel=1e-6, abs=1e-6)
        np.testing.assert_allclose(b.multipliers.eq, a.multipliers.eq, rtol=1e-2, atol=1e-2)


def test_plan_qp_same_step_on_every_backend():
    problem = build_plan_problem(PlanConfig(horizon=30))
    qp = problem.qp(problem.initial_guess("hover"))
    reference = QpsolversBackend("osqp", TIGHT).solve(qp).step
    for name in ("osqp", "osqp-persistent", "piqp-persistent"):
        step = make_backend(name).solve(qp).step
        np.testing.assert_allclose(step, reference, atol=TOLERANCE[name])
        assert_feasible(qp, step)
        assert objective(qp, step) == pytest.approx(objective(qp, reference), rel=1e-6)


def test_unknown_solver_is_refused():
    with pytest.raises(InvalidParameterError, match="solver"):
        make_backend("simplex-by-hand")
    assert "piqp-persistent" in solver_choices() and "osqp" in solver_choices()


@pytest.mark.parametrize("solver", ["active-set", "osqp-persistent", "piqp-persistent"])
def test_a_workspace_follows_new_curvature_values(solver):
    """theta-curvature QPs change P's values (same pattern): a workspace set up on the
    Gauss-Newton QP must solve the curved one as a fresh solver does."""
    reference = QpsolversBackend("osqp", TIGHT)
    persistent = make_backend(solver)
    rng = np.random.default_rng(8)
    for problem, z, qp in mpc_qps(2):
        assert persistent.solve(qp).found  # set up (or updated) with P
        lam = rng.normal(scale=30.0, size=problem.n_eq)
        curved = problem.qp(z, Multipliers(lam, np.zeros(problem.n_ineq), np.zeros(problem.n_z)))
        assert np.any(curved.hessian_diag != qp.hessian_diag)
        a, b = reference.solve(curved), persistent.solve(curved)
        assert a.found and b.found
        np.testing.assert_allclose(b.step, a.step, atol=TOLERANCE.get(solver, 1e-3))
        assert objective(curved, b.step) == pytest.approx(
            objective(curved, a.step), rel=1e-6, abs=1e-6
        )
        # and back: the Gauss-Newton QP again gives the Gauss-Newton answer
        np.testing.assert_allclose(
            persistent.solve(qp).step, reference.solve(qp).step, atol=TOLERANCE.get(solver, 1e-3)
        )


@pytest.fixture(scope="module")
def active_set_flight():
    return fly("active-set")


def fly(solver: str, ticks: int = 40):
    """A short closed loop on our Euler plant with the default MPC, only ``solver`` changed."""
    controller = MPCController(QuadrotorParams(), replace(MPCConfig(), solver=solver))
    controller.reset()
    return run_closed_loop(controller, np.zeros(6), ticks, disturbance_schedule(ticks, 5))


@pytest.mark.parametrize("solver", ["osqp-persistent", "osqp"])
def test_osqp_flies_the_active_sets_trajectory(solver, active_set_flight):
    """Both OSQP paths converge every tick, a push included, along the active set's
    trajectory: their polished steps are the QPs' KKT points to the polish's test
    (POLISH_FEASIBILITY, 1e-7), so the SQP takes the same iterates."""
    run = fly(solver)
    assert run.converged.all() and run.fallbacks == 0
    np.testing.assert_allclose(run.u, active_set_flight.u, atol=1e-6)
    np.testing.assert_allclose(run.x, active_set_flight.x, atol=1e-6)


def test_a_solver_over_the_budget_is_warned_about_with_its_measured_tick():
    slow = max(MEASURED_TICKS, key=lambda s: MEASURED_TICKS[s].p99_ms)
    p99 = MEASURED_TICKS[slow].p99_ms
    warning = budget_warning(slow, 0.5e-3 * p99)
    assert warning is not None and f"{p99:g} ms p99" in warning and repr(slow) in warning
    assert budget_warning(slow, 2e-3 * p99) is None
    assert budget_warning("auto", 0.040) is None  # the default keeps the node's period
    assert budget_warning("a-solver-never-measured", 1e-6) is None
