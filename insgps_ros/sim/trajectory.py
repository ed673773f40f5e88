"""Truth trajectories of a vessel and their ideal IMU output.

A motion profile gives the surge and sway accelerations (rates of change of
the horizontal body-frame velocity, m/s^2) and the yaw rate (rad/s) as
smooth pulses, as in the paper's scenarios, plus wave-induced roll, pitch and
heave as sums of sinusoids. From it :func:`make_trajectory` builds a
consistent truth in ECEF: position by trapezoidal integration of the ECEF
velocity (the same rule as the mechanisation), attitude ``C_b_e = C_n_e C_b_n``.
:func:`ideal_imu` inverts the mechanisation along that truth, so that
integrating the ideal IMU reproduces the truth to rounding error.

Frames: body FLU, local ENU, yaw counter-clockwise from East (REP-103).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from insgps_ros.nav.earth import C_n_e, ecef_to_geodetic, geodetic_to_ecef, radii_of_curvature
from insgps_ros.nav.rotation import euler_to_dcm
from insgps_ros.nav.strapdown import NavState, inverse_mechanise


@dataclass(frozen=True)
class Pulse:
    """A smooth pulse of body-frame acceleration and/or yaw rate.

    The value ramps up with a raised cosine over ``ramp`` seconds after
    ``start``, holds, and ramps down over ``ramp`` seconds before ``end``.

    Attributes
    ----------
    start, end : float
        Pulse limits, s from the start of the run.
    surge_accel, sway_accel : float
        Body-x (forward) and body-y (left) acceleration, m/s^2.
    yaw_rate : float
        Rate of change of the heading, rad/s (positive turns left).
    ramp : float
        Rise and fall time, s.
    """

    start: float
    end: float
    surge_accel: float = 0.0
    sway_accel: float = 0.0
    yaw_rate: float = 0.0
    ramp: float = 1.0

    def shape(self, t: NDArray) -> NDArray:
        """Unit pulse shape in [0, 1] at times ``t`` (s)."""
        ramp = max(min(self.ramp, 0.5 * (self.end - self.start)), 1e-9)
        up = np.clip((t - self.start) / ramp, 0.0, 1.0)
        down = np.clip((self.end - t) / ramp, 0.0, 1.0)
        return 0.5 * (1.0 - np.cos(np.pi * np.minimum(up, down)))


@dataclass(frozen=True)
class Wave:
    """One sinusoidal wave component of the vessel's motion.

    Attributes
    ----------
    period : float
        Encounter period, s.
    roll, pitch : float
        Amplitudes, rad.
    heave : float
        Amplitude, m (positive up).
    phase : float
        Phase, rad; roll lags heave by a quarter period, pitch by a half.
    """

    period: float
    roll: float = 0.0
    pitch: float = 0.0
    heave: float = 0.0
    phase: float = 0.0


@dataclass(frozen=True)
class MotionProfile:
    """Everything that defines a truth trajectory.

    Attributes
    ----------
    duration : float
        Length of the run, s.
    rate : float
        Sample rate of the truth and of the IMU, Hz.
    lat, lon, alt : float
        Start position: geodetic latitude and longitude (rad), ellipsoidal height (m).
    heading : float
        Initial yaw, rad (ENU, counter-clockwise from East).
    speed : float
        Initial surge speed, m/s.
    pulses : tuple of Pulse
        Manoeuvres.
    waves : tuple of Wave
        Wave-induced motion.
    current : tuple of float
        Water current (east, north), m/s: the vessel's velocity over ground is its
        velocity through the water (surge and sway, along and across its keel) plus this.
    """

    duration: float
    rate: float
    lat: float
    lon: float
    alt: float = 0.0
    heading: float = 0.0
    speed: float = 0.0
    pulses: tuple[Pulse, ...] = ()
    waves: tuple[Wave, ...] = field(default_factory=tuple)
    current: tuple[float, float] = (0.0, 0.0)


@dataclass
class Truth:
    """Truth trajectory of the IMU origin, sampled at the IMU rate.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Times, s (``t[0] = 0``).
    r_e, v_e : ndarray, shape (N, 3)
        ECEF position (m) and velocity (m/s).
    C_b_e : ndarray, shape (N, 3, 3)
        Attitude, body FLU to ECEF.
    lat, lon, alt : ndarray, shape (N,)
        Geodetic position, rad, rad, m.
    rpy : ndarray, shape (N, 3)
        Roll, pitch, yaw relative to the local ENU frame, rad.
    """

    t: NDArray
    r_e: NDArray
    v_e: NDArray
    C_b_e: NDArray
    lat: NDArray
    lon: NDArray
    alt: NDArray
    rpy: NDArray

    def state(self, k: int) -> NavState:
        """The truth at sample ``k`` as a :class:`NavState`."""
        return NavState(float(self.t[k]), self.r_e[k].copy(), self.v_e[k].copy(), self.C_b_e[k].copy())


def _cumtrapz(y: NDArray, dt: float) -> NDArray:
    """Cumulative trapezoidal integral along axis 0, starting at zero."""
    out = np.zeros_like(y)
    out[1:] = np.cumsum(0.5 * dt * (y[1:] + y[:-1]), axis=0)
    return out


def _waves(profile: MotionProfile, t: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Roll, pitch (rad), heave (m) and heave rate (m/s) of the wave components."""
    roll, pitch, heave, heave_rate = (np.zeros_like(t) for _ in range(4))
    for w in profile.waves:
        omega = 2.0 * np.pi / w.period
        arg = omega * t + w.phase
        heave += w.heave * np.sin(arg)
        heave_rate += w.heave * omega * np.cos(arg)
        roll += w.roll * np.sin(arg - 0.5 * np.pi)
        pitch += w.pitch * np.sin(arg - np.pi)
    return roll, pitch, heave, heave_rate


def make_trajectory(profile: MotionProfile) -> Truth:
    """Build the truth trajectory of a motion profile.

    Parameters
    ----------
    profile : MotionProfile

    Returns
    -------
    Truth
    """
    dt = 1.0 / profile.rate
    t = np.arange(round(profile.duration * profile.rate) + 1) * dt
    a_surge, a_sway, yaw_rate = (np.zeros_like(t) for _ in range(3))
    for p in profile.pulses:
        s = p.shape(t)
        a_surge += p.surge_accel * s
        a_sway += p.sway_accel * s
        yaw_rate += p.yaw_rate * s
    yaw = profile.heading + _cumtrapz(yaw_rate, dt)
    u = profile.speed + _cumtrapz(a_surge, dt)
    v = _cumtrapz(a_sway, dt)
    roll, pitch, heave, heave_rate = _waves(profile, t)
    cy, sy = np.cos(yaw), np.sin(yaw)
    c_e, c_n = profile.current
    v_n = np.stack([cy * u - sy * v + c_e, sy * u + cy * v + c_n, heave_rate], axis=-1)

    # Geodetic position for the ENU -> ECEF rotation of the velocity (first pass).
    R_N, R_E = radii_of_curvature(profile.lat)
    lat = profile.lat + _cumtrapz(v_n[:, 1], dt) / (R_N + profile.alt)
    lon = profile.lon + _cumtrapz(v_n[:, 0], dt) / ((R_E + profile.alt) * np.cos(lat))
    v_e = (C_n_e(lat, lon) @ v_n[..., None])[..., 0]
    # ECEF position by the mechanisation's own (trapezoidal) rule.
    r_e = geodetic_to_ecef(profile.lat, profile.lon, profile.alt + heave[0]) + _cumtrapz(v_e, dt)
    lat, lon, alt = ecef_to_geodetic(r_e)
    C_b_n = euler_to_dcm(roll, pitch, yaw)
    C_b_e = C_n_e(lat, lon) @ C_b_n
    rpy = np.stack([roll, pitch, (yaw + np.pi) % (2.0 * np.pi) - np.pi], axis=-1)
    return Truth(t, r_e, v_e, C_b_e, lat, lon, alt, rpy)


def ideal_imu(truth: Truth) -> tuple[NDArray, NDArray, NDArray]:
    """Error-free IMU output along a truth trajectory.

    Returns
    -------
    t : ndarray, shape (N - 1,)
        Sample times ``truth.t[1:]``, s.
    f_ib_b : ndarray, shape (N - 1, 3)
        Mean specific force over each interval, body FLU, m/s^2.
    w_ib_b : ndarray, shape (N - 1, 3)
        Mean angular rate over each interval (Earth and transport rate included), rad/s.
    """
    f_ib_b, w_ib_b = inverse_mechanise(truth.t, truth.r_e, truth.v_e, truth.C_b_e)
    return truth.t[1:], f_ib_b, w_ib_b
