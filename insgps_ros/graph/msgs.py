"""Plain navigation data and their ROS 2 message conversions.

This is the only module of the package that knows ROS message field names.
Everything else works with the plain dataclasses defined here: numpy arrays,
SI units, angles in rad, time ``t`` in float seconds.

The conversions work with two families of message classes:

* rclpy message classes (``sensor_msgs.msg.Imu`` ...), for the live nodes,
  see :meth:`MsgTypes.from_rclpy`;
* rosbags typestore classes (``typestore.types['sensor_msgs/msg/Imu']``), for
  the offline bag runner, see :meth:`MsgTypes.from_typestore`.

Messages are read by attribute access, which both families support. Messages
are built by calling the classes of a :class:`MsgTypes` ("message factory")
with keyword arguments for *every* field: rclpy classes accept that (their
constructors have defaults for every field) and rosbags classes require it.
Each message type is built in exactly one function of this module.

The IMU, NavSatFix and Odometry conversions also exist straight to and from
CDR bytes, in :mod:`insgps_ros.graph.cdr` (the codecs; this module is the field
mapping); the ``*_from_msg`` functions use them for messages read from a bag
(:class:`insgps_ros.bag.BagMessage`), which carry their bytes.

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
import struct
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
    "FROM_MSG",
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
    "ImuSample",
    "MsgTypes",
    "Odom",
    "PoseStamped",
    "StampBook",
    "Transform",
    "diagnostics_from_msg",
    "diagnostics_to_msg",
    "fix_from_msg",
    "fix_to_msg",
    "imu_from_msg",
    "imu_to_msg",
    "ns_to_stamp",
    "ns_to_t",
    "odom_from_msg",
    "odom_to_msg",
    "pose_from_msg",
    "pose_to_msg",
    "stamp_to_ns",
    "stamp_to_t",
    "t_to_ns",
    "t_to_stamp",
    "tf_from_msg",
    "tf_to_msg",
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

_NS_PER_S = 1_000_000_000
_RAD2DEG = 180.0 / math.pi
_IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)


# --------------------------------------------------------------------------- message factory


@dataclass(frozen=True)
class MsgTypes:
    """The message classes the conversions build messages with.

    Build it with :meth:`from_typestore` (rosbags) or :meth:`from_rclpy`.

    Attributes
    ----------
    Time, Header, Point, Quaternion, Vector3, Pose, PoseWithCovariance, Twist,
    TwistWithCovariance, Imu, NavSatStatus, NavSatFix, Odometry, KeyValue,
    DiagnosticStatus, DiagnosticArray : type
        Message classes.
    byte_as_bytes : bool
        True when ROS ``byte`` fields (``DiagnosticStatus.level``) take a
        length-1 ``bytes`` object (rclpy), False when they take an int (rosbags).
    """

    Time: Any
    Header: Any
    Point: Any
    Quaternion: Any
    Vector3: Any
    Pose: Any
    PoseWithCovariance: Any
    Twist: Any
    TwistWithCovariance: Any
    Imu: Any
    NavSatStatus: Any
    NavSatFix: Any
    Odometry: Any
    KeyValue: Any
    DiagnosticStatus: Any
    DiagnosticArray: Any
    byte_as_bytes: bool = False
    Transform: Any = None
    TransformStamped: Any = None
    PoseWithCovarianceStamped: Any = None
    TwistWithCovarianceStamped: Any = None
    #: ``tf2_msgs/msg/TFMessage``; None where the message package is not installed (it is not
    #: in common_interfaces, nor on PyPI): rosbags' typestore always has it.
    TFMessage: Any = None

    #: Field name -> ROS type name, the single list both constructors use.
    NAMES: ClassVar[dict[str, str]] = {
        "Time": "builtin_interfaces/msg/Time",
        "Header": "std_msgs/msg/Header",
        "Point": "geometry_msgs/msg/Point",
        "Quaternion": "geometry_msgs/msg/Quaternion",
        "Vector3": "geometry_msgs/msg/Vector3",
        "Pose": "geometry_msgs/msg/Pose",
        "PoseWithCovariance": "geometry_msgs/msg/PoseWithCovariance",
        "Twist": "geometry_msgs/msg/Twist",
        "TwistWithCovariance": "geometry_msgs/msg/TwistWithCovariance",
        "Imu": MSGTYPE_IMU,
        "NavSatStatus": "sensor_msgs/msg/NavSatStatus",
        "NavSatFix": MSGTYPE_NAVSATFIX,
        "Odometry": MSGTYPE_ODOMETRY,
        "KeyValue": "diagnostic_msgs/msg/KeyValue",
        "DiagnosticStatus": "diagnostic_msgs/msg/DiagnosticStatus",
        "DiagnosticArray": MSGTYPE_DIAGNOSTIC_ARRAY,
        "Transform": "geometry_msgs/msg/Transform",
        "TransformStamped": "geometry_msgs/msg/TransformStamped",
        "PoseWithCovarianceStamped": MSGTYPE_POSE_COV_STAMPED,
        "TwistWithCovarianceStamped": MSGTYPE_TWIST_COV_STAMPED,
    }
    #: Classes that may be missing (``from_rclpy`` leaves them None).
    OPTIONAL: ClassVar[dict[str, str]] = {"TFMessage": MSGTYPE_TF}

    @classmethod
    def from_typestore(cls, ts: Any) -> MsgTypes:
        """Message classes of a rosbags typestore.

        Parameters
        ----------
        ts : rosbags.typesys.store.Typestore
            E.g. ``get_typestore(Stores.ROS2_JAZZY)``.

        Returns
        -------
        MsgTypes
        """
        optional = {k: ts.types.get(v) for k, v in cls.OPTIONAL.items()}
        return cls(**{k: ts.types[v] for k, v in cls.NAMES.items()}, **optional, byte_as_bytes=False)

    @classmethod
    def from_rclpy(cls) -> MsgTypes:
        """Message classes of the installed ROS 2 Python message packages.

        Imports ``builtin_interfaces``, ``std_msgs``, ``geometry_msgs``,
        ``sensor_msgs``, ``nav_msgs`` and ``diagnostic_msgs`` lazily; needs a
        sourced ROS 2 environment.

        Returns
        -------
        MsgTypes
        """
        from importlib import import_module

        classes = {}
        for key, name in cls.NAMES.items():
            pkg, sub, typ = name.split("/")
            classes[key] = getattr(import_module(f"{pkg}.{sub}"), typ)
        for key, name in cls.OPTIONAL.items():
            pkg, sub, typ = name.split("/")
            try:
                classes[key] = getattr(import_module(f"{pkg}.{sub}"), typ)
            except ImportError:
                classes[key] = None
        return cls(**classes, byte_as_bytes=True)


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
        sec, rem = np.divmod(np.asarray(ns, np.int64), _NS_PER_S)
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
    return sec * _NS_PER_S + round((t - sec) * 1e9)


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
    sec, rem = divmod(int(ns), _NS_PER_S)
    return sec + rem / 1e9


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` to integer nanoseconds.

    Parameters
    ----------
    stamp : builtin_interfaces.msg.Time
        Any object with ``sec`` and ``nanosec`` attributes.

    Returns
    -------
    int
        Time, ns.
    """
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(types: MsgTypes, ns: int) -> Any:
    """Integer nanoseconds to a ``builtin_interfaces/Time`` message.

    Parameters
    ----------
    types : MsgTypes
        Message factory.
    ns : int
        Time, ns (``nanosec`` is always in [0, 1e9), also before the epoch).

    Returns
    -------
    builtin_interfaces.msg.Time
    """
    sec, nanosec = divmod(int(ns), _NS_PER_S)
    return types.Time(sec=sec, nanosec=nanosec)


def stamp_to_t(stamp: Any) -> float:
    """``builtin_interfaces/Time`` to float seconds (the stamp is remembered: :data:`STAMPS`)."""
    return STAMPS.remember(stamp_to_ns(stamp))


def t_to_stamp(types: MsgTypes, t: float) -> Any:
    """Float seconds to a ``builtin_interfaces/Time`` message (rounded to 1 ns)."""
    return ns_to_stamp(types, t_to_ns(t))


def _header(types: MsgTypes, t: float, frame_id: str) -> Any:
    return types.Header(stamp=t_to_stamp(types, t), frame_id=str(frame_id))


# --------------------------------------------------------------------------- small helpers


def _floats(a: ArrayLike) -> list[float]:
    """A vector as Python floats (cheap for a float64 array)."""
    if type(a) is np.ndarray and a.ndim == 1 and a.dtype.char == "d":
        return a.tolist()
    return [float(x) for x in a]  # type: ignore[union-attr]


def _vec3(types: MsgTypes, a: ArrayLike) -> Any:
    x, y, z = _floats(a)
    return types.Vector3(x=x, y=y, z=z)


def _quat(types: MsgTypes, q: ArrayLike) -> Any:
    x, y, z, w = _floats(q)
    return types.Quaternion(x=x, y=y, z=z, w=w)


def _xyz(v: Any) -> NDArray:
    return np.array((v.x, v.y, v.z), dtype=np.float64)


def _xyzw(q: Any) -> NDArray:
    return np.array((q.x, q.y, q.z, q.w), dtype=np.float64)


def _flat(a: ArrayLike | None, n: int) -> NDArray:
    """Covariance as a fresh float64 array of ``n`` elements (row-major); zeros if None."""
    if a is None:
        return np.zeros(n)
    out = np.array(a, dtype=np.float64).reshape(n)
    return out


def _square(a: ArrayLike, n: int) -> NDArray:
    return np.array(a, dtype=np.float64).reshape(n, n)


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


def _cdr_of(msg: Any) -> bytes | memoryview | None:
    """The CDR bytes behind a message read from a bag, if it carries them (``__cdr__``)."""
    try:
        return msg.__cdr__
    except AttributeError:
        return None


def imu_from_msg(msg: Any) -> ImuSample:
    """``sensor_msgs/Imu`` to :class:`ImuSample`.

    The orientation is taken as absent (None) when ``orientation_covariance[0]``
    is -1 (REP-145), the quaternion is all zeros, or it is the identity with an
    all-zero covariance (a driver that fills nothing).

    Parameters
    ----------
    msg : sensor_msgs.msg.Imu
        rclpy or rosbags message.

    Returns
    -------
    ImuSample
    """
    from insgps_ros.graph.cdr import imu_from_cdr  # (the codecs import this module)

    cdr = _cdr_of(msg)
    if cdr is not None:
        try:
            return imu_from_cdr(cdr)
        except (ValueError, struct.error):
            pass
    q = None
    if msg.orientation_covariance[0] != -1.0:
        q = _orientation(_xyzw(msg.orientation), msg.orientation_covariance)
    return ImuSample(
        t=stamp_to_t(msg.header.stamp),
        f_ib_b=_xyz(msg.linear_acceleration),
        w_ib_b=_xyz(msg.angular_velocity),
        orientation_xyzw=q,
        frame_id=str(msg.header.frame_id),
    )


def imu_to_msg(
    types: MsgTypes,
    s: ImuSample,
    *,
    accel_cov: ArrayLike | None = None,
    gyro_cov: ArrayLike | None = None,
    orientation_cov: ArrayLike | None = None,
) -> Any:
    """:class:`ImuSample` to ``sensor_msgs/Imu``.

    Parameters
    ----------
    types : MsgTypes
        Message factory.
    s : ImuSample
        Sample.
    accel_cov : array_like, shape (3, 3) or (9,), optional
        Covariance of the specific force, (m/s^2)^2, IMU frame, row-major.
        Default all zeros ("unknown" per the message definition).
    gyro_cov : array_like, shape (3, 3) or (9,), optional
        Covariance of the angular rate, (rad/s)^2. Default all zeros.
    orientation_cov : array_like, shape (3, 3) or (9,), optional
        Orientation covariance, rad^2, used only when ``s.orientation_xyzw`` is
        set. Without orientation, ``orientation_covariance[0]`` is -1 and the
        quaternion is the identity (REP-145).

    Returns
    -------
    sensor_msgs.msg.Imu
    """
    if s.orientation_xyzw is None:
        q = _IDENTITY_XYZW
        ocov = np.zeros(9)
        ocov[0] = -1.0
    else:
        q = s.orientation_xyzw
        ocov = _flat(orientation_cov, 9)
    return types.Imu(
        header=_header(types, s.t, s.frame_id),
        orientation=_quat(types, q),
        orientation_covariance=ocov,
        angular_velocity=_vec3(types, s.w_ib_b),
        angular_velocity_covariance=_flat(gyro_cov, 9),
        linear_acceleration=_vec3(types, s.f_ib_b),
        linear_acceleration_covariance=_flat(accel_cov, 9),
    )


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


def fix_from_msg(msg: Any) -> GnssFix:
    """``sensor_msgs/NavSatFix`` to :class:`GnssFix` (deg -> rad).

    Parameters
    ----------
    msg : sensor_msgs.msg.NavSatFix
        rclpy or rosbags message.

    Returns
    -------
    GnssFix
    """
    from insgps_ros.graph.cdr import fix_from_cdr  # (the codecs import this module)

    cdr = _cdr_of(msg)
    if cdr is not None:
        try:
            return fix_from_cdr(cdr)
        except (ValueError, struct.error):
            pass
    return GnssFix(
        t=stamp_to_t(msg.header.stamp),
        lat_rad=float(msg.latitude) / _RAD2DEG,
        lon_rad=float(msg.longitude) / _RAD2DEG,
        alt_m=float(msg.altitude),
        cov_enu=_square(msg.position_covariance, 3),
        cov_type=int(msg.position_covariance_type),
        status=int(msg.status.status),
        service=int(msg.status.service),
        frame_id=str(msg.header.frame_id),
    )


def fix_to_msg(types: MsgTypes, fix: GnssFix) -> Any:
    """:class:`GnssFix` to ``sensor_msgs/NavSatFix`` (rad -> deg).

    The deg <-> rad conversion is a float multiplication: a round trip can
    change latitude/longitude by one unit in the last place (~1e-16 rad).

    Parameters
    ----------
    types : MsgTypes
        Message factory.
    fix : GnssFix
        Fix.

    Returns
    -------
    sensor_msgs.msg.NavSatFix
    """
    return types.NavSatFix(
        header=_header(types, fix.t, fix.frame_id),
        status=types.NavSatStatus(status=int(fix.status), service=int(fix.service)),
        latitude=float(fix.lat_rad) * _RAD2DEG,
        longitude=float(fix.lon_rad) * _RAD2DEG,
        altitude=float(fix.alt_m),
        position_covariance=_flat(fix.cov_enu, 9),
        position_covariance_type=int(fix.cov_type),
    )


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


def odom_from_msg(msg: Any) -> Odom:
    """``nav_msgs/Odometry`` to :class:`Odom`.

    Parameters
    ----------
    msg : nav_msgs.msg.Odometry
        rclpy or rosbags message.

    Returns
    -------
    Odom
    """
    from insgps_ros.graph.cdr import odom_from_cdr  # (the codecs import this module)

    cdr = _cdr_of(msg)
    if cdr is not None:
        try:
            return odom_from_cdr(cdr)
        except (ValueError, struct.error):
            pass
    pose = msg.pose
    twist = msg.twist
    return Odom(
        t=stamp_to_t(msg.header.stamp),
        frame_id=str(msg.header.frame_id),
        child_frame_id=str(msg.child_frame_id),
        position=_xyz(pose.pose.position),
        orientation_xyzw=_xyzw(pose.pose.orientation),
        linear=_xyz(twist.twist.linear),
        angular=_xyz(twist.twist.angular),
        pose_cov=_square(pose.covariance, 6),
        twist_cov=_square(twist.covariance, 6),
    )


def odom_to_msg(types: MsgTypes, o: Odom) -> Any:
    """:class:`Odom` to ``nav_msgs/Odometry``.

    Parameters
    ----------
    types : MsgTypes
        Message factory.
    o : Odom
        Odometry.

    Returns
    -------
    nav_msgs.msg.Odometry
    """
    x, y, z = _floats(o.position)
    return types.Odometry(
        header=_header(types, o.t, o.frame_id),
        child_frame_id=str(o.child_frame_id),
        pose=types.PoseWithCovariance(
            pose=types.Pose(
                position=types.Point(x=x, y=y, z=z),
                orientation=_quat(types, o.orientation_xyzw),
            ),
            covariance=_flat(o.pose_cov, 36),
        ),
        twist=types.TwistWithCovariance(
            twist=types.Twist(linear=_vec3(types, o.linear), angular=_vec3(types, o.angular)),
            covariance=_flat(o.twist_cov, 36),
        ),
    )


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


def diagnostics_to_msg(types: MsgTypes, t: float, statuses: list[DiagStatus]) -> Any:
    """Statuses to one ``diagnostic_msgs/DiagnosticArray`` stamped ``t``.

    Parameters
    ----------
    types : MsgTypes
        Message factory.
    t : float
        Stamp, s.
    statuses : list of DiagStatus
        Statuses, in order.

    Returns
    -------
    diagnostic_msgs.msg.DiagnosticArray
    """
    out = []
    for s in statuses:
        level = int(s.level)
        out.append(
            types.DiagnosticStatus(
                level=bytes((level,)) if types.byte_as_bytes else level,
                name=str(s.name),
                message=str(s.message),
                hardware_id=str(s.hardware_id),
                values=[types.KeyValue(key=str(k), value=str(v)) for k, v in s.values.items()],
            )
        )
    return types.DiagnosticArray(header=_header(types, t, ""), status=out)


def diagnostics_from_msg(msg: Any) -> tuple[float, list[DiagStatus]]:
    """``diagnostic_msgs/DiagnosticArray`` to its stamp and plain statuses.

    Parameters
    ----------
    msg : diagnostic_msgs.msg.DiagnosticArray
        rclpy or rosbags message.

    Returns
    -------
    t : float
        Stamp, s.
    statuses : list of DiagStatus
    """
    statuses = []
    for s in msg.status:
        level = s.level
        level = level[0] if isinstance(level, (bytes, bytearray)) else int(level)
        statuses.append(
            DiagStatus(
                name=str(s.name),
                level=level,
                message=str(s.message),
                hardware_id=str(s.hardware_id),
                values={str(kv.key): str(kv.value) for kv in s.values},
            )
        )
    return stamp_to_t(msg.header.stamp), statuses


#: ROS type name -> converter to plain data, for dispatch in hosts.
FROM_MSG = {
    MSGTYPE_IMU: imu_from_msg,
    MSGTYPE_NAVSATFIX: fix_from_msg,
    MSGTYPE_ODOMETRY: odom_from_msg,
    MSGTYPE_DIAGNOSTIC_ARRAY: diagnostics_from_msg,
}


# --------------------------------------------------------------------------- GNSS velocity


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


def velocity_from_msg(msg: Any) -> GnssVelocity:
    """``TwistStamped`` or ``TwistWithCovarianceStamped`` to :class:`GnssVelocity`."""
    twist = msg.twist
    cov = None
    if hasattr(twist, "covariance"):  # TwistWithCovariance
        c = np.asarray(twist.covariance, dtype=float).reshape(6, 6)[:3, :3]
        cov = c if np.any(c) else None
        twist = twist.twist
    return GnssVelocity(stamp_to_t(msg.header.stamp), _xyz(twist.linear), cov, str(msg.header.frame_id))


def velocity_to_msg(types: MsgTypes, vel: GnssVelocity) -> Any:
    """:class:`GnssVelocity` to ``geometry_msgs/TwistWithCovarianceStamped``.

    ``twist.linear`` is the ENU velocity (m/s), the linear 3x3 block of the
    covariance its covariance ((m/s)^2; zeros when ``cov_enu`` is None); the
    angular part is zero (a receiver does not measure it).
    """
    cov = np.zeros((6, 6))
    if vel.cov_enu is not None:
        cov[:3, :3] = vel.cov_enu
    return types.TwistWithCovarianceStamped(
        header=_header(types, vel.t, vel.frame_id),
        twist=types.TwistWithCovariance(
            twist=types.Twist(linear=_vec3(types, vel.v_enu), angular=_vec3(types, np.zeros(3))),
            covariance=_flat(cov, 36),
        ),
    )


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


def tf_to_msg(types: MsgTypes, transforms: list[Transform]) -> Any:
    """Transforms to one ``tf2_msgs/TFMessage`` (what ``/tf`` carries).

    Raises
    ------
    RuntimeError
        ``types`` has no TFMessage class (tf2_msgs is not installed).
    """
    if types.TFMessage is None:
        raise RuntimeError("tf2_msgs is not installed: no tf2_msgs/msg/TFMessage")
    return types.TFMessage(
        transforms=[
            types.TransformStamped(
                header=_header(types, tr.t, tr.frame_id),
                child_frame_id=str(tr.child_frame_id),
                transform=types.Transform(
                    translation=_vec3(types, tr.translation), rotation=_quat(types, tr.rotation_xyzw)
                ),
            )
            for tr in transforms
        ]
    )


def tf_from_msg(msg: Any) -> list[Transform]:
    """``tf2_msgs/TFMessage`` to its transforms."""
    return [
        Transform(
            stamp_to_t(ts.header.stamp),
            str(ts.header.frame_id),
            str(ts.child_frame_id),
            _xyz(ts.transform.translation),
            _xyzw(ts.transform.rotation),
        )
        for ts in msg.transforms
    ]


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


def pose_from_msg(msg: Any) -> PoseStamped:
    """``geometry_msgs/PoseWithCovarianceStamped`` to :class:`PoseStamped`."""
    pose = msg.pose
    return PoseStamped(
        stamp_to_t(msg.header.stamp),
        str(msg.header.frame_id),
        _xyz(pose.pose.position),
        _xyzw(pose.pose.orientation),
        _square(pose.covariance, 6),
    )


def pose_to_msg(types: MsgTypes, p: PoseStamped) -> Any:
    """:class:`PoseStamped` to ``geometry_msgs/PoseWithCovarianceStamped``."""
    x, y, z = _floats(p.position)
    return types.PoseWithCovarianceStamped(
        header=_header(types, p.t, p.frame_id),
        pose=types.PoseWithCovariance(
            pose=types.Pose(
                position=types.Point(x=x, y=y, z=z), orientation=_quat(types, p.orientation_xyzw)
            ),
            covariance=_flat(p.cov, 36),
        ),
    )
