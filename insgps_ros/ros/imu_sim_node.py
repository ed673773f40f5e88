"""``imu_sim_node``: a simulated scenario's IMU samples (``/imu/data``) and truth (``/ground_truth/odom``).

Hosts :class:`insgps_ros.graph.imu_sim.ImuSimComponent`. A timer at the IMU
rate releases the samples whose stamp has come. ``/imu/data`` is published
with sensor-data QoS, ``/ground_truth/odom`` reliable.

Time. Scenario time zero is stamp ``sim.start_time`` if set, else the node's
clock when the scenario starts: once ``/imu/data`` has
``sim.wait_for_subscribers`` subscribers, and :data:`START_GRACE` s of wall
time more for the others to be matched (so nothing of the scenario's start is
lost to discovery; at most :data:`START_WAIT` s after the node started,
subscribers or not). The node
publishes that stamp on ``/sim/start_time`` (reliable, transient local), so a
``gps_sim_node`` in another process, started before or after it, stamps its
fixes on the same time line. With ``sim.rate: R > 0`` the node is the clock:
it publishes ``/clock`` running at R times real time from the wall time at its
start, and releases the samples by that clock; run every node of the graph
with ``use_sim_time: true`` (``bringup --rate R`` does).

Parameters (``insgps_ros.graph.params``): ``scenario``, ``seed``, ``imu_topic``,
``sim.start_time``, ``sim.rate``, ``use_sim_time``. The simulated IMU's grade is the scenario's.

    ros2 run insgps_ros imu_sim_node --ros-args -p scenario:=paper_planar
    ros2 run insgps_ros imu_sim_node --ros-args -p scenario:=paper_planar -p sim.rate:=10.0 \
        -p use_sim_time:=true
"""

from __future__ import annotations

from insgps_ros.ros.startup import quiet_interrupt

with quiet_interrupt():  # Ctrl-C while importing: a quiet exit, status 0
    import math
    import sys
    import time
    from typing import Any

    from builtin_interfaces.msg import Time
    from nav_msgs.msg import Odometry
    from rclpy.clock import Clock, ClockType
    from rosgraph_msgs.msg import Clock as ClockMsg
    from sensor_msgs.msg import Imu

    from insgps_ros.graph.cdr import imu_to_cdr, odom_to_cdr
    from insgps_ros.graph.imu_sim import ImuSimComponent
    from insgps_ros.graph.params import IMU_SIM, ParameterError
    from insgps_ros.graph.types import ns_to_t, t_to_ns
    from insgps_ros.ros.common import (
        CLOCK_QOS,
        OUTPUT_QOS,
        SENSOR_QOS,
        START_TIME_QOS,
        START_TIME_TOPIC,
        ComponentNode,
        SimShared,
        spin_node,
    )

#: Shortest tick of the release timer with ``sim.rate``, s of wall time: ``/clock`` at 100 Hz at most
#: (every node with ``use_sim_time`` takes each ``/clock`` message in a callback), several IMU
#: samples per tick above 1x.
MIN_TICK = 0.01
#: Wall time between the first subscriber of ``/imu/data`` and the scenario start, s.
START_GRACE = 1.0
#: Longest wait for a subscriber before the scenario starts anyway, s of wall time.
START_WAIT = 10.0


class ImuSimNode(ComponentNode):
    """Publishes a simulated run's IMU samples and truth, paced by the node clock (or its own ``/clock``).

    Parameters
    ----------
    shared : SimShared, optional
        The simulated run, shared with a ``gps_sim_node`` in the same process.
    **kwargs
        ``rclpy.node.Node`` keyword arguments.
    """

    #: Schema node name (``insgps_ros.graph.params``).
    NODE = IMU_SIM

    def __init__(self, shared: SimShared | None = None, **kwargs: Any) -> None:
        super().__init__(IMU_SIM, **kwargs)
        self.shared = shared if shared is not None else SimShared()
        try:
            self.run = self.shared.run(self.str_param("scenario"), self.int_param("seed"))
        except ParameterError as exc:
            raise self.fail(str(exc)) from None
        self.sim: ImuSimComponent | None = None
        self.pub_imu = self.output(Imu, self.str_param("imu_topic"), SENSOR_QOS)
        self.pub_truth = self.output(Odometry, "ground_truth/odom", OUTPUT_QOS)
        self.pub_start = self.output(Time, START_TIME_TOPIC, START_TIME_QOS)
        imu_rate = float(self.run.scenario.profile.rate)
        self.rate = self.float_param("sim.rate")
        self._clock_origin: tuple[int, int] | None = None  # (monotonic ns, clock ns) with sim.rate
        self._created = time.monotonic()
        self._subscribed: float | None = None  # wall time the first subscriber was seen
        if self.rate > 0.0:
            self.pub_clock = self.output(ClockMsg, "/clock", CLOCK_QOS)
            period = max(1.0 / (imu_rate * self.rate), MIN_TICK)
            self.timer = self.create_timer(period, self._tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        else:
            self.timer = self.create_timer(1.0 / imu_rate, self._tick)
        self.startup_info(
            f"scenario {self.run.scenario.name!r} (seed {self.values['seed']}): "
            f"{len(self.run.t_imu)} IMU samples at {imu_rate:g} Hz"
            + (f", /clock at {self.rate:g}x real time" if self.rate > 0.0 else "")
        )

    def _now_ns(self) -> int:
        """The clock the samples are released by, ns: the node clock, or the ``/clock`` published here."""
        if self.rate <= 0.0:
            return self.get_clock().now().nanoseconds
        mono = time.monotonic_ns()
        if self._clock_origin is None:
            self._clock_origin = (mono, time.time_ns())
        mono0, clock0 = self._clock_origin
        now = clock0 + round((mono - mono0) * self.rate)
        sec, nanosec = divmod(now, 1_000_000_000)
        self.pub_clock.publish(ClockMsg(clock=Time(sec=sec, nanosec=nanosec)))
        return now

    def _tick(self) -> None:
        now = self._now_ns()
        if now <= 0:  # use_sim_time before the first /clock
            return
        if self.sim is None:
            if not self._ready():
                return
            start = self.float_param("sim.start_time")
            t0 = ns_to_t(now) if math.isnan(start) else start
            sec, nanosec = divmod(t_to_ns(t0), 1_000_000_000)
            self.pub_start.publish(Time(sec=sec, nanosec=nanosec))
            self.sim = ImuSimComponent(self.run, t0, list(self.values["datum"]))  # type: ignore[arg-type]
        for sample, truth in self.sim.until(ns_to_t(now)):
            self.pub_imu.publish(imu_to_cdr(sample))
            self.pub_truth.publish(odom_to_cdr(truth))
        if self.sim.done:
            self.get_logger().info("scenario finished: no more IMU samples")
            self.timer.cancel()

    def _ready(self) -> bool:
        """True once the scenario may start (see the module docstring)."""
        wall = time.monotonic()
        wanted = max(self.int_param("sim.wait_for_subscribers"), 1)
        if self._subscribed is None and self.pub_imu.get_subscription_count() >= wanted:
            self._subscribed = wall
        if self._subscribed is not None:
            return wall - self._subscribed >= START_GRACE
        if wall - self._created >= START_WAIT:
            self.get_logger().warning(
                f"{self.pub_imu.get_subscription_count()} of {wanted} subscribers of /imu/data after "
                f"{START_WAIT:g} s: starting anyway"
            )
            return True
        return False


def main(args: list[str] | None = None) -> int:
    """``ros2 run insgps_ros imu_sim_node``."""
    return spin_node(ImuSimNode, args)


if __name__ == "__main__":
    sys.exit(main())
