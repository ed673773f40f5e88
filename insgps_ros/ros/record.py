"""``insgps record``: what an outside subscriber receives, into a rosbag2 MCAP bag (``ros2 bag record``).

For machines without the ROS 2 CLI, and for the live tests and the demo: the
package's own topics (:data:`KNOWN_TOPICS`) are subscribed at once, so that
nothing is lost while the graph starts; other topics when they are found on
the graph (their types from discovery). Subscriptions are raw (CDR bytes,
no message objects), reliable where the topic is published reliable (nothing
is dropped when this process falls behind; ``ros2 bag record`` does the
same), best effort otherwise; messages are written as received, with the log
time of their arrival on the node clock and that QoS. The bag is closed and readable
however the recording ends: ``--duration``, ``--idle`` (seconds without a
message once every topic has been seen), Ctrl-C, SIGTERM or SIGHUP. Killed
(SIGKILL, a power cut), it loses at most the last :data:`SYNC_PERIOD` s: the
open chunk is written (and made durable) that often, and the bag reads with
``insgps`` as it is (``insgps reindex`` gives it its summary for other readers).
A topic whose message type is not of :data:`~insgps_ros.ros.play.MESSAGE_PACKAGES`
is skipped with a warning (no module a type name names is imported).

    insgps record --out live /odometry/filtered /ground_truth/odom /gps/fix --idle 5
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from insgps_ros.bag import BagWriter
from insgps_ros.replay import OUTPUT_TOPICS, SIM_TOPICS, SIM_VELOCITY_TOPIC
from insgps_ros.ros.executor import LeanExecutor
from insgps_ros.ros.play import message_class, unknown_type

#: The package's topics: name -> (type, offered QoS), subscribed without waiting for discovery.
KNOWN_TOPICS: dict[str, tuple[str, str]] = {
    **SIM_TOPICS,
    **OUTPUT_TOPICS,
    SIM_VELOCITY_TOPIC[0]: SIM_VELOCITY_TOPIC[1:],
    "/sim/start_time": ("builtin_interfaces/msg/Time", "latched"),
}
#: The open chunk is written to the file this often at least (wall time), s: what a kill loses.
SYNC_PERIOD = 0.5
#: Topics never recorded with ``--all`` (every node has them).
NOT_ALL = ("/rosout", "/parameter_events")
#: The recording subscriptions by the offered QoS: "reliable", "sensor" (best effort), deep enough
#: for a second of a 1 kHz topic; "latched" (reliable, transient local: what was published before).
RECORD_QOS = {
    qos: QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=1000,
        reliability=ReliabilityPolicy.BEST_EFFORT if qos == "sensor" else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if qos == "latched" else DurabilityPolicy.VOLATILE,
    )
    for qos in ("reliable", "sensor", "latched")
}


class Recorder(Node):
    """Subscribes the wanted topics as they appear on the graph and writes what arrives.

    Parameters
    ----------
    writer : BagWriter
        Open output bag.
    topics : sequence of str
        Topics to record; empty: every topic but :data:`NOT_ALL`.
    **kwargs
        ``rclpy.node.Node`` keyword arguments.
    """

    def __init__(self, writer: BagWriter, topics: Sequence[str], **kwargs: object) -> None:
        super().__init__("insgps_record", **kwargs)  # type: ignore[arg-type]
        self.writer = writer
        self.all = not topics
        self.waiting = set(topics)
        self.counts: dict[str, int] = {}
        #: Topics not recorded, for their message type (:func:`~insgps_ros.ros.play.message_class`).
        self.skipped: dict[str, str] = {}
        self.last_arrival = time.monotonic()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._discovery = self.create_timer(0.1, self._discover, clock=steady)
        for name in topics:
            if name in KNOWN_TOPICS:
                self._subscribe(name, *KNOWN_TOPICS[name])
        self._discover()

    @property
    def complete(self) -> bool:
        """True once every wanted topic has been subscribed (always False with ``--all``)."""
        return not self.all and not self.waiting

    def _discover(self) -> None:
        for name, types in self.get_topic_names_and_types():
            if (
                name in self.counts
                or name in self.skipped
                or not (name in self.waiting or (self.all and name not in NOT_ALL))
            ):
                continue
            infos = self.get_publishers_info_by_topic(name)
            if not infos:
                continue
            best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos)
            self._subscribe(name, types[0], "sensor" if best_effort else "reliable")
        if self.complete:
            self._discovery.cancel()

    def _subscribe(self, name: str, msgtype: str, qos: str) -> None:
        self.waiting.discard(name)
        msg_type = message_class(msgtype)
        if msg_type is None or msgtype not in self.writer.typestore.types:
            self.skipped[name] = msgtype
            self.get_logger().warning(unknown_type(name, msgtype))
            return
        self.writer.add_topic(name, msgtype, "reliable" if qos == "latched" else qos)
        self.counts[name] = 0
        self.create_subscription(msg_type, name, self._callback(name), RECORD_QOS[qos], raw=True)
        self.get_logger().info(f"recording {name} ({msgtype})")

    def _callback(self, topic: str) -> Callable[[bytes], None]:
        clock = self.get_clock()

        def write(data: bytes) -> None:
            self.writer.write_cdr(topic, data, clock.now().nanoseconds)
            self.counts[topic] += 1
            self.last_arrival = time.monotonic()

        return write


def record(
    out: Path,
    topics: Sequence[str],
    duration: float | None = None,
    idle: float | None = None,
    ros_args: Sequence[str] = (),
) -> dict[str, int]:
    """Record until ``duration`` (s), ``idle`` s without messages once every topic is seen, or Ctrl-C.

    Returns
    -------
    dict
        Messages written per topic.

    ``ros_args`` are ROS arguments without the ``--ros-args`` marker (``-p use_sim_time:=true``).
    """
    rclpy.init(args=["insgps", *(["--ros-args", *ros_args] if ros_args else [])])
    counts: dict[str, int] = {}
    try:
        with BagWriter(out, fsync=True) as writer:
            node = Recorder(writer, topics)
            executor = LeanExecutor()
            executor.add_node(node)
            t_end = time.monotonic() + duration if duration is not None else None
            try:
                while rclpy.ok():
                    executor.spin_once(timeout_sec=0.05)
                    writer.sync(SYNC_PERIOD)
                    now = time.monotonic()
                    if t_end is not None and now >= t_end:
                        break
                    if idle is not None and node.complete and now - node.last_arrival >= idle:
                        if all(node.counts.values()):
                            break
            except (KeyboardInterrupt, ExternalShutdownException):
                pass
            finally:
                counts = dict(node.counts)
                executor.shutdown()
                node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return counts
