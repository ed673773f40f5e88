"""``ins_node``: the strapdown INS in ECEF, corrected in closed loop by ``fusion_node``.

Hosts :class:`insgps_ros.graph.ins.InsComponent`.

* in: the IMU topic (``imu_topic``, sensor-data QoS); ``ins/reset`` (nav_msgs/Odometry)
  and ``ins/imu_bias`` (sensor_msgs/Imu), reliable; ``ins/imu_scale`` (sensor_msgs/Imu,
  scale-factor estimates: fractions, accelerometer in linear_acceleration, gyro in
  angular_velocity) when the fusion estimates them;
* out: ``ins/odom`` (nav_msgs/Odometry at the IMU rate, frame ``earth``), reliable.

Names are relative: ``/ins/odom`` ... in the root namespace. With ``ins.free: true``
the node is the free (uncorrected) INS: it takes its initial state from the
fusion's global ``/ins/reset``, ignores every later correction and publishes
``odom``, which is ``/ins_free/odom`` in the namespace ``/ins_free`` where
``bringup`` runs it (the README's topic, and the offline replay's)::

    ros2 run insgps_ros ins_node
    ros2 run insgps_ros ins_node --ros-args -r __ns:=/ins_free -p ins.free:=true
"""

from __future__ import annotations

from insgps_ros.ros.startup import quiet_interrupt

with quiet_interrupt():  # Ctrl-C while importing: a quiet exit, status 0
    import sys
    from typing import Any

    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Imu

    from insgps_ros.graph.blocks import Encoder, imu_samples_from_cdr
    from insgps_ros.graph.cdr import DecodeError, imu_from_cdr, odom_from_cdr, odom_to_cdr
    from insgps_ros.graph.frames import BODY_FRAME, EARTH_FRAME, nav_to_odom
    from insgps_ros.graph.inputs import FAR, INVALID, RANGE
    from insgps_ros.graph.ins import InsComponent
    from insgps_ros.graph.params import INS
    from insgps_ros.graph.types import DIAG_WARN, ImuSample, Odom
    from insgps_ros.nav.strapdown import NavState
    from insgps_ros.ros.common import CORRECTION_QOS, OUTPUT_QOS, SENSOR_IN_QOS, ComponentNode, spin_node
    from insgps_ros.ros.executor import LeanExecutor

#: From this many states of one wake-up on, ``/ins/odom`` is encoded from a template (numpy): below it
#: the per-message codec is cheaper (measured: 10 us per state per message, templates 24 us per state
#: in blocks of 4, 17 in blocks of 8, 10 in blocks of 16).
BLOCK_ENCODE = 16
#: The fusion's correction topic that a free INS takes its initial state from (not namespaced).
FREE_RESET_TOPIC = "/ins/reset"
#: What a free INS publishes (relative: ``/ins_free/odom`` in the namespace ``/ins_free``, as the
#: offline replay writes it).
FREE_ODOM_TOPIC = "odom"


class InsNode(ComponentNode):
    """Strapdown INS node.

    Parameters
    ----------
    **kwargs
        ``rclpy.node.Node`` keyword arguments.
    """

    #: Schema node name (``insgps_ros.graph.params``).
    NODE = INS

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(INS, **kwargs)
        self.free = self.bool_param("ins.free")
        self.ins = InsComponent.from_params(self.values)
        odom_topic = FREE_ODOM_TOPIC if self.free else "ins/odom"
        self.pub_odom = self.output(Odometry, odom_topic, OUTPUT_QOS)
        # Raw CDR in and out (graph.cdr's codecs): no rclpy message objects at the IMU rate. A
        # message that is not what its topic says is counted and logged (ComponentNode.undecodable).
        imu_topic = self.str_param("imu_topic")
        self.imu_sub = self.create_subscription(Imu, imu_topic, self._on_imu, SENSOR_IN_QOS, raw=True)
        self._imu_name = self.resolve_topic_name(imu_topic)
        reset_topic = FREE_RESET_TOPIC if self.free else "ins/reset"
        self.decoded_input(Odometry, reset_topic, self._on_reset, CORRECTION_QOS, odom_from_cdr, quiet=True)
        if not self.free:
            self.decoded_input(Imu, "ins/imu_bias", self._on_bias, CORRECTION_QOS, imu_from_cdr, quiet=True)
            self.decoded_input(Imu, "ins/imu_scale", self._on_scale, CORRECTION_QOS, imu_from_cdr, quiet=True)
        self._reported: dict[str, int] = {}  # what the gate dropped and the INS refused, as last logged
        self._stale_logged = 0
        self._imu_batch: list[bytes] = []  # the IMU records (CDR) of this wake-up (end_of_batch)
        self.encoder = Encoder()
        self.base_frame = BODY_FRAME
        self._missing_logged = 0
        self.startup_info(
            ("free INS: " if self.free else "")
            + f"waiting for the initial state on {self.resolve_topic_name(reset_topic)}"
        )

    def _on_imu(self, data: bytes) -> None:
        self._imu_batch.append(data)
        if not isinstance(self.executor, LeanExecutor):  # only it calls end_of_batch
            self.end_of_batch()

    def end_of_batch(self) -> None:
        """The IMU samples of one wake-up (LeanExecutor), decoded and integrated as one block.

        Copies of one record count once; a record that is no ``sensor_msgs/Imu`` costs only itself.
        """
        if not self._imu_batch:
            return
        records, self._imu_batch = list(dict.fromkeys(self._imu_batch)), []
        errors: list[DecodeError] = []
        batch = imu_samples_from_cdr(records, errors.append)
        if errors:
            self.undecodable(self._imu_name, str(errors[-1]), len(errors))
        if batch:
            block = self.ins.step_block(batch)
            if len(block) >= BLOCK_ENCODE:
                t, *arrays = block.arrays()
                _, rows = self.encoder.ins_arrays(t, tuple(arrays), EARTH_FRAME, self.base_frame)  # type: ignore[arg-type]
                for row in rows:
                    self.pub_odom.publish(row.tobytes())
            else:
                t, r, v, C, w = block.arrays()
                for k, tk in enumerate(t):
                    state = NavState(tk, r[k], v[k], C[k])
                    self.pub_odom.publish(odom_to_cdr(nav_to_odom(state, w[k], self.base_frame)))
        self._report_gate()
        missing = self.ins.gate.missing
        if missing > self._missing_logged:
            self._missing_logged = missing
            self.get_logger().warning(
                f"{missing} IMU samples missing (from the stamps): input queue overflow or driver",
                throttle_duration_sec=5.0,
            )

    def _on_reset(self, reset: Odom) -> None:
        self.end_of_batch()  # the samples before it first (publication order)
        was_initialised = self.ins.initialised
        applied = self.ins.on_reset(reset)
        if applied and not was_initialised:
            nav = self.ins.nav
            self.get_logger().info(f"initialised at t={nav.t:.3f} s" if nav is not None else "initialised")
        self._report_stale()

    def _on_bias(self, bias: ImuSample) -> None:
        self.end_of_batch()
        self.ins.on_bias(bias)
        self._report_stale()

    def _on_scale(self, scale: ImuSample) -> None:
        self.end_of_batch()
        self.ins.on_scale(scale)
        self._report_stale()

    def _report_gate(self) -> None:
        """Log (at most once per cause per 10 s) what the gate dropped since the last line."""
        gate, topic = self.ins.gate, self._imu_name
        for verdict in (INVALID, RANGE, FAR):
            n = gate.counts[verdict]
            if n > self._reported.get(verdict, 0):
                self._reported[verdict] = n
                line = f"{topic}: sample dropped, {gate.last_problem} ({n} {verdict.replace('_', ' ')})"
                self.log_limited(verdict, DIAG_WARN, line)
        if gate.other_samples > self._reported.get("time_base", 0):
            self._reported["time_base"] = gate.other_samples
            self.log_limited("time_base", DIAG_WARN, (
                f"{topic}: stamps in two time bases ({self.imu_sub.get_publisher_count()} publishers): those "
                f"{gate.other_base:+.3f} s from the INS's are ignored ({gate.other_samples} samples so far)"
            ))  # fmt: skip

    def _report_stale(self) -> None:
        refused = self.ins.counters.invalid_corrections
        if refused > self._reported.get("correction", 0):
            self._reported["correction"] = refused
            line = f"correction refused, {self.ins.last_problem} ({refused} in all)"
            self.log_limited("correction", DIAG_WARN, line)
        stale = self.ins.counters.stale_corrections
        if stale > self._stale_logged:
            self._stale_logged = stale
            self.get_logger().warning(
                f"{stale} correction(s) older than the IMU buffer (ins.buffer_length "
                f"{self.ins.buffer_length:g} s) were not applied",
                throttle_duration_sec=10.0,
            )


def main(args: list[str] | None = None) -> int:
    """``ros2 run insgps_ros ins_node``."""
    return spin_node(InsNode, args)


if __name__ == "__main__":
    sys.exit(main())
