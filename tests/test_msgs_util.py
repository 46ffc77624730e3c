"""Tests of quad2d_msgs_util: pure message <-> numpy conversions (no rclpy)."""

import math
import os
import subprocess
import sys
from pathlib import Path as FsPath

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from nav_msgs.msg import Path
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from quad2d_msgs_util import (
    clock_msg,
    diagnostic_array,
    diagnostic_level,
    diagnostic_status,
    diagnostic_values,
    disturbance_to_msg,
    msg_to_disturbance,
    msg_to_thrust,
    odometry_to_state,
    path_to_states,
    seconds_to_time,
    state_to_odometry,
    states_to_path,
    thrust_to_msg,
    time_to_nanoseconds,
    time_to_seconds,
    wrap_angle,
    yaw_to_quaternion,
)
from quad2d_sim.errors import InvalidInputError, Quad2dError
from quad2d_sim.model import OMEGA, PX, PY, STATE_DIM, THETA, VX, VY

REPO = FsPath(__file__).resolve().parents[1]


def random_state(rng, theta_range=(-3.1, 3.1)):
    x = rng.normal(size=STATE_DIM) * 3.0
    x[THETA] = rng.uniform(*theta_range)
    return x


# ---------------------------------------------------------------- state / Odometry


def test_state_odometry_round_trip_is_exact():
    rng = np.random.default_rng(0)
    for _ in range(500):
        x = random_state(rng)
        stamp = rng.uniform(0.0, 100.0)
        back = odometry_to_state(state_to_odometry(x, stamp))
        assert back.shape == (STATE_DIM,)
        np.testing.assert_allclose(back, x, rtol=0.0, atol=1e-12)


def test_odometry_field_mapping_and_frames():
    x = np.zeros(STATE_DIM)
    x[PX], x[VX], x[PY], x[VY], x[THETA], x[OMEGA] = 1.5, -0.25, 2.75, 0.5, 0.8, -1.25
    msg = state_to_odometry(x, 12.04)
    assert msg.header.frame_id == "world"
    assert msg.child_frame_id == "quad2d/base_link"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 40_000_000)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    assert (p.x, p.y, p.z) == (1.5, 2.75, 0.0)
    assert (q.x, q.y) == (0.0, 0.0)
    assert q.z == math.sin(0.4) and q.w == math.cos(0.4)
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    assert (lin.x, lin.y, lin.z) == (-0.25, 0.5, 0.0)
    assert (ang.x, ang.y, ang.z) == (0.0, 0.0, -1.25)
    custom = state_to_odometry(x, 0.0, frame_id="map", child_frame_id="body")
    assert (custom.header.frame_id, custom.child_frame_id) == ("map", "body")


def test_theta_wraps_without_hint_and_unwraps_with_hint():
    rng = np.random.default_rng(1)
    for _ in range(300):
        x = random_state(rng, (4.0 * math.pi, 6.0 * math.pi))
        msg = state_to_odometry(x, 1.0)
        wrapped = odometry_to_state(msg)[THETA]
        assert -math.pi < wrapped <= math.pi
        assert wrapped == pytest.approx(wrap_angle(x[THETA]), abs=1e-12)
        hint = x[THETA] + rng.uniform(-3.0, 3.0)  # anywhere less than pi away
        back = odometry_to_state(msg, theta_hint=hint)
        np.testing.assert_allclose(back, x, rtol=0.0, atol=1e-12)


def test_theta_at_pi_is_in_the_half_open_interval():
    for theta in (math.pi, -math.pi, 3.0 * math.pi):
        x = np.zeros(STATE_DIM)
        x[THETA] = theta
        assert odometry_to_state(state_to_odometry(x, 0.0))[THETA] == pytest.approx(
            math.pi, abs=1e-12
        )
    assert wrap_angle(-math.pi) == math.pi


@pytest.mark.parametrize(
    "field",
    [
        "position.x",
        "position.y",
        "orientation.z",
        "orientation.w",
        "linear.x",
        "linear.y",
        "angular.z",
    ],
)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_odometry_non_finite_is_rejected(field, bad):
    msg = state_to_odometry(np.ones(STATE_DIM), 0.0)
    part, attr = field.split(".")
    owner = msg.pose.pose if part in ("position", "orientation") else msg.twist.twist
    setattr(getattr(owner, part), attr, bad)
    with pytest.raises(InvalidInputError, match="non-finite"):
        odometry_to_state(msg)


def test_odometry_rejects_bad_hint_zero_quaternion_and_bad_inputs():
    msg = state_to_odometry(np.zeros(STATE_DIM), 0.0)
    with pytest.raises(InvalidInputError, match="theta_hint"):
        odometry_to_state(msg, theta_hint=math.nan)
    msg.pose.pose.orientation.w = 0.0
    with pytest.raises(InvalidInputError, match="zero"):
        odometry_to_state(msg)
    with pytest.raises(InvalidInputError, match="shape"):
        state_to_odometry(np.zeros(5), 0.0)
    with pytest.raises(InvalidInputError, match="non-finite"):
        state_to_odometry(np.full(STATE_DIM, math.nan), 0.0)
    with pytest.raises(InvalidInputError):
        state_to_odometry(np.zeros(STATE_DIM), -1.0)
    assert issubclass(InvalidInputError, Quad2dError)


# ---------------------------------------------------------------- thrust


def test_thrust_round_trip_and_layout():
    rng = np.random.default_rng(2)
    for _ in range(100):
        u = rng.uniform(0.0, 10.0, 2)
        msg = thrust_to_msg(u)
        assert list(msg.data) == list(u)
        np.testing.assert_array_equal(msg_to_thrust(msg), u)
    assert len(msg.layout.dim) == 1
    dim = msg.layout.dim[0]
    assert (dim.label, dim.size, dim.stride) == ("rotor", 2, 2)
    assert msg.layout.data_offset == 0


def _thrust(data, dims=(("rotor", 2, 2),), offset=0):
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=lb, size=s, stride=st) for lb, s, st in dims]
    msg.layout.data_offset = offset
    msg.data = list(data)
    return msg


@pytest.mark.parametrize(
    ("msg", "pattern"),
    [
        (_thrust([math.nan, 1.0]), "non-finite.*u1"),
        (_thrust([1.0, math.inf]), "non-finite.*u2"),
        (_thrust([1.0, -math.inf]), "non-finite"),
        (_thrust([1.0]), "expected 2 data values.*got 1"),
        (_thrust([1.0, 2.0, 3.0]), "expected 2 data values.*got 3"),
        (_thrust([1.0, 2.0], offset=1), "2 data values.*after data_offset 1.*got 2"),
        (_thrust([], dims=()), "got 0"),
        (_thrust([1.0, 2.0], dims=()), "layout is missing"),
        (_thrust([1.0, 2.0], dims=(("rotor", 3, 3),)), "malformed layout.*size=3"),
        (_thrust([1.0, 2.0], dims=(("rotor", 1, 2),)), "malformed layout.*size=1"),
        (_thrust([1.0, 2.0], dims=(("rotor", 2, 2), ("x", 1, 1))), "1 dimension, got 2"),
    ],
)
def test_thrust_rejections(msg, pattern):
    with pytest.raises(InvalidInputError, match=pattern):
        msg_to_thrust(msg)


def test_thrust_empty_layout_allowed_only_when_not_required():
    msg = _thrust([1.0, 2.0], dims=())
    np.testing.assert_array_equal(msg_to_thrust(msg, require_layout=False), [1.0, 2.0])
    with pytest.raises(InvalidInputError, match="non-finite"):
        msg_to_thrust(_thrust([math.nan, 2.0], dims=()), require_layout=False)
    # the offset belongs to the layout: without one, data is exactly [u1, u2]
    with pytest.raises(InvalidInputError, match="got 3"):
        msg_to_thrust(_thrust([0.0, 1.0, 2.0], dims=(), offset=1), require_layout=False)


@pytest.mark.parametrize(
    ("dims", "offset", "data"),
    [
        ((("rotor", 2, 0),), 0, [1.0, 2.0]),  # stride left at its default
        ((("rotor", 2, 1),), 0, [1.0, 2.0]),
        ((("", 2, 2),), 0, [1.0, 2.0]),  # no label
        ((("rotor", 2, 2),), 1, [-7.0, 1.0, 2.0]),  # one padding value in front
    ],
)
def test_thrust_layouts_other_publishers_send(dims, offset, data):
    """What a one-dimensional MultiArray does not need (label, stride) is not checked."""
    msg = _thrust(data, dims=dims, offset=offset)
    np.testing.assert_array_equal(msg_to_thrust(msg), [1.0, 2.0])


def test_thrust_to_msg_rejects_bad_input():
    for bad in ([1.0], [1.0, 2.0, 3.0], [math.nan, 1.0], [[1.0, 2.0]]):
        with pytest.raises(InvalidInputError):
            thrust_to_msg(bad)


# ---------------------------------------------------------------- disturbance


def test_disturbance_round_trip_and_fields():
    rng = np.random.default_rng(3)
    dv = rng.normal(size=3)
    msg = disturbance_to_msg(dv, 2.5)
    assert msg.header.frame_id == "world"
    assert time_to_seconds(msg.header.stamp) == 2.5
    assert (msg.twist.linear.x, msg.twist.linear.y, msg.twist.angular.z) == tuple(dv)
    assert (msg.twist.linear.z, msg.twist.angular.x, msg.twist.angular.y) == (0.0, 0.0, 0.0)
    np.testing.assert_array_equal(msg_to_disturbance(msg), dv)


@pytest.mark.parametrize("attr", ["linear.x", "linear.y", "angular.z"])
def test_disturbance_nan_is_rejected(attr):
    msg = disturbance_to_msg([0.1, 0.2, 0.3], 0.0)
    part, comp = attr.split(".")
    setattr(getattr(msg.twist, part), comp, math.nan)
    with pytest.raises(InvalidInputError, match=f"non-finite.*{part}.{comp}"):
        msg_to_disturbance(msg)
    with pytest.raises(InvalidInputError):
        disturbance_to_msg([0.1, math.nan, 0.3], 0.0)


# ---------------------------------------------------------------- Path


def test_path_round_trip():
    rng = np.random.default_rng(4)
    n, t0, dt = 151, 3.2, 0.04
    x = rng.normal(size=(n, STATE_DIM))
    x[:, THETA] = np.linspace(0.0, 6.0 * math.pi, n)  # a triple loop
    msg = states_to_path(x, t0, dt)
    assert isinstance(msg, Path) and len(msg.poses) == n
    assert msg.header.frame_id == "world"
    assert all(ps.header.frame_id == "world" for ps in msg.poses)
    assert time_to_nanoseconds(msg.header.stamp) == round(t0 * 1e9)
    for k in (0, 1, 77, n - 1):
        assert time_to_nanoseconds(msg.poses[k].header.stamp) == round((t0 + k * dt) * 1e9)
    t, px, py, theta = path_to_states(msg, theta_hint=0.0)
    np.testing.assert_allclose(t, t0 + dt * np.arange(n), rtol=0.0, atol=1e-9)
    np.testing.assert_array_equal(px, x[:, PX])
    np.testing.assert_array_equal(py, x[:, PY])
    np.testing.assert_allclose(theta, x[:, THETA], rtol=0.0, atol=1e-12)
    assert states_to_path(x, 0.0, dt, frame_id="map").poses[0].header.frame_id == "map"


def test_path_written_into_a_used_path_equals_a_new_one():
    rng = np.random.default_rng(5)
    long, short = rng.normal(size=(51, STATE_DIM)), rng.normal(size=(20, STATE_DIM))
    used = states_to_path(long, 7.0, 0.04, frame_id="map")
    for x, t0 in ((short, 1.0), (long, 2.5), (long[:0], 0.0)):
        again = states_to_path(x, t0, 0.04, into=used)
        assert again is used and again == states_to_path(x, t0, 0.04)
        assert len(again.poses) == x.shape[0]
    for k, row in enumerate(long):  # every field of a reused pose is overwritten
        pose = states_to_path(long, 0.0, 0.04, into=used).poses[k].pose
        assert pose.orientation == yaw_to_quaternion(float(row[THETA]))
        assert (pose.position.x, pose.position.y, pose.position.z) == (row[PX], row[PY], 0.0)


def test_path_edge_cases_and_rejections():
    empty = states_to_path(np.zeros((0, STATE_DIM)), 1.0, 0.04)
    assert [a.size for a in path_to_states(empty)] == [0, 0, 0, 0]
    x = np.zeros((3, STATE_DIM))
    with pytest.raises(InvalidInputError, match="shape"):
        states_to_path(np.zeros((3, 5)), 0.0, 0.04)
    with pytest.raises(InvalidInputError, match="dt"):
        states_to_path(x, 0.0, 0.0)
    x[1, PY] = math.nan
    with pytest.raises(InvalidInputError, match="non-finite"):
        states_to_path(x, 0.0, 0.04)
    msg = states_to_path(np.zeros((3, STATE_DIM)), 0.0, 0.04)
    msg.poses[2].pose.position.x = math.inf
    with pytest.raises(InvalidInputError, match="pose 2"):
        path_to_states(msg)


# ---------------------------------------------------------------- diagnostics


def test_diagnostic_levels_accept_ints_and_bytes():
    for level, expected in (
        (DiagnosticStatus.OK, 0),
        (DiagnosticStatus.WARN, 1),
        (DiagnosticStatus.ERROR, 2),
        (0, 0),
        (1, 1),
        (2, 2),
    ):
        status = diagnostic_status("quad2d_sim", level, "msg", {})
        assert status.level == bytes([expected])
        assert diagnostic_level(status) == expected
    assert DiagnosticStatus.ERROR == b"\x02"
    for bad in (7, -1, b"", b"\x01\x02", 1.0, True, "OK"):
        with pytest.raises(InvalidInputError, match="level"):
            diagnostic_status("x", bad, "", {})


def test_diagnostic_values_and_array():
    values = {
        "dt": 0.04,
        "solve_time_s": 1.0 / 3.0,
        "iterations": 12,
        "np_int": np.int64(5),
        "np_float": np.float64(0.1),
        "solver": "osqp",
        "converged": True,
        "stale": False,
        "bad": math.nan,
    }
    status = diagnostic_status(
        "quad2d_mpc: solver", DiagnosticStatus.WARN, "slow", values, hardware_id="quad2d"
    )
    assert (status.name, status.message, status.hardware_id) == (
        "quad2d_mpc: solver",
        "slow",
        "quad2d",
    )
    got = diagnostic_values(status)
    assert list(got) == list(values)  # order kept
    assert got == {
        "dt": "0.04",
        "solve_time_s": repr(1.0 / 3.0),
        "iterations": "12",
        "np_int": "5",
        "np_float": "0.1",
        "solver": "osqp",
        "converged": "True",
        "stale": "False",
        "bad": "nan",
    }
    assert float(got["solve_time_s"]) == 1.0 / 3.0  # repr precision round-trips
    arr = diagnostic_array([status, diagnostic_status("b", 0, "ok", {})], 4.2)
    assert [s.name for s in arr.status] == ["quad2d_mpc: solver", "b"]
    assert time_to_nanoseconds(arr.header.stamp) == 4_200_000_000
    with pytest.raises(InvalidInputError, match="value"):
        diagnostic_status("x", 0, "", {"k": [1, 2]})
    with pytest.raises(InvalidInputError, match="key"):
        diagnostic_status("x", 0, "", {1: 2})


# ---------------------------------------------------------------- time


def test_time_conversion_is_exact_to_the_nanosecond():
    for k in range(10_001):
        t = k * 0.04
        msg = seconds_to_time(t)
        assert isinstance(msg, Time)
        assert 0 <= msg.nanosec < 1_000_000_000
        assert time_to_nanoseconds(msg) == round(k * 0.04 * 1e9) == k * 40_000_000
        assert time_to_seconds(msg) == pytest.approx(t, abs=5e-10)
    assert time_to_seconds(Time(sec=3, nanosec=500_000_000)) == 3.5
    assert time_to_nanoseconds(seconds_to_time(1e-9)) == 1
    assert time_to_nanoseconds(seconds_to_time(1.4e-9)) == 1
    assert time_to_nanoseconds(seconds_to_time(1.6e-9)) == 2
    assert time_to_nanoseconds(seconds_to_time(0.9999999996)) == 1_000_000_000
    clock = clock_msg(0.12)
    assert (clock.clock.sec, clock.clock.nanosec) == (0, 120_000_000)


@pytest.mark.parametrize("bad", [-0.04, math.nan, math.inf, 2.0**31, "1.0", True])
def test_time_rejects_bad_stamps(bad):
    with pytest.raises(InvalidInputError):
        seconds_to_time(bad)


# ---------------------------------------------------------------- purity


def test_import_does_not_pull_in_rclpy():
    code = (
        "import sys, quad2d_msgs_util, quad2d_msgs_util.state, quad2d_msgs_util.commands, "
        "quad2d_msgs_util.diagnostics, quad2d_msgs_util.stamps\n"
        "bad = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.'))\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_package_sources_never_import_rclpy():
    for path in (REPO / "quad2d_msgs_util").glob("*.py"):
        text = path.read_text()
        assert "import rclpy" not in text and "from rclpy" not in text, path
