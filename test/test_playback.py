"""``insgps play``'s plain logic (insgps_ros.playback): QoS, topics, remaps, pacing on a fake clock."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.interfaces import QosDurability, QosHistory, QosReliability

from insgps_ros import cli
from insgps_ros.bag import QOS_RELIABLE, QOS_SENSOR, BagReader, typestore
from insgps_ros.playback import (
    MIN_DEPTH,
    Pacer,
    PlayError,
    clock_cdr,
    offered_qos,
    parse_rate,
    parse_remap,
    plan_topics,
)
from insgps_ros.replay import simulate_bag
from insgps_ros.ros.args import split_ros_args


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("play") / "pp", duration=3)


# ------------------------------------------------------------------------------------------------ QoS
def test_offered_qos_is_the_recorded_one_with_at_least_the_minimum_depth():
    assert offered_qos("sensor_msgs/msg/Imu", [QOS_SENSOR]) == QOS_SENSOR._replace(depth=MIN_DEPTH)
    deep = QOS_RELIABLE._replace(depth=50, durability=QosDurability.TRANSIENT_LOCAL)
    assert offered_qos("nav_msgs/msg/Odometry", [deep]) == deep
    keep_all = QOS_RELIABLE._replace(history=QosHistory.KEEP_ALL, depth=0)
    assert offered_qos("nav_msgs/msg/Odometry", [keep_all]) == keep_all
    unknown = QOS_RELIABLE._replace(history=QosHistory.UNKNOWN, depth=0)
    assert offered_qos("x/msg/Y", [unknown]).history == QosHistory.KEEP_LAST
    assert offered_qos("x/msg/Y", [unknown]).depth == MIN_DEPTH


def test_offered_qos_without_recorded_profiles_falls_back_by_type():
    imu = offered_qos("sensor_msgs/msg/Imu", [])
    assert (imu.reliability, imu.durability) == (QosReliability.BEST_EFFORT, QosDurability.VOLATILE)
    odom = offered_qos("nav_msgs/msg/Odometry", [])
    assert (odom.reliability, odom.durability) == (QosReliability.RELIABLE, QosDurability.VOLATILE)
    assert odom.depth == MIN_DEPTH


def test_offered_qos_of_differing_publishers_is_the_least_demanding():
    latched = QOS_RELIABLE._replace(durability=QosDurability.TRANSIENT_LOCAL)
    q = offered_qos("std_msgs/msg/String", [latched, QOS_SENSOR])
    assert (q.reliability, q.durability) == (QosReliability.BEST_EFFORT, QosDurability.VOLATILE)
    q = offered_qos("std_msgs/msg/String", [latched, QOS_RELIABLE._replace(depth=30)])
    assert (q.reliability, q.durability, q.depth) == (QosReliability.RELIABLE, QosDurability.VOLATILE, 30)


# ------------------------------------------------------------------------------------------------ arguments
def test_parse_remap_and_rate():
    assert parse_remap("/imu/data:=/xsens/imu") == ("/imu/data", "/xsens/imu")
    assert parse_remap("gps/fix:=fix") == ("/gps/fix", "/fix")
    for bad in ("foo", ":=/x", "/x:=", "/a:=/b c", "/a:=/1b", "/a//b:=/c", "/a:=/b/", "/a__b:=/c"):
        with pytest.raises(PlayError, match="remap"):
            parse_remap(bad)
    assert parse_rate("2.5") == 2.5
    for bad in ("0", "-1", "abc", "inf", "nan", ""):
        with pytest.raises(PlayError, match="rate"):
            parse_rate(bad)


def test_ros_args_are_split_off_and_remap_values_reach_argparse():
    argv = ["play", "b", "--remap", "/a:=/b", "--remap=/c:=/d"]
    argv += ["--ros-args", "-r", "__node:=p", "--", "--loop"]
    plain, ros = split_ros_args(argv)
    assert plain == ["play", "b", "--remap", "/a:=/b", "--remap=/c:=/d", "--loop"]
    assert ros == ["-r", "__node:=p"]
    args = cli.build_parser().parse_args(plain)
    assert args.remap == ["/a:=/b", "/c:=/d"] and args.loop
    assert split_ros_args(["x", "--ros-args", "-p", "a:=1"]) == (["x"], ["-p", "a:=1"])


def test_ros_args_are_refused_by_the_offline_commands(capsys):
    assert cli.main(["report", "x", "--ros-args", "-p", "a:=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "for insgps play and record only" in err[0]


def test_help_and_offline_commands_do_not_import_rclpy(bag, tmp_path):
    code = (
        "import sys\n"
        "from insgps_ros import cli\n"
        "assert cli.main(['play', '--help']) == 0\n"
        f"assert cli.main(['play', {str(tmp_path / 'missing')!r}]) == 2\n"
        f"assert cli.main(['play', {str(bag)!r}, '--rate', '0']) == 2\n"
        f"assert cli.main(['simulate', 'paper_planar', '--out', {str(tmp_path / 's')!r}, '--duration', '2'])"
        " == 0\n"
        "ros = ('rclpy', 'rosgraph_msgs', 'sensor_msgs')\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ros)\n"
        "assert not bad, bad\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "--wait-for-subscribers" in res.stdout


# ------------------------------------------------------------------------------------------------ topics
def test_plan_topics_selects_remaps_and_keeps_the_recorded_qos(bag):
    warnings: list[str] = []
    with BagReader(bag) as r:
        remaps = [("/gps/fix", "/fix"), ("/nope", "/x")]
        plan = plan_topics(r, ["gps/fix", "/imu/data"], remaps, warnings.append)
        assert [(t.name, t.out_name) for t in plan] == [("/imu/data", "/imu/data"), ("/gps/fix", "/fix")]
        assert [t.count for t in plan] == [r.message_count("/imu/data"), r.message_count("/gps/fix")]
        recorded = r.offered_qos("/imu/data")
        assert plan[0].qos.reliability == recorded[0].reliability == QosReliability.BEST_EFFORT
        assert len(warnings) == 1 and "/nope" in warnings[0]
        every = plan_topics(r)
        assert {t.name for t in every} == set(r.topics())
        odom = next(t for t in every if t.name == "/ground_truth/odom")
        assert odom.qos.reliability == QosReliability.RELIABLE
        # the first rule for a name wins, as in rcl
        first = plan_topics(r, ["/gps/fix"], [("/gps/fix", "/a"), ("/gps/fix", "/b")])
        assert first[0].out_name == "/a"


def test_plan_topics_errors_are_one_line(bag):
    with BagReader(bag) as r:
        with pytest.raises(PlayError, match=r"no topic /nope \(topics: /gps/fix"):
            plan_topics(r, ["/imu/data", "/nope"])
        with pytest.raises(PlayError, match="would both be published on /imu/data"):
            plan_topics(r, None, [("/gps/fix", "/imu/data")])
        with pytest.raises(PlayError, match="not a topic name"):
            plan_topics(r, ["imu data"])


# ------------------------------------------------------------------------------------------------ pacing
class FakeTime:
    """A monotonic clock that only moves when slept on (or when a test pushes it)."""

    def __init__(self, start_ns: int = 10**12) -> None:
        self.t = start_ns
        self.sleeps: list[float] = []

    def now(self) -> int:
        return self.t

    def sleep(self, seconds: float) -> None:
        assert seconds > 0.0
        self.sleeps.append(seconds)
        self.t += round(seconds * 1e9)


def _messages(times_ms: list[int]) -> list[tuple[str, int, bytes]]:
    return [("/t", 1_000_000_000 + ms * 1_000_000, bytes([k % 256])) for k, ms in enumerate(times_ms)]


def test_pacer_publishes_at_log_time_over_rate():
    clock = FakeTime()
    pacer = Pacer(rate=2.0, now_ns=clock.now, sleep=clock.sleep)
    sent: list[tuple[int, bytes]] = []
    msgs = _messages([0, 100, 100, 400, 1000])
    t0 = clock.t
    pacer.play(msgs, msgs[0][1], msgs[-1][1], lambda topic, data: sent.append((clock.t - t0, data)))
    assert [t for t, _ in sent] == [0, 50_000_000, 50_000_000, 200_000_000, 500_000_000]
    assert [d for _, d in sent] == [m[2] for m in msgs]
    assert pacer.stats.published == {"/t": 5} and pacer.stats.max_lag_ns == 0 and pacer.stats.passes == 1


def test_pacer_catches_up_when_behind_without_drifting():
    clock = FakeTime()
    pacer = Pacer(rate=1.0, now_ns=clock.now, sleep=clock.sleep)
    msgs = _messages(list(range(0, 1000, 100)))  # every 100 ms
    sent: list[int] = []
    t0 = clock.t

    def publish(topic: str, data: bytes) -> None:
        sent.append(clock.t - t0)
        if len(sent) == 3:
            clock.t += 350_000_000  # a stall of 350 ms after the third message

    pacer.play(msgs, msgs[0][1], msgs[-1][1], publish)
    ms = [t // 1_000_000 for t in sent]
    # the 4th, 5th and 6th were due at 300, 400 and 500 ms: out at once at 550; then on schedule again
    assert ms == [0, 100, 200, 550, 550, 550, 600, 700, 800, 900]
    assert pacer.stats.max_lag_ns == 250_000_000


def test_pacer_clock_covers_the_pass_is_monotonic_and_never_ahead_of_the_data():
    clock = FakeTime()
    pacer = Pacer(rate=4.0, clock_hz=50.0, now_ns=clock.now, sleep=clock.sleep)
    msgs = _messages([0, 500, 1500, 2000, 4000])  # 4 s of bag: 1 s at rate 4
    events: list[tuple[str, int]] = []
    fractions: list[float] = []
    pacer.play(
        msgs,
        msgs[0][1],
        msgs[-1][1],
        lambda topic, data: events.append(("msg", msgs[data[0]][1])),
        lambda ns: events.append(("clock", ns)),
        fractions.append,
    )
    ticks = [ns for kind, ns in events if kind == "clock"]
    assert ticks[0] == msgs[0][1] and ticks[-1] == msgs[-1][1]
    assert ticks == sorted(ticks)
    assert 45 <= len(ticks) <= 55  # 50 Hz over 1 s of wall time
    assert pacer.stats.clock == len(ticks)
    for i, (kind, ns) in enumerate(events):  # a clock value is at most the log time of the next message
        later = [m for k, m in events[i + 1 :] if k == "msg"]
        if kind == "clock" and later:
            assert ns <= later[0]
    assert events[0] == ("clock", msgs[0][1]) and events[1] == ("msg", msgs[0][1])
    assert fractions[-1] == 1.0 and fractions == sorted(fractions)


def test_pacer_skips_missed_clock_ticks_and_hold_publishes_the_clock():
    clock = FakeTime()
    pacer = Pacer(rate=1.0, clock_hz=10.0, now_ns=clock.now, sleep=clock.sleep)
    ticks: list[int] = []
    pacer.hold(0.5, 123, ticks.append)
    assert set(ticks) == {123} and 5 <= len(ticks) <= 7
    ticks.clear()
    msgs = _messages([0, 1000])

    def stall(topic: str, data: bytes) -> None:
        if data == b"\x00":
            clock.t += 3_000_000_000  # 30 clock periods missed

    pacer.play(msgs, msgs[0][1], msgs[-1][1], stall, ticks.append)
    assert len(ticks) <= 3  # start, one tick for the stall (not 30), end
    assert ticks[0] == msgs[0][1] and ticks[-1] == msgs[-1][1]


def test_clock_cdr_matches_rosbags():
    ts = typestore()
    clock_t = ts.types["rosgraph_msgs/msg/Clock"]
    time_t = ts.types["builtin_interfaces/msg/Time"]
    for ns in (0, 1, 1_432_235_498_025_043_042, 999_999_999):
        sec, nsec = divmod(ns, 1_000_000_000)
        expected = ts.serialize_cdr(clock_t(clock=time_t(sec=sec, nanosec=nsec)), "rosgraph_msgs/msg/Clock")
        assert clock_cdr(ns) == bytes(expected)


def test_pacer_pass_lasts_the_bags_span_when_the_topics_played_end_earlier():
    clock = FakeTime()
    pacer = Pacer(rate=2.0, clock_hz=10.0, now_ns=clock.now, sleep=clock.sleep)
    msgs = _messages([0, 200])  # the bag goes on to 2 s
    ticks: list[tuple[int, int]] = []
    t0 = clock.t
    pacer.play(
        msgs,
        msgs[0][1],
        msgs[0][1] + 2_000_000_000,
        lambda t, d: None,
        lambda ns: ticks.append((clock.t, ns)),
    )
    assert clock.t - t0 == 1_000_000_000  # 2 s of bag at rate 2
    assert ticks[-1] == (t0 + 1_000_000_000, msgs[0][1] + 2_000_000_000)
    bag_times = [ns for _, ns in ticks]
    assert bag_times == sorted(bag_times) and len(ticks) >= 10  # the clock went on after the last message


def test_ctrl_c_taken_by_another_thread_ends_a_long_wait_at_once():
    """A SIGINT that the kernel hands to another thread (one of DDS's) interrupts no sleep of the main
    thread: ``insgps play --rate 0.01`` then slept until its next message (100 s) before acting on
    Ctrl-C. The pacer's sleeps are sliced (:func:`nap`), so it acts within one slice."""
    import signal
    import threading
    import time

    from insgps_ros.playback import MAX_NAP, nap

    def interrupt_from_this_thread() -> None:
        time.sleep(0.2)
        signal.pthread_kill(threading.get_ident(), signal.SIGINT)

    t0 = time.monotonic()
    threading.Thread(target=interrupt_from_this_thread, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):
        nap(30.0)
    assert time.monotonic() - t0 < 0.2 + 10 * MAX_NAP
