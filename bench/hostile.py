"""Live hostile matrix (issue 19): one message never ends navigation.

``make fuzz`` runs it (not part of ``make test``; about 20 minutes). For every case a
``fusion_node`` (``ins.mode: internal``, ``use_sim_time``) is fed a simulated bag by
``insgps play --clock``; once its outputs reach :data:`TRIGGER` s of the bag, a second
rclpy participant (the harness's :class:`live.Listener`) publishes malformed, absurd or
mis-stamped messages on ``/imu/data``, ``/gps/fix``, ``/gps/vel`` or ``/set_pose``, or
sets bad parameter values. Per case: is the node alive (and does it end with status 0
on Ctrl-C), how many outputs came after the trigger against the offline replay of the
same bag (:func:`insgps_ros.replay.replay_bag`, every IMU sample), whether one was not
finite, the largest distance of an output from the offline one (outputs less than
0.2 s after a fix are left out: DDS may deliver a fix after later IMU samples, and what
was published before it came differs by centimetres in a clean run too; the case
``clean`` shows that baseline), and the log lines after the trigger.

Usage::

    python bench/hostile.py [--case NAME ...] [--list] [--work DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))

from live import Listener, NodeProcess, free_domain_id, release_domain_id  # noqa: E402

from insgps_ros.bag import BagReader  # noqa: E402
from insgps_ros.graph import cdr  # noqa: E402
from insgps_ros.graph import types as tp  # noqa: E402
from insgps_ros.graph.msgs import odom_from_msg, stamp_to_ns  # noqa: E402
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag  # noqa: E402

#: The played bag: paper_planar (aligned 2 s in), this long, played this much faster than real time.
DURATION = 30.0
RATE = "4"
#: Bag time (s) at which the hostile messages go out (the filter is aligned and fusing by then).
TRIGGER = 12.0
#: Outputs less than this after a fix stamp are not compared (see the module docstring), s.
AFTER_FIX = 0.2
#: A dropped message may move the solution by less than this (the issue's acceptance), m.
TOLERANCE = 0.01

NS = tp.NS_PER_S


# ------------------------------------------------------------------------------------- messages


def _stamp(record: bytes, ns: int | None = None, sec: int | None = None, nanosec: int | None = None) -> bytes:
    """``record`` (CDR with a std_msgs/Header) with another stamp: ``ns``, or raw ``sec`` / ``nanosec``."""
    if ns is not None:
        sec, nanosec = divmod(ns, NS)
    s0, n0 = struct.unpack_from("<iI", record, 4)
    return (
        record[:4]
        + struct.pack("<iI", s0 if sec is None else sec, n0 if nanosec is None else nanosec)
        + record[12:]
    )


def _frame_len(record: bytes, n: int) -> bytes:
    return record[:12] + struct.pack("<I", n) + record[16:]


def _imu(ctx: Context, dt: float = 0.012, **change: Any) -> bytes:
    """The genuine IMU sample of the trigger, stamped ``dt`` s after it (after the next one: the filter
    takes it, whichever of the two comes first), with ``change`` applied."""
    s = cdr.imu_from_cdr(ctx.imu)
    f, w = s.f_ib_b.copy(), s.w_ib_b.copy()
    if "f" in change:
        f[0] = change["f"]
    if "w" in change:
        w[2] = change["w"]
    q = change.get("q")
    out = tp.ImuSample(ctx.t + dt, f, w, None if q is None else np.asarray(q, float), s.frame_id)
    cov = change.get("q_cov")
    return cdr.imu_to_cdr(out, orientation_cov=None if cov is None else np.full(9, cov))


def _fix(ctx: Context, dt: float = 0.3, **change: Any) -> bytes:
    """A genuine fix of the trigger moment, stamped ``dt`` s after it, with ``change`` applied."""
    f = cdr.fix_from_cdr(ctx.fix)
    for key, value in change.items():
        setattr(f, key, value)
    f.t = ctx.t + dt
    return cdr.fix_to_cdr(f)


def _twist(
    ctx: Context, v: tuple[float, float, float] = (1.0, 0.0, 0.0), cov: Any = None, dt: float = 0.0
) -> Any:
    from geometry_msgs.msg import TwistWithCovarianceStamped

    m = TwistWithCovarianceStamped()
    sec, nanosec = divmod(int((ctx.t + dt) * NS), NS)
    m.header.stamp.sec, m.header.stamp.nanosec = sec, nanosec
    m.header.frame_id = "gps"
    m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z = v
    c = np.zeros((6, 6)) if cov is None else np.asarray(cov, float)
    m.twist.covariance = [float(x) for x in c.ravel()]
    return m


def _pose(
    ctx: Context,
    p: tuple[float, ...] = (0.0, 0.0, 0.0),
    q: Any = (0, 0, 0, 1),
    cov: Any = None,
    frame: str = "map",
) -> Any:
    from geometry_msgs.msg import PoseWithCovarianceStamped

    m = PoseWithCovarianceStamped()
    sec, nanosec = divmod(int(ctx.t * NS), NS)
    m.header.stamp.sec, m.header.stamp.nanosec = sec, nanosec
    m.header.frame_id = frame
    pos = m.pose.pose.position
    pos.x, pos.y, pos.z = (float(x) for x in p)
    o = m.pose.pose.orientation
    o.x, o.y, o.z, o.w = (float(x) for x in q)
    c = np.diag([0.01, 0.01, 0.01, 1e6, 1e6, 1e6]) if cov is None else np.asarray(cov, float)
    m.pose.covariance = [float(x) for x in c.ravel()]
    return m


def _serialize(msg: Any) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def _wall_clock_stream(ctx: Context, seconds: float = 5.0, rate: float = 100.0) -> None:
    """A second IMU driver stamping in wall-clock time, publishing for ``seconds``."""
    start, k = time.monotonic(), 0
    while time.monotonic() - start < seconds:
        ctx.publish(_stamp(ctx.imu, ns=time.time_ns()))
        k += 1
        time.sleep(max(0.0, start + k / rate - time.monotonic()))


@dataclass
class Context:
    """What a case builds its messages from: genuine records of the trigger moment, and a publisher."""

    t: float  # bag time of the trigger, s
    imu: bytes  # the genuine IMU record of that moment
    fix: bytes  # the last genuine fix before it
    publish: Callable[[Any], None] = field(default=print)
    set_parameter: Callable[[str, Any], tuple[bool, str]] | None = None


@dataclass(frozen=True)
class Case:
    """One hostile input: ``topic`` (or ``param``), what goes out (``make(ctx)``: messages or an action)."""

    name: str
    topic: str
    make: Callable[[Context], list[Any] | None]
    drop: bool = True  # the message must change nothing (else: it is applied, as a valid one would be)
    note: str = ""


def _garbage(n: int, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


def _nav_fix_on_imu(ctx: Context) -> list[Any]:
    return [ctx.fix]


def _imu_cases() -> list[Case]:
    topic = "/imu/data"
    return [
        Case("imu_first_8_bytes", topic, lambda c: [c.imu[:8]]),
        Case("imu_first_20_bytes", topic, lambda c: [c.imu[:20]]),
        Case("imu_first_half", topic, lambda c: [c.imu[: len(c.imu) // 2]]),
        Case("imu_header_only", topic, lambda c: [b"\x00\x01\x00\x00" + bytes(4)]),
        Case("imu_300_random_bytes", topic, lambda c: [_garbage(300)]),
        Case("imu_frame_id_length_0", topic, lambda c: [_frame_len(c.imu, 0)]),
        Case("imu_frame_id_length_2^31", topic, lambda c: [_frame_len(c.imu, 1 << 31)]),
        Case("imu_frame_id_length_2^32-1", topic, lambda c: [_frame_len(c.imu, (1 << 32) - 1)]),
        Case("imu_frame_id_not_utf8", topic, lambda c: [c.imu[:16] + b"\xff" + c.imu[17:]]),
        Case("imu_big_endian_flag", topic, lambda c: [b"\x00\x00" + c.imu[2:]]),
        Case("imu_navsatfix_bytes", topic, _nav_fix_on_imu),
        Case("imu_10000_truncated", topic, lambda c: [c.imu[: 20 + k % 200] for k in range(10000)]),
        Case("imu_1000_random", topic, lambda c: [_garbage(50 + k % 400, k) for k in range(1000)]),
        Case("imu_10000_duplicates", topic, lambda c: [c.imu] * 10000, note="queue"),
        Case("imu_accel_1e300", topic, lambda c: [_imu(c, f=1e300)]),
        Case("imu_accel_nan", topic, lambda c: [_imu(c, f=math.nan)]),
        Case("imu_accel_500", topic, lambda c: [_imu(c, f=500.0)], note="beyond range"),
        Case("imu_gyro_1e6", topic, lambda c: [_imu(c, w=1e6)]),
        Case("imu_gyro_inf", topic, lambda c: [_imu(c, w=math.inf)]),
        Case("imu_orientation_nan", topic, lambda c: [_imu(c, q=(math.nan, 0, 0, 1), q_cov=0.01)]),
        Case("imu_orientation_zero_norm_2", topic, lambda c: [_imu(c, q=(0, 0, 0, 2), q_cov=0.01)]),
        Case("imu_stamp_5s_back", topic, lambda c: [_stamp(c.imu, ns=int((c.t - 5.0) * NS))]),
        Case("imu_stamp_1s_back", topic, lambda c: [_stamp(c.imu, ns=int((c.t - 1.0) * NS))]),
        Case("imu_stamp_0.3s_ahead", topic, lambda c: [_stamp(c.imu, ns=int((c.t + 0.3) * NS))]),
        Case("imu_stamp_1h_ahead", topic, lambda c: [_stamp(c.imu, ns=int((c.t + 3600.0) * NS))]),
        Case("imu_stamp_2^31s", topic, lambda c: [_stamp(c.imu, sec=(1 << 31) - 1)]),
        Case("imu_stamp_negative", topic, lambda c: [_stamp(c.imu, sec=-100)]),
        Case("imu_nanosec_4e9", topic, lambda c: [_stamp(c.imu, nanosec=4_000_000_000)]),
        Case(
            "imu_20_wall_clock_in_a_row",
            topic,
            lambda c: [_stamp(c.imu, ns=time.time_ns() + k * 10_000_000) for k in range(20)],
        ),
        Case(
            "imu_second_publisher_wall_clock",
            topic,
            lambda c: _wall_clock_stream(c, 3.0),
            note="3 s at 100 Hz",
        ),
    ]


def _fix_cases() -> list[Case]:
    topic = "/gps/fix"
    return [
        Case("fix_first_20_bytes", topic, lambda c: [c.fix[:20]]),
        Case("fix_first_half", topic, lambda c: [c.fix[: len(c.fix) // 2]]),
        Case("fix_300_random_bytes", topic, lambda c: [_garbage(300, 1)]),
        Case("fix_big_endian_flag", topic, lambda c: [b"\x00\x00" + c.fix[2:]]),
        Case("fix_frame_id_length_2^31", topic, lambda c: [_frame_len(c.fix, 1 << 31)]),
        Case("fix_imu_bytes", topic, lambda c: [c.imu]),
        Case("fix_lat_nan", topic, lambda c: [_fix(c, lat_rad=math.nan)]),
        Case("fix_lat_91deg", topic, lambda c: [_fix(c, lat_rad=math.radians(91.0))]),
        Case("fix_alt_1e300", topic, lambda c: [_fix(c, alt_m=1e300)]),
        Case("fix_cov_negative", topic, lambda c: [_fix(c, cov_enu=-np.eye(3), cov_type=2)]),
        Case("fix_cov_nan", topic, lambda c: [_fix(c, cov_enu=np.full((3, 3), math.nan), cov_type=3)]),
        Case("fix_cov_1e300", topic, lambda c: [_fix(c, cov_enu=1e300 * np.eye(3), cov_type=2)]),
        Case("fix_status_100", topic, lambda c: [_fix(c, status=100)]),
        Case("fix_10km_off", topic, lambda c: [_fix(c, lat_rad=cdr.fix_from_cdr(c.fix).lat_rad + 1.6e-3)]),
        Case("fix_stamp_1h_ahead", topic, lambda c: [_fix(c, dt=3600.0)]),
        Case("fix_stamp_5s_back", topic, lambda c: [_fix(c, dt=-5.0)]),
        Case("fix_nanosec_4e9", topic, lambda c: [_stamp(c.fix, nanosec=4_000_000_000)]),
        Case("fix_1000_duplicates", topic, lambda c: [c.fix] * 1000),
    ]


def _vel_cases() -> list[Case]:
    topic = "/gps/vel"
    eye = np.eye(6) * 0.01
    asym = eye.copy()
    asym[0, 1] = 0.5
    return [
        Case("vel_300_random_bytes", topic, lambda c: [_garbage(300, 2)]),
        Case("vel_first_half", topic, lambda c: [_serialize(_twist(c))[:150]]),
        Case("vel_navsatfix_bytes", topic, lambda c: [c.fix]),
        Case("vel_1e300_m_s", topic, lambda c: [_twist(c, (1e300, 0.0, 0.0))]),
        Case("vel_nan", topic, lambda c: [_twist(c, (math.nan, 0.0, 0.0))]),
        Case("vel_200_m_s", topic, lambda c: [_twist(c, (200.0, 0.0, 0.0), eye)], note="beyond max_speed"),
        Case("vel_negative_variances", topic, lambda c: [_twist(c, (5.0, 0.0, 0.0), -eye)]),
        Case("vel_asymmetric_cov", topic, lambda c: [_twist(c, (5.0, 0.0, 0.0), asym)]),
        Case("vel_stamp_1h_ahead", topic, lambda c: [_twist(c, (5.0, 0.0, 0.0), eye, dt=3600.0)]),
    ]


def _pose_cases() -> list[Case]:
    topic = "/set_pose"
    neg = np.diag([-1.0, -1.0, 0.01, 1e6, 1e6, 1e6])
    asym = np.diag([0.01, 0.01, 0.01, 1e6, 1e6, 1e6])
    asym[0, 1] = 1.0
    return [
        Case("pose_300_random_bytes", topic, lambda c: [_garbage(300, 3)]),
        Case("pose_first_half", topic, lambda c: [_serialize(_pose(c))[:180]]),
        Case("pose_imu_bytes", topic, lambda c: [c.imu]),
        Case("pose_position_nan", topic, lambda c: [_pose(c, (math.nan, 0.0, 0.0))]),
        Case("pose_position_1e300", topic, lambda c: [_pose(c, (1e300, 0.0, 0.0))]),
        Case("pose_cov_nan", topic, lambda c: [_pose(c, cov=np.full((6, 6), math.nan))]),
        Case("pose_zero_quaternion", topic, lambda c: [_pose(c, q=(0, 0, 0, 0), cov=np.eye(6) * 0.01)]),
        Case("pose_negative_variances", topic, lambda c: [_pose(c, cov=neg)]),
        Case("pose_asymmetric_cov", topic, lambda c: [_pose(c, cov=asym)]),
        Case("pose_wrong_frame", topic, lambda c: [_pose(c, frame="odom")]),
        Case("pose_1000_random", topic, lambda c: [_garbage(40 + k % 300, k) for k in range(1000)]),
    ]


def _param(name: str, value: Any) -> Callable[[Context], None]:
    def act(ctx: Context) -> None:
        assert ctx.set_parameter is not None
        ok, reason = ctx.set_parameter(name, value)
        ctx.results.append((ok, reason))  # type: ignore[attr-defined]

    return act


def _param_cases() -> list[Case]:
    return [
        Case("param_datum_alt_1e300", "param", _param("datum", [10.0, 20.0, 1e300])),
        Case("param_datum_nan", "param", _param("datum", [math.nan, 20.0, 0.0])),
        Case("param_datum_lat_91", "param", _param("datum", [91.0, 20.0, 0.0])),
        Case("param_datum_2_elements", "param", _param("datum", [10.0, 20.0])),
        Case("param_datum_empty", "param", _param("datum", [])),
        Case("param_datum_string", "param", _param("datum", "north")),
        Case("param_read_only_imu_grade", "param", _param("imu.grade", "consumer")),
        Case("param_unknown", "param", _param("no.such.parameter", 1.0)),
    ]


CASES: list[Case] = [
    Case("clean", "-", lambda c: None, note="no hostile message"),
    *_imu_cases(),
    *_fix_cases(),
    *_vel_cases(),
    *_pose_cases(),
    *_param_cases(),
]
BY_NAME = {c.name: c for c in CASES}


# ------------------------------------------------------------------------------------- running


def prepare(work: Path) -> tuple[Path, Path, dict[int, np.ndarray], np.ndarray]:
    """The bag, the parameter file (internal INS, /gps/vel subscribed) and the offline reference.

    Returns the bag, the parameters, the reference positions per output stamp (ns), and the fix
    stamps (ns).
    """
    bag = work / "planar"
    if not (bag / "metadata.yaml").exists():
        simulate_bag("paper_planar", bag, seed=2, duration=DURATION)
    doc = yaml.safe_load((bag / SIM_PARAMS_FILE).read_text())
    doc["/**"]["ros__parameters"].update({"ins.mode": "internal", "gnss_velocity_topic": "/gps/vel"})
    params = work / "params.yaml"
    params.write_text(yaml.safe_dump(doc))
    reference = work / "reference"
    if not (reference / "metadata.yaml").exists():
        replay_bag(bag, reference, params)
    ref: dict[int, np.ndarray] = {}
    with BagReader(reference) as r:
        for _, _, msg in r.messages(["/odometry/filtered"]):
            ref[stamp_to_ns(msg.header.stamp)] = odom_from_msg(msg).position
    with BagReader(bag) as r:
        fixes = np.array(sorted(stamp_to_ns(m.header.stamp) for _, _, m in r.messages(["/gps/fix"])))
    return bag, params, ref, fixes


def _records(bag: Path, topic: str) -> list[tuple[int, bytes]]:
    with BagReader(bag) as r:
        return [(ns, bytes(m.__cdr__)) for _, ns, m in r.messages([topic])]


@dataclass
class Result:
    """What one case gave (see the module docstring)."""

    name: str
    topic: str
    drop: bool
    alive: bool
    status: int | None
    outputs: int
    expected: int
    last_gap: float  # bag seconds between the last reference output and the last live one
    non_finite: int
    deviation: float  # m
    log_lines: int
    note: str = ""
    lines: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """The issue's acceptance for this case."""
        rate = self.outputs >= 0.98 * self.expected and self.last_gap <= 0.05
        still = self.deviation < TOLERANCE if self.drop else True
        return (
            self.alive
            and self.status == 0
            and rate
            and self.non_finite == 0
            and still
            and self.log_lines <= 5
        )


def run_case(case: Case, bag: Path, params: Path, ref: dict[int, np.ndarray], fixes: np.ndarray,
             domain_id: int, timeout: float = 120.0) -> Result:  # fmt: skip
    """Run one case on ``domain_id`` (see the module docstring)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped, TwistWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu, NavSatFix

    from insgps_ros.ros.common import OUTPUT_QOS, SENSOR_QOS

    deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000, reliability=ReliabilityPolicy.RELIABLE)
    types = {"/imu/data": Imu, "/gps/fix": NavSatFix, "/gps/vel": TwistWithCovarianceStamped,
             "/set_pose": PoseWithCovarianceStamped}  # fmt: skip
    qos = {"/set_pose": OUTPUT_QOS}
    fix_records = _records(bag, "/gps/fix")
    node_args = ["--ros-args", "--params-file", str(params), "-p", "use_sim_time:=true"]
    play_args = ["play", str(bag), "--rate", RATE, "--clock", "--wait-for-subscribers",
                 "--topics", "/imu/data", "/gps/fix", "--no-progress"]  # fmt: skip
    with Listener(domain_id, name="insgps_hostile") as ls, \
            NodeProcess("fusion_node", *node_args, domain_id=domain_id) as fusion:  # fmt: skip
        ls.listen("/odometry/filtered", Odometry, deep, raw=True)
        sensor = QoSProfile(depth=5000, reliability=ReliabilityPolicy.BEST_EFFORT)
        ls.listen("/imu/data", Imu, sensor, raw=True)  # the genuine samples: hostile ones go right after one
        ls.listen("/diagnostics", DiagnosticArray, OUTPUT_QOS)
        pub = None
        if case.topic in types:
            pub = ls.publisher(case.topic, types[case.topic], qos.get(case.topic, SENSOR_QOS))
            if not Listener.wait_for_subscribers(pub, timeout=60):
                raise RuntimeError(
                    f"{case.name}: fusion_node did not subscribe {case.topic}\n{fusion.output()}"
                )
        ctx = Context(0.0, b"", b"", publish=pub.publish if pub is not None else print)
        ctx.results = []  # type: ignore[attr-defined]
        ctx.set_parameter = lambda name, value: _set_parameter(ls, name, value)
        with NodeProcess("insgps", *play_args, domain_id=domain_id) as play:
            trigger_ns = int(TRIGGER * NS)
            deadline = time.monotonic() + timeout
            while True:
                got = ls.messages("/odometry/filtered")
                if got and cdr.odom_from_cdr(got[-1][1]).t >= TRIGGER:
                    break
                if time.monotonic() > deadline or not fusion.alive:
                    raise RuntimeError(f"{case.name}: no output past {TRIGGER} s\n{fusion.output()}")
                time.sleep(0.01)
            # Right after a genuine sample arrives: a hostile one stamped 5 ms after it comes before the
            # next genuine one (2.5 ms later at RATE 4), so the filter takes it in stamp order.
            seen = ls.count("/imu/data")
            while ls.count("/imu/data") == seen and time.monotonic() < deadline:
                time.sleep(0.0002)
            ctx.imu = ls.messages("/imu/data")[-1][1]
            ctx.t = cdr.imu_from_cdr(ctx.imu).t
            now_ns = int(ctx.t * NS)
            ctx.fix = max((r for r in fix_records if r[0] <= now_ns), key=lambda r: r[0])[1]
            mark = len(fusion.stderr.splitlines())
            messages = case.make(ctx)
            for m in messages or []:
                ctx.publish(m)
            play.wait(timeout=timeout)
        ls.wait_quiet("/odometry/filtered", 1.5, timeout=30)
        alive = fusion.alive
        lines = fusion.stderr.splitlines()[mark:]
        status = fusion.interrupt() if alive else fusion.returncode
        lines = [line for line in fusion.stderr.splitlines()[mark:] if line.strip()] if alive else lines
        live = [cdr.odom_from_cdr(d) for _, d in ls.messages("/odometry/filtered")]
    after = [o for o in live if tp.t_to_ns(o.t) >= trigger_ns]
    expected = sum(1 for k in ref if k >= trigger_ns)
    non_finite = sum(
        1 for o in live if not (np.all(np.isfinite(o.position)) and np.all(np.isfinite(o.pose_cov)))
    )
    dev = 0.0
    for o in after:
        k = tp.t_to_ns(o.t)
        if k not in ref:
            continue
        since = k - fixes[max(np.searchsorted(fixes, k, side="right") - 1, 0)]
        if since < AFTER_FIX * NS:
            continue
        d = float(np.linalg.norm(o.position - ref[k]))
        dev = max(dev, d if math.isfinite(d) else math.inf)
    last_gap = (max(ref) - max((tp.t_to_ns(o.t) for o in live), default=0)) / NS
    note = case.note
    results = getattr(ctx, "results", [])
    if results:
        note = "; ".join(("accepted" if ok else f"refused: {reason}") for ok, reason in results)
    # The shutdown lines of Ctrl-C are not the case's.
    counted = [line for line in lines if "[WARN]" in line or "[ERROR]" in line or "Traceback" in line]
    return Result(case.name, case.topic, case.drop, alive, status, len(after), expected, last_gap,
                  non_finite, dev, len(counted), note, counted)  # fmt: skip


def _set_parameter(ls: Listener, name: str, value: Any) -> tuple[bool, str]:
    """``ros2 param set /fusion_node name value`` from the listener: (successful, reason)."""
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    if isinstance(value, str):
        v = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    elif isinstance(value, list):
        v = ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=[float(x) for x in value]
        )
    else:
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(value))
    client = ls._call(lambda: ls.node.create_client(SetParameters, "/fusion_node/set_parameters"))
    if not client.wait_for_service(timeout_sec=30.0):
        return False, "no parameter service"
    future = ls._call(
        lambda: client.call_async(SetParameters.Request(parameters=[ParameterMsg(name=name, value=v)]))
    )
    deadline = time.monotonic() + 30.0
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    if not future.done():
        return False, "no answer"
    r = future.result().results[0]
    return bool(r.successful), str(r.reason)


def _dev(d: float) -> str:
    return "inf" if not math.isfinite(d) else f"{d * 100:.2f} cm" if d < 1.0 else f"{d:.1f} m"


def table(results: list[Result], before: dict[str, dict] | None = None) -> str:
    """The markdown table of the README's Hostile input paragraph (``before``: another run's, by case)."""
    head = "| case | input | alive, exit | outputs after it | non-finite | max deviation | log lines | ok |"
    rows = [head + (" before |" if before else ""), "|---" * (8 + bool(before)) + "|"]
    for r in results:
        exit_ = f"yes, {r.status}" if r.alive else f"**no** ({r.status})"
        row = (
            f"| `{r.name}` | {r.topic} | {exit_} | {r.outputs} / {r.expected} | {r.non_finite} | "
            f"{_dev(r.deviation)} | {r.log_lines} | {'yes' if r.ok else '**no**'} |"
        )
        if before:
            b = before.get(r.name)
            if b is None:
                was = ""
            elif not b["alive"]:
                was = f"died (exit {b['status']})"
            else:
                was = f"{_dev(float(b['deviation']))}, {b['outputs']} outputs" + (
                    f", {b['non_finite']} non-finite" if b["non_finite"] else ""
                )
            row += f" {was} |"
        rows.append(row)
    return "\n".join(rows) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--case", nargs="+", default=[c.name for c in CASES], choices=[c.name for c in CASES])
    p.add_argument("--list", action="store_true", help="list the cases and exit")
    p.add_argument("--work", type=Path, default=None, help="where the bag and the reference go")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    p.add_argument("--verbose", action="store_true", help="print each case's log lines")
    p.add_argument("--before", type=Path, default=None, help="a --json of another run: a column 'before'")
    p.add_argument("--table-only", action="store_true", help="print the table of --json (--before), run none")
    args = p.parse_args()
    if args.list:
        for c in CASES:
            print(f"{c.name:36s} {c.topic}")
        return 0
    before = None
    if args.before is not None:
        before = {d["name"]: d for d in json.loads(args.before.read_text())}
    if args.table_only:
        saved = json.loads(args.json.read_text())
        rows = [Result(**{k: v for k, v in d.items() if k != "lines"}) for d in saved]
        print(table(rows, before), end="")
        return 0
    work = args.work or Path(tempfile.mkdtemp(prefix="insgps_hostile_"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    bag, params, ref, fixes = prepare(work)
    results = []
    domain = free_domain_id()
    try:
        for name in args.case:
            try:
                r = run_case(BY_NAME[name], bag, params, ref, fixes, domain)
            except RuntimeError as exc:  # the node never started, or never published (the table says so)
                print(f"{name}: {str(exc).splitlines()[0]}", flush=True)
                case = BY_NAME[name]
                r = Result(name, case.topic, case.drop, False, None, 0, 0, math.inf, 0, math.inf, 0, "no run")
            results.append(r)
            print(f"{r.name:36s} alive={r.alive} exit={r.status} outputs={r.outputs}/{r.expected} "
                  f"non_finite={r.non_finite} dev={r.deviation:.4f} m lines={r.log_lines} "
                  f"{'ok' if r.ok else 'FAIL'} {r.note}", flush=True)  # fmt: skip
            if args.verbose:
                for line in r.lines:
                    print("    " + line)
    finally:
        release_domain_id(domain)
    print()
    print(table(results, before))
    if args.json is not None:
        args.json.write_text(json.dumps([r.__dict__ for r in results], indent=1, default=str))
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
