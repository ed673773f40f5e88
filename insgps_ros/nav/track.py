"""Heading from the GNSS track at any speed: alignment in motion without a heading sensor.

A vessel moves along its bow: its velocity over ground points where its body
x axis points, up to a crab angle (drift in a current or a wind; 1-sigma
``init.course_sigma``). The gyros give the body's heading ``yaw_L(t)`` in a
frame ``L`` whose heading offset ``psi0`` to ENU is unknown (:class:`YawTracker`).
With ``s(t)`` the speed along the bow, the antenna's horizontal track
(complex ``E + iN``, yaw counter-clockwise from East, REP-103) is::

    p(t) = p0 + integral s(tau) exp(i (psi0 + yaw_L(tau))) dtau

Over a window, let the speed change linearly and the tracked heading drift at a
constant rate ``beta`` (gyro bias, the Earth's rotation): to first order
``s(tau) exp(i (psi0 + beta (tau - t_m))) = w0 + w1 (tau - t_m)`` with complex
``w0 = s0 exp(i psi0)`` and ``w1 = exp(i psi0) (s1 + i s0 beta)``, so::

    p(t_k) = p0 + w0 D0(t_k) + w1 D1(t_k)
    D0(t) = integral exp(i yaw_L),   D1(t) = integral (tau - t_m) exp(i yaw_L)

is linear in ``(p0, w0, w1)``: six real unknowns, weighted least squares over
the fixes of a window (:func:`fit_track`). The velocity at ``t`` is
``v(t) = exp(i yaw_L(t)) (w0 + w1 (t - t_m))`` and the heading
``psi(t) = yaw_L(t) + arg(w0 + w1 (t - t_m))``; with ``c = w0`` at
``t = t_m`` and ``Sigma_c`` its 2x2 covariance, the heading variance is
``n^T Sigma_c n / |c|^2`` (``n`` the unit vector across ``c``). A turn bends
``D0`` and ``D1`` and the fit uses it (turns included); a drifting gyro bends
them the other way and ``w1`` takes it up; at rest ``|c|`` is within its noise
and there is no heading. This is the course-over-ground alignment generalised
to any path, not only straight runs; speed enters only through the noise, so
it works from walking speed up (at 0.4 m/s with 1 m fixes the heading is
known to a few degrees after about 40 s).

The tracker is a complementary filter (an AHRS without heading reference):
gyro integration of ``C_b_L`` with the tilt pulled towards the measured
specific force with time constant ``tilt_time``, so gyro drift cannot tip its
vertical over long waits; its tilt errors reach ``yaw_L`` only at second order.
It runs on plain floats, a few microseconds per IMU sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from insgps_ros.nav.rotation import quat_mul_small


class YawTracker:
    """Heading of the body in an inertially fixed level frame, and the integrals of the track model.

    Parameters
    ----------
    tilt_time : float
        Time constant of the tilt correction from the accelerometers, s.
    earth_rate_up : float
        ``omega_ie sin(lat)``, rad/s (settable later, once a fix gives the latitude).

    Attributes
    ----------
    t : float
        Time of the last sample, s (NaN before the first).
    q : tuple of float
        ``C_b_L`` as a quaternion ``(w, x, y, z)``.
    e : complex
        ``exp(i yaw_L)``: horizontal direction of the body x axis in ``L``.
    d0, d1 : complex
        ``D0(t)``, s, and ``D1(t)`` with ``t_m`` = :attr:`t0`, s^2.
    t0 : float
        Time of the first sample, s (the reference of ``D1``).
    """

    def __init__(self, tilt_time: float = 5.0, earth_rate_up: float = 0.0) -> None:
        self.tilt_gain = 1.0 / tilt_time
        #: Vertical component of the Earth's rate, rad/s (``omega_ie sin(lat)``): taken out of the
        #: rates so that ``L`` keeps its heading relative to North (it turns with the Earth).
        self.earth_rate_up = earth_rate_up
        self.t = math.nan
        self.t0 = math.nan
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.e = 1.0 + 0.0j
        self.d0 = 0.0j
        self.d1 = 0.0j

    @property
    def started(self) -> bool:
        """True after the first sample."""
        return not math.isnan(self.t)

    def start(self, t: float, roll: float, pitch: float) -> None:
        """Start at ``t`` with the given roll and pitch (rad) and yaw 0."""
        cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
        cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
        self.q = (cr * cp, sr * cp, cr * sp, -sr * sp)  # Rz(0) Ry(pitch) Rx(roll)
        self.t = self.t0 = t
        self.e = self._heading()
        self.d0 = self.d1 = 0.0j

    def _heading(self) -> complex:
        w, x, y, z = self.q
        c = complex(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z))
        a = abs(c)
        return c / a if a > 1e-9 else self.e

    def update(self, t: float, f_b: tuple[float, float, float], w_b: tuple[float, float, float]) -> None:
        """One IMU sample at ``t``: specific force (m/s^2) and rate (rad/s), body FLU, interval means.

        The first sample starts the tracker levelled on its specific force.
        """
        fx, fy, fz = f_b
        if not self.started:
            self.start(t, math.atan2(fy, fz), math.atan2(-fx, math.hypot(fy, fz)))
            return
        dt = t - self.t
        if dt <= 0.0:
            return
        w, x, y, z = self.q
        wx, wy, wz = w_b
        # Estimated up in the body frame: the third row of C_b_L.
        ux, uy, uz = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)
        er = self.earth_rate_up
        wx, wy, wz = wx - er * ux, wy - er * uy, wz - er * uz
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        if 0.8 * 9.81 < fn < 1.2 * 9.81:
            # Tilt correction: rotate the estimated up (body frame) towards the measured specific force,
            # omega_c = k (f/|f| x u_b), so that u_b' = u_b x omega = k (f/|f| - (u.f/|f|) u).
            k = self.tilt_gain / fn
            wx += k * (fy * uz - fz * uy)
            wy += k * (fz * ux - fx * uz)
            wz += k * (fx * uy - fy * ux)
        h = 0.5 * dt
        ax, ay, az = wx * h, wy * h, wz * h
        self.q = quat_mul_small(self.q, ax, ay, az)  # first-order quaternion update, normalised
        e_prev, t_prev = self.e, self.t
        self.e = e = self._heading()
        self.t = t
        self.d0 += 0.5 * dt * (e_prev + e)
        self.d1 += 0.5 * dt * ((t_prev - self.t0) * e_prev + (t - self.t0) * e)

    def point(self, t: float, p_enu: tuple[float, float], var_h: float) -> TrackPoint:
        """The track point of a fix stamped ``t`` (at or just before the last sample).

        Parameters
        ----------
        t : float
            Fix stamp, s.
        p_enu : (float, float)
            Antenna East and North in a local frame, m.
        var_h : float
            Horizontal variance of the fix per axis, m^2.
        """
        back = self.t - t  # below one IMU interval: the integrals moved back along the last direction
        d0 = self.d0 - self.e * back
        d1 = self.d1 - (self.t - self.t0) * self.e * back
        return TrackPoint(t, complex(p_enu[0], p_enu[1]), var_h, d0, d1, self.e, self.t0)


@dataclass(frozen=True)
class TrackPoint:
    """A fix with the tracker's integrals at its stamp.

    Attributes
    ----------
    t : float
        Stamp, s.
    p : complex
        Antenna position ``E + iN``, m (any fixed local origin).
    var : float
        Horizontal variance per axis, m^2.
    d0, d1 : complex
        ``D0`` (s) and ``D1`` (s^2, about the tracker's ``t0``) at ``t``.
    e : complex
        ``exp(i yaw_L(t))``.
    t0 : float
        The tracker's reference time of ``D1``, s.
    """

    t: float
    p: complex
    var: float
    d0: complex
    d1: complex
    e: complex
    t0: float


@dataclass(frozen=True)
class TrackFit:
    """Least-squares fit of the track model over a window, at its last point.

    Attributes
    ----------
    t : float
        Epoch of the solution (the last point), s.
    c : complex
        ``w0 + w1 (t - t_m)`` at ``t``: speed times ``exp(i psi0)``, m/s.
    w1 : complex
        Rate of change of ``c``, m/s^2.
    cov : ndarray, shape (6, 6)
        Covariance of ``[p, c, w1]`` (real and imaginary parts), inflated by the
        residuals when they exceed the fixes' noise.
    chi2 : float
        Weighted residual sum of squares (with the fixes' stated variances).
    dof : int
        Degrees of freedom, ``2 N - 6``.
    e : complex
        ``exp(i yaw_L(t))``.
    n : int
        Number of fixes.
    span : float
        Time spanned, s.
    """

    t: float
    c: complex
    w1: complex
    cov: NDArray
    chi2: float
    dof: int
    e: complex
    n: int
    span: float

    @property
    def speed(self) -> float:
        """Speed over ground at :attr:`t`, m/s."""
        return abs(self.c)

    @property
    def speed_sigma(self) -> float:
        """1-sigma of the speed (the larger axis of ``c``), m/s."""
        return math.sqrt(float(np.max(np.linalg.eigvalsh(self.cov[2:4, 2:4]))))

    @property
    def heading(self) -> float:
        """Heading of the body x axis at :attr:`t`: ENU yaw, counter-clockwise from East, rad."""
        return math.atan2((self.e * self.c).imag, (self.e * self.c).real)

    @property
    def heading_sigma(self) -> float:
        """1-sigma of :attr:`heading` from the fit (crab angle not included), rad."""
        a = abs(self.c)
        if a == 0.0:
            return math.inf
        n = np.array([-self.c.imag, self.c.real]) / a
        return math.sqrt(float(n @ self.cov[2:4, 2:4] @ n)) / a

    @property
    def velocity_enu(self) -> NDArray:
        """Horizontal velocity (East, North) at :attr:`t`, m/s."""
        v = self.e * self.c
        return np.array([v.real, v.imag])

    @property
    def velocity_cov(self) -> NDArray:
        """2x2 covariance of :attr:`velocity_enu`, m^2/s^2."""
        R = np.array([[self.e.real, -self.e.imag], [self.e.imag, self.e.real]])
        return R @ self.cov[2:4, 2:4] @ R.T

    def speed_at(self, dt: float) -> tuple[float, float]:
        """Speed along the bow ``dt`` s from :attr:`t` (negative: before), and its 1-sigma, m/s.

        The model's speed ``Re(conj(c_hat) (c + w1 dt))``, ``c_hat`` the direction of :attr:`c`.
        """
        a = abs(self.c)
        if a == 0.0:
            return 0.0, math.inf
        u = np.array([self.c.real, self.c.imag]) / a
        j = np.concatenate([u, dt * u])
        value = float(j @ np.array([self.c.real, self.c.imag, self.w1.real, self.w1.imag]))
        return value, math.sqrt(float(j @ self.cov[2:6, 2:6] @ j))

    @property
    def moving_throughout(self) -> bool:
        """True if the model's speed is positive beyond 3 sigma at both ends of the window.

        A window with the vessel at rest in part does not follow the model (the
        speed there is zero, not on the model's line): the fixes at rest would
        seem to tell the direction.
        """
        for dt in (0.0, -self.span):
            v, sigma = self.speed_at(dt)
            if not v > 3.0 * sigma:
                return False
        return True

    @property
    def consistent(self) -> bool:
        """True if the residuals pass the chi-square test at 99.9 % (the model holds over the window)."""
        from scipy.stats import chi2

        return self.dof <= 0 or self.chi2 <= float(chi2.ppf(0.999, self.dof))

    @property
    def along_accel(self) -> tuple[float, float]:
        """Rate of change of the speed along the bow at :attr:`t` and its 1-sigma, m/s^2."""
        a = abs(self.c)
        if a == 0.0:
            return 0.0, math.inf
        u = np.array([self.c.real, self.c.imag]) / a
        return float(u @ np.array([self.w1.real, self.w1.imag])), math.sqrt(float(u @ self.cov[4:6, 4:6] @ u))


def fit_track(points: list[TrackPoint], beta_sigma: float = math.inf) -> TrackFit | None:
    """Fit ``p(t_k) = p0 + w0 D0(t_k) + w1 D1(t_k)`` over ``points``, solved at the last one.

    The integrals are taken about the last point's stamp ``t_m``, so ``w0``
    is the velocity term ``c`` there. Weights are the fixes' variances; when
    the weighted residuals exceed their expectation (the model does not hold
    over the window: a speed that changes in steps, a fix error that wanders)
    the covariance is scaled up by ``chi2 / dof``.

    A bound on the drift of the tracked heading (the gyro bias) enters as a
    prior on the part of ``w1`` across ``c`` (``s0 beta``): ``0 +- |c| beta_sigma``,
    added in a second pass once the first gives the direction of ``c``.

    Parameters
    ----------
    points : list of TrackPoint
        In time order; at least 5.
    beta_sigma : float
        1-sigma of the drift rate of the tracked heading, rad/s (inf: none).

    Returns
    -------
    TrackFit or None
        None with fewer than 5 points or no time spanned.
    """
    n = len(points)
    if n < 5 or points[-1].t - points[0].t <= 0.0:
        return None
    last = points[-1]
    t_m = last.t
    d0 = np.array([p.d0 - last.d0 for p in points])
    # D1 about t_m: D1 is accumulated about the tracker's t0, so D1_m = D1 - (t_m - t0) D0.
    d1 = np.array([p.d1 - last.d1 for p in points]) - (t_m - last.t0) * d0
    z = np.array([p.p for p in points])
    w = 1.0 / np.sqrt(np.array([p.var for p in points]))
    A = np.zeros((2 * n, 6))
    A[0::2, 0], A[1::2, 1] = 1.0, 1.0
    for col, d in ((2, d0), (4, d1)):
        A[0::2, col], A[0::2, col + 1] = d.real, -d.imag
        A[1::2, col], A[1::2, col + 1] = d.imag, d.real
    b = np.empty(2 * n)
    b[0::2], b[1::2] = z.real, z.imag
    ww = np.repeat(w, 2)
    Aw, bw = A * ww[:, None], b * ww
    N = Aw.T @ Aw
    try:
        cov = np.linalg.inv(N)
    except np.linalg.LinAlgError:
        return None
    theta = cov @ (Aw.T @ bw)
    c = complex(theta[2], theta[3])
    if math.isfinite(beta_sigma) and abs(c) > 0.0:
        # Prior row: (i c / |c|) . w1 = 0 with 1-sigma |c| beta_sigma.
        nrm = np.zeros(6)
        nrm[4:6] = np.array([-c.imag, c.real]) / (abs(c) * abs(c) * max(beta_sigma, 1e-12))
        N = N + np.outer(nrm, nrm)
        cov = np.linalg.inv(N)
        theta = cov @ (Aw.T @ bw)
    r = bw - Aw @ theta
    chi2 = float(r @ r)
    dof = 2 * n - 6
    if dof > 0:
        cov = cov * max(1.0, chi2 / dof)
    return TrackFit(
        t_m,
        complex(theta[2], theta[3]),
        complex(theta[4], theta[5]),
        cov,
        chi2,
        dof,
        last.e,
        n,
        last.t - points[0].t,
    )


@dataclass(frozen=True)
class HeadingFit:
    """The constrained track model fitted over a window, at its last point (:func:`fit_heading`).

    Attributes
    ----------
    t : float
        Epoch of the solution (the last point), s.
    heading : float
        ENU yaw of the body x axis at :attr:`t` (counter-clockwise from East), rad.
    heading_sigma : float
        Its 1-sigma from the fit (crab angle not included), rad.
    times, speeds : ndarray, shape (n,)
        Fix epochs (s) and the speed along the bow there (m/s).
    speed_cov : ndarray, shape (n, n)
        Covariance of :attr:`speeds`, m^2/s^2.
    drift : float
        Drift rate of the tracked heading (gyro bias), rad/s.
    chi2 : float
        Weighted residual sum of squares of the fixes.
    dof : int
        Degrees of freedom of the fixes' residuals.
    e : complex
        ``exp(i yaw_L(t))`` of the tracker.
    cov_heading_speed : float
        Covariance of the heading and the last speed, rad m/s.
    """

    t: float
    heading: float
    heading_sigma: float
    times: NDArray
    speeds: NDArray
    speed_cov: NDArray
    drift: float
    chi2: float
    dof: int
    e: complex
    cov_heading_speed: float

    @property
    def n(self) -> int:
        """Number of fixes."""
        return len(self.times)

    @property
    def span(self) -> float:
        """Time spanned, s."""
        return float(self.times[-1] - self.times[0])

    @property
    def speed(self) -> float:
        """Speed along the bow at :attr:`t`, m/s."""
        return float(self.speeds[-1])

    @property
    def speed_sigma(self) -> float:
        """1-sigma of :attr:`speed`, m/s."""
        return math.sqrt(float(self.speed_cov[-1, -1]))

    @property
    def mean_speed(self) -> tuple[float, float]:
        """Mean speed over the window and its 1-sigma, m/s."""
        g = np.zeros(self.n)
        dt = np.diff(self.times)
        g[:-1] += 0.5 * dt
        g[1:] += 0.5 * dt
        g /= self.span
        return float(g @ self.speeds), math.sqrt(max(float(g @ self.speed_cov @ g), 0.0))

    @property
    def moving(self) -> bool:
        """True if the mean speed over the window is positive beyond 3 sigma."""
        v, sigma = self.mean_speed
        return v > 3.0 * sigma

    @property
    def velocity_enu(self) -> NDArray:
        """Horizontal velocity (East, North) at :attr:`t`, m/s."""
        return self.speed * np.array([math.cos(self.heading), math.sin(self.heading)])

    @property
    def velocity_cov(self) -> NDArray:
        """2x2 covariance of :attr:`velocity_enu` (speed along, heading across), m^2/s^2."""
        u = np.array([math.cos(self.heading), math.sin(self.heading)])
        n = np.array([-u[1], u[0]])
        s = self.speed
        return (
            self.speed_cov[-1, -1] * np.outer(u, u)
            + (s * self.heading_sigma) ** 2 * np.outer(n, n)
            + s * self.cov_heading_speed * (np.outer(u, n) + np.outer(n, u))
        )

    def speed_at(self, t: float | NDArray) -> NDArray:
        """Speed along the bow at ``t`` (s), linear between the fixes, m/s."""
        return np.interp(t, self.times, self.speeds)

    def mean_speed_over(self, t0: float, t1: float) -> tuple[float, float]:
        """Mean speed along the bow over ``[t0, t1]`` (clipped to the window) and its 1-sigma, m/s."""
        t0, t1 = max(t0, float(self.times[0])), min(t1, float(self.times[-1]))
        if t1 <= t0:
            return float(self.speed_at(t1)), math.inf
        grid = np.linspace(t0, t1, 21)
        idx = np.arange(self.n, dtype=float)
        g = np.zeros(self.n)
        for w in np.interp(grid, self.times, idx):
            j = int(min(math.floor(w), self.n - 2))
            lam = w - j
            g[j] += 1.0 - lam
            g[j + 1] += lam
        g /= len(grid)
        return float(g @ self.speeds), math.sqrt(max(float(g @ self.speed_cov @ g), 0.0))

    def _weights(self, t: float) -> NDArray:
        """Weights of the speeds that interpolate the speed at ``t``."""
        w = float(np.interp(t, self.times, np.arange(self.n, dtype=float)))
        j = int(min(math.floor(w), self.n - 2))
        g = np.zeros(self.n)
        g[j] += 1.0 - (w - j)
        g[j + 1] += w - j
        return g

    def accel_over(self, t0: float, t1: float) -> tuple[float, float]:
        """Mean along-bow acceleration over ``[t0, t1]`` (clipped to the window) and its 1-sigma, m/s^2."""
        t0, t1 = max(t0, float(self.times[0])), min(t1, float(self.times[-1]))
        if t1 <= t0:
            return 0.0, math.inf
        g = (self._weights(t1) - self._weights(t0)) / (t1 - t0)
        return float(g @ self.speeds), math.sqrt(max(float(g @ self.speed_cov @ g), 0.0))

    def mean_accel(self, since: float) -> tuple[float, float]:
        """Mean along-bow acceleration from ``since`` to :attr:`t` and its 1-sigma, m/s^2."""
        return self.accel_over(since, self.t)

    @property
    def consistent(self) -> bool:
        """True if the fixes' residuals pass the chi-square test at 99.9 % (the model holds)."""
        from scipy.stats import chi2

        return self.dof <= 0 or self.chi2 <= float(chi2.ppf(0.999, self.dof))


def fit_heading(
    points: list[TrackPoint],
    beta_sigma: float = math.inf,
    accel_sigma: float = 0.3,
    max_points: int = 40,
) -> HeadingFit | None:
    """Fit the track with one heading offset for the whole window and a free speed profile.

    The model (module docstring) with the speed ``s_j`` at every fix, linear
    between fixes, one heading offset ``psi0`` and a constant drift ``beta`` of
    the tracked heading (about the last fix, ``t_m``)::

        p_k = p0 + sum_{j<k} exp(i psi0) (1 + i beta (tbar_j - t_m)) (s_j A_j + s_{j+1} B_j)
        A_j = integral_j (1 - lambda) exp(i yaw_L),  B_j = integral_j lambda exp(i yaw_L)

    (``lambda`` from 0 to 1 over segment ``j``; both from the tracker's ``D0``,
    ``D1``). Unlike the linear model of :func:`fit_track` every segment shares
    ``psi0``, and a vessel at rest has ``s = 0`` there (the fixes at rest tell
    nothing about the heading, and the fit knows it): starting from the
    quay, stopping, speeding up are in the model. Priors: speed changes
    ``s_{j+1} - s_j`` of ``0 +- accel_sigma dt``, and ``beta`` of
    ``0 +- beta_sigma``. Gauss-Newton from the linear fit's solution (forward
    motion: a vessel going astern is taken for one going ahead on the
    opposite heading). The covariance is scaled up by the residuals when they
    exceed the fixes' noise.

    Parameters
    ----------
    points : list of TrackPoint
        In time order; at least 5 (runs of consecutive fixes merged into their
        means down to ``max_points``; the last one kept).
    beta_sigma : float
        1-sigma of the drift of the tracked heading, rad/s.
    accel_sigma : float
        1-sigma of the along-bow acceleration, m/s^2.
    max_points : int
        Largest number of (merged) points used.

    Returns
    -------
    HeadingFit or None
        None with fewer than 5 points, or when the vessel does not move enough
        for the linear fit to give a direction.
    """
    if len(points) > max_points:
        points = _merge_points(points, math.ceil(len(points) / max_points))
    lin = fit_track(points, beta_sigma)
    if lin is None or abs(lin.c) == 0.0:
        return None
    n = len(points)
    last = points[-1]
    t = np.array([p.t for p in points])
    t_m = last.t
    dt = np.diff(t)
    dD0 = np.array([points[j + 1].d0 - points[j].d0 for j in range(n - 1)])
    dD1 = np.array([points[j + 1].d1 - points[j].d1 for j in range(n - 1)])
    # integral of lambda e over segment j: (integral (tau - t0) e - (t_j - t0) integral e) / dt_j
    B = (dD1 - (t[:-1] - last.t0) * dD0) / dt
    A = dD0 - B
    tbar = 0.5 * (t[:-1] + t[1:]) - t_m
    z = np.array([p.p for p in points])
    sig = np.sqrt(np.array([p.var for p in points]))
    # Initial guess from the linear fit: heading offset of c, speeds from the linear model.
    psi0 = math.atan2(lin.c.imag, lin.c.real)
    u = np.array([lin.c.real, lin.c.imag]) / abs(lin.c)
    s = (u[0] * lin.c.real + u[1] * lin.c.imag) + (u[0] * lin.w1.real + u[1] * lin.w1.imag) * (t - t_m)
    beta = 0.0
    p0 = complex(z[0])
    nu = n + 4  # p0 (2), psi0, beta, s_0..s_{n-1}
    n_prior = (n - 1) + (1 if math.isfinite(beta_sigma) else 0)
    cov = np.eye(nu)
    chi2 = math.inf
    lower = np.tri(n, n - 1, -1)  # lower[k, j] = 1 for j < k
    for _ in range(8):
        rot = complex(math.cos(psi0), math.sin(psi0))
        drift = 1.0 + 1j * beta * tbar
        seg_s = s[:-1] * A + s[1:] * B  # (n-1,) complex, without rot and drift
        seg = rot * drift * seg_s
        p = p0 + np.concatenate([[0.0], np.cumsum(seg)])
        # Jacobian of the complex positions: columns p0x, p0y, psi0, beta, s_j.
        Jc = np.zeros((n, nu), complex)
        Jc[:, 0] = 1.0
        Jc[:, 1] = 1j
        Jc[:, 2] = 1j * (p - p0)
        Jc[1:, 3] = np.cumsum(rot * 1j * tbar * seg_s)
        # p_k takes d seg_j / d s_j = rot drift A_j and d seg_j / d s_{j+1} = rot drift B_j for every j < k.
        Jc[:, 4 : 3 + n] += lower * (rot * drift * A)
        Jc[:, 5 : 4 + n] += lower * (rot * drift * B)
        r = (z - p) / sig
        J = np.zeros((2 * n + n_prior, nu))
        res = np.zeros(2 * n + n_prior)
        J[0 : 2 * n : 2] = Jc.real / sig[:, None]
        J[1 : 2 * n : 2] = Jc.imag / sig[:, None]
        res[0 : 2 * n : 2] = r.real
        res[1 : 2 * n : 2] = r.imag
        k = 2 * n
        rows = np.arange(n - 1)
        wa = 1.0 / (accel_sigma * dt)
        J[k + rows, 4 + rows] = -wa
        J[k + rows, 5 + rows] = wa
        res[k : k + n - 1] = -(s[1:] - s[:-1]) * wa
        if math.isfinite(beta_sigma):
            J[-1, 3] = 1.0 / max(beta_sigma, 1e-12)
            res[-1] = -beta / max(beta_sigma, 1e-12)
        N = J.T @ J
        try:
            cov = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            return None
        step = cov @ (J.T @ res)
        p0 += complex(step[0], step[1])
        psi0 += float(step[2])
        beta += float(step[3])
        s = s + step[4:]
        chi2 = float(res[: 2 * n] @ res[: 2 * n])
        if abs(step[2]) < 1e-7 and np.max(np.abs(step[4:])) < 1e-6:
            break
    dof = max(2 * n - nu + n_prior, 1)
    cov = cov * max(1.0, chi2 / max(2 * n - 4, 1))
    e = last.e
    heading = psi0 + math.atan2(e.imag, e.real)
    heading = math.atan2(math.sin(heading), math.cos(heading))
    return HeadingFit(
        t_m,
        heading,
        math.sqrt(float(cov[2, 2])),
        t,
        s,
        cov[4:, 4:],
        beta,
        chi2,
        max(2 * n - 4, 1) if dof > 0 else 1,
        e,
        float(cov[2, 4 + n - 1]),
    )


def _merge_points(points: list[TrackPoint], m: int) -> list[TrackPoint]:
    """Runs of ``m`` consecutive points merged into their means (variance / m), the last point kept alone.

    The model is nearly linear over a run (a second or two), so the mean
    position and the mean integrals make one point with the information of
    ``m`` (:func:`fit_heading` stays small at high fix rates).
    """
    last = points[-1]
    body = points[:-1]
    out = []
    for i in range(0, len(body), m):
        run = body[i : i + m]
        k = len(run)
        e = sum(p.e for p in run) / k
        out.append(
            TrackPoint(
                sum(p.t for p in run) / k,
                sum(p.p for p in run) / k,
                sum(p.var for p in run) / (k * k),
                sum(p.d0 for p in run) / k,
                sum(p.d1 for p in run) / k,
                e / abs(e) if abs(e) > 0.0 else run[-1].e,
                last.t0,
            )
        )
    out.append(last)
    return out
