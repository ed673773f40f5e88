"""Heading from the GNSS track (nav/track.py), levelling premise (nav/alignment.py), IMU-gap covariance."""

from __future__ import annotations

import cmath
import math
from collections.abc import Callable

import numpy as np
import pytest

from insgps_ros.nav.alignment import level, level_window
from insgps_ros.nav.error_model import DV, PSI, system_matrix_e
from insgps_ros.nav.imu_gaps import MotionHistory, gap_covariance
from insgps_ros.nav.rotation import rotvec_to_dcm
from insgps_ros.nav.track import TrackPoint, YawTracker, fit_heading, fit_track

G = 9.80665


def _track(
    speed: Callable[[float], float],
    yaw_rate: Callable[[float], float],
    psi0: float,
    t_end: float,
    sigma: float,
    seed: int,
    rate: float = 50.0,
    gyro_bias: float = 0.0,
) -> tuple[list[TrackPoint], float]:
    """A level vessel moving along its bow: tracker fed with its IMU, points with noisy fixes at 1 Hz.

    ``speed(t)`` m/s and ``yaw_rate(t)`` rad/s; the tracker's heading starts at 0, the true ENU yaw
    at ``psi0``; its gyro reads ``gyro_bias`` rad/s too. Returns the points and the true yaw at the end.
    """
    rng = np.random.default_rng(seed)
    tr = YawTracker()
    dt = 1.0 / rate
    yaw, p = psi0, 0.0j
    points = []
    t = 0.0
    tr.update(0.0, (0.0, 0.0, G), (0.0, 0.0, 0.0))
    while t < t_end - 1e-9:
        t1 = t + dt
        r = yaw_rate(t + 0.5 * dt)
        u0, u1 = speed(t), speed(t1)
        p += 0.5 * (u0 * cmath.exp(1j * yaw) + u1 * cmath.exp(1j * (yaw + r * dt))) * dt
        yaw += r * dt
        a_along = (u1 - u0) / dt
        tr.update(t1, (a_along, 0.5 * (u0 + u1) * r, G), (0.0, 0.0, r + gyro_bias))
        t = t1
        if abs(t - round(t)) < 1e-6:
            z = p + complex(*(sigma * rng.standard_normal(2)))
            points.append(tr.point(round(t), (z.real, z.imag), sigma**2))
    return points, yaw


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def test_tracker_integrates_heading_and_the_track_integrals():
    tr = YawTracker(tilt_time=1e9)
    r = 0.05
    tr.update(0.0, (0.0, 0.0, G), (0.0, 0.0, 0.0))
    for k in range(1, 2001):
        tr.update(k * 0.01, (0.0, 0.0, G), (0.0, 0.0, r))
    T = 20.0
    assert cmath.phase(tr.e) == pytest.approx(r * T, abs=1e-6)
    assert tr.d0 == pytest.approx((cmath.exp(1j * r * T) - 1.0) / (1j * r), abs=1e-4)


def test_tracker_tilt_settles_on_the_specific_force():
    tr = YawTracker(tilt_time=2.0)
    tr.start(0.0, math.radians(5.0), 0.0)  # 5 deg off
    for k in range(1, 2001):
        tr.update(k * 0.01, (0.0, 0.0, G), (0.0, 0.0, 0.0))
    w, x, y, z = tr.q
    up_b = (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    assert math.degrees(math.acos(up_b[2])) < 0.05


@pytest.mark.parametrize("turning", [False, True])
def test_heading_from_a_slow_track_is_consistent(turning):
    """0.4 m/s, 1 m fixes: after 60 s the heading is known to a few degrees, its error inside 3 sigma."""
    z = []
    for seed in range(6):
        pts, yaw = _track(
            lambda t: 0.4,
            (lambda t: math.radians(3.0) if 20 < t < 50 else 0.0) if turning else (lambda t: 0.0),
            math.radians(40.0),
            60.0,
            1.0,
            seed,
        )
        fit = fit_heading(pts, beta_sigma=1e-4)
        assert fit is not None and fit.moving and fit.consistent
        assert math.degrees(fit.heading_sigma) < 3.0
        z.append(_wrap(fit.heading - yaw) / fit.heading_sigma)
        assert fit.mean_speed[0] == pytest.approx(0.4, abs=4.0 * fit.mean_speed[1])
    assert max(abs(x) for x in z) < 3.0
    assert 0.3 < math.sqrt(np.mean(np.square(z))) < 1.8


def test_rest_then_under_way():
    """20 s at rest then 0.4 m/s: the fixes at rest tell nothing about the heading, and the fit knows it."""
    z = []
    for seed in range(6):
        pts, yaw = _track(
            lambda t: 0.0 if t < 20 else min(0.4, 0.1 * (t - 20)), lambda t: 0.0, 2.0, 60.0, 1.0, seed
        )
        fit = fit_heading(pts, beta_sigma=1e-4)
        assert fit is not None and fit.moving
        z.append(_wrap(fit.heading - yaw) / fit.heading_sigma)
    assert max(abs(x) for x in z) < 3.0
    # The linear model has the speed on a line through the rest and the run: it is not to be trusted there.
    lin = fit_track(pts)
    assert lin is not None


def test_no_heading_at_rest():
    pts, _ = _track(lambda t: 0.0, lambda t: 0.0, 1.0, 60.0, 1.0, 3)
    fit = fit_heading(pts)
    assert fit is None or not fit.moving or math.degrees(fit.heading_sigma) > 30.0


def test_gyro_drift_is_taken_up_within_its_prior():
    """A straight run seen through a gyro that drifts 0.1 deg/s (consumer bias): 6 deg over the window."""
    bias = math.radians(0.1)
    z_free, z_drift = [], []
    for seed in range(5):
        pts, yaw = _track(lambda t: 1.0, lambda t: 0.0, 0.5, 60.0, 1.0, seed, gyro_bias=bias)
        drift = fit_heading(pts, beta_sigma=math.radians(0.2))
        ignored = fit_heading(pts, beta_sigma=1e-9)
        assert drift is not None and ignored is not None
        assert drift.drift == pytest.approx(-bias, abs=4.0 * math.radians(0.05))
        z_drift.append(_wrap(drift.heading - yaw) / drift.heading_sigma)
        z_free.append(_wrap(ignored.heading - yaw) / ignored.heading_sigma)
    assert max(map(abs, z_drift)) < 3.0
    assert max(map(abs, z_free)) > 3.0  # with the drift denied, the end heading is off by ~3 deg


def test_level_window_checks_its_premise():
    rate, T = 100.0, 5.0
    t = np.arange(0.0, T, 1.0 / rate)
    roll, pitch = math.radians(2.0), math.radians(-1.0)
    g_b = G * np.array([-math.sin(pitch), math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch)])
    rng = np.random.default_rng(0)
    noise = 1e-3 * math.sqrt(rate)
    f = g_b + noise * rng.standard_normal((len(t), 3))
    w = np.zeros((len(t), 3))
    still = level_window(t, f, w, 1e-3, 2.4e-5)
    assert still.still
    assert still.roll == pytest.approx(roll, abs=1e-3) and still.pitch == pytest.approx(pitch, abs=1e-3)
    assert (still.roll, still.pitch) == pytest.approx(level(t, f, w), abs=1e-12)
    # The vessel starts to accelerate at 2 s (0.4 m/s^2 along the bow): the premise fails ...
    a = np.zeros_like(f)
    a[t >= 2.0, 0] = 0.4
    moving = level_window(t, f + a, w, 1e-3, 2.4e-5)
    assert not moving.still and moving.change > 0.2
    # ... unless the acceleration is known (levelling in motion).
    known = level_window(t, f + a, w, 1e-3, 2.4e-5, a)
    assert known.still and known.roll == pytest.approx(roll, abs=1e-3)


def test_bridge_covariance_follows_the_motion_before_the_gap():
    F = system_matrix_e(np.eye(3), np.array([0.0, 0.0, G]), np.array([6378137.0, 0.0, 0.0]))
    steady, waves = MotionHistory(), MotionHistory()
    C = {id(steady): np.eye(3), id(waves): np.eye(3)}

    def add(history: MotionHistory, f_e: np.ndarray, w_e: np.ndarray) -> None:  # (the rate as attitudes)
        start = C[id(history)]
        C[id(history)] = end = rotvec_to_dcm(0.1 * w_e) @ start
        history.add(0.1, f_e, start, end)

    for k in range(300):  # 30 s at 10 Hz
        t = 0.1 * k
        add(steady, np.array([0.0, 0.3, G]), np.array([0.0, 0.0, 0.05]))  # a steady turn
        add(waves, np.array([0.0, 0.0, G]), np.array([0.06 * math.sin(2 * math.pi * t / 7.5), 0.0, 0.0]))
    Q_steady = steady.bridge_covariance(2.0, F)
    Q_waves = waves.bridge_covariance(2.0, F)
    Q_long = waves.bridge_covariance(5.0, F)
    assert np.max(np.abs(Q_steady)) < 1e-12  # the bridging sample is the motion
    roll = math.sqrt(Q_waves[PSI, PSI][0, 0])
    assert math.radians(2.0) < roll < math.radians(15.0)  # 3.4 deg/s of wave roll rate over 2 s
    assert Q_long[PSI, PSI][0, 0] > Q_waves[PSI, PSI][0, 0]
    assert Q_waves[DV, DV][1, 1] > 0.0  # roll error tilts gravity into the velocity
    # A constant bridge error (white noise of the one sample) ties velocity to attitude.
    Q_white = gap_covariance(F, np.diag([0.0, 0.0, 0.0, 1e-6, 1e-6, 1e-6]), 2.0)
    assert Q_white[PSI, PSI][0, 0] == pytest.approx(4e-6)
