"""quad2d_mpc.report and quad2d-report: bags written here with rosbags, reports checked on them.

The bags are built from arrays computed in the test (the pure simulator driven
open loop, or states made up directly), with messages built field by field
from the mapping of design §6, so the report's readings are compared with
numbers that did not go through the code under test.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field, fields

import numpy as np
import pytest
from PIL import Image
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from quad2d_mpc.cli import report as report_main
from quad2d_mpc.closed_loop import loop_metrics, tracking_rmse
from quad2d_mpc.reference import loop_reference
from quad2d_mpc.report.bag import read_run
from quad2d_mpc.report.completeness import check_run
from quad2d_mpc.report.summary import RunSummary, build_report
from quad2d_sim.model import PX, PY, STATE_DIM, STATE_NAMES, THETA, VX, VY, QuadrotorParams
from quad2d_sim.simulation import SimulatorCore

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
DT_NS = 40_000_000  # 0.04 s
WALL0_NS = 1_700_000_000 * 10**9  # the recorder's clock: wall time
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

ODOM = "nav_msgs/msg/Odometry"
THRUST = "std_msgs/msg/Float64MultiArray"
TWIST = "geometry_msgs/msg/TwistStamped"
DIAG = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK = "rosgraph_msgs/msg/Clock"
PATH = "nav_msgs/msg/Path"


# --------------------------------------------------------------------------- messages


def _time(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _header(ns: int, frame: str = "world"):
    return T["std_msgs/msg/Header"](stamp=_time(ns), frame_id=frame)


def _vec(x=0.0, y=0.0, z=0.0):
    return T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def odometry(x: np.ndarray, stamp_ns: int):
    """design §6: position (px, py, 0), theta about z, world-frame velocities."""
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(x[PX]), y=float(x[PY]), z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(x[THETA] / 2), w=math.cos(x[THETA] / 2)
        ),
    )
    twist = T["geometry_msgs/msg/Twist"](linear=_vec(x[VX], x[VY]), angular=_vec(z=x[5]))
    return T[ODOM](
        header=_header(stamp_ns),
        child_frame_id="quad2d/base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )


def reference_path(window: np.ndarray, stamp_ns: int):
    """The MPC's reference window as it publishes it: poses (px, py, theta) stamped k dt on."""
    poses = []
    for j, (px, py, theta) in enumerate(window):
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(px), y=float(py), z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2)
            ),
        )
        header = _header(stamp_ns + j * DT_NS)
        poses.append(T["geometry_msgs/msg/PoseStamped"](header=header, pose=pose))
    return T["nav_msgs/msg/Path"](header=_header(stamp_ns), poses=poses)


def thrust(u: np.ndarray):
    dim = T["std_msgs/msg/MultiArrayDimension"](label="rotor", size=2, stride=2)
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0)
    return T[THRUST](layout=layout, data=np.asarray(u, dtype=np.float64))


def push(dv: np.ndarray, stamp_ns: int):
    return T[TWIST](
        header=_header(stamp_ns),
        twist=T["geometry_msgs/msg/Twist"](linear=_vec(dv[0], dv[1]), angular=_vec(z=dv[2])),
    )


def diagnostics(name: str, level: int, values: dict, stamp_ns: int):
    kv = [T["diagnostic_msgs/msg/KeyValue"](key=k, value=str(v)) for k, v in values.items()]
    status = T["diagnostic_msgs/msg/DiagnosticStatus"](
        level=level, name=name, message="", hardware_id="quad2d", values=kv
    )
    return T[DIAG](header=_header(stamp_ns, ""), status=[status])


def clock(stamp_ns: int):
    return T[CLOCK](clock=_time(stamp_ns))


# --------------------------------------------------------------------------- runs and bags


@dataclass
class Recorded:
    """A synthetic run and what was written of it."""

    x: np.ndarray  # (T, 6) states, row k at step first_step + k
    u: np.ndarray  # (T - 1, 2) commands, u[k] answers state k
    first_step: int = 0
    pushes: dict[int, np.ndarray] = field(default_factory=dict)  # step -> dv
    solve_ms: np.ndarray | None = None  # (T - 1,) one MPC tick per command
    iterations: np.ndarray | None = None
    budget_ms: float = 14.0
    resend: tuple[int, ...] = ()  # steps whose state is recorded twice (lockstep re-send)
    counts: dict[str, int] = field(default_factory=dict)  # topic -> messages written

    @property
    def steps(self) -> np.ndarray:
        return self.first_step + np.arange(self.x.shape[0])

    @property
    def t(self) -> np.ndarray:
        return self.steps * DT_NS / 1e9

    def deadline_misses(self) -> np.ndarray:
        return np.cumsum(self.solve_ms > self.budget_ms)


def simulated_run(steps: int = 250, seed: int = 0) -> Recorded:
    """Open-loop flight of the pure simulator: climbing, rocking, two pushes.

    A third push is stamped with the last state, as the disturbance node sends
    it at a period step: the run ends before it would land.
    """
    params = QuadrotorParams()
    rng = np.random.default_rng(seed)
    k = np.arange(steps)
    u = np.empty((steps, 2))
    u[:, 0] = params.hover_thrust + 0.4 + 0.3 * np.sin(0.1 * k)
    u[:, 1] = params.hover_thrust + 0.4 - 0.3 * np.sin(0.1 * k)
    u[17] = [10.5, -0.25]  # two commands out of the bounds (the simulator clamps them)
    pushes = {
        50: np.array([0.3, -0.2, 0.5]),
        150: np.array([-0.4, 0.1, -0.3]),
        steps: np.array([0.2, 0.2, 0.2]),
    }
    sim = SimulatorCore(params, np.zeros(STATE_DIM))
    x = [sim.state.copy()]
    for i in range(steps):
        sim.step(u[i])
        if i in pushes:
            sim.apply_disturbance(pushes[i])
        x.append(sim.state.copy())
    return Recorded(
        x=np.array(x),
        u=u,
        pushes=pushes,
        solve_ms=rng.gamma(4.0, 2.0, steps),
        iterations=rng.integers(1, 8, steps),
        resend=(50,),  # a push step: the disturbance node re-sends that push too
    )


def write_bag(
    path,
    run: Recorded,
    storage: StoragePlugin = StoragePlugin.MCAP,
    namespace: str = "",
    with_state: bool = True,
    mpc_name: str = "mpc",
    writer: Writer | None = None,
    conns: dict | None = None,
    offset_ns: int = 0,
    sim_model: dict | None = None,
    drop: dict[str, set[int]] | None = None,
    sim_extra: dict | None = None,
    sim_mode: str = "lockstep",
    skipped: set[int] = frozenset(),
    repeated: set[int] = frozenset(),
    ticks_before: int = 0,
    repeats_before: int = 0,
    foreign: set[int] = frozenset(),
    reference: np.ndarray | None = None,
    horizon: int = 5,
) -> None:
    """Record ``run`` the way the lockstep graph publishes it, in bag-time order.

    Per step k: state k (again if re-sent), /clock, the push stamped k dt, the
    command answering state k, the MPC's diagnostics for it, and every 25 steps
    the simulator's.  ``writer`` (with its ``conns``, topic -> connection) adds
    to an open bag, for several robots in one bag.  ``drop`` leaves out what a
    recorder would have missed: role ("state", "thrust", "push", "mpc") -> steps.
    ``sim_extra``: more values of the simulator's statuses, each a value or a
    function of the step.  ``repeated``: steps whose command the MPC sends again
    after its status (a re-sent state answered again), counted in ``repeated_answers``.
    ``ticks_before``, ``repeats_before``: the MPC's counters before this run (an MPC
    kept running across simulator runs).  ``foreign``: steps answered by a second
    thrust publisher too (a command no MPC status counts).  ``reference``: (px, py,
    theta) per step from the first one on, (T + horizon, 3): each tick also publishes
    its reference window of ``horizon`` + 1 poses on quad2d/reference.
    """
    drop = drop or {}
    ticks = ticks_before  # the MPC's count of commands published: it skips ``skipped``
    repeats = repeats_before
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    own = writer is None
    if own:
        writer = Writer(path, version=9, storage_plugin=storage)
        writer.open()
    conns = {} if conns is None else conns

    def put(topic: str, msgtype: str, msg, time_ns: int) -> None:
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msgtype, typestore=TS)
        writer.write(conns[topic], time_ns, TS.serialize_cdr(msg, msgtype))
        run.counts[topic] = run.counts.get(topic, 0) + 1

    sim_name = f"{namespace.strip('/')}/simulator".lstrip("/")
    mpc_full = f"{namespace.strip('/')}/{mpc_name}".lstrip("/")
    for i, step in enumerate(run.steps):
        stamp = int(step) * DT_NS
        wall = WALL0_NS + offset_ns + i * DT_NS  # 10 us slots within the step
        if with_state and int(step) not in drop.get("state", ()):
            put(f"{ns}/quad2d/state", ODOM, odometry(run.x[i], stamp), wall)
            if int(step) in run.resend:
                put(f"{ns}/quad2d/state", ODOM, odometry(run.x[i], stamp), wall + 10_000)
        put("/clock", CLOCK, clock(stamp), wall + 20_000)
        if int(step) in run.pushes and int(step) not in drop.get("push", ()):
            for copy in range(1 + (int(step) in run.resend)):
                put(
                    f"{ns}/quad2d/disturbance",
                    TWIST,
                    push(run.pushes[int(step)], stamp),
                    wall + 30_000 + copy * 1_000,
                )
        if i < run.u.shape[0] and int(step) not in skipped:
            ticks += 1
            if int(step) not in drop.get("thrust", ()):
                put(f"{ns}/quad2d/thrust", THRUST, thrust(run.u[i]), wall + 40_000)
            if run.solve_ms is not None and int(step) not in drop.get("mpc", ()):
                values = {
                    "step": int(step),
                    "state_stamp_ns": stamp,
                    "solve_time_ms": repr(float(run.solve_ms[i])),
                    "sqp_iterations": int(run.iterations[i]),
                    "budget_ms": run.budget_ms,
                    "deadline_misses": int(run.deadline_misses()[i]),
                    "fallbacks": 0,
                    "not_converged": 1,
                    "cost": repr(100.0 + i),
                    "ticks": ticks,
                    "repeated_answers": repeats,
                }
                level = 1 if run.solve_ms[i] > run.budget_ms else 0
                put(
                    "/diagnostics", DIAG, diagnostics(mpc_full, level, values, stamp), wall + 50_000
                )
            if reference is not None:
                window = reference[i : i + horizon + 1]
                put(f"{ns}/quad2d/reference", PATH, reference_path(window, stamp), wall + 47_000)
            if int(step) in repeated:
                repeats += 1
                put(f"{ns}/quad2d/thrust", THRUST, thrust(run.u[i]), wall + 55_000)
            if int(step) in foreign:
                put(f"{ns}/quad2d/thrust", THRUST, thrust(run.u[i] + 0.01), wall + 45_000)
        if int(step) % 25 == 0:
            sim_values = {"mode": sim_mode, "step": int(step), "clamped_commands": 1}
            # a push stamped j dt is applied after the step j -> j+1
            sim_values["disturbances_applied"] = sum(j < int(step) for j in run.pushes)
            sim_values.update({f"model.{k}": v for k, v in (sim_model or {}).items()})
            for k, v in (sim_extra or {}).items():
                sim_values[k] = v(int(step)) if callable(v) else v
            put("/diagnostics", DIAG, diagnostics(sim_name, 0, sim_values, stamp), wall + 60_000)
    if own:
        writer.close()


def _png_ok(path) -> bool:
    if not path.is_file() or path.read_bytes()[:8] != PNG_SIGNATURE:
        return False
    with Image.open(path) as img:
        pixels = np.asarray(img.convert("L"), dtype=float)
    # Non-trivial: a real figure, with axes, lines and text, not a blank canvas.
    return min(pixels.shape) >= 200 and pixels.std() > 5.0 and path.stat().st_size > 10_000


@pytest.fixture(scope="module")
def sim_run() -> Recorded:
    return simulated_run()


@pytest.fixture(scope="module", params=[StoragePlugin.MCAP, StoragePlugin.SQLITE3], ids=str)
def sim_bag(request, tmp_path_factory, sim_run):
    path = tmp_path_factory.mktemp("bags") / f"run_{request.param.name.lower()}"
    run = Recorded(**{**sim_run.__dict__, "counts": {}})
    write_bag(path, run, storage=request.param)
    return path, run, request.param


# --------------------------------------------------------------------------- tests


def test_read_run_returns_the_recorded_arrays(sim_bag) -> None:
    path, run, storage = sim_bag
    r = read_run(path)
    assert r.storage == {StoragePlugin.MCAP: "mcap", StoragePlugin.SQLITE3: "sqlite3"}[storage]
    assert r.namespace == ""
    assert r.topics["state"] == "/quad2d/state"
    np.testing.assert_allclose(r.states, run.x, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(r.stamps, run.t)
    assert r.duplicate_states == len(run.resend) == 1
    assert r.infer_dt() == 0.04
    np.testing.assert_array_equal(r.steps(0.04), run.steps)
    np.testing.assert_array_equal(r.commands, run.u)
    np.testing.assert_array_equal(r.command_stamps, run.t[:-1])  # command k answers state k
    assert np.all(np.diff(r.command_receive_times) > 0)
    np.testing.assert_array_equal(r.push_stamps, [50 * 0.04, 150 * 0.04, 250 * 0.04])
    np.testing.assert_array_equal(r.pushes, [run.pushes[50], run.pushes[150], run.pushes[250]])
    assert r.topic_counts == run.counts
    mpc = r.mpc_diagnostics()
    assert len(mpc) == run.u.shape[0]
    assert [float(m.values["solve_time_ms"]) for m in mpc] == run.solve_ms.tolist()
    assert {m.level for m in mpc} == {0, 1}
    assert len(r.simulator_diagnostics()) == 11  # steps 0, 25, ..., 250


def test_build_report_writes_every_file_and_the_right_numbers(sim_bag, tmp_path) -> None:
    path, run, _ = sim_bag
    out = tmp_path / "report"
    s = build_report(path, out, animation=False)

    expected = {f"state_{n}.png" for n in STATE_NAMES} | {
        "controls.png",
        "path.png",
        "solve_time.png",
        "solve_time_hist.png",
        "sqp_iterations.png",
        "cost.png",
        "summary.json",
        "summary.md",
    }
    assert {p.name for p in out.iterdir()} == expected
    assert set(s.files) == expected
    for name in expected - {"summary.json", "summary.md"}:
        assert _png_ok(out / name), name
    written = json.loads((out / "summary.json").read_text())
    assert written == s.to_dict() and list(written) == [f.name for f in fields(RunSummary)]

    # Tracking figures: loop_metrics on the arrays that were written.
    x_ref = loop_reference(0, run.x.shape[0])
    m = loop_metrics(run.x, run.u, x_ref, (0.0, 10.0))
    assert s.rmse_m == pytest.approx(m["rmse_m"], abs=1e-12)
    assert s.rmse_m == pytest.approx(tracking_rmse(run.x, x_ref), abs=1e-12)
    assert len(s.rmse_per_loop_m) == 3  # 251 states: 100 + 100 + 51
    np.testing.assert_allclose(s.rmse_per_loop_m, m["rmse_per_loop_m"], atol=1e-12)
    np.testing.assert_allclose(
        s.rmse_per_loop_m[1], tracking_rmse(run.x[100:200], x_ref[100:200]), atol=1e-12
    )
    assert s.loop_first_steps == [0, 100, 200]
    assert s.max_abs_theta_error_rad == pytest.approx(
        np.max(np.abs(run.x[:, THETA] - x_ref[:, THETA])), abs=1e-12
    )
    assert s.min_py_m == pytest.approx(run.x[:, PY].min(), abs=1e-12)
    assert s.final_theta_rad == pytest.approx(run.x[-1, THETA], abs=1e-12)
    assert s.thrust_min_N == -0.25 and s.thrust_max_N == 10.5
    assert s.thrust_bound_violations == 2
    assert s.thrust_bounds_N == [0.0, 10.0]
    assert s.model_source == "defaults (none recorded)"

    # Solve times and counters: from the diagnostics that were written.
    assert s.mpc_ticks == run.u.shape[0]
    assert s.solve_time_ms["median"] == pytest.approx(np.median(run.solve_ms), abs=1e-12)
    assert s.solve_time_ms["p99"] == pytest.approx(np.percentile(run.solve_ms, 99), abs=1e-12)
    assert s.solve_time_ms["max"] == run.solve_ms.max()
    assert s.sqp_iterations["max"] == run.iterations.max()
    assert s.budget_ms == 14.0
    assert s.deadline_misses == int(np.sum(run.solve_ms > 14.0)) > 0
    assert s.fallbacks == 0 and s.not_converged == 1
    assert s.simulator_last_diagnostics["step"] == "250"
    assert s.simulator_mode == "lockstep"

    # Counts and times.
    assert s.topic_counts == run.counts
    assert s.topic_counts["/quad2d/state"] == run.x.shape[0] + 1  # one re-sent
    assert s.states == run.x.shape[0] == 251
    assert s.duplicate_states == 1
    assert s.dt_s == 0.04 and s.first_step == 0 and s.last_step == 250
    assert s.missing_steps == 0
    assert s.sim_time_span_s == pytest.approx(10.0, abs=1e-12)
    assert s.pushes == 3 and s.push_times_s == [2.0, 6.0, 10.0]
    assert s.topic_counts["/quad2d/disturbance"] == 4 and s.duplicate_pushes == 1
    assert s.pushes_applied == 2 and s.pushes_after_last_state == 1
    assert s.commands == 250

    # Completeness: everything is there but the answer to the last state (a lockstep
    # MPC answers every state, the last one too).
    c = s.completeness
    assert c["missing_state_steps"] == [] and c["conflicting_states"] == 0
    assert c["commands_recorded"] == c["commands_published"] == 250
    assert c["skipped_ticks"] == [250] and c["pushes_recorded"] == c["pushes_applied"] == 2
    assert not s.complete
    assert c["problems"] == ["/quad2d/thrust: lockstep states not answered by the MPC (steps 250)"]

    md = (out / "summary.md").read_text()
    assert f"{s.rmse_m:.4f} m" in md
    for rmse in s.rmse_per_loop_m:
        assert f"{rmse:.4f} m" in md
    assert "| `/quad2d/state` | `nav_msgs/msg/Odometry` | 252 |" in md


def test_the_model_comes_from_the_simulator_diagnostics(tmp_path, sim_run) -> None:
    """Bounds, dt and the rotor geometry are the recorded simulator's, not our defaults."""
    path = tmp_path / "bag"
    model = {"mass": 0.6, "arm_length": 0.2, "thrust_min": 0.5, "thrust_max": 3.0, "dt": 0.04}
    write_bag(path, sim_run, sim_model=model)
    s = build_report(path, tmp_path / "report", animation=False)
    assert s.model_source == "simulator diagnostics"
    assert {k: s.model[k] for k in model} == model
    assert s.thrust_bounds_N == [0.5, 3.0] and s.dt_source == "simulator diagnostics"
    u = sim_run.u
    assert s.thrust_bound_violations == int(np.sum((u < 0.5) | (u > 3.0))) > 2
    # an option still wins over the recording
    s = build_report(path, tmp_path / "report2", animation=False, thrust_bounds=(0.0, 10.0))
    assert s.thrust_bounds_N == [0.0, 10.0] and s.thrust_bound_violations == 2


def test_crashes_and_touchdowns_come_from_the_simulators_last_diagnostics(tmp_path, sim_run):
    """A crash at step 120 (after_crash continue): the last status's counters are reported."""
    path = tmp_path / "bag"
    reason = "touchdown at 3.100 m/s > crash_speed 2.5 m/s"
    write_bag(
        path,
        sim_run,
        sim_extra={
            "ground.enabled": "True",
            "touchdowns": lambda k: 1 + (k >= 125) + (k >= 200),
            "crashes": lambda k: int(k >= 125),
            "crashed": lambda k: str(k >= 125),
            "crash_step": lambda k: 120 if k >= 125 else -1,
            "crash_reason": lambda k: reason if k >= 125 else "",
            "stopped_by_crash": "False",
            "max_touchdown_speed": lambda k: 3.1 if k >= 125 else 0.25,
        },
    )
    s = build_report(path, tmp_path / "report", animation=False)
    assert s.ground_enabled is True and s.crashed is True
    assert s.touchdowns == 3 and s.crashes == 1 and s.crash_step == 120
    assert s.crash_reason == reason and s.stopped_by_crash is False
    assert s.max_touchdown_speed_mps == 3.1
    assert s.min_py_m == pytest.approx(sim_run.x[:, PY].min(), abs=1e-12)  # as before
    md = (tmp_path / "report" / "summary.md").read_text()
    assert (
        "| ground: touchdowns, crashes | on: 3 touchdowns (fastest 3.100 m/s), 1 crashes; "
        f"**crashed** at step 120: {reason} |" in md
    )

    # Ground on, no crash; ground off; a simulator from before the ground model.
    write_bag(
        tmp_path / "soft",
        sim_run,
        sim_extra={
            "ground.enabled": "True",
            "crashed": "False",
            "touchdowns": 2,
            "crashes": 0,
            "max_touchdown_speed": 0.4,
        },
    )
    s = build_report(tmp_path / "soft", tmp_path / "r2", animation=False)
    assert s.crashed is False and s.crashes == 0 and s.crash_step is None
    assert s.crash_reason is None and s.touchdowns == 2
    write_bag(tmp_path / "off", sim_run, sim_extra={"ground.enabled": "False", "crashes": 0})
    s = build_report(tmp_path / "off", tmp_path / "r3", animation=False)
    assert s.ground_enabled is False
    assert "off (py may go below the ground" in (tmp_path / "r3" / "summary.md").read_text()
    write_bag(tmp_path / "old", sim_run)
    s = build_report(tmp_path / "old", tmp_path / "r5", animation=False)
    assert s.ground_enabled is None and s.crashes is None and s.touchdowns is None
    assert "| ground: touchdowns, crashes | n/a" in (tmp_path / "r5" / "summary.md").read_text()


def test_both_storages_and_a_bare_mcap_file_read_the_same(tmp_path, sim_run) -> None:
    runs = []
    for storage in (StoragePlugin.MCAP, StoragePlugin.SQLITE3):
        bag = tmp_path / storage.name.lower()
        write_bag(bag, Recorded(**{**sim_run.__dict__, "counts": {}}), storage=storage)
        runs.append(read_run(bag))
    bare = tmp_path / "bare.mcap"  # rosbags also reads a lone MCAP file, without metadata.yaml
    shutil.copy(tmp_path / "mcap" / "mcap.mcap", bare)
    runs.append(read_run(bare))
    assert [r.storage for r in runs] == ["mcap", "sqlite3", "mcap"]
    first = runs[0]
    for other in runs[1:]:
        for name in ("stamps", "states", "commands", "command_stamps", "push_stamps", "pushes"):
            np.testing.assert_array_equal(getattr(other, name), getattr(first, name), name)
        assert other.topic_counts == first.topic_counts
        assert other.diagnostics == first.diagnostics
    assert build_report(bare, animation=False).states == 251
    assert (tmp_path / "bare_report" / "summary.md").is_file()  # next to a bag file


@pytest.mark.parametrize("rate", [0.9, -1.3])  # rad per step, both directions, < pi
def test_theta_is_unwrapped_across_several_turns(tmp_path, rate) -> None:
    n = 120
    x = np.zeros((n, STATE_DIM))
    x[:, PX] = np.linspace(0.0, 1.0, n)
    x[:, THETA] = 0.3 + rate * np.arange(n)  # about 17 and 25 turns
    run = Recorded(x=x, u=np.full((n - 1, 2), 2.45))
    bag = tmp_path / "spin"
    write_bag(bag, run)
    r = read_run(bag)
    np.testing.assert_allclose(r.states[:, THETA], x[:, THETA], rtol=0, atol=1e-9)
    s = build_report(bag, tmp_path / "out", animation=False)
    ref = loop_reference(0, n)
    assert s.theta_shift_turns == 0
    assert s.final_theta_rad == pytest.approx(x[-1, THETA], abs=1e-9)
    assert s.max_abs_theta_error_rad == pytest.approx(
        np.max(np.abs(x[:, THETA] - ref[:, THETA])), abs=1e-9
    )
    assert s.mpc_ticks == 0 and s.solve_time_ms["median"] is None
    assert "solve_time.png" not in s.files


def test_a_recording_started_mid_run_is_put_on_the_reference_turn(tmp_path) -> None:
    # Steps 330..389 of the repeating loop: theta_ref = 2 pi k / 100, 3.3 to 3.89 turns.
    first, n = 330, 60
    steps = first + np.arange(n)
    x = loop_reference(first, n).copy()
    x[:, THETA] += 0.05 * np.sin(0.2 * steps)
    x[:, PY] += 0.1
    run = Recorded(x=x, u=np.full((n - 1, 2), 2.45), first_step=first)
    bag = tmp_path / "late"
    write_bag(bag, run, storage=StoragePlugin.SQLITE3)
    s = build_report(bag, tmp_path / "out", animation=False)
    assert s.first_step == first and s.last_step == first + n - 1
    assert s.theta_shift_turns == 3  # the wrapped first angle is about 0.3 turns
    assert s.max_abs_theta_error_rad == pytest.approx(
        np.max(np.abs(0.05 * np.sin(0.2 * steps))), abs=1e-9
    )
    assert s.rmse_m == pytest.approx(0.1, abs=1e-12)
    assert s.sim_time_start_s == pytest.approx(first * 0.04, abs=1e-12)
    assert s.loop_first_steps == [first]


def test_a_bag_without_the_state_topic_exits_2(tmp_path, capsys) -> None:
    bag = tmp_path / "no_state"
    write_bag(bag, Recorded(x=np.zeros((5, STATE_DIM)), u=np.full((4, 2), 2.45)), with_state=False)
    assert report_main.main([str(bag), "--no-animation"]) == 2
    err = capsys.readouterr().err
    assert "quad2d-report:" in err and "no quad2d/state topic" in err
    assert "/quad2d/thrust" in err  # lists what the bag has
    assert not (bag / "report").exists()

    assert report_main.main([str(tmp_path / "missing"), "--no-animation"]) == 2
    assert "no such bag" in capsys.readouterr().err


def test_namespaces_are_matched_by_suffix(tmp_path, capsys) -> None:
    bag = tmp_path / "two_robots"
    runs = {}
    writer = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for j, name in enumerate(("robot1", "robot2")):
        x = np.zeros((40, STATE_DIM))
        x[:, PY] = 1.0 + j  # robot2 flies one metre higher
        solve = np.full(39, 3.0 + 4.0 * j)
        runs[name] = Recorded(
            x=x, u=np.full((39, 2), 2.0 + j), solve_ms=solve, iterations=np.full(39, 2 + j)
        )
        write_bag(
            bag, runs[name], namespace=name, writer=writer, conns=conns, offset_ns=100_000 * (j + 1)
        )
    writer.close()

    assert report_main.main([str(bag), "--no-animation"]) == 2
    assert "several state topics" in capsys.readouterr().err

    r = read_run(bag, namespace="/robot2")
    assert r.namespace == "robot2" and r.topics["thrust"] == "/robot2/quad2d/thrust"
    np.testing.assert_array_equal(r.states, runs["robot2"].x)
    assert {m.name for m in r.mpc_diagnostics()} == {"robot2/mpc"}
    assert {m.name for m in r.simulator_diagnostics()} == {"robot2/simulator"}

    out = tmp_path / "robot2_report"
    code = report_main.main(
        [str(bag), "--namespace", "robot2", "--out", str(out), "--no-animation"]
    )
    assert code == 0
    s = RunSummary.read(out / "summary.json")
    assert s.min_py_m == 2.0 and s.thrust_min_N == 3.0
    assert s.solve_time_ms["median"] == 7.0 and s.mpc_ticks == 39
    assert s.budget_ms == 14.0 and s.deadline_misses == 0


def test_a_namespaced_bag_alone_needs_no_option(tmp_path) -> None:
    bag = tmp_path / "ns"
    run = Recorded(
        x=np.zeros((30, STATE_DIM)),
        u=np.full((29, 2), 2.45),
        solve_ms=np.full(29, 2.0),
        iterations=np.ones(29, dtype=int),
    )
    write_bag(bag, run, namespace="robot1")
    s = build_report(bag, animation=False)
    assert s.out_dir == str(bag / "report") and (bag / "report" / "summary.json").is_file()
    assert s.namespace == "robot1" and s.mpc_ticks == 29
    assert s.topics["state"] == "/robot1/quad2d/state"


def test_main_writes_the_animation_and_prints_the_table(tmp_path, capsys) -> None:
    run = simulated_run(steps=30)
    run.resend = ()
    bag = tmp_path / "short"
    write_bag(bag, run)
    out = tmp_path / "short_report"
    code = report_main.main(
        [str(bag), "--out", str(out), "--max-frames", "4", "--thrust-bounds", "0", "12"]
    )
    assert code == 0
    gif = out / "animation.gif"
    assert gif.is_file() and gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    with Image.open(gif) as img:
        assert img.n_frames == 4  # 31 states, stride 8
    printed = capsys.readouterr().out
    s = RunSummary.read(out / "summary.json")
    assert s.thrust_bounds_N == [0.0, 12.0] and s.thrust_bound_violations == 1
    assert "| RMSE (px, py), overall |" in printed and f"{s.rmse_m:.4f} m" in printed
    assert printed.rstrip().endswith(f"report: {out}")


def test_invalid_options_exit_2(tmp_path) -> None:
    with pytest.raises(SystemExit) as exc:
        report_main.main([str(tmp_path), "--thrust-bounds", "5", "1"])
    assert exc.value.code == 2


def test_completeness_names_each_missing_message(tmp_path, sim_run):
    """What a recorder that missed messages leaves: each gap named by topic and steps."""
    run = Recorded(**{**sim_run.__dict__, "counts": {}})
    path = tmp_path / "bag"
    drop = {"state": {30, 31, 32, 200}, "thrust": {40, 41}, "push": {150}, "mpc": {60}}
    write_bag(path, run, drop=drop)
    summary = build_report(path, tmp_path / "report", animation=False)
    c = summary.completeness
    assert c["missing_state_steps"] == [30, 31, 32, 200]
    assert c["commands_recorded"] == 248 and c["commands_published"] == 250
    assert c["skipped_ticks"] == [60, 250]
    assert c["problems"] == [
        "/quad2d/state: 4 of 251 states missing (steps 30-32, 200)",
        "/quad2d/thrust: 248 commands recorded, the MPC published 250 in this run (2 missing)",
        "/diagnostics: 249 of the MPC's 250 tick statuses of this run recorded",
        "/quad2d/thrust: lockstep states not answered by the MPC (steps 60, 250)",
        "/quad2d/disturbance: 1 pushes recorded before the last state, the simulator took 2",
    ]
    md = (tmp_path / "report" / "summary.md").read_text()
    assert "**NO**: /quad2d/state: 4 of 251 states missing" in md
    assert report_main.main([str(path), "--out", str(tmp_path / "r2"), "--no-animation"]) == 0
    code = report_main.main(
        [str(path), "--out", str(tmp_path / "r3"), "--no-animation", "--require-complete"]
    )
    assert code == 1


def test_a_resent_state_that_differs_is_a_conflict(tmp_path, sim_run):
    run = Recorded(**{**sim_run.__dict__, "counts": {}})
    path = tmp_path / "bag"
    write_bag(path, run)
    clean = read_run(path)
    assert clean.duplicate_states == 1 and clean.conflicting_states == 0
    # the same stamp again, with another state: a second simulator on the topic, say
    writer = Writer(tmp_path / "bag2", version=9)
    writer.open()
    conns: dict = {}
    write_bag(tmp_path / "bag2", run, writer=writer, conns=conns)
    conn = conns["/quad2d/state"]
    other = run.x[10] + 1.0
    writer.write(conn, WALL0_NS + 10**12, TS.serialize_cdr(odometry(other, 10 * DT_NS), ODOM))
    writer.close()
    mixed = read_run(tmp_path / "bag2")
    assert mixed.conflicting_states == 1


def test_commands_sent_again_for_a_resent_state_count_as_published(tmp_path, sim_run):
    """A realtime MPC answers a re-sent state 0 with its command again (its
    repeated_answers counter): the bag then holds one command more than the ticks."""
    run = Recorded(**{**sim_run.__dict__, "counts": {}})
    write_bag(tmp_path / "bag", run, sim_mode="realtime", repeated={0})
    summary = build_report(tmp_path / "bag", tmp_path / "report", animation=False)
    c = summary.completeness
    assert c["repeated_answers"] == 1
    assert c["commands_recorded"] == c["commands_published"] == run.u.shape[0] + 1
    assert c["problems"] == []


def test_a_kept_mpc_counts_this_runs_commands_not_its_lifetimes(tmp_path, sim_run):
    """An MPC kept running across simulator runs: its counters include the earlier
    runs; the run's share is the difference of its first and last tick status."""
    run = Recorded(**{**sim_run.__dict__, "counts": {}})
    write_bag(
        tmp_path / "bag",
        run,
        sim_mode="realtime",
        repeated={0},
        ticks_before=715,
        repeats_before=3,
        sim_extra={"run_id": "5e1f00d2a1b3", "max_thrust_writers": 1},
    )
    c = build_report(tmp_path / "bag", tmp_path / "report", animation=False).completeness
    assert c["mpc_ticks_before_run"] == 715 and c["repeated_answers"] == 1
    assert c["commands_recorded"] == c["commands_published"] == run.u.shape[0] + 1
    assert c["simulator_runs"] == ["5e1f00d2a1b3"] and c["thrust_publishers"] is None
    assert c["problems"] == []
    md = (tmp_path / "report" / "summary.md").read_text()
    assert "kept from earlier runs) | 5e1f00d2a1b3; 715 |" in md


@pytest.mark.parametrize(
    ("kind", "problem"),
    [
        (
            "foreign",
            "/quad2d/thrust: 253 commands recorded, the MPC published 250 in this run "
            "(3 more: another publisher on the topic)",
        ),
        ("writers", "/quad2d/thrust: 2 publishers: two controllers on one graph"),
        ("runs", "/diagnostics: 2 simulator runs in one bag (run_id aaaa, bbbb)"),
        (
            "late",
            "/quad2d/state: 10 of 251 states missing (steps 0-9; the recording began "
            "after the run: start the recorder first)",
        ),
    ],
)
def test_a_run_that_is_not_one_mpcs_or_not_whole_says_why(tmp_path, sim_run, kind, problem):
    run = Recorded(**{**sim_run.__dict__, "counts": {}})
    extra = {
        "writers": {"max_thrust_writers": 2, "second_controller": lambda k: k >= 100},
        "runs": {"run_id": lambda k: "aaaa" if k < 100 else "bbbb"},
    }.get(kind, {})
    write_bag(
        tmp_path / "bag",
        run,
        sim_mode="realtime",
        foreign={60, 61, 62} if kind == "foreign" else frozenset(),
        sim_extra=extra,
        drop={"state": set(range(10))} if kind == "late" else None,
    )
    c = check_run(read_run(tmp_path / "bag"), DT_NS / 1e9)  # the report's check, no figures
    assert not c.complete
    assert any(p.startswith(problem) for p in c.problems), c.problems


def test_two_mpcs_statuses_interleave(tmp_path, sim_run):
    """A second MPC with the same name answers every state too: two tick counters."""
    run = Recorded(**{**sim_run.__dict__, "counts": {}})
    writer = Writer(tmp_path / "bag", version=9)
    writer.open()
    conns: dict = {}
    write_bag(tmp_path / "bag", run, writer=writer, conns=conns, sim_mode="realtime")
    second = Recorded(**{**sim_run.__dict__, "counts": {}, "x": run.x[:51], "u": run.u[:50]})
    write_bag(
        tmp_path / "bag", second, writer=writer, conns=conns, offset_ns=5_000, with_state=False
    )
    writer.close()
    c = check_run(read_run(tmp_path / "bag"), DT_NS / 1e9)
    assert c.mpc_statuses_interleaved and c.commands_published is None
    assert any("tick statuses of more than one MPC" in p for p in c.problems), c.problems


@pytest.mark.parametrize(("outage", "problem"), [(24, False), (25, True)])
def test_realtime_skipped_ticks_are_counted_and_an_outage_fails(tmp_path, sim_run, outage, problem):
    """Realtime: states the busy MPC skipped are shown, not an error; 25 in a row (1 s,
    the simulator's error timeout) are an outage.  Lockstep: any unanswered state fails."""
    run = Recorded(**{**sim_run.__dict__, "counts": {}})
    skipped = {7, 8} | set(range(100, 100 + outage))
    write_bag(tmp_path / "rt", run, sim_mode="realtime", skipped=skipped)
    c = build_report(tmp_path / "rt", tmp_path / "r", animation=False).completeness
    assert c["skipped_ticks"] == sorted(skipped | {250})
    assert c["commands_recorded"] == c["commands_published"] == 250 - len(skipped)
    outages = [p for p in c["problems"] if "answered none" in p]
    expected = [f"/quad2d/thrust: the MPC answered none of steps 100-{99 + outage}"]
    assert outages == (expected if problem else [])
    assert not [p for p in c["problems"] if "lockstep" in p]
    write_bag(tmp_path / "ls", Recorded(**{**sim_run.__dict__, "counts": {}}), skipped={7})
    c = build_report(tmp_path / "ls", tmp_path / "r2", animation=False).completeness
    assert "/quad2d/thrust: lockstep states not answered by the MPC (steps 7, 250)" in c["problems"]


def test_late_commands_pair_equal_commands_in_order():
    """Saturated commands repeat the same values tick after tick: each pairs with its
    own tick (in order), a repeat for a re-sent state with the tick before it."""
    from quad2d_mpc.report.summary import late_commands, response_times_ms

    dt, n = 0.04, 6
    u = [(10.0, 0.0)] * 4 + [(2.0, 2.0), (2.5, 2.0)]
    # tick 0's command was sent again for a re-sent state 0: tick 1's status counts it
    ticks = _tick_statuses(u, dt, repeated=[0, 1, 1, 1, 1, 1])
    # commands as recorded: tick 0's, its repeat (state 0 re-sent), ticks 1..5;
    # tick 3's arrives after state 4 (late), every other one within its step
    commands = [u[0], u[0], *u[1:]]
    received = [0.01, 0.02, 0.05, 0.09, 0.165, 0.17, 0.21]
    run = _run_of(n, dt, commands, received, ticks)
    assert late_commands(run, dt) == 1
    # state k arrives at k dt: each tick's command less its state's arrival, no repeat
    expected = [10.0, 10.0, 10.0, 45.0, 10.0, 10.0]
    np.testing.assert_allclose(response_times_ms(run, dt), expected, atol=1e-9)


def test_a_command_recorded_before_its_state_is_not_taken_for_a_repeat():
    """Free fall: zero thrust tick after tick.  The recorder got state 3 a little after
    the command answering it (the MPC got the state first); with no repeat counted in
    the statuses, that command is tick 3's, and every later one keeps its own tick."""
    from quad2d_mpc.report.summary import answered_commands, late_commands, response_times_ms

    dt, n = 0.04, 6
    u = [(0.0, 0.0)] * 5 + [(1.0, 2.0)]
    ticks = _tick_statuses(u, dt, repeated=[0] * n)
    received = [k * dt + 0.004 for k in range(n)]
    state_arrival = np.arange(n) * dt
    state_arrival[3] = received[3] + 0.0001
    run = _run_of(n, dt, u, received, ticks, state_arrival)
    assert [(step, repeat) for step, _, repeat in answered_commands(run, dt)] == [
        (k, False) for k in range(n)
    ]
    assert late_commands(run, dt) == 0
    expected = [4.0, 4.0, 4.0, -0.1, 4.0, 4.0]
    np.testing.assert_allclose(response_times_ms(run, dt), expected, atol=1e-9)


def _tick_statuses(u, dt, repeated):
    from quad2d_mpc.report.bag import DiagnosticRecord

    return [
        DiagnosticRecord(
            k * dt,
            k * dt + 0.01,
            "mpc",
            0,
            "",
            {"step": str(k), "u1": repr(a), "u2": repr(b), "repeated_answers": str(r)},
        )  # fmt: skip
        for k, ((a, b), r) in enumerate(zip(u, repeated))
    ]


def _run_of(n, dt, commands, received, ticks, state_arrival=None):
    from pathlib import Path as FsPath

    from quad2d_mpc.report.bag import Run

    stamps_ns = np.arange(n) * DT_NS
    return Run(
        bag=FsPath("none"),
        storage="",
        namespace="",
        topics={},
        topic_counts={},
        topic_types={},
        stamps_ns=stamps_ns,
        stamps=stamps_ns / 1e9,
        states=np.zeros((n, STATE_DIM)),
        state_receive_times=np.arange(n) * dt if state_arrival is None else state_arrival,
        commands=np.array(commands),
        command_receive_times=np.array(received),
        command_stamps=np.full(len(commands), np.nan),
        push_stamps=np.zeros(0),
        pushes=np.zeros((0, 3)),
        diagnostics=ticks,
    )


def test_tracking_is_measured_against_the_reference_the_mpc_flew(tmp_path, sim_run):
    """A run whose MPC held a hover point: the RMSE is to that point, not to the loop."""
    n = sim_run.x.shape[0]
    hover = np.tile([0.5, 1.0, 0.0], (n + 5, 1))
    write_bag(tmp_path / "bag", sim_run, reference=hover)
    s = build_report(tmp_path / "bag", tmp_path / "out", animation=False)
    d = sim_run.x[:, [PX, PY]] - hover[:n, :2]
    assert s.rmse_m == pytest.approx(float(np.sqrt(np.mean(np.sum(d * d, axis=1)))), rel=1e-12)
    assert s.reference_source.startswith("the MPC's quad2d/reference")
    # without the reference topic: the loop, as before
    write_bag(tmp_path / "loop", sim_run)
    loop = build_report(tmp_path / "loop", tmp_path / "out2", animation=False)
    assert loop.reference_source == "the loop (repeat)" and loop.rmse_m != s.rmse_m
