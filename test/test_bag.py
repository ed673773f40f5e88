"""Tests of the rosbag2 MCAP layer (insgps_ros.bag) and the message conversions (graph.msgs)."""

from __future__ import annotations

import math
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from ruamel.yaml import YAML

from insgps_ros import bag as bagmod
from insgps_ros.bag import BagError, BagReader, BagWriter, msg_types
from insgps_ros.graph import msgs as m
from insgps_ros.graph import types as tp

HUSKY = Path("/work/shared/data/husky_gps_imu")
needs_husky = pytest.mark.skipif(not HUSKY.is_dir(), reason="husky bag not available")

T0_NS = 1_700_000_000_123_456_789  # a Unix-time stamp, ns
DT_NS = 10_000_000  # 100 Hz


# --------------------------------------------------------------------------- sample data


def _imu(t: float, with_orientation: bool = True) -> tp.ImuSample:
    return tp.ImuSample(
        t=t,
        f_ib_b=np.array([0.1, -0.2, 9.81]),
        w_ib_b=np.array([1e-3, -2e-3, 3e-3]),
        orientation_xyzw=np.array([0.0, 0.0, math.sin(0.25), math.cos(0.25)]) if with_orientation else None,
        frame_id="imu_link",
    )


def _fix(t: float) -> tp.GnssFix:
    return tp.GnssFix(
        t=t,
        lat_rad=math.radians(59.91273),
        lon_rad=math.radians(10.74609),
        alt_m=42.5,
        cov_enu=np.arange(1.0, 10.0).reshape(3, 3),  # distinct entries: checks row-major order
        cov_type=tp.COVARIANCE_TYPE_KNOWN,
        status=tp.STATUS_SBAS_FIX,
        service=tp.SERVICE_GPS | tp.SERVICE_GALILEO,
        frame_id="gps_antenna",
    )


def _odom(t: float) -> tp.Odom:
    return tp.Odom(
        t=t,
        frame_id="map",
        child_frame_id="base_link",
        position=np.array([1.5, -2.25, 0.125]),
        orientation_xyzw=np.array([0.1, 0.2, 0.3, math.sqrt(1 - 0.14)]),
        linear=np.array([3.0, 0.1, -0.05]),
        angular=np.array([0.01, -0.02, 0.3]),
        pose_cov=np.arange(36.0).reshape(6, 6),
        twist_cov=np.arange(36.0).reshape(6, 6).T * 1e-3,
    )


def _diag() -> list[tp.DiagStatus]:
    return [
        tp.DiagStatus("insgps: gnss", tp.DIAG_WARN, "GNSS outage", "rx0", {"age_s": "3.5", "outage": "true"}),
        tp.DiagStatus("insgps: filter", tp.DIAG_OK, "ok", "", {}),
    ]


def _write_sample_bag(path: Path, n: int = 20) -> dict[str, list[int]]:
    """Write a small bag; returns the stamps written per topic."""
    stamps: dict[str, list[int]] = {
        "/imu/data": [],
        "/gps/fix": [],
        "/odometry/filtered": [],
        "/diagnostics": [],
    }
    with BagWriter(path) as w:
        w.add_topic("/imu/data", tp.MSGTYPE_IMU, qos="sensor")
        w.add_topic("/gps/fix", tp.MSGTYPE_NAVSATFIX, qos="sensor")
        w.add_topic("/odometry/filtered", tp.MSGTYPE_ODOMETRY, qos="reliable")
        w.add_topic("/diagnostics", tp.MSGTYPE_DIAGNOSTIC_ARRAY, qos="reliable")
        for k in range(n):
            ns = T0_NS + k * DT_NS
            t = tp.ns_to_t(ns)
            w.write("/imu/data", m.imu_to_msg(w.types, _imu(t, with_orientation=k % 2 == 0)), ns)
            stamps["/imu/data"].append(ns)
            w.write("/odometry/filtered", m.odom_to_msg(w.types, _odom(t)), ns)
            stamps["/odometry/filtered"].append(ns)
            if k % 10 == 0:
                w.write("/gps/fix", m.fix_to_msg(w.types, _fix(t)), ns)
                stamps["/gps/fix"].append(ns)
                w.write("/diagnostics", m.diagnostics_to_msg(w.types, t, _diag()), ns)
                stamps["/diagnostics"].append(ns)
    return stamps


@pytest.fixture
def sample_bag(tmp_path: Path) -> tuple[Path, dict[str, list[int]]]:
    path = tmp_path / "sample"
    return path, _write_sample_bag(path)


def _load_metadata(path: Path) -> dict:
    return YAML(typ="safe").load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


# --------------------------------------------------------------------------- writer + readers


def test_written_bag_reads_back_with_bag_reader(sample_bag):
    path, stamps = sample_bag
    with BagReader(path) as r:
        assert r.topics() == {
            "/imu/data": "sensor_msgs/msg/Imu",
            "/gps/fix": "sensor_msgs/msg/NavSatFix",
            "/odometry/filtered": "nav_msgs/msg/Odometry",
            "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
        }
        for topic, expected in stamps.items():
            assert r.message_count(topic) == len(expected)
        assert r.message_count() == sum(map(len, stamps.values()))
        assert r.start_ns == T0_NS
        assert r.end_ns == T0_NS + 19 * DT_NS

        got: dict[str, list[int]] = {k: [] for k in stamps}
        last = 0
        for topic, ns, msg in r.messages():
            assert ns >= last  # log-time order
            last = ns
            got[topic].append(ns)
            # header stamps went through float seconds (plain data): quantised, within ~120 ns at Unix time
            assert m.stamp_to_ns(msg.header.stamp) == tp.t_to_ns(tp.ns_to_t(ns))
            assert abs(m.stamp_to_ns(msg.header.stamp) - ns) < 200
            if topic == "/gps/fix":
                assert msg.latitude == pytest.approx(59.91273, abs=1e-12)  # degrees on the wire
                assert msg.longitude == pytest.approx(10.74609, abs=1e-12)
                np.testing.assert_array_equal(msg.position_covariance, np.arange(1.0, 10.0))
                fix = m.fix_from_msg(msg)
                assert fix.status == tp.STATUS_SBAS_FIX and fix.cov_type == tp.COVARIANCE_TYPE_KNOWN
            elif topic == "/imu/data":
                s = m.imu_from_msg(msg)
                k = (ns - T0_NS) // DT_NS
                assert (s.orientation_xyzw is None) == (k % 2 == 1)
            elif topic == "/diagnostics":
                t, statuses = m.diagnostics_from_msg(msg)
                assert t == tp.ns_to_t(ns)
                assert [s.name for s in statuses] == ["insgps: gnss", "insgps: filter"]
                assert statuses[0].level == tp.DIAG_WARN
                assert statuses[0].values == {"age_s": "3.5", "outage": "true"}
        assert got == stamps

        # topic filter
        only = [(t, ns) for t, ns, _ in r.messages(["/gps/fix"])]
        assert only == [("/gps/fix", ns) for ns in stamps["/gps/fix"]]
        assert list(r.messages([])) == []


def test_written_bag_reads_with_official_mcap_reader(sample_bag):
    path, stamps = sample_bag
    mcaps = list(path.glob("*.mcap"))
    assert len(mcaps) == 1
    got: dict[str, list[int]] = {k: [] for k in stamps}
    with mcaps[0].open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert schemas["/imu/data"] == "sensor_msgs/msg/Imu"
        assert schemas["/diagnostics"] == "diagnostic_msgs/msg/DiagnosticArray"
        qos_by_topic = {c.topic: c.metadata["offered_qos_profiles"] for c in summary.channels.values()}
        assert "best_effort" in qos_by_topic["/imu/data"]
        assert "reliability: reliable" in qos_by_topic["/odometry/filtered"]
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            got[channel.topic].append(message.log_time)
            stamp = decoded.header.stamp
            assert stamp.sec * 1_000_000_000 + stamp.nanosec == tp.t_to_ns(tp.ns_to_t(message.log_time))
            if channel.topic == "/gps/fix":
                assert decoded.latitude == pytest.approx(59.91273, abs=1e-12)
                assert decoded.longitude == pytest.approx(10.74609, abs=1e-12)
                assert decoded.altitude == 42.5
                assert list(decoded.position_covariance) == list(np.arange(1.0, 10.0))
                assert decoded.position_covariance_type == 3
                assert decoded.status.status == 1
                assert decoded.status.service == 9
            elif channel.topic == "/imu/data":
                assert decoded.header.frame_id == "imu_link"
                assert decoded.linear_acceleration.z == 9.81
                assert decoded.angular_velocity.y == -2e-3
                k = (message.log_time - T0_NS) // DT_NS
                if k % 2:
                    assert decoded.orientation_covariance[0] == -1.0  # REP-145: no orientation
                else:
                    assert decoded.orientation.w == pytest.approx(math.cos(0.25))
            elif channel.topic == "/odometry/filtered":
                assert decoded.header.frame_id == "map" and decoded.child_frame_id == "base_link"
                assert decoded.pose.pose.position.y == -2.25
                assert decoded.twist.twist.angular.z == 0.3
                assert list(decoded.pose.covariance) == list(np.arange(36.0))  # row-major
                assert decoded.pose.covariance[1] == 1.0  # (x, y) element
                assert decoded.twist.covariance[1] == pytest.approx(6e-3)  # transposed matrix
            elif channel.topic == "/diagnostics":
                st = decoded.status[0]
                assert (st.level, st.name, st.message) == (1, "insgps: gnss", "GNSS outage")
                assert st.hardware_id == "rx0"
                assert [(kv.key, kv.value) for kv in st.values] == [("age_s", "3.5"), ("outage", "true")]
    assert got == stamps


def test_metadata_v9_mcap_and_offered_qos(sample_bag):
    path, stamps = sample_bag
    md = _load_metadata(path)
    assert md["version"] == 9
    assert md["storage_identifier"] == "mcap"
    assert md["message_count"] == sum(map(len, stamps.values()))
    topics = {x["topic_metadata"]["name"]: x for x in md["topics_with_message_count"]}
    assert {k: v["message_count"] for k, v in topics.items()} == {k: len(v) for k, v in stamps.items()}
    for name, reliability, depth in [
        ("/imu/data", "best_effort", 5),
        ("/gps/fix", "best_effort", 5),
        ("/odometry/filtered", "reliable", 10),
        ("/diagnostics", "reliable", 10),
    ]:
        tm = topics[name]["topic_metadata"]
        assert tm["serialization_format"] == "cdr"
        assert tm["type_description_hash"].startswith("RIHS01_")
        qos = tm["offered_qos_profiles"]
        assert isinstance(qos, list) and len(qos) == 1  # v9: a YAML list of dicts, not a string
        q = qos[0]
        assert q["reliability"] == reliability
        assert q["history"] == "keep_last"
        assert q["depth"] == depth
        assert q["durability"] == "volatile"
        assert q["liveliness"] == "automatic"
        assert q["deadline"] == {"sec": 9223372036, "nsec": 854775807}
        assert q["avoid_ros_namespace_conventions"] is False


def test_writer_errors(tmp_path):
    path = tmp_path / "bag"
    with BagWriter(path) as w:
        w.add_topic("/imu/data", tp.MSGTYPE_IMU)
        w.add_topic("/imu/data", tp.MSGTYPE_IMU)  # identical: no-op
        with pytest.raises(BagError, match="already added"):
            w.add_topic("/imu/data", tp.MSGTYPE_IMU, qos="reliable")
        with pytest.raises(BagError, match="unknown QoS"):
            w.add_topic("/x", tp.MSGTYPE_IMU, qos="fast")
        with pytest.raises(BagError, match="unknown message type"):
            w.add_topic("/x", "my_msgs/msg/Nope")
        with pytest.raises(BagError, match="was not added"):
            w.write("/nope", m.imu_to_msg(w.types, _imu(1.0)), 1)
        with pytest.raises(BagError, match="has type"):
            w.write("/imu/data", m.fix_to_msg(w.types, _fix(1.0)), 1)
        w.write("/imu/data", m.imu_to_msg(w.types, _imu(1.0)), 1_000_000_000)
        assert w.message_count("/imu/data") == 1
    with pytest.raises(BagError, match="exists already"):
        BagWriter(path).open()
    with BagWriter(path, overwrite=True) as w:  # replaces a bag directory
        w.add_topic("/imu/data", tp.MSGTYPE_IMU)
    with BagReader(path) as r:
        assert r.message_count("/imu/data") == 0
    other = tmp_path / "not_a_bag"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(BagError, match="not overwriting"):
        BagWriter(other, overwrite=True).open()
    assert (other / "notes.txt").exists()


@pytest.mark.parametrize("exc_type", [RuntimeError, KeyboardInterrupt])
def test_writer_leaves_readable_bag_after_exception(tmp_path, exc_type):
    path = tmp_path / "interrupted"
    with pytest.raises(exc_type), BagWriter(path) as w:
        w.add_topic("/imu/data", tp.MSGTYPE_IMU)
        for k in range(7):
            ns = T0_NS + k * DT_NS
            w.write("/imu/data", m.imu_to_msg(w.types, _imu(tp.ns_to_t(ns))), ns)
        raise exc_type("stop")
    assert _load_metadata(path)["message_count"] == 7
    with BagReader(path) as r:
        assert [ns for _, ns, _ in r.messages()] == [T0_NS + k * DT_NS for k in range(7)]


@pytest.mark.skipif(not hasattr(signal, "SIGINT") or os.name != "posix", reason="needs POSIX signals")
def test_sigint_during_record_write_is_deferred(tmp_path, monkeypatch):
    """A Ctrl-C that arrives inside rosbags' write is raised only after the record is complete."""
    path = tmp_path / "sigint"
    with pytest.raises(KeyboardInterrupt), BagWriter(path) as w:
        w.add_topic("/imu/data", tp.MSGTYPE_IMU)
        inner = w._writer
        original = inner.write
        calls = []

        def write_with_sigint(conn, ts, data):
            calls.append(ts)
            if len(calls) == 3:
                os.kill(os.getpid(), signal.SIGINT)  # handler runs while "inside" the record write
                for _ in range(1000):  # give the interpreter a chance to run the handler here
                    pass
            original(conn, ts, data)

        monkeypatch.setattr(inner, "write", write_with_sigint)
        for k in range(10):
            w.write("/imu/data", m.imu_to_msg(w.types, _imu(1.0 + k)), 1_000_000_000 * (k + 1))
    assert len(calls) == 3  # interrupted right after the third message was written
    with BagReader(path) as r:
        assert r.message_count("/imu/data") == 3
        assert len(list(r.messages())) == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


# --------------------------------------------------------------------------- the real husky bag


@needs_husky
def test_husky_topics_counts_and_conversions():
    md = _load_metadata(HUSKY)
    meta_counts = {x["topic_metadata"]["name"]: x["message_count"] for x in md["topics_with_message_count"]}
    with BagReader(HUSKY) as r:
        assert r.topics() == {
            "/imu/data": "sensor_msgs/msg/Imu",
            "/fix": "sensor_msgs/msg/NavSatFix",
            "/husky_velocity_controller/odom": "nav_msgs/msg/Odometry",
        }
        for topic, n in meta_counts.items():
            assert r.message_count(topic) == n
        assert r.message_count() == md["message_count"]

        counts = dict.fromkeys(meta_counts, 0)
        first_imu = None
        fixes = []
        for topic, _ns, msg in r.messages():
            counts[topic] += 1
            if topic == "/imu/data" and first_imu is None:
                first_imu = m.imu_from_msg(msg)
            elif topic == "/fix":
                fixes.append(m.fix_from_msg(msg))
        assert counts == meta_counts

    assert isinstance(first_imu, tp.ImuSample)
    assert np.linalg.norm(first_imu.f_ib_b) == pytest.approx(9.8, abs=0.3)
    assert abs(first_imu.f_ib_b[1]) > 9.0  # mounting: gravity on +y (data/README.md)
    assert first_imu.orientation_xyzw is not None
    assert np.linalg.norm(first_imu.orientation_xyzw) == pytest.approx(1.0, abs=1e-3)
    assert first_imu.frame_id == "imu_link"

    assert len(fixes) == meta_counts["/fix"]
    assert all(f.status == tp.STATUS_SBAS_FIX and f.is_valid() for f in fixes)
    assert all(f.cov_type == tp.COVARIANCE_TYPE_APPROXIMATED for f in fixes)
    lat = np.degrees([f.lat_rad for f in fixes])
    assert 42.0 < lat.min() <= lat.max() < 43.0  # the recording site, deg
    sigma = np.sqrt([f.cov_enu[0, 0] for f in fixes])
    assert 0.7 < sigma.min() <= sigma.max() < 1.8


@needs_husky
def test_husky_single_mcap_file():
    mcap = next(HUSKY.glob("*.mcap"))
    with BagReader(mcap) as r:
        assert r.message_count("/fix") == 989
        _, ns, msg = next(iter(r.messages(["/fix"])))
        assert ns > 0 and msg.status.status == tp.STATUS_SBAS_FIX


# --------------------------------------------------------------------------- BagError


def _assert_one_line(err: pytest.ExceptionInfo) -> None:
    text = str(err.value)
    assert text and "\n" not in text


def test_bag_error_missing_path(tmp_path):
    with pytest.raises(BagError, match="no such file") as err:
        BagReader(tmp_path / "nope")
    _assert_one_line(err)


def test_bag_error_empty_directory(tmp_path):
    with pytest.raises(BagError, match="not a rosbag2 bag") as err:
        BagReader(tmp_path)
    _assert_one_line(err)


def test_bag_error_bad_metadata_and_unknown_file(tmp_path):
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: [\n")
    with pytest.raises(BagError, match="unreadable bag") as err:
        BagReader(tmp_path)
    _assert_one_line(err)
    other = tmp_path / "data.txt"
    other.write_text("hello")
    with pytest.raises(BagError, match="unreadable bag") as err:
        BagReader(other)
    _assert_one_line(err)


def _copy_bag(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    for p in dst.iterdir():
        p.chmod(0o644)
    return next(dst.glob("*.mcap"))


@pytest.mark.parametrize("source", ["written", "husky"])
def test_truncated_mcap_reads_up_to_the_cut(tmp_path, source):
    """A cut MCAP file (no footer, no summary): its intact chunks are read, ``damage`` says what is lost.

    Was refused whole (rosbags needs the footer). ``husky``: a bag of ``ros2 bag record``'s MCAP writer.
    """
    if source == "husky":
        if not HUSKY.is_dir():
            pytest.skip("husky bag not available")
        src = HUSKY
    else:
        src = tmp_path / "src"
        _write_sample_bag(src, n=2000)
    with BagReader(src) as r:
        whole = [(t, ns, bytes(d)) for t, ns, d in r.raw_messages()]
    mcap = _copy_bag(src, tmp_path / "cut")
    size = mcap.stat().st_size
    with mcap.open("r+b") as f:
        f.truncate(size // 2)
    with BagReader(tmp_path / "cut") as r:
        part = [(t, ns, bytes(d)) for t, ns, d in r.raw_messages()]
        assert r.message_count() == len(part)
        assert r.damage is not None and "\n" not in r.damage and "lost: at least" in r.damage
    assert 0 < len(part) < len(whole)
    assert sorted(part) == sorted(whole[: len(part)]) or set(part) <= set(whole)


@needs_husky
def test_corrupt_mcap_raises_only_bag_error(tmp_path):
    """Garbage in the middle of the data: BagError (at open or while reading), nothing else."""
    mcap = _copy_bag(HUSKY, tmp_path / "bad")
    size = mcap.stat().st_size
    with mcap.open("r+b") as f:
        f.seek(size // 3)
        f.write(b"\xa5" * 4096)
    with pytest.raises(BagError) as err:
        with BagReader(tmp_path / "bad") as r:
            for _ in r.messages():
                pass
    _assert_one_line(err)


def test_bag_error_missing_topic(sample_bag):
    path, _ = sample_bag
    with BagReader(path) as r:
        assert r.require_topic("/imu/data") == tp.MSGTYPE_IMU
        with pytest.raises(BagError, match=r"no topic /fix \(topics: /diagnostics, /gps/fix") as err:
            r.require_topic("/fix")
        _assert_one_line(err)
        with pytest.raises(BagError, match="no topic /fix"):
            r.messages(["/imu/data", "/fix"])
        with pytest.raises(BagError, match="no topic /fix"):
            r.message_count("/fix")


# --------------------------------------------------------------------------- conversions


def _assert_same(a, b) -> None:
    """Field-by-field exact equality of two plain dataclasses."""
    for name in a.__slots__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert isinstance(y, np.ndarray) and isinstance(x, np.ndarray), name
            assert x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            assert type(x) is type(y) and x == y, name


def _through_cdr(msg):
    ts = bagmod.typestore()
    return ts.deserialize_cdr(ts.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)


@pytest.mark.parametrize("t", [tp.ns_to_t(T0_NS), 12.345, tp.ns_to_t(987_654_321), 1432235497.988949])
@pytest.mark.parametrize("via_cdr", [False, True])
def test_round_trip_plain_msg_plain_is_exact(t, via_cdr):
    types = msg_types()
    wire = _through_cdr if via_cdr else (lambda x: x)
    for s in (_imu(t, True), _imu(t, False)):
        back = m.imu_from_msg(wire(m.imu_to_msg(types, s)))
        _assert_same(s, back)
    o = _odom(t)
    _assert_same(o, m.odom_from_msg(wire(m.odom_to_msg(types, o))))

    f = _fix(t)
    back = m.fix_from_msg(wire(m.fix_to_msg(types, f)))
    for name in ("lat_rad", "lon_rad"):  # deg <-> rad is a float multiplication: within one ulp
        x, y = getattr(f, name), getattr(back, name)
        assert abs(x - y) <= np.spacing(abs(x)), name
        setattr(back, name, x)
    _assert_same(f, back)

    t_back, statuses = m.diagnostics_from_msg(wire(m.diagnostics_to_msg(types, t, _diag())))
    assert t_back == t
    for a, b in zip(_diag(), statuses, strict=True):
        _assert_same(a, b)


def test_msg_to_plain_does_not_alias_message_arrays():
    types = msg_types()
    msg = m.odom_to_msg(types, _odom(1.0))
    o = m.odom_from_msg(msg)
    o.pose_cov[0, 0] = -7.0
    assert msg.pose.covariance[0] == 0.0


def test_imu_covariances_and_rep145():
    types = msg_types()
    msg = m.imu_to_msg(
        types, _imu(1.0, False), accel_cov=np.eye(3) * 4e-4, gyro_cov=np.diag([1e-6, 2e-6, 3e-6])
    )
    assert msg.orientation_covariance[0] == -1.0
    q = msg.orientation
    assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)
    assert list(msg.linear_acceleration_covariance) == [4e-4, 0, 0, 0, 4e-4, 0, 0, 0, 4e-4]
    assert list(msg.angular_velocity_covariance[[0, 4, 8]]) == [1e-6, 2e-6, 3e-6]
    # all-zero quaternion without the -1 flag is also "no orientation"
    msg2 = m.imu_to_msg(types, _imu(1.0, True))
    msg2.orientation.x = msg2.orientation.y = msg2.orientation.z = msg2.orientation.w = 0.0
    assert m.imu_from_msg(msg2).orientation_xyzw is None


def test_time_helpers():
    types = msg_types()
    for ns in (0, 1, 999_999_999, 1_000_000_000, T0_NS, 1_432_235_497_988_949_060, -1, -1_500_000_000):
        stamp = m.ns_to_stamp(types, ns)
        assert 0 <= stamp.nanosec < 1_000_000_000
        assert m.stamp_to_ns(stamp) == ns
    assert (m.ns_to_stamp(types, -1).sec, m.ns_to_stamp(types, -1).nanosec) == (-1, 999_999_999)
    # whole-ns times round-trip exactly through float seconds when float resolution allows (< 2^23 s)
    rng = np.random.default_rng(1)
    for ns in rng.integers(0, 8_000_000 * 10**9, 2000):
        assert tp.t_to_ns(tp.ns_to_t(int(ns))) == int(ns)
    # Unix-time floats round-trip exactly through ns
    for t in rng.uniform(1.0e9, 2.0e9, 2000):
        assert tp.ns_to_t(tp.t_to_ns(float(t))) == float(t)
    assert tp.t_to_ns(0.5) == 500_000_000
    assert tp.t_to_ns(-0.25) == -250_000_000
    with pytest.raises(ValueError, match="finite"):
        tp.t_to_ns(float("nan"))


def test_fix_validity_and_constants():
    f = _fix(1.0)
    assert f.is_valid()
    f.status = tp.STATUS_NO_FIX
    assert not f.is_valid()
    f.status = tp.STATUS_UNKNOWN
    assert not f.is_valid()
    f.status, f.lat_rad = tp.STATUS_FIX, float("nan")
    assert not f.is_valid()
    nav = bagmod.typestore().types["sensor_msgs/msg/NavSatStatus"]
    fixt = bagmod.typestore().types["sensor_msgs/msg/NavSatFix"]
    diag = bagmod.typestore().types["diagnostic_msgs/msg/DiagnosticStatus"]
    for name in ("STATUS_UNKNOWN", "STATUS_NO_FIX", "STATUS_FIX", "STATUS_SBAS_FIX", "STATUS_GBAS_FIX"):
        assert getattr(tp, name) == getattr(nav, name)
    for name in ("SERVICE_GPS", "SERVICE_GLONASS", "SERVICE_COMPASS", "SERVICE_GALILEO"):
        assert getattr(tp, name) == getattr(nav, name)
    for name in ("UNKNOWN", "APPROXIMATED", "DIAGONAL_KNOWN", "KNOWN"):
        assert getattr(tp, "COVARIANCE_TYPE_" + name) == getattr(fixt, "COVARIANCE_TYPE_" + name)
    for name in ("OK", "WARN", "ERROR", "STALE"):
        assert getattr(tp, "DIAG_" + name) == getattr(diag, name) == getattr(tp.DiagStatus, name)


def test_msgtypes_builds_messages_with_rclpy_style_byte_fields():
    """rclpy takes ``byte`` fields as length-1 bytes; reading accepts both forms."""
    types = m.MsgTypes(**{**msg_types().__dict__, "byte_as_bytes": True})
    calls = []

    class FakeStatus:
        def __init__(self, **kw):
            calls.append(kw)
            self.__dict__.update(kw)

    types = m.MsgTypes(**{**types.__dict__, "DiagnosticStatus": FakeStatus})
    msg = m.diagnostics_to_msg(types, 2.0, _diag())
    assert calls[0]["level"] == b"\x01"
    _, statuses = m.diagnostics_from_msg(msg)
    assert [s.level for s in statuses] == [tp.DIAG_WARN, tp.DIAG_OK]


@pytest.mark.parametrize("n_statuses", [0, 1, 3])
def test_diagnostics_cdr_encoder_gives_the_serialiser_bytes(n_statuses):
    from insgps_ros.graph.cdr import diagnostics_to_cdr

    statuses = [
        tp.DiagStatus(
            f"insgps_ros: fusion{'x' * k}",
            k % 3,
            "GNSS outage" * k,
            "hw" * k,
            {f"k{j}": "v" * j for j in range(k + 2)},
        )
        for k in range(n_statuses)
    ]
    ts = bagmod.typestore()
    ref = ts.serialize_cdr(
        m.diagnostics_to_msg(msg_types(), 1.7e9 + 0.123456789, statuses), tp.MSGTYPE_DIAGNOSTIC_ARRAY
    )
    assert diagnostics_to_cdr(1.7e9 + 0.123456789, statuses) == bytes(ref)
