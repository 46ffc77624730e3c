import math

import numpy as np

from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.tick import MAX_LATE_STEPS, MPCTicker
from quad2d_sim.model import QuadrotorParams


def ticker():
    return MPCTicker(MPCController(QuadrotorParams(), MPCConfig(horizon=10)), lockstep=True)


def test_theta_hint_follows_the_last_state_across_missed_states():
    t = ticker()
    x = np.zeros(6)
    x[4], x[5] = 1.0, 10.0  # 1 rad, 10 rad/s
    t.on_state(0, x)
    assert t.theta_hint(1) == 1.0 + 10.0 * 0.04
    # three states missed: still the last angle advanced by the rate, not the
    # reference (which at step 4 is 2 pi * 4 / 100 ~ 0.25 rad)
    assert t.theta_hint(4) == 1.0 + 10.0 * 0.04 * 4


def test_theta_hint_uses_the_reference_without_a_recent_state():
    t = ticker()
    assert t.theta_hint(50) == math.pi  # loop reference at step 50
    x = np.zeros(6)
    t.on_state(0, x)
    assert t.theta_hint(200) == 4 * math.pi


def test_duplicate_and_backwards_stamps():
    t = ticker()
    x = np.zeros(6)
    dt_ns = 40_000_000
    assert t.on_state(0, x) is not None
    assert t.on_state(0, x) is None and t.counters.duplicates == 1
    assert t.on_state(dt_ns, x) is not None
    out = t.on_state(0, x)  # the simulator restarted
    assert out.time_jump and t.counters.time_jumps == 1
    assert np.all(np.isfinite(out.output.command))


def test_a_late_state_is_not_answered_and_a_restart_still_is():
    t = ticker()
    x = np.zeros(6)
    dt_ns = 40_000_000
    for k in range(40):
        assert t.on_state(k * dt_ns, x) is not None
    # states 38 and 39 - MAX_LATE_STEPS arrive after 39: late, not answered, no reset
    assert t.is_late(38 * dt_ns) and t.on_state(38 * dt_ns, x) is None
    first_late = (39 - MAX_LATE_STEPS) * dt_ns
    assert t.on_state(first_late, x) is None
    assert t.counters.late_states == 2 and t.counters.time_jumps == 0
    assert t.last_step == 39 and t.counters.ticks == 40
    assert t.controller._last_step == 39 and t.controller._last_z is not None  # warm start kept
    # the next state is answered as usual
    out = t.on_state(40 * dt_ns, x)
    assert out is not None and not out.time_jump and out.step == 40
    # further back than MAX_LATE_STEPS: a restarted simulator, answered cold
    far = (40 - MAX_LATE_STEPS - 1) * dt_ns
    assert not t.is_late(far)
    out = t.on_state(far, x)
    assert out is not None and out.time_jump and t.counters.time_jumps == 1
    # step 0 is always a restart, however close
    for k in range(1, 4):
        t.on_state(k * dt_ns + far, x)
    assert not t.is_late(0)
    out = t.on_state(0, x)
    assert out is not None and out.time_jump and t.counters.time_jumps == 2
    assert t.counters.late_states == 2


def test_a_state_at_step_0_after_later_ones_starts_a_new_run():
    t = ticker()
    dt_ns = 40_000_000
    assert not t.starts_new_run(0)  # nothing answered yet: the first run
    t.on_state(0, np.zeros(6))
    assert not t.starts_new_run(0)  # step 0 again: a duplicate, not a new run
    t.on_state(dt_ns, np.zeros(6))
    assert t.starts_new_run(0) and not t.starts_new_run(dt_ns)
    tick = t.on_state(0, np.zeros(6))
    assert tick.time_jump and tick.step == 0
