"""Plain navigation data: what the components take and give, with no ROS message in sight.

The components (:mod:`insgps_ros.graph`), the offline host and the nodes work
with these dataclasses: numpy arrays, SI units, angles in rad, time ``t`` in
float seconds. Their mapping to and from ROS 2 message objects is
:mod:`insgps_ros.graph.msgs` (the only module that knows message field
names), to and from CDR bytes :mod:`insgps_ros.graph.cdr`; both import this
module, neither imports the other. The constants are the ROS type names and
the enumerations of the messages these data travel in (NavSatStatus,
covariance types, diagnostic levels).

Time
----
Plain data carry the measurement time ``t`` as float seconds since the epoch
of the message stamps (Unix time for real recordings, scenario time for
simulations). On the wire it is an integer number of nanoseconds
(``builtin_interfaces/Time``). Near Unix time a float has a resolution of about
0.24 us, so ``ns -> t -> ns`` by arithmetic alone would move a stamp by up to
120 ns. Stamps are therefore kept exact: every stamp decoded from a message
is remembered (:data:`STAMPS`, the last few thousand), and :func:`t_to_ns`
gives back the very nanoseconds of a remembered ``t``. An output stamped with
an input's time (``/odometry/filtered`` at an IMU sample, ``/ins/reset`` at a
GNSS epoch) so carries the input's stamp to the nanosecond, and joins it
exactly. Other times are rounded to the nearest ns.

Conventions
-----------
REP-103 / REP-105 / REP-145 (see ``DESIGN.md`` section 8): IMU specific force
includes gravity (+g up at rest) and is in the body FLU frame; NavSatFix
position covariance is in ENU, m^2, row-major; Odometry pose is in
``header.frame_id``, twist in ``child_frame_id``, covariances are 6x6 row-major
over (x, y, z, rotX, rotY, rotZ). Quaternions are stored as ``(x, y, z, w)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "COVARIANCE_TYPE_APPROXIMATED",
    "COVARIANCE_TYPE_DIAGONAL_KNOWN",
    "COVARIANCE_TYPE_KNOWN",
    "COVARIANCE_TYPE_UNKNOWN",
    "DIAG_ERROR",
    "DIAG_OK",
    "DIAG_STALE",
    "DIAG_WARN",
    "MSGTYPE_DIAGNOSTIC_ARRAY",
    "MSGTYPE_IMU",
    "MSGTYPE_NAVSATFIX",
    "MSGTYPE_ODOMETRY",
    "MSGTYPE_POSE_COV_STAMPED",
    "MSGTYPE_TF",
    "MSGTYPE_TWIST_COV_STAMPED",
    "SERVICE_COMPASS",
    "SERVICE_GALILEO",
    "SERVICE_GLONASS",
    "SERVICE_GPS",
    "SERVICE_UNKNOWN",
    "STAMPS",
    "STATUS_FIX",
    "STATUS_GBAS_FIX",
    "STATUS_NO_FIX",
    "STATUS_SBAS_FIX",
    "STATUS_UNKNOWN",
    "DiagStatus",
    "GnssFix",
    "GnssVelocity",
    "ImuSample",
    "Odom",
    "PoseStamped",
    "StampBook",
    "Transform",
    "ns_to_t",
    "t_to_ns",
    "ts_to_ns",
]

# --------------------------------------------------------------------------- constants

#: ROS 2 message type names (rosbag2 / typestore spelling).
MSGTYPE_IMU = "sensor_msgs/msg/Imu"
MSGTYPE_NAVSATFIX = "sensor_msgs/msg/NavSatFix"
MSGTYPE_ODOMETRY = "nav_msgs/msg/Odometry"
MSGTYPE_DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
MSGTYPE_TF = "tf2_msgs/msg/TFMessage"
MSGTYPE_POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
MSGTYPE_TWIST_COV_STAMPED = "geometry_msgs/msg/TwistWithCovarianceStamped"

# sensor_msgs/NavSatStatus.status (Jazzy adds STATUS_UNKNOWN). ``>= STATUS_FIX`` is a valid fix.
STATUS_UNKNOWN = -2
STATUS_NO_FIX = -1
STATUS_FIX = 0
STATUS_SBAS_FIX = 1
STATUS_GBAS_FIX = 2

# sensor_msgs/NavSatStatus.service (bit mask).
SERVICE_UNKNOWN = 0
SERVICE_GPS = 1
SERVICE_GLONASS = 2
SERVICE_COMPASS = 4
SERVICE_GALILEO = 8

# sensor_msgs/NavSatFix.position_covariance_type.
COVARIANCE_TYPE_UNKNOWN = 0
COVARIANCE_TYPE_APPROXIMATED = 1
COVARIANCE_TYPE_DIAGONAL_KNOWN = 2
COVARIANCE_TYPE_KNOWN = 3

# diagnostic_msgs/DiagnosticStatus.level.
DIAG_OK = 0
DIAG_WARN = 1
DIAG_ERROR = 2
DIAG_STALE = 3

NS_PER_S = 1_000_000_000
RAD2DEG = 180.0 / math.pi
IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)


# --------------------------------------------------------------------------- time


class StampBook:
    """The integer-nanosecond stamps behind recent float times.

    A float ``t`` made from a stamp by :func:`ns_to_t` is the same float every
    time, so it keys the stamp it came from. Two generations of ``size``
    entries keep the last ``size`` to ``2 size`` stamps (at 1 kHz, 16 s or more:
    corrections refer back at most ``ins.buffer_length``) in bounded memory.
    """

    def __init__(self, size: int = 1 << 14) -> None:
        self._size = size
        self._new: dict[float, int] = {}
        self._old: dict[float, int] = {}

    def remember(self, ns: int) -> float:
        """The float time of stamp ``ns`` (ns), remembered."""
        t = ns_to_t(ns)
        new = self._new
        new[t] = ns
        if len(new) >= self._size:
            self._old, self._new = new, {}
        return t

    def remember_many(self, ns: NDArray) -> list[float]:
        """:meth:`remember` of many stamps (int64 ns array): their float times, the same floats."""
        sec, rem = np.divmod(np.asarray(ns, np.int64), NS_PER_S)
        ts = (sec.astype(float) + rem / 1e9).tolist()  # (ns_to_t's operations, element by element)
        new = self._new
        new.update(zip(ts, ns.tolist(), strict=True))
        if len(new) >= self._size:
            self._old, self._new = new, {}
        return ts

    def get(self, t: float) -> int | None:
        """The remembered stamp (ns) of float time ``t``, or None."""
        ns = self._new.get(t)
        return self._old.get(t) if ns is None else ns


#: Stamps of the messages decoded in this process (see "Time" above).
STAMPS = StampBook()


def t_to_ns(t: float) -> int:
    """Float seconds to integer nanoseconds: the decoded stamp ``t`` came from, else rounded to 1 ns.

    Parameters
    ----------
    t : float
        Time, s.

    Returns
    -------
    int
        Time, ns.

    Raises
    ------
    ValueError
        If ``t`` is not finite.
    """
    ns = STAMPS.get(t)
    if ns is not None:
        return ns
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"time stamp must be finite, got {t}")
    sec = math.floor(t)
    # t - floor(t) is exact in binary floating point, so no precision is lost for large t.
    return sec * NS_PER_S + round((t - sec) * 1e9)


def ts_to_ns(ts: Sequence[float]) -> NDArray:
    """:func:`t_to_ns` of many times: int64 ns, shape (N,) (one dictionary look-up per remembered stamp)."""
    ns = list(map(STAMPS._new.get, ts))
    if None in ns:
        ns = [t_to_ns(t) if k is None else k for t, k in zip(ts, ns, strict=True)]
    return np.array(ns, np.int64)


def ns_to_t(ns: int) -> float:
    """Integer nanoseconds to float seconds (inverse of :func:`t_to_ns`).

    Parameters
    ----------
    ns : int
        Time, ns.

    Returns
    -------
    float
        Time, s (nearest float to ``ns`` * 1e-9 up to one rounding).
    """
    sec, rem = divmod(int(ns), NS_PER_S)
    return sec + rem / 1e9


def _floats(a: ArrayLike) -> list[float]:
    """A vector as Python floats (cheap for a float64 array)."""
    if type(a) is np.ndarray and a.ndim == 1 and a.dtype.char == "d":
        return a.tolist()
    return [float(x) for x in a]  # type: ignore[union-attr]


# --------------------------------------------------------------------------- IMU


@dataclass(eq=False, slots=True)
class ImuSample:
    """One IMU measurement (REP-145).

    Attributes
    ----------
    t : float
        Measurement time, s (float seconds, see module docstring).
    f_ib_b : ndarray, shape (3,)
        Specific force of the body w.r.t. inertial space, in the IMU frame
        (FLU), m/s^2; includes gravity reaction (+g up at rest).
    w_ib_b : ndarray, shape (3,)
        Angular rate of the body w.r.t. inertial space, IMU frame, rad/s.
    orientation_xyzw : ndarray, shape (4,), or None
        Orientation estimate of the sensor, quaternion (x, y, z, w), or None
        when the sensor gives none (``orientation_covariance[0] = -1``).
    frame_id : str
        Frame of the measurements.
    """

    t: float
    f_ib_b: NDArray
    w_ib_b: NDArray
    orientation_xyzw: NDArray | None = None
    frame_id: str = "imu_link"


def _orientation(q: NDArray, cov: Any) -> NDArray | None:
    """The driver's orientation, or None when it gives none.

    None for a zero quaternion, and for the identity with an all-zero
    covariance: what a driver that fills nothing publishes (the message's
    defaults), which must not be taken for a heading of due East, level.
    """
    if not q.any():
        return None
    if q[0] == q[1] == q[2] == 0.0 and abs(q[3]) == 1.0 and not any(float(c) for c in cov):
        return None
    return q


# --------------------------------------------------------------------------- GNSS


@dataclass(eq=False, slots=True)
class GnssFix:
    """One GNSS position fix (``sensor_msgs/NavSatFix`` in SI units).

    Attributes
    ----------
    t : float
        Measurement time, s.
    lat_rad, lon_rad : float
        WGS-84 geodetic latitude and longitude, rad (degrees on the wire).
    alt_m : float
        Height above the WGS-84 ellipsoid, m.
    cov_enu : ndarray, shape (3, 3)
        Position covariance in the local East-North-Up frame, m^2.
    cov_type : int
        ``COVARIANCE_TYPE_*``.
    status : int
        ``STATUS_*``; ``>= STATUS_FIX`` is a fix.
    service : int
        ``SERVICE_*`` bit mask.
    frame_id : str
        Frame of the antenna.
    """

    t: float
    lat_rad: float
    lon_rad: float
    alt_m: float
    cov_enu: NDArray
    cov_type: int
    status: int
    service: int
    frame_id: str

    def is_valid(self) -> bool:
        """True for a usable fix: ``status >= STATUS_FIX`` and finite position."""
        return (
            self.status >= STATUS_FIX
            and math.isfinite(self.lat_rad)
            and math.isfinite(self.lon_rad)
            and math.isfinite(self.alt_m)
        )


@dataclass(eq=False, slots=True)
class GnssVelocity:
    """A GNSS velocity over ground (``geometry_msgs/TwistStamped`` or ``TwistWithCovarianceStamped``).

    As ``nmea_navsat_driver`` publishes it: ``twist.linear`` is the antenna's
    velocity in ENU (x East, y North, z Up), m/s.

    Attributes
    ----------
    t : float
        Measurement time, s.
    v_enu : ndarray, shape (3,)
        Velocity, m/s.
    cov_enu : ndarray, shape (3, 3) or None
        Its covariance, (m/s)^2; None when the message has none (TwistStamped,
        or an all-zero covariance).
    frame_id : str
        Frame of the antenna.
    """

    t: float
    v_enu: NDArray
    cov_enu: NDArray | None
    frame_id: str


# --------------------------------------------------------------------------- odometry


@dataclass(eq=False, slots=True)
class Odom:
    """Pose and twist with covariance (``nav_msgs/Odometry``).

    Attributes
    ----------
    t : float
        Time of validity, s.
    frame_id : str
        Frame of the pose (e.g. ``map`` or ``earth``).
    child_frame_id : str
        Body frame; the twist is expressed in it (e.g. ``base_link``).
    position : ndarray, shape (3,)
        Position of the child origin in ``frame_id``, m.
    orientation_xyzw : ndarray, shape (4,)
        Attitude of the child frame w.r.t. ``frame_id``, quaternion (x, y, z, w).
    linear : ndarray, shape (3,)
        Linear velocity in ``child_frame_id``, m/s.
    angular : ndarray, shape (3,)
        Angular velocity in ``child_frame_id``, rad/s.
    pose_cov : ndarray, shape (6, 6)
        Pose covariance over (x, y, z, rotX, rotY, rotZ), m^2 / rad^2.
    twist_cov : ndarray, shape (6, 6)
        Twist covariance, (m/s)^2 / (rad/s)^2.
    """

    t: float
    frame_id: str
    child_frame_id: str
    position: NDArray
    orientation_xyzw: NDArray
    linear: NDArray
    angular: NDArray
    pose_cov: NDArray
    twist_cov: NDArray


# --------------------------------------------------------------------------- diagnostics


@dataclass(eq=False, slots=True)
class DiagStatus:
    """One ``diagnostic_msgs/DiagnosticStatus``.

    Attributes
    ----------
    name : str
        Name of the monitored component, e.g. ``"insgps: fusion"``.
    level : int
        ``DIAG_OK`` (0), ``DIAG_WARN`` (1), ``DIAG_ERROR`` (2) or ``DIAG_STALE`` (3).
    message : str
        Short human-readable summary.
    hardware_id : str
        Hardware identifier, may be empty.
    values : dict of str to str
        Key/value pairs (values are passed through ``str`` when building messages).
    """

    OK: ClassVar[int] = DIAG_OK
    WARN: ClassVar[int] = DIAG_WARN
    ERROR: ClassVar[int] = DIAG_ERROR
    STALE: ClassVar[int] = DIAG_STALE

    name: str
    level: int
    message: str = ""
    hardware_id: str = ""
    values: dict[str, str] = field(default_factory=dict)


# --------------------------------------------------------------------------- transforms (/tf)


@dataclass(eq=False, slots=True)
class Transform:
    """One ``geometry_msgs/TransformStamped``: the pose of ``child_frame_id`` in ``frame_id``.

    Attributes
    ----------
    t : float
        Stamp, s.
    frame_id, child_frame_id : str
        Parent and child frames.
    translation : ndarray, shape (3,)
        Child origin in the parent frame, m.
    rotation_xyzw : ndarray, shape (4,)
        Child axes in the parent frame, quaternion (x, y, z, w).
    """

    t: float
    frame_id: str
    child_frame_id: str
    translation: NDArray
    rotation_xyzw: NDArray


# --------------------------------------------------------------------------- pose (set_pose)


@dataclass(eq=False, slots=True)
class PoseStamped:
    """A pose with covariance (``geometry_msgs/PoseWithCovarianceStamped``), e.g. a ``set_pose`` request.

    Attributes
    ----------
    t : float
        Stamp, s.
    frame_id : str
        Frame of the pose (``map``).
    position : ndarray, shape (3,)
        m.
    orientation_xyzw : ndarray, shape (4,)
        Quaternion (x, y, z, w).
    cov : ndarray, shape (6, 6)
        Covariance over (x, y, z, rotX, rotY, rotZ), m^2 / rad^2.
    """

    t: float
    frame_id: str
    position: NDArray
    orientation_xyzw: NDArray
    cov: NDArray


@dataclass(frozen=True)
class SampleArrays:
    """IMU samples as arrays (:func:`sample_arrays`).

    Attributes
    ----------
    t : ndarray, shape (N,)
        Stamps, s.
    f, w : ndarray, shape (N, 3)
        Specific force (m/s^2) and angular rate (rad/s), the samples' frame.
    finite : ndarray of bool, shape (N,)
        True where the stamp and the six values are finite.
    """

    t: NDArray
    f: NDArray
    w: NDArray
    finite: NDArray


def sample_arrays(samples: Sequence[ImuSample]) -> SampleArrays:
    """The stamps and values of ``samples`` as arrays (for the block paths of the components)."""
    t = np.array([s.t for s in samples], float)
    f = np.array([s.f_ib_b for s in samples], float).reshape(-1, 3)
    w = np.array([s.w_ib_b for s in samples], float).reshape(-1, 3)
    finite = np.isfinite(t) & np.isfinite(f).all(axis=1) & np.isfinite(w).all(axis=1)
    return SampleArrays(t, f, w, finite)
