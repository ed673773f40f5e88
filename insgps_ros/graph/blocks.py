"""Many messages at once: IMU records decoded and IMU-rate outputs encoded with numpy.

The offline host (:mod:`insgps_ros.replay`) reads the IMU samples between two
GNSS epochs as one block and writes the IMU-rate outputs of a block in one go.
The per-message codecs of :mod:`insgps_ros.graph.msgs` stay the reference:
the functions here give the same bytes (``test/test_blocks.py``), they only
do the work of a whole block per numpy call.

* :func:`imu_block_from_cdr`: ``sensor_msgs/Imu`` CDR records of one layout
  (one ``frame_id``, no orientation) to arrays of stamps, specific force and
  rate; :func:`imu_samples_from_cdr`: any records to samples, by it where it can;
* :class:`OdomTemplate`, :class:`FixTemplate`: ``nav_msgs/Odometry`` and
  ``sensor_msgs/NavSatFix`` records of fixed frame ids, filled from arrays into
  a template (rows of one ``uint8`` array, one message per row);
* :func:`fused_arrays` and :func:`nav_arrays`: what
  :meth:`~insgps_ros.graph.frames.MapFrame.odom`,
  :func:`~insgps_ros.graph.frames.nav_to_fix` and
  :func:`~insgps_ros.graph.frames.nav_to_odom` compute, for many states.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.cdr import DecodeError, fix_to_cdr, imu_from_cdr, odom_to_cdr
from insgps_ros.graph.types import (
    COVARIANCE_TYPE_KNOWN,
    NS_PER_S,
    RAD2DEG,
    STAMPS,
    STATUS_FIX,
    GnssFix,
    ImuSample,
    Odom,
)
from insgps_ros.nav.earth import OMEGA_IE, C_e_n, ecef_to_geodetic
from insgps_ros.nav.rotation import dcm_to_quat
from insgps_ros.nav.strapdown import NavState

if TYPE_CHECKING:
    from insgps_ros.graph.frames import MapFrame
    from insgps_ros.graph.outputs import FusedRun, FusedState

#: From this many IMU records on, :func:`imu_samples_from_cdr` decodes them as one numpy block.
BLOCK_DECODE = 8


# --------------------------------------------------------------------------------------- decoding


def imu_block_from_cdr(
    records: Sequence[bytes | memoryview] | NDArray,
) -> tuple[NDArray, NDArray, NDArray, str] | None:
    """Decode ``sensor_msgs/Imu`` CDR records of one layout in one numpy call.

    Parameters
    ----------
    records : sequence of bytes, or ndarray of uint8, shape (N, L)
        CDR records (with the encapsulation header), as read from a bag; or
        records of one length as the rows of an array
        (:meth:`insgps_ros.bag.RecordBlock.rows`).

    Returns
    -------
    (ns, f_ib_b, w_ib_b, frame_id) or None
        Stamps (int64 ns), specific force (N, 3) m/s^2 and angular rate (N, 3)
        rad/s in the IMU frame, and the common ``frame_id``; None if the records
        are not all little-endian CDR of one length and frame id with valid
        stamps, or one of them carries an orientation (the per-message decoder
        handles those, and says what is wrong with a record it cannot decode).
    """
    if len(records) == 0:
        return None
    if isinstance(records, np.ndarray):
        raw = records
        size = raw.shape[1] if raw.ndim == 2 else 0
        if raw.ndim != 2 or raw.dtype != np.uint8 or size < 16:
            return None
        first = raw[0, :16].tobytes()
    else:
        first = bytes(records[0][:16])
        size = len(records[0])
        if len(first) < 16 or any(len(r) != size for r in records):
            return None
        raw = np.frombuffer(b"".join(records), np.uint8).reshape(len(records), size)
    if first[0] != 0 or first[1] != 1:
        return None
    n_str = int.from_bytes(first[12:16], "little")
    pos = 12 + n_str
    body = 4 + pos + (-pos % 8)
    if n_str < 1 or body + 37 * 8 != size:
        return None
    head = raw[:, 12 : 16 + n_str]
    if np.any(head != head[0]) or head[0, -1] != 0:
        return None  # frame ids differ, or no NUL
    try:
        frame_id = bytes(raw[0, 16 : 15 + n_str]).decode()
    except UnicodeDecodeError:
        return None
    vals = raw[:, body:].copy().view("<f8")  # (N, 37)
    if np.any(vals[:, 4] != -1.0):
        return None  # an orientation is given: per message
    sec = raw[:, 4:8].copy().view("<i4")[:, 0].astype(np.int64)
    nsec = raw[:, 8:12].copy().view("<u4")[:, 0].astype(np.int64)
    if np.any(nsec >= NS_PER_S):
        return None
    ns = sec * NS_PER_S + nsec
    return ns, np.ascontiguousarray(vals[:, 25:28]), np.ascontiguousarray(vals[:, 13:16]), frame_id


def imu_samples_from_cdr(
    records: Sequence[bytes | memoryview], on_error: Callable[[DecodeError], None] | None = None
) -> list[ImuSample]:
    """``sensor_msgs/Imu`` CDR records to samples: one numpy decode (:func:`imu_block_from_cdr`) where it can.

    The same samples as :func:`~insgps_ros.graph.cdr.imu_from_cdr` of each
    record (the stamps remembered in :data:`~insgps_ros.graph.types.STAMPS`).
    Fewer than :data:`BLOCK_DECODE` records are decoded one by one: cheaper, warm
    or cold (``bench/wakeup.py``: 2 records 13 / 287 us one by one, 51 / 491 us as a block).

    Parameters
    ----------
    records : sequence of bytes
        CDR records.
    on_error : callable, optional
        Called with the :class:`~insgps_ros.graph.cdr.DecodeError` of each record
        that is not a ``sensor_msgs/Imu``; that record is left out and the others
        decoded. Without it the first such error is raised.
    """
    decoded = imu_block_from_cdr(records) if len(records) >= BLOCK_DECODE else None
    if decoded is None:
        if on_error is None:
            return [imu_from_cdr(r) for r in records]
        out = []
        for r in records:
            try:
                out.append(imu_from_cdr(r))
            except DecodeError as exc:
                on_error(exc)
        return out
    ns, f, w, frame_id = decoded
    t = STAMPS.remember_many(ns)
    return [ImuSample(tk, fk, wk, None, frame_id) for tk, fk, wk in zip(t, f, w, strict=True)]


# --------------------------------------------------------------------------------------- encoding


class _Template:
    """A CDR message of fixed layout: its bytes, where the stamp and the float64 body go."""

    def __init__(self, template: bytes, n_doubles: int) -> None:
        self.bytes = np.frombuffer(template, np.uint8)
        self.size = len(template)
        self.body = self.size - 8 * n_doubles - self._tail()
        self.n_doubles = n_doubles

    def _tail(self) -> int:
        return 0

    def _rows(self, ns: NDArray) -> NDArray:
        n = len(ns)
        rows = np.empty((n, self.size), np.uint8)
        rows[:] = self.bytes
        ns = np.asarray(ns, np.int64)
        sec, nsec = np.divmod(ns, NS_PER_S)
        rows[:, 4:8] = sec.astype("<i4").view(np.uint8).reshape(n, 4)
        rows[:, 8:12] = nsec.astype("<u4").view(np.uint8).reshape(n, 4)
        return rows

    def _put(self, rows: NDArray, values: NDArray) -> None:
        n = len(rows)
        rows[:, self.body : self.body + 8 * self.n_doubles] = (
            np.ascontiguousarray(values, "<f8").view(np.uint8).reshape(n, 8 * self.n_doubles)
        )


class OdomTemplate(_Template):
    """``nav_msgs/Odometry`` records with fixed frame ids, from arrays (see :func:`fused_arrays`).

    Parameters
    ----------
    frame_id, child_frame_id : str
        Header frame and child frame.
    """

    def __init__(self, frame_id: str, child_frame_id: str) -> None:
        z3, z6 = np.zeros(3), np.zeros((6, 6))
        o = Odom(0.0, frame_id, child_frame_id, z3, np.array((0.0, 0.0, 0.0, 1.0)), z3, z3, z6, z6)
        super().__init__(odom_to_cdr(o), 85)

    def encode(self, ns: NDArray, values: NDArray) -> NDArray:
        """Records (N, size) uint8 from stamps (ns) and the 85 doubles of each message.

        ``values`` rows: position (3, m), orientation xyzw (4), pose covariance (36),
        linear (3, m/s), angular (3, rad/s), twist covariance (36).
        """
        rows = self._rows(ns)
        self._put(rows, values)
        return rows


class FixTemplate(_Template):
    """``sensor_msgs/NavSatFix`` records with a fixed frame id, status and service, from arrays.

    Parameters
    ----------
    frame_id : str
        Header frame.
    status, service, cov_type : int
        ``status.status``, ``status.service`` and ``position_covariance_type``.
    """

    def __init__(
        self, frame_id: str, status: int = STATUS_FIX, service: int = 1, cov_type: int = COVARIANCE_TYPE_KNOWN
    ) -> None:
        f = GnssFix(0.0, 0.0, 0.0, 0.0, np.zeros((3, 3)), cov_type, status, service, frame_id)
        super().__init__(fix_to_cdr(f), 12)

    def _tail(self) -> int:
        return 1  # position_covariance_type after the doubles

    def encode(self, ns: NDArray, values: NDArray) -> NDArray:
        """Records (N, size) uint8 from stamps (ns) and ``[lat_deg, lon_deg, alt_m, cov(9)]`` rows."""
        rows = self._rows(ns)
        self._put(rows, values)
        return rows


# ------------------------------------------------------------------------------ states -> arrays


def _stack(navs: Sequence[NavState]) -> tuple[NDArray, NDArray, NDArray]:
    r = np.array([n.r_e for n in navs], float).reshape(-1, 3)
    v = np.array([n.v_e for n in navs], float).reshape(-1, 3)
    C = np.array([n.C_b_e for n in navs], float).reshape(-1, 3, 3)
    return r, v, C


def nav_arrays(navs: Sequence[NavState], w_ib_b: NDArray) -> NDArray:
    """The 85 doubles of ``/ins/odom`` (:func:`~insgps_ros.graph.frames.nav_to_odom`) per state.

    Parameters
    ----------
    navs : sequence of NavState
        States (ECEF).
    w_ib_b : ndarray, shape (N, 3)
        Bias-corrected angular rates, rad/s.
    """
    r, v, C = _stack(navs)
    return _odom_values(r, dcm_to_quat(C), v, C, np.asarray(w_ib_b, float), None, None)


def nav_arrays_from(r: NDArray, v: NDArray, C: NDArray, w_ib_b: NDArray) -> NDArray:
    """:func:`nav_arrays` of states given as arrays (N, 3), (N, 3), (N, 3, 3)."""
    return _odom_values(r, dcm_to_quat(C), v, C, np.asarray(w_ib_b, float), None, None)


def _odom_values(
    position: NDArray,
    quat: NDArray,
    v_e: NDArray,
    C_b_e: NDArray,
    w_ib_b: NDArray,
    pose_cov: NDArray | None,
    twist_cov: NDArray | None,
) -> NDArray:
    n = len(position)
    out = np.zeros((n, 85))
    out[:, 0:3] = position
    out[:, 3:7] = quat
    if pose_cov is not None:
        out[:, 7:43] = pose_cov.reshape(n, 36)
    out[:, 43:46] = np.einsum("nji,nj->ni", C_b_e, v_e)  # C_e_b v_e
    out[:, 46:49] = w_ib_b - OMEGA_IE * C_b_e[:, 2, :]
    if twist_cov is not None:
        out[:, 49:85] = twist_cov.reshape(n, 36)
    return out


def fused_arrays(states: Sequence[FusedState]) -> tuple[NDArray, NDArray]:
    """``/odometry/filtered`` (85 doubles) and ``/gps/filtered`` (12 doubles) rows of fused states.

    The same as :meth:`FusedState.odom` and :meth:`FusedState.fix`, for many
    states of one map frame in a few numpy calls.
    """
    return _fused_values(states[0].map, _FusedColumns.of_states(states))


class _FusedColumns:
    """Fused outputs of one map frame as arrays: what :func:`_fused_values` encodes.

    ``t`` (s), ``r``, ``v``, ``C``, ``w`` (rad/s) per output; the distinct
    covariances ``P_u`` (K, 9, 9), ``index`` (N,) into them, and the gyro
    variances ``g2`` (N,).
    """

    __slots__ = ("C", "P_u", "g2", "index", "r", "t", "v", "w")

    def __init__(self, t: list[float], r: NDArray, v: NDArray, C: NDArray, w: NDArray,
                 P_u: NDArray, index: NDArray, g2: NDArray) -> None:  # fmt: skip
        self.t, self.r, self.v, self.C, self.w = t, r, v, C, w
        self.P_u, self.index, self.g2 = P_u, index, g2

    @classmethod
    def of_states(cls, states: Sequence[FusedState]) -> _FusedColumns:
        r, v, C = _stack([s.nav for s in states])
        # States between two covariance propagations share one P: its products are made once.
        first: dict[int, int] = {}
        unique: list[NDArray] = []
        index = []
        for s in states:
            k = first.get(id(s.P))
            if k is None:
                k = first[id(s.P)] = len(unique)
                unique.append(s.P)
            index.append(k)
        return cls(
            [s.nav.t for s in states], r, v, C,
            np.array([s.w_ib_b for s in states], float).reshape(-1, 3),
            np.array(unique, float).reshape(-1, 9, 9),
            np.array(index, np.intp),
            np.array([s.gyro_sigma for s in states], float) ** 2,
        )  # fmt: skip

    @classmethod
    def of_run(cls, run: FusedRun) -> _FusedColumns:
        n = len(run.t)
        g2 = np.full(n, run.gyro_sigma) ** 2
        return cls(run.t, run.r_e, run.v_e, run.C_b_e, run.w_ib_b, np.array(run.P), run.index, g2)

    @classmethod
    def concatenate(cls, parts: list[_FusedColumns]) -> _FusedColumns:
        if len(parts) == 1:
            return parts[0]
        offsets = np.cumsum([0] + [len(p.P_u) for p in parts[:-1]])
        return cls(
            [x for p in parts for x in p.t],
            *(np.concatenate([getattr(p, k) for p in parts]) for k in ("r", "v", "C", "w", "P_u")),
            np.concatenate([p.index + o for p, o in zip(parts, offsets.tolist(), strict=True)]),
            np.concatenate([p.g2 for p in parts]),
        )  # fmt: skip


def _fused_values(frame: MapFrame, c: _FusedColumns) -> tuple[NDArray, NDArray]:
    """:func:`fused_arrays` of outputs given as columns."""
    r, v, C, P_u, index = c.r, c.v, c.C, c.P_u, c.index
    C_map = frame.C_e_map
    R = frame._R_pose
    n = len(r)
    pose_u = R @ P_u @ R.T
    pose_cov = (0.5 * (pose_u + np.swapaxes(pose_u, 1, 2)))[index]
    P = P_u[index]
    twist_cov = np.zeros((n, 6, 6))
    twist_cov[:, 0:3, 0:3] = np.swapaxes(C, 1, 2) @ P[:, 3:6, 3:6] @ C
    twist_cov[:, 3, 3] = twist_cov[:, 4, 4] = twist_cov[:, 5, 5] = c.g2
    odom = _odom_values((r - frame.r0_e) @ C_map.T, dcm_to_quat(C_map @ C), v, C, c.w, pose_cov, twist_cov)
    lat, lon, alt = ecef_to_geodetic(r)
    Cn = C_e_n(lat, lon)
    fix = np.empty((n, 12))
    fix[:, 0] = lat * RAD2DEG
    fix[:, 1] = lon * RAD2DEG
    fix[:, 2] = alt
    fix[:, 3:12] = (Cn @ P[:, 0:3, 0:3] @ np.swapaxes(Cn, 1, 2)).reshape(n, 9)
    return odom, fix


class Encoder:
    """CDR records of the IMU-rate outputs from templates, kept per frame ids (hosts hold one).

    :meth:`fused` and :meth:`ins` give ``(stamps_ns, rows)`` blocks: one
    message per row of a uint8 array, for :meth:`insgps_ros.bag.BagWriter.write_block`
    or a publisher (``rows[k].tobytes()``).
    """

    def __init__(self) -> None:
        self._templates: dict[tuple, OdomTemplate | FixTemplate] = {}
        self._last_ns: tuple[list[float], NDArray] | None = None

    def _ns(self, t: list[float]) -> NDArray:
        """:func:`~insgps_ros.graph.types.ts_to_ns` of ``t``, the last one's again if ``t`` is the same.

        (A host encodes ``/ins/odom``, ``/ins_free/odom`` and the fused outputs
        of the same samples one after the other.)
        """
        from insgps_ros.graph.types import ts_to_ns

        last = self._last_ns
        if last is not None and last[0] == t:
            return last[1]
        ns = ts_to_ns(t)
        self._last_ns = (list(t), ns)
        return ns

    def _odom(self, frame_id: str, child_frame_id: str) -> OdomTemplate:
        key = ("odom", frame_id, child_frame_id)
        t = self._templates.get(key)
        if t is None:
            t = self._templates[key] = OdomTemplate(frame_id, child_frame_id)
        return t  # type: ignore[return-value]

    def _fix(self, frame_id: str, service: int) -> FixTemplate:
        key = ("fix", frame_id, service)
        t = self._templates.get(key)
        if t is None:
            t = self._templates[key] = FixTemplate(frame_id, STATUS_FIX, service)
        return t  # type: ignore[return-value]

    def fused(self, states: Sequence[FusedState | FusedRun]) -> list[tuple[NDArray, NDArray, NDArray]]:
        """``(stamps_ns, odometry_rows, fix_rows)`` per run of states of one map frame, service, frames.

        ``states``: :class:`~insgps_ros.graph.fusion.FusedState` and
        :class:`~insgps_ros.graph.fusion.FusedRun` items in stamp order.
        """
        from insgps_ros.graph.outputs import FusedRun

        # Pieces of one map frame, service and frame ids: runs as they are, states a sequence at a time.
        groups: list[tuple[tuple, FusedState | FusedRun, list[_FusedColumns]]] = []
        start = 0
        while start < len(states):
            f0 = states[start]
            key = (id(f0.map), f0.service, f0.base_frame, f0.map_frame)
            end = start + 1
            if isinstance(f0, FusedRun):
                part = _FusedColumns.of_run(f0)
            else:
                while (
                    end < len(states)
                    and not isinstance(s := states[end], FusedRun)
                    and (
                        s.map is f0.map
                        and s.service == f0.service
                        and s.base_frame == f0.base_frame
                        and s.map_frame == f0.map_frame
                    )
                ):
                    end += 1
                part = _FusedColumns.of_states(states[start:end])  # type: ignore[arg-type]
            if groups and groups[-1][0] == key:
                groups[-1][2].append(part)
            else:
                groups.append((key, f0, [part]))
            start = end
        out = []
        for _, f0, parts in groups:
            cols = _FusedColumns.concatenate(parts)
            odom, fix = _fused_values(f0.map, cols)
            ns = self._ns(cols.t)
            out.append(
                (
                    ns,
                    self._odom(f0.map_frame, f0.base_frame).encode(ns, odom),
                    self._fix(f0.base_frame, f0.service).encode(ns, fix),
                )
            )
        return out

    def ins(
        self, navs: Sequence[NavState], w_ib_b: NDArray, frame_id: str, child_frame_id: str
    ) -> tuple[NDArray, NDArray]:
        """``(stamps_ns, odometry_rows)`` of INS states (``/ins/odom``), rates (N, 3) rad/s."""
        from insgps_ros.graph.types import ts_to_ns

        ns = ts_to_ns([n.t for n in navs])
        return ns, self._odom(frame_id, child_frame_id).encode(ns, nav_arrays(navs, w_ib_b))

    def ins_arrays(
        self,
        t: Sequence[float],
        arrays: tuple[NDArray, NDArray, NDArray, NDArray],
        frame_id: str,
        child_frame_id: str,
    ) -> tuple[NDArray, NDArray]:
        """:meth:`ins` of states given as arrays ``(r_e, v_e, C_b_e, w_ib_b)`` at times ``t`` (s)."""

        ns = self._ns(t)
        return ns, self._odom(frame_id, child_frame_id).encode(ns, nav_arrays_from(*arrays))
