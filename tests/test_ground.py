"""The ground model of the simulator's pure core (quad2d_sim.ground), one behaviour per test.

Every expected number is worked out here from the contact model's rules
(docs/ground.md), not read back from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from quad2d_mpc.closed_loop import run_closed_loop
from quad2d_mpc.mpc import MPCController
from quad2d_sim.errors import InvalidParameterError
from quad2d_sim.ground import CrashedError, GroundConfig, crossing_speed, wrap_angle
from quad2d_sim.model import OMEGA, PX, PY, THETA, VX, VY, QuadrotorParams, euler_step
from quad2d_sim.simulation import SimulatorCore, disturbance_schedule

P = QuadrotorParams()
G = P.gravity * P.dt  # vy lost to gravity in one step with no thrust, m/s
HOVER = np.full(2, P.hover_thrust)
ON = GroundConfig(enabled=True)


def state(px=0.0, vx=0.0, py=0.0, vy=0.0, theta=0.0, omega=0.0) -> np.ndarray:
    return np.array([px, vx, py, vy, theta, omega], dtype=float)


def core(x0, **ground) -> SimulatorCore:
    return SimulatorCore(P, x0, ground=GroundConfig(enabled=True, **ground))


def test_ground_off_is_the_plain_euler_step_bit_for_bit():
    """Default and explicitly-off cores fall through the ground exactly as Euler does."""
    rng = np.random.default_rng(7)
    x = state(py=0.3, vy=-1.0, theta=0.4)
    default = SimulatorCore(P, x)
    off = SimulatorCore(P, x, ground=GroundConfig(enabled=False, crash_speed=0.01))
    expected = x.copy()
    for k in range(60):
        u = rng.uniform(-1.0, 4.0, 2)  # below hover on average: it sinks through py = 0
        expected = euler_step(expected, np.clip(u, 0.0, 10.0), P)
        default.step(u)
        off.step(u)
        if k in (5, 20):
            push = rng.uniform(-1, 1, 3)
            expected[[VX, VY, OMEGA]] += push
            default.apply_disturbance(push)
            off.apply_disturbance(push)
        np.testing.assert_array_equal(default.state, expected)
        np.testing.assert_array_equal(off.state, expected)
    assert expected[PY] < -1.0  # it did go below the ground
    for c in (default, off):
        assert c.counters.touchdowns == c.counters.crashes == 0
        assert not c.ground_state.touching and not c.ground_state.crashed


def test_free_fall_never_goes_below_the_ground_and_comes_to_rest():
    c = core(state(py=1.0), crash_speed=10.0)
    for _ in range(60):
        c.step([0.0, 0.0])
        assert c.state[PY] >= 0.0
    np.testing.assert_array_equal(c.state[[PY, VY]], [0.0, 0.0])
    assert c.ground_state.touching
    assert c.counters.touchdowns == 1  # resting afterwards is one stay, not new touchdowns
    # Free fall from 1 m reaches the ground at about sqrt(2 g h) (Euler is a bit slower).
    assert c.ground_state.last_touchdown_speed == pytest.approx(math.sqrt(2 * P.gravity), rel=0.1)


def test_a_raised_ground_holds_the_same_way():
    c = core(state(py=2.5), ground_height=2.0, crash_speed=10.0)
    for _ in range(40):
        c.step([0.0, 0.0])
        assert c.state[PY] >= 2.0
    assert c.state[PY] == 2.0 and c.state[VY] == 0.0


def test_contact_is_inelastic_in_y_with_friction_on_vx_and_omega():
    """py 0.01, vy -1 under hover thrust: the step ends 0.03 m down, moving at -1 m/s."""
    x0 = state(px=0.5, vx=0.8, py=0.01, vy=-1.0, omega=0.6)
    c = core(x0, friction=0.5)
    c.step(HOVER)
    normal = 1.0  # the ground took the whole downward 1 m/s
    slide = 0.5 * normal
    spin = slide * P.mass * P.arm_length / P.inertia
    assert c.state[PY] == 0.0 and c.state[VY] == 0.0  # no bounce
    assert c.state[VX] == pytest.approx(0.8 - slide, abs=1e-12)
    assert c.state[OMEGA] == pytest.approx(0.6 - spin, abs=1e-12)
    # px and theta follow the Euler step (they move with the velocities before it)
    euler = euler_step(x0, HOVER, P)
    assert c.state[PX] == euler[PX] and c.state[THETA] == euler[THETA]


def test_friction_stops_a_slide_but_never_reverses_it():
    c = core(state(vx=1.0, omega=-0.2), friction=0.5)
    vx = []
    for _ in range(8):
        c.step([0.0, 0.0])  # resting: each step the ground takes g dt of vy
        vx.append(c.state[VX])
    slide = 0.5 * G
    np.testing.assert_allclose(vx[:5], 1.0 - slide * np.arange(1, 6), atol=1e-12)
    assert vx[5:] == [0.0, 0.0, 0.0]  # stopped after 6 steps, not pushed back
    assert c.state[OMEGA] == 0.0  # stopped too (0.147 rad/s of spin taken per step)
    assert c.state[PY] == 0.0 and c.state[VY] == 0.0
    frictionless = core(state(vx=1.0), friction=0.0)
    for _ in range(8):
        frictionless.step([0.0, 0.0])
    assert frictionless.state[VX] == 1.0


def test_resting_until_the_thrust_lifts_it():
    c = core(state())
    for _ in range(5):
        c.step(HOVER * 0.9)  # cannot lift it
        assert c.state[PY] == 0.0 and c.state[VY] == 0.0 and c.ground_state.touching
    c.step(HOVER * 1.5)
    assert c.state[PY] == 0.0 and c.state[VY] > 0.0  # lifting off: no contact impulse
    assert not c.ground_state.touching
    c.step(HOVER * 1.5)
    assert c.state[PY] > 0.0
    assert c.counters.touchdowns == 0  # it started on the ground: that is no touchdown


def test_touchdown_speed_is_the_velocity_where_the_step_crosses_the_ground():
    before = state(py=0.02, vy=-1.0)
    after = state(py=-0.02, vy=-1.4)  # crosses half way along the step
    assert crossing_speed(before, after, 0.0) == pytest.approx(1.2, abs=1e-12)
    assert crossing_speed(state(py=0.0, vy=0.0), state(py=0.0, vy=-0.4), 0.0) == 0.0
    assert crossing_speed(state(py=0.04, vy=-1.0), state(py=0.0, vy=-1.4), 0.0) == pytest.approx(
        1.4, abs=1e-12
    )


def test_a_soft_touchdown_is_not_a_crash():
    c = core(state(py=0.01, vy=-0.5), crash_speed=2.0)
    c.step(HOVER)  # under hover vy stays -0.5 through the step
    assert c.counters.touchdowns == 1 and c.counters.crashes == 0
    assert c.ground_state.last_touchdown_speed == pytest.approx(0.5, abs=1e-12)
    assert not c.ground_state.crashed and not c.stopped
    c.step(HOVER)  # still allowed to step


def test_a_fast_touchdown_is_a_crash_and_stop_refuses_every_later_step_and_push():
    c = core(state(py=0.05, vy=-3.0), crash_speed=2.0, after_crash="stop")
    c.step(HOVER)
    g = c.ground_state
    assert c.counters.touchdowns == 1 and c.counters.crashes == 1
    assert g.crashed and g.crash_step == 1 and "touchdown at 3.000 m/s" in g.crash_reason
    assert c.state[PY] == 0.0  # on the ground, not in it
    assert c.stopped
    frozen = c.state.copy()
    with pytest.raises(CrashedError, match="after_crash is 'stop'"):
        c.step(HOVER)
    with pytest.raises(CrashedError):
        c.apply_disturbance([0.0, 1.0, 0.0])
    np.testing.assert_array_equal(c.state, frozen)
    assert c.step_index == 1 and c.counters.steps == 1
    assert c.counters.rejected_disturbances == 1  # so a bag's pushes still add up
    assert c.counters.rejected_commands == 0  # the command was not at fault


@pytest.mark.parametrize("theta", [2.0, -2.0, 2.0 + 4 * math.pi])
def test_touching_the_ground_tilted_past_crash_tilt_is_a_crash(theta):
    c = core(state(py=0.01, vy=-0.3, theta=theta), crash_tilt=math.pi / 2)
    c.step([0.0, 0.0])
    assert c.counters.touchdowns == 1 and c.counters.crashes == 1
    assert "tilted 2.000 rad" in c.ground_state.crash_reason


def test_the_tilt_is_wrapped_so_a_whole_flip_is_level():
    c = core(state(py=0.01, vy=-0.3, theta=2 * math.pi + 0.1))
    c.step([0.0, 0.0])
    assert c.counters.touchdowns == 1 and c.counters.crashes == 0
    assert wrap_angle(-math.pi) == math.pi and wrap_angle(3 * math.pi) == pytest.approx(math.pi)


def test_continue_steps_on_and_counts_a_crash_once_per_stay_on_the_ground():
    c = core(state(py=0.05, vy=-3.0), crash_speed=2.0, crash_tilt=1.0, after_crash="continue")
    c.step(HOVER)
    assert c.counters.crashes == 1 and c.ground_state.crashed and not c.stopped
    c.state[THETA] = 1.5  # tilting over while still on the ground: the same stay
    c.step([0.0, 0.0])
    assert c.counters.crashes == 1
    c.state[THETA] = 0.0
    for _ in range(3):
        c.step(HOVER * 2.0)  # lift off
    assert c.state[PY] > 0.0 and not c.ground_state.touching
    c.state[VY] = -2.5
    for _ in range(10):
        c.step([0.0, 0.0])
    assert c.counters.touchdowns == 2 and c.counters.crashes == 2
    assert c.ground_state.crash_step == 1  # the first crash is kept
    assert c.ground_state.max_touchdown_speed >= 2.5


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("crash_speed", 0.0),
        ("crash_speed", math.nan),
        ("crash_tilt", 4.0),
        ("crash_tilt", 0.0),
        ("friction", -0.1),
        ("ground_height", math.inf),
        ("after_crash", "explode"),
        ("enabled", 1),
    ],
)
def test_invalid_ground_settings_are_refused_by_name(field, value):
    with pytest.raises(InvalidParameterError) as err:
        GroundConfig(**{field: value})
    assert err.value.field == field


def test_an_initial_state_below_the_ground_is_refused():
    with pytest.raises(InvalidParameterError) as err:
        SimulatorCore(P, state(py=-0.1), ground=ON)
    assert err.value.field == "initial_state"
    SimulatorCore(P, state(py=-0.1))  # fine without the ground


def test_closed_loop_with_the_ground_equals_the_core_stepped_by_hand():
    """run_closed_loop hands the same GroundConfig to the core: same states, counters, stop."""
    ground = GroundConfig(enabled=True, crash_speed=0.3, after_crash="stop")
    pushes = disturbance_schedule(60, seed=0, amplitude=1.0)
    run = run_closed_loop(MPCController(P), np.zeros(6), 60, pushes, ground=ground)
    controller, sim = MPCController(P), SimulatorCore(P, np.zeros(6), ground=ground)
    xs = [sim.state.copy()]
    for k in range(60):
        sim.step(controller.step(sim.state, k).command)
        if k in pushes:
            try:
                sim.apply_disturbance(pushes[k])
            except CrashedError:
                pass
        xs.append(sim.state.copy())
        if sim.stopped:
            break
    np.testing.assert_array_equal(run.x, np.array(xs))
    assert run.counters == sim.counters and run.ground_state == sim.ground_state
    assert run.x[:, PY].min() >= 0.0
    assert run.steps == len(xs) - 1 and run.x_ref.shape == run.x.shape
