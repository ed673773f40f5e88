"""ROS 2 message conversions of the plain navigation data (:mod:`insgps_ros.graph.types`).

This is the only module of the package that knows ROS message field names:
each ``*_from_msg`` / ``*_to_msg`` function maps one message type to or from
its dataclass (numpy arrays, SI units, angles in rad, time ``t`` in float
seconds; units, frames and the "Time" rules are in :mod:`insgps_ros.graph.types`).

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
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from insgps_ros.graph.cdr import fix_from_cdr, imu_from_cdr, odom_from_cdr
from insgps_ros.graph.types import (
    IDENTITY_XYZW,
    MSGTYPE_DIAGNOSTIC_ARRAY,
    MSGTYPE_IMU,
    MSGTYPE_NAVSATFIX,
    MSGTYPE_ODOMETRY,
    MSGTYPE_POSE_COV_STAMPED,
    MSGTYPE_TF,
    MSGTYPE_TWIST_COV_STAMPED,
    NS_PER_S,
    RAD2DEG,
    STAMPS,
    DiagStatus,
    GnssFix,
    GnssVelocity,
    ImuSample,
    Odom,
    PoseStamped,
    Transform,
    _floats,
    _orientation,
    t_to_ns,
)

__all__ = [
    "FROM_MSG",
    "MsgTypes",
    "diagnostics_from_msg",
    "diagnostics_to_msg",
    "fix_from_msg",
    "fix_to_msg",
    "imu_from_msg",
    "imu_to_msg",
    "ns_to_stamp",
    "odom_from_msg",
    "odom_to_msg",
    "pose_from_msg",
    "pose_to_msg",
    "stamp_to_ns",
    "stamp_to_t",
    "t_to_stamp",
    "tf_from_msg",
    "tf_to_msg",
    "velocity_from_msg",
    "velocity_to_msg",
]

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
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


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
    sec, nanosec = divmod(int(ns), NS_PER_S)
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
        q = IDENTITY_XYZW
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
    cdr = _cdr_of(msg)
    if cdr is not None:
        try:
            return fix_from_cdr(cdr)
        except (ValueError, struct.error):
            pass
    return GnssFix(
        t=stamp_to_t(msg.header.stamp),
        lat_rad=float(msg.latitude) / RAD2DEG,
        lon_rad=float(msg.longitude) / RAD2DEG,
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
        latitude=float(fix.lat_rad) * RAD2DEG,
        longitude=float(fix.lon_rad) * RAD2DEG,
        altitude=float(fix.alt_m),
        position_covariance=_flat(fix.cov_enu, 9),
        position_covariance_type=int(fix.cov_type),
    )


# --------------------------------------------------------------------------- odometry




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
