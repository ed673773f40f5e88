"""``fusion_node``: the loosely coupled INS/GNSS EKF, correcting ``ins_node`` in closed loop.

Hosts :class:`insgps_ros.graph.fusion.FusionComponent`.

* in: the IMU and GNSS topics (``imu_topic``, ``gnss_topic``; sensor-data QoS) and,
  with ``ins.mode: external``, ``ins/odom`` (reliable);
* out (reliable, depth 10): ``odometry/filtered`` (nav_msgs/Odometry), ``gps/filtered``
  (sensor_msgs/NavSatFix), ``ins/reset`` (nav_msgs/Odometry) and ``ins/imu_bias``
  (sensor_msgs/Imu) for the INS, ``/diagnostics`` (diagnostic_msgs/DiagnosticArray);
  with ``publish_tf: true`` also ``map_frame`` -> ``base_frame`` on ``/tf``.

A timer every ``diagnostics_period`` seconds of the node clock asks the component
for its status at that time, so a missing ``/ins/odom`` or IMU is reported in the
log and on ``/diagnostics`` within a few seconds even when nothing arrives.

    ros2 run insgps_ros fusion_node --ros-args -p initial_heading:=70.0
    ros2 run insgps_ros fusion_node --ros-args -p ins.mode:=internal --params-file my.yaml
"""

from __future__ import annotations

import sys
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Transform, TransformStamped, TwistStamped, TwistWithCovarianceStamped, Vector3
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Imu, NavSatFix

from insgps_ros.graph.fusion import FusionComponent, FusionOutput
from insgps_ros.graph.inputs import StampSkew
from insgps_ros.graph.msgs import (
    diagnostics_to_msg,
    fix_from_cdr,
    fix_to_cdr,
    imu_from_cdr,
    imu_to_cdr,
    ns_to_t,
    odom_from_cdr,
    odom_to_cdr,
    odom_to_msg,
    velocity_from_msg,
)
from insgps_ros.graph.params import FUSION
from insgps_ros.ros.common import (
    CORRECTION_QOS,
    INS_ODOM_IN_QOS,
    OUTPUT_QOS,
    SENSOR_QOS,
    ComponentNode,
    msg_types,
    spin_node,
)


def transform_from_odometry(msg: Any) -> TransformStamped:
    """The ``header.frame_id`` -> ``child_frame_id`` transform of a nav_msgs/Odometry message."""
    p = msg.pose.pose.position
    return TransformStamped(
        header=msg.header,
        child_frame_id=msg.child_frame_id,
        transform=Transform(translation=Vector3(x=p.x, y=p.y, z=p.z), rotation=msg.pose.pose.orientation),
    )


class FusionNode(ComponentNode):
    """INS/GNSS fusion node.

    Parameters
    ----------
    **kwargs
        ``rclpy.node.Node`` keyword arguments.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(FUSION, **kwargs)
        self.fusion = FusionComponent(self.values)
        self.types = msg_types()
        self.pub_odom = self.output(Odometry, "odometry/filtered", OUTPUT_QOS)
        self.pub_fix = self.output(NavSatFix, "gps/filtered", OUTPUT_QOS)
        self.pub_reset = self.output(Odometry, "ins/reset", CORRECTION_QOS)
        self.pub_bias = self.output(Imu, "ins/imu_bias", CORRECTION_QOS)
        self.pub_diag = self.output(DiagnosticArray, "/diagnostics", OUTPUT_QOS)
        self.tf: Any = None
        if self.bool_param("publish_tf"):
            try:  # only when asked: tf2_ros is the one ROS package the graph can do without
                from tf2_ros import TransformBroadcaster
            except ImportError as exc:
                raise self.fail(f"parameter 'publish_tf': true needs tf2_ros ({exc})") from None
            self.tf = TransformBroadcaster(self)
        # The IMU-rate traffic is raw CDR both ways (msgs' codecs): no rclpy message objects.
        self.create_subscription(Imu, self.str_param("imu_topic"), self._on_imu, SENSOR_QOS, raw=True)
        self.create_subscription(NavSatFix, self.str_param("gnss_topic"), self._on_fix, SENSOR_QOS, raw=True)
        vel_topic = self.str_param("gnss_velocity_topic")
        if vel_topic:
            vel_type = (
                TwistStamped
                if self.str_param("gnss_velocity_type") == "twist"
                else TwistWithCovarianceStamped
            )
            self.create_subscription(vel_type, vel_topic, self._on_velocity, SENSOR_QOS)
        mode = self.str_param("ins.mode")
        if mode == "external":
            self.internal_input(Odometry, "ins/odom", self._on_ins_odom, INS_ODOM_IN_QOS)
        # Node-clock arrival times (ns) of the IMU and /ins/odom: staleness is measured on arrival.
        self._imu_arrival: int | None = None
        self._ins_arrival: int | None = None
        self._skew = StampSkew()
        self.timer = self.create_timer(self.float_param("diagnostics_period"), self._check_inputs)
        self.get_logger().info(
            f"ins.mode {mode}; IMU on {self.resolve_topic_name(self.str_param('imu_topic'))}, "
            f"GNSS on {self.resolve_topic_name(self.str_param('gnss_topic'))}"
        )

    def _on_imu(self, data: bytes) -> None:
        now = self.get_clock().now().nanoseconds
        self._imu_arrival = now
        sample = imu_from_cdr(data)
        if not self._skew.warned:
            line = self._skew.check(self.str_param("imu_topic"), sample.t, ns_to_t(now))
            if line is not None:
                self.get_logger().warning(line)
        self._emit(self.fusion.on_imu(sample))

    def _on_fix(self, data: bytes) -> None:
        self._emit(self.fusion.on_fix(fix_from_cdr(data)))

    def _on_velocity(self, msg: Any) -> None:
        self._emit(self.fusion.on_velocity(velocity_from_msg(msg)))

    def _on_ins_odom(self, data: bytes) -> None:
        self._ins_arrival = self.get_clock().now().nanoseconds
        self._emit(self.fusion.on_ins_odom(odom_from_cdr(data)))

    def _check_inputs(self) -> None:
        now = self.get_clock().now().nanoseconds
        if now <= 0:  # use_sim_time before the first /clock
            return

        def silence(arrival: int | None) -> float | None:
            return None if arrival is None else ns_to_t(now - arrival)

        self._emit(
            self.fusion.check_inputs(ns_to_t(now), silence(self._imu_arrival), silence(self._ins_arrival))
        )

    def _emit(self, out: FusionOutput) -> None:
        """Publish a component output and log its lines."""
        types = self.types
        for reset in out.reset:
            self.pub_reset.publish(odom_to_cdr(reset))
        for bias in out.bias:
            self.pub_bias.publish(imu_to_cdr(bias))
        for odom in out.odom:
            self.pub_odom.publish(odom_to_cdr(odom))
            if self.tf is not None:
                self.tf.sendTransform(transform_from_odometry(odom_to_msg(types, odom)))
        for fix in out.fix:
            self.pub_fix.publish(fix_to_cdr(fix))
        for t, statuses in out.diagnostics:
            self.pub_diag.publish(diagnostics_to_msg(types, t, statuses))
        for level, line in out.log:
            self.log(level, line)


def main(args: list[str] | None = None) -> int:
    """``ros2 run insgps_ros fusion_node``."""
    return spin_node(FusionNode, args)


if __name__ == "__main__":
    sys.exit(main())
