"""The report of a bag: figures and a summary of a recorded quad2d run (``quad2d-report``).

Reads any rosbag2 recording (MCAP or sqlite3, written by ``ros2 bag record``
or by rosbags) that holds ``quad2d/state`` and whatever else of the graph's
topics were recorded, and writes a report folder:

* ``state_<name>.png`` -- each state against the loop reference, with the
  disturbance instants; ``controls.png`` -- the commands with the bounds;
  ``path.png``; ``solve_time.png`` (per tick, against the budget),
  ``solve_time_hist.png`` and ``sqp_iterations.png`` when the MPC's
  diagnostics were recorded; ``animation.gif`` (and ``.mp4`` with ffmpeg);
* ``cost.png`` -- the MPC's horizon cost per tick with the push instants;
* ``summary.json`` and ``summary.md`` -- tracking errors, thrust range, solve
  times, counters (the ground's touchdowns and crashes among them, from the
  simulator's last diagnostics), message counts, and whether the run is complete
  (:mod:`quad2d_mpc.report.completeness`: every state, command and push the nodes
  sent is in the bag; ``--require-complete`` exits 1 when not).

Only files are read: no rclpy, no ROS graph.  Messages are deserialized by
rosbags into its own dataclasses, whose field names are those of the ROS
messages, so the converters of :mod:`quad2d_msgs_util` read them as they are
(they only access fields).

How the bag is interpreted:

* Topics are matched by suffix (``.../quad2d/state``); with several robots in
  one bag, ``--namespace`` chooses one.  The other topics are taken from the
  same namespace; ``/diagnostics`` is global, and the MPC's statuses are the
  ones whose name ends with ``mpc`` in that namespace (``robot1/mpc``).
* States are ordered by stamp; a re-sent state (same stamp) is kept once.  The
  quaternion only carries theta modulo 2 pi: theta is unwrapped along the
  sequence, and the report shifts the whole sequence by whole turns so that
  its first sample is nearest the reference (as the MPC does after a gap).
* ``dt`` is the median spacing of the state stamps; the step of a state is
  ``round(stamp / dt)`` and its reference is ``loop_reference(step)``.
* A command answers the last state received before it (bag order); it is
  drawn from that state's time, and held until the next one (zero-order hold,
  as the simulator applies it) for the animation.
* The loops of the per-loop RMSE are consecutive chunks of 100 recorded
  states from the first one (:func:`quad2d_mpc.closed_loop.loop_metrics`).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from quad2d_mpc.closed_loop import loop_metrics
from quad2d_mpc.reference import N_WAVE, ReferenceMode, loop_reference, parse_reference_mode
from quad2d_mpc.report import figures  # selects the non-interactive Agg backend
from quad2d_mpc.report.completeness import check_run, step_ranges
from quad2d_msgs_util import (
    NS_PER_S,
    diagnostic_level,
    diagnostic_values,
    msg_to_disturbance,
    msg_to_thrust,
    odometry_to_state,
    time_to_nanoseconds,
    unwrap_to_hint,
)
from quad2d_msgs_util.topics import (
    CLOCK_TOPIC,
    DIAGNOSTICS_TOPIC,
    DIAGNOSTICS_TYPE,
    DISTURBANCE_TOPIC,
    DISTURBANCE_TYPE,
    ODOMETRY_TYPE,
    PLAN_TOPIC,
    REFERENCE_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
    THRUST_TYPE,
)
from quad2d_sim.errors import InvalidInputError, Quad2dError
from quad2d_sim.model import THETA, QuadrotorParams

__all__ = [
    "DiagnosticRecord",
    "MpcTicks",
    "ReportError",
    "Run",
    "build_report",
    "mpc_ticks",
    "plot_solve_histogram",
    "plot_solve_times",
    "plot_costs",
    "plot_sqp_iterations",
    "read_run",
    "summary_markdown",
]

MPC_STATUS_SUFFIX = "mpc"
SIMULATOR_STATUS_SUFFIX = "simulator"

DEFAULT_THRUST_BOUNDS = (0.0, 10.0)  # N, the course's rotor limits


class ReportError(Quad2dError):
    """The bag cannot be reported on (missing, unreadable, no state topic)."""


# --------------------------------------------------------------------------- loading


@dataclass
class DiagnosticRecord:
    """One ``DiagnosticStatus`` of a recorded ``DiagnosticArray``.

    Attributes:
        stamp_s: header stamp of the array, s (sim time for quad2d's nodes).
        receive_time_s: bag time at which the array was recorded, s.
        name: status name, e.g. ``"robot1/mpc"``.
        level: 0 OK, 1 WARN, 2 ERROR, 3 STALE.
        message: the status message.
        values: key -> value strings.
    """

    stamp_s: float
    receive_time_s: float
    name: str
    level: int
    message: str
    values: dict[str, str]

    def number(self, key: str) -> float:
        """``values[key]`` as a float; NaN when absent or not numeric."""
        try:
            return float(self.values[key])
        except (KeyError, ValueError):
            return math.nan


@dataclass
class Run:
    """What a bag holds of one quadrotor's run, as arrays.

    Times are s.  ``stamps`` and ``states`` are sorted by stamp, one row per
    distinct stamp; theta is unwrapped along the sequence from the first
    state's angle wrapped to (-pi, pi].  ``command_stamps`` is the stamp of
    the last state recorded before each command (NaN if none), the state that
    command answers.
    """

    bag: Path
    storage: str  # "mcap", "sqlite3" or "" when unknown
    namespace: str  # "" for the root namespace
    topics: dict[str, str]  # role ("state", "thrust", ...) -> topic name found
    topic_counts: dict[str, int]  # every topic of the bag -> messages
    topic_types: dict[str, str]  # every topic of the bag -> message type
    stamps_ns: np.ndarray  # (T,) header stamps of the states, integer ns (exact)
    stamps: np.ndarray  # (T,) the same in s
    states: np.ndarray  # (T, 6) [px, vx, py, vy, theta, omega]
    state_receive_times: np.ndarray  # (T,) bag times of the first copy of each state
    commands: np.ndarray  # (M, 2) [u1, u2] in N, in the order received
    command_receive_times: np.ndarray  # (M,) bag times
    command_stamps: np.ndarray  # (M,) stamp of the state answered
    push_stamps: np.ndarray  # (P,) stamps of the pushes (the step they apply to), received order
    pushes: np.ndarray  # (P, 3) (dvx, dvy, domega) in m/s, m/s, rad/s
    diagnostics: list[DiagnosticRecord] = field(default_factory=list)
    duplicate_states: int = 0  # messages with an already seen stamp (re-sent states)
    conflicting_states: int = 0  # of those, copies that differ from the first one
    duplicate_pushes: int = 0  # a push again, same stamp and values (re-sent; applied once)
    rejected: dict[str, int] = field(default_factory=dict)  # role -> unreadable messages

    def infer_dt(self) -> float | None:
        """Median spacing of the state stamps, s (None with fewer than two states)."""
        if self.stamps.size < 2:
            return None
        gaps = np.diff(self.stamps_ns)
        return float(np.median(gaps[gaps > 0])) / NS_PER_S

    def steps(self, dt: float) -> np.ndarray:
        """Step index ``round(stamp / dt)`` of every state, shape (T,)."""
        return np.round(self.stamps_ns / (dt * NS_PER_S)).astype(np.int64)

    def _named(self, suffix: str) -> list[DiagnosticRecord]:
        def base_and_ns(name: str) -> tuple[str, str]:
            ns, _, base = name.strip("/").rpartition("/")
            return ns, base

        candidates = [r for r in self.diagnostics if base_and_ns(r.name)[1].endswith(suffix)]
        mine = [r for r in candidates if base_and_ns(r.name)[0] == self.namespace]
        if mine or len({r.name for r in candidates}) != 1:
            return mine
        return candidates  # one such node, under another name space: take it

    def mpc_diagnostics(self) -> list[DiagnosticRecord]:
        """The MPC's statuses (name ending with ``mpc`` in this run's namespace), in order."""
        return self._named(MPC_STATUS_SUFFIX)

    def simulator_diagnostics(self) -> list[DiagnosticRecord]:
        """The simulator's statuses (name ending with ``simulator``), in order."""
        return self._named(SIMULATOR_STATUS_SUFFIX)

    def recorded_model(self) -> dict[str, float]:
        """The simulator's model (``QuadrotorParams`` fields) from its last status
        that carries it (``model.<field>``; run-time changes count); empty for a
        bag without one."""
        for record in reversed(self.simulator_diagnostics()):
            model = {f.name: record.number(f"model.{f.name}") for f in fields(QuadrotorParams)}
            model = {k: v for k, v in model.items() if math.isfinite(v)}
            if model:
                return model
        return {}


def _normalize_topic(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def _namespace_of(topic: str, suffix: str) -> str:
    return topic[: -len(suffix)].strip("/")


def _in_namespace(namespace: str, name: str) -> str:
    return "/" + "/".join(p for p in (namespace.strip("/"), name) if p)


def _resolve_topics(
    topic_types: dict[str, str], namespace: str | None
) -> tuple[str, dict[str, str]]:
    """The namespace and role -> topic name; raises ReportError without a state topic."""
    names = {_normalize_topic(t): t for t in topic_types}
    if namespace is not None:
        namespace = namespace.strip("/")
        wanted = _in_namespace(namespace, STATE_TOPIC)
        if wanted not in names:
            found = sorted(t for t in names if t.endswith("/" + STATE_TOPIC))
            raise ReportError(
                f"the bag has no {wanted} topic"
                + (f" (state topics found: {', '.join(found)})" if found else "")
            )
    else:
        found = sorted(t for t in names if t.endswith("/" + STATE_TOPIC))
        if not found:
            listed = ", ".join(sorted(names)) or "none"
            raise ReportError(f"the bag has no {STATE_TOPIC} topic (topics: {listed})")
        if len(found) > 1:
            raise ReportError(
                f"the bag has several state topics ({', '.join(found)}); "
                "choose one with --namespace"
            )
        namespace = _namespace_of(found[0], "/" + STATE_TOPIC)
    roles = {
        "state": _in_namespace(namespace, STATE_TOPIC),
        "thrust": _in_namespace(namespace, THRUST_TOPIC),
        "disturbance": _in_namespace(namespace, DISTURBANCE_TOPIC),
        "plan": _in_namespace(namespace, PLAN_TOPIC),
        "reference": _in_namespace(namespace, REFERENCE_TOPIC),
        "clock": CLOCK_TOPIC,
    }
    local_diag = _in_namespace(namespace, "diagnostics")
    roles["diagnostics"] = local_diag if local_diag in names else DIAGNOSTICS_TOPIC
    resolved = {role: names[t] for role, t in roles.items() if t in names}
    state_type = topic_types[resolved["state"]]
    if state_type != ODOMETRY_TYPE:
        raise ReportError(f"{resolved['state']} is a {state_type}, expected {ODOMETRY_TYPE}")
    return namespace, resolved


def _storage_of(bag: Path) -> str:
    """The rosbag2 storage identifier of a bag ("mcap", "sqlite3"), "" if unknown."""
    suffixes = {".mcap": "mcap", ".db3": "sqlite3"}
    if bag.is_file():
        return suffixes.get(bag.suffix, "")
    metadata = bag / "metadata.yaml"
    if metadata.is_file():
        found = re.search(r"^\s*storage_identifier:\s*['\"]?([\w-]+)", metadata.read_text(), re.M)
        if found:
            return found.group(1)
    kinds = {suffixes[f.suffix] for f in bag.iterdir() if f.suffix in suffixes}
    return kinds.pop() if len(kinds) == 1 else ""


def read_run(bag_path: str | Path, namespace: str | None = None) -> Run:
    """Load one quadrotor's run from a rosbag2 bag (directory with metadata.yaml).

    Args:
        bag_path: the bag.
        namespace: the robot's namespace (``"robot1"`` for ``/robot1/quad2d/state``);
            None finds the one state topic of the bag.

    Raises:
        ReportError: the bag is missing or unreadable, or has no (or, without
            ``namespace``, several) ``quad2d/state`` topics, or no state in it.
    """
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag_path)
    if not bag.exists():
        raise ReportError(f"no such bag: {bag}")
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except (AnyReaderError, OSError) as exc:
        raise ReportError(f"cannot read {bag}: {exc}") from None
    try:
        topic_types = {name: info.msgtype or "" for name, info in reader.topics.items()}
        topic_counts = {name: int(info.msgcount) for name, info in reader.topics.items()}
        ns, topics = _resolve_topics(topic_types, namespace)
        by_topic = {v: k for k, v in topics.items()}
        wanted_types = {
            "state": ODOMETRY_TYPE,
            "thrust": THRUST_TYPE,
            "disturbance": DISTURBANCE_TYPE,
            "diagnostics": DIAGNOSTICS_TYPE,
        }
        connections = [
            c
            for c in reader.connections
            if by_topic.get(c.topic) in wanted_types
            and c.msgtype == wanted_types[by_topic[c.topic]]
        ]
        raw_states: list[tuple[int, float, np.ndarray]] = []
        commands, command_times, command_stamps = [], [], []
        push_stamps, pushes = [], []
        seen_pushes: set[tuple[int, bytes]] = set()
        duplicate_pushes = 0
        diagnostics: list[DiagnosticRecord] = []
        rejected = {"state": 0, "thrust": 0, "disturbance": 0}
        last_state_stamp = math.nan
        for conn, timestamp, raw in reader.messages(connections=connections):
            role = by_topic[conn.topic]
            receive_s = timestamp / NS_PER_S
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except AnyReaderError as exc:
                raise ReportError(
                    f"cannot deserialize a {conn.msgtype} on {conn.topic}: {exc}"
                ) from None
            try:
                if role == "state":
                    stamp_ns = time_to_nanoseconds(msg.header.stamp)
                    raw_states.append((stamp_ns, receive_s, odometry_to_state(msg)))
                    last_state_stamp = stamp_ns / NS_PER_S
                elif role == "thrust":
                    # The layout is not required: report what was sent.
                    commands.append(msg_to_thrust(msg, require_layout=False))
                    command_times.append(receive_s)
                    command_stamps.append(last_state_stamp)
                elif role == "disturbance":
                    push = msg_to_disturbance(msg)
                    stamp_ns = time_to_nanoseconds(msg.header.stamp)
                    # The disturbance node answers a re-sent lockstep state with
                    # its push again; the simulator takes such a copy once.
                    key = (stamp_ns, push.tobytes())
                    if key in seen_pushes:
                        duplicate_pushes += 1
                    else:
                        seen_pushes.add(key)
                        pushes.append(push)
                        push_stamps.append(stamp_ns / NS_PER_S)
                else:
                    stamp_s = time_to_nanoseconds(msg.header.stamp) / NS_PER_S
                    for status in msg.status:
                        diagnostics.append(
                            DiagnosticRecord(
                                stamp_s,
                                receive_s,
                                status.name,
                                diagnostic_level(status),
                                status.message,
                                diagnostic_values(status),
                            )
                        )
            except InvalidInputError:
                rejected[role] = rejected.get(role, 0) + 1
    finally:
        reader.close()

    if not raw_states:
        raise ReportError(f"{topics['state']} holds no valid state in {bag}")
    # Stable sort by stamp; keep the first copy of a re-sent state.
    raw_states.sort(key=lambda item: item[0])
    kept = [raw_states[0]]
    conflicting = 0
    for item in raw_states[1:]:
        if item[0] != kept[-1][0]:
            kept.append(item)
        elif not np.array_equal(item[2], kept[-1][2]):
            conflicting += 1
    stamps_ns = np.array([stamp for stamp, _, _ in kept], dtype=np.int64)
    states = np.array([s for _, _, s in kept])
    for i in range(1, states.shape[0]):
        states[i, THETA] = unwrap_to_hint(states[i, THETA], states[i - 1, THETA])
    return Run(
        bag=bag,
        storage=_storage_of(bag),
        namespace=ns,
        topics=topics,
        topic_counts=topic_counts,
        topic_types=topic_types,
        stamps_ns=stamps_ns,
        stamps=stamps_ns / NS_PER_S,
        states=states,
        state_receive_times=np.array([t for _, t, _ in kept]),
        commands=np.array(commands, dtype=float).reshape(-1, 2),
        command_receive_times=np.array(command_times, dtype=float),
        command_stamps=np.array(command_stamps, dtype=float),
        push_stamps=np.array(push_stamps, dtype=float),
        pushes=np.array(pushes, dtype=float).reshape(-1, 3),
        diagnostics=diagnostics,
        duplicate_states=len(raw_states) - len(kept),
        conflicting_states=conflicting,
        duplicate_pushes=duplicate_pushes,
        rejected=rejected,
    )


@dataclass
class MpcTicks:
    """The MPC's per-tick diagnostics as arrays (NaN where a key was absent)."""

    time_s: np.ndarray  # step * dt when the step is known, else the record's stamp
    step: np.ndarray
    solve_time_ms: np.ndarray
    sqp_iterations: np.ndarray
    cost: np.ndarray  # the SQP's converged (or last) cost of the horizon problem
    budget_ms: np.ndarray
    last: DiagnosticRecord | None  # the last MPC status with counters


def mpc_ticks(run: Run, dt: float) -> MpcTicks:
    """Per-tick arrays of the MPC statuses that carry a solve time."""
    records = [r for r in run.mpc_diagnostics() if "solve_time_ms" in r.values]
    step = np.array([r.number("step") for r in records])
    stamp = np.array([r.stamp_s for r in records])
    time_s = np.where(np.isfinite(step), step * dt, stamp)
    with_counters = [r for r in run.mpc_diagnostics() if "deadline_misses" in r.values]
    return MpcTicks(
        time_s=time_s,
        step=step,
        solve_time_ms=np.array([r.number("solve_time_ms") for r in records]),
        sqp_iterations=np.array([r.number("sqp_iterations") for r in records]),
        cost=np.array([r.number("cost") for r in records]),
        budget_ms=np.array([r.number("budget_ms") for r in records]),
        last=with_counters[-1] if with_counters else None,
    )


# --------------------------------------------------------------------------- plots


def plot_solve_times(
    t: np.ndarray,
    solve_ms: np.ndarray,
    budget_ms: np.ndarray,
    out_path: Path,
    budget_label: str = "budget",
) -> Path:
    """Solve time per tick against the wall-clock budget (not drawn where it is 0)."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, solve_ms, ".", markersize=3, color="tab:blue", label="solve time")
    budget = np.where(budget_ms > 0, budget_ms, np.nan)
    if np.any(np.isfinite(budget)):
        ax.step(t, budget, where="post", color="tab:red", linewidth=1.0, label=budget_label)
        over = solve_ms > budget
        if np.any(over):
            ax.plot(t[over], solve_ms[over], "x", color="tab:red", label="over budget")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("solve time [ms]")
    ax.set_title("MPC solve time per tick")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.4)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    return figures.save_figure(fig, out_path, dpi=100)


def plot_solve_histogram(solve_ms: np.ndarray, budget_ms: float, out_path: Path) -> Path:
    """Histogram of the solve times, with the median, p99 and budget (if > 0)."""
    values = solve_ms[np.isfinite(solve_ms)]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.hist(values, bins=min(50, max(5, values.size // 5)), color="tab:blue", alpha=0.8)
    if values.size:
        ax.axvline(np.median(values), color="black", linestyle="--", label="median")
        ax.axvline(np.percentile(values, 99), color="tab:orange", linestyle="--", label="p99")
    if budget_ms > 0:
        ax.axvline(budget_ms, color="tab:red", label="budget")
    ax.set_xlabel("solve time [ms]")
    ax.set_ylabel("ticks")
    ax.set_title("MPC solve times")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    return figures.save_figure(fig, out_path, dpi=100)


def plot_sqp_iterations(t: np.ndarray, iterations: np.ndarray, out_path: Path) -> Path:
    """SQP iterations per tick."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.step(t, iterations, where="post", color="tab:blue")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("SQP iterations")
    ax.set_title("SQP iterations per tick")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.4)
    fig.tight_layout()
    return figures.save_figure(fig, out_path, dpi=100)


def plot_costs(
    t: np.ndarray, cost: np.ndarray, out_path: Path, events: np.ndarray | None = None
) -> Path:
    """The MPC's horizon cost per tick (log scale when all positive), with the push instants."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, cost, color="tab:blue", linewidth=1.0, label="horizon cost")
    finite = cost[np.isfinite(cost)]
    if finite.size and np.all(finite > 0.0):
        ax.set_yscale("log")
    figures.draw_events(ax, events)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("cost")
    ax.set_title("MPC cost per tick (the SQP's objective over the horizon)")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    return figures.save_figure(fig, out_path, dpi=100)


# --------------------------------------------------------------------------- report


def _held_commands(run: Run, hover: float) -> np.ndarray:
    """Command in force at each state (zero-order hold of the answers), shape (T, 2)."""
    valid = np.isfinite(run.command_stamps)
    stamps, commands = run.command_stamps[valid], run.commands[valid]
    order = np.argsort(stamps, kind="stable")
    stamps, commands = stamps[order], commands[order]
    held = np.full((run.stamps.size, 2), hover)
    if stamps.size:
        # The last command answering a state at or before each state's stamp.
        idx = np.searchsorted(stamps, run.stamps, side="right") - 1
        held[idx >= 0] = commands[idx[idx >= 0]]
    return held


def _stats(values: np.ndarray) -> dict[str, float | None]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"median": None, "p99": None, "max": None, "mean": None}
    return {
        "median": float(np.median(v)),
        "p99": float(np.percentile(v, 99)),
        "max": float(np.max(v)),
        "mean": float(np.mean(v)),
    }


def _counter(record: DiagnosticRecord | None, key: str) -> int | None:
    if record is None or key not in record.values:
        return None
    value = record.number(key)
    return int(value) if math.isfinite(value) else None


def _flag(record: DiagnosticRecord | None, key: str) -> bool | None:
    if record is None or key not in record.values:
        return None
    return record.values[key] == "True"


def ground_summary(sim_last: DiagnosticRecord | None) -> dict:
    """Touchdowns and crashes from the simulator's last status (None where not recorded:
    no simulator diagnostics, or a simulator from before the ground model)."""
    crashed = _flag(sim_last, "crashed")
    speed = sim_last.number("max_touchdown_speed") if sim_last is not None else math.nan
    return {
        "ground_enabled": _flag(sim_last, "ground.enabled"),
        "touchdowns": _counter(sim_last, "touchdowns"),
        "crashes": _counter(sim_last, "crashes"),
        "crashed": crashed,
        "crash_step": _counter(sim_last, "crash_step") if crashed else None,
        "crash_reason": sim_last.values.get("crash_reason") if crashed else None,
        "stopped_by_crash": _flag(sim_last, "stopped_by_crash"),
        "max_touchdown_speed_mps": speed if math.isfinite(speed) else None,
    }


def build_report(
    bag_path: str | Path,
    out_dir: str | Path | None = None,
    *,
    namespace: str | None = None,
    thrust_bounds: tuple[float, float] | None = None,
    dt: float | None = None,
    reference_mode: str | ReferenceMode = ReferenceMode.REPEAT,
    animation: bool = True,
    max_frames: int = 150,
) -> dict:
    """Write the report of a bag into ``out_dir`` (default ``<bag>/report``); return the summary.

    Args:
        bag_path: the rosbag2 bag.
        out_dir: output folder, created if missing.
        namespace: robot namespace (see :func:`read_run`).
        thrust_bounds: (thrust_min, thrust_max) in N, drawn and checked;
            default: the simulator's, recorded in its diagnostics (``model.*``),
            else (0, 10).
        dt: step, s; default: the simulator's recorded one, else inferred from
            the state stamps (0.04 with one state).
        reference_mode: the loop reference's ``repeat`` or ``hold`` mode.
        animation: write the GIF (and MP4 with ffmpeg).
        max_frames: most frames of the animation.

    Raises:
        ReportError: see :func:`read_run`.
        InvalidParameterError: bad bounds, dt or reference mode.
    """
    run = read_run(bag_path, namespace)
    recorded = run.recorded_model()
    model_source = "simulator diagnostics" if recorded else "defaults (none recorded)"
    dt_source = "option"
    if dt is None and "dt" in recorded:
        dt, dt_source = recorded["dt"], "simulator diagnostics"
    if dt is None:
        dt = run.infer_dt()
        dt_source = "state stamps"
        if dt is None:
            dt, dt_source = QuadrotorParams().dt, "default (one state only)"
    if thrust_bounds is None:
        thrust_bounds = (
            recorded.get("thrust_min", DEFAULT_THRUST_BOUNDS[0]),
            recorded.get("thrust_max", DEFAULT_THRUST_BOUNDS[1]),
        )
    lo, hi = (float(b) for b in thrust_bounds)
    params = QuadrotorParams(**{**recorded, "dt": float(dt), "thrust_min": lo, "thrust_max": hi})
    mode = parse_reference_mode(reference_mode)

    bag = Path(bag_path)
    out = (
        Path(out_dir)
        if out_dir is not None
        else (bag / "report" if bag.is_dir() else bag.with_name(bag.stem + "_report"))
    )
    out.mkdir(parents=True, exist_ok=True)

    steps = run.steps(dt)
    first, last = int(steps[0]), int(steps[-1])
    x_ref = loop_reference(first, last - first + 1, mode)[steps - first]
    x = run.states.copy()
    # The whole sequence by whole turns, its first angle nearest the reference.
    turns = round((unwrap_to_hint(x[0, THETA], x_ref[0, THETA]) - x[0, THETA]) / math.tau)
    x[:, THETA] += math.tau * turns
    t = run.stamps
    events = run.push_stamps if run.push_stamps.size else None

    written: list[Path] = []
    written += figures.plot_states(t, x, x_ref, out, prefix="state", title="run", events=events)
    commands = run.commands
    plotted = np.isfinite(run.command_stamps)
    if np.any(plotted):
        written.append(
            figures.plot_controls(
                run.command_stamps[plotted],
                commands[plotted],
                lo,
                hi,
                out / "controls.png",
                title="rotor thrusts (commands)",
                events=events,
            )
        )
    written.append(figures.plot_path(x, x_ref, out / "path.png", title="path"))

    ticks = mpc_ticks(run, dt)
    check = check_run(run, dt)
    sim_records = run.simulator_diagnostics()
    sim_last = sim_records[-1] if sim_records else None
    sim_mode = sim_last.values.get("mode") if sim_last else None
    lockstep = sim_mode == "lockstep"
    solve = ticks.solve_time_ms
    budget_last = None
    if solve.size:
        finite_budget = ticks.budget_ms[np.isfinite(ticks.budget_ms)]
        budget_last = float(finite_budget[-1]) if finite_budget.size else None
        # A lockstep MPC reports the realtime budget but does not enforce it.
        label = "budget (realtime; not enforced in lockstep)" if lockstep else "budget"
        written.append(
            plot_solve_times(ticks.time_s, solve, ticks.budget_ms, out / "solve_time.png", label)
        )
        written.append(plot_solve_histogram(solve, budget_last or 0.0, out / "solve_time_hist.png"))
        written.append(
            plot_sqp_iterations(ticks.time_s, ticks.sqp_iterations, out / "sqp_iterations.png")
        )
        written.append(plot_costs(ticks.time_s, ticks.cost, out / "cost.png", events))
    if animation:
        written += figures.animate(
            x,
            _held_commands(run, params.hover_thrust),
            params,
            out,
            stem="animation",
            x_ref=x_ref,
            max_frames=max_frames,
        )

    # loop_metrics needs at least one command; without any, the thrust figures are None.
    metrics = loop_metrics(
        x, commands if commands.size else np.full((1, 2), lo), x_ref, (lo, hi), N_WAVE
    )
    if not commands.size:
        metrics.update(thrust_min_N=None, thrust_max_N=None, thrust_bound_violations=0)
    mpc_last = ticks.last
    summary = {
        "bag": str(bag),
        "storage": run.storage,
        "namespace": run.namespace,
        "topics": run.topics,
        "topic_counts": run.topic_counts,
        "topic_types": run.topic_types,
        "states": int(x.shape[0]),
        "duplicate_states": run.duplicate_states,
        "rejected_messages": run.rejected,
        "dt_s": float(dt),
        "dt_source": dt_source,
        "model": asdict(params),
        "model_source": model_source,
        "first_step": first,
        "last_step": last,
        "missing_steps": int(last - first + 1 - np.unique(steps).size),
        "sim_time_start_s": float(t[0]),
        "sim_time_end_s": float(t[-1]),
        "sim_time_span_s": float(t[-1] - t[0]),
        "reference_mode": mode.value,
        "theta_shift_turns": int(turns),
        "rmse_m": metrics["rmse_m"],
        "rmse_per_loop_m": metrics["rmse_per_loop_m"],
        "loop_first_steps": [int(s) for s in steps[0 : x.shape[0] - 1 : N_WAVE]],
        "max_abs_theta_error_rad": metrics["max_abs_theta_error_rad"],
        "final_theta_rad": metrics["final_theta_rad"],
        "min_py_m": metrics["min_py_m"],
        "commands": int(commands.shape[0]),
        "thrust_bounds_N": [lo, hi],
        "thrust_min_N": metrics["thrust_min_N"],
        "thrust_max_N": metrics["thrust_max_N"],
        "thrust_bound_violations": metrics["thrust_bound_violations"],
        "pushes": int(run.pushes.shape[0]),
        "push_times_s": [float(s) for s in run.push_stamps],
        "duplicate_pushes": run.duplicate_pushes,
        # a push stamped k dt lands after the step k -> k+1: one stamped at or
        # after the last state is not in this run's states
        "pushes_after_last_state": int(np.sum(run.push_stamps >= t[-1] - 0.5 * dt)),
        "pushes_applied": _counter(sim_last, "disturbances_applied"),
        "mpc_ticks": int(solve.size),
        "solve_time_ms": _stats(solve),
        "sqp_iterations": _stats(ticks.sqp_iterations),
        "budget_ms": budget_last,
        "deadline_misses": _counter(mpc_last, "deadline_misses"),
        "fallbacks": _counter(mpc_last, "fallbacks"),
        "not_converged": _counter(mpc_last, "not_converged"),
        "mpc_status_levels": _level_counts(run.mpc_diagnostics()),
        "simulator_mode": sim_mode,
        "simulator_last_diagnostics": sim_last.values if sim_last else None,
        "stale_ticks": _counter(sim_last, "stale_ticks"),
        "simulator_last_message": sim_last.message if sim_last else None,
        **ground_summary(sim_last),
        "completeness": asdict(check),
        "complete": check.complete,
        "out_dir": str(out),
    }
    json_path, md_path = out / "summary.json", out / "summary.md"
    written += [json_path, md_path]
    summary["files"] = sorted(p.name for p in written)
    json_path.write_text(json.dumps(summary, indent=2) + "\n")
    md_path.write_text(summary_markdown(summary))
    return summary


def _level_counts(records: list[DiagnosticRecord]) -> dict[str, int]:
    names = ("OK", "WARN", "ERROR", "STALE")
    counts = {n: 0 for n in names}
    for r in records:
        if 0 <= r.level < len(names):
            counts[names[r.level]] += 1
    return counts


def _fmt(value, spec: str = ".4f", unit: str = "") -> str:
    if value is None:
        return "n/a"
    return f"{value:{spec}}{' ' + unit if unit else ''}"


def _skipped_text(c: dict) -> str:
    skipped = c["skipped_ticks"]
    if c["commands_published"] is None:
        return "n/a (no MPC diagnostics)"
    return f"{len(skipped)}" + (f" (steps {step_ranges(skipped)})" if skipped else "")


def _ground_text(s: dict) -> str:
    if s["ground_enabled"] is None:
        return "n/a (not in the simulator's diagnostics)"
    if not s["ground_enabled"]:
        return "off (py may go below the ground: see min py)"
    text = (
        f"on: {s['touchdowns']} touchdowns (fastest {_fmt(s['max_touchdown_speed_mps'], '.3f')} "
        f"m/s), {s['crashes']} crashes"
    )
    if s["crashed"]:
        text += f"; **crashed** at step {s['crash_step']}: {s['crash_reason']}"
        if s["stopped_by_crash"]:
            text += " (the simulator stopped there)"
    return text


def summary_markdown(s: dict) -> str:
    """The summary as a Markdown document (two tables: the run, the topics)."""
    ns = s["namespace"] or "/"
    rows = [
        (
            "states",
            f"{s['states']} (steps {s['first_step']}–{s['last_step']}, "
            f"{s['missing_steps']} missing, {s['duplicate_states']} re-sent)",
        ),
        ("dt", f"{s['dt_s']:g} s ({s['dt_source']})"),
        (
            "sim time",
            f"{s['sim_time_start_s']:.3f} – {s['sim_time_end_s']:.3f} s "
            f"(span {s['sim_time_span_s']:.3f} s)",
        ),
        ("RMSE (px, py), overall", _fmt(s["rmse_m"], unit="m")),
    ]
    for i, (rmse, step) in enumerate(zip(s["rmse_per_loop_m"], s["loop_first_steps"])):
        rows.append((f"RMSE (px, py), loop {i + 1} (from step {step})", _fmt(rmse, unit="m")))
    sol, its = s["solve_time_ms"], s["sqp_iterations"]
    rows += [
        ("max \\|θ − θ_ref\\|", _fmt(s["max_abs_theta_error_rad"], unit="rad")),
        ("final θ", _fmt(s["final_theta_rad"], unit="rad")),
        ("min py", _fmt(s["min_py_m"], unit="m")),
        ("ground: touchdowns, crashes", _ground_text(s)),
        ("commands", str(s["commands"])),
        (
            "thrust range",
            f"[{_fmt(s['thrust_min_N'])}, {_fmt(s['thrust_max_N'])}] N "
            f"(bounds [{s['thrust_bounds_N'][0]:g}, {s['thrust_bounds_N'][1]:g}] N)",
        ),
        ("thrust bound violations", str(s["thrust_bound_violations"])),
        (
            "pushes (applied by the simulator; stamped at/after the last state)",
            f"{s['pushes']} ({_fmt(s['pushes_applied'], 'd')}; {s['pushes_after_last_state']})",
        ),
        ("MPC ticks", str(s["mpc_ticks"])),
        (
            "solve time median / p99 / max",
            f"{_fmt(sol['median'], '.3f')} / "
            f"{_fmt(sol['p99'], '.3f')} / {_fmt(sol['max'], '.3f')} ms",
        ),
        ("budget", _fmt(s["budget_ms"], ".3f", "ms")),
        ("simulator mode", s["simulator_mode"] or "n/a"),
        ("SQP iterations median / max", f"{_fmt(its['median'], 'g')} / {_fmt(its['max'], 'g')}"),
        ("deadline misses", _fmt(s["deadline_misses"], "d")),
        ("fallbacks", _fmt(s["fallbacks"], "d")),
        ("not converged", _fmt(s["not_converged"], "d")),
        ("stale ticks (simulator stepped without a fresh command)", _fmt(s["stale_ticks"], "d")),
        ("skipped ticks (states the MPC did not answer)", _skipped_text(s["completeness"])),
        (
            "complete",
            "yes" if s["complete"] else "**NO**: " + "; ".join(s["completeness"]["problems"]),
        ),
    ]
    lines = [
        "# quad2d run report",
        "",
        f"Bag `{s['bag']}` ({s['storage'] or 'unknown storage'}), namespace `{ns}`, "
        f"reference `{s['reference_mode']}`.",
        "",
        "| quantity | value |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in rows),
        "",
        "| topic | type | messages |",
        "|---|---|---|",
        *(
            f"| `{topic}` | `{s['topic_types'].get(topic, '')}` | {count} |"
            for topic, count in sorted(s["topic_counts"].items())
        ),
        "",
    ]
    return "\n".join(lines)
