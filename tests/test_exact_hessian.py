"""The exact Lagrangian Hessian, its convexified QP, and the SQP and QP paths that use it."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg as sla

from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.newton import CONVEXIFY_SHIFT, LOW_CONVEXIFY_SHIFT, riccati_convexify
from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.ocp_config import AltitudeConstraint, AltitudeMode
from quad2d_mpc.planner import PlanConfig, build_plan_problem
from quad2d_mpc.qp import PiqpBackend
from quad2d_mpc.qp.active_set import ActiveSetBackend
from quad2d_mpc.qp_data import Multipliers
from quad2d_mpc.reference import loop_reference
from quad2d_mpc.sqp import Hessian, SQPSettings, SQPStatus, solve_sqp
from quad2d_sim.model import QuadrotorParams, euler_step
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule
from tests.qp_checks import dual_value, objective, stationarity_and_feasibility

STAGE = 8


def horizon_problem(seed=0, horizon=20, altitude=AltitudeMode.OFF):
    rng = np.random.default_rng(seed)
    p = TrajectoryProblem(QuadrotorParams(), horizon, altitude=AltitudeConstraint(mode=altitude))
    p.set_reference(loop_reference(10, horizon + 1, "repeat"))
    p.set_initial_state(0.1 * rng.normal(size=6))
    z = p.initial_guess("hover") + 0.3 * rng.normal(size=p.n_z)
    return p, z, rng


def dense_hessian(p, hs, ht):
    N = p.horizon
    H = np.zeros((p.n_z, p.n_z))
    for k in range(N):
        H[STAGE * k : STAGE * (k + 1), STAGE * k : STAGE * (k + 1)] = hs[k]
    H[STAGE * N : STAGE * N + 6, STAGE * N : STAGE * N + 6] = ht
    H[p.slack_index, p.slack_index] = p.hessian_diag[p.slack_index]
    return H


def regularized_hessian(p, qp):
    """The Hessian the convexified QP stands for: its blocks less the added zero terms."""
    N = p.horizon
    hs_new, ht_new = qp.stage_hessians
    ad, bd = qp.stage_jacobians
    shift = qp.eq_multiplier_shift  # P'_k, with P'_0 (no multiplier change) zeroed
    p0 = p0_of(p, qp)
    H = np.zeros((p.n_z, p.n_z))
    for k in range(N):
        m = np.hstack([ad[k], bd[k]])
        block = hs_new[k] - m.T @ shift[k + 1] @ m
        block[:6, :6] += shift[k] if k > 0 else p0
        H[STAGE * k : STAGE * (k + 1), STAGE * k : STAGE * (k + 1)] = block
    H[STAGE * N : STAGE * N + 6, STAGE * N : STAGE * N + 6] = ht_new + shift[N]
    H[p.slack_index, p.slack_index] = p.hessian_diag[p.slack_index]
    return H


def p0_of(p, qp):
    """P'_0 again (exact_qp zeroes it in the multiplier map): rerun the sweep."""
    hs, ht = p.exact_stage_hessians(qp.point, qp.curvature_multipliers.eq)
    hs += qp.hessian_shift * np.eye(STAGE)
    ht += qp.hessian_shift * np.eye(6)
    N = p.horizon
    weights = np.maximum(p.hessian_diag[p.state_index], 1e-6 * (1 + p.hessian_diag.max()))
    out = [np.empty((N, 2, 2)), np.empty((N, 8, 8)), np.empty((6, 6))]
    p_out, g_out = np.empty((N + 1, 6, 6)), np.empty((N + 1, 8))
    u_lb, u_ub = qp.lb[p.control_index], qp.ub[p.control_index]
    nu = qp.curvature_multipliers.box[p.control_index]
    active = (u_lb > -1e-9) | (u_ub < 1e-9) | (np.abs(nu) > 1e-9 * (1 + np.abs(nu).max()))
    riccati_convexify(
        hs, ht, *qp.stage_jacobians, qp.b.reshape(N + 1, 6), qp.convexify_margin * weights,
        1e-3, active, False, out[0], out[1], out[2], p_out, g_out,
    )  # fmt: skip
    return p_out[0]


def null_space_eigenvalues(qp, H, n_y):
    """Eigenvalues of the reduced Hessian on the dynamics' null space (states and controls)."""
    A = qp.A.toarray()[:, :n_y]
    Z = sla.null_space(A)
    return np.linalg.eigvalsh(Z.T @ H[:n_y, :n_y] @ Z)


def test_exact_is_a_hessian_choice():
    assert "exact" in [h.value for h in Hessian]
    assert SQPSettings(hessian="exact").hessian == "exact"
    assert MPCConfig().sqp.hessian == "exact"


def test_exact_hessian_matches_finite_differences_of_the_lagrangian_gradient():
    p, z, rng = horizon_problem(seed=1)
    lam = Multipliers(30.0 * rng.normal(size=p.n_eq), np.zeros(0), np.zeros(p.n_z))

    def grad(v):  # ∇J + ∇cᵀλ, the stationarity's sign convention
        return p.gradient(v) + p.eq_jacobian(v).T @ lam.eq

    H = dense_hessian(p, *p.exact_stage_hessians(z, lam.eq))
    eps = 1e-6
    fd = np.empty((p.n_z, p.n_z))
    for i in range(p.n_z):
        e = np.zeros(p.n_z)
        e[i] = eps
        fd[:, i] = (grad(z + e) - grad(z - e)) / (2 * eps)
    assert np.abs(fd - H).max() < 1e-6 * (1.0 + np.abs(H).max())
    # and the curvature is really there (not only the cost's diagonal)
    assert np.abs(H - np.diag(p.hessian_diag)).max() > 1.0


def test_convexified_qp_has_the_exact_qps_solution_where_the_reduced_hessian_is_pd():
    p, z, rng = horizon_problem(seed=2)
    lam = Multipliers(3.0 * rng.normal(size=p.n_eq), np.zeros(0), np.zeros(p.n_z))
    z[p.control_index] = np.clip(z[p.control_index], 1.0, 9.0)  # no thrust at a bound
    qp = p.exact_qp(z, lam)
    assert qp is not None and qp.lifted_stages == 0
    H_exact = dense_hessian(p, *p.exact_stage_hessians(z, lam.eq))
    assert null_space_eigenvalues(qp, H_exact, p.n_y).min() > 0.0
    # nothing was changed: the Hessian behind the convexified QP is the exact one
    H_reg = regularized_hessian(p, qp)
    assert np.abs(H_reg - H_exact).max() < 1e-8 * (1.0 + np.abs(H_exact).max())
    # its blocks are positive definite, as the range-space solver needs
    assert np.linalg.eigvalsh(qp.stage_hessians[0]).min() > 0.0
    assert np.linalg.eigvalsh(qp.stage_hessians[1]).min() > 0.0
    # same step and (mapped back) the same multipliers as the exact equality-constrained QP
    A = qp.A.toarray()
    n, ne = p.n_z, A.shape[0]

    def kkt(H, g):
        K = np.block([[H, A.T], [A, np.zeros((ne, ne))]])
        sol = np.linalg.solve(K, np.r_[-g, qp.b])
        return sol[:n], sol[n:]

    d_exact, l_exact = kkt(H_exact, p.gradient(z))
    d_conv, l_conv = kkt(qp.P.toarray(), qp.g)
    assert np.abs(d_conv - d_exact).max() < 1e-8 * (1 + np.abs(d_exact).max())
    mapped = qp.original_multipliers(d_conv, Multipliers(l_conv, np.zeros(0), np.zeros(n)))
    assert np.abs(mapped.eq - l_exact).max() < 1e-7 * (1 + np.abs(l_exact).max())


def test_the_correction_qp_is_the_exact_qp_with_the_trial_points_residual_taken_off():
    p, z, rng = horizon_problem(seed=2)
    lam = Multipliers(3.0 * rng.normal(size=p.n_eq), np.zeros(0), np.zeros(p.n_z))
    z[p.control_index] = np.clip(z[p.control_index], 1.0, 9.0)
    qp = p.exact_qp(z, lam)
    assert qp is not None and qp.lifted_stages == 0
    trial = z + 0.2 * rng.normal(size=p.n_z)
    soc = p.correction_qp(qp, trial)
    b_soc = qp.b - p.constraints(trial)
    assert np.abs(soc.b - b_soc).max() < 1e-12 * (1 + np.abs(b_soc).max())
    A = qp.A.toarray()
    n, ne = p.n_z, A.shape[0]

    def step(H, g):
        K = np.block([[H, A.T], [A, np.zeros((ne, ne))]])
        return np.linalg.solve(K, np.r_[-g, b_soc])[:n]

    # the rewrite's gradient depends on b: the corrected QP's must follow it
    H_exact = dense_hessian(p, *p.exact_stage_hessians(z, lam.eq))
    d_exact = step(H_exact, p.gradient(z))
    assert np.abs(step(soc.P.toarray(), soc.g) - d_exact).max() < 1e-8 * (
        1 + np.abs(d_exact).max()
    )
    assert np.abs(step(qp.P.toarray(), qp.g) - d_exact).max() > 1e-3  # (the old g would not do)
    # a Gauss-Newton QP has no rewrite: only b changes
    gn = p.qp(z)
    soc_gn = p.correction_qp(gn, trial)
    assert np.array_equal(soc_gn.g, gn.g) and np.abs(soc_gn.b - b_soc).max() < 1e-12 * (
        1 + np.abs(b_soc).max()
    )


def test_the_corrected_step_leaves_a_residual_of_higher_order_than_the_steps():
    p, z, rng = horizon_problem(seed=3)
    x, u = p.split(z)
    x[0] = p.x_init
    for k in range(p.horizon):  # a feasible point: c(z) = 0, the QP's b = 0
        x[k + 1] = euler_step(x[k], u[k], p.params)
    z = p.pack(x, u)
    qp = p.qp(z)
    assert np.abs(qp.b).max() < 1e-12
    A = qp.A.toarray()
    n, ne = p.n_z, A.shape[0]
    K = np.block([[np.diag(p.hessian_diag), A.T], [A, np.zeros((ne, ne))]])
    d = np.linalg.solve(K, np.r_[-qp.g, qp.b])[:n]  # tangent to the dynamics
    ratios = []
    for scale in (0.2, 0.1, 0.05):
        trial = z + scale * d
        soc = p.correction_qp(replace(qp, g=-K[:n, :n] @ (scale * d)), trial)
        d_c = np.linalg.solve(K, np.r_[-soc.g, soc.b])[:n]
        left_full = np.abs(p.constraints(trial)).sum()  # O(scale²)
        left_corrected = np.abs(p.constraints(z + d_c)).sum()  # O(scale³)
        ratios.append(left_corrected / left_full)
    assert ratios[0] < 0.5
    assert ratios[1] < 0.6 * ratios[0] and ratios[2] < 0.6 * ratios[1], ratios


def test_regularized_reduced_hessian_is_pd_where_the_exact_one_is_not():
    for seed in range(3, 8):
        p, z, rng = horizon_problem(seed=seed)
        z[p.control_index] = np.clip(z[p.control_index], 1.0, 9.0)
        lam = Multipliers(60.0 * rng.normal(size=p.n_eq), np.zeros(0), np.zeros(p.n_z))
        H_exact = dense_hessian(p, *p.exact_stage_hessians(z, lam.eq))
        if null_space_eigenvalues(p.qp(z), H_exact, p.n_y).min() > 0.0:
            continue
        qp = p.exact_qp(z, lam)
        assert qp is not None and qp.lifted_stages > 0
        H_reg = regularized_hessian(p, qp)
        assert null_space_eigenvalues(qp, H_reg, p.n_y).min() > 0.0
        # changed only on the lifted stages' control blocks
        diff = np.abs(H_reg - H_exact)
        on_controls = np.zeros_like(diff, dtype=bool)
        for k in range(p.horizon):
            on_controls[STAGE * k + 6 : STAGE * k + 8, STAGE * k + 6 : STAGE * k + 8] = True
        assert diff[~on_controls].max() < 1e-7 * (1.0 + np.abs(H_exact).max())
        break
    else:
        pytest.fail("no seed gave an indefinite reduced Hessian")


def test_an_indefinite_reduced_hessian_is_shifted_by_ipopts_sequence():
    """indefinite: shift: the exact Hessian plus δ I on every state and thrust, δ the
    first of 1e-4, 1e-2, 1, ... that needs no lift; after a δ, from δ / 3 up by 8s."""
    for seed in range(3, 8):
        p, z, rng = horizon_problem(seed=seed)
        z[p.control_index] = np.clip(z[p.control_index], 1.0, 9.0)
        lam = Multipliers(60.0 * rng.normal(size=p.n_eq), np.zeros(0), np.zeros(p.n_z))
        if p.exact_qp(z, lam).lifted_stages == 0:
            continue
        qp = p.exact_qp(z, lam, shift_from=0.0)
        assert qp is not None and qp.lifted_stages == 0
        delta = qp.hessian_shift
        steps = np.log(delta / 1e-4) / np.log(100.0)
        assert steps == pytest.approx(round(steps), abs=1e-9) and round(steps) >= 0
        H_exact = dense_hessian(p, *p.exact_stage_hessians(z, lam.eq))
        H_reg = regularized_hessian(p, qp)
        shifted = H_exact + delta * np.eye(p.n_z)  # no slacks here: every variable
        assert np.abs(H_reg - shifted).max() < 1e-7 * (1.0 + np.abs(shifted).max())
        assert null_space_eigenvalues(qp, H_reg, p.n_y).min() > 0.0
        again = p.exact_qp(z, lam, shift_from=delta)
        steps = np.log(again.hessian_shift / (delta / 3.0)) / np.log(8.0)
        assert steps == pytest.approx(round(steps), abs=1e-9) and round(steps) >= 0
        break
    else:
        pytest.fail("no seed gave a reduced Hessian that needs a lift")


def test_a_reduced_hessian_pd_by_less_than_the_margin_keeps_its_newton_step():
    """At a KKT point whose reduced Hessian (free thrusts) is positive definite, but
    not by W = 0.1 diag(Q), the sweep with the low margin lifts nothing and needs no
    δ: the SQP keeps its Newton steps there.  Seed 3 tick 35's solution is one."""
    p, z0, m0 = mpc_tick_problem(ticks=35)
    settings = replace(MPCConfig().sqp, max_iterations=200)
    result = solve_sqp(p, z0, settings, ActiveSetBackend(), m0)
    assert result.converged
    z, lam = result.z, result.multipliers
    with_margin_only = p.exact_qp(z, lam, low_shift=None)
    assert with_margin_only.lifted_stages > 0
    assert with_margin_only.convexify_margin == CONVEXIFY_SHIFT
    assert p.exact_qp(z, lam, shift_from=0.0, low_shift=None).hessian_shift > 0.0
    qp = p.exact_qp(z, lam, shift_from=0.0)
    assert qp.lifted_stages == 0 and qp.hessian_shift == 0.0
    assert qp.convexify_margin == LOW_CONVEXIFY_SHIFT
    # the QP stands for the exact Hessian (plus the active thrusts' pins) and is convex
    H_exact = dense_hessian(p, *p.exact_stage_hessians(z, lam.eq))
    H_reg = regularized_hessian(p, qp)
    free = np.ones(p.n_z, dtype=bool)
    free[p.control_index[qp.pinned]] = False
    diff = np.abs(H_reg - H_exact)[np.ix_(free, free)]
    assert diff.max() < 1e-7 * (1.0 + np.abs(H_exact).max())
    for blocks in qp.stage_hessians[0]:
        assert np.linalg.eigvalsh(blocks).min() > 0.0
    # the MPC and (with the second-order correction) the planner use it
    assert PlanConfig(solver="active-set").sqp.low_margin is True
    assert MPCConfig().sqp.low_margin is True


def mpc_tick_problem(ticks=15, seed=3):
    """The MPC's problem at a pushed tick, its warm start and multipliers."""
    params = QuadrotorParams()
    config = replace(MPCConfig(solver="piqp-persistent"), sqp=replace(MPCConfig().sqp))
    controller = MPCController(params, config)
    sim = SimulatorCore(params, np.zeros(6))
    pushes = disturbance_schedule(ticks, seed)
    for k in range(ticks):
        out = controller.step(sim.state, k)
        sim.step(out.command)
        if k in pushes:
            sim.apply_disturbance(pushes[k])
    p = controller.problem
    p.set_reference(controller.reference(ticks, p.horizon + 1))
    p.set_initial_state(sim.state)
    return p, controller._warm_start(sim.state, ticks), controller._warm_multipliers(ticks)


@pytest.mark.parametrize("backend", [ActiveSetBackend, PiqpBackend])
def test_exact_and_gauss_newton_sqp_end_at_the_same_kkt_point_on_an_mpc_problem(backend):
    p, z0, m0 = mpc_tick_problem()
    # the MPC's stopping rule and tolerance, without its iteration cap
    settings = replace(MPCConfig().sqp, max_iterations=200)
    gn = solve_sqp(p, z0, replace(settings, hessian="gauss-newton"), backend(), m0)
    ex = solve_sqp(p, z0, replace(settings, hessian="exact"), backend(), m0)
    assert gn.converged and ex.converged
    assert ex.iterations < gn.iterations
    assert ex.violation < settings.tolerance and gn.violation < settings.tolerance
    # both KKT points to the stopping rule's accuracy: the same point
    assert np.abs(ex.z - gn.z).max() < 1e-2
    assert abs(ex.cost - gn.cost) < 1e-5 * (1.0 + abs(gn.cost))
    assert "exact" in ex.history_arrays()["hessian"]


def test_exact_and_gauss_newton_sqp_end_at_the_same_kkt_point_on_the_plan():
    # globalization decides which local minimum a run from y = 0 finds, so both start
    # near one: the Gauss-Newton optimum of a coarse run, perturbed
    config = PlanConfig(horizon=40, solver="active-set")
    p = build_plan_problem(config)
    settings = SQPSettings(max_iterations=500)
    start = solve_sqp(p, p.initial_guess("zero"), settings, ActiveSetBackend())
    assert start.converged
    rng = np.random.default_rng(4)
    z0 = start.z + 1e-2 * rng.normal(size=p.n_z)
    gn = solve_sqp(p, z0, replace(settings, hessian="gauss-newton"), ActiveSetBackend())
    ex = solve_sqp(p, z0, replace(settings, hessian="exact"), ActiveSetBackend())
    assert gn.converged and ex.converged
    assert np.abs(ex.z - gn.z).max() < 1e-3
    assert abs(ex.cost - gn.cost) < 1e-6 * (1.0 + abs(gn.cost))
    assert ex.iterations <= gn.iterations


def recorded_exact_qps(ticks=25, seed=3):
    """The convexified QPs the exact-Hessian SQP meets along a pushed closed loop."""
    params = QuadrotorParams()
    controller = MPCController(params, MPCConfig(solver="piqp-persistent"))
    qps = []
    solve = controller.backend.solve

    def record(qp, *args, **kwargs):
        if qp.stage_hessians is not None:
            qps.append(replace(qp, A=qp.A.copy()))
        return solve(qp, *args, **kwargs)

    controller.backend.solve = record
    pushes = disturbance_schedule(ticks, seed, 2.0)
    sim = SimulatorCore(params, np.zeros(6))
    for k in range(ticks):
        out = controller.step(sim.state, k)
        sim.step(out.command)
        if k in pushes:
            sim.apply_disturbance(pushes[k])
    return qps


def test_active_set_on_recorded_exact_qps_matches_piqp_at_the_solvers_accuracy():
    qps = recorded_exact_qps()
    assert len(qps) > 20
    ours, piqp = ActiveSetBackend(max_iterations=50), PiqpBackend()
    solved = 0
    for qp in qps:
        a, b = ours.solve(qp), piqp.solve(qp)
        assert b.found
        if not a.found:  # an ill-conditioned one goes back to the SQP's Gauss-Newton retry
            continue
        solved += 1
        scale = 1.0 + np.abs(qp.g).max()
        stat_a, prim_a = stationarity_and_feasibility(qp, a.step, a.multipliers)
        stat_b, prim_b = stationarity_and_feasibility(qp, b.step, b.multipliers)
        assert stat_a < 1e-8 * scale and prim_a < 1e-8 * (1 + np.abs(qp.b).max())
        assert stat_b < 1e-5 * scale and prim_b < 1e-6
        # both objectives lie above each solver's Lagrangian bound (weak duality) and
        # ours is within PIQP's own duality gap of its objective
        bound_a, bound_b = dual_value(qp, a.multipliers), dual_value(qp, b.multipliers)
        f_a, f_b = objective(qp, a.step), objective(qp, b.step)
        gap_b = f_b - bound_b
        assert f_a >= bound_b - 1e-8 * (1 + abs(bound_b))  # PIQP's dual accuracy
        assert f_b >= bound_a - 1e-6 * (1 + abs(bound_a))
        assert f_a - bound_a < 1e-6 * (1 + abs(bound_a))
        assert f_a <= f_b + max(gap_b, 0.0) + 1e-9 * (1 + abs(f_b))
    assert solved >= 0.9 * len(qps)


def test_rti_with_the_exact_hessian_tracks_like_the_full_sqp():
    params = QuadrotorParams()
    from quad2d_mpc.closed_loop import run_closed_loop, tracking_rmse

    rmse = {}
    for mode in ("sqp", "rti"):
        controller = MPCController(params, MPCConfig(mode=mode))
        run = run_closed_loop(controller, np.zeros(6), 120)
        assert run.fallbacks == 0
        rmse[mode] = tracking_rmse(run.x, run.x_ref)
    assert rmse["rti"] < 1.05 * rmse["sqp"]


def test_a_failing_convexification_falls_back_to_gauss_newton_for_that_iteration(monkeypatch):
    p, z0, m0 = mpc_tick_problem(ticks=5)
    monkeypatch.setattr(TrajectoryProblem, "exact_qp", lambda self, *a, **k: None)
    r = solve_sqp(p, z0, SQPSettings(max_iterations=60, hessian="exact"), ActiveSetBackend(), m0)
    assert r.status is SQPStatus.CONVERGED
    assert set(r.history_arrays()["hessian"]) == {"gauss-newton"}
