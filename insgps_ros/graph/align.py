"""Initial alignment without truth: levelling that checks its premise, and a heading at any speed.

**Heading**, in order of preference: the ``initial_heading`` parameter (the
heading at the alignment epoch),
the IMU driver's orientation (``init.use_imu_orientation``; an identity or zero
quaternion without covariance is no orientation), or the GNSS track
(:mod:`insgps_ros.nav.track`): the gyro-tracked heading and the fixes of the
last ``init.course_window`` seconds give the heading while the vessel moves, at
any speed and through turns, as soon as its 1-sigma (with the crab angle
``init.course_sigma``) is below ``init.max_heading_sigma``. A vessel that does
not move has no heading from the track: the aligner waits and says so. The
straight-run course over ground above ``init.min_speed`` remains as a fallback.

**Roll and pitch** come from levelling the gyro-compensated specific force
(:func:`insgps_ros.nav.alignment.level_window`), which takes the mean specific
force for gravity. Its premise (no acceleration over the window) is checked
at every fix on the window ending there (from 1 s up to ``init.levelling_time``):
a window that passes is kept and carried forward with the gyros (its tilt
1-sigma grows with the gyro bias); at the alignment epoch the vessel may be
levelled in motion too, with the kinematic acceleration of the GNSS track
removed (its uncertainty in the tilt sigma). The one with the smaller sigma
is used; with neither (the vessel accelerated from the first sample and no
track yet) the aligner waits. A wrong level is never published with a tiny
sigma.

**Velocity** from the GNSS track fit; zero (``init.velocity_sigma``) when the
window is still and the track agrees with rest.

Everything happens at a fix's stamp: the aligner takes the IMU samples in
stamp order with the fixes (up to the first sample at or after each fix), so
the solution is the same whether a fix arrives before or after the IMU
samples that follow it (live, DDS gives no order between topics) and the same
as offline. The alignment epoch ``t_a`` is the time of that sample.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.params import Value, imu_noise
from insgps_ros.graph.types import GnssFix, ImuSample
from insgps_ros.nav.alignment import LevelWindow, level_window
from insgps_ros.nav.earth import OMEGA_IE, C_e_n, C_n_e, geodetic_to_ecef
from insgps_ros.nav.rotation import euler_to_dcm, quat_mul_small, quat_to_dcm
from insgps_ros.nav.strapdown import NavState, earth_rotation
from insgps_ros.nav.track import HeadingFit, TrackPoint, YawTracker, fit_heading

#: Shortest window the levelling premise is checked on, s.
MIN_LEVEL_WINDOW = 1.0


@dataclass(frozen=True)
class Alignment:
    """An initial navigation solution and its uncertainty.

    Attributes
    ----------
    nav : NavState
        IMU-origin solution at the alignment epoch.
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
    level : str
        How roll and pitch were found.
    """

    nav: NavState
    C_level_e: NDArray
    heading_sigma: float
    tilt_sigma: float
    velocity_sigma: float
    position_sigma: float
    source: str
    fix: GnssFix
    level: str = ""


@dataclass
class _Still:
    """A window that passed the levelling premise; carried forward with the gyros when used."""

    t: float  # end of the window, s
    fix: GnssFix  # the fix at its end (for the Earth's rotation since)
    C_level_n: NDArray  # attitude there, yaw 0
    q: tuple[float, float, float, float]  # the gyro-integrated attitude (inertial) there, (w, x, y, z)
    window: LevelWindow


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


def _quat_dcm(q: tuple[float, float, float, float]) -> NDArray:
    w, x, y, z = q
    return quat_to_dcm(np.array([x, y, z, w]))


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
        self.noise = imu_noise(values)
        self.status = "waiting for IMU and a valid GNSS fix"
        self._imu: deque[ImuSample] = deque()  # tracked samples, up to the latest fix
        self._pending: deque[ImuSample] = deque()  # samples after the latest fix, not tracked yet
        self._fixes: deque[GnssFix] = deque()
        self._points: deque[TrackPoint] = deque()
        self.tracker = YawTracker()
        self._origin: GnssFix | None = None  # of the local ENU frame of the track points
        self._C_origin: NDArray | None = None
        self._r_origin: NDArray | None = None
        self._stills: deque[_Still] = deque()  # windows that passed the premise, one per fix
        self._q = (1.0, 0.0, 0.0, 0.0)  # body attitude integrated with the gyros alone (inertial)
        self._last_window: LevelWindow | None = None
        self.fit: HeadingFit | None = None  # the track fit at the last fix

    # ------------------------------------------------------------------ samples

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
        """Tracked heading and track integrals; the still level carried with the gyros; the window."""
        f, w = s.f_ib_b, s.w_ib_b
        if self._imu:
            h = 0.5 * (s.t - self._imu[-1].t)
            self._q = quat_mul_small(self._q, float(w[0]) * h, float(w[1]) * h, float(w[2]) * h)
        self.tracker.update(
            s.t, (float(f[0]), float(f[1]), float(f[2])), (float(w[0]), float(w[1]), float(w[2]))
        )
        self._imu.append(s)
        keep = float(self.values["init.levelling_time"]) + 1.0
        while self._imu and self._imu[0].t < s.t - keep:
            self._imu.popleft()

    # ------------------------------------------------------------------ fixes

    def on_fix(self, fix: GnssFix) -> None:
        """A valid fix: a track point, and the levelling premise checked on the window ending here."""
        self._advance(fix.t)
        if not self._imu or (self._fixes and fix.t <= self._fixes[-1].t):
            return
        window_s = float(self.values["init.course_window"])
        self._fixes.append(fix)
        while self._fixes and self._fixes[0].t < fix.t - window_s:
            self._fixes.popleft()
        if self._origin is None:
            self._origin = fix
            self._C_origin = C_e_n(fix.lat_rad, fix.lon_rad)
            self._r_origin = geodetic_to_ecef(fix.lat_rad, fix.lon_rad, fix.alt_m)
            self.tracker.earth_rate_up = OMEGA_IE * math.sin(fix.lat_rad)
        assert self._C_origin is not None and self._r_origin is not None
        p = self._C_origin @ (geodetic_to_ecef(fix.lat_rad, fix.lon_rad, fix.alt_m) - self._r_origin)
        var = float(np.max(np.diag(self.fix_covariance(fix))[:2]))
        self._points.append(self.tracker.point(fix.t, (float(p[0]), float(p[1])), var))
        while self._points and self._points[0].t < fix.t - window_s:
            self._points.popleft()
        self._check_level(fix)
        self.fit = self._best_fit()

    def _window(self, span: float) -> list[ImuSample]:
        last = self._imu[-1].t
        return [s for s in self._imu if s.t > last - span - 1e-9]

    def _check_level(self, fix: GnssFix) -> None:
        """Level on the window ending at this fix; keep it if it passes the premise."""
        t_level = float(self.values["init.levelling_time"])
        span = self._imu[-1].t - self._imu[0].t
        if span < min(MIN_LEVEL_WINDOW, t_level) or len(self._imu) < 6:
            self.status = f"levelling: {span:.1f} of {t_level:.1f} s"
            return
        window = self._window(t_level)
        lw = level_window(
            np.array([s.t for s in window]),
            np.array([s.f_ib_b for s in window]),
            np.array([s.w_ib_b for s in window]),
            self.noise.accelerometer_noise_density,
            self.noise.gyroscope_bias_sigma,
        )
        self._last_window = lw
        if lw.still:
            C = euler_to_dcm(lw.roll, lw.pitch, 0.0)
            self._stills.append(_Still(window[-1].t, fix, C, self._q, lw))
        window_s = float(self.values["init.course_window"])
        while self._stills and self._stills[0].t < fix.t - window_s:
            self._stills.popleft()

    def _sigma_pos(self) -> float:
        return math.sqrt(float(np.mean([np.max(np.diag(self.fix_covariance(f))[:2]) for f in self._fixes])))

    def _best_fit(self) -> HeadingFit | None:
        """The constrained track fit (:func:`insgps_ros.nav.track.fit_heading`) over the course window."""
        pts = list(self._points)
        if len(pts) < 5:
            return None
        return fit_heading(pts, self.noise.gyroscope_bias_sigma)

    # ------------------------------------------------------------------ solution

    def solve(self) -> Alignment | None:
        """The initial solution at the last IMU sample, or None (``status`` says what is missing)."""
        if not self._fixes or not self._imu:
            return None
        v = self.values
        fix, last = self._fixes[-1], self._imu[-1]
        if last.t < fix.t - 1e-6:
            return None
        t_level = float(v["init.levelling_time"])
        span = last.t - self._imu[0].t
        if span < t_level - 1.5 * self._interval():
            self.status = f"levelling: {span:.1f} of {t_level:.1f} s"
            return None
        heading = self._heading(last)
        if heading is None:
            return None
        yaw, heading_sigma, source = heading  # ENU yaw of the body at the last sample, rad
        level = self._level(fix, last, yaw)
        if level is None:
            return None
        C_b_e, C_level_e, tilt_sigma, how = level
        velocity = self._velocity()
        if velocity is None:
            self.status = (
                "waiting for GNSS fixes: the vessel is not at rest and its velocity is not known yet"
            )
            return None
        v_e = C_n_e(fix.lat_rad, fix.lon_rad) @ velocity[0]
        return self._solution(
            C_b_e, C_level_e, v_e, fix, last.t, heading_sigma, tilt_sigma, velocity[1], source, how
        )

    def _interval(self) -> float:
        t = [s.t for s in list(self._imu)[-20:]]
        return float(np.median(np.diff(t))) if len(t) > 1 else 0.01

    def _heading(self, last: ImuSample) -> tuple[float, float, str] | None:
        """ENU yaw of the body at the last sample, its 1-sigma (rad), and its source; None: wait."""
        v = self.values
        heading = float(v["initial_heading"])
        if not math.isnan(heading):
            # The heading at the alignment epoch (after the levelling window), as given.
            sigma = math.radians(float(v["init.heading_sigma"]))
            return math.pi / 2.0 - math.radians(heading), sigma, "initial_heading"
        if last.orientation_xyzw is not None and v["init.use_imu_orientation"]:
            C_b_n = quat_to_dcm(last.orientation_xyzw)  # the driver's orientation of the body in ENU
            sigma = math.radians(float(v["init.imu_heading_sigma"]))
            return math.atan2(C_b_n[1, 0], C_b_n[0, 0]), sigma, "IMU orientation"
        max_sigma = math.radians(float(v["init.max_heading_sigma"]))
        crab = math.radians(float(v["init.course_sigma"]))
        fit = self.fit
        if fit is not None and fit.moving and fit.consistent:
            sigma = math.hypot(fit.heading_sigma, crab)
            if sigma <= max_sigma:
                return fit.heading, sigma, f"GNSS track at {fit.mean_speed[0]:.2f} m/s over {fit.span:.0f} s"
        fallback = self._straight_course()
        if fallback is not None:
            return fallback
        if fit is None:
            self.status = "waiting for heading: collecting GNSS fixes for the track"
        elif not fit.moving:
            self.status = (
                f"waiting for heading: not moving (mean GNSS speed {fit.mean_speed[0]:.2f} +- "
                f"{fit.mean_speed[1]:.2f} m/s over {fit.span:.0f} s); set initial_heading, or get under way: "
                "the GNSS track gives the "
                "heading at any speed"
            )
        elif not fit.consistent:
            self.status = (
                f"waiting for heading: the GNSS track does not fit a vessel moving along its bow "
                f"(chi2 {fit.chi2:.0f} for {fit.dof}; crabbing, or fixes in error)"
            )
        else:
            self.status = (
                f"waiting for heading: GNSS track heading +- "
                f"{math.degrees(math.hypot(fit.heading_sigma, crab)):.1f} deg at {fit.speed:.2f} m/s over "
                f"{fit.span:.0f} s (init.max_heading_sigma {math.degrees(max_sigma):.1f} deg)"
            )
        return None

    def _straight_course(self) -> tuple[float, float, str] | None:
        """Fallback: course over ground of a straight run faster than ``init.min_speed``."""
        v = self.values
        fixes = list(self._fixes)
        course = gnss_course(fixes, self._sigma_pos())
        window = float(v["init.course_window"])
        if (
            course is None
            or course[0] < float(v["init.min_speed"])
            or fixes[-1].t - fixes[0].t < 0.9 * window
        ):
            return None
        first = next((p for p in self._points if p.t >= fixes[0].t - 1e-6), None)
        if first is None:
            return None
        turned = abs(math.atan2((self.tracker.e / first.e).imag, (self.tracker.e / first.e).real))
        speed, sigma_vel, course_rad = course
        sigma = math.hypot(sigma_vel / speed, math.radians(float(v["init.course_sigma"])))
        if turned > math.radians(3.0) or sigma > math.radians(float(v["init.max_heading_sigma"])):
            return None
        return math.pi / 2.0 - course_rad, sigma, f"GNSS course at {speed:.1f} m/s"

    def _level(self, fix: GnssFix, last: ImuSample, yaw: float) -> tuple[NDArray, NDArray, float, str] | None:
        """Attitude at the last sample with the given ENU yaw, the levelling attitude, tilt sigma, how."""
        tilt0 = math.radians(float(self.values["init.tilt_sigma"]))
        C_n = C_n_e(fix.lat_rad, fix.lon_rad)
        options: list[tuple[float, NDArray, NDArray, str]] = []
        for still in self._stills:
            options.append(self._carried(still, fix, last, yaw, tilt0))
        moving = self._level_in_motion(yaw, tilt0)
        if moving is not None:
            sigma, roll, pitch, how = moving
            C_b_e = C_n @ euler_to_dcm(roll, pitch, yaw)
            options.append((sigma, C_b_e, C_b_e, how))
        if not options:
            lw = self._last_window
            change = f" ({lw.change:.2f} m/s^2 change of acceleration)" if lw is not None else ""
            self.status = (
                f"levelling: the vessel accelerates{change}; waiting for a steady window or GNSS fixes"
            )
            return None
        sigma, C_b_e, C_level_e, how = min(options, key=lambda o: o[0])
        return C_b_e, C_level_e, sigma, how

    def _carried(
        self, still: _Still, fix: GnssFix, last: ImuSample, yaw: float, tilt0: float
    ) -> tuple[float, NDArray, NDArray, str]:
        """A still window's level carried with the gyros to the last sample: (sigma, C_b_e, C_level_e, how).

        ``C_b_e = R_earth(T) C_n_e(then) Rz(psi0) C_level_n C_b_now^b_then`` with ``psi0`` such that
        the heading is ``yaw``, the body rotation from the gyro-integrated attitudes.
        """
        T = last.t - still.t
        C_n = C_n_e(fix.lat_rad, fix.lon_rad)
        C_L_e = C_n_e(still.fix.lat_rad, still.fix.lon_rad)
        C_b_L = still.C_level_n @ _quat_dcm(still.q).T @ _quat_dcm(self._q)
        psi0 = 0.0
        for _ in range(3):
            C_b_e = earth_rotation(T) @ C_L_e @ euler_to_dcm(0.0, 0.0, psi0) @ C_b_L
            C_b_n = C_n.T @ C_b_e
            psi0 += yaw - math.atan2(C_b_n[1, 0], C_b_n[0, 0])
        C_b_e = earth_rotation(T) @ C_L_e @ euler_to_dcm(0.0, 0.0, psi0) @ C_b_L
        C_level_e = C_L_e @ euler_to_dcm(0.0, 0.0, psi0) @ still.C_level_n
        sigma = math.hypot(tilt0, self.noise.gyroscope_bias_sigma * T)
        # The window passed the IMU's check, which cannot see a steady acceleration: unless the
        # track shows the vessel at rest then, the level is as uncertain as the track's
        # acceleration over the window.
        fit = self.fit
        if fit is not None:
            v, sv = fit.mean_speed_over(still.t - still.window.span - 5.0, still.t)
            if v > 3.0 * sv:
                _, sa = fit.accel_over(still.t - still.window.span, still.t)
                sigma = math.hypot(sigma, sa / 9.8)
        how = "levelled at rest" if T < 1.0 else f"levelled {T:.0f} s before, carried by the gyros"
        return sigma, C_b_e, C_level_e, how

    def _level_in_motion(self, yaw: float, tilt0: float) -> tuple[float, float, float, str] | None:
        """Level the last window with the GNSS track's kinematic acceleration removed.

        Returns ``(tilt sigma, roll, pitch, how)`` or None without a track fit.
        """
        fit = self.fit
        if fit is None:
            return None
        window = self._window(float(self.values["init.levelling_time"]))
        if len(window) < 6:
            return None
        t = np.array([s.t for s in window])
        w = np.array([s.w_ib_b for s in window])
        u_dot, sigma_u_dot = fit.mean_accel(float(t[0]))
        u = fit.speed_at(t)
        moving = fit.moving
        if not moving:
            u, u_dot, sigma_u_dot = np.zeros_like(t), 0.0, 0.0
        # Vessel moving along its bow at speed u(t): a_b = dv_b/dt + w x v_b, v_b = [u, 0, 0]
        # (the window's mean acceleration along the bow: levelling averages over the window).
        a = np.stack([np.full_like(t, u_dot), u * w[:, 2], -u * w[:, 1]], axis=1)
        lw = level_window(
            t,
            np.array([s.f_ib_b for s in window]),
            w,
            self.noise.accelerometer_noise_density,
            self.noise.gyroscope_bias_sigma,
            a,
        )
        g = 9.8
        rate = float(np.mean(np.abs(w[:, 2])))
        sigma = math.sqrt(
            tilt0**2
            + (sigma_u_dot / g) ** 2
            + (fit.speed_sigma * rate / g) ** 2
            + (max(lw.change - lw.threshold, 0.0) / g) ** 2
            + (lw.threshold / g) ** 2
        )
        how = "levelled in motion from the GNSS track" if moving else "levelled (GNSS: at rest)"
        return sigma, lw.roll, lw.pitch, how

    def _velocity(self) -> tuple[NDArray, float] | None:
        """ENU velocity at the last fix and its 1-sigma per axis (m/s), or None (unknown yet)."""
        v = self.values
        sigma0 = float(v["init.velocity_sigma"])
        lw = self._last_window
        still = lw is not None and lw.still
        fit = self.fit
        if fit is not None:
            vel = fit.velocity_enu
            P = fit.velocity_cov
            try:
                d2 = float(vel @ np.linalg.solve(P + sigma0**2 * np.eye(2), vel))
            except np.linalg.LinAlgError:
                d2 = math.inf
            if still and not fit.moving and d2 < 9.21:  # chi2(2) 99 %: the track agrees with rest
                return np.zeros(3), sigma0
            sigma = math.sqrt(float(np.max(np.linalg.eigvalsh(P))))
            return np.array([vel[0], vel[1], 0.0]), math.hypot(sigma, 0.02)
        if still:
            return np.zeros(3), sigma0
        return None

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
        level: str,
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
            level,
        )
