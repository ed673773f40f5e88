"""Initial alignment without truth: levelling, gyro tracking, and a heading source.

Roll and pitch come from levelling (:func:`insgps_ros.nav.alignment.level`)
at start-up, when the vessel is taken to be at rest (moored: the
gyro-compensated average takes the waves out), and again after every whole
``init.course_window`` the GNSS shows it still at rest. The heading comes, in
order of preference, from the ``initial_heading`` parameter, the IMU driver's
orientation, or the GNSS course over ground once the vessel runs straight
faster than ``init.min_speed``.

For the GNSS course the vessel must already be moving, so the attitude levelled
at rest is carried forward with the gyros in an inertially fixed level frame
``L`` (``C_b_L``): at the alignment time ``t_a`` the frame's unknown yaw ``psi0``
is the one that makes the body's heading equal the course, and the Earth's
rotation since the levelling is applied exactly::

    C_b_e(t_a) = R_earth(t_a - t_lev) C_n_e(t_lev) Rz(psi0) C_b_L(t_a)

Velocity at ``t_a`` comes from a quadratic least-squares fit of the fixes.

Everything happens at a fix's stamp: the aligner takes the IMU samples in
stamp order with the fixes (up to the first sample at or after each fix), so
the solution is the same whether a fix arrives before or after the IMU
samples that follow it (live, DDS gives no order between topics) and the same
as offline. ``t_a`` is the time of that sample.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.msgs import GnssFix, ImuSample
from insgps_ros.graph.params import Value, imu_noise
from insgps_ros.nav.alignment import level
from insgps_ros.nav.earth import C_e_n, C_n_e, geodetic_to_ecef
from insgps_ros.nav.rotation import euler_to_dcm, quat_to_dcm
from insgps_ros.nav.strapdown import NavState, body_rotation, earth_rotation


@dataclass(frozen=True)
class Alignment:
    """An initial navigation solution and its uncertainty.

    Attributes
    ----------
    nav : NavState
        IMU-origin solution at the last IMU sample.
    C_level_e : ndarray, shape (3, 3)
        Attitude at the levelling time: the tilt error is tied to the
        accelerometer bias through it (see ``FilterConfig.initial_covariance``).
    heading_sigma, tilt_sigma : float
        1-sigma, rad.
    velocity_sigma, position_sigma : float
        1-sigma per axis, m/s and m.
    source : str
        Where the heading came from.
    fix : GnssFix
        The fix the position came from.
    """

    nav: NavState
    C_level_e: NDArray
    heading_sigma: float
    tilt_sigma: float
    velocity_sigma: float
    position_sigma: float
    source: str
    fix: GnssFix


def _enu(fixes: list[GnssFix]) -> tuple[NDArray, NDArray]:
    f0 = fixes[0]
    C = C_e_n(f0.lat_rad, f0.lon_rad)
    r0 = geodetic_to_ecef(f0.lat_rad, f0.lon_rad, f0.alt_m)
    t = np.array([f.t for f in fixes])
    p = np.array([C @ (geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m) - r0) for f in fixes])
    return t, p


def gnss_course(fixes: list[GnssFix], sigma_pos: float) -> tuple[float, float, float] | None:
    """Course over ground from a straight-line least-squares fit of fixes.

    Parameters
    ----------
    fixes : list of GnssFix
        Valid fixes, in time order.
    sigma_pos : float
        Horizontal 1-sigma of a fix per axis, m.

    Returns
    -------
    (speed, sigma_v, course) or None
        Mean horizontal speed (m/s), its per-axis 1-sigma (m/s), course (rad,
        clockwise from North); None with fewer than 3 fixes.
    """
    if len(fixes) < 3:
        return None
    t, p = _enu(fixes)
    dt = t - t.mean()
    spread = float(dt @ dt)
    v = (dt @ (p - p.mean(axis=0))) / spread
    return math.hypot(v[0], v[1]), sigma_pos / math.sqrt(spread), math.atan2(v[0], v[1])


def straight_line_residual(fixes: list[GnssFix]) -> float:
    """RMS horizontal distance of the fixes from their least-squares straight line (m)."""
    t, p = _enu(fixes)
    A = np.stack([np.ones_like(t), t - t.mean()], axis=1)
    coef, *_ = np.linalg.lstsq(A, p[:, :2], rcond=None)
    r = p[:, :2] - A @ coef
    dof = max(len(t) - 2, 1)
    return math.sqrt(float(np.sum(r * r)) / (2.0 * dof))


def velocity_at_end(fixes: list[GnssFix]) -> NDArray:
    """ENU velocity at the last fix from a quadratic least-squares fit (m/s; up is 0)."""
    t, p = _enu(fixes)
    tau = t - t[-1]
    A = (
        np.stack([np.ones_like(tau), tau, 0.5 * tau**2], axis=1)
        if len(t) >= 5
        else np.stack([np.ones_like(tau), tau], axis=1)
    )
    coef, *_ = np.linalg.lstsq(A, p, rcond=None)
    v = coef[1].copy()
    v[2] = 0.0
    return v


def _level(window: list[ImuSample]) -> tuple[float, float]:
    """Roll and pitch at the last sample of ``window`` (rad)."""
    t = np.array([s.t for s in window])
    return level(t, np.array([s.f_ib_b for s in window]), np.array([s.w_ib_b for s in window]))


class Aligner:
    """Collects IMU samples and fixes until an initial solution can be given.

    Parameters
    ----------
    values : dict
        Validated parameters.
    fix_covariance : callable
        The ENU covariance (m^2) to use for a fix.
    lever_arm_b : ndarray, shape (3,)
        IMU origin to antenna, body, m.
    """

    def __init__(
        self, values: dict[str, Value], fix_covariance: Callable[[GnssFix], NDArray], lever_arm_b: NDArray
    ) -> None:
        self.values = values
        self.fix_covariance = fix_covariance
        self.lever_arm_b = lever_arm_b
        self.status = "waiting for IMU and a valid GNSS fix"
        self._imu: deque[ImuSample] = deque()  # tracked samples, up to the latest fix
        self._pending: deque[ImuSample] = deque()  # samples after the latest fix, not tracked yet
        self._fixes: deque[GnssFix] = deque()
        self._t_lev = math.nan
        self._C_b_L: NDArray | None = None  # tracked attitude in the levelling frame
        self._C_level_n: NDArray | None = None  # attitude at the levelling time (yaw 0)
        self._yaw_track: deque[tuple[float, float]] = deque()  # (t, yaw of C_b_L), for straightness

    def on_imu(self, s: ImuSample) -> None:
        """A sample in the body frame (tracked when a fix at or after its stamp comes)."""
        self._pending.append(s)
        # Without fixes the samples are tracked all the same, a buffer length behind.
        while self._pending[0].t < s.t - float(self.values["ins.buffer_length"]):
            self._track(self._pending.popleft())

    def _advance(self, t: float) -> None:
        """Track the pending samples up to the first one at or after stamp ``t``."""
        while self._pending and not (self._imu and self._imu[-1].t >= t - 1e-6):
            self._track(self._pending.popleft())

    def _track(self, s: ImuSample) -> None:
        """Levelling window, and the attitude carried with the gyros in the levelling frame."""
        if self._imu and self._C_b_L is not None:
            C_new_old, _ = body_rotation(np.asarray(s.w_ib_b) * (s.t - self._imu[-1].t))
            self._C_b_L = self._C_b_L @ C_new_old
            self._yaw_track.append((s.t, math.atan2(self._C_b_L[1, 0], self._C_b_L[0, 0])))
        self._imu.append(s)
        keep = max(float(self.values["init.levelling_time"]), float(self.values["init.course_window"])) + 1.0
        while self._imu and self._imu[0].t < s.t - keep:
            self._imu.popleft()
        while self._yaw_track and self._yaw_track[0][0] < s.t - keep:
            self._yaw_track.popleft()

    def on_fix(self, fix: GnssFix) -> None:
        """A valid fix: course history, and re-levelling while the vessel is slow."""
        self._advance(fix.t)
        self._fixes.append(fix)
        while self._fixes and self._fixes[0].t < fix.t - float(self.values["init.course_window"]):
            self._fixes.popleft()
        if not self._imu:
            return
        t_level = float(self.values["init.levelling_time"])
        span = self._imu[-1].t - self._imu[0].t
        if span < t_level - 1.5 * self._interval():
            self.status = f"levelling: {span:.1f} of {t_level:.1f} s"
            return
        # Level once at start-up (the vessel is taken to be at rest then), and again only after a
        # whole course window at (GNSS-measured) rest: levelling while accelerating tilts the solution.
        course = gnss_course(list(self._fixes), self._sigma_pos())
        window_s = float(self.values["init.course_window"])
        moored = (
            course is not None
            and course[0] < max(3.0 * course[1], 0.3)
            and fix.t - self._fixes[0].t >= 0.9 * window_s
            and self._imu[-1].t - self._t_lev > window_s
        )
        if self._C_b_L is None or moored:
            window = [s for s in self._imu if s.t > self._imu[-1].t - t_level]
            roll, pitch = _level(window)
            self._C_level_n = euler_to_dcm(roll, pitch, 0.0)
            self._C_b_L = self._C_level_n.copy()
            self._t_lev = window[-1].t
            self._lev_fix = fix
            self._yaw_track.clear()

    def _interval(self) -> float:
        t = [s.t for s in list(self._imu)[-20:]]
        return float(np.median(np.diff(t))) if len(t) > 1 else 0.01

    def _sigma_pos(self) -> float:
        return math.sqrt(float(np.mean([np.max(np.diag(self.fix_covariance(f))[:2]) for f in self._fixes])))

    def solve(self) -> Alignment | None:
        """The initial solution at the last IMU sample, or None (``status`` says what is missing)."""
        if self._C_b_L is None or not self._fixes or self._C_level_n is None:
            return None
        v = self.values
        fix, last = self._fixes[-1], self._imu[-1]
        if last.t < fix.t - 1e-6:
            return None
        tilt0 = math.radians(float(v["init.tilt_sigma"]))
        heading = float(v["initial_heading"])
        if not math.isnan(heading):
            return self._at_rest(
                math.radians(heading), math.radians(float(v["init.heading_sigma"])), "initial_heading"
            )
        if last.orientation_xyzw is not None and v["init.use_imu_orientation"]:
            C_b_n = quat_to_dcm(last.orientation_xyzw)  # the driver's orientation of the body in ENU
            yaw = math.atan2(C_b_n[1, 0], C_b_n[0, 0])
            sigma = math.radians(float(v["init.imu_heading_sigma"]))
            return self._at_rest(math.pi / 2.0 - yaw, sigma, "IMU orientation")
        course = gnss_course(list(self._fixes), self._sigma_pos())
        min_speed = float(v["init.min_speed"])
        window = float(v["init.course_window"])
        span = self._fixes[-1].t - self._fixes[0].t
        if course is None or course[0] < min_speed or span < 0.9 * window:
            speed = "unknown" if course is None else f"{course[0]:.1f} m/s"
            self.status = (
                "waiting for heading: set initial_heading, or run straight faster than "
                f"{min_speed:.1f} m/s for {window:.0f} s for the GNSS course (speed {speed})"
            )
            return None
        yaws = [y for t, y in self._yaw_track if t >= self._fixes[0].t]
        turned = (max(yaws) - min(yaws)) if yaws else math.inf
        if turned > math.radians(3.0):
            self.status = (
                f"waiting for a straight run for the GNSS course (turned {math.degrees(turned):.0f} deg)"
            )
            return None
        speed, sigma_vel, course_rad = course
        heading_sigma = math.hypot(sigma_vel / speed, math.radians(float(v["init.course_sigma"])))
        if heading_sigma > math.radians(float(v["init.max_heading_sigma"])):
            self.status = (
                f"waiting for a better GNSS course: {math.degrees(heading_sigma):.1f} deg at {speed:.1f} m/s "
                f"(init.max_heading_sigma {float(v['init.max_heading_sigma']):.1f} deg)"
            )
            return None
        # Attitude at t_a: the levelling frame's yaw psi0 makes the heading equal the course.
        T = last.t - self._t_lev
        lf = self._lev_fix
        C_L_e = C_n_e(lf.lat_rad, lf.lon_rad)
        C_n_now = C_e_n(fix.lat_rad, fix.lon_rad)
        yaw_course = math.pi / 2.0 - course_rad
        psi0 = 0.0
        for _ in range(3):
            C_b_e = earth_rotation(T) @ C_L_e @ euler_to_dcm(0.0, 0.0, psi0) @ self._C_b_L
            C_b_n = C_n_now @ C_b_e
            psi0 += yaw_course - math.atan2(C_b_n[1, 0], C_b_n[0, 0])
        C_b_e = earth_rotation(T) @ C_L_e @ euler_to_dcm(0.0, 0.0, psi0) @ self._C_b_L
        C_level_e = C_L_e @ euler_to_dcm(0.0, 0.0, psi0) @ self._C_level_n
        v_e = C_n_e(fix.lat_rad, fix.lon_rad) @ velocity_at_end(list(self._fixes))
        tilt = math.hypot(tilt0, imu_noise(v).gyroscope_bias_sigma * T)  # gyro bias drift while tracking
        sigma_v = math.hypot(sigma_vel * 2.0, 0.05)  # the quadratic fit's end point is ~2x noisier
        return self._solution(
            C_b_e,
            C_level_e,
            v_e,
            fix,
            last.t,
            heading_sigma,
            tilt,
            sigma_v,
            f"GNSS course at {speed:.1f} m/s",
        )

    def _at_rest(self, heading: float, sigma: float, source: str) -> Alignment:
        """Heading known: the attitude levelled now (vessel taken as at rest, velocity 0)."""
        assert self._C_level_n is not None
        fix, last = self._fixes[-1], self._imu[-1]
        t_level = float(self.values["init.levelling_time"])
        window = [s for s in self._imu if s.t > last.t - t_level]
        roll, pitch = level(
            np.array([s.t for s in window]),
            np.array([s.f_ib_b for s in window]),
            np.array([s.w_ib_b for s in window]),
        )
        C_b_e = C_n_e(fix.lat_rad, fix.lon_rad) @ euler_to_dcm(roll, pitch, math.pi / 2.0 - heading)
        tilt = math.radians(float(self.values["init.tilt_sigma"]))
        return self._solution(
            C_b_e,
            C_b_e,
            np.zeros(3),
            fix,
            last.t,
            sigma,
            tilt,
            float(self.values["init.velocity_sigma"]),
            source,
        )

    def _solution(
        self,
        C_b_e: NDArray,
        C_level_e: NDArray,
        v_e: NDArray,
        fix: GnssFix,
        t: float,
        heading_sigma: float,
        tilt_sigma: float,
        velocity_sigma: float,
        source: str,
    ) -> Alignment:
        r_ant = geodetic_to_ecef(fix.lat_rad, fix.lon_rad, fix.alt_m)
        r = r_ant - C_b_e @ self.lever_arm_b + v_e * (t - fix.t)
        cov = self.fix_covariance(fix)
        self.status = "aligned"
        return Alignment(
            NavState(t, r, v_e, C_b_e),
            C_level_e,
            heading_sigma,
            tilt_sigma,
            velocity_sigma,
            math.sqrt(float(np.max(np.diag(cov)))),
            source,
            fix,
        )
