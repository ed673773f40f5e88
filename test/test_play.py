"""``insgps play`` as a process over real DDS, received by a listener (``test/live.py``).

Every test plays into a :class:`~live.Listener` that subscribed first, with
``--wait-for-subscribers``, so nothing is lost to discovery; timing bounds are
loose lower bounds only (a message is never published before its schedule).
"""

from __future__ import annotations

from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from live import Listener, NodeProcess  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import Imu, NavSatFix  # noqa: E402

from insgps_ros.bag import BagReader  # noqa: E402
from insgps_ros.replay import simulate_bag  # noqa: E402

TYPES = {"/imu/data": Imu, "/gps/fix": NavSatFix, "/ground_truth/odom": Odometry}
#: Subscriptions deep enough for a whole test bag: nothing is overwritten before the listener takes it.
BEST_EFFORT = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=5000, reliability=ReliabilityPolicy.BEST_EFFORT
)
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000, reliability=ReliabilityPolicy.RELIABLE)
TIMEOUT = 90.0


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    """paper_planar, 8 s: 800 IMU samples and truth at 100 Hz, 9 fixes."""
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("play") / "pp", duration=8)


def recorded(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Per topic, the ``(log_time_ns, cdr)`` of the bag, in order."""
    out: dict[str, list[tuple[int, bytes]]] = {}
    with BagReader(bag) as r:
        for topic, ns, msg in r.messages():
            out.setdefault(topic, []).append((ns, bytes(msg.__cdr__)))
    return out


def padded(cdr: bytes) -> bytes:
    """A serialized message as a subscriber receives it: DDS pads the payload to a multiple of 4 bytes."""
    return cdr + b"\0" * (-len(cdr) % 4)


def play(bag: Path, *args: str, domain_id: int) -> NodeProcess:
    return NodeProcess("insgps", "play", str(bag), "--no-progress", *args, domain_id=domain_id)


def summary(proc: NodeProcess) -> str:
    lines = [line for line in proc.stdout.splitlines() if "published" in line]
    assert len(lines) == 1, proc.output()
    return lines[0]


def max_lag_s(proc: NodeProcess) -> float:
    line = summary(proc)
    return float(line.rsplit("largest lag behind schedule", 1)[1].split()[0]) / 1e3


def test_every_message_arrives_in_order_byte_identical_with_the_recorded_qos(bag, domain_id):
    rec = recorded(bag)
    rate = 4.0
    with Listener(domain_id) as ls:
        with BagReader(bag) as r:
            types = r.topics()
            offered = {t: r.offered_qos(t)[0] for t in types}
        for topic, q in offered.items():
            ls.listen(
                topic,
                TYPES[topic],
                BEST_EFFORT if q.reliability.name == "BEST_EFFORT" else RELIABLE,
                raw=True,
            )
        with play(bag, "--rate", str(rate), "--wait-for-subscribers", domain_id=domain_id) as proc:
            for topic, q in offered.items():
                infos = ls.wait_for_graph(topic, timeout=TIMEOUT, node="insgps_play")
                assert len(infos) == 1, (topic, infos, proc.output())
                info = infos[0]
                assert (info.node_name, info.topic_type) == ("insgps_play", types[topic])
                assert info.qos_profile.reliability.name == q.reliability.name, topic
                assert info.qos_profile.durability.name == q.durability.name, topic
                assert info.qos_profile.liveliness.name == q.liveliness.name, topic
            for topic, msgs in rec.items():
                assert ls.wait_for(topic, len(msgs), timeout=TIMEOUT), (topic, ls.count(topic), proc.output())
            assert proc.wait(TIMEOUT) == 0, proc.output()
        for topic, msgs in rec.items():
            got = ls.messages(topic)
            assert len(got) == len(msgs), topic
            # the bag's bytes, in the bag's order (DDS pads the payload to a multiple of 4 bytes)
            assert [data for _, data in got] == [padded(data) for _, data in msgs], topic
        assert f"published {sum(len(m) for m in rec.values())} messages" in summary(proc)
        # Pacing: nothing goes out before its schedule, so arrivals spread over the bag's span / rate
        # (less the first message's lag and delivery latency: loose).
        arrivals = sorted(
            (t, log)
            for topic, msgs in rec.items()
            for (t, _), (log, _) in zip(ls.messages(topic), msgs, strict=True)
        )
        (t_first, log_first), (t_last, log_last) = arrivals[0], arrivals[-1]
        expected = (log_last - log_first) / 1e9 / rate
        assert (t_last - t_first) / 1e9 >= expected - max_lag_s(proc) - 0.5, (expected, summary(proc))
        assert "Traceback" not in proc.stderr
