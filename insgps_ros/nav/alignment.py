"""Initial alignment: levelling from accelerometers (Groves section 5.6.2), and its premise.

A MEMS or industrial gyro cannot gyrocompass, so the heading comes from
elsewhere (a parameter, the GNSS track, the driver's orientation); roll and
pitch come from the mean specific force. At sea the vessel rolls and pitches
during the window, so every sample is first rotated into the body frame of
the last sample with the gyro increments, and the average is taken in that
frame: the wave motion averages out over the wave periods, and the result is
the attitude at the end of the window.

Levelling takes the mean specific force for gravity: its premise is that the
vessel does not accelerate over the window (moored, or under way at a steady
speed on a straight course; waves average out). :func:`level_window` checks
it: a change of the horizontal specific force across the window (the mean of
its first third against its last, in the end frame) beyond what the sensor
noise and the gyro drift explain means an acceleration started, stopped or
turned with the vessel, and the level is wrong by about that acceleration over
g. A known kinematic acceleration (from the GNSS track) can be removed first:
levelling in motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from insgps_ros.nav.strapdown import body_rotation


def compensated(t: ArrayLike, f_ib_b: ArrayLike, w_ib_b: ArrayLike) -> NDArray:
    """Every sample's specific force rotated into the body frame of the last sample (m/s^2, shape (N, 3)).

    ``C_{b_k}^{b_N}`` is built backwards from the last sample with the gyro
    increments (Groves eq. 5.73 without the Earth rate, negligible over a window).
    """
    t = np.asarray(t, float)
    f = np.asarray(f_ib_b, float)
    w = np.asarray(w_ib_b, float)
    tau = np.diff(t)
    C_next_prev, _ = body_rotation(w[1:] * tau[:, None])  # C_{b_{k+1}}^{b_k}
    out = np.empty_like(f)
    out[-1] = f[-1]
    C = np.eye(3)
    for k in range(len(t) - 2, -1, -1):
        C = C @ C_next_prev[k].T
        out[k] = C @ f[k]
    return out


def level(t: ArrayLike, f_ib_b: ArrayLike, w_ib_b: ArrayLike) -> tuple[float, float]:
    """Roll and pitch (rad, REP-103) at the last sample from gyro-compensated mean specific force.

    With ``f`` the mean specific force in the body FLU frame,
    ``roll = atan2(f_y, f_z)`` and ``pitch = atan2(-f_x, hypot(f_y, f_z))``
    (Groves eq. 5.101, rewritten for FLU axes).

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times, s.
    f_ib_b, w_ib_b : array_like, shape (N, 3)
        Specific force (m/s^2) and angular rate (rad/s), body FLU.

    Returns
    -------
    roll, pitch : float
    """
    fm = compensated(t, f_ib_b, w_ib_b).mean(axis=0)
    return float(np.arctan2(fm[1], fm[2])), float(np.arctan2(-fm[0], np.hypot(fm[1], fm[2])))


@dataclass(frozen=True)
class LevelWindow:
    """Levelling over a window and the check of its premise.

    Attributes
    ----------
    roll, pitch : float
        At the last sample, rad.
    change : float
        Horizontal change of the compensated specific force across the window
        (mean of the last third minus the first), m/s^2.
    threshold : float
        The change the noise and the gyro drift explain (4 sigma), m/s^2.
    span : float
        Time spanned, s.
    """

    roll: float
    pitch: float
    change: float
    threshold: float
    span: float

    @property
    def still(self) -> bool:
        """True if nothing but noise changed the specific force across the window."""
        return self.change <= self.threshold


def level_window(
    t: ArrayLike,
    f_ib_b: ArrayLike,
    w_ib_b: ArrayLike,
    accel_noise: float,
    gyro_bias: float,
    a_kin_b: ArrayLike | None = None,
) -> LevelWindow:
    """Level at the last sample of a window and check the premise (no acceleration change).

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times, s (N >= 6).
    f_ib_b, w_ib_b : array_like, shape (N, 3)
        Specific force (m/s^2) and angular rate (rad/s), body FLU.
    accel_noise : float
        Accelerometer noise density, m/s^2/sqrt(Hz).
    gyro_bias : float
        Gyro bias 1-sigma, rad/s: the compensation drifts by it over the window.
    a_kin_b : array_like, shape (N, 3), optional
        Known kinematic acceleration of each sample in its body frame, m/s^2
        (levelling in motion), removed from the specific force first.

    Returns
    -------
    LevelWindow
    """
    t = np.asarray(t, float)
    f = np.asarray(f_ib_b, float)
    if a_kin_b is not None:
        f = f - np.asarray(a_kin_b, float)
    fc = compensated(t, f, w_ib_b)
    fm = fc.mean(axis=0)
    roll = float(np.arctan2(fm[1], fm[2]))
    pitch = float(np.arctan2(-fm[0], np.hypot(fm[1], fm[2])))
    n3 = max(len(t) // 3, 1)
    d = fc[-n3:].mean(axis=0) - fc[:n3].mean(axis=0)
    up = fm / max(float(np.linalg.norm(fm)), 1e-9)
    horizontal = d - (d @ up) * up
    span = float(t[-1] - t[0])
    dt = span / max(len(t) - 1, 1)
    sigma_mean = accel_noise / math.sqrt(max(n3 * dt, 1e-9))  # of a third's mean, per axis
    g = float(np.linalg.norm(fm))
    drift = g * gyro_bias * (2.0 / 3.0) * span  # the compensation turns by the gyro bias
    threshold = 4.0 * math.sqrt(2.0) * sigma_mean + drift + 0.005
    return LevelWindow(roll, pitch, float(np.linalg.norm(horizontal)), threshold, span)
