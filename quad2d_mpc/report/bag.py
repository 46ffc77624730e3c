"""A rosbag2 bag of a quad2d run, read into arrays (no rclpy, no ROS graph).

Reads any rosbag2 recording (MCAP or sqlite3, written by ``ros2 bag record``
or by rosbags) that holds ``quad2d/state`` and whatever else of the graph's
topics were recorded.  Messages are deserialized by rosbags into its own
dataclasses, whose field names are those of the ROS messages, so the
converters of :mod:`quad2d_msgs_util` read them as they are (they only access
fields).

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

import math
import re
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from quad2d_msgs_util import (
    NS_PER_S,
    diagnostic_level,
    diagnostic_values,
    msg_to_disturbance,
    msg_to_thrust,
    odometry_to_state,
    path_to_states,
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
    PATH_TYPE,
    PLAN_TOPIC,
    REFERENCE_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
    THRUST_TYPE,
)
from quad2d_sim.errors import InvalidInputError, Quad2dError
from quad2d_sim.model import PX, PY, THETA, QuadrotorParams

__all__ = ["DiagnosticRecord", "MpcTicks", "ReportError", "Run", "mpc_ticks", "read_run"]

MPC_STATUS_SUFFIX = "mpc"
SIMULATOR_STATUS_SUFFIX = "simulator"
RECORDER_STATUS_SUFFIX = "quad2d_recorder"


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
    # the MPC's reference windows (quad2d/reference): per message, the poses' stamps (W,)
    # in s and their (px, py, theta) (W, 3)
    reference_windows: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def recorded_reference(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The reference the MPC flew at each state: (``covered`` (T,) bool, ``xr`` (T, 6)
        with px, py, theta where covered, zeros else).

        Each window gives the reference from its tick's step on; a later window
        overrides what an earlier one said of the same steps (the reference the tick
        of that step was solved with)."""
        steps = np.rint(self.stamps / dt).astype(np.int64)
        at: dict[int, np.ndarray] = {}
        for times, poses in sorted(self.reference_windows, key=lambda w: w[0][0]):
            for step, pose in zip(np.rint(times / dt).astype(np.int64), poses):
                at[int(step)] = pose
        covered = np.array([int(k) in at for k in steps], dtype=bool)
        xr = np.zeros((steps.size, 6))
        for i in np.flatnonzero(covered):
            xr[i, [PX, PY, THETA]] = at[int(steps[i])]
        return covered, xr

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

    def recorder_diagnostics(self) -> list[DiagnosticRecord]:
        """The quad2d recorder's statuses (matched publishers and messages per topic)."""
        return self._named(RECORDER_STATUS_SUFFIX)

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
            "reference": PATH_TYPE,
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
        rejected = {"state": 0, "thrust": 0, "disturbance": 0, "reference": 0}
        reference_windows: list[tuple[np.ndarray, np.ndarray]] = []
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
                elif role == "reference":
                    times, px, py, theta = path_to_states(msg)
                    if times.size:
                        reference_windows.append((times, np.column_stack([px, py, theta])))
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
        reference_windows=reference_windows,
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
    prepare_time_ms: np.ndarray  # the solve ahead a tick started from (0: none)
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
        prepare_time_ms=np.array([r.number("prepare_time_ms") for r in records]),
        last=with_counters[-1] if with_counters else None,
    )
