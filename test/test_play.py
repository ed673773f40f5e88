"""``insgps play`` as a process over real DDS, received by a listener (``test/live.py``).

Every test plays into a :class:`~live.Listener` that subscribed first, with
``--wait-for-subscribers``, so nothing is lost to discovery; timing bounds are
loose lower bounds only (a message is never published before its schedule).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from live import Listener, NodeProcess  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import Imu, NavSatFix  # noqa: E402

from insgps_ros.bag import BagReader, BagWriter  # noqa: E402
from insgps_ros.replay import simulate_bag  # noqa: E402

pytestmark = pytest.mark.live  # node processes over DDS: make test runs these alone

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


def test_clock_covers_the_bag_time_and_is_monotonic(bag, domain_id):
    rate, hz = 4.0, 50.0
    with BagReader(bag) as r:
        start, end = r.start_ns, r.end_ns
    with Listener(domain_id) as ls:
        ls.listen("/clock", Clock, BEST_EFFORT)
        ls.listen("/gps/fix", NavSatFix, BEST_EFFORT)
        args = ("--rate", str(rate), "--clock", str(hz), "--topics", "/gps/fix", "--wait-for-subscribers")
        with play(bag, *args, domain_id=domain_id) as proc:
            infos = ls.wait_for_graph("/clock", timeout=TIMEOUT, node="insgps_play")
            assert infos, proc.output()
            # rclcpp::ClockQoS, as ros2 bag play publishes /clock
            assert infos[0].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
            assert infos[0].qos_profile.durability == DurabilityPolicy.VOLATILE
            assert proc.wait(TIMEOUT) == 0, proc.output()
        ls.wait_quiet("/clock", 0.5, timeout=10)
        stamps = [m.clock.sec * 1_000_000_000 + m.clock.nanosec for _, m in ls.messages("/clock")]
        fixes = [
            (t, m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
            for t, m in ls.messages("/gps/fix")
        ]
    # /clock is best effort (ClockQoS): on a loaded machine a tick may be lost, the ends with it.
    tick = round(rate / hz * 1e9)  # bag time between two ticks, ns
    ends = (stamps[:3], stamps[-3:], start, end)
    assert stamps[0] <= start + 3 * tick and stamps[-1] >= end - 3 * tick, ends
    assert all(b >= a for a, b in itertools.pairwise(stamps)), "/clock went back"
    # playing takes at least (end - start) / rate of wall time: some ticks every period of it (loose)
    assert len(stamps) >= 0.25 * hz * (end - start) / 1e9 / rate, summary(proc)
    assert len(set(stamps)) > 10  # it moves with the bag, not just its ends
    published = int(summary(proc).split("/clock ")[1].split(")")[0].split(";")[0])
    assert 0.95 * published <= len(stamps) <= published
    assert len(fixes) == 9, [ns for _, ns in fixes]  # (which one is missing, if one is)


@pytest.mark.parametrize("spelling", ["separate", "equals"])
def test_topics_and_remap(bag, domain_id, spelling):
    rec = recorded(bag)
    remap = ["--remap", "/gps/fix:=/rx/fix"] if spelling == "separate" else ["--remap=/gps/fix:=/rx/fix"]
    remap += ["--remap=imu/data:=/xsens/imu"] if spelling == "equals" else ["--remap", "imu/data:=/xsens/imu"]
    with Listener(domain_id) as ls:
        for topic in ("/rx/fix", "/gps/fix"):
            ls.listen(topic, NavSatFix, BEST_EFFORT, raw=True)
        for topic in ("/xsens/imu", "/imu/data"):
            ls.listen(topic, Imu, BEST_EFFORT, raw=True)
        ls.listen("/ground_truth/odom", Odometry, RELIABLE, raw=True)
        args = ("--rate", "8", "--topics", "/gps/fix", "imu/data", *remap, "--wait-for-subscribers")
        with play(bag, *args, "--ros-args", "-r", "__node:=bag_player", domain_id=domain_id) as proc:
            assert ls.wait_for_graph("/rx/fix", timeout=TIMEOUT, node="bag_player"), proc.output()
            assert ls.wait_for("/rx/fix", len(rec["/gps/fix"]), timeout=TIMEOUT), proc.output()
            assert ls.wait_for("/xsens/imu", len(rec["/imu/data"]), timeout=TIMEOUT), proc.output()
            assert proc.wait(TIMEOUT) == 0, proc.output()
        assert [d for _, d in ls.messages("/rx/fix")] == [padded(d) for _, d in rec["/gps/fix"]]
        assert [d for _, d in ls.messages("/xsens/imu")] == [padded(d) for _, d in rec["/imu/data"]]
        for topic in ("/gps/fix", "/imu/data", "/ground_truth/odom"):  # not played under these names
            assert ls.count(topic) == 0 and not ls.publishers_info(topic), topic
    assert "publishing /gps/fix as /rx/fix" in proc.stderr and "Traceback" not in proc.stderr
    assert "/ground_truth/odom" not in summary(proc)


def test_loop_plays_again_with_time_jumping_back(bag, domain_id):
    rec = recorded(bag)["/gps/fix"]
    with Listener(domain_id) as ls:
        ls.listen("/gps/fix", NavSatFix, BEST_EFFORT, raw=True)
        args = ("--rate", "8", "--topics", "/gps/fix", "--loop", "--wait-for-subscribers")
        with play(bag, *args, domain_id=domain_id) as proc:
            assert ls.wait_for("/gps/fix", 2 * len(rec) + 1, timeout=TIMEOUT), proc.output()
            assert proc.interrupt() == 0, proc.output()
        ls.wait_quiet("/gps/fix", 0.5, timeout=10)
        got = [d for _, d in ls.messages("/gps/fix")]
    assert got[: 2 * len(rec)] == [padded(d) for _, d in rec] * 2  # time jumps back: the same stamps again
    line = summary(proc)
    assert line.startswith("interrupted: ")
    passes = int(line.split(" pass")[0].rsplit("(", 1)[1])
    assert passes >= 3 and f"published {len(got)} messages" in line, line
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("sig", "phase"),
    [("SIGINT", "waiting"), ("SIGINT", "delay"), ("SIGINT", "playing"), ("SIGTERM", "playing")],
)
def test_interrupt_ends_cleanly(bag, domain_id, phase, sig):
    args = {
        "waiting": ("--wait-for-subscribers", "--wait-timeout", "600"),  # nobody subscribes
        "delay": ("--delay", "600"),
        "playing": ("--rate", "0.01", "--wait-for-subscribers"),
    }[phase]
    with Listener(domain_id) as ls:
        if phase == "playing":
            ls.listen("/gps/fix", NavSatFix, BEST_EFFORT, raw=True)
        with play(bag, "--topics", "/gps/fix", *args, domain_id=domain_id) as proc:
            assert ls.wait_for_graph("/gps/fix", timeout=TIMEOUT, node="insgps_play"), proc.output()
            if phase == "waiting":
                assert proc.wait_for_text("waiting up to 600 s for subscribers on /gps/fix", TIMEOUT)
            if phase == "playing":
                assert ls.wait_for("/gps/fix", 1, timeout=TIMEOUT), proc.output()
            if sig == "SIGINT":
                status = proc.interrupt()
            else:
                proc.proc.terminate()
                status = proc.wait()
        assert status == 0, proc.output()
    assert "Traceback" not in proc.stderr, proc.output()
    published = int(summary(proc).split("interrupted: published ")[1].split()[0])
    assert published == (1 if phase == "playing" else 0), proc.output()


def test_recorded_without_qos_falls_back_by_type(domain_id):
    """The Husky bag (converted from ROS 1) has no offered QoS: sensor_msgs best effort, the rest reliable."""
    husky = Path(__file__).resolve().parents[2] / "shared" / "data" / "husky_gps_imu"
    if not husky.is_dir():
        husky = Path("/work/shared/data/husky_gps_imu")
    if not husky.is_dir():
        pytest.skip("no shared Husky recording")
    with Listener(domain_id) as ls:
        with play(husky, "--wait-for-subscribers", "--wait-timeout", "600", domain_id=domain_id) as proc:
            expected = {
                "/imu/data": ReliabilityPolicy.BEST_EFFORT,
                "/fix": ReliabilityPolicy.BEST_EFFORT,
                "/husky_velocity_controller/odom": ReliabilityPolicy.RELIABLE,
            }
            for topic, reliability in expected.items():
                infos = ls.wait_for_graph(topic, timeout=TIMEOUT, node="insgps_play")
                assert infos and infos[0].qos_profile.reliability == reliability, (topic, proc.output())
            assert proc.interrupt() == 0, proc.output()


@pytest.fixture(scope="module")
def broken(bag, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("broken")
    (root / "notabag").mkdir()
    truncated = root / "truncated"
    with BagReader(bag) as r, BagWriter(truncated) as w:  # (chunks of 1 s, as replay and record write)
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype, r.offered_qos(name)[0])
        for topic, ns, msg in r.messages():
            w.write(topic, msg, ns)
    mcap = next(truncated.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    evil = _bag_with_type(root / "evil", {"/evil": "this/msg/Imu"})
    mixed = _bag_with_type(root / "mixed", {"/imu/data": "sensor_msgs/msg/Imu", "/evil": "this/msg/Imu"})
    return {
        "missing": root / "missing",
        "notabag": root / "notabag",
        "truncated": truncated,
        "bag": bag,
        "evil": evil,
        "mixed": mixed,
    }


def _bag_with_type(path: Path, topics: dict[str, str]) -> Path:
    """A bag whose topics have these type names (``sensor_msgs/Imu`` definitions and bytes under any name).

    ``this/msg/Imu``: a bag naming the Python module ``this`` (importing it prints the Zen of Python).
    """
    import numpy as np
    from rosbags.rosbag2 import StoragePlugin, Writer

    from insgps_ros.bag import typestore
    from insgps_ros.graph.cdr import imu_to_cdr
    from insgps_ros.graph.types import ImuSample

    msgdef, _ = typestore().generate_msgdef("sensor_msgs/msg/Imu", ros_version=2)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {
            name: w.add_connection(name, msgtype, msgdef=msgdef, rihs01="RIHS01_" + "0" * 64)
            for name, msgtype in topics.items()
        }
        for k in range(50):
            ns = 1_000_000_000 + k * 20_000_000
            data = imu_to_cdr(ImuSample(ns / 1e9, np.zeros(3), np.zeros(3), None, "imu"))
            for conn in conns.values():
                w.write(conn, ns, data)
    return path


@pytest.mark.parametrize(
    ("which", "args", "message"),
    [
        ("missing", (), "no such file or directory"),
        ("notabag", (), "not a rosbag2 bag"),
        ("evil", (), "nothing to play: no topic has a message type insgps publishes"),
        ("bag", ("--topics", "/imu/data", "/nope"), "no topic /nope (topics: /gps/fix"),
        ("bag", ("--remap", "/gps/fix"), "remap must be from:=to, got '/gps/fix'"),
        ("bag", ("--remap=/gps/fix:=",), "remap must be from:=to"),
        ("bag", ("--remap", "/gps/fix:=/a b"), "is not a topic name"),
        ("bag", ("--remap", "/gps/fix:=/imu/data"), "would both be published on /imu/data"),
        ("bag", ("--rate", "0"), "rate must be a number > 0, got '0'"),
        ("bag", ("--rate", "fast"), "rate must be a number > 0, got 'fast'"),
        ("bag", ("--clock", "-5"), "--clock must be a number > 0"),
        ("bag", ("--delay", "-1"), "--delay must be a number >= 0"),
        ("bag", ("--ros-args", "--bogus"), "unknown ['--bogus']"),
        ("bag", ("--ros-args", "-r"), "ros arguments '-r'"),
    ],
)
def test_bad_input_is_one_line_and_status_2(broken, domain_id, which, args, message):
    with NodeProcess("insgps", "play", str(broken[which]), *args, domain_id=domain_id) as proc:
        status = proc.wait(TIMEOUT)
    lines = [line for line in proc.stderr.splitlines() if line.strip() and "warning" not in line]
    assert status == 2, proc.output()
    assert len(lines) == 1 and lines[0].startswith("insgps: error: "), proc.output()
    assert message in lines[0].lower(), lines[0]
    assert proc.stdout == ""  # (importing ``this`` would have printed the Zen of Python)


def test_unknown_type_is_skipped_with_one_warning_and_imports_nothing(broken, domain_id):
    """Type names are data: ``this/msg/Imu`` in a bag imports no module ``this``; /imu/data still plays."""
    with Listener(domain_id) as ls:
        ls.listen("/imu/data", Imu, BEST_EFFORT)
        with play(broken["mixed"], "--wait-for-subscribers", domain_id=domain_id) as proc:
            assert proc.wait(TIMEOUT) == 0, proc.output()
        assert ls.wait_for("/imu/data", 50, timeout=30), proc.output()
    warnings = [line for line in proc.stderr.splitlines() if "this/msg/Imu" in line]
    assert len(warnings) == 1 and "/evil" in warnings[0] and "skipped" in warnings[0], proc.output()
    assert "Beautiful is better than ugly" not in proc.output()


def test_truncated_bag_plays_its_readable_part(broken, bag, domain_id):
    """Was refused whole: now the intact chunks play, after one warning saying what was lost."""
    with BagReader(broken["truncated"]) as r:
        readable = r.message_count("/imu/data")
    assert readable > 0
    with Listener(domain_id) as ls:
        ls.listen("/imu/data", Imu, BEST_EFFORT)
        args = ("--wait-for-subscribers", "--topics", "/imu/data", "--rate", "4")
        with play(broken["truncated"], *args, domain_id=domain_id) as proc:
            assert proc.wait(TIMEOUT) == 0, proc.output()
        ls.wait_quiet("/imu/data", 1.0, timeout=30)
        assert ls.count("/imu/data") == readable, proc.output()
    warnings = [line for line in proc.stderr.splitlines() if "incomplete" in line]
    assert len(warnings) == 1 and "lost: at least" in warnings[0], proc.output()


def test_fusion_node_runs_on_the_bags_clock(tmp_path, domain_id):
    """The README's "live graph from a bag": fusion_node with use_sim_time, fed by insgps play --clock."""
    bag = simulate_bag("paper_planar", tmp_path / "pp", duration=12)
    with BagReader(bag) as r:
        start, end, n_imu = r.start_ns, r.end_ns, r.message_count("/imu/data")
    with Listener(domain_id) as ls:
        ls.listen("/odometry/filtered", Odometry, RELIABLE)
        ls.listen("/diagnostics", DiagnosticArray, RELIABLE)
        node_args = ["--params-file", str(bag / "insgps_params.yaml"), "-p", "ins.mode:=internal"]
        node_args += ["-p", "use_sim_time:=true"]
        with NodeProcess("fusion_node", "--ros-args", *node_args, domain_id=domain_id) as node:
            args = ("--clock", "--rate", "2", "--wait-for-subscribers", "--topics", "/imu/data", "/gps/fix")
            with play(bag, *args, domain_id=domain_id) as proc:
                assert proc.wait(TIMEOUT) == 0, proc.output() + node.output()
            ls.wait_quiet("/odometry/filtered", 1.0, timeout=30)
            assert node.interrupt() == 0, node.output()
        odom = [
            m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in ls.messages("/odometry/filtered")
        ]
        diag = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in ls.messages("/diagnostics")]
    assert "aligned at t=" in node.stderr, node.output()
    # fused at the IMU rate once aligned (levelling takes the first seconds), on the bag's stamps
    assert len(odom) >= n_imu // 4, (len(odom), n_imu, node.output())
    assert odom == sorted(odom) and start <= odom[0] and odom[-1] <= end
    # the diagnostics timer runs on /clock: bag time, not the wall clock
    assert len(diag) >= 3 and all(start <= t <= end for t in diag), diag
