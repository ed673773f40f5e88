"""Playing a recorded bag in time (``insgps play``), without ROS: what to publish, with what QoS, when.

The rclpy host is :mod:`insgps_ros.ros.play`; everything it decides comes from
here, in plain functions that the tests drive with a fake clock:

* :func:`plan_topics`: the bag's topics to publish (``--topics``), under which
  names (``--remap``), with which offered QoS (:func:`offered_qos`, from the
  bag's recorded ``offered_qos_profiles``);
* :class:`Pacer`: publishes a pass over the bag on a monotonic clock against
  the log time scaled by the rate. Each message is due at
  ``t0 + (log_time - bag_start) / rate``; when the player is behind (a loaded
  machine, a slow chunk), due messages go out at once until it has caught up:
  the schedule never drifts. The lag behind schedule is measured per message.
  With a clock rate, ``/clock`` ticks are interleaved (:func:`clock_cdr`).

Time stamps are int nanoseconds; durations in seconds are floats.
"""

from __future__ import annotations

import math
import re
import struct
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosReliability

from insgps_ros.bag import QOS_RELIABLE, QOS_SENSOR, BagReader

__all__ = [
    "CLOCK_TOPIC",
    "CLOCK_TYPE",
    "DEFAULT_CLOCK_HZ",
    "MIN_DEPTH",
    "Pacer",
    "PlayError",
    "PlayOptions",
    "PlayStats",
    "PlayTopic",
    "clock_cdr",
    "offered_qos",
    "parse_rate",
    "parse_remap",
    "plan_topics",
]

#: ``/clock`` rate when ``--clock`` is given without one, Hz of wall time. ``ros2 bag play --clock``
#: uses 40 Hz; 100 Hz lets a 100 Hz timer of a ``use_sim_time`` node tick once per IMU period.
DEFAULT_CLOCK_HZ = 100.0
CLOCK_TOPIC = "/clock"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
#: Publishers keep at least this many messages (``ros2 bag play`` publishes with depth 10).
MIN_DEPTH = 10

_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_TOPIC = re.compile(rf"/?{_TOKEN}(/{_TOKEN})*")
_CDR_LE = b"\x00\x01\x00\x00"
_TIME = struct.Struct("<iI")


class PlayError(Exception):
    """Unusable ``insgps play`` input (topic, remap, rate); ``str(err)`` is one line for the user."""


@dataclass(frozen=True)
class PlayOptions:
    """What ``insgps play`` was asked for (see ``insgps play --help``).

    Attributes
    ----------
    rate : float
        Playback speed, > 0 (1: as recorded).
    clock_hz : float
        ``/clock`` messages per second of wall time; 0: no ``/clock``.
    loop : bool
        Start over at the end, until interrupted.
    topics : tuple of str
        Only these topics (empty: all).
    remaps : tuple of (str, str)
        ``(FROM, TO)`` topic renames.
    delay : float
        Seconds to wait before the first message.
    wait_for_subscribers : bool
        Wait until every published topic has a subscriber (at most ``wait_timeout`` s).
    wait_timeout : float
        See ``wait_for_subscribers``, s.
    progress : bool
        Progress line on a terminal.
    ros_args : tuple of str
        ROS arguments for rclpy (``--ros-args ...``).
    """

    rate: float = 1.0
    clock_hz: float = 0.0
    loop: bool = False
    topics: tuple[str, ...] = ()
    remaps: tuple[tuple[str, str], ...] = ()
    delay: float = 0.0
    wait_for_subscribers: bool = False
    wait_timeout: float = 30.0
    progress: bool = True
    ros_args: tuple[str, ...] = ()


# ------------------------------------------------------------------------------------------------
# arguments
# ------------------------------------------------------------------------------------------------
def parse_rate(text: str) -> float:
    """A ``--rate`` value: a finite number > 0 (1 = recorded speed). PlayError otherwise."""
    try:
        rate = float(text)
    except ValueError:
        raise PlayError(f"rate must be a number > 0, got {text!r}") from None
    if not (rate > 0.0 and math.isfinite(rate)):
        raise PlayError(f"rate must be a number > 0, got {text!r}")
    return rate


def absolute(name: str) -> str:
    """A topic name as absolute (the player node is in the root namespace): ``imu`` -> ``/imu``."""
    return name if name.startswith("/") else "/" + name


def _check_topic(name: str, what: str) -> str:
    if not _TOPIC.fullmatch(name) or "__" in name:
        raise PlayError(f"{what}: {name!r} is not a topic name")
    return absolute(name)


def parse_remap(text: str) -> tuple[str, str]:
    """A ``--remap FROM:=TO`` rule as absolute ``(FROM, TO)``; PlayError if it is not one.

    Examples
    --------
    >>> parse_remap("imu/data:=/xsens/imu")
    ('/imu/data', '/xsens/imu')
    """
    src, sep, dst = text.partition(":=")
    if not sep or not src or not dst:
        raise PlayError(f"remap must be FROM:=TO, got {text!r}")
    return _check_topic(src, f"remap {text!r}"), _check_topic(dst, f"remap {text!r}")


# ------------------------------------------------------------------------------------------------
# topics and QoS
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlayTopic:
    """A bag topic as it is played.

    Attributes
    ----------
    name : str
        Topic in the bag.
    out_name : str
        Topic it is published on (after ``--remap``).
    msgtype : str
        ROS 2 type, e.g. ``sensor_msgs/msg/Imu``.
    qos : rosbags.interfaces.Qos
        Offered QoS of the publisher (:func:`offered_qos`).
    count : int
        Messages in the bag.
    """

    name: str
    out_name: str
    msgtype: str
    qos: Qos
    count: int


def _policies(q: Qos) -> tuple[object, ...]:
    """What a subscriber sees of an offer (everything but history and depth)."""
    return (
        q.reliability,
        q.durability,
        q.deadline,
        q.lifespan,
        q.liveliness,
        q.liveliness_lease_duration,
        q.avoid_ros_namespace_conventions,
    )


def offered_qos(msgtype: str, profiles: Sequence[Qos]) -> Qos:
    """The QoS to publish a topic with, from the profiles its recorded publishers offered.

    * One profile (or several alike): its policies (reliability, durability,
      deadline, lifespan, liveliness and its lease), as ``ros2 bag play`` does;
      history keep-last with the recorded depth, at least :data:`MIN_DEPTH`
      (keep-all stays keep-all). Subscribers see no history or depth.
    * Several that differ (publishers with other QoS on one topic): the least
      demanding, so every subscriber one of them reached is reached: best
      effort if any was, volatile if any was; the rest of the first.
    * None recorded (bags converted from ROS 1, some recorders): sensor-data
      QoS (best effort, volatile) for ``sensor_msgs`` types, reliable, volatile
      otherwise.

    Parameters
    ----------
    msgtype : str
        ROS 2 type name.
    profiles : sequence of rosbags.interfaces.Qos
        ``offered_qos_profiles`` of the topic's connections.

    Returns
    -------
    rosbags.interfaces.Qos
    """
    if not profiles:
        base = QOS_SENSOR if msgtype.startswith("sensor_msgs/") else QOS_RELIABLE
    else:
        base = profiles[0]
        if any(_policies(p) != _policies(base) for p in profiles[1:]):
            if any(p.reliability == QosReliability.BEST_EFFORT for p in profiles):
                base = base._replace(reliability=QosReliability.BEST_EFFORT)
            if any(p.durability == QosDurability.VOLATILE for p in profiles):
                base = base._replace(durability=QosDurability.VOLATILE)
    if base.history == QosHistory.KEEP_ALL:
        return base
    depth = max([p.depth for p in profiles if p.history == QosHistory.KEEP_LAST] + [base.depth, MIN_DEPTH])
    return base._replace(history=QosHistory.KEEP_LAST, depth=int(depth))


def plan_topics(
    reader: BagReader,
    topics: Sequence[str] | None = None,
    remaps: Sequence[tuple[str, str]] = (),
    warn: Callable[[str], None] | None = None,
) -> list[PlayTopic]:
    """The topics to play: selected, remapped, with their offered QoS, in the bag's order.

    Parameters
    ----------
    reader : BagReader
        Open bag.
    topics : sequence of str, optional
        Only these (``--topics``; relative names are taken as absolute). Default: all.
    remaps : sequence of (str, str)
        ``(FROM, TO)`` rules (:func:`parse_remap`); the first that names a topic renames it.
    warn : callable, optional
        Called with one line for a remap that names no topic of the bag.

    Returns
    -------
    list of PlayTopic
        Topics with messages.

    Raises
    ------
    PlayError
        A selected topic is not in the bag; two topics of different types would
        be published on one name; nothing is left to play.
    """
    in_bag = reader.topics()
    if topics:
        wanted = [_check_topic(t, "--topics") for t in topics]
        missing = [t for t in wanted if t not in in_bag]
        if missing:
            present = ", ".join(sorted(in_bag)) or "none"
            raise PlayError(f"{reader.path}: no topic {', '.join(missing)} (topics: {present})")
        names = [t for t in in_bag if t in set(wanted)]
    else:
        names = list(in_bag)
    rules = dict(reversed(list(remaps)))  # the first rule for a name wins
    if warn is not None:
        for src in dict.fromkeys(src for src, _ in remaps):
            if src not in in_bag:
                warn(f"--remap {src}:={rules[src]}: the bag has no topic {src}")
    planned: list[PlayTopic] = []
    out_types: dict[str, tuple[str, str]] = {}
    for name in names:
        msgtype = in_bag[name]
        out = rules.get(name, name)
        if out in out_types and out_types[out][1] != msgtype:
            other, other_type = out_types[out]
            raise PlayError(f"{name} ({msgtype}) and {other} ({other_type}) would both be published on {out}")
        out_types[out] = (name, msgtype)
        count = reader.message_count(name)
        if count:
            qos = offered_qos(msgtype, reader.offered_qos(name))
            planned.append(PlayTopic(name, out, msgtype, qos, count))
    if not planned:
        raise PlayError(f"{reader.path}: no messages to play")
    return planned


# ------------------------------------------------------------------------------------------------
# pacing
# ------------------------------------------------------------------------------------------------
def clock_cdr(stamp_ns: int) -> bytes:
    """A ``rosgraph_msgs/msg/Clock`` message for ``stamp_ns`` (ns), serialised (CDR, little endian)."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return _CDR_LE + _TIME.pack(sec, nsec)


@dataclass
class PlayStats:
    """What a play published so far (kept up to date while playing, so also after Ctrl-C).

    Attributes
    ----------
    published : dict
        Topic in the bag -> messages published.
    clock : int
        ``/clock`` messages published.
    max_lag_ns : int
        Largest delay of a message behind its schedule, ns.
    passes : int
        Passes over the bag begun (``--loop``).
    """

    published: dict[str, int] = field(default_factory=dict)
    clock: int = 0
    max_lag_ns: int = 0
    passes: int = 0

    @property
    def total(self) -> int:
        """Messages published, every topic (``/clock`` not counted)."""
        return sum(self.published.values())


#: Longest single sleep, s: a signal taken by another thread (DDS's) interrupts no sleep of the main
#: thread, so Ctrl-C is acted on only when the main thread wakes.
MAX_NAP = 0.05


def nap(seconds: float) -> None:
    """``time.sleep`` in slices of at most :data:`MAX_NAP` s (Ctrl-C acted on within one slice)."""
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0.0:
        time.sleep(min(left, MAX_NAP))


class Pacer:
    """Publishes messages at their log time scaled by ``rate``, on a monotonic clock.

    Parameters
    ----------
    rate : float
        Playback speed (2 = twice as fast as recorded), > 0.
    clock_hz : float
        ``/clock`` messages per second of wall time; 0: none.
    now_ns : callable
        Monotonic clock, ns (``time.monotonic_ns``; a fake one in tests).
    sleep : callable
        Sleeps for a number of seconds (:func:`nap`).

    Attributes
    ----------
    stats : PlayStats
        Counts and lag, updated as messages are published.
    """

    def __init__(
        self,
        rate: float = 1.0,
        clock_hz: float = 0.0,
        now_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = nap,
    ) -> None:
        if not (rate > 0.0 and math.isfinite(rate)):
            raise ValueError(f"rate must be > 0, got {rate!r}")
        if not (clock_hz >= 0.0 and math.isfinite(clock_hz)):
            raise ValueError(f"clock rate must be >= 0, got {clock_hz!r}")
        self.rate = float(rate)
        self.clock_period_ns = round(1e9 / clock_hz) if clock_hz > 0.0 else 0
        self.now_ns = now_ns
        self.sleep = sleep
        self.stats = PlayStats()
        self._t0 = self._start = self._next_tick = 0  # the pass being played (monotonic ns, log ns)

    def hold(self, seconds: float, clock_ns: int, publish_clock: Callable[[int], None] | None = None) -> None:
        """Wait ``seconds`` of wall time (``--delay``), publishing ``/clock`` at ``clock_ns`` meanwhile."""
        end = self.now_ns() + round(seconds * 1e9)
        while True:
            now = self.now_ns()
            if publish_clock is not None:
                self._clock(publish_clock, clock_ns)
            if now >= end:
                return
            step = end - now
            if publish_clock is not None and self.clock_period_ns:
                step = min(step, self.clock_period_ns)
            self.sleep(step / 1e9)

    def _clock(self, publish_clock: Callable[[int], None], stamp_ns: int) -> None:
        publish_clock(stamp_ns)
        self.stats.clock += 1

    def play(
        self,
        messages: Iterable[tuple[str, int, bytes]],
        start_ns: int,
        end_ns: int,
        publish: Callable[[str, bytes], None],
        publish_clock: Callable[[int], None] | None = None,
        progress: Callable[[float], None] | None = None,
    ) -> None:
        """One pass over the bag.

        Parameters
        ----------
        messages : iterable of (topic, log_time_ns, cdr_bytes)
            In log-time order (``BagReader.messages``).
        start_ns, end_ns : int
            The bag's first and last log time, ns: the pass starts now at
            ``start_ns`` and ends at ``end_ns`` (its /clock covers both).
        publish : callable
            ``publish(topic, data)``: sends one message.
        publish_clock : callable, optional
            ``publish_clock(stamp_ns)``: sends ``/clock``; needs ``clock_hz`` > 0.
            It is sent at ``start_ns`` before the first message, every clock
            period with the bag time of the moment (never later than the next
            message to go out, so it is monotonic and never ahead of the data),
            and at ``end_ns`` when the pass ends: at the schedule of ``end_ns``,
            so a pass lasts the bag's span / rate whatever topics are played.
        progress : callable, optional
            Called with the fraction of the bag's time span played, 0..1.
        """
        stats = self.stats
        stats.passes += 1
        clock = publish_clock if self.clock_period_ns else None
        span = max(end_ns - start_ns, 1)
        t0 = self.now_ns()
        self._t0, self._start, self._next_tick = t0, start_ns, t0 + self.clock_period_ns
        if clock is not None:
            self._clock(clock, start_ns)
        published = stats.published
        rate = self.rate
        for topic, log_ns, data in messages:
            due = t0 + round((log_ns - start_ns) / rate)
            now = self._wait_until(due, log_ns, clock)
            # Counted first: a Ctrl-C during the (C) publish call is raised once it has returned.
            published[topic] = published.get(topic, 0) + 1
            lag = now - due
            if lag > stats.max_lag_ns:
                stats.max_lag_ns = lag
            publish(topic, data)
            if progress is not None:
                progress((log_ns - start_ns) / span)
        # The pass lasts the bag's span (the topics played may end before the bag does).
        self._wait_until(t0 + round((end_ns - start_ns) / rate), end_ns, clock)
        if clock is not None:
            self._clock(clock, end_ns)
        if progress is not None:
            progress(1.0)

    def _wait_until(self, due: int, log_ns: int, clock: Callable[[int], None] | None) -> int:
        """Sleep until monotonic time ``due`` (ns), ticking ``/clock`` meanwhile; the time then.

        Returns at once when ``due`` has passed (behind schedule). A clock tick
        carries the bag time of the moment, at most ``log_ns`` (the next message's).
        """
        now_ns, sleep, period = self.now_ns, self.sleep, self.clock_period_ns
        while True:
            now = now_ns()
            if clock is not None and now >= self._next_tick:
                bag_now = self._start + round((now - self._t0) * self.rate)
                self._clock(clock, min(bag_now, log_ns))
                self._next_tick += period
                if self._next_tick <= now:  # behind: ticks are not caught up, only the schedule
                    self._next_tick = now + period
            if now >= due:
                return now
            wake = due if clock is None else min(due, self._next_tick)
            sleep((wake - now) / 1e9)
