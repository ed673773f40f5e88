"""The benchmark's functions on tiny bags, and the fast paths of issue 5 against the plain ones.

The fast paths (scalar mechanisation and frame conversions, CDR codecs, lazy
bag messages, direct MCAP append) must give the results of the code they
replace: checked here against straightforward numpy/rosbags versions, and
end to end against the reference path recorded before the optimisations.
"""

from __future__ import annotations

import copy
import json
import math
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

from insgps_ros import bag as bagmod
from insgps_ros.bag import BagMessage, BagReader, BagWriter, decoded, msg_types, typestore
from insgps_ros.bag import writer as bag_writer
from insgps_ros.graph import cdr
from insgps_ros.graph import msgs as m
from insgps_ros.graph import types as tp
from insgps_ros.graph.frames import MapFrame, nav_to_fix, nav_to_odom, odom_to_nav
from insgps_ros.nav import earth
from insgps_ros.nav.rotation import dcm_to_quat, euler_to_dcm, quat_to_dcm, skew
from insgps_ros.nav.strapdown import NavState, body_rotation, earth_rotation, mechanise
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import bench  # noqa: E402

RNG = np.random.default_rng(5)


# --------------------------------------------------------------------------- the benchmark's functions


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """20 s of harbour patrol at 100 Hz, made as the benchmark makes its bags."""
    return bench.simulated_bag(tmp_path_factory.mktemp("bench"), 20.0)


def test_simulated_bag_is_cached(tiny):
    stamp = (tiny / "bench_input.json").stat().st_mtime_ns
    assert bench.simulated_bag(tiny.parent, 20.0) == tiny
    assert (tiny / "bench_input.json").stat().st_mtime_ns == stamp  # reused, not re-simulated


def test_bench_functions_and_table(tiny, tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "SETTLE_TIME", 5.0)
    replay = bench.replay_in_subprocess(tiny, tmp_path / "out", keep=True)
    assert replay["imu_samples"] == 2000
    assert replay["bag_duration_s"] == pytest.approx(20.0, abs=0.05)
    assert replay["realtime_factor"] > 1.0 and 50.0 < replay["peak_rss_mb"] < 1000.0
    assert replay["written"]["/odometry/filtered"] > 1000
    smoothed = bench.replay_in_subprocess(tiny, tmp_path / "smoothed", smooth=True)
    assert smoothed["written"]["/odometry/smoothed"] > 1000 and not (tmp_path / "smoothed").exists()
    rows = bench.path_rows(tmp_path / "out")
    assert 10 <= len(rows) <= 20 and all(len(r) == 7 for r in rows)
    assert bench.truth_rms(tmp_path / "out", rows) < 20.0

    timing = {}
    for rate, bag in ((100.0, tiny), (400.0, bench.simulated_bag(tiny.parent, 12.0, rate=400.0))):
        events = bench.read_inputs(bag, bag / SIM_PARAMS_FILE)
        assert sum(is_imu for is_imu, _ in events) == round(rate * (20.0 if rate == 100.0 else 12.0))
        t = bench.time_components(events, bag / SIM_PARAMS_FILE)
        assert 0.0 < t["median_ms"] <= t["p99_ms"] <= t["max_ms"]
        assert t["fix_messages"] > 5
        timing[f"{rate:g}"] = t | {"duration_s": 20.0}
    results = {
        "machine": bench.machine(),
        "targets": bench.TARGETS,
        "scenario": bench.SCENARIO,
        "seed": bench.SEED,
        "replay": replay,
        "replay_smooth": smoothed,
        "timing": timing,
        "memory": {"20": replay["peak_rss_mb"], "3600": replay["peak_rss_mb"]},
        "accuracy": {"status": "no reference", "rms_h_m": 1.0},
        "live": [  # the shape bench.live_run gives (its runs take minutes: make bench only)
            {
                "imu_rate_hz": 100.0,
                "mode": "internal",
                "spin_period_s": 0.02,
                "cpu_percent": {"fusion_node": 4.5},
                "lost": 0,
                "expected_outputs": 5501,
                "latency_ms": {"median": 12.0, "p99": 24.0, "max": 40.0},
            }
        ],
    }
    table = bench.format_table(results)
    want = ("(a) offline replay", "x real time", "with --smooth: CPU", "(b) ins + fusion", "400 Hz", "60 min")
    for text in want:
        assert text in table
    assert "spin_period 0.02 s (default): 4.5 % (target <= 5 %: met); zero loss: met" in table


def test_wakeup_bench_measures_cold_and_warm_calls(capsys):
    import wakeup

    cold, warm = wakeup.cold_warm(lambda: sum(range(1000)), 0.001, 5)
    assert cold > 0.0 and warm > 0.0
    assert wakeup.main(["--sleep", "0.001", "--repeats", "3", "--no-ros"]) == 0
    rows = capsys.readouterr().out.splitlines()[2:]
    assert len(rows) == len(wakeup.live_path_calls(ros=False)) and all(len(r.split()) >= 4 for r in rows)


def test_child_replay_entry_point(tmp_path):
    """``bench.py --child-replay``: what each measured replay runs in its fresh process."""
    bag = bench.simulated_bag(tmp_path, 8.0)
    out = tmp_path / "child"
    assert bench.main(["--child-replay", str(bag), str(out), str(bag / SIM_PARAMS_FILE)]) == 0
    assert (out / "metadata.yaml").is_file()


def test_input_fingerprint_tells_a_changed_simulation_from_rounding(tiny):
    """The reference's input check: last-bit noise passes, a changed simulation does not."""
    mine = bench.input_fingerprint(tiny)
    assert mine["imu"]["count"] == 2000 and mine["fix"]["count"] > 10
    assert bench.input_difference(mine, mine) is None
    rounded = json.loads(json.dumps(mine))
    rounded["imu"]["sum"] = [x * (1 + 1e-13) for x in rounded["imu"]["sum"]]
    assert bench.input_difference(rounded, mine) is None
    changed = json.loads(json.dumps(mine))
    changed["imu"]["sum"][1] += 0.01  # one more 0.01 m/s^2 on one sample of f_x
    assert "imu column 1 sum" in bench.input_difference(changed, mine)
    changed = json.loads(json.dumps(mine))
    changed["fix"]["count"] -= 1
    assert bench.input_difference(changed, mine).startswith("fix:")


def test_replay_matches_the_reference_path(tmp_path):
    """Accuracy is unchanged by the optimisations: the path equals the one recorded before them."""
    duration = 120.0
    ref = bench.reference_file(duration)
    assert ref.is_file(), "record it with: python bench/bench.py --write-reference (code before a change)"
    bag = bench.simulated_bag(tmp_path, duration)
    out = tmp_path / "out"
    replay_bag(bag, out, bag / SIM_PARAMS_FILE)
    result = bench.compare_reference(out, bench.input_fingerprint(bag), ref)
    assert result["status"].startswith("same path"), result["status"]
    assert result["compared_epochs"] == result["reference_epochs"] > 100, result
    assert result["max_dp_m"] < 1e-3 and result["max_dv_m_s"] < 1e-4, result
    assert result["rms_h_m"] == pytest.approx(result["reference_rms_h_m"], abs=1e-4)


# --------------------------------------------------------------------------- scalar navigation maths


def _mechanise_matrix(state: NavState, f: np.ndarray, w: np.ndarray, t: float) -> NavState:
    """The mechanisation with 3x3 products, as it was before the scalar version (Groves 5.73-5.86)."""
    tau = t - state.t
    C_new_old, C_avg = body_rotation(np.asarray(w, float) * tau)
    C_old = state.C_b_e
    Om = skew(earth.OMEGA_IE_E)
    C_bar = C_old @ C_avg - 0.5 * tau * (Om @ C_old)
    v_new = state.v_e + (C_bar @ f + earth.gravity_ecef(state.r_e) - 2.0 * (Om @ state.v_e)) * tau
    r_new = state.r_e + 0.5 * tau * (state.v_e + v_new)
    return NavState(t, r_new, v_new, earth_rotation(tau) @ C_old @ C_new_old)


def _state() -> NavState:
    lat, lon = math.radians(59.9), math.radians(10.73)
    C = earth.C_n_e(lat, lon) @ euler_to_dcm(0.05, -0.02, 1.1)
    return NavState(10.0, earth.geodetic_to_ecef(lat, lon, 3.0), np.array([2.0, -1.0, 0.1]), C)


def test_scalar_mechanise_equals_matrix_form():
    a = b = _state()
    for k in range(1, 2001):
        f = np.array([0.3, -0.2, 9.81]) + 0.5 * RNG.standard_normal(3)
        w = 0.2 * RNG.standard_normal(3) * (k % 7 != 0)  # also exactly zero rates (series branch)
        t = 10.0 + 0.01 * k + 1e-4 * RNG.standard_normal()
        a, b = mechanise(a, f, w, t), _mechanise_matrix(b, f, w, t)
    assert a.t == b.t
    np.testing.assert_allclose(a.r_e, b.r_e, rtol=0, atol=1e-7)
    np.testing.assert_allclose(a.v_e, b.v_e, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.C_b_e, b.C_b_e, rtol=0, atol=1e-13)
    # array-likes are accepted as before
    c = mechanise(_state(), [0.0, 0.0, 9.8], (0.0, 0.0, 0.01), 10.01)
    d = mechanise(_state(), np.array([0.0, 0.0, 9.8]), np.array([0.0, 0.0, 0.01]), 10.01)
    np.testing.assert_array_equal(c.r_e, d.r_e)


def test_scalar_earth_and_rotation_fast_paths_equal_vectorised():
    lat = RNG.uniform(-1.5, 1.5, 200)
    lon = RNG.uniform(-3.1, 3.1, 200)
    h = RNG.uniform(-100.0, 1e5, 200)
    r = earth.geodetic_to_ecef(lat, lon, h)
    la, lo, hh = earth.ecef_to_geodetic(r)  # vectorised
    C = earth.C_e_n(lat, lon)
    for k in range(len(lat)):
        one = earth.ecef_to_geodetic(r[k])
        assert all(isinstance(x, np.float64) for x in one)
        np.testing.assert_allclose(one, (la[k], lo[k], hh[k]), rtol=0, atol=1e-8)
        np.testing.assert_allclose(earth.C_e_n(float(lat[k]), float(lon[k])), C[k], rtol=0, atol=1e-15)
        np.testing.assert_allclose(earth.gravity_ecef(r[k]), earth.gravity_ecef(r[k : k + 1])[0], rtol=1e-14)
    for _ in range(200):
        q = RNG.standard_normal(4)
        D = quat_to_dcm(q)
        np.testing.assert_allclose(dcm_to_quat(D), dcm_to_quat(D[None])[0], rtol=0, atol=1e-15)


def test_frame_conversions_equal_their_matrix_form():
    nav = _state()
    w = np.array([0.01, -0.02, 0.03])
    o = nav_to_odom(nav, w)
    C_e_b = nav.C_b_e.T
    np.testing.assert_allclose(o.linear, C_e_b @ nav.v_e, rtol=0, atol=1e-14)
    np.testing.assert_allclose(o.angular, w - C_e_b @ earth.OMEGA_IE_E, rtol=0, atol=1e-18)
    np.testing.assert_allclose(o.orientation_xyzw, dcm_to_quat(nav.C_b_e[None])[0], rtol=0, atol=1e-15)
    back = odom_to_nav(o)
    np.testing.assert_allclose(back.C_b_e, nav.C_b_e, rtol=0, atol=1e-15)
    np.testing.assert_allclose(back.v_e, nav.v_e, rtol=0, atol=1e-14)
    assert back.r_e is not o.position
    assert not nav_to_odom(nav).angular.any()

    A = RNG.standard_normal((18, 18))
    P = A @ A.T
    frame = MapFrame.at(math.radians(59.9), math.radians(10.7), 0.0)
    odom = frame.odom(nav, w, P[:9, :9], 1e-3, "base_link", "map")
    R = np.zeros((6, 9))
    R[0:3, 0:3] = R[3:6, 6:9] = frame.C_e_map
    np.testing.assert_allclose(odom.pose_cov, R @ P[:9, :9] @ R.T, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(odom.twist_cov[:3, :3], C_e_b @ P[3:6, 3:6] @ C_e_b.T, rtol=1e-13, atol=1e-12)
    np.testing.assert_array_equal(odom.twist_cov[3:, 3:], 1e-6 * np.eye(3))
    np.testing.assert_allclose(odom.position, frame.C_e_map @ (nav.r_e - frame.r0_e), rtol=0, atol=1e-9)
    np.testing.assert_allclose(odom.linear, C_e_b @ nav.v_e, rtol=0, atol=1e-14)

    fix = nav_to_fix(nav, P[:3, :3], "base_link")
    lat, lon, alt = earth.ecef_to_geodetic(nav.r_e[None])
    Cn = earth.C_e_n(lat[0], lon[0])
    assert (fix.lat_rad, fix.lon_rad) == pytest.approx((lat[0], lon[0]), abs=1e-15)
    assert fix.alt_m == pytest.approx(alt[0], abs=1e-8)
    np.testing.assert_allclose(fix.cov_enu, Cn @ P[:3, :3] @ Cn.T, rtol=1e-13, atol=1e-12)


# --------------------------------------------------------------------------- CDR codecs


@pytest.mark.parametrize("frame_id", ["", "a", "imu", "imu_link", "base_link_x", "ümlaut"])
def test_cdr_encoders_and_decoders_equal_rosbags(frame_id):
    ts, T = typestore(), msg_types()
    for t in (0.0, 12.345, 1.7e9 + 0.123456789, -3.25):
        o = tp.Odom(t, frame_id, frame_id[::-1] + "c", *(RNG.standard_normal(n) for n in (3, 4, 3, 3)),
                   RNG.standard_normal((6, 6)), RNG.standard_normal((6, 6)))  # fmt: skip
        ref = bytes(ts.serialize_cdr(m.odom_to_msg(T, o), tp.MSGTYPE_ODOMETRY))
        assert cdr.odom_to_cdr(o) == ref and cdr.MSG_TO_CDR[tp.MSGTYPE_ODOMETRY](m.odom_to_msg(T, o)) == ref
        _same_plain(cdr.odom_from_cdr(ref), m.odom_from_msg(ts.deserialize_cdr(ref, tp.MSGTYPE_ODOMETRY)))
        for q in (None, RNG.standard_normal(4), np.zeros(4)):
            s = tp.ImuSample(t, RNG.standard_normal(3), RNG.standard_normal(3), q, frame_id)
            for covs in (
                {},
                {"accel_cov": np.eye(3), "gyro_cov": RNG.standard_normal(9), "orientation_cov": np.eye(3)},
            ):
                msg = m.imu_to_msg(T, s, **covs)
                ref = bytes(ts.serialize_cdr(msg, tp.MSGTYPE_IMU))
                assert cdr.imu_to_cdr(s, **covs) == ref and cdr.MSG_TO_CDR[tp.MSGTYPE_IMU](msg) == ref
                _same_plain(cdr.imu_from_cdr(ref), m.imu_from_msg(ts.deserialize_cdr(ref, tp.MSGTYPE_IMU)))
        for status, service, cov_type in ((-2, 0, 0), (-1, 1, 1), (0, 15, 2), (2, 65535, 3)):
            f = tp.GnssFix(
                t, 1.04, 0.18, 12.5, RNG.standard_normal((3, 3)), cov_type, status, service, frame_id
            )
            msg = m.fix_to_msg(T, f)
            ref = bytes(ts.serialize_cdr(msg, tp.MSGTYPE_NAVSATFIX))
            assert cdr.fix_to_cdr(f) == ref and cdr.MSG_TO_CDR[tp.MSGTYPE_NAVSATFIX](msg) == ref
            _same_plain(cdr.fix_from_cdr(ref), m.fix_from_msg(ts.deserialize_cdr(ref, tp.MSGTYPE_NAVSATFIX)))


def _same_plain(a, b):
    assert type(a) is type(b)
    for name in type(a).__slots__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            assert x == y, name


def test_cdr_decoders_reject_big_endian_and_short_data():
    odom = tp.Odom(1.0, "map", "b", *(np.zeros(n) for n in (3, 4, 3, 3)), np.eye(6), np.eye(6))
    ref = cdr.odom_to_cdr(odom)
    with pytest.raises(ValueError):
        cdr.odom_from_cdr(b"\x00\x00" + ref[2:])  # big-endian encapsulation
    with pytest.raises((ValueError, Exception)):
        cdr.imu_from_cdr(ref[:20])


# --------------------------------------------------------------------------- lazy messages and raw copies


def _write(path: Path, n: int = 50, **options: object) -> None:
    T = msg_types()
    with BagWriter(path, **options) as w:  # type: ignore[arg-type]
        w.add_topic("/imu/data", tp.MSGTYPE_IMU)
        w.add_topic("/odom", tp.MSGTYPE_ODOMETRY, "reliable")
        for k in range(n):
            t = 100.0 + 0.01 * k
            w.write("/imu/data", m.imu_to_msg(T, tp.ImuSample(t, np.full(3, k), np.ones(3))), tp.t_to_ns(t))
            o = tp.Odom(t, "map", "base_link", np.full(3, k), np.array([0, 0, 0, 1.0]), *np.zeros((2, 3)),
                       np.eye(6), np.eye(6))  # fmt: skip
            w.write_cdr("/odom", cdr.odom_to_cdr(o), tp.t_to_ns(t))


def test_bag_messages_are_lazy_and_copied_raw(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    _write(src)
    with BagReader(src) as r, BagWriter(dst) as w:
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype)
        for topic, ns, msg in r.messages():
            assert type(msg) is BagMessage and msg.__cdr__ is not None
            w.write(topic, msg, ns)  # copied as bytes
            assert msg.__cdr__ is not None  # still not decoded
            if topic == "/imu/data":
                s = m.imu_from_msg(msg)  # decoded from the bytes
                assert msg.__cdr__ is not None and s.f_ib_b[0] == round((s.t - 100.0) / 0.01)
    with BagReader(src) as a, BagReader(dst) as b:
        for (ta, na, ma), (tb, nb, mb) in zip(a.messages(), b.messages(), strict=True):
            assert (ta, na) == (tb, nb) and ma.__cdr__ == mb.__cdr__


def test_bag_message_behaves_like_the_rosbags_message(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    _write(src, n=3)
    with BagReader(src) as r:
        _, ns, msg = next(iter(r.messages(["/odom"])))
        plain = typestore().deserialize_cdr(msg.__cdr__, tp.MSGTYPE_ODOMETRY)
        assert msg.__msgtype__ == tp.MSGTYPE_ODOMETRY
        assert msg.child_frame_id == "base_link" and msg.__cdr__ is None  # decoded on first use
        # (rosbags messages with array fields cannot be compared with ==, so compare their repr)
        assert repr(msg) == repr(plain) and "pose" in dir(msg)
        assert isinstance(decoded(msg), typestore().types[tp.MSGTYPE_ODOMETRY])
        assert repr(pickle.loads(pickle.dumps(msg))) == repr(plain) == repr(copy.deepcopy(msg))
        with pytest.raises(AttributeError):
            _ = msg.no_such_field
        msg.child_frame_id = "changed"  # a modified message is written as modified
        with BagWriter(dst) as w:
            w.add_topic("/odom", tp.MSGTYPE_ODOMETRY)
            w.write("/odom", msg, ns)
    with BagReader(dst) as r:
        assert next(iter(r.messages()))[2].child_frame_id == "changed"


def test_corrupt_message_bytes_raise_bag_error_when_decoded(tmp_path):
    msg = BagMessage(tp.MSGTYPE_ODOMETRY, b"\x00\x01\x00\x00\x05", typestore(), tmp_path)
    with pytest.raises(bagmod.BagError, match="corrupt bag data"):
        _ = msg.header
    with pytest.raises(bagmod.BagError, match="not CDR"):
        with BagWriter(tmp_path / "w") as w:
            w.add_topic("/odom", tp.MSGTYPE_ODOMETRY)
            w.write_cdr("/odom", b"xx", 1)


def test_direct_mcap_append_writes_what_rosbags_writes(tmp_path, monkeypatch):
    """The fast record append and rosbags' Writer.write give the same MCAP file (beyond 1 MiB chunks).

    Chunks closed by size only, as rosbags closes them (``chunk_span=None``; the 1 s span is the fast path's).
    """
    fast, slow = tmp_path / "fast" / "bag", tmp_path / "rosbags" / "bag"  # same name: same metadata
    _write(fast, n=1500, chunk_span=None)
    monkeypatch.setattr(bag_writer, "direct_mcap", lambda writer: None)  # where BagWriter.open looks
    _write(slow, n=1500, chunk_span=None)
    a, b = (next(p.glob("*.mcap")).read_bytes() for p in (fast, slow))
    assert len(a) > 1 << 20 and a == b
    assert (fast / "metadata.yaml").read_text() == (slow / "metadata.yaml").read_text()
