"""``fusion_node``: the loosely coupled INS/GNSS EKF, correcting ``ins_node`` in closed loop.

Hosts :class:`insgps_ros.graph.fusion.FusionComponent`.

* in: the IMU and GNSS topics (``imu_topic``, ``gnss_topic``; sensor-data QoS),
  ``gnss_velocity_topic`` if set, ``set_pose``
  (geometry_msgs/PoseWithCovarianceStamped, reliable: robot_localization's
  reset) and, with ``ins.mode: external``, ``ins/odom`` (reliable);
* out (reliable, depth 10): ``odometry/filtered`` (nav_msgs/Odometry), ``gps/filtered``
  (sensor_msgs/NavSatFix), ``odometry/gps`` (the fixes in ``map``, nav_msgs/Odometry),
  ``datum`` (sensor_msgs/NavSatFix, latched: the map origin), ``ins/reset``
  (nav_msgs/Odometry) and ``ins/imu_bias`` (sensor_msgs/Imu) for the INS (and
  ``ins/imu_scale``, sensor_msgs/Imu, the scale-factor estimates, with ``filter.scale_factors``),
  ``/diagnostics`` (diagnostic_msgs/DiagnosticArray); with ``publish_tf: true``
  also ``map -> odom -> base_link`` on ``/tf`` (tf2_msgs/TFMessage, published
  with rclpy alone: tf2_ros is not needed, the tf2_msgs message package is).

``datum`` may be set while the node runs (``ros2 param set /fusion_node datum
"[lat, lon, alt]"``, the parameter service): the map frame moves, ``/datum`` is
published again. A timer every ``diagnostics_period`` seconds of the node clock
asks the component for its status at that time, so a missing ``/ins/odom`` or
IMU is reported in the log and on ``/diagnostics`` even when nothing arrives.

    ros2 run insgps_ros fusion_node --ros-args -p initial_heading:=70.0
    ros2 run insgps_ros fusion_node --ros-args --params-file my.yaml -p ins.mode:=internal
"""

from __future__ import annotations

from insgps_ros.ros.startup import quiet_interrupt

with quiet_interrupt():  # Ctrl-C while importing: a quiet exit, status 0
    import sys
    from typing import Any

    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped, TwistWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu, NavSatFix

    from insgps_ros.graph.blocks import Encoder, imu_samples_from_cdr
    from insgps_ros.graph.cdr import (
        DecodeError,
        fix_from_cdr,
        fix_to_cdr,
        imu_to_cdr,
        odom_from_cdr,
        odom_to_cdr,
    )
    from insgps_ros.graph.fusion import FusionComponent
    from insgps_ros.graph.inputs import StampSkew
    from insgps_ros.graph.msgs import diagnostics_to_msg, pose_from_msg, tf_to_msg, velocity_from_msg
    from insgps_ros.graph.outputs import FusionOutput
    from insgps_ros.graph.params import FUSION, ParameterError, check_value
    from insgps_ros.graph.types import GnssFix, GnssVelocity, Odom, PoseStamped, ns_to_t
    from insgps_ros.ros import schema
    from insgps_ros.ros.common import (
        CORRECTION_QOS,
        DATUM_QOS,
        INS_ODOM_IN_QOS,
        OUTPUT_QOS,
        SENSOR_IN_QOS,
        TF_QOS,
        ComponentNode,
        msg_types,
        spin_node,
    )
    from insgps_ros.ros.executor import LeanExecutor

#: From this many fused states in one output on, they are encoded from templates (numpy, per block):
#: below it the per-message codecs are cheaper (measured: 29 us per state per message, templates 44 us
#: per state in blocks of 4, 26 in blocks of 8, 19 in blocks of 16; a wake-up at 100 Hz brings 2-5).
BLOCK_ENCODE = 10

#: Why ``publish_tf`` cannot be honoured without the tf2_msgs message package.
NO_TF2_MSGS = (
    "parameter 'publish_tf': true needs the tf2_msgs message package (tf2_msgs/msg/TFMessage), which is "
    "not installed here: with ROS 2 Jazzy it is ros-jazzy-tf2-msgs (apt; tf2_ros depends on it), it is "
    "not on PyPI; insgps replay writes /tf into its output bag without it"
)


class FusionNode(ComponentNode):
    """INS/GNSS fusion node.

    Parameters
    ----------
    **kwargs
        ``rclpy.node.Node`` keyword arguments.
    """

    #: Schema node name (``insgps_ros.graph.params``).
    NODE = FUSION

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(FUSION, **kwargs)
        self.types = msg_types()
        imu_topic, gnss_topic = self.str_param("imu_topic"), self.str_param("gnss_topic")
        # The component names the inputs in its diagnostics as they are on the graph (remapped).
        resolved = {
            "imu_topic": self.resolve_topic_name(imu_topic),
            "gnss_topic": self.resolve_topic_name(gnss_topic),
        }
        self.fusion = FusionComponent({**self.values, **resolved})
        self.pub_odom = self.output(Odometry, "odometry/filtered", OUTPUT_QOS)
        self.pub_fix = self.output(NavSatFix, "gps/filtered", OUTPUT_QOS)
        self.pub_gps_odom = self.output(Odometry, "odometry/gps", OUTPUT_QOS)
        self.pub_datum = self.output(NavSatFix, "datum", DATUM_QOS)
        self.pub_reset = self.output(Odometry, "ins/reset", CORRECTION_QOS)
        self.pub_bias = self.output(Imu, "ins/imu_bias", CORRECTION_QOS)
        # Scale-factor estimates (filter.scale_factors): accelerometer in linear_acceleration, gyro in
        # angular_velocity, fractions; published with every correction, before /ins/imu_bias.
        self.pub_scale = self.output(Imu, "ins/imu_scale", CORRECTION_QOS)
        self.pub_diag = self.output(DiagnosticArray, "/diagnostics", OUTPUT_QOS)
        self.pub_tf: Any = None
        if self.bool_param("publish_tf"):
            if self.types.TFMessage is None:
                raise self.fail(NO_TF2_MSGS)
            self.pub_tf = self.output(self.types.TFMessage, "/tf", TF_QOS)
        # The IMU-rate traffic is raw CDR both ways (graph.cdr's codecs): no rclpy message objects.
        # Every input is decoded here: a message that is not what its topic says is counted on
        # /diagnostics (messages_undecodable) and logged, never raised (ComponentNode.decoded_input).
        self.imu_sub = self.create_subscription(Imu, imu_topic, self._on_imu, SENSOR_IN_QOS, raw=True)
        self.decoded_input(NavSatFix, gnss_topic, self._on_fix, SENSOR_IN_QOS, decode=fix_from_cdr)
        vel_topic = self.str_param("gnss_velocity_topic")
        if vel_topic:
            twist = self.str_param("gnss_velocity_type") == "twist"
            vel_type = TwistStamped if twist else TwistWithCovarianceStamped
            self.decoded_input(
                vel_type,
                vel_topic,
                self._on_velocity,
                SENSOR_IN_QOS,
                decode=lambda data: velocity_from_msg(deserialize_message(data, vel_type)),
            )
        self.decoded_input(
            PoseWithCovarianceStamped,
            "set_pose",
            self._on_set_pose,
            OUTPUT_QOS,
            decode=lambda data: pose_from_msg(deserialize_message(data, PoseWithCovarianceStamped)),
        )
        mode = self.str_param("ins.mode")
        inputs = [imu_topic, gnss_topic, "set_pose"] + ([vel_topic] if vel_topic else [])
        if mode == "external":
            self.decoded_input(
                Odometry, "ins/odom", self._on_ins_odom, INS_ODOM_IN_QOS, decode=odom_from_cdr, quiet=True
            )
            inputs.append("ins/odom")
        for topic in inputs:  # (listed on /diagnostics from the start)
            self.fusion.undecodable.setdefault(self.resolve_topic_name(topic), 0)
        self._imu_name = self.resolve_topic_name(imu_topic)
        # Node-clock arrival times (ns) of the IMU and /ins/odom: staleness is measured on arrival.
        self._imu_arrival: int | None = None
        self._imu_batch: list[bytes] = []  # the IMU records (CDR) of this wake-up (end_of_batch)
        self.encoder = Encoder()
        self._ins_arrival: int | None = None
        self._skew = StampSkew()
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.timer = self.create_timer(self.float_param("diagnostics_period"), self._check_inputs)
        self._emit(self.fusion.pending_datum(self.now_s()))
        self.startup_info(
            f"ins.mode {mode}; IMU on {resolved['imu_topic']}, GNSS on {resolved['gnss_topic']}"
            + (f", GNSS velocity on {self.resolve_topic_name(vel_topic)}" if vel_topic else "")
        )

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """``ros2 param set``: only the dynamic parameters (``datum``) change, validated as at start."""
        for p in parameters:
            spec = schema.spec_of(p.name)
            if spec is None or spec.read_only:
                continue
            try:
                value = check_value(p.name, schema.plain(schema.promote(spec, p.value)))
            except ParameterError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            if p.name == "datum" and not value:
                reason = "datum: [] (the first valid fix) only at start; give [lat_deg, lon_deg, alt_m]"
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        for p in parameters:
            if p.name == "datum" and p.value is not None and len(p.value):
                self.get_logger().info(f"datum set to {list(p.value)}")
                self._emit(self.fusion.set_datum([float(v) for v in p.value], self.now_s()))

    def _on_imu(self, data: bytes) -> None:
        if isinstance(self.executor, LeanExecutor):  # it calls end_of_batch after this wake-up's messages
            self._imu_batch.append(data)
        else:
            self._imu_batch = [data]
            self.end_of_batch()

    def undecodable(self, topic: str, reason: str, count: int = 1) -> None:
        """Messages of ``topic`` that are no messages of its type: counted on /diagnostics, logged."""
        self.undecodable_counts[topic] = self.undecodable_counts.get(topic, 0) + count
        self._emit(self.fusion.on_undecodable(topic, reason, count))

    def end_of_batch(self) -> None:
        """The IMU samples of one wake-up (LeanExecutor), decoded and through the fusion as one block.

        Copies of one record count once (a burst of duplicates costs a dictionary entry each); a
        record that is no ``sensor_msgs/Imu`` costs only itself.
        """
        if not self._imu_batch:
            return
        records, self._imu_batch = list(dict.fromkeys(self._imu_batch)), []
        errors: list[DecodeError] = []
        batch = imu_samples_from_cdr(records, errors.append)
        if errors:  # (counted in one go: a burst of junk costs little more than its take)
            self.undecodable(self._imu_name, str(errors[-1]), len(errors))
        if not batch:
            return
        now = self.get_clock().now().nanoseconds  # one arrival time per wake-up (staleness: s, not ms)
        before = self.fusion.gate.last_t
        if len(batch) == 1:
            self._emit(self.fusion.on_imu(batch[0]))
        else:
            self._emit(self.fusion.on_imu_block(batch))
        newest = self.fusion.gate.last_t  # the stamps the filter took, not what a stranger published
        if newest != before:
            self._imu_arrival = now
            if not self._skew.warned:
                line = self._skew.check(self.str_param("imu_topic"), newest, ns_to_t(now))
                if line is not None:
                    self.get_logger().warning(line)

    def _on_fix(self, fix: GnssFix) -> None:
        self.end_of_batch()  # the samples before it first (publication order)
        self._emit(self.fusion.on_fix(fix))

    def _on_velocity(self, vel: GnssVelocity) -> None:
        self.end_of_batch()
        self._emit(self.fusion.on_velocity(vel))

    def _on_set_pose(self, pose: PoseStamped) -> None:
        self.end_of_batch()
        self._emit(self.fusion.on_set_pose(pose))

    def _on_ins_odom(self, odom: Odom) -> None:
        self.end_of_batch()
        self._ins_arrival = self.get_clock().now().nanoseconds
        self._emit(self.fusion.on_ins_odom(odom))

    def _check_inputs(self) -> None:
        now = self.get_clock().now().nanoseconds
        if now <= 0:  # use_sim_time before the first /clock
            return
        self.fusion.imu_publishers = self.imu_sub.get_publisher_count()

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
        for scale in out.scale:
            self.pub_scale.publish(imu_to_cdr(scale))
        for bias in out.bias:
            self.pub_bias.publish(imu_to_cdr(bias))
        if len(out.fused) >= BLOCK_ENCODE:  # many (a block): from templates, numpy
            for _, odom_rows, fix_rows in self.encoder.fused(out.fused):
                for odom, fix in zip(odom_rows, fix_rows, strict=True):
                    self.pub_odom.publish(odom.tobytes())
                    self.pub_fix.publish(fix.tobytes())
        else:
            for fused in out.fused_states():  # (FusedState items only: this node asks for no runs)
                self.pub_odom.publish(odom_to_cdr(fused.odom()))
                self.pub_fix.publish(fix_to_cdr(fused.fix()))
        if out.tf and self.pub_tf is not None:
            k = 0
            while k < len(out.tf):  # one /tf message per output (a block holds several)
                end = k + 1
                while end < len(out.tf) and out.tf[end].t == out.tf[k].t:
                    end += 1
                self.pub_tf.publish(tf_to_msg(types, out.tf[k:end]))
                k = end
        for gps in out.gps_odom:
            self.pub_gps_odom.publish(odom_to_cdr(gps))
        for datum in out.datum:
            self.pub_datum.publish(fix_to_cdr(datum))
        for t, statuses in out.diagnostics:
            self.pub_diag.publish(diagnostics_to_msg(types, t, statuses))
        for level, line in out.log:
            self.log(level, line)


def main(args: list[str] | None = None) -> int:
    """``ros2 run insgps_ros fusion_node``."""
    return spin_node(FusionNode, args)


if __name__ == "__main__":
    sys.exit(main())
