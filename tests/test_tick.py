import math

import numpy as np

from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.tick import MPCTicker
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
