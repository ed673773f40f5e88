"""The live-test harness itself (``test/live.py``): domains, processes, the listener."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from live import (  # noqa: E402
    DOMAIN_RANGE,
    RESERVED_DOMAINS,
    Listener,
    NodeProcess,
    free_domain_id,
    release_domain_id,
    ros_env,
)
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from std_msgs.msg import String  # noqa: E402

pytestmark = pytest.mark.live  # node processes over DDS: make test runs these alone

RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def test_domain_ids_are_private_to_a_process():
    mine = [free_domain_id() for _ in range(3)]
    try:
        assert len(set(mine)) == 3
        assert all(d in DOMAIN_RANGE and d not in RESERVED_DOMAINS for d in mine)
        # Another process never gets one this process holds.
        code = textwrap.dedent(
            f"""
            import sys; sys.path.insert(0, {str(__import__("live").__file__.rsplit("/", 1)[0])!r})
            from live import free_domain_id
            print(" ".join(str(free_domain_id()) for _ in range(150)))
            """
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        theirs = {int(x) for x in out.stdout.split()}
        assert len(theirs) == 150 and not theirs & set(mine)
    finally:
        for d in mine:
            release_domain_id(d)


def test_ros_env():
    env = ros_env(17, FOO=3)
    assert env["ROS_DOMAIN_ID"] == "17" and env["FOO"] == "3"
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["PYTHONUNBUFFERED"] == "1"


def test_listener_publishes_to_itself_and_shuts_down(domain_id):
    with Listener(domain_id) as ls:
        ls.listen("/chatter", String, RELIABLE)
        raw_sub = ls.listen("/chatter_raw", String, RELIABLE, raw=True)
        pub = ls.publisher("/chatter", String, RELIABLE)
        pub_raw = ls.publisher("/chatter_raw", String, RELIABLE)
        assert ls.wait_for_subscribers(pub, timeout=30) and ls.wait_for_subscribers(pub_raw, timeout=30)
        assert raw_sub.get_publisher_count() >= 1 or ls.wait_for_publishers("/chatter_raw", timeout=30)
        for k in range(5):
            pub.publish(String(data=f"m{k}"))
            pub_raw.publish(String(data=f"m{k}"))
        assert ls.wait_for("/chatter", 5, timeout=30) and ls.wait_for("/chatter_raw", 5, timeout=30)
        assert [m.data for _, m in ls.messages("/chatter")] == [f"m{k}" for k in range(5)]
        raw = [m for _, m in ls.messages("/chatter_raw")]
        assert all(isinstance(m, bytes) for m in raw)
        assert raw[2] == serialize_message(String(data="m2"))
        stamps = [t for t, _ in ls.messages("/chatter")]
        assert stamps == sorted(stamps)
        info = ls.wait_for_graph("/chatter")
        assert info and info[0].node_name == "insgps_test_listener"
    assert ls.context is None


def test_node_process_output_status_and_interrupt(domain_id):
    with (
        Listener(domain_id) as ls,
        NodeProcess(
            "fusion_node", "--ros-args", "-p", "diagnostics_period:=0.2", domain_id=domain_id
        ) as node,
    ):
        ls.listen("/diagnostics", DiagnosticArray, RELIABLE)
        assert ls.wait_for("/diagnostics", 2, timeout=60), node.output()
        assert node.alive
        assert node.interrupt() == 0, node.output()
        assert not node.alive
        assert "Traceback" not in node.stderr and "ins.mode external" in node.stderr
    with NodeProcess(
        "fusion_node", "--ros-args", "-p", "gnss.default_sigma_h:=-1.0", domain_id=domain_id
    ) as bad:
        assert bad.wait() == 2
        lines = [line for line in bad.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and "gnss.default_sigma_h" in lines[0], bad.output()
    assert "gnss.default_sigma_h" in bad.stderr  # still readable after the block


def test_node_process_is_killed_on_exit(domain_id):
    with NodeProcess("fusion_node", domain_id=domain_id) as node:
        assert node.alive
    assert not node.alive and node.returncode == -9
