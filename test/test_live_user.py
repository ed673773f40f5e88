"""The package as a ROS user meets it (issue 13), live: node processes over real DDS.

Command lines (remaps, ROS arguments, bad input, Ctrl-C while starting), parameters
through the parameter services (what ``ros2 param get/dump/set`` use), and what a
robot_localization user looks for (``set_pose``, the datum, ``/odometry/gps``).
The offline half is ``test_ros_user.py``.
"""

from __future__ import annotations

import importlib.util
import shlex
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from live import Listener, NodeProcess, script
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters
from sensor_msgs.msg import NavSatFix
from test_readme import README_FUSION, ROOT

from insgps_ros.graph.params import FUSION, declared
from insgps_ros.graph.types import DIAG_WARN
from insgps_ros.replay import SIM_PARAMS_FILE, simulate_bag
from insgps_ros.ros.common import DATUM_QOS, OUTPUT_QOS

pytestmark = pytest.mark.live  # node processes over DDS: make test runs these alone

HAVE_TF2_MSGS = importlib.util.find_spec("tf2_msgs") is not None


def _call(ls: Listener, srv_type: Any, name: str, request: Any) -> Any:
    """Call a service from the listener's node; the response."""
    client = ls._call(lambda: ls.node.create_client(srv_type, name))
    assert client.wait_for_service(timeout_sec=30.0), f"no service {name}"
    future = ls._call(lambda: client.call_async(request))
    deadline = time.monotonic() + 30.0
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert future.done(), f"{name}: no response"
    return future.result()


def _value(v: ParameterValue) -> Any:
    return {
        ParameterType.PARAMETER_BOOL: v.bool_value,
        ParameterType.PARAMETER_INTEGER: v.integer_value,
        ParameterType.PARAMETER_DOUBLE: v.double_value,
        ParameterType.PARAMETER_STRING: v.string_value,
        ParameterType.PARAMETER_DOUBLE_ARRAY: list(v.double_array_value),
    }.get(v.type, ("type", v.type))


def _dump(ls: Listener, node: str) -> dict[str, tuple[int, Any]]:
    """What ``ros2 param dump`` does: list every parameter, then get them all in one request."""
    names = list(_call(ls, ListParameters, f"{node}/list_parameters", ListParameters.Request()).result.names)
    values = _call(ls, GetParameters, f"{node}/get_parameters", GetParameters.Request(names=names)).values
    assert len(values) == len(names), f"GetParameters answered {len(values)} of {len(names)} names"
    return {n: (v.type, _value(v)) for n, v in zip(names, values, strict=True)}


def _readme_argv(command: str) -> list[str]:
    """A README command line (``.venv/bin/NAME ...``, run from the checkout) as argv here."""
    argv = shlex.split(command)
    argv[0] = script(Path(argv[0]).name)
    return argv


def _one_line(proc: NodeProcess) -> str:
    lines = [line for line in proc.output().splitlines() if line.strip() and not line.startswith("---")]
    assert len(lines) == 1, proc.output()
    assert "Traceback" not in proc.output()
    return lines[0]


# ----------------------------------------------------------------------------- 3, 5: parameters


def test_the_readme_fusion_command_gets_what_it_says_and_every_parameter_is_gettable(domain_id):
    """README: --params-file config/insgps_ros.yaml -p ins.mode:=internal ...: -p wins (the template is
    all /**), and every declared parameter answers GetParameters, datum [] included (ros2 param dump)."""
    argv = _readme_argv(README_FUSION)
    proc = NodeProcess("fusion_node", domain_id=domain_id, command=argv, cwd=ROOT)
    with Listener(domain_id) as ls, proc as p:
        assert p.wait_for_text("ins.mode internal", timeout=60), p.output()
        dump = _dump(ls, "/fusion_node")
        assert p.interrupt() == 0, p.output()
    assert {q.name for q in declared(FUSION)} <= set(dump)
    assert dump["ins.mode"] == (ParameterType.PARAMETER_STRING, "internal")
    assert dump["initial_heading"] == (ParameterType.PARAMETER_DOUBLE, 70.0)
    assert dump["publish_tf"] == (ParameterType.PARAMETER_BOOL, False)
    assert dump["datum"] == (ParameterType.PARAMETER_DOUBLE_ARRAY, [])
    assert dump["imu.gyroscope_noise_density"] == (ParameterType.PARAMETER_DOUBLE, 4.4e-5)


def test_a_p_override_shadowed_by_a_node_section_is_a_warning(domain_id, tmp_path):
    path = tmp_path / "p.yaml"
    sections = {"/**": {"ros__parameters": {"imu_topic": "/imu/data"}}}
    sections["fusion_node"] = {"ros__parameters": {"ins.mode": "external"}}  # the old template's layout
    path.write_text(yaml.safe_dump(sections, sort_keys=False))
    args = ["--ros-args", "--params-file", str(path), "-p", "ins.mode:=internal"]
    with NodeProcess("fusion_node", *args, domain_id=domain_id) as p:
        assert p.wait_for_text("ins.mode external", timeout=60), p.output()  # rcl's rule: the file wins
        assert p.interrupt() == 0
        warnings = [line for line in p.stderr.splitlines() if "WARN" in line and "-p ins.mode" in line]
    assert len(warnings) == 1 and "'fusion_node'" in warnings[0] and "/**" in warnings[0], p.output()


# ----------------------------------------------------------------------------- 2, 9: inputs and diagnostics


def test_gnss_velocity_topic_and_a_remapped_imu_in_the_diagnostics(domain_id):
    args = ["--ros-args", "-p", "gnss_velocity_topic:=/gps/vel", "-r", "/imu/data:=/xsens/imu"]
    with Listener(domain_id) as ls, NodeProcess("fusion_node", *args, domain_id=domain_id) as p:
        ls.listen("/diagnostics", DiagnosticArray, OUTPUT_QOS)
        subs = ls.wait_for_graph("/gps/vel", node="fusion_node", kind="sub", timeout=60)
        assert subs and subs[0].topic_type == "geometry_msgs/msg/TwistWithCovarianceStamped", p.output()
        assert ls.wait_for("/diagnostics", 2, timeout=60), p.output()
        status = ls.messages("/diagnostics")[-1][1].status[0]
        assert p.interrupt() == 0, p.output()
    assert status.message == "no /xsens/imu received yet"
    assert int.from_bytes(status.level, "little") == DIAG_WARN
    logged = [line for line in p.stderr.splitlines() if "no /xsens/imu received yet" in line]
    assert logged and logged[0].startswith("[WARN]"), p.output()
    assert "Traceback" not in p.output()


# ----------------------------------------------------------------------------- 1, 10, 11: command lines

BAD = [
    ("ins_node", ["--ros-args", "-p", "gnss.lever_arm:=[1.0]"], "gnss.lever_arm"),
    ("fusion_node", ["--ros-args", "--params-file", "/nonexistent/my.yaml"], "/nonexistent/my.yaml"),
    ("gps_sim_node", ["--remap", "/gps/fix:=/x"], "--ros-args -r"),
    ("imu_sim_node", ["/imu/data:=/x"], "after --ros-args"),
    ("bringup", ["--scenario", "nope"], "scenario 'nope' not found"),
    ("bringup", ["--no-sim", "--ros-args", "-p", "imu.grade:=foo"], "imu.grade"),
]
if not HAVE_TF2_MSGS:
    BAD.append(("fusion_node", ["--ros-args", "-p", "publish_tf:=true"], "tf2_msgs"))


@pytest.mark.parametrize(("node", "args", "text"), BAD, ids=[f"{n}-{t}" for n, _, t in BAD])
def test_unusable_command_lines_are_one_line_and_status_2(domain_id, node, args, text):
    with NodeProcess(node, *args, domain_id=domain_id) as p:
        assert p.wait(timeout=90) == 2, p.output()
        line = _one_line(p)
    assert "ERROR" in line and text in line, line


REMAP = "/imu/data:=/xsens/imu"


@pytest.mark.parametrize(
    "form",
    [["--remap", REMAP], [f"--remap={REMAP}"], ["-r", REMAP], ["--ros-args", "-r", REMAP]],
    ids=["--remap FROM:=TO", "--remap=FROM:=TO", "-r FROM:=TO", "--ros-args -r"],
)
def test_bringup_remaps_every_node_in_every_spelling(domain_id, form):
    with Listener(domain_id) as ls, NodeProcess("bringup", "--no-sim", *form, domain_id=domain_id) as p:
        want = ["/fusion_node", "/ins_free/ins_node", "/ins_node"]
        deadline = time.monotonic() + 60.0
        while True:  # the DDS endpoints are discovered before the names of their nodes
            subs = ls.subscriptions_info("/xsens/imu")
            names = sorted(f"{s.node_namespace.rstrip('/')}/{s.node_name}" for s in subs)
            if names == want or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert p.interrupt() == 0, p.output()
    assert names == want, (names, p.output())
    assert "Traceback" not in p.output()


@pytest.mark.parametrize(
    ("node", "imported"),
    [("fusion_node", "insgps_ros.ros.startup"), ("fusion_node", "geometry_msgs.msg"), ("bringup", "rclpy")],
)
def test_ctrl_c_while_a_node_is_importing_is_quiet(domain_id, node, imported):
    """SIGINT the moment the import of ``imported`` completed (python -X importtime reports it)."""
    with NodeProcess(node, domain_id=domain_id, env={"PYTHONPROFILEIMPORTTIME": "1"}) as p:
        assert p.wait_for_text(f" {imported}\n", timeout=60), p.output()[-2000:]
        assert p.interrupt() == 0, p.output()[-3000:]
    assert "Traceback" not in p.stderr and "KeyboardInterrupt" not in p.stderr, p.stderr[-3000:]


# ----------------------------------------------------------------------------- 12: a robot_localization user


@pytest.fixture(scope="module")
def planar(tmp_path_factory) -> Path:
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("rl") / "planar", seed=2, duration=40.0)


def test_set_pose_datum_service_and_odometry_gps_live(domain_id, planar, tmp_path):
    """fusion_node alone on a played bag: /odometry/gps, the latched /datum, set_pose, param set datum."""
    doc = yaml.safe_load((planar / SIM_PARAMS_FILE).read_text())
    doc["/**"]["ros__parameters"].update({"ins.mode": "internal", "datum": []})
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(doc))
    args = ["--ros-args", "--params-file", str(params), "-p", "use_sim_time:=true"]
    play_args = [
        "play", str(planar), "--rate", "2", "--clock", "--wait-for-subscribers",
        "--topics", "/imu/data", "/gps/fix", "--no-progress",
    ]  # fmt: skip
    with Listener(domain_id) as ls, NodeProcess("fusion_node", *args, domain_id=domain_id) as fusion:
        ls.listen("/odometry/filtered", Odometry, OUTPUT_QOS)
        ls.listen("/odometry/gps", Odometry, OUTPUT_QOS)
        ls.listen("/datum", NavSatFix, DATUM_QOS)
        pose_pub = ls.publisher("/set_pose", PoseWithCovarianceStamped, OUTPUT_QOS)
        assert ls.wait_for_subscribers(pose_pub, timeout=60), fusion.output()
        assert _dump(ls, "/fusion_node")["datum"] == (ParameterType.PARAMETER_DOUBLE_ARRAY, [])
        with NodeProcess("insgps", *play_args, domain_id=domain_id) as play:
            assert ls.wait_for("/odometry/filtered", 300, timeout=90), fusion.output()
            assert ls.wait_for("/datum", 1, timeout=30)
            # set_pose: 50 m east of where the filter is
            last = ls.messages("/odometry/filtered")[-1][1].pose.pose.position
            msg = PoseWithCovarianceStamped()
            msg.header.frame_id = "map"
            msg.pose.pose.position.x, msg.pose.pose.position.y = last.x + 50.0, last.y
            msg.pose.pose.orientation.w = 1.0
            msg.pose.covariance = list(np.diag([0.01, 0.01, 0.04, 1e6, 1e6, 1e6]).ravel())
            mark = ls.count("/odometry/filtered")
            pose_pub.publish(msg)
            assert fusion.wait_for_text("set_pose: position set", timeout=30), fusion.output()
            # ros2 param set /fusion_node datum "[lat + 0.001, lon, alt]": the map moves 111 m south
            d = ls.messages("/datum")[-1][1]
            value = ParameterValue(
                type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                double_array_value=[d.latitude + 0.001, d.longitude, d.altitude],
            )
            request = SetParameters.Request(parameters=[ParameterMsg(name="datum", value=value)])
            mark_datum = ls.count("/odometry/filtered")
            result = _call(ls, SetParameters, "/fusion_node/set_parameters", request).results[0]
            assert result.successful, result.reason
            assert ls.wait_for("/datum", 2, timeout=30)
            wrong = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=[99.0])
            bad = SetParameters.Request(parameters=[ParameterMsg(name="datum", value=wrong)])
            refused = _call(ls, SetParameters, "/fusion_node/set_parameters", bad).results[0]
            assert not refused.successful and "datum" in refused.reason
            assert play.wait(timeout=120) == 0, play.output()
        # A subscriber that comes later gets the datum in force (latched).
        with Listener(domain_id, name="late_listener") as late:
            late.listen("/datum", NavSatFix, DATUM_QOS)
            assert late.wait_for("/datum", 1, timeout=30)
            latched = late.messages("/datum")[-1][1]
        assert fusion.interrupt() == 0, fusion.output()
    fused = [m for _, m in ls.messages("/odometry/filtered")]
    x = np.array([m.pose.pose.position.x for m in fused])
    y = np.array([m.pose.pose.position.y for m in fused])
    # The output after set_pose is at the pose set (plus one sample of motion); the step to it is 50 m
    # less the motion between the last output seen and the set_pose taken (the node's latency).
    jumps = np.flatnonzero(np.diff(x[mark - 5 :]) > 40.0)
    assert jumps.size, "no step east after set_pose"
    assert abs(x[mark - 5 + jumps[0] + 1] - (last.x + 50.0)) < 0.5, "not at the pose set"
    steps_y = np.diff(y[mark_datum - 5 :])
    assert np.any(np.abs(steps_y + 111.2) < 1.5), "no -111 m step after the datum moved north"
    gps = [m for _, m in ls.messages("/odometry/gps")]
    assert len(gps) > 10 and {(m.header.frame_id, m.child_frame_id) for m in gps} == {("map", "base_link")}
    datums = [m for _, m in ls.messages("/datum")]
    assert len(datums) == 2 and datums[1].latitude == pytest.approx(datums[0].latitude + 0.001)
    assert latched.latitude == datums[1].latitude
