"""``gps_sim_node``: a simulated scenario's GNSS fixes on ``/gps/fix`` (and velocities on ``/gps/vel``).

Hosts :class:`insgps_ros.graph.gps_sim.GpsSimComponent`. A timer at the fix
rate releases the fixes whose stamp has come on the node clock (epochs in an
outage are published as ``STATUS_NO_FIX``, as receivers do). When the
scenario's receiver gives Doppler velocities (``gnss: {velocity_sigma: ...}``
> 0), each valid epoch's velocity follows its fix on ``gnss_velocity_topic``
(empty: ``/gps/vel``) as ``geometry_msgs/TwistWithCovarianceStamped``: the
antenna's velocity over ground in ENU (m/s) in ``twist.linear``, its
covariance ((m/s)^2) in the linear 3x3 block, frame ``gnss_link``, what
``insgps simulate`` writes into a bag. Published with sensor-data QoS.

Time. Scenario time zero is stamp ``sim.start_time`` if set, else the one that
``imu_sim_node`` publishes on ``/sim/start_time`` (transient local: it reaches
this node whether it starts before or after the IMU simulator, in the same
process or another), so the fixes lie on the IMU's time line. A new start time
(the IMU simulator restarted) starts the fixes over.

Parameters: ``scenario``, ``seed``, ``gnss_topic``, ``gnss_velocity_topic``, ``sim.start_time``,
``use_sim_time``.

    ros2 run insgps_ros gps_sim_node --ros-args -p scenario:=paper_planar
"""

from __future__ import annotations

from insgps_ros.ros.startup import quiet_interrupt

with quiet_interrupt():  # Ctrl-C while importing: a quiet exit, status 0
    import math
    import sys
    from typing import Any

    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import TwistWithCovarianceStamped
    from rclpy.publisher import Publisher
    from sensor_msgs.msg import NavSatFix

    from insgps_ros.graph.cdr import fix_to_cdr
    from insgps_ros.graph.gps_sim import GpsSimComponent
    from insgps_ros.graph.msgs import stamp_to_t, velocity_to_msg
    from insgps_ros.graph.params import GPS_SIM, ParameterError
    from insgps_ros.ros.common import (
        SENSOR_QOS,
        START_TIME_QOS,
        START_TIME_TOPIC,
        ComponentNode,
        SimShared,
        msg_types,
        spin_node,
    )
    from insgps_ros.sim.scenario import GNSS_VELOCITY_TOPIC

#: Longest time between a fix's stamp and its publication, s (the /clock tick of ``sim.rate``).
PUBLISH_TICK = 0.01


class GpsSimNode(ComponentNode):
    """Publishes a simulated run's GNSS fixes, paced by the node clock.

    Parameters
    ----------
    shared : SimShared, optional
        The simulated run, shared with an ``imu_sim_node`` in the same process.
    **kwargs
        ``rclpy.node.Node`` keyword arguments.
    """

    #: Schema node name (``insgps_ros.graph.params``).
    NODE = GPS_SIM

    def __init__(self, shared: SimShared | None = None, **kwargs: Any) -> None:
        super().__init__(GPS_SIM, **kwargs)
        self.shared = shared if shared is not None else SimShared()
        try:
            self.run = self.shared.run(self.str_param("scenario"), self.int_param("seed"))
        except ParameterError as exc:
            raise self.fail(str(exc)) from None
        self.sim: GpsSimComponent | None = None
        start = self.float_param("sim.start_time")
        self.t0: float | None = None if math.isnan(start) else start
        if self.t0 is None:
            self.decoded_input(Time, START_TIME_TOPIC, self._on_start_time, START_TIME_QOS, quiet=True)
        self.pub_fix = self.output(NavSatFix, self.str_param("gnss_topic"), SENSOR_QOS)
        self.types = msg_types()
        self.pub_vel: Publisher | None = None
        velocity_sigma = float(self.run.scenario.gnss.velocity_sigma)
        if velocity_sigma > 0.0:
            vel_topic = self.str_param("gnss_velocity_topic") or GNSS_VELOCITY_TOPIC
            self.pub_vel = self.output(TwistWithCovarianceStamped, vel_topic, SENSOR_QOS)
        rate = float(self.run.scenario.gnss.rate_hz)
        # Each fix goes out within PUBLISH_TICK of its stamp, as the simulated bag orders it: a timer
        # at the fix rate would publish with the timer's phase (up to a whole fix interval late).
        self.timer = self.create_timer(min(1.0 / rate, PUBLISH_TICK), self._tick)
        self.startup_info(
            f"scenario {self.run.scenario.name!r} (seed {self.values['seed']}): "
            f"{len(self.run.gnss.t)} GNSS epochs at {rate:g} Hz"
            + (
                ""
                if self.pub_vel is None
                else f", velocities ({velocity_sigma:g} m/s) on {self.pub_vel.topic_name}"
            )
            + ("" if self.t0 is None else f", scenario start at stamp {self.t0:.3f} s")
        )

    def _on_start_time(self, msg: Time) -> None:
        t0 = stamp_to_t(msg)
        if t0 != self.t0:
            if self.t0 is not None:
                self.get_logger().info(f"new scenario start at stamp {t0:.3f} s: fixes start over")
            self.t0, self.sim = t0, None

    def _tick(self) -> None:
        now = self.now_s()
        if now <= 0.0:  # use_sim_time before the first /clock
            return
        if self.sim is None:
            if self.t0 is None:
                self.get_logger().info(
                    f"waiting for the scenario start time on {self.resolve_topic_name(START_TIME_TOPIC)} "
                    "(published by imu_sim_node; or set sim.start_time)",
                    throttle_duration_sec=5.0,
                )
                return
            self.sim = GpsSimComponent(self.run, self.t0)
        for fix in self.sim.until(now):
            self.pub_fix.publish(fix_to_cdr(fix))
        if self.pub_vel is not None:  # after the fixes of the same epochs, as in a simulated bag
            for vel in self.sim.velocities_until(now):
                self.pub_vel.publish(velocity_to_msg(self.types, vel))
        if self.sim.done:
            self.get_logger().info("scenario finished: no more GNSS fixes")
            self.timer.cancel()


def main(args: list[str] | None = None) -> int:
    """``ros2 run insgps_ros gps_sim_node``."""
    return spin_node(GpsSimNode, args)


if __name__ == "__main__":
    sys.exit(main())
