"""The package as a ROS user meets it (issue 13), offline and in-process: parameter files, frames,
datum, /tf, /odometry/gps, set_pose, diagnostics texts, report, small ones.

Each test fails on the code before issue 13. The process-level (live) half is
``test_live_user.py``; the README's commands and table are held in ``test_readme.py``.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from insgps_ros.analysis import Solution
from insgps_ros.bag import BagReader, BagWriter, typestore
from insgps_ros.graph.frames import MapFrame
from insgps_ros.graph.fusion import FusionComponent
from insgps_ros.graph.msgs import MsgTypes, fix_from_msg, odom_from_msg, pose_to_msg, stamp_to_ns, tf_from_msg
from insgps_ros.graph.params import load_params, parse, rcl_scalar, read_yaml
from insgps_ros.graph.types import DIAG_WARN, MSGTYPE_POSE_COV_STAMPED, SERVICE_GPS, PoseStamped
from insgps_ros.nav.earth import geodetic_to_ecef
from insgps_ros.nav.rotation import quat_to_dcm
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag
from insgps_ros.report import clipped_note, report_bag

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def planar(tmp_path_factory) -> Path:
    """40 s of paper_planar (seed 2) and its parameter file."""
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("user") / "planar", seed=2, duration=40.0)


def _params(bag: Path, tmp: Path, name: str = "params.yaml", **overrides: object) -> Path:
    doc = yaml.safe_load((bag / SIM_PARAMS_FILE).read_text())
    doc["/**"]["ros__parameters"].update(overrides)
    path = tmp / name
    path.write_text(yaml.safe_dump(doc))
    return path


def _read(bag: Path, topic: str) -> list:
    with BagReader(bag) as r:
        return [m for _, _, m in r.messages([topic])]


def _positions(bag: Path, topic: str) -> dict[int, np.ndarray]:
    return {stamp_to_ns(m.header.stamp): odom_from_msg(m).position for m in _read(bag, topic)}


# ----------------------------------------------------------------------------- 4. one file, two readers

#: Plain scalars where PyYAML (YAML 1.1) and rcl disagree, and some where they agree.
SCALARS = [
    "1e-4", "1E5", "1.0e-4", "-.5", "nan", "inf", "Infinity", "y", "n", "~", "null", "1_000",
    "0x10", "010", "08", "0b11", "yes", "on", "Off", "True", ".nan", "-.inf", "'1.0'", '"2"', "+7", "5.",
]  # fmt: skip


def test_parameter_files_are_read_with_rcls_types():
    """params.read_yaml gives every scalar the type and value real rcl gives it (--params-file)."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.node import Node

    text = "/**:\n  ros__parameters:\n" + "".join(f"    k{i}: {v}\n" for i, v in enumerate(SCALARS))
    ours = read_yaml(text)["/**"]["ros__parameters"]
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".yaml") as f:
        f.write(text)
        f.flush()
        context = rclpy.Context()
        rclpy.init(args=["probe", "--ros-args", "--params-file", f.name], context=context)
        try:
            node = Node("probe", context=context)
            rcl = {k: p.value for k, p in node._parameter_overrides.items()}
            node.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)
    for i, text_value in enumerate(SCALARS):
        got, want = ours[f"k{i}"], rcl[f"k{i}"]
        same = type(got) is type(want) and (got == want or (got != got and want != want))
        assert same, f"{text_value!r}: rcl reads {want!r} ({type(want).__name__}), we read {got!r}"


def test_1e_4_is_a_float_for_replay_and_bringup(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("/**:\n  ros__parameters:\n    imu.gyroscope_noise_density: 1e-4\n    datum: []\n")
    assert load_params(path)["imu.gyroscope_noise_density"] == 1e-4  # was "must be float, got '1e-4'"
    assert rcl_scalar("1e-4") == 1e-4 and rcl_scalar("~") == "~" and rcl_scalar("010") == 8


ORDERS = ["file-p", "p-file", "node-only-file-p", "node-only-p-file", "both-in-slash"]


@pytest.mark.parametrize("order", ORDERS)
def test_a_shadowed_p_is_predicted_as_rcl_resolves_it(tmp_path, order):
    """startup.shadowed_overrides replays rcl's order of parameter entries: it warns exactly when rcl
    gives the node another value than -p."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.node import Node

    from insgps_ros.ros.startup import parse_ros_args, shadowed_overrides

    doc: dict = {"/**": {"ros__parameters": {"imu_topic": "/imu/data"}}}
    if order == "both-in-slash":
        doc["/**"]["ros__parameters"]["ins.mode"] = "external"
    else:
        doc["fusion_node"] = {"ros__parameters": {"ins.mode": "external"}}
    if order.startswith("node-only"):
        del doc["/**"]
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    file_args, p_args = ["--params-file", str(path)], ["-p", "ins.mode:=internal"]
    args = file_args + p_args if order.endswith("file-p") or order == "both-in-slash" else p_args + file_args
    context = rclpy.Context()
    rclpy.init(args=["probe", "--ros-args", *args], context=context)
    try:
        node = Node("fusion_node", context=context)
        value = node._parameter_overrides["ins.mode"].value
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    warned = shadowed_overrides("fusion_node", parse_ros_args(args))
    assert bool(warned) == (value != "internal"), (order, value, warned)


# ----------------------------------------------------------------------------- 6. the datum


def test_datum_is_the_first_valid_fix_and_truth_shares_it(planar, tmp_path):
    """datum: [] -> the first valid fix, in /datum; truth and fused in one frame; report without --params."""
    explicit = tmp_path / "explicit"
    replay_bag(planar, explicit, planar / SIM_PARAMS_FILE)
    empty = tmp_path / "empty"
    replay_bag(planar, empty, _params(planar, tmp_path, datum=[]))
    first = next(f for f in map(fix_from_msg, _read(planar, "/gps/fix")) if f.is_valid())
    (datum,) = [fix_from_msg(m) for m in _read(empty, "/datum")]
    assert (datum.lat_rad, datum.lon_rad, datum.alt_m) == pytest.approx(
        (first.lat_rad, first.lon_rad, first.alt_m), abs=1e-12
    )
    # The simulated truth is in that frame too (the parameters written next to the bag say so).
    assert load_params(planar / SIM_PARAMS_FILE)["datum"] == pytest.approx(
        [math.degrees(first.lat_rad), math.degrees(first.lon_rad), first.alt_m], abs=1e-9
    )
    a = report_bag(explicit, tmp_path / "ra")  # the replay's own parameter file is not read here
    b = report_bag(empty, tmp_path / "rb")
    assert b["fused"]["rms_h"] == pytest.approx(a["fused"]["rms_h"], abs=1e-6)
    assert b["gnss"]["rms_h"] == pytest.approx(a["gnss"]["rms_h"], abs=1e-6)
    assert a["fused"]["rms_h"] < 5.0 and a["gnss"]["rms_h"] < 10.0
    # /odometry/filtered and /ground_truth/odom in one frame: no constant offset between them.
    fused, truth = (_positions(empty, t) for t in ("/odometry/filtered", "/ground_truth/odom"))
    offset = np.mean([fused[k][:2] - truth[k][:2] for k in sorted(set(fused) & set(truth))], axis=0)
    assert np.linalg.norm(offset) < 2.0, offset


# ----------------------------------------------------------------------------- 7. odom frame and /tf


def test_tf_map_odom_base_link_in_the_output_bag(planar, tmp_path):
    out = tmp_path / "tf"
    summary = replay_bag(planar, out, _params(planar, tmp_path, publish_tf=True))
    assert summary.written["/tf"] == summary.written["/odometry/filtered"] > 3000
    fused = [odom_from_msg(m) for m in _read(out, "/odometry/filtered")]
    tfs = [tf_from_msg(m) for m in _read(out, "/tf")]
    assert len(tfs) == len(fused)
    mo = np.array([t[0].translation for t in tfs])
    ob = np.array([t[1].translation for t in tfs])
    for (a, b), o in zip(tfs[::97], fused[::97], strict=True):
        frames = (a.frame_id, a.child_frame_id, b.frame_id, b.child_frame_id)
        assert frames == ("map", "odom", "odom", "base_link")
        assert a.t == b.t == o.t
        np.testing.assert_allclose(a.translation + b.translation, o.position, atol=1e-9)  # map->odom->base
        np.testing.assert_allclose(quat_to_dcm(b.rotation_xyzw), quat_to_dcm(o.orientation_xyzw), atol=1e-12)
        np.testing.assert_array_equal(a.rotation_xyzw, [0.0, 0.0, 0.0, 1.0])
    t = np.array([o.t for o in fused])
    v = np.array([quat_to_dcm(o.orientation_xyzw) @ o.linear for o in fused])
    p_map = np.array([o.position for o in fused])
    expected = 0.5 * np.diff(t)[:, None] * (v[1:] + v[:-1])
    jump_map = np.linalg.norm(np.diff(p_map, axis=0) - expected, axis=1)
    jump_odom = np.linalg.norm(np.diff(ob, axis=0) - expected, axis=1)
    assert jump_map.max() > 0.01  # the map pose jumps at the GNSS corrections
    assert jump_odom.max() < 1e-9  # odom -> base_link does not (REP-105)
    corrections = np.flatnonzero(np.linalg.norm(np.diff(mo, axis=0), axis=1) > 1e-9)
    fixes = {stamp_to_ns(m.header.stamp) for m in _read(planar, "/gps/fix")}
    stamps = [stamp_to_ns(m.header.stamp) for m in _read(out, "/odometry/filtered")]
    # map -> odom moves only at the outputs right after a fix (the corrections), never in between.
    assert corrections.size > 20
    assert all(any(abs(stamps[i] - f) <= 20_000_000 for f in fixes) for i in corrections)


def test_ins_odom_child_is_the_body_frame_after_the_mounting(planar, tmp_path):
    out = tmp_path / "ins"
    replay_bag(planar, out, _params(planar, tmp_path, **{"ins.mode": "external"}))
    for topic in ("/ins/odom", "/ins/reset", "/ins_free/odom"):
        msg = _read(out, topic)[0]
        assert (msg.header.frame_id, msg.child_frame_id) == ("earth", "base_link"), topic
    assert _read(out, "/ins/imu_bias")[0].header.frame_id == "base_link"


# ----------------------------------------------------------------------------- 12. /odometry/gps


def test_odometry_gps_is_the_fix_in_the_map_frame_at_the_body_origin(tmp_path):
    """harbour_patrol has a 2.5 m mast: /odometry/gps is the fix moved down the lever arm."""
    bag = simulate_bag("harbour_patrol", tmp_path / "hp", seed=1, duration=45.0)
    out = tmp_path / "out"
    replay_bag(bag, out, bag / SIM_PARAMS_FILE)
    lever = np.array(load_params(bag / SIM_PARAMS_FILE)["gnss.lever_arm"])
    assert lever[2] == pytest.approx(2.5)
    (d,) = [fix_from_msg(m) for m in _read(out, "/datum")]
    frame = MapFrame.at(d.lat_rad, d.lon_rad, d.alt_m)
    fixes = {stamp_to_ns(m.header.stamp): fix_from_msg(m) for m in _read(bag, "/gps/fix")}
    fused = {stamp_to_ns(m.header.stamp): odom_from_msg(m) for m in _read(out, "/odometry/filtered")}
    gps = _read(out, "/odometry/gps")
    assert len(gps) >= 30
    for m in gps:
        o = odom_from_msg(m)
        assert (o.frame_id, o.child_frame_id) == ("map", "base_link")
        fix = fixes[stamp_to_ns(m.header.stamp)]
        antenna = frame.position(geodetic_to_ecef(fix.lat_rad, fix.lon_rad, fix.alt_m))
        at = fused[max(k for k in fused if k <= stamp_to_ns(m.header.stamp))]
        np.testing.assert_allclose(o.position, antenna - quat_to_dcm(at.orientation_xyzw) @ lever, atol=0.02)
        np.testing.assert_allclose(np.diag(o.pose_cov)[:3], np.diag(fix.cov_enu), rtol=1e-3)
        assert np.all(np.diag(o.pose_cov)[3:] >= 1e6)  # orientation not measured


# ----------------------------------------------------------------------------- 12. set_pose


def test_set_pose_puts_the_filter_at_the_pose(planar, tmp_path):
    """A geometry_msgs/PoseWithCovarianceStamped on /set_pose (robot_localization's reset) in the bag."""
    params = _params(planar, tmp_path)
    ref = tmp_path / "ref"
    replay_bag(planar, ref, params)
    at_ns = 20_000_000_000  # 20 s
    fused_ref = _read(ref, "/odometry/filtered")
    before = [odom_from_msg(m) for m in fused_ref if stamp_to_ns(m.header.stamp) <= at_ns][-1]
    target = before.position + np.array([30.0, -20.0, 0.0])
    cov = np.diag([0.01, 0.01, 0.04, 1e6, 1e6, 1e6])  # orientation not given: kept
    ts = typestore()
    types = MsgTypes.from_typestore(ts)
    pose = PoseStamped(at_ns / 1e9, "map", target, np.array([0.0, 0.0, 0.0, 1.0]), cov)
    bag = tmp_path / "with_pose"
    with BagReader(planar) as r, BagWriter(bag) as w:
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype, "sensor" if name in ("/imu/data", "/gps/fix") else "reliable")
        w.add_topic("/set_pose", MSGTYPE_POSE_COV_STAMPED, "reliable")
        done = False
        for topic, ns, msg in r.messages():
            if not done and ns > at_ns:
                w.write("/set_pose", pose_to_msg(types, pose), at_ns)
                done = True
            w.write(topic, msg, ns)
    out = tmp_path / "out"
    lines: list[tuple[int, str]] = []
    replay_bag(bag, out, params, log=lambda level, line: lines.append((level, line)))
    outputs = _read(out, "/odometry/filtered")
    o = next(odom_from_msg(m) for m in outputs if stamp_to_ns(m.header.stamp) > at_ns)
    np.testing.assert_allclose(o.position, target, atol=0.2)  # one IMU interval of motion at most
    kept = quat_to_dcm(before.orientation_xyzw)
    np.testing.assert_allclose(quat_to_dcm(o.orientation_xyzw), kept, atol=0.01)
    assert o.pose_cov[0, 0] < 0.05 and o.pose_cov[5, 5] == pytest.approx(before.pose_cov[5, 5], rel=0.5)
    assert any("set_pose: position set" in line for _, line in lines), lines


def test_set_pose_before_alignment_or_in_another_frame_is_ignored():
    values = parse({})
    fusion = FusionComponent(values)
    out = fusion.on_set_pose(PoseStamped(1.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0]), np.eye(6)))
    assert not out.reset and "before the filter is aligned" in out.log[0][1]
    out = fusion.on_set_pose(PoseStamped(1.0, "odom", np.zeros(3), np.array([0, 0, 0, 1.0]), np.eye(6)))
    assert not out.reset and "'odom'" in out.log[0][1]


# ----------------------------------------------------------------------------- 9. diagnostics, 11. service


def test_outage_length_is_logged_when_it_ends_and_gps_filtered_names_its_service(tmp_path):
    bag = simulate_bag("paper_planar_outage", tmp_path / "outage", seed=0, duration=45.0)
    out = tmp_path / "out"
    lines: list[tuple[int, str]] = []
    replay_bag(bag, out, bag / SIM_PARAMS_FILE, log=lambda level, line: lines.append((level, line)))
    ended = [line for _, line in lines if "after an outage of" in line]
    assert len(ended) == 1, lines
    length = float(ended[0].split("after an outage of ")[1].split(" s")[0])
    stamps = [f.t for f in map(fix_from_msg, _read(bag, "/gps/fix")) if f.is_valid()]
    assert length == pytest.approx(max(np.diff(stamps)), abs=0.06) and length > 14.0
    services = {m.status.service for m in _read(out, "/gps/filtered")}
    assert services == {SERVICE_GPS}  # the simulated receiver's; was 0


def test_no_imu_yet_is_a_warning_naming_the_topic():
    fusion = FusionComponent(parse({"imu_topic": "/xsens/imu"}))
    out = fusion.check_inputs(5.0, None)
    (_, statuses) = out.diagnostics[0]
    assert statuses[0].level == DIAG_WARN and "/xsens/imu" in statuses[0].message
    assert out.log == [(DIAG_WARN, statuses[0].message)]  # a WARN line in the log, not INFO


# ----------------------------------------------------------------------------- 11. report, legend, rosbags


def test_clipped_ins_track_without_truth_says_how_far_it_is():
    t = np.linspace(0.0, 10.0, 11)
    fused = Solution("fused", t, np.zeros((11, 3)), np.full((11, 3), np.nan))
    ins = Solution("ins", t, np.column_stack([t * 100.0, t * 0, t * 0]), np.full((11, 3), np.nan))
    note = clipped_note(ins, fused)
    assert "n/a" not in note and "1.0 km" in note


def test_insgps_without_rosbags_is_one_line(tmp_path):
    code = (
        "import sys; sys.modules['rosbags'] = None\n"
        "from insgps_ros.cli import main\n"
        f"sys.exit(main(['simulate', 'paper_planar', '--out', {str(tmp_path / 'x')!r}]))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "rosbags" in lines[0] and "pip install" in lines[0], res.stderr
    assert "Traceback" not in res.stderr
