"""``quad2d-record`` over real DDS into real bags, read back with rosbags and mcap.

Isolated domains, localhost discovery only; no mocks.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

pytestmark = pytest.mark.dds  # real DDS or processes: `make test-fast` skips these

pytest.importorskip("rclpy")
pytest.importorskip("rosbags")

from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from quad2d_msgs_util import diagnostic_values  # noqa: E402
from quad2d_sim.ros.common import (  # noqa: E402
    CLOCK_TOPIC,
    CONTROL_QOS,
    DEFAULT_QOS,
    DIAGNOSTICS_TOPIC,
    STATE_TOPIC,
    THRUST_TOPIC,
)
from quad2d_sim.ros.processes import NodeProcess, ros_env  # noqa: E402
from quad2d_sim.ros.record_node import RecorderNode  # noqa: E402
from tests.ros_helpers import fresh_domain_id, ros_context, spin_until  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NS = "/robot1"
SENT = {f"{NS}/{STATE_TOPIC}": 80, f"{NS}/{THRUST_TOPIC}": 60, CLOCK_TOPIC: 40}
TYPES = {
    f"{NS}/{STATE_TOPIC}": "nav_msgs/msg/Odometry",
    f"{NS}/{THRUST_TOPIC}": "std_msgs/msg/Float64MultiArray",
    CLOCK_TOPIC: "rosgraph_msgs/msg/Clock",
}


def odometry(i: int) -> Odometry:
    msg = Odometry()
    msg.header.stamp = Time(sec=i, nanosec=40_000_000)
    msg.header.frame_id = "world"
    msg.child_frame_id = "quad2d/base_link"
    msg.pose.pose.position.x = 0.25 * i
    msg.pose.pose.position.y = 1.0 + 0.5 * i
    msg.pose.pose.orientation.z = 0.125
    msg.twist.twist.linear.x = -0.5 * i
    msg.twist.twist.angular.z = 2.0 + i
    return msg


def thrust(i: int) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="rotor", size=2, stride=2)]
    msg.data = [0.5 * i, 10.0 - 0.125 * i]
    return msg


def clock(i: int) -> Clock:
    return Clock(clock=Time(sec=i // 25, nanosec=(i % 25) * 40_000_000))


def check_odometry(msg, i: int) -> None:
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (i, 40_000_000)
    assert msg.header.frame_id == "world"
    assert msg.child_frame_id == "quad2d/base_link"
    assert msg.pose.pose.position.x == 0.25 * i
    assert msg.pose.pose.position.y == 1.0 + 0.5 * i
    assert msg.pose.pose.orientation.z == 0.125
    assert msg.twist.twist.linear.x == -0.5 * i
    assert msg.twist.twist.angular.z == 2.0 + i


def record_in_process(bag: Path, storage: str, topics=None, max_messages=None):
    """Recorder and talker on one executor; returns (counts, talker's type hashes, done)."""
    with ros_context() as ctx:
        # The recorder starts first: the talker's topics appear later and
        # must be picked up by the periodic re-check.
        recorder = RecorderNode(
            bag,
            storage=storage,
            topics=topics,
            max_messages=max_messages,
            discovery_period=0.1,
            publish_status=False,
            namespace=NS,
            context=ctx,
        )
        talker = Node("talker", namespace=NS, context=ctx)
        pubs = {
            f"{NS}/{STATE_TOPIC}": (
                talker.create_publisher(Odometry, STATE_TOPIC, CONTROL_QOS),
                odometry,
            ),
            f"{NS}/{THRUST_TOPIC}": (
                talker.create_publisher(Float64MultiArray, THRUST_TOPIC, CONTROL_QOS),
                thrust,
            ),
            CLOCK_TOPIC: (talker.create_publisher(Clock, CLOCK_TOPIC, CONTROL_QOS), clock),
        }
        # outside the recorder's namespace: not recorded by default
        stray = talker.create_publisher(Odometry, "/elsewhere/quad2d/state", DEFAULT_QOS)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(recorder)
        executor.add_node(talker)
        try:
            assert spin_until(
                executor,
                lambda: all(p.get_subscription_count() >= 1 for p, _ in pubs.values()),
                20.0,
            ), f"the recorder did not subscribe: {recorder.message_counts}"
            hashes = {
                topic: str(talker.get_publishers_info_by_topic(topic)[0].topic_type_hash)
                for topic in pubs
            }
            for i in range(max(SENT.values())):
                for topic, (pub, make) in pubs.items():
                    if i < SENT[topic]:
                        pub.publish(make(i))
                stray.publish(odometry(i))
                executor.spin_once(timeout_sec=0.0)
            expected = sum(SENT.values()) if max_messages is None else max_messages
            assert spin_until(executor, lambda: recorder.total >= expected, 20.0), (
                recorder.message_counts
            )
            # anything extra (or from the stray topic) would arrive now
            spin_until(executor, lambda: False, 0.3)
            assert stray.get_subscription_count() == 0
            done = recorder.done
        finally:
            recorder.close()
            executor.shutdown()
            recorder.destroy_node()
            talker.destroy_node()
    return dict(recorder.message_counts), hashes, done


def read_any(bag: Path):
    """Every message of the bag, deserialized with the bag's own definitions."""
    out: dict[str, list] = {}
    with AnyReader([bag]) as reader:
        conns = {c.topic: c for c in reader.connections}
        for conn, _stamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return conns, out


def check_contents(messages: dict[str, list]) -> None:
    for i, msg in enumerate(messages[f"{NS}/{STATE_TOPIC}"]):
        check_odometry(msg, i)
    for i, msg in enumerate(messages[f"{NS}/{THRUST_TOPIC}"]):
        assert list(msg.data) == [0.5 * i, 10.0 - 0.125 * i]
        assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [("rotor", 2, 2)]
    for i, msg in enumerate(messages[CLOCK_TOPIC]):
        assert (msg.clock.sec, msg.clock.nanosec) == (i // 25, (i % 25) * 40_000_000)


def test_record_mcap_in_process(tmp_path):
    bag = tmp_path / "bag"
    t0 = time.time_ns()
    counts, hashes, _ = record_in_process(bag, "mcap")
    t1 = time.time_ns()
    assert counts == SENT

    # (a) rosbags: counts, types, hashes as the publisher announced them, values
    conns, messages = read_any(bag)
    assert {t: len(m) for t, m in messages.items()} == SENT
    assert {t: c.msgtype for t, c in conns.items()} == TYPES
    assert {t: c.digest for t, c in conns.items()} == hashes
    for conn in conns.values():
        assert conn.msgcount == SENT[conn.topic]
        (offered,) = conn.ext.offered_qos_profiles
        assert offered.reliability.name == "RELIABLE"
        assert offered.durability.name == "VOLATILE"
    check_contents(messages)
    with Reader(bag) as reader:  # receive time, wall clock, in order
        stamps = [stamp for _, stamp, _ in reader.messages()]
    assert stamps == sorted(stamps)
    assert t0 <= stamps[0] and stamps[-1] <= t1

    # (b) mcap, independently
    (mcap_file,) = bag.glob("*.mcap")
    with mcap_file.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.id: s for s in summary.schemas.values()}
        channels = {c.id: c for c in summary.channels.values()}
        assert {c.topic for c in channels.values()} == set(SENT)
        for ch in channels.values():
            schema = schemas[ch.schema_id]
            assert schema.name == TYPES[ch.topic]
            assert schema.encoding == "ros2msg"
            assert ch.message_encoding == "cdr"
            assert "reliability: reliable" in ch.metadata["offered_qos_profiles"]
        odom_schema = schemas[next(c for c in channels.values() if "state" in c.topic).schema_id]
        assert b"MSG: geometry_msgs/PoseWithCovariance" in odom_schema.data
        by_topic = {
            channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()
        }
        assert by_topic == SENT
        seen: dict[str, int] = {}
        for _schema, channel, message in reader.iter_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            assert message.data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian header
        assert seen == SENT

    meta = (bag / "metadata.yaml").read_text()
    assert "version: 9" in meta
    assert "storage_identifier: mcap" in meta
    assert f"message_count: {sum(SENT.values())}" in meta


def test_record_sqlite3_in_process(tmp_path):
    bag = tmp_path / "bag"
    topics = [STATE_TOPIC, THRUST_TOPIC, CLOCK_TOPIC]  # explicit, relative to the namespace
    counts, _, _ = record_in_process(bag, "sqlite3", topics=topics)
    assert counts == SENT
    assert list(bag.glob("*.db3"))
    assert "storage_identifier: sqlite3" in (bag / "metadata.yaml").read_text()
    conns, messages = read_any(bag)
    assert {t: len(m) for t, m in messages.items()} == SENT
    assert {t: c.msgtype for t, c in conns.items()} == TYPES
    check_contents(messages)


def test_max_messages_stops_and_writes_exactly_that_many(tmp_path):
    bag = tmp_path / "bag"
    counts, _, done = record_in_process(bag, "mcap", max_messages=50)
    assert done
    assert sum(counts.values()) == 50
    _, messages = read_any(bag)
    assert {t: len(m) for t, m in messages.items()} == {t: n for t, n in counts.items() if n}
    check_contents(messages)


def _env(tmp_path: Path, domain: int) -> dict:
    return ros_env(domain, tmp_path, python_path=[REPO])


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_record_process_stops_cleanly_on_signal(tmp_path, sig):
    domain = fresh_domain_id()
    bag = tmp_path / "bag"
    proc = NodeProcess(
        "recorder",
        "quad2d_sim.ros.record_node",
        ["-o", str(bag), STATE_TOPIC],
        _env(tmp_path, domain),
        tmp_path,
        cwd=REPO,
    )
    sent = 0
    signalled = False
    try:
        with ros_context(domain) as ctx:
            talker = Node("talker", context=ctx)
            pub = talker.create_publisher(Odometry, STATE_TOPIC, CONTROL_QOS)
            statuses = []
            talker.create_subscription(
                DiagnosticArray,
                DIAGNOSTICS_TOPIC,
                lambda m: statuses.extend(
                    st for st in m.status if st.name.endswith("quad2d_recorder")
                ),
                DEFAULT_QOS,
            )
            executor = SingleThreadedExecutor(context=ctx)
            executor.add_node(talker)

            def recorded() -> int:  # the recorder's own count: its reader's side
                values = diagnostic_values(statuses[-1]) if statuses else {}
                return int(values.get(f"messages /{STATE_TOPIC}", 0))

            try:
                assert spin_until(
                    executor,
                    lambda: pub.get_subscription_count() >= 1 or not proc.running,
                    30.0,
                ), "the recorder never subscribed"
                assert proc.running, proc.log()
                # mid-stream: signal once 40 messages at 100 Hz are out and the recorder
                # says it has some (the writer's match is not the reader's), keep publishing
                deadline = time.monotonic() + 20.0
                while proc.running and time.monotonic() < deadline:
                    pub.publish(odometry(sent))
                    sent += 1
                    if not signalled and sent >= 40 and recorded() > 0:
                        proc.send(sig)
                        signalled = True
                    executor.spin_once(timeout_sec=0.01)
                assert signalled, (sent, statuses[-1:])
            finally:
                executor.shutdown()
                talker.destroy_node()
        code = proc.wait(timeout=20.0)
    finally:
        proc.stop(timeout=5.0, sig=signal.SIGKILL)
    out = proc.log()
    assert code == 0, out
    match = re.search(r"^\s+/quad2d/state\s+(\d+)\s+nav_msgs/msg/Odometry$", out, re.M)
    assert match, out
    reported = int(match.group(1))
    assert str(bag) in out
    assert 0 < reported <= sent

    _, messages = read_any(bag)
    states = messages["/quad2d/state"]
    assert len(states) == reported
    for i, msg in enumerate(states):  # reliable, nothing lost: 0, 1, 2, ...
        check_odometry(msg, i)
    assert "version: 9" in (bag / "metadata.yaml").read_text()


def test_record_process_duration_and_bad_options(tmp_path):
    domain = fresh_domain_id()
    env = _env(tmp_path, domain)
    bag = tmp_path / "bag"
    cmd = [sys.executable, "-m", "quad2d_sim.ros.record_node", "-o", str(bag)]
    start = time.monotonic()
    done = subprocess.run(
        [*cmd, "--duration", "1", "quad2d/state"],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert time.monotonic() - start >= 1.0
    assert "(never published)" in done.stdout
    with AnyReader([bag]) as reader:
        assert list(reader.messages()) == []
    # the bag folder exists now: refused, exit 2, bag untouched
    again = subprocess.run(
        [*cmd, "--duration", "1"], env=env, cwd=REPO, capture_output=True, text=True, timeout=30
    )
    assert again.returncode == 2
    assert "exists already" in again.stderr
    bad = subprocess.run(
        [*cmd[:-2], "--storage", "rosbag1"],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert bad.returncode == 2


def test_own_topics_are_subscribed_at_start_others_when_they_appear(tmp_path):
    """The stack's topics have readers before any publisher exists (a publisher that
    starts later finds them matched); another quad2d/ topic is found on the graph.  The
    status on /diagnostics counts the matched publishers as the recorder's reader sees
    them, and a topic never published stays out of the bag."""
    from std_msgs.msg import String

    bag = tmp_path / "bag"
    extra = f"{NS}/quad2d/extra"
    with ros_context() as ctx:
        recorder = RecorderNode(bag, discovery_period=0.1, namespace=NS, context=ctx)
        state_topic = f"{NS}/{STATE_TOPIC}"
        assert state_topic in recorder.matched_publishers()  # before any publisher
        assert extra not in recorder.matched_publishers()
        talker = Node("talker", namespace=NS, context=ctx)
        statuses = []
        talker.create_subscription(
            DiagnosticArray,
            DIAGNOSTICS_TOPIC,
            lambda m: statuses.extend(s for s in m.status if s.name.endswith("quad2d_recorder")),
            DEFAULT_QOS,
        )
        state_pub = talker.create_publisher(Odometry, STATE_TOPIC, CONTROL_QOS)
        extra_pub = talker.create_publisher(String, "quad2d/extra", CONTROL_QOS)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(recorder)
        executor.add_node(talker)
        try:

            def reported(topic):
                values = diagnostic_values(statuses[-1]) if statuses else {}
                return int(values.get(f"publishers {topic}", 0)) >= 1

            assert spin_until(
                executor,
                lambda: reported(state_topic) and extra in recorder.matched_publishers(),
                20.0,
            ), statuses[-1:]
            assert spin_until(executor, lambda: extra_pub.get_subscription_count() >= 1, 20.0)
            assert spin_until(executor, lambda: state_pub.get_subscription_count() >= 1, 20.0)
            for i in range(5):
                state_pub.publish(odometry(i))
                extra_pub.publish(String(data=f"m{i}"))
            assert spin_until(
                executor,
                lambda: recorder.message_counts.get(state_topic) == 5
                and recorder.message_counts.get(extra) == 5,
                20.0,
            ), recorder.message_counts
        finally:
            recorder.close()
            executor.shutdown()
            recorder.destroy_node()
            talker.destroy_node()
    conns, messages = read_any(bag)
    assert [m.data for m in messages[extra]] == [f"m{i}" for i in range(5)]
    for i, msg in enumerate(messages[state_topic]):
        check_odometry(msg, i)
    assert f"{NS}/{THRUST_TOPIC}" not in conns  # subscribed, never published
    assert conns[state_topic].msgtype == "nav_msgs/msg/Odometry"


@contextmanager
def state_talker_and_recorder(bag: Path, namespace: str = NS):
    """A recorder (no status) and a talker's state publisher, on one executor; both
    closed afterwards.  Yields (recorder, publisher, executor)."""
    with ros_context() as ctx:
        recorder = RecorderNode(bag, publish_status=False, namespace=namespace, context=ctx)
        talker = Node("talker", namespace=namespace, context=ctx)
        pub = talker.create_publisher(Odometry, STATE_TOPIC, CONTROL_QOS)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(recorder)
        executor.add_node(talker)
        try:
            assert spin_until(executor, lambda: pub.get_subscription_count() >= 1, 20.0)
            yield recorder, pub, executor
        finally:
            recorder.close()
            executor.shutdown()
            recorder.destroy_node()
            talker.destroy_node()


def test_a_message_is_stamped_when_it_arrived_not_when_the_executor_got_to_it(tmp_path):
    """An executor busy elsewhere (here: not spun for 0.5 s) does not move a message's
    bag time: it is the middleware's receive time, so the bag keeps the arrival order."""
    bag = tmp_path / "bag"
    with state_talker_and_recorder(bag) as (recorder, pub, executor):
        sent = time.time_ns()
        pub.publish(odometry(0))
        time.sleep(0.5)  # the executor does not run: the callback comes later
        assert spin_until(executor, lambda: recorder.total >= 1, 20.0)
    with Reader(bag) as reader:
        ((_, stamp, _),) = list(reader.messages())
    assert 0 <= stamp - sent < 200_000_000, (stamp - sent) / 1e9  # not the 0.5 s later


def test_a_recorder_that_joined_late_or_saw_a_restart_says_so(tmp_path):
    """The first state stamped after 0: the run's start is not in the bag; a stamp going
    back: a restarted simulator, a second run in the same bag."""
    topic = f"{NS}/{STATE_TOPIC}"
    with state_talker_and_recorder(tmp_path / "bag") as (recorder, pub, executor):
        matched = recorder.matched_publishers
        assert spin_until(executor, lambda: matched().get(topic, 0) >= 1, 20.0)
        for sec in (1, 2, 0, 1):  # stamped 1.04 s, 2.04 s, then a new run from 0.04 s
            pub.publish(odometry(sec))
        assert spin_until(executor, lambda: recorder.total >= 4, 20.0), recorder.total
    span = recorder.state_spans[topic]
    assert span.joined_late and span.first_ns == 1_040_000_000 and span.runs == 2
    summary = recorder.summary()
    assert f"joined late: the first state on {topic} is stamped 1.040 s, not 0" in summary
    assert f"2 simulator runs on {topic}" in summary
