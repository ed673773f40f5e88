"""CDR codecs of the IMU-rate messages: plain data straight to and from ROS 2 serialised bytes.

The field mapping (plain data of :mod:`insgps_ros.graph.types` <-> message objects) is
:mod:`insgps_ros.graph.msgs`; this module does the same for ``sensor_msgs/Imu``, ``sensor_msgs/NavSatFix`` and
``nav_msgs/Odometry`` without message objects: the offline runner and the live
nodes' IMU-rate paths (raw subscriptions and publishers) use it.
"""

from __future__ import annotations

import functools
import struct
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from insgps_ros.graph.types import (
    IDENTITY_XYZW,
    MSGTYPE_IMU,
    MSGTYPE_NAVSATFIX,
    MSGTYPE_ODOMETRY,
    NS_PER_S,
    RAD2DEG,
    STAMPS,
    DiagStatus,
    GnssFix,
    ImuSample,
    Odom,
    _floats,
    _orientation,
    t_to_ns,
)

__all__ = [
    "MSG_TO_CDR",
    "DecodeError",
    "diagnostics_to_cdr",
    "fix_from_cdr",
    "fix_to_cdr",
    "imu_from_cdr",
    "imu_to_cdr",
    "odom_from_cdr",
    "odom_to_cdr",
]


# --------------------------------------------------------------------------- CDR fast path
#
# The offline runner handles ~10^5 messages per minute of 100 Hz data. For the
# four types it reads and writes at IMU rate, these functions go straight
# between the plain data (or a rosbags message object) and CDR bytes (ROS 2
# serialisation: 4-byte encapsulation header, little endian, each primitive
# aligned to its size counted from the end of the header), skipping the
# generic rosbags (de)serialiser and the message objects. The bytes are
# identical to ``typestore.serialize_cdr(xxx_to_msg(types, ...), msgtype)``
# (checked by the tests). Decoders accept little-endian CDR and raise
# DecodeError (a ValueError) for anything else, whatever the bytes; the
# ``*_from_msg`` functions then fall back to attribute access.


class DecodeError(ValueError):
    """Bytes that are not a CDR message of the expected type; the message says why, in one line."""


_CDR_LE = b"\x00\x01\x00\x00"
_LITTLE_ENDIAN = sys.byteorder == "little"
_HEADER = struct.Struct("<iII")  # stamp.sec, stamp.nanosec, len(frame_id) + 1
_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")
_D3 = struct.Struct("<3d")
_D4 = struct.Struct("<4d")
_D7 = struct.Struct("<7d")
_IMU_BODY = struct.Struct("<37d")
_FIX_BODY = struct.Struct("<12d")
_ODOM_BODY = struct.Struct("<85d")
_PAD = (b"", b"\0", b"\0\0", b"\0\0\0", b"\0\0\0\0", b"\0\0\0\0\0", b"\0\0\0\0\0\0", b"\0\0\0\0\0\0\0")
_ZEROS9 = bytes(72)
_ZEROS36 = bytes(288)
_NO_ORIENTATION_COV = struct.pack("<9d", -1.0, *([0.0] * 8))


def _cdr_header(
    sec: int, nanosec: int, frame_id: str, child_frame_id: str | None = None
) -> tuple[list[bytes], int]:
    """Encapsulation + ``std_msgs/Header`` (+ ``child_frame_id``): byte pieces, payload position after."""
    strings, pos = _cdr_strings(frame_id, child_frame_id)
    return [_CDR_LE, _STAMP.pack(sec, nanosec), strings], pos


@functools.lru_cache(maxsize=256)
def _cdr_strings(frame_id: str, child_frame_id: str | None) -> tuple[bytes, int]:
    """The frame id string(s) after the stamp, and the payload position after them (a few frames recur)."""
    frame = frame_id.encode()
    parts, pos = [_U32.pack(len(frame) + 1), frame, b"\0"], 13 + len(frame)
    if child_frame_id is not None:
        child = child_frame_id.encode()
        pad = -pos % 4
        parts += (_PAD[pad], _U32.pack(len(child) + 1), child, b"\0")
        pos += pad + 5 + len(child)
    return b"".join(parts), pos


def _cdr_cov(a: Any, n: int) -> bytes:
    """A float64[n] field as little-endian bytes (a plain-data covariance: any shape with n elements)."""
    if a is None:
        return _ZEROS36 if n == 36 else _ZEROS9
    if _LITTLE_ENDIAN and type(a) is np.ndarray and a.dtype.char == "d" and a.size == n:
        return a.tobytes()  # row-major whatever the memory layout
    return np.asarray(a, dtype="<f8").reshape(n).tobytes()


def _cdr_array(a: Any, n: int) -> bytes:
    """A float64[n] field of a message object: exactly n elements (else rosbags' serialiser decides)."""
    if type(a) is np.ndarray and a.shape == (n,):
        return a.tobytes() if _LITTLE_ENDIAN and a.dtype.char == "d" else a.astype("<f8").tobytes()
    if len(a) != n:
        raise ValueError(f"float64[{n}] field with {len(a)} elements")
    return struct.pack(f"<{n}d", *a)


def _stamp(t: float) -> tuple[int, int]:
    return divmod(t_to_ns(t), NS_PER_S)


def imu_to_cdr(
    s: ImuSample,
    *,
    accel_cov: ArrayLike | None = None,
    gyro_cov: ArrayLike | None = None,
    orientation_cov: ArrayLike | None = None,
) -> bytes:
    """:func:`imu_to_msg` straight to CDR bytes (``sensor_msgs/Imu``); same arguments."""
    parts, pos = _cdr_header(*_stamp(s.t), str(s.frame_id))
    if s.orientation_xyzw is None:
        q, ocov = IDENTITY_XYZW, _NO_ORIENTATION_COV
    else:
        q, ocov = _floats(s.orientation_xyzw), _cdr_cov(orientation_cov, 9)
    parts += (
        _PAD[-pos % 8],
        _D4.pack(*q),
        ocov,
        _D3.pack(*_floats(s.w_ib_b)),
        _cdr_cov(gyro_cov, 9),
        _D3.pack(*_floats(s.f_ib_b)),
        _cdr_cov(accel_cov, 9),
    )
    return b"".join(parts)


def fix_to_cdr(fix: GnssFix) -> bytes:
    """:func:`fix_to_msg` straight to CDR bytes (``sensor_msgs/NavSatFix``)."""
    parts, pos = _cdr_header(*_stamp(fix.t), str(fix.frame_id))
    pad2 = (pos + 1) % 2
    pos += 1 + pad2 + 2
    parts += (
        struct.pack("<b", int(fix.status)),
        _PAD[pad2],
        struct.pack("<H", int(fix.service)),
        _PAD[-pos % 8],
        _D3.pack(float(fix.lat_rad) * RAD2DEG, float(fix.lon_rad) * RAD2DEG, float(fix.alt_m)),
        _cdr_cov(fix.cov_enu, 9),
        struct.pack("<B", int(fix.cov_type)),
    )
    return b"".join(parts)


def odom_to_cdr(o: Odom) -> bytes:
    """:func:`odom_to_msg` straight to CDR bytes (``nav_msgs/Odometry``)."""
    parts, pos = _cdr_header(*_stamp(o.t), str(o.frame_id), str(o.child_frame_id))
    parts += (
        _PAD[-pos % 8],
        _D7.pack(*_floats(o.position), *_floats(o.orientation_xyzw)),
        _cdr_cov(o.pose_cov, 36),
        _D3.pack(*_floats(o.linear)),
        _D3.pack(*_floats(o.angular)),
        _cdr_cov(o.twist_cov, 36),
    )
    return b"".join(parts)


def _imu_msg_cdr(m: Any) -> bytes:
    h = m.header
    parts, pos = _cdr_header(h.stamp.sec, h.stamp.nanosec, h.frame_id)
    q, w, f = m.orientation, m.angular_velocity, m.linear_acceleration
    parts += (
        _PAD[-pos % 8],
        _D4.pack(q.x, q.y, q.z, q.w),
        _cdr_array(m.orientation_covariance, 9),
        _D3.pack(w.x, w.y, w.z),
        _cdr_array(m.angular_velocity_covariance, 9),
        _D3.pack(f.x, f.y, f.z),
        _cdr_array(m.linear_acceleration_covariance, 9),
    )
    return b"".join(parts)


def _fix_msg_cdr(m: Any) -> bytes:
    h = m.header
    parts, pos = _cdr_header(h.stamp.sec, h.stamp.nanosec, h.frame_id)
    pad2 = (pos + 1) % 2
    pos += 1 + pad2 + 2
    parts += (
        struct.pack("<b", m.status.status),
        _PAD[pad2],
        struct.pack("<H", m.status.service),
        _PAD[-pos % 8],
        _D3.pack(m.latitude, m.longitude, m.altitude),
        _cdr_array(m.position_covariance, 9),
        struct.pack("<B", m.position_covariance_type),
    )
    return b"".join(parts)


def _odom_msg_cdr(m: Any) -> bytes:
    h = m.header
    parts, pos = _cdr_header(h.stamp.sec, h.stamp.nanosec, h.frame_id, m.child_frame_id)
    pose, twist = m.pose.pose, m.twist.twist
    p, q, lin, ang = pose.position, pose.orientation, twist.linear, twist.angular
    parts += (
        _PAD[-pos % 8],
        _D7.pack(p.x, p.y, p.z, q.x, q.y, q.z, q.w),
        _cdr_array(m.pose.covariance, 36),
        _D3.pack(lin.x, lin.y, lin.z),
        _D3.pack(ang.x, ang.y, ang.z),
        _cdr_array(m.twist.covariance, 36),
    )
    return b"".join(parts)


def diagnostics_to_cdr(t: float, statuses: list[DiagStatus]) -> bytes:
    """:func:`~insgps_ros.graph.msgs.diagnostics_to_msg` straight to CDR bytes (``DiagnosticArray``).

    Parameters
    ----------
    t : float
        Stamp, s.
    statuses : list of DiagStatus
        Statuses, in order.
    """
    out = bytearray().join(_cdr_header(*_stamp(t), "")[0])

    def string(text: str) -> None:  # (uint32-aligned length with the NUL, then the bytes)
        b = text.encode()
        out.extend(_PAD[-(len(out) - 4) % 4])
        out.extend(_U32.pack(len(b) + 1))
        out.extend(b)
        out.append(0)

    out.extend(_PAD[-(len(out) - 4) % 4])
    out.extend(_U32.pack(len(statuses)))
    for st in statuses:
        out.append(int(st.level))
        string(str(st.name))
        string(str(st.message))
        string(str(st.hardware_id))
        out.extend(_PAD[-(len(out) - 4) % 4])
        out.extend(_U32.pack(len(st.values)))
        for k, v in st.values.items():
            string(str(k))
            string(str(v))
    return bytes(out)


#: ROS type name -> CDR encoder of a message object (attribute access), for the bag writer.
MSG_TO_CDR: dict[str, Callable[[Any], bytes]] = {
    MSGTYPE_IMU: _imu_msg_cdr,
    MSGTYPE_NAVSATFIX: _fix_msg_cdr,
    MSGTYPE_ODOMETRY: _odom_msg_cdr,
}


#: Bytes a record may carry after its last field: DDS pads a payload to a multiple of 4 bytes.
_MAX_TRAILING = 7


def _cdr_begin(data: bytes | memoryview) -> tuple[int, str, int]:
    """Check the encapsulation and header; returns the stamp (ns), frame_id and the payload position after it.

    Raises
    ------
    DecodeError
        Not little-endian CDR, too short, a ``nanosec`` of 10^9 or more, a
        frame_id that overruns the message, lacks its NUL or is not UTF-8.
    """
    size = len(data)
    if size < 16:
        raise DecodeError(f"{size} bytes: too short for a CDR header")
    if data[0] != 0 or data[1] != 1:
        kind = "big-endian CDR" if data[0] == 0 and data[1] == 0 else f"encapsulation {bytes(data[:2]).hex()}"
        raise DecodeError(f"not little-endian CDR ({kind})")
    sec, nanosec, n = _HEADER.unpack_from(data, 4)
    if nanosec >= NS_PER_S:
        raise DecodeError(f"stamp nanosec {nanosec} is not below 10^9")
    return sec * NS_PER_S + nanosec, _cdr_string(data, 8, n, "frame_id"), 12 + n


def _cdr_string(data: bytes | memoryview, pos: int, n: int, name: str) -> str:
    """The string of ``n`` bytes (with its NUL) whose length field is at payload position ``pos``."""
    end = 4 + pos + 4 + n  # one past its NUL
    if n < 1 or end > len(data):
        raise DecodeError(f"{name} length {n} beyond the message ({len(data)} bytes)")
    if data[end - 1] != 0:
        raise DecodeError(f"{name} not NUL-terminated")
    try:
        return bytes(data[4 + pos + 4 : end - 1]).decode()
    except UnicodeDecodeError:
        raise DecodeError(f"{name} is not UTF-8") from None


def _body(body: struct.Struct, data: bytes | memoryview, offset: int, tail: int, name: str) -> tuple:
    """Unpack ``body`` at ``offset``; ``tail`` bytes of fields follow it, and the record ends (+ padding)."""
    end = offset + body.size + tail
    if end > len(data):
        raise DecodeError(f"{len(data)} bytes: truncated (a {name} with this frame_id has {end})")
    if len(data) - end > _MAX_TRAILING:
        raise DecodeError(f"{len(data)} bytes: {len(data) - end} after the end of a {name}")
    return body.unpack_from(data, offset)


def imu_from_cdr(data: bytes | memoryview) -> ImuSample:
    """CDR bytes of a ``sensor_msgs/Imu`` to :class:`ImuSample` (as :func:`imu_from_msg`).

    Raises
    ------
    DecodeError
        Not the CDR of a ``sensor_msgs/Imu`` (the reason in one line).
    """
    ns, frame_id, pos = _cdr_begin(data)
    v = _body(_IMU_BODY, data, 4 + pos + (-pos % 8), 0, "sensor_msgs/Imu")
    q = None
    if v[4] != -1.0:
        q = _orientation(np.array(v[0:4]), v[4:13])
    return ImuSample(
        t=STAMPS.remember(ns),
        f_ib_b=np.array(v[25:28]),
        w_ib_b=np.array(v[13:16]),
        orientation_xyzw=q,
        frame_id=frame_id,
    )


def fix_from_cdr(data: bytes | memoryview) -> GnssFix:
    """CDR bytes of a ``sensor_msgs/NavSatFix`` to :class:`GnssFix` (as :func:`fix_from_msg`).

    Raises
    ------
    DecodeError
        Not the CDR of a ``sensor_msgs/NavSatFix`` (the reason in one line).
    """
    ns, frame_id, pos = _cdr_begin(data)
    status_at = 4 + pos
    pos += 1 + (pos + 1) % 2
    service_at = 4 + pos
    pos += 2
    pos += -pos % 8
    v = _body(_FIX_BODY, data, 4 + pos, 1, "sensor_msgs/NavSatFix")
    (status,) = struct.unpack_from("<b", data, status_at)
    (service,) = struct.unpack_from("<H", data, service_at)
    (cov_type,) = struct.unpack_from("<B", data, 4 + pos + 96)
    return GnssFix(
        t=STAMPS.remember(ns),
        lat_rad=v[0] / RAD2DEG,
        lon_rad=v[1] / RAD2DEG,
        alt_m=v[2],
        cov_enu=np.array(v[3:12]).reshape(3, 3),
        cov_type=cov_type,
        status=status,
        service=service,
        frame_id=frame_id,
    )


def odom_from_cdr(data: bytes | memoryview) -> Odom:
    """CDR bytes of a ``nav_msgs/Odometry`` to :class:`Odom` (as :func:`odom_from_msg`).

    Raises
    ------
    DecodeError
        Not the CDR of a ``nav_msgs/Odometry`` (the reason in one line).
    """
    ns, frame_id, pos = _cdr_begin(data)
    pos += -pos % 4
    if 8 + pos > len(data):
        raise DecodeError(f"{len(data)} bytes: truncated before child_frame_id")
    (n,) = _U32.unpack_from(data, 4 + pos)
    child = _cdr_string(data, pos, n, "child_frame_id")
    pos += 4 + n
    pos += -pos % 8
    v = _body(_ODOM_BODY, data, 4 + pos, 0, "nav_msgs/Odometry")
    return Odom(
        t=STAMPS.remember(ns),
        frame_id=frame_id,
        child_frame_id=child,
        position=np.array(v[0:3]),
        orientation_xyzw=np.array(v[3:7]),
        linear=np.array(v[43:46]),
        angular=np.array(v[46:49]),
        pose_cov=np.array(v[7:43]).reshape(6, 6),
        twist_cov=np.array(v[49:85]).reshape(6, 6),
    )
