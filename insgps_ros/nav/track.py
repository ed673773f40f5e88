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
        # q <- q (x) (1, a): first-order quaternion update, then normalised.
        w, x, y, z = (
            w - x * ax - y * ay - z * az,
            x + w * ax + y * az - z * ay,
            y + w * ay + z * ax - x * az,
            z + w * az + x * ay - y * ax,
        )
        n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        self.q = (w * n, x * n, y * n, z * n)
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
