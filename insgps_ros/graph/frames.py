"""Navigation state <-> plain messages, and the REP-105 frames ``earth``, ``map``, ``odom``, ``base_link``.

* ``/ins/odom`` and ``/ins/reset``: frame ``earth`` (ECEF), child ``base_link``
  (the body frame: the IMU's axes after the mounting rotation
  ``imu.mounting_rpy``, origin at the IMU); pose = ECEF position and
  ``C_b_e``; twist = velocity relative to the Earth and angular rate relative
  to the Earth, both resolved in the body frame.
* ``/odometry/filtered``: frame ``map`` (ENU, origin and axes at the datum),
  child ``base_link``; twist in ``base_link``.
* ``/odometry/gps``: the fix in ``map`` as Odometry, child ``base_link`` (the
  antenna's position moved to the body origin by the lever arm).
* ``/tf``: ``map -> odom -> base_link`` (:class:`OdomFrame`): ``odom`` is
  continuous (the fused velocity integrated), ``map -> odom`` carries the
  GNSS corrections.
* ``/ins/imu_bias``: ``linear_acceleration`` = accelerometer bias (m/s^2),
  ``angular_velocity`` = gyro bias (rad/s), body frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.types import (
    COVARIANCE_TYPE_KNOWN,
    COVARIANCE_TYPE_UNKNOWN,
    SERVICE_GPS,
    STATUS_FIX,
    GnssFix,
    ImuSample,
    Odom,
    Transform,
)
from insgps_ros.nav.earth import OMEGA_IE, C_e_n, C_e_n_rows, ecef_to_geodetic_xyz, geodetic_to_ecef
from insgps_ros.nav.rotation import dcm_to_quat_rows, quat_to_dcm
from insgps_ros.nav.strapdown import NavState

EARTH_FRAME = "earth"
#: Frame of the IMU's own axes (``/imu/data``, REP-145).
IMU_FRAME = "imu_link"
#: The body frame the navigation state is of (REP-103 FLU, origin at the IMU), by default.
BODY_FRAME = "base_link"
#: Variance given to what ``/odometry/gps`` does not measure (orientation, twist): "unknown".
UNKNOWN_VARIANCE = 1.0e9
_IDENTITY = np.array((0.0, 0.0, 0.0, 1.0))


def nav_to_odom(nav: NavState, w_ib_b: NDArray | None = None, child_frame_id: str = BODY_FRAME) -> Odom:
    """An ECEF navigation state as ``/ins/odom`` (frame ``earth``, child the body frame)."""
    rows = nav.C_b_e.tolist()
    c20, c21, c22 = rows[2]
    if w_ib_b is None:
        angular = np.zeros(3)
    else:
        # w_eb_b = w_ib_b - C_e_b w_ie_e, and C_e_b w_ie_e = OMEGA_IE * (third row of C_b_e).
        wx, wy, wz = _floats3(w_ib_b)
        angular = np.array((wx - OMEGA_IE * c20, wy - OMEGA_IE * c21, wz - OMEGA_IE * c22))
    return Odom(
        t=nav.t,
        frame_id=EARTH_FRAME,
        child_frame_id=child_frame_id,
        position=nav.r_e.copy(),
        orientation_xyzw=np.array(dcm_to_quat_rows(rows)),
        linear=_transposed_times(rows, nav.v_e),  # C_e_b v_e
        angular=angular,
        pose_cov=np.zeros((6, 6)),
        twist_cov=np.zeros((6, 6)),
    )


def odom_to_nav(o: Odom) -> NavState:
    """Inverse of :func:`nav_to_odom` (the covariances are dropped)."""
    C_b_e = quat_to_dcm(o.orientation_xyzw)
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = C_b_e.tolist()
    lx, ly, lz = _floats3(o.linear)
    v_e = np.array(
        (c00 * lx + c01 * ly + c02 * lz, c10 * lx + c11 * ly + c12 * lz, c20 * lx + c21 * ly + c22 * lz)
    )
    return NavState(o.t, np.array(o.position, dtype=float), v_e, C_b_e)


def _transposed_times(rows: list[list[float]], v: NDArray) -> NDArray:
    """``C^T v`` for a 3x3 matrix given as rows of floats, in scalar arithmetic."""
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = rows
    vx, vy, vz = _floats3(v)
    return np.array(
        (c00 * vx + c10 * vy + c20 * vz, c01 * vx + c11 * vy + c21 * vz, c02 * vx + c12 * vy + c22 * vz)
    )


def _floats3(a: NDArray) -> list[float]:
    if type(a) is np.ndarray and a.ndim == 1:
        return a.tolist()
    return np.asarray(a, dtype=float).reshape(3).tolist()


def bias_to_imu(t: float, b_a: NDArray, b_g: NDArray, frame_id: str = BODY_FRAME) -> ImuSample:
    """Bias estimates (in the body frame) as the ``/ins/imu_bias`` message's plain data."""
    return ImuSample(t=t, f_ib_b=np.array(b_a, float), w_ib_b=np.array(b_g, float), frame_id=frame_id)


@dataclass(frozen=True)
class MapFrame:
    """The local ENU ``map`` frame, tangent to the ellipsoid at a datum.

    Attributes
    ----------
    r0_e : ndarray, shape (3,)
        ECEF position of the datum, m.
    C_e_map : ndarray, shape (3, 3)
        Rotation ECEF -> map (ENU at the datum).
    """

    r0_e: NDArray
    C_e_map: NDArray
    #: The datum: geodetic latitude, longitude (rad) and ellipsoidal height (m) of the origin.
    lla: tuple[float, float, float] = field(default=(np.nan, np.nan, np.nan), compare=False)
    #: ``[dr_e, dv_e, psi_e]`` covariance -> map pose covariance (rows x, y, z, rotX, rotY, rotZ).
    _R_pose: NDArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        R_pose = np.zeros((6, 9))
        R_pose[0:3, 0:3] = self.C_e_map
        R_pose[3:6, 6:9] = self.C_e_map
        object.__setattr__(self, "_R_pose", R_pose)

    @classmethod
    def at(cls, lat: float, lon: float, alt: float) -> MapFrame:
        """Datum at geodetic ``lat, lon`` (rad) and ``alt`` (m)."""
        return cls(geodetic_to_ecef(lat, lon, alt), C_e_n(lat, lon), (float(lat), float(lon), float(alt)))

    @classmethod
    def at_deg(cls, datum: list[float] | tuple[float, ...]) -> MapFrame:
        """Datum ``[lat_deg, lon_deg, alt_m]`` (the ``datum`` parameter)."""
        lat, lon, alt = (float(v) for v in datum)
        return cls.at(np.radians(lat), np.radians(lon), alt)

    def datum_fix(self, t: float, frame_id: str, service: int = SERVICE_GPS) -> GnssFix:
        """The datum as ``/datum`` (sensor_msgs/NavSatFix, latched): where the map origin is."""
        lat, lon, alt = self.lla
        cov = np.zeros((3, 3))
        return GnssFix(t, lat, lon, alt, cov, COVARIANCE_TYPE_UNKNOWN, STATUS_FIX, service, frame_id)

    def gps_odom(
        self, fix: GnssFix, cov_enu: NDArray, C_b_e: NDArray, lever_b: NDArray, base_frame: str, frame: str
    ) -> Odom:
        """``/odometry/gps``: a fix in the map frame, as robot_localization's navsat_transform gives it.

        The antenna position is moved to the body origin with the lever arm and
        the current attitude (``C_b_e``); the position covariance is the fix's
        (ENU at the fix) turned into the map axes. Orientation (identity) and
        twist (zero) are not measured: their variances are :data:`UNKNOWN_VARIANCE`.

        Parameters
        ----------
        fix : GnssFix
            A valid fix (antenna).
        cov_enu : ndarray, shape (3, 3)
            The covariance the filter uses for it, m^2.
        C_b_e : ndarray, shape (3, 3)
            Body-to-ECEF attitude.
        lever_b : ndarray, shape (3,)
            IMU origin -> antenna in the body frame, m.
        base_frame, frame : str
            Child and parent frame ids.
        """
        r_ant = geodetic_to_ecef(fix.lat_rad, fix.lon_rad, fix.alt_m)
        r_body = r_ant - C_b_e @ np.asarray(lever_b, float)
        R = self.C_e_map @ C_e_n(fix.lat_rad, fix.lon_rad).T  # ENU at the fix -> map axes
        pose_cov = np.zeros((6, 6))
        pose_cov[:3, :3] = R @ cov_enu @ R.T
        pose_cov[3:, 3:] = UNKNOWN_VARIANCE * np.eye(3)
        return Odom(
            t=fix.t,
            frame_id=frame,
            child_frame_id=base_frame,
            position=self.position(r_body),
            orientation_xyzw=_IDENTITY.copy(),
            linear=np.zeros(3),
            angular=np.zeros(3),
            pose_cov=pose_cov,
            twist_cov=UNKNOWN_VARIANCE * np.eye(6),
        )

    def position(self, r_e: NDArray) -> NDArray:
        """ECEF position -> map coordinates, m."""
        return self.C_e_map @ (r_e - self.r0_e)

    def odom(
        self, nav: NavState, w_ib_b: NDArray, P_nav: NDArray, gyro_noise: float, base_frame: str, frame: str
    ) -> Odom:
        """``/odometry/filtered``: pose in map, twist in the body frame, full covariance.

        Parameters
        ----------
        nav : NavState
            Corrected INS solution.
        w_ib_b : ndarray, shape (3,)
            Bias-corrected angular rate, rad/s.
        P_nav : ndarray, shape (9, 9)
            Covariance of ``[dr_e, dv_e, psi_e]``.
        gyro_noise : float
            Gyro white-noise sigma per sample, rad/s (twist angular covariance).
        base_frame, frame : str
            Child and parent frame ids.
        """
        C = self.C_e_map
        C_b_e = nav.C_b_e
        C_e_b = C_b_e.T
        R_pose = self._R_pose
        pose_cov = R_pose @ P_nav @ R_pose.T
        twist_cov = np.zeros((6, 6))
        twist_cov[0:3, 0:3] = C_e_b @ P_nav[3:6, 3:6] @ C_b_e
        g2 = gyro_noise**2
        twist_cov[3, 3] = twist_cov[4, 4] = twist_cov[5, 5] = g2
        rows = C_b_e.tolist()
        c20, c21, c22 = rows[2]
        wx, wy, wz = _floats3(w_ib_b)
        return Odom(
            t=nav.t,
            frame_id=frame,
            child_frame_id=base_frame,
            position=C @ (nav.r_e - self.r0_e),
            orientation_xyzw=np.array(dcm_to_quat_rows((C @ C_b_e).tolist())),
            linear=_transposed_times(rows, nav.v_e),  # C_e_b v_e
            angular=np.array((wx - OMEGA_IE * c20, wy - OMEGA_IE * c21, wz - OMEGA_IE * c22)),
            pose_cov=0.5 * (pose_cov + pose_cov.T),
            twist_cov=twist_cov,
        )


def nav_to_fix(nav: NavState, P_r_e: NDArray, frame_id: str, service: int = SERVICE_GPS) -> GnssFix:
    """``/gps/filtered``: geodetic position of the IMU origin with its ENU covariance (KNOWN).

    ``service`` is the GNSS services of the fixes fused (``NavSatStatus.SERVICE_*`` bits).
    """
    lat, lon, alt = ecef_to_geodetic_xyz(*nav.r_e.tolist())
    C = np.array(C_e_n_rows(lat, lon))
    return GnssFix(
        t=nav.t,
        lat_rad=lat,
        lon_rad=lon,
        alt_m=alt,
        cov_enu=C @ P_r_e @ C.T,
        cov_type=COVARIANCE_TYPE_KNOWN,
        status=STATUS_FIX,
        service=service,
        frame_id=frame_id,
    )


class OdomFrame:
    """The ``odom`` frame of REP-105 for a GNSS-aided INS: continuous, drifting; ``map -> odom`` jumps.

    ``/odometry/filtered`` (the pose in ``map``) jumps a little at every GNSS
    correction. ``odom -> base_link`` here is the fused velocity integrated
    (trapezoidal, in the map axes, from the first output, where ``odom`` and
    ``map`` coincide): between corrections it is the map pose moved by a
    constant (the INS integrates position with the same rule), and at a
    correction it does not jump. ``map -> odom`` is a translation (the
    corrections summed; ``odom`` keeps the map's ENU axes), so
    ``map -> odom -> base_link`` is exactly the map pose, and the orientation
    of ``odom -> base_link`` is the fused one (attitude corrections are tiny).

    Parameters
    ----------
    map_frame, odom_frame, base_frame : str
        Frame ids.
    """

    def __init__(self, map_frame: str, odom_frame: str, base_frame: str) -> None:
        self.frames = (map_frame, odom_frame, base_frame)
        self.t: float | None = None
        self.p_odom = np.zeros(3)
        self._v_map = np.zeros(3)

    def update(self, o: Odom) -> list[Transform]:
        """``map -> odom`` and ``odom -> base_link`` at a ``/odometry/filtered`` output ``o``."""
        map_frame, odom_frame, base_frame = self.frames
        v_map = quat_to_dcm(o.orientation_xyzw) @ np.asarray(o.linear, float)
        if self.t is None:
            self.p_odom = np.array(o.position, float)
        elif o.t > self.t:
            self.p_odom = self.p_odom + 0.5 * (o.t - self.t) * (self._v_map + v_map)
        if self.t is None or o.t > self.t:
            self.t, self._v_map = o.t, v_map
        q = np.asarray(o.orientation_xyzw, float)
        offset = np.asarray(o.position, float) - self.p_odom
        return [
            Transform(o.t, map_frame, odom_frame, offset, _IDENTITY.copy()),
            Transform(o.t, odom_frame, base_frame, self.p_odom.copy(), q.copy()),
        ]
