"""The solve ahead (MPCController.prepare, MPCTicker.prepare_next)."""

from dataclasses import replace

import numpy as np

from quad2d_mpc import tick as tick_module
from quad2d_mpc.closed_loop import run_closed_loop, tracking_rmse
from quad2d_mpc.mpc import PREPARED_STATE_TOLERANCE, MPCConfig, MPCController
from quad2d_mpc.qp import OsqpBackend, QPBackend
from quad2d_mpc.tick import MPCTicker
from quad2d_sim.model import QuadrotorParams
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule

STEPS = 60


class CountingBackend(QPBackend):
    """Passes QPs on and counts them."""

    def __init__(self, backend):
        self.backend, self.solves = backend, 0
        self.solver = backend.solver

    def reset(self):
        self.backend.reset()

    def solve(self, *args, **kwargs):
        self.solves += 1
        return self.backend.solve(*args, **kwargs)


def prepared_loop(controller, steps, pushes):
    """The realtime order: answer the state, step the simulator, solve the next tick ahead."""
    params = controller.params
    sim = SimulatorCore(params, np.zeros(6))
    xs, outputs, qps_in_step = [sim.state.copy()], [], []
    for k in range(steps):
        before = controller.backend.solves
        out = controller.step(sim.state, k)
        qps_in_step.append(controller.backend.solves - before)
        outputs.append(out)
        sim.step(out.command)
        if k in pushes:
            sim.apply_disturbance(pushes[k])
        xs.append(sim.state.copy())
        controller.prepare()
    return np.array(xs), outputs, qps_in_step


def test_a_state_the_model_predicted_is_answered_with_the_solve_ahead():
    params = QuadrotorParams()
    pushes = disturbance_schedule(STEPS, 3)
    controller = MPCController(params)
    controller.backend = CountingBackend(controller.backend)
    controller.prime_solvers()  # the step-0 solve again, with this backend
    xs, outputs, qps_in_step = prepared_loop(controller, STEPS, pushes)
    pushed = {k + 1 for k in pushes}
    for k, (out, qps) in enumerate(zip(outputs, qps_in_step)):
        if k == 0:  # at rest at the reference's start: the constructor's step-0 solve
            assert out.prepared and qps == 0 and out.prepare_iterations > 0
        elif k in pushed:  # a push moved the state off the prediction: an SQP of its own
            assert not out.prepared and qps > 0
            assert out.prepare_iterations > 0 and out.result.converged
        else:  # answered with the solve ahead: no QP in the tick itself
            assert out.prepared and qps == 0, k
            assert out.result.converged and out.prepare_time > 0.0
    # the same closed loop as answering every state from scratch, to the SQP's tolerance
    plain = run_closed_loop(MPCController(params), np.zeros(6), STEPS, pushes)
    assert np.abs(xs - plain.x).max() < 1e-3
    reference = controller.reference(0, STEPS + 1)
    assert abs(tracking_rmse(xs, reference) - tracking_rmse(plain.x, reference)) < 1e-4


def test_a_state_off_the_prediction_starts_from_the_solve_ahead():
    params = QuadrotorParams()
    controller, unprepared = MPCController(params), MPCController(params)
    sim = SimulatorCore(params, np.zeros(6))
    for k in range(5):
        out = controller.step(sim.state, k)
        unprepared.step(sim.state, k)
        sim.step(out.command)
    assert controller.prepare()
    prepared = controller._prepared
    off = sim.state.copy()
    off[3] += 10.0 * PREPARED_STATE_TOLERANCE  # beyond the tolerance, still a tiny change
    out = controller.step(off, 5)
    assert not out.prepared and out.prepare_iterations == prepared.result.iterations
    # from the solve ahead the SQP's first QP finds (almost) no step: converged at once;
    # from the shifted plan, as without the solve ahead, it takes iterations
    assert out.result.converged and out.result.iterations == 0
    from_shifted_plan = unprepared.step(off, 5)
    assert from_shifted_plan.result.converged and from_shifted_plan.result.iterations >= 1
    assert np.abs(out.command - from_shifted_plan.command).max() < 1e-3
    controller.reset()
    assert not controller.prepare()  # nothing to predict from after a reset


def test_the_ticker_solves_ahead_in_realtime_only(monkeypatch):
    # the budget is wall-clock: a generous end keeps this test off the machine's speed
    monkeypatch.setattr(tick_module, "PREPARE_END_FRACTION", 100.0)
    lockstep = MPCTicker(MPCController(QuadrotorParams()), lockstep=True)
    lockstep.on_state(0, np.zeros(6))
    assert not lockstep.prepare_next()
    realtime = MPCTicker(MPCController(QuadrotorParams()), lockstep=False, tick_budget=0.014)
    realtime.on_state(0, np.zeros(6))
    assert realtime.prepare_next()
    dt_ns = int(realtime.controller.params.dt * 1e9)
    sim = SimulatorCore(realtime.controller.params, np.zeros(6))
    sim.step(realtime.controller._last_command)
    tick = realtime.on_state(dt_ns, sim.state)
    # step 0 (at rest at the start) and step 1 were answered ahead
    assert tick.output.prepared and realtime.counters.prepared_answers == 2


def test_no_solve_ahead_in_rti_mode_or_after_a_fallback():
    rti = MPCController(QuadrotorParams(), MPCConfig(mode="rti"))
    rti.step(np.zeros(6), 0)
    assert not rti.prepare()
    controller = MPCController(QuadrotorParams())
    controller.step(np.zeros(6), 0)
    assert controller.prepare()
    controller.backend = OsqpBackend({"max_iter": 1, "polishing": False})  # cannot solve
    out = controller.step(np.array([0.0, 0.5, 0.0, 0.5, 0.0, 0.5]), 1)  # off the prediction
    assert out.fallback
    assert not controller.prepare() and controller._prepared is None


def test_the_step_0_solve_answers_a_first_state_at_rest_at_the_start_only():
    params = QuadrotorParams()
    at_rest = MPCController(params).step(np.zeros(6), 0)
    assert at_rest.prepared and at_rest.result.converged
    cold = MPCController(params)
    cold.reset()
    from_scratch = cold.step(np.zeros(6), 0)
    assert not from_scratch.prepared
    assert np.abs(at_rest.command - from_scratch.command).max() < 1e-9
    elsewhere = np.array([0.5, 0.0, 1.0, 0.0, 0.2, 0.0])
    other = MPCController(params).step(elsewhere, 0)
    cold.reset()
    assert not other.prepared and other.prepare_time == 0.0  # starts cold, as without it
    assert np.abs(other.command - cold.step(elsewhere, 0).command).max() < 1e-9
    replaced = MPCController(params)
    replaced.backend = replaced.backend  # another backend's solve is not this one's answer
    assert not replaced.step(np.zeros(6), 0).prepared


def test_a_solve_ahead_cut_short_goes_on_when_its_state_comes():
    """Seed 3 tick 35 takes 13 SQP iterations: a solve ahead stopped after 6 is resumed
    (filter, δ, last step) by the tick whose state it predicted, and the two together
    are that run; restarted from its iterate the SQP took about 30 more."""
    params = QuadrotorParams()
    pushes = disturbance_schedule(36, 3)

    def run_to_35(prepare_35):
        controller = MPCController(params)
        sim = SimulatorCore(params, np.zeros(6))
        for k in range(36):
            out = controller.step(sim.state, k)
            sim.step(out.command)
            if k in pushes:
                sim.apply_disturbance(pushes[k])
            prepare_35(controller) if k == 34 else controller.prepare()
        return out

    whole = run_to_35(lambda c: c.prepare())
    assert whole.prepared and whole.result.converged
    cut = run_to_35(lambda c: c.prepare(replace(c.config.sqp, max_iterations=6)))
    assert not cut.prepared and cut.prepare_iterations == 6 and cut.result.converged
    assert cut.prepare_iterations + cut.result.iterations == whole.result.iterations
    assert np.abs(cut.command - whole.command).max() < 1e-9
