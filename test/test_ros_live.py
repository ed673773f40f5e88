"""The simulated graph on real rclpy: bringup's nodes on one executor for a few seconds.

Skipped where rclpy is not importable (the development machines). Where it is
(a sourced ROS 2 Jazzy, or the ``ros-jazzy-*`` wheels from PyPI in a venv), it
checks that the fused odometry and the diagnostics reach an outside subscriber,
that the free INS runs in its namespace, and that a bad parameter stops a node
with one line naming it.
"""

from __future__ import annotations

import itertools
import os
import time

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from insgps_ros.graph.params import ParameterError  # noqa: E402
from insgps_ros.ros.bringup import Options, build_nodes, make_executor  # noqa: E402
from insgps_ros.ros.common import OUTPUT_QOS  # noqa: E402
from insgps_ros.ros.fusion_node import FusionNode  # noqa: E402

pytestmark = pytest.mark.live  # node processes over DDS: make test runs these alone

#: Compass heading (deg clockwise from North) at the start: ENU yaw 45 deg -> 45, 20 deg -> 70.
HEADING = {"paper_planar": 45.0, "harbour_patrol": 70.0}


@pytest.fixture
def context():
    """A private rclpy context on a domain of its own (no other graph on this machine interferes)."""
    ctx = rclpy.Context()
    rclpy.init(args=[], context=ctx, domain_id=int(os.environ.get("INSGPS_TEST_DOMAIN_ID", "73")))
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _spin_graph(context, options: Options, wanted: dict[str, int], timeout: float = 30.0):
    """Spin bringup's nodes with a listener until ``wanted`` counts per topic arrived or ``timeout``.

    Returns the (destroyed) nodes, their fully qualified names and the messages per topic.
    """
    nodes = build_nodes(options, context=context)
    listener = Node("insgps_test_listener", context=context)
    got: dict[str, list] = {topic: [] for topic in wanted}
    types = {"/diagnostics": DiagnosticArray}
    for topic in wanted:
        listener.create_subscription(types.get(topic, Odometry), topic, got[topic].append, OUTPUT_QOS)
    names = sorted(n.get_fully_qualified_name() for n in nodes)
    executor = make_executor(options.executor, context=context)
    for n in [*nodes, listener]:
        executor.add_node(n)
    try:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end and any(len(got[t]) < n for t, n in wanted.items()):
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        for n in [*nodes, listener]:
            n.destroy_node()
    return nodes, names, got


@pytest.mark.parametrize("scenario", ["paper_planar"])
def test_simulated_graph_publishes_fused_odometry_and_diagnostics(context, scenario):
    options = Options(scenario=scenario, overrides={"initial_heading": HEADING[scenario]})
    wanted = {"/odometry/filtered": 50, "/diagnostics": 2, "/ins_free/odom": 10}
    _, names, got = _spin_graph(context, options, wanted)
    assert names == ["/fusion_node", "/gps_sim_node", "/imu_sim_node", "/ins_free/ins_node", "/ins_node"]
    for topic, n in wanted.items():
        assert len(got[topic]) >= n, f"{topic}: {len(got[topic])} messages, wanted {n}"
    odom = got["/odometry/filtered"][-1]
    assert (odom.header.frame_id, odom.child_frame_id) == ("map", "base_link")
    # The datum is the truth's start point: the fused position stays near it (the vessel starts at rest).
    p = odom.pose.pose.position
    assert abs(p.x) < 50.0 and abs(p.y) < 50.0
    assert got["/ins_free/odom"][-1].header.frame_id == "earth"
    statuses = [s for d in got["/diagnostics"] for s in d.status]
    assert statuses and all(s.name == "insgps_ros: fusion" for s in statuses)


def test_harbour_patrol_aligns_with_its_heading(context):
    options = Options(scenario="harbour_patrol", overrides={"initial_heading": HEADING["harbour_patrol"]})
    nodes, _, got = _spin_graph(context, options, {"/odometry/filtered": 20})
    assert len(got["/odometry/filtered"]) >= 20
    fusion = nodes[-1]
    assert isinstance(fusion, FusionNode) and fusion.fusion.aligned


def test_bad_parameter_stops_the_node_naming_the_key(context):
    with pytest.raises(ParameterError, match=r"gnss\.default_sigma_h"):
        FusionNode(context=context, parameter_overrides=[Parameter("gnss.default_sigma_h", value=-1.0)])
    with pytest.raises(ParameterError, match=r"imu\.grde"):
        FusionNode(context=context, parameter_overrides=[Parameter("imu.grde", value="x")])


def test_parameters_are_declared_with_type_and_description(context):
    node = FusionNode(
        context=context,
        parameter_overrides=[
            Parameter("init.levelling_time", value=2),  # int for a float: promoted
            Parameter("datum", value=[59, 10, 0]),  # ints for a float[]: promoted
        ],
    )
    try:
        assert node.values["init.levelling_time"] == 2.0
        assert node.values["datum"] == [59.0, 10.0, 0.0]
        d = node.describe_parameters(["datum", "initial_heading", "use_sim_time"])
        assert d[0].type == Parameter.Type.DOUBLE_ARRAY.value and d[0].description
        assert d[1].type == Parameter.Type.DOUBLE.value and "heading" in d[1].description
    finally:
        node.destroy_node()
    default = FusionNode(context=context)
    try:
        assert default.values["datum"] == []
        assert default.describe_parameters(["datum"])[0].type == Parameter.Type.DOUBLE_ARRAY.value
    finally:
        default.destroy_node()


def test_a_spin_period_serves_what_queued_meanwhile_in_one_wake_up(context):
    """``LeanExecutor(period=P)``: wake-ups at least P apart, each taking every message queued, none lost."""
    from sensor_msgs.msg import Imu

    from insgps_ros.ros.common import SENSOR_QOS
    from insgps_ros.ros.executor import LeanExecutor

    period, n_msgs = 0.1, 60
    talker = Node("insgps_test_talker", context=context)
    hearer = Node("insgps_test_hearer", context=context)
    pub = talker.create_publisher(Imu, "/period_test", SENSOR_QOS)
    cycle = [0]
    wake_ups: dict[int, tuple[float, list[int]]] = {}  # spin_once call -> (first callback, s; messages)

    def on_msg(msg: Imu) -> None:
        wake_ups.setdefault(cycle[0], (time.monotonic(), []))[1].append(msg.header.stamp.nanosec)

    hearer.create_subscription(Imu, "/period_test", on_msg, SENSOR_QOS)
    executor = LeanExecutor(context=context, period=period)
    executor.add_node(hearer)
    try:
        t_end = time.monotonic() + 20.0
        while pub.get_subscription_count() < 1 and time.monotonic() < t_end:
            time.sleep(0.01)
        sent = 0
        while time.monotonic() < t_end and sum(len(w[1]) for w in wake_ups.values()) < n_msgs:
            for _ in range(min(10, n_msgs - sent)):  # bursts of 10, published from this thread
                msg = Imu()
                msg.header.stamp.nanosec = sent
                pub.publish(msg)
                sent += 1
            cycle[0] += 1
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        talker.destroy_node()
        hearer.destroy_node()
    served = [wake_ups[c] for c in sorted(wake_ups)]
    assert [k for _, ks in served for k in ks] == list(range(n_msgs))  # every message, in order
    starts = [t for t, _ in served]
    assert all(b - a >= 0.9 * period for a, b in itertools.pairwise(starts)), starts
    assert max(len(ks) for _, ks in served) >= 10  # a wake-up takes everything queued since the last
