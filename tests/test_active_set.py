"""The active-set backend returns the QP's KKT point, the one PIQP finds."""

from dataclasses import replace

import numpy as np
import pytest

from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.ocp import TrajectoryProblem
from quad2d_mpc.ocp_config import PLAIN_ALTITUDE, AltitudeConstraint, CostWeights
from quad2d_mpc.planner import PlanConfig, build_plan_problem, plan_backend
from quad2d_mpc.qp import PiqpBackend, QPBackend, make_backend
from quad2d_mpc.qp.active_set import ABOVE, AT, AT_LOWER, BELOW, FREE, ActiveSetBackend
from quad2d_mpc.reference import loop_reference
from quad2d_sim.model import QuadrotorParams
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule
from tests.qp_checks import assert_objective_not_above, kkt_residuals


def assert_kkt(qp, res, tol=1e-8):
    for name, value in kkt_residuals(qp, res.step, res.multipliers).items():
        assert value < tol * (1.0 + np.abs(qp.g).max()), (name, value)


def closed_loop_qps(steps=60, amplitude=2.0, seed=3):
    """QPs met by the MPC along a pushed closed loop: at each converged point and its shift."""
    params = QuadrotorParams()
    controller = MPCController(params, MPCConfig(solver="piqp-persistent"))
    pushes = disturbance_schedule(steps, seed, amplitude)
    sim = SimulatorCore(params, np.zeros(6))
    qps = []
    for k in range(steps):
        out = controller.step(sim.state, k)
        for z in (out.result.z, controller.problem.shift(out.result.z)):
            qp = controller.problem.qp(z)
            # the problem overwrites its Jacobian matrix in place on the next call
            qps.append(replace(qp, A=qp.A.copy()))
        sim.step(out.command)
        if k in pushes:
            sim.apply_disturbance(pushes[k])
    return qps


def ground_qp(
    altitude: AltitudeConstraint = PLAIN_ALTITUDE, py0: float = 0.5, vy0: float = -2.0, problem=None
):
    """A soft-altitude QP whose py must go below 0: falling fast just above the ground.

    With the plain penalty (w1 = 300) by default: from this cold start the
    patient active set settles on it in 14 corrections, with the MPC's default
    w1 = 1e4 in 21 (a floor segment grows by a pin or two per correction), so
    the default backend (10) hands either to PIQP; solved to KKT (tests below).
    ``py0``/``vy0``: the start's height and vertical speed; ``problem``: one to
    reuse (a backend keeps its active set only within one problem)."""
    cfg = MPCConfig()
    if problem is None:
        problem = TrajectoryProblem(QuadrotorParams(), cfg.horizon, cfg.weights, altitude)
    problem.set_reference(loop_reference(0, cfg.horizon + 1))
    x0 = np.array([0.0, py0, 0.01, vy0, 0.3, 1.0])
    problem.set_initial_state(x0)
    return problem.qp(problem.initial_guess("hover"))


@pytest.fixture(scope="module")
def qps():
    return closed_loop_qps() + [ground_qp()]


def test_every_mpc_qp_is_solved_to_kkt_and_matches_piqp(qps):
    active_set, piqp = ActiveSetBackend(), PiqpBackend()
    seen_states = set()
    own = 0
    for qp in qps:
        a = active_set.solve(qp)
        b = piqp.solve(qp)
        assert a.found and b.found
        assert_kkt(qp, a)
        # PIQP stops at its own tolerance; the QPs are strictly convex, so one solution
        np.testing.assert_allclose(a.step, b.step, atol=2e-3)
        # PIQP's answer is feasible only to its tolerance, so its objective may be lower
        # by what it violates (weighted by the multipliers), not at 1e-9 relative
        assert_objective_not_above(qp, a, b.step)
        if not a.extras["fallback"]:
            own += 1
            seen_states.update(np.unique(active_set._altitude_state).tolist())
    # the banded active-set path (not its fallback) solved most of them, in every altitude state
    assert own >= 0.8 * len(qps)
    assert {ABOVE, AT, BELOW} <= seen_states


def test_ground_qp_needs_the_penalized_state():
    backend = ActiveSetBackend(max_iterations=25, floor_changes_to_fallback=None)
    qp = ground_qp()
    res = backend.solve(qp)
    assert res.found and not res.extras["fallback"]
    assert_kkt(qp, res)
    assert np.any(backend._altitude_state == BELOW)
    # py below the floor is paid for by a positive slack: s = py_min - py exactly
    problem = qp.layout
    py = problem.state_index[problem.altitude_steps, 2]
    s = problem.slack_index
    below = backend._altitude_state == BELOW
    np.testing.assert_allclose((res.step[py] + res.step[s] + qp.h)[below], 0.0, atol=1e-10)


def test_a_floor_crossed_over_a_run_of_steps_is_pinned_at_its_deepest_step_first():
    # From a cold start (every pair above the floor) the step crosses the floor over
    # a run of steps; the first correction pins only the deepest of them.
    qp = ground_qp()
    cold = ActiveSetBackend(floor_changes_to_fallback=None)
    cold._setup(qp)
    cold._bound_state = np.zeros(cold._bounded.size, dtype=np.int64)
    cold._altitude_state = np.zeros(cold._slack.size, dtype=np.int64)
    cold._visited, cold._single_change = set(), False
    step, _, changed = cold._solve_active_set(qp, cold._prepare(qp))
    problem = qp.layout
    py = step[problem.state_index[problem.altitude_steps, 2]]
    floor = -qp.h - qp.lb[problem.slack_index]  # d_py + d_s >= -h with d_s at its bound
    crossed = np.flatnonzero(floor - py > 1e-12)
    assert changed and crossed.size >= 3
    assert np.array_equal(np.diff(crossed), np.ones(crossed.size - 1))  # one run
    pinned = np.flatnonzero(cold._altitude_state == AT)
    assert pinned.tolist() == [crossed[np.argmin(py[crossed])]]


def test_a_floor_segment_in_flux_goes_to_the_fallback_at_once():
    backend = ActiveSetBackend()
    ground = ground_qp()
    backend.solve(ground)
    assert np.count_nonzero(backend._altitude_state == BELOW) >= 3
    # The same pairs, 2 m higher and climbing: the first correction lifts the whole
    # segment off the floor at once (a floor in flux), and PIQP takes the QP.
    qp = ground_qp(py0=2.5, vy0=1.0, problem=ground.layout)
    fallbacks = backend.fallbacks
    res = backend.solve(qp)
    assert res.found and res.extras["fallback"]
    assert "altitude pairs moved in the first correction" in backend.fallback_reason
    assert backend.fallbacks == fallbacks + 1
    # the fallback's answer, at PIQP's accuracy
    assert_kkt(qp, res, tol=1e-6)
    patient = ActiveSetBackend(max_iterations=25, floor_changes_to_fallback=None).solve(qp)
    np.testing.assert_allclose(res.step, patient.step, atol=2e-3)


def test_ground_qp_with_the_default_penalty_is_solved_to_kkt():
    qp = ground_qp(MPCConfig().altitude)
    res = ActiveSetBackend(max_iterations=25).solve(qp)
    assert res.found
    assert_kkt(qp, res)


def test_hard_altitude_plan_qp_matches_piqp():
    problem = build_plan_problem(PlanConfig(horizon=30))
    qp = problem.qp(problem.initial_guess("hover"))
    a = ActiveSetBackend().solve(qp)
    b = PiqpBackend().solve(qp)
    assert_kkt(qp, a)
    assert not a.extras["fallback"]
    # PIQP's answer is only complementary to ~1e-6, which moves its step by ~1e-3 here
    np.testing.assert_allclose(a.step, b.step, atol=2e-3)
    assert_objective_not_above(qp, a, b.step)


def test_warm_start_from_own_multipliers_takes_one_solve(qps):
    backend = ActiveSetBackend()
    qp = qps[10]
    first = backend.solve(qp)
    again = ActiveSetBackend().solve(qp, warm_multipliers=first.multipliers)
    assert again.iterations == 1
    np.testing.assert_allclose(again.step, first.step, atol=1e-10)


def test_zero_hessian_entry_goes_to_the_fallback_with_the_right_answer():
    weights = CostWeights(state=(31.25, 0.0, 31.25, 0.03125, 3.125, 0.03125))
    problem = TrajectoryProblem(QuadrotorParams(), 10, weights)
    problem.set_reference(loop_reference(0, 11))
    qp = problem.qp(problem.initial_guess("hover"))
    backend = ActiveSetBackend()
    res = backend.solve(qp)
    assert res.found and res.extras["fallback"] and backend.fallbacks == 1
    assert "zero Hessian" in backend.fallback_reason
    np.testing.assert_allclose(res.step, PiqpBackend().solve(qp).step, atol=1e-9)


def test_unsettled_active_set_goes_to_the_fallback(qps):
    backend = ActiveSetBackend(max_iterations=1, floor_changes_to_fallback=None)
    qp = ground_qp()  # from a cold start the ground QP needs several corrections
    res = backend.solve(qp)
    assert res.found and res.extras["fallback"]
    assert "not settled" in backend.fallback_reason
    assert_kkt(qp, res, tol=1e-5)  # PIQP's accuracy


def test_make_backend_knows_the_active_set_solver():
    assert make_backend("active-set").solver == "active-set"


def test_infeasible_qp_is_never_reported_solved():
    """py >= 1 m as a hard bound from rest on the ground: no control reaches it by step 2,
    so every QP is infeasible; the active-set answer must not pass for a solution."""
    config = MPCConfig(altitude=AltitudeConstraint(mode="hard", py_min=1.0))
    controller = MPCController(QuadrotorParams(), config)
    assert controller.config.qp_solver == "active-set"
    for k in range(12):
        out = controller.step(np.zeros(6), k)
        assert out.fallback and "INFEASIBLE" in out.reason, (k, out.reason)
    assert controller.backend.fallbacks >= 12


def test_one_backend_across_problems_of_the_same_size():
    """An OFF-altitude and a HARD-altitude plan QP have the same sizes: the set-up must
    still follow the problem (the py bounds of the second are not dropped)."""
    backend = ActiveSetBackend()
    off = build_plan_problem(PlanConfig(horizon=30, altitude=False))
    hard = build_plan_problem(PlanConfig(horizon=30))
    assert off.n_z == hard.n_z
    backend.solve(off.qp(off.initial_guess("hover")))
    z = hard.initial_guess("hover")
    z[hard.state_index[:, 2]] = 0.5  # hovering at 0.5 m
    qp = hard.qp(z)
    res = backend.solve(qp)
    assert res.found
    assert_kkt(qp, res)
    assert np.all(res.step >= qp.lb - 1e-9)


def test_a_kept_qp_keeps_its_own_jacobian():
    problem = build_plan_problem(PlanConfig(horizon=10))
    z1 = problem.initial_guess("hover")
    z2 = z1.copy()
    z2[problem.state_index[:, 4]] = 0.4  # tilted: other Jacobian values
    qp1 = problem.qp(z1)
    a1 = qp1.A.toarray()
    problem.qp(z2)
    np.testing.assert_array_equal(qp1.A.toarray(), a1)
    forced = ActiveSetBackend(max_iterations=1)  # cold: needs corrections, so PIQP solves
    np.testing.assert_allclose(
        forced.solve(qp1).step, ActiveSetBackend().solve(qp1).step, atol=1e-6
    )


def test_zero_quadratic_slack_penalty_needs_no_fallback():
    cfg = MPCConfig()
    altitude = AltitudeConstraint(mode="soft", l1_penalty=300.0, l2_penalty=0.0)
    problem = TrajectoryProblem(QuadrotorParams(), cfg.horizon, cfg.weights, altitude)
    problem.set_reference(loop_reference(0, cfg.horizon + 1))
    problem.set_initial_state(np.array([0.0, 0.5, 0.01, -2.0, 0.3, 1.0]))
    qp = problem.qp(problem.initial_guess("hover"))
    backend = ActiveSetBackend(max_iterations=25, floor_changes_to_fallback=None)
    res = backend.solve(qp)
    assert res.found and not res.extras["fallback"], backend.fallback_reason
    assert_kkt(qp, res)


def test_the_objective_bound_catches_a_point_that_is_not_optimal(qps):
    """The PIQP comparison above can fail: a feasible but worse "exact" answer (moved
    along the equalities' null space, on variables no active constraint holds) breaks it."""
    import scipy.linalg

    qp = qps[0]  # one with free variables beyond what the equalities fix
    exact = ActiveSetBackend().solve(qp)
    piqp = PiqpBackend().solve(qp)
    assert_objective_not_above(qp, exact, piqp.step)
    m = exact.multipliers
    held = m.box != 0.0
    if qp.G is not None:
        held |= np.asarray(abs(qp.G[m.ineq > 0.0]).sum(axis=0)).ravel() > 0.0
    free = np.flatnonzero(~held)
    null = scipy.linalg.null_space(qp.A.toarray()[:, free])
    assert null.shape[1] > 0  # else the move below would be no move (a NaN step)
    direction = np.zeros(qp.A.shape[1])
    direction[free] = null @ np.random.default_rng(0).normal(size=null.shape[1])
    worse = replace(exact, step=exact.step + 0.05 * direction / np.abs(direction).max())
    with pytest.raises(AssertionError):
        assert_objective_not_above(qp, worse, piqp.step)


class RecordingBackend(QPBackend):
    """Passes QPs to a backend and keeps each one with the warm multipliers it came with."""

    def __init__(self, backend):
        self.backend, self.calls = backend, []
        self.solver = backend.solver

    def reset(self):
        self.backend.reset()

    def solve(self, qp, warm_step=None, warm_multipliers=None, time_limit=None):
        self.calls.append((qp, warm_multipliers))
        return self.backend.solve(qp, warm_step, warm_multipliers, time_limit)


def first_exact_qp_of_tick(tick: int, seed: int = 3):
    """The MPC's first QP of ``tick`` on the report's pushes, with its warm multipliers.

    The plain formulation's MPC (the default when these QPs were found; the
    new default's closed loop meets other QPs at these ticks)."""
    params = QuadrotorParams()
    controller = MPCController(params, MPCConfig.plain())
    controller.backend = RecordingBackend(controller.backend)
    pushes = disturbance_schedule(tick, seed)
    sim = SimulatorCore(params, np.zeros(6))
    for k in range(tick):
        sim.step(controller.step(sim.state, k).command)
        if k in pushes:
            sim.apply_disturbance(pushes[k])
    first = len(controller.backend.calls)
    controller.step(sim.state, tick)
    qp, warm = controller.backend.calls[first]
    assert qp.stage_hessians is not None and warm is not None
    return qp, warm


def test_a_wrong_floor_pin_is_released_before_anything_else():
    """Tick 44 of seed 3: the warm active set is right but for one py pinned at the floor
    near the horizon's end.  Releasing it alone settles in a few corrections (acting on
    every signal at once re-pinned and freed 5-16 pairs each time: 22 corrections)."""
    qp, warm = first_exact_qp_of_tick(44)
    backend = ActiveSetBackend(max_iterations=40, floor_changes_to_fallback=None)
    res = backend.solve(qp, warm_multipliers=warm)
    assert res.found and not res.extras["fallback"]
    assert res.iterations <= 4
    assert_kkt(qp, res)


def test_cycling_exact_qp_settles_one_change_at_a_time():
    """The first exact QP of tick 276 of seed 0: the all-at-once corrections come back
    to a set seen before, the one-at-a-time ones settle, at the QP's KKT point.  (Tick
    256 of seed 3 did, until the floor pins took only the deepest step of a run.)"""
    qp, warm = first_exact_qp_of_tick(276, seed=0)
    patient = ActiveSetBackend(max_iterations=40, floor_changes_to_fallback=None)
    res = patient.solve(qp, warm_multipliers=warm)
    assert res.found and not res.extras["fallback"]
    assert patient._single_change  # the path under test was taken
    assert_kkt(qp, res)
    piqp = PiqpBackend().solve(qp)
    np.testing.assert_allclose(res.step, piqp.step, atol=2e-3)
    assert_objective_not_above(qp, res, piqp.step)


def test_one_backend_takes_exact_qps_of_two_problems_with_the_same_horizon():
    """A soft-altitude MPC QP (slacks, thrust bounds) and a hard-altitude plan QP (py
    bounds, no slacks) of the same horizon, both with the exact Hessian's blocks: the
    compiled correction's arrays follow the problem, and each answer is its QP's."""
    params = QuadrotorParams()
    controller = MPCController(params, MPCConfig(horizon=30))
    x = np.zeros(6)
    out = controller.step(x, 0)
    soft = controller.problem.exact_qp(out.result.z, out.result.multipliers)
    hard_problem = build_plan_problem(PlanConfig(horizon=30))
    z = hard_problem.initial_guess("hover")
    hard = hard_problem.exact_qp(z, hard_problem.zero_multipliers())
    assert soft is not None and hard is not None
    assert soft.layout.n_slack > 0 and hard.layout.n_slack == 0
    backend = ActiveSetBackend()
    for qp in (soft, hard, soft):
        res = backend.solve(qp)
        assert res.found
        assert_kkt(qp, res, tol=1e-6 if res.extras["fallback"] else 1e-8)


def test_a_first_correction_that_moves_many_bounds_goes_to_the_fallback_at_once():
    """The plan's first QPs from y = 0 move 66-94 thrust bounds in their first correction:
    handed to PIQP at once, with PIQP's answer, instead of after the corrections the
    backend allows."""
    from quad2d_mpc.sqp import solve_sqp

    config = PlanConfig(solver="active-set")
    problem = build_plan_problem(config)
    recorder = RecordingBackend(plan_backend("active-set"))  # the plan's own QPs
    settings = replace(config.sqp, max_iterations=3)
    solve_sqp(problem, problem.initial_guess("zero"), settings, recorder)
    qp, warm = recorder.calls[1]
    quick, patient = ActiveSetBackend(), ActiveSetBackend(bound_changes_to_fallback=None)
    fast = quick.solve(qp, None, warm)
    slow = patient.solve(qp, None, warm)
    assert quick.fallbacks == 1
    assert quick.fallback_reason.endswith("bounds moved in the first correction")
    assert int(quick.fallback_reason.split()[0]) >= quick.bound_changes_to_fallback
    assert patient.fallback_reason != quick.fallback_reason
    assert fast.found and slow.found
    # both answers are PIQP's or the active set's: the same QP solution to PIQP's tolerance
    np.testing.assert_allclose(fast.step, slow.step, atol=1e-5)


def test_stage_factors_kept_between_corrections_give_the_cold_solve():
    """block_kkt_solve keeps a stage's inverse while its free set and curvature stay;
    a correction on that cache must equal the same correction from a fresh one."""
    from quad2d_mpc.newton import new_stage_cache
    from quad2d_mpc.qp.block_pdas import block_correction

    qp, warm = first_exact_qp_of_tick(44)
    backend = ActiveSetBackend()
    backend._setup(qp)
    backend._states_from_multipliers(warm)
    prep = backend._prepare(qp)
    nb = prep["n_stages"] + 1

    def correction(bstate, astate, cache):
        w = {k: np.array(v, copy=True) for k, v in prep["work"].items() if k != "cache"}
        block_correction(
            prep["blocks"], prep["g_blocks"].reshape(-1, 8), prep["ad"], prep["bd"],
            prep["b_blocks"], prep["lb_blocks"], prep["ub_blocks"], backend._bounded,
            bstate, backend._alt_py, prep["floor"], prep["s_lb"], prep["p_s"], prep["g_s"],
            astate, prep["tol"], w["step"], w["lam"], w["resid"], w["nu_b"], w["mu"],
            w["d_s"], w["nu_s"], w["new_b"], w["new_a"], w["single"], cache,
        )  # fmt: skip
        return w

    warm_cache = new_stage_cache(nb)
    bstate, astate = backend._bound_state.copy(), backend._altitude_state.copy()
    correction(bstate, astate, warm_cache)
    assert warm_cache[-1].all()  # every stage's factors kept
    flipped = bstate.copy()
    flipped[0] = AT_LOWER if flipped[0] == FREE else FREE  # one stage's free set changes
    below = astate.copy()
    assert below[0] == ABOVE
    below[0] = BELOW  # and one free py gets the slack's curvature (its free set stays)
    kept = correction(flipped, below, warm_cache)
    cold = correction(flipped, below, new_stage_cache(nb))
    for name in ("step", "lam", "resid", "nu_b", "mu", "new_b", "new_a"):
        np.testing.assert_array_equal(kept[name], cold[name], err_msg=name)
    assert np.abs(kept["step"] - correction(bstate, astate, new_stage_cache(nb))["step"]).max() > 0
