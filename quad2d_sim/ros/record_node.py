"""``quad2d-record``: write the quad2d topics into a rosbag2 bag (MCAP or sqlite3).

Usage::

    quad2d-record [-o OUT_DIR] [--storage mcap|sqlite3] [--duration S]
                  [--max-messages N] [topics ...] [--ros-args ...]

The bag is a real rosbag2 bag, format version 9, that Jazzy's ``ros2 bag
info/play`` and ``rosbags`` read; ``OUT_DIR`` (default
``rosbag2_YYYY_MM_DD-HH_MM_SS``) is the bag folder and must not exist yet.

Choices, and why:

- **Which topics.** The ones named on the command line (resolved against the
  node's namespace and remappings, so ``quad2d/state`` with
  ``--ros-args -r __ns:=/robot1`` is ``/robot1/quad2d/state``).  Without
  names: every topic under the node's namespace whose name contains
  ``quad2d/``, plus ``/clock`` and ``/diagnostics``.
- **When.** The stack's own topics (``quad2d_msgs_util.topics``) are
  subscribed at start, with their known types and the QoS their publishers
  use, so the recorder listens before the first message is published: a
  publisher that starts later matches a reader that is already there.  Other
  topics are subscribed once the graph shows a publisher (re-checked every
  0.5 s of wall clock), with the type that publisher announces
  (``get_publishers_info_by_topic``).  Subscriptions are ``raw=True``: the
  serialized CDR bytes go into the bag as received, never deserialized.
- **Status.** Every second, and whenever a count of matched publishers
  changes, the recorder publishes its status on ``/diagnostics`` (name
  ``quad2d_recorder``): ``publishers <topic>`` (matched publishers of its
  subscription, the reader's side of the match) and ``messages <topic>`` for
  every recorded topic.  ``quad2d-demo`` starts the simulator only once the
  recorder has matched the other nodes' writers.
- **Message definition and type hash** (what ``ros2 bag`` needs to play a
  topic) come from rosbags' Jazzy typestore
  (``get_typestore(Stores.ROS2_JAZZY)``: ``generate_msgdef`` gives the
  ``ros2msg`` text with its dependencies, ``hash_rihs01`` the RIHS01 hash).
  The hash is compared with the one the publisher announces; a mismatch is
  logged.  A type the typestore does not know is not recorded (logged once).
- **QoS.** Keep-last, depth 1000 (20 s of states at the simulator's 25 Hz,
  far more than the publishers' own depth of 50), so a slow disk never makes
  the recorder drop what it was sent.  Reliability and durability copy what
  the publishers offer: reliable when every publisher is reliable (all the
  simulator's topics are), best-effort as soon as one is best-effort (a
  reliable subscription would not match it); transient-local when every
  publisher is transient-local, volatile otherwise.  The publishers' profiles
  are stored as the topic's ``offered_qos_profiles``, as ``ros2 bag`` does (for a
  topic subscribed at start: the profile our nodes publish it with).  A
  publisher that appears later with an incompatible profile is logged.
- **Timestamps.** Each message is stamped with its receive time, in ns: the
  middleware's (rmw) receive time of the sample, on the wall clock, so the bag
  keeps the order in which messages arrived even while the executor is busy;
  with ``-p use_sim_time:=true`` the node's ROS clock (sim time) when the
  callback runs.
- **Stopping.** SIGINT or SIGTERM (the handlers only set a flag, so a message
  is never half written), ``--duration`` seconds of wall time after the start,
  or ``--max-messages`` messages in total.  Messages are written as they come
  and the writer is always closed, so a stopped bag is complete and readable.
  A second signal interrupts at once (the writer is still closed).  A summary
  (per-topic counts, bag path) is printed at exit; the exit status is 0 on a
  clean stop, 2 on invalid options.
- **Joining late.** A simulator run starts at sim time 0; when the first state
  recorded on a ``quad2d/state`` topic is stamped later, the recorder joined
  after the run began: it logs a warning at once and its summary says so (the
  start is not in the bag; start the recorder before the simulator).  A state
  stamp going back (a restarted simulator) is a new run in the same bag, and
  the summary counts the runs (the report checks one run per bag).
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
import time
from collections.abc import Iterable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import rclpy
import rclpy.exceptions
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSCompatibility,
    QoSProfile,
    ReliabilityPolicy,
    qos_check_compatible,
)
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from rclpy.validate_topic_name import validate_topic_name
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore

from quad2d_msgs_util import (
    LEVEL_OK,
    NS_PER_S,
    diagnostic_array,
    diagnostic_status,
    time_to_nanoseconds,
)
from quad2d_msgs_util.topics import CONTROL_TOPICS, STATE_TOPIC, TOPIC_TYPES, our_topic
from quad2d_sim.errors import InvalidParameterError, Quad2dError
from quad2d_sim.ros.common import (
    CLOCK_TOPIC,
    CONTROL_QOS,
    DEFAULT_QOS,
    DIAGNOSTICS_TOPIC,
    SignalFlag,
    warn_unknown_parameters,
)

RECORD_DEPTH = 1000
DISCOVERY_PERIOD = 0.5  # s, wall clock
STATUS_CHECK_PERIOD = 0.1  # s, wall clock: how soon a new match is reported
STATUS_PERIOD = 1.0  # s, wall clock: the status also goes out this often
QUAD2D_MARK = "quad2d/"
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}

_typestore = None


def typestore():
    """rosbags' Jazzy typestore (built once)."""
    global _typestore
    if _typestore is None:
        _typestore = get_typestore(Stores.ROS2_JAZZY)
    return _typestore


class RecorderError(Quad2dError):
    """The recorder cannot start (e.g. the bag folder exists already)."""


def default_bag_name() -> str:
    return datetime.now().strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


def subscription_qos(offered: Sequence[QoSProfile], depth: int = RECORD_DEPTH) -> QoSProfile:
    """The profile that matches every offered one and loses nothing they deliver."""
    reliable = bool(offered) and all(
        ReliabilityPolicy(q.reliability) == ReliabilityPolicy.RELIABLE for q in offered
    )
    latched = bool(offered) and all(
        DurabilityPolicy(q.durability) == DurabilityPolicy.TRANSIENT_LOCAL for q in offered
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _bag_time(duration: Any) -> QosTime:
    ns = int(duration.nanoseconds)
    return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _enum_by_name(target: Any, source_enum: Any, value: Any) -> Any:
    try:
        return target[source_enum(value).name]
    except (KeyError, ValueError):
        return target["UNKNOWN"]


def bag_qos(q: QoSProfile) -> Qos:
    """An rclpy profile as rosbags writes it into ``offered_qos_profiles``."""
    return Qos(
        history=_enum_by_name(QosHistory, HistoryPolicy, q.history),
        depth=int(q.depth),
        reliability=_enum_by_name(QosReliability, ReliabilityPolicy, q.reliability),
        durability=_enum_by_name(QosDurability, DurabilityPolicy, q.durability),
        deadline=_bag_time(q.deadline),
        lifespan=_bag_time(q.lifespan),
        liveliness=_enum_by_name(QosLiveliness, LivelinessPolicy, q.liveliness),
        liveliness_lease_duration=_bag_time(q.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions),
    )


class StateSpan:
    """The header stamps seen on one state topic: where the recording starts, and the
    simulator runs in it (a stamp going back is a restarted simulator)."""

    def __init__(self):
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.runs = 0

    def add(self, stamp_ns: int) -> bool:
        """Take one state's stamp; True when it begins a run (the first, or after a restart)."""
        new_run = self.last_ns is None or stamp_ns < self.last_ns
        if self.first_ns is None:
            self.first_ns = stamp_ns
        self.runs += int(new_run)
        self.last_ns = stamp_ns
        return new_run

    @property
    def joined_late(self) -> bool:
        return self.first_ns is not None and self.first_ns > 0


def message_class(msgtype: str) -> type:
    """The Python class of ``pkg/msg/Name`` (needed for the type support, even raw)."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        raise ImportError(f"not a message type name: {msgtype!r}")
    pkg, kind, name = parts
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


class RecorderNode(Node):
    """Subscribes raw to the wanted topics and writes every message into one bag.

    ``message_counts`` maps each recorded topic (fully qualified) to the
    number of messages written so far; ``total`` is their sum.  Call
    :meth:`close` (``destroy_node`` does) to finish the bag.
    """

    def __init__(
        self,
        out_dir: str | Path,
        *,
        topics: Iterable[str] | None = None,
        storage: str = "mcap",
        duration: float | None = None,
        max_messages: int | None = None,
        depth: int = RECORD_DEPTH,
        discovery_period: float = DISCOVERY_PERIOD,
        node_name: str = "quad2d_recorder",
        publish_status: bool = True,
        **kwargs: Any,
    ):
        if storage not in STORAGES:
            raise RecorderError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
        self.bag_path = Path(out_dir).absolute()
        if self.bag_path.exists():
            raise RecorderError(f"{self.bag_path} exists already, not overwriting")
        super().__init__(node_name, **kwargs)
        self.storage = storage
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        self.duration = duration
        self.max_messages = max_messages
        self.depth = depth
        self._explicit = None
        if topics is not None:
            for t in topics:
                validate_topic_name(t)
            self._explicit = [self.resolve_topic_name(t) for t in topics]
        self._namespace_prefix = self.get_namespace().rstrip("/") + "/"
        self.message_counts: dict[str, int] = {}
        self.state_spans: dict[str, StateSpan] = {}  # state topic -> its stamps
        self.topic_types: dict[str, str] = {}
        self.total = 0
        self.stop_requested = False
        self._subscriptions_by_topic: dict[str, Any] = {}
        self._sub_qos: dict[str, QoSProfile] = {}
        self._warned: set[tuple[str, str]] = set()
        self._writer: Writer | None = Writer(
            self.bag_path, version=9, storage_plugin=STORAGES[storage]
        )
        self._writer.open()
        self._started = time.monotonic()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._discovery_timer = self.create_timer(discovery_period, self.discover, clock=steady)
        self._status_sent: tuple[dict[str, int], float] = ({}, -math.inf)
        self._status_timer = None
        if publish_status:
            self._status_pub = self.create_publisher(
                DiagnosticArray, DIAGNOSTICS_TOPIC, DEFAULT_QOS
            )
            self._status_timer = self.create_timer(
                STATUS_CHECK_PERIOD, self._publish_status, clock=steady
            )
        self._subscribe_known()
        self.discover()

    # --- state ---------------------------------------------------------------

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self._started

    @property
    def done(self) -> bool:
        """True once a stop was requested or a limit reached (nothing more is written)."""
        if self.stop_requested or self._writer is None:
            return True
        if self.max_messages is not None and self.total >= self.max_messages:
            return True
        return self.duration is not None and self.elapsed >= self.duration

    def wanted(self, name: str) -> bool:
        if self._explicit is not None:
            return name in self._explicit
        if name in (CLOCK_TOPIC, DIAGNOSTICS_TOPIC):
            return True
        return name.startswith(self._namespace_prefix) and QUAD2D_MARK in name

    # --- discovery -------------------------------------------------------------

    def _warn_once(self, topic: str, what: str, text: str) -> None:
        if (topic, what) not in self._warned:
            self._warned.add((topic, what))
            self.get_logger().warning(text)

    def _subscribe_known(self) -> None:
        """Subscribe at once to the wanted topics of ours, with their known types."""
        if self._explicit is not None:
            names = self._explicit
        else:
            names = [self.resolve_topic_name(t) for t in TOPIC_TYPES]
        for name in names:
            ours = our_topic(name)
            if ours is not None and self.wanted(name) and name not in self._subscriptions_by_topic:
                qos = CONTROL_QOS if ours in CONTROL_TOPICS else DEFAULT_QOS
                self._subscribe(name, TOPIC_TYPES[ours], [qos])

    def matched_publishers(self) -> dict[str, int]:
        """Per recorded topic, the publishers its subscription has matched."""
        return {n: s.get_publisher_count() for n, s in self._subscriptions_by_topic.items()}

    def _publish_status(self) -> None:
        if self.done:
            return
        matched = self.matched_publishers()
        last, sent_at = self._status_sent
        now = time.monotonic()
        if matched == last and now - sent_at < STATUS_PERIOD:
            return
        self._status_sent = (matched, now)
        values: dict[str, Any] = {f"publishers {n}": c for n, c in sorted(matched.items())}
        values.update({f"messages {n}": c for n, c in sorted(self.message_counts.items())})
        name = f"{self.get_namespace().rstrip('/')}/{self.get_name()}".lstrip("/")
        status = diagnostic_status(name, LEVEL_OK, "recording", values, hardware_id="quad2d")
        stamp = self.get_clock().now().nanoseconds * 1e-9
        self._status_pub.publish(diagnostic_array([status], stamp))

    def discover(self) -> None:
        """Subscribe to every wanted topic that has a publisher and is not recorded yet."""
        if self.done:
            return
        for name, _types in self.get_topic_names_and_types():
            if not self.wanted(name):
                continue
            publishers = self.get_publishers_info_by_topic(name)
            if name in self._subscriptions_by_topic:
                self._check_late_publishers(name, publishers)
            elif publishers:
                self._subscribe_discovered(name, publishers)

    def _subscribe_discovered(self, name: str, publishers: Sequence[Any]) -> None:
        msgtype = publishers[0].topic_type
        others = sorted({p.topic_type for p in publishers} - {msgtype})
        if others:
            self._warn_once(
                name, "types", f"{name}: several types published, recording {msgtype} only"
            )
        publishers = [p for p in publishers if p.topic_type == msgtype]
        self._subscribe(name, msgtype, [p.qos_profile for p in publishers])

    def _subscribe(self, name: str, msgtype: str, offered: Sequence[QoSProfile]) -> None:
        """Record ``name`` as ``msgtype``, matching the ``offered`` publisher profiles.

        The bag gets the topic with its first message (a topic never published
        stays out of it, as with ``ros2 bag record``)."""
        store = typestore()
        if msgtype not in store.types:
            self._warn_once(name, "unknown", f"{name}: type {msgtype} unknown, not recorded")
            return
        try:
            cls = message_class(msgtype)
        except (ImportError, AttributeError):
            self._warn_once(name, "import", f"{name}: cannot import {msgtype}, not recorded")
            return
        qos = subscription_qos(offered, self.depth)
        self.topic_types[name] = msgtype
        self._sub_qos[name] = qos
        self._subscriptions_by_topic[name] = self.create_subscription(
            cls, name, self._callback(name, offered), qos, raw=True
        )
        self.get_logger().info(
            f"recording {name} ({msgtype}, {ReliabilityPolicy(qos.reliability).name.lower()}, "
            f"{DurabilityPolicy(qos.durability).name.lower()}, depth {qos.depth})"
        )

    def _check_late_publishers(self, name: str, publishers: Sequence[Any]) -> None:
        qos = self._sub_qos[name]
        for p in publishers:
            if p.topic_type != self.topic_types[name]:
                self._warn_once(name, "types", f"{name}: ignoring publisher of {p.topic_type}")
                continue
            compat, reason = qos_check_compatible(p.qos_profile, qos)
            if compat == QoSCompatibility.ERROR:
                self._warn_once(
                    name, "qos", f"{name}: a publisher's QoS does not match ours: {reason}"
                )

    def _add_connection(self, name: str, assumed: Sequence[QoSProfile]) -> Any:
        """The bag's connection for ``name``, with the definition, hash and the profiles
        its publishers offer now (``assumed`` if the graph shows none of them)."""
        msgtype = self.topic_types[name]
        store = typestore()
        msgdef, _ = store.generate_msgdef(msgtype, ros_version=2)
        rihs01 = store.hash_rihs01(msgtype)
        publishers = [p for p in self.get_publishers_info_by_topic(name) if p.topic_type == msgtype]
        announced = {str(p.topic_type_hash) for p in publishers} - {""}
        if announced and announced != {rihs01}:
            self._warn_once(
                name,
                "hash",
                f"{name}: publisher type hash {sorted(announced)} differs from the "
                f"typestore's {rihs01} for {msgtype}; the bag's definition may not match",
            )
        offered = [p.qos_profile for p in publishers] or list(assumed)
        assert self._writer is not None
        return self._writer.add_connection(
            name,
            msgtype,
            msgdef=msgdef,
            rihs01=rihs01,
            offered_qos_profiles=[bag_qos(q) for q in offered],
        )

    def _callback(self, name: str, offered: Sequence[QoSProfile]):
        connection = None

        def on_message(data: bytes, info) -> None:
            nonlocal connection
            if self.done:
                return
            # The middleware's receive time, not the callback's: an executor busy
            # with another topic would otherwise reorder what arrived in order.
            received = info.get("received_timestamp", 0) if not self._sim_time else 0
            stamp = received or self.get_clock().now().nanoseconds
            if connection is None:
                connection = self._add_connection(name, offered)
                self.message_counts[name] = 0
            self._writer.write(connection, stamp, data)
            self.message_counts[name] += 1
            self.total += 1
            if is_state:
                self._on_state_stamp(name, data)

        is_state = (
            our_topic(name) == STATE_TOPIC and self.topic_types[name] == TOPIC_TYPES[STATE_TOPIC]
        )
        return on_message

    def _on_state_stamp(self, name: str, data: bytes) -> None:
        span = self.state_spans.setdefault(name, StateSpan())
        stamp_ns = time_to_nanoseconds(deserialize_message(data, Odometry).header.stamp)
        first = span.first_ns is None
        if span.add(stamp_ns) and first and span.joined_late:
            self.get_logger().warning(
                f"joined late: the first state on {name} is stamped {stamp_ns / NS_PER_S:.3f} s; "
                "the run's start is not in this bag (start the recorder before the simulator)"
            )

    # --- closing ---------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._writer is None

    def close(self) -> None:
        """Stop recording and finish the bag (metadata.yaml, indices).  Idempotent."""
        if self._writer is None:
            return
        self.stop_requested = True
        writer, self._writer = self._writer, None
        try:
            for sub in self._subscriptions_by_topic.values():
                self.destroy_subscription(sub)
            self._subscriptions_by_topic.clear()
            self.destroy_timer(self._discovery_timer)
            if self._status_timer is not None:
                self.destroy_timer(self._status_timer)
        finally:
            writer.close()

    def destroy_node(self) -> None:
        try:
            self.close()
        finally:
            super().destroy_node()

    def summary(self) -> str:
        lines = [
            f"quad2d-record: {self.total} messages on {len(self.message_counts)} topics "
            f"in {self.bag_path} ({self.storage}, {self.elapsed:.1f} s)"
        ]
        width = max((len(t) for t in self.message_counts), default=0)
        for topic in sorted(self.message_counts):
            lines.append(
                f"  {topic:<{width}}  {self.message_counts[topic]:>8}  {self.topic_types[topic]}"
            )
        for topic in self._explicit or ():
            if topic not in self.message_counts:
                lines.append(f"  {topic:<{width}}  {'-':>8}  (never published)")
        for topic, span in sorted(self.state_spans.items()):
            if span.joined_late:
                lines.append(
                    f"  joined late: the first state on {topic} is stamped "
                    f"{span.first_ns / NS_PER_S:.3f} s, not 0: the run's start is not in "
                    "this bag (start the recorder before the simulator)"
                )
            if span.runs > 1:
                lines.append(
                    f"  {span.runs} simulator runs on {topic} (its stamps went back "
                    f"{span.runs - 1} time(s)): a report checks one run; record each in its "
                    "own bag"
                )
        return "\n".join(lines)


# --- command line --------------------------------------------------------------


def _positive(kind: type):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="quad2d-record",
        description="Record quad2d topics (serialized, as received) into a rosbag2 bag.",
        epilog="ROS arguments go after --ros-args, e.g. --ros-args -r __ns:=/robot1.",
    )
    p.add_argument(
        "-o", "--output", metavar="OUT_DIR", help="bag folder to create (must not exist)"
    )
    p.add_argument("--storage", choices=sorted(STORAGES), default="mcap")
    p.add_argument("--duration", type=_positive(float), metavar="S", help="stop after S s")
    p.add_argument("--max-messages", type=_positive(int), metavar="N", help="stop after N messages")
    p.add_argument("--no-status", action="store_true", help="publish no status on /diagnostics")
    p.add_argument(
        "topics",
        nargs="*",
        help="topics to record (default: quad2d/* of the namespace, /clock, /diagnostics)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    full = ["quad2d-record", *argv]
    opts = build_parser().parse_args(remove_ros_args(full)[1:])
    flag = SignalFlag()
    flag.install()
    # rclpy's own handlers would shut the context down (or raise) in the middle
    # of a write; ours only set a flag.
    rclpy.init(args=full, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = 0
    try:
        node = RecorderNode(
            opts.output or default_bag_name(),
            topics=opts.topics or None,
            storage=opts.storage,
            duration=opts.duration,
            max_messages=opts.max_messages,
            publish_status=not opts.no_status,
        )
        warn_unknown_parameters(node)  # it declares none: any -p is a mistake
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while flag.received is None and not node.done:
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (
        RecorderError,
        WriterError,
        InvalidParameterError,
        rclpy.exceptions.InvalidTopicNameException,
        rclpy.exceptions.ParameterException,
        rclpy.exceptions.InvalidParameterTypeException,
    ) as exc:
        print(f"quad2d-record: refusing to start: {exc}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            try:
                node.close()
            finally:
                print(node.summary(), flush=True)
                node.destroy_node()
        rclpy.try_shutdown()
        flag.restore()
    return code


if __name__ == "__main__":
    sys.exit(main())
