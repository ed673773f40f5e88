"""``insgps play``: a recorded bag published over rclpy, paced by its log time (what ``ros2 bag play`` does).

One node (``insgps_play``), one publisher per played topic with the offered
QoS the bag recorded (:func:`insgps_ros.playback.offered_qos`), publishing the
messages' CDR bytes as they are in the bag (nothing is deserialised). The
pacing (:class:`insgps_ros.playback.Pacer`) runs in the main thread; no
executor is needed, nothing is subscribed.

``/clock`` (``rosgraph_msgs/msg/Clock``) is published with ``rclcpp::ClockQoS``
(best effort, volatile, keep last 1; what ``ros2 bag play --clock`` uses and
what rclpy's ``use_sim_time`` subscription asks for).

Ctrl-C (SIGINT) or SIGTERM ends playback cleanly: reliable publishers get up to
:data:`ACK_TIMEOUT` s to have their messages acknowledged, the summary line is
printed, and the exit status is 0 (as ``ros2 bag play``), also with ``--loop``,
which only ends that way.
"""

from __future__ import annotations

import importlib
import re
import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TextIO

import rclpy
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosTime

from insgps_ros.bag import BagMessage, BagReader, decoded, typestore
from insgps_ros.playback import (
    CLOCK_TOPIC,
    Pacer,
    PlayError,
    PlayOptions,
    PlayStats,
    PlayTopic,
    clock_cdr,
    plan_topics,
)
from insgps_ros.progress import Progress
from insgps_ros.ros.common import CLOCK_QOS
from insgps_ros.ros.startup import stderr_held

NODE_NAME = "insgps_play"
#: With ``--wait-for-subscribers``: once every publisher has matched a subscription, this long
#: more before the first message, s. The subscription's side of the match (its reader accepting
#: the writer) completes a moment after the publisher's; a best-effort message sent before it is
#: dropped by the reader. 0.3 s lost the first best-effort fix about once in 20 CI runs on a
#: loaded 2-core machine; a second once at start costs a user nothing.
DISCOVERY_SETTLE = 1.0
#: At the end, seconds for the reliable publishers' messages to be acknowledged.
ACK_TIMEOUT = 5.0
#: Then, seconds the participant stays before it is destroyed, for the best-effort messages still on
#: their way: a reader takes a shared-memory sample from the writer's segment, and a player that
#: closed at once lost its last message (one fix in 4 of 8 runs of test_play's remap test).
LINGER = 0.5
#: rmw's infinite duration (``RMW_DURATION_INFINITE``), ns.
_INFINITE_NS = 2**63 - 1


def _duration(t: QosTime) -> Duration:
    ns = int(t.sec) * 1_000_000_000 + int(t.nsec)
    return Duration() if ns <= 0 or ns >= _INFINITE_NS else Duration(nanoseconds=ns)


def qos_profile(q: Qos) -> QoSProfile:
    """An rclpy ``QoSProfile`` from a rosbags ``Qos`` (policies by name; unknown: system default)."""

    def policy(enum: Any, value: Any) -> Any:
        return enum.__members__.get(value.name, enum.SYSTEM_DEFAULT)

    return QoSProfile(
        history=policy(HistoryPolicy, q.history),
        depth=int(q.depth),
        reliability=policy(ReliabilityPolicy, q.reliability),
        durability=policy(DurabilityPolicy, q.durability),
        deadline=_duration(q.deadline),
        lifespan=_duration(q.lifespan),
        liveliness=policy(LivelinessPolicy, q.liveliness),
        liveliness_lease_duration=_duration(q.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions),
    )


def describe_qos(q: Qos) -> str:
    """``best effort, volatile, depth 10``: the policies that matter for matching, and the depth."""
    depth = "keep all" if q.history.name == "KEEP_ALL" else f"depth {q.depth}"
    policies = (q.reliability.name, q.durability.name)
    return ", ".join([*(p.lower().replace("_", " ") for p in policies), depth])


#: The message packages ``insgps play`` publishes and ``insgps record`` subscribes: this package's
#: message dependencies (package.xml) and ``rcl_interfaces``. A type name read from a bag or the graph
#: only selects a class of one of them (:func:`message_class`); no module it names is imported otherwise.
MESSAGE_PACKAGES = (
    "builtin_interfaces",
    "std_msgs",
    "geometry_msgs",
    "sensor_msgs",
    "nav_msgs",
    "diagnostic_msgs",
    "tf2_msgs",
    "rosgraph_msgs",
    "rcl_interfaces",
)
_TYPE_NAME = re.compile(r"([a-z][a-z0-9_]*)/msg/([A-Z][A-Za-z0-9]*)")


def message_class(msgtype: str) -> type | None:
    """The rclpy message class of ``pkg/msg/Name`` for a package of :data:`MESSAGE_PACKAGES`, else None.

    None too when that package is not installed or has no such message. Type names
    are data (from a bag, from the graph): only the ``msg`` modules of the listed
    packages are ever imported for them.
    """
    match = _TYPE_NAME.fullmatch(msgtype)
    if match is None or match.group(1) not in MESSAGE_PACKAGES:
        return None
    package, name = match.groups()
    try:
        module = importlib.import_module(f"{package}.msg")
    except ImportError:
        return None
    cls = getattr(module, name, None)
    if not isinstance(cls, type) or type(cls).__name__ != f"Metaclass_{name}":
        return None  # (not a generated message class)
    return cls


def unknown_type(topic: str, msgtype: str) -> str:
    """The line for a topic whose type :func:`message_class` does not give."""
    return (
        f"{topic}: message type {msgtype!r} is not one of the message packages insgps publishes and "
        f"records ({', '.join(MESSAGE_PACKAGES)}), or is not installed: skipped"
    )


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt (a clean end, like Ctrl-C) while the block runs."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _note(err: TextIO, line: str) -> None:
    err.write(f"insgps: {line}\n")
    err.flush()


class Player:
    """The node and publishers of one ``insgps play`` (rclpy initialised on a context of its own).

    Parameters
    ----------
    topics : list of PlayTopic
        What to publish.
    options : PlayOptions
        Clock and ROS arguments.
    """

    def __init__(self, topics: list[PlayTopic], options: PlayOptions) -> None:
        self.context = Context()
        ros_args = ["--ros-args", *options.ros_args] if options.ros_args else []
        with stderr_held() as held:
            try:
                rclpy.init(args=["insgps", *ros_args], context=self.context)
            except Exception as exc:
                held.discard()  # rcl has logged its own line about it
                reason = f"unknown {exc}" if type(exc).__name__ == "UnknownROSArgsError" else _first_line(exc)
                raise PlayError(f"ROS arguments {' '.join(options.ros_args)!r}: {reason}") from None
        self.node: Node | None = None
        try:
            self.node = Node(NODE_NAME, context=self.context)
            self.publishers: dict[str, Publisher] = {}
            self.reliable: list[Publisher] = []
            for topic in topics:
                cls = message_class(topic.msgtype)
                if cls is None:  # (play() keeps only topics with a class)
                    raise PlayError(unknown_type(topic.name, topic.msgtype))
                try:
                    pub = self.node.create_publisher(cls, topic.out_name, qos_profile(topic.qos))
                except Exception as exc:  # an invalid name rclpy rejects
                    raise PlayError(f"cannot publish {topic.out_name}: {_first_line(exc)}") from None
                self.publishers[topic.name] = pub
                if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE:
                    self.reliable.append(pub)
            self.clock: Publisher | None = None
            if options.clock_hz > 0.0:
                from rosgraph_msgs.msg import Clock

                self.clock = self.node.create_publisher(Clock, CLOCK_TOPIC, CLOCK_QOS)
        except BaseException:
            self.close()
            raise

    def publish(self, topic: str, data: bytes) -> None:
        """Publish one serialised message of bag topic ``topic``."""
        self.publishers[topic].publish(data)

    def publish_clock(self, stamp_ns: int) -> None:
        """Publish ``/clock`` at ``stamp_ns``."""
        if self.clock is not None:
            self.clock.publish(clock_cdr(stamp_ns))

    def unmatched(self, topics: list[PlayTopic]) -> list[str]:
        """Published topic names (``/clock`` too) without a matched subscription yet."""
        names = [t.out_name for t in topics if self.publishers[t.name].get_subscription_count() < 1]
        if self.clock is not None and self.clock.get_subscription_count() < 1:
            names.append(CLOCK_TOPIC)
        return names

    def wait_acked(self, timeout: float = ACK_TIMEOUT) -> bool:
        """Wait until the reliable publishers' messages are acknowledged (at most ``timeout`` s in all)."""
        deadline = time.monotonic() + timeout
        ok = True
        for pub in self.reliable:
            left = max(deadline - time.monotonic(), 0.0)
            ok = pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))) and ok
        return ok

    def close(self) -> None:
        """Destroy the node and shut the context down. Idempotent."""
        if self.node is not None:
            self.node.destroy_node()
            self.node = None
        rclpy.try_shutdown(context=self.context)


def _cdr(msg: BagMessage) -> bytes:
    """A bag message's CDR bytes (never decoded here, so always there), as ``bytes`` for rclpy."""
    data = msg.__cdr__
    if data is None:  # only if something decoded it: serialise it again
        return bytes(typestore().serialize_cdr(decoded(msg), msg.__msgtype__))
    return data if type(data) is bytes else bytes(data)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return " ".join(text[0].split()) if text else type(exc).__name__


def _wait_for_subscribers(player: Player, topics: list[PlayTopic], timeout: float, err: TextIO) -> None:
    pending = player.unmatched(topics)
    if pending:
        _note(err, f"waiting up to {timeout:g} s for subscribers on {', '.join(pending)}")
    deadline = time.monotonic() + timeout
    while pending and time.monotonic() < deadline:
        time.sleep(0.02)
        pending = player.unmatched(topics)
    if pending:
        _note(err, f"warning: no subscriber on {', '.join(pending)} after {timeout:g} s; playing anyway")
    else:
        time.sleep(DISCOVERY_SETTLE)


def summary_line(stats: PlayStats, wall: float, interrupted: bool) -> str:
    """The line printed at the end: counts per topic, passes, the largest lag behind schedule."""
    per_topic = ", ".join(f"{t} {n}" for t, n in stats.published.items())
    passes = f"{stats.passes} pass{'es' if stats.passes != 1 else ''}"
    clock = f"; /clock {stats.clock}" if stats.clock else ""
    head = "interrupted: " if interrupted else ""
    return (
        f"{head}published {stats.total} messages in {wall:.1f} s ({passes}; {per_topic or 'none'}{clock}); "
        f"largest lag behind schedule {stats.max_lag_ns / 1e6:.1f} ms"
    )


def play(
    bag: Path,
    options: PlayOptions,
    out: TextIO | None = None,
    err: TextIO | None = None,
    now_ns: Callable[[], int] = time.monotonic_ns,
) -> int:
    """``insgps play BAG ...``: publish the bag; the exit status (0, also after Ctrl-C).

    Raises
    ------
    insgps_ros.bag.BagError, insgps_ros.playback.PlayError
        Unusable input (one line), before anything is published; also corrupt
        bag data met while playing (after the messages before it).
    """
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    with BagReader(bag) as reader:
        if reader.damage:
            _note(err, f"warning: {reader.damage}")
        topics = plan_topics(reader, options.topics, options.remaps, warn=lambda line: _note(err, line))
        playable = [t for t in topics if message_class(t.msgtype) is not None]
        for t in topics:
            if t not in playable:
                _note(err, f"warning: {unknown_type(t.name, t.msgtype)}")
        if not playable:
            raise PlayError(f"{bag}: nothing to play: no topic has a message type insgps publishes")
        topics = playable
        names = [t.name for t in topics]
        start_ns, end_ns = reader.start_ns, reader.end_ns
        if options.loop and end_ns <= start_ns:
            raise PlayError(f"{bag}: spans no time (one message?): nothing to --loop over")
        pacer = Pacer(options.rate, options.clock_hz, now_ns=now_ns)
        stats = pacer.stats
        for t in topics:
            stats.published[t.name] = 0
        interrupted = False
        t_start = time.monotonic()
        player: Player | None = None
        with _sigterm_as_interrupt():
            try:
                player = Player(topics, options)
                for t in topics:
                    renamed = f" as {t.out_name}" if t.out_name != t.name else ""
                    _note(err, f"publishing {t.name}{renamed} ({t.msgtype}, {describe_qos(t.qos)})")
                clock = player.publish_clock if player.clock is not None else None
                if options.wait_for_subscribers:
                    _wait_for_subscribers(player, topics, options.wait_timeout, err)
                if options.delay > 0.0:
                    pacer.hold(options.delay, start_ns, clock)
                t_start = time.monotonic()
                while True:
                    label = bag.name if not options.loop else f"{bag.name} (pass {stats.passes + 1})"
                    with Progress(1.0, label, stream=err, enabled=options.progress) as progress:
                        messages = ((t, ns, _cdr(m)) for t, ns, m in reader.messages(names))
                        pacer.play(messages, start_ns, end_ns, player.publish, clock, progress)
                    if not options.loop:
                        break
            except KeyboardInterrupt:
                interrupted = True
            finally:
                wall = time.monotonic() - t_start
                if player is not None:
                    try:
                        if not player.wait_acked():
                            _note(
                                err, f"warning: reliable messages not acknowledged within {ACK_TIMEOUT:g} s"
                            )
                        time.sleep(LINGER)
                    except KeyboardInterrupt:
                        pass
                    finally:
                        player.close()
    out.write(summary_line(stats, wall, interrupted) + "\n")
    out.flush()
    return 0
