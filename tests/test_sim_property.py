"""Property tests of the simulator's pure step path (no ROS).

Whatever is fed to :meth:`SimulatorCore.step` as a thrust command (any
length, NaN, inf, huge, subnormal, not even numbers) and to
:meth:`SimulatorCore.apply_disturbance` as a push, the core either accepts it
and its state stays finite and equals the Euler step with the clamped
command, or refuses it with :class:`InvalidInputError` and changes nothing but
the rejection counter.  No other exception, ever.  With the ground model on,
no step ends below the ground, and a crash that stops the core freezes it.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from quad2d_sim.errors import InvalidInputError
from quad2d_sim.ground import CrashedError, GroundConfig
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
    euler_step,
)
from quad2d_sim.simulation import SimulatorCore, validate_command, validate_disturbance

PARAMS = QuadrotorParams()
PROPERTY = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# numpy warns on overflow inside the Euler step; the core then refuses the step.
pytestmark = [
    pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning"),
]

EXTREMES = [
    0.0,
    -0.0,
    5e-324,
    -5e-324,
    2.2e-308,
    1e-300,
    1e300,
    -1e300,
    1.7976931348623157e308,
    -1.7976931348623157e308,
    np.nan,
    np.inf,
    -np.inf,
    -1.0,
    10.0,
    10.000000000000002,
]
any_float = st.one_of(
    st.floats(width=64, allow_nan=True, allow_infinity=True, allow_subnormal=True),
    st.sampled_from(EXTREMES),
    st.floats(-20.0, 20.0),  # the interesting range around the bounds [0, 10]
)
finite_float = st.one_of(
    st.floats(width=64, allow_nan=False, allow_infinity=False, allow_subnormal=True),
    st.sampled_from([v for v in EXTREMES if np.isfinite(v)]),
)
moderate_float = st.floats(-1e6, 1e6)

# Arrays of any length 0-4, plus the odd shapes and non-arrays a caller might pass.
float_arrays = st.integers(0, 4).flatmap(lambda n: hnp.arrays(np.float64, n, elements=any_float))
odd_commands = st.one_of(
    hnp.arrays(
        np.float64, st.sampled_from([(), (1, 2), (2, 1), (2, 2), (0, 2)]), elements=any_float
    ),
    st.lists(any_float, min_size=0, max_size=4),
    st.sampled_from([None, "ab", "1.0", object(), {"u1": 1.0}, [[1.0], [2.0, 3.0]], [1.0, "x"]]),
)
commands = st.one_of(float_arrays, float_arrays, odd_commands)
states = st.one_of(
    hnp.arrays(np.float64, STATE_DIM, elements=moderate_float),
    hnp.arrays(np.float64, STATE_DIM, elements=finite_float),  # up to 1.8e308: steps may overflow
)
max_pushes = st.one_of(st.floats(0.0, 1e6), st.just(np.inf), st.just(0.0))


def _as_flat(value) -> np.ndarray | None:
    """The input as numpy would see it, or None if it is not convertible."""
    try:
        return np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None


def _assert_unchanged(core: SimulatorCore, before: np.ndarray, step: int, counters) -> None:
    np.testing.assert_array_equal(core.state, before)
    assert core.step_index == step
    assert core.counters.steps == counters.steps
    assert core.counters.clamped_commands == counters.clamped_commands
    assert core.counters.disturbances_applied == counters.disturbances_applied


@PROPERTY
@given(x0=states, u=commands)
@example(  # found by this test: a refused step was still counted as clamped
    x0=np.full(STATE_DIM, 1.7e308), u=np.array([11.0, 11.0])
)
def test_step_keeps_state_finite_or_refuses(x0, u):
    core = SimulatorCore(PARAMS, x0)
    before, counters = core.state.copy(), copy.copy(core.counters)
    flat = _as_flat(u)
    well_formed = flat is not None and flat.shape == (CONTROL_DIM,) and np.all(np.isfinite(flat))
    clipped = np.clip(flat, PARAMS.thrust_min, PARAMS.thrust_max) if well_formed else None
    try:
        out = core.step(u)
    except InvalidInputError:
        _assert_unchanged(core, before, 0, counters)
        assert core.counters.rejected_commands == counters.rejected_commands + 1
        # Refused only for a malformed command, or a finite one whose step overflows.
        if well_formed:
            with np.errstate(all="ignore"):
                assert not np.all(np.isfinite(euler_step(before, clipped, PARAMS)))
        return
    assert well_formed, f"accepted a malformed command {u!r}"
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(core.state))
    np.testing.assert_array_equal(core.state, euler_step(before, clipped, PARAMS))
    np.testing.assert_array_equal(out, core.state)
    assert not np.shares_memory(out, core.state)  # the caller gets a copy
    assert core.step_index == 1 and core.counters.steps == 1
    assert core.counters.rejected_commands == 0
    assert core.counters.clamped_commands == int(np.any(clipped != flat))


@PROPERTY
@given(u=commands)
def test_validate_command_returns_two_finite_values_or_refuses(u):
    flat = _as_flat(u)
    try:
        out = validate_command(u)
    except InvalidInputError:
        assert flat is None or flat.shape != (CONTROL_DIM,) or not np.all(np.isfinite(flat))
        return
    assert out.shape == (CONTROL_DIM,) and out.dtype == np.float64
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out, flat)


@PROPERTY
@given(
    x0=hnp.arrays(np.float64, STATE_DIM, elements=st.floats(-100.0, 100.0)),
    us=st.lists(commands, min_size=1, max_size=25),
)
def test_a_sequence_of_commands_never_corrupts_the_state(x0, us):
    """Good and bad commands interleaved: only the good ones step, state always finite."""
    core = SimulatorCore(PARAMS, x0)
    expected, accepted, refused = core.state.copy(), 0, 0
    for u in us:
        flat = _as_flat(u)
        good = flat is not None and flat.shape == (CONTROL_DIM,) and np.all(np.isfinite(flat))
        try:
            core.step(u)
        except InvalidInputError:
            assert not good, f"refused a well-formed command {u!r} from {expected}"
            refused += 1
        else:
            assert good
            expected = euler_step(expected, np.clip(flat, 0.0, 10.0), PARAMS)
            accepted += 1
        assert np.all(np.isfinite(core.state))
        np.testing.assert_array_equal(core.state, expected)
    assert core.step_index == core.counters.steps == accepted
    assert core.counters.rejected_commands == refused
    assert core.time == pytest.approx(accepted * PARAMS.dt)


@PROPERTY
@given(x0=states, dv=st.one_of(float_arrays, odd_commands), max_push=max_pushes)
@example(  # found by this test: the sum overflowed to inf and every later step was refused
    x0=np.array([0.0, 1.7e308, 0.0, 0.0, 0.0, 0.0]),
    dv=np.array([1.7e308, 0.0, 0.0]),
    max_push=np.inf,
)
def test_disturbance_keeps_state_finite_or_refuses(x0, dv, max_push):
    core = SimulatorCore(PARAMS, x0)
    before, counters = core.state.copy(), copy.copy(core.counters)
    flat = _as_flat(dv)
    try:
        core.apply_disturbance(dv, max_push)
    except InvalidInputError:
        _assert_unchanged(core, before, 0, counters)
        assert core.counters.rejected_disturbances == counters.rejected_disturbances + 1
        if flat is not None and flat.shape == (3,) and np.all(np.isfinite(flat)):
            with np.errstate(all="ignore"):
                summed = before[[VX, VY, OMEGA]] + flat
            # refused for being too large, or because the sum would overflow
            assert np.max(np.abs(flat)) > max_push or not np.all(np.isfinite(summed))
        return
    assert flat is not None and flat.shape == (3,) and np.all(np.isfinite(flat))
    assert np.max(np.abs(flat), initial=0.0) <= max_push
    assert np.all(np.isfinite(core.state)), f"push {flat} on {before} made the state non-finite"
    np.testing.assert_array_equal(core.state[[PX, PY, THETA]], before[[PX, PY, THETA]])
    np.testing.assert_array_equal(core.state[[VX, VY, OMEGA]], before[[VX, VY, OMEGA]] + flat)
    assert core.counters.disturbances_applied == 1 and core.counters.rejected_disturbances == 0
    assert core.step_index == 0


@PROPERTY
@given(dv=st.one_of(float_arrays, odd_commands), max_push=max_pushes)
def test_validate_disturbance_returns_three_bounded_values_or_refuses(dv, max_push):
    flat = _as_flat(dv)
    try:
        out = validate_disturbance(dv, max_push)
    except InvalidInputError:
        assert (
            flat is None
            or flat.shape != (3,)
            or not np.all(np.isfinite(flat))
            or np.max(np.abs(flat)) > max_push
        )
        return
    assert out.shape == (3,) and np.all(np.isfinite(out))
    assert np.max(np.abs(out)) <= max_push
    np.testing.assert_array_equal(out, flat)


ground_configs = st.builds(
    GroundConfig,
    enabled=st.just(True),
    ground_height=st.floats(-10.0, 10.0),
    crash_speed=st.floats(1e-3, 100.0),
    crash_tilt=st.floats(1e-3, np.pi),
    friction=st.floats(0.0, 5.0),
    after_crash=st.sampled_from(["stop", "continue"]),
)
moves = st.one_of(
    st.tuples(st.just("step"), hnp.arrays(np.float64, CONTROL_DIM, elements=st.floats(-5.0, 15.0))),
    st.tuples(st.just("push"), hnp.arrays(np.float64, 3, elements=st.floats(-5.0, 5.0))),
)


@PROPERTY
@given(
    ground=ground_configs,
    x0=hnp.arrays(np.float64, STATE_DIM, elements=st.floats(-20.0, 20.0)),
    lift=st.floats(0.0, 5.0),
    sequence=st.lists(moves, min_size=1, max_size=40),
)
def test_with_the_ground_on_the_state_never_goes_below_it(ground, x0, lift, sequence):
    """Any commands and pushes: py >= ground_height after every step, the state finite,
    and after a crash with after_crash stop nothing moves any more."""
    x0 = x0.copy()
    x0[PY] = ground.ground_height + lift
    core = SimulatorCore(PARAMS, x0, ground=ground)
    for kind, value in sequence:
        stopped, before = core.stopped, core.state.copy()
        try:
            if kind == "step":
                core.step(value)
            else:
                core.apply_disturbance(value)
        except CrashedError:
            assert stopped
            np.testing.assert_array_equal(core.state, before)
            continue
        assert not stopped
        assert np.all(np.isfinite(core.state))
        if kind == "step":
            assert core.state[PY] >= ground.ground_height
            if core.ground_state.touching:
                assert core.state[PY] == ground.ground_height and core.state[VY] >= 0.0
    c = core.counters
    assert c.crashes <= c.touchdowns + 1  # once per stay on the ground: the first may be the start
    assert core.ground_state.crashed == (c.crashes > 0)
    if ground.after_crash == "stop":
        assert c.crashes <= 1
