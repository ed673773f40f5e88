"""``insgps record`` killed, terminated and fed unknown types, over real DDS (issue 19).

A :class:`~live.Listener` publishes ``sensor_msgs/Imu`` at 100 Hz, each message
numbered by its stamp, and notes when it published it; the recorder is killed
at an instant, and what reads back from its bag is compared with what was
published before the kill.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from live import Listener, NodeProcess  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.rosbag2 import Reader as RosbagsReader  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from insgps_ros.bag import BagReader  # noqa: E402
from insgps_ros.bag.reindex import reindex  # noqa: E402
from insgps_ros.graph.msgs import stamp_to_ns  # noqa: E402
from insgps_ros.ros.play import MESSAGE_PACKAGES, message_class  # noqa: E402

RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
TOPIC = "/imu/data"
RATE = 100.0
#: After the publisher has matched the recorder, this long more: the recorder's reader accepts the
#: writer a moment later, and a message before that is not delivered (insgps_ros.ros.play.DISCOVERY_SETTLE).
SETTLE = 1.0


def _record(domain_id: int, out: Path, *topics: str) -> NodeProcess:
    return _SighupDefault(NodeProcess("insgps", "record", "--out", str(out), *topics, domain_id=domain_id))


class _SighupDefault:
    """Start the process with SIGHUP at its default (a test run under ``nohup`` ignores it, and the
    recorder leaves an ignored SIGHUP ignored); the process itself as the ``with`` target."""

    def __init__(self, proc: NodeProcess) -> None:
        self.proc = proc

    def __enter__(self) -> NodeProcess:
        previous = signal.signal(signal.SIGHUP, signal.SIG_DFL)
        try:
            return self.proc.__enter__()
        finally:
            signal.signal(signal.SIGHUP, previous)

    def __exit__(self, *exc: object) -> None:
        self.proc.__exit__(*exc)  # type: ignore[arg-type]


def _publish_until(ls: Listener, rec: NodeProcess, pub, seconds: float) -> list[float]:
    """Publish numbered IMU messages at 100 Hz for ``seconds``; the wall time (monotonic) of each."""
    time.sleep(SETTLE)
    sent: list[float] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        k = len(sent)
        msg = Imu()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(1_000_000_000 + k * 10_000_000, 1_000_000_000)
        msg.header.frame_id = "imu"
        pub.publish(msg)
        sent.append(time.monotonic())
        time.sleep(max(0.0, t0 + (k + 1) / RATE - time.monotonic()))
        assert rec.alive, rec.output()
    return sent


def _stamps(bag: Path) -> list[int]:
    with BagReader(bag) as r:
        return [stamp_to_ns(m.header.stamp) for _, _, m in r.messages([TOPIC])]


@pytest.mark.live
@pytest.mark.parametrize("instant", [2.3, 4.1, 6.7])  # seconds of publishing before the SIGKILL
def test_killed_record_loses_at_most_one_second(instant, domain_id, tmp_path):
    out = tmp_path / "rec"
    with Listener(domain_id) as ls, _record(domain_id, out, TOPIC) as rec:
        pub = ls.publisher(TOPIC, Imu, RELIABLE)
        assert ls.wait_for_subscribers(pub, timeout=60), rec.output()
        assert rec.wait_for_text(f"recording {TOPIC}", timeout=60), rec.output()
        sent = _publish_until(ls, rec, pub, instant)
        t_kill = time.monotonic()
        rec.kill()  # SIGKILL
    stamps = _stamps(out)
    n = len(stamps)
    assert stamps == [1_000_000_000 + k * 10_000_000 for k in range(n)], "not the first messages, in order"
    lost_s = t_kill - sent[n] if n < len(sent) else 0.0  # published this long before the kill, not on disk
    print(f"record killed after {instant} s: {len(sent)} published, {n} read back, {lost_s:.2f} s lost")
    assert lost_s <= 1.0, (len(sent), n, lost_s)
    assert n > 0.5 * len(sent)
    with pytest.raises(Exception, match="magic"):  # rosbags needs the MCAP footer: reindex first
        with RosbagsReader(out):
            pass
    reindex(out)
    with RosbagsReader(out) as rb:
        assert sum(1 for c, _, _ in rb.messages() if c.topic == TOPIC) == n


@pytest.mark.live
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_end_record_cleanly(sig, domain_id, tmp_path):
    """Was: SIGHUP killed the recorder with an unreadable bag. Now as Ctrl-C: a finished bag, status 0."""
    out = tmp_path / "rec"
    with Listener(domain_id) as ls, _record(domain_id, out, TOPIC) as rec:
        pub = ls.publisher(TOPIC, Imu, RELIABLE)
        assert ls.wait_for_subscribers(pub, timeout=60), rec.output()
        assert rec.wait_for_text(f"recording {TOPIC}", timeout=60), rec.output()
        sent = _publish_until(ls, rec, pub, 1.5)
        time.sleep(0.5)
        assert rec.proc is not None
        rec.proc.send_signal(sig)
        assert rec.wait(60) == 0, rec.output()
    with RosbagsReader(out) as rb:  # finished: footer and summary, no reindex needed
        assert sum(1 for c, _, _ in rb.messages() if c.topic == TOPIC) == len(sent)


@pytest.mark.live
def test_record_skips_a_type_outside_the_allow_list(domain_id, tmp_path):
    """A topic of ``visualization_msgs/msg/Marker`` (installed, not a package insgps records): one
    warning naming it, the topic skipped, the others recorded."""
    from visualization_msgs.msg import Marker

    out = tmp_path / "rec"
    with Listener(domain_id) as ls, _record(domain_id, out, TOPIC, "/marker") as rec:
        marker = ls.publisher("/marker", Marker, RELIABLE)
        pub = ls.publisher(TOPIC, Imu, RELIABLE)
        assert ls.wait_for_subscribers(pub, timeout=60), rec.output()
        assert rec.wait_for_text("visualization_msgs/msg/Marker", timeout=60), rec.output()
        marker.publish(Marker())
        sent = _publish_until(ls, rec, pub, 1.0)
        time.sleep(0.5)
        assert rec.interrupt() == 0, rec.output()
    lines = [line for line in rec.stderr.splitlines() if "visualization_msgs/msg/Marker" in line]
    assert len(lines) == 1 and "/marker" in lines[0] and "skipped" in lines[0], rec.output()
    with BagReader(out) as r:
        assert "/marker" not in r.topics()
        assert r.message_count(TOPIC) == len(sent)


def test_message_class_imports_nothing_named_by_data():
    """Type names are data: only the msg modules of MESSAGE_PACKAGES are imported for them."""
    assert message_class("sensor_msgs/msg/Imu") is Imu
    for name in ("this/msg/Imu", "antigravity/msg/Fly", "os/msg/system", "sensor_msgs/msg/__class__"):
        before = set(sys.modules)
        assert message_class(name) is None
        assert set(sys.modules) == before, name
    assert message_class("visualization_msgs/msg/Marker") is None  # installed, but not allowed
    assert message_class("sensor_msgs.msg.Imu") is None and message_class("sensor_msgs/srv/Imu") is None
    assert "this" not in sys.modules
    assert {"sensor_msgs", "nav_msgs", "geometry_msgs", "std_msgs", "diagnostic_msgs"} <= set(
        MESSAGE_PACKAGES
    )
