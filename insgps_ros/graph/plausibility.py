"""Plausibility at the door: values no sensor or peer on the graph can mean, refused with the reason.

Any node on a shared DDS domain may publish on the package's inputs, so every
value is checked before the filter sees it, with comparisons that refuse NaN
(``not x <= limit``, never ``x > limit``):

* IMU samples: each axis within the sensor's measurement range
  (``imu.gyroscope_range``, rad/s, and ``imu.accelerometer_range``, m/s^2;
  datasheet figures of the ``imu.grade`` preset by default) and the specific
  force within gravity plus the platform's ``platform.max_acceleration``
  (:class:`Limits`, used by :class:`~insgps_ros.graph.inputs.ImuGate`); an
  orientation that is not a unit quaternion is taken as none (:func:`quaternion_problem`);
* GNSS velocities: finite, below ``platform.max_speed``, a covariance that is one;
* ``set_pose``: a finite position within :data:`MAX_MAP_DISTANCE` of the datum,
  a unit quaternion, a covariance that is one (:func:`pose_problem`);
* ``/ins/odom`` and ``/ins/reset`` states, ``/ins/imu_bias`` and ``/ins/imu_scale``
  estimates (:func:`odom_problem`, :func:`correction_problem`).

A covariance is one (:func:`covariance_problem`) when it is finite, symmetric,
positive semi-definite, with variances up to :data:`MAX_VARIANCE`. The
functions return the reason as a phrase, or None when the value is plausible;
:class:`Throttle` keeps the log to one line per cause per 10 s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from insgps_ros.graph.types import GnssVelocity, ImuSample, Odom, PoseStamped
from insgps_ros.nav.imu_model import sensor_ranges

#: Standard gravity, m/s^2 (the specific-force bound is ``GRAVITY + platform.max_acceleration``).
GRAVITY = 9.80665
#: Largest variance taken in a covariance, m^2 (a sigma of 1000 km), (m/s)^2 or rad^2.
MAX_VARIANCE = 1e12
#: A quaternion whose norm is this far from 1 is not an orientation.
QUATERNION_TOLERANCE = 0.01
#: ``set_pose`` positions farther from the datum are refused, m.
MAX_MAP_DISTANCE = 1e7
#: Ellipsoidal heights a datum or a fix may have, m (sea level is within +-110 m of the ellipsoid).
ALTITUDE_RANGE = (-1000.0, 20000.0)
#: Distances from the Earth's centre an INS state may have, m (the ellipsoid within ALTITUDE_RANGE).
ECEF_RADIUS_RANGE = (6.355e6, 6.399e6)
#: Largest scale-factor estimate an INS takes (/ins/imu_scale), a fraction.
MAX_SCALE = 0.5
#: Seconds between two log lines of one cause (:class:`Throttle`).
LOG_PERIOD = 10.0


@dataclass(frozen=True)
class Limits:
    """What the sensors can measure and the platform can do (inf: no limit).

    Attributes
    ----------
    gyroscope_range : float
        rad/s, per axis.
    accelerometer_range : float
        m/s^2, per axis.
    max_acceleration : float
        m/s^2: the specific force's magnitude may exceed gravity by this much.
    max_speed : float
        m/s, speed over ground.
    """

    gyroscope_range: float = math.inf
    accelerometer_range: float = math.inf
    max_acceleration: float = math.inf
    max_speed: float = math.inf

    @classmethod
    def from_params(cls, values: Mapping[str, object]) -> Limits:
        """The limits of a parameter set: ``imu.*_range`` (NaN: from ``imu.grade``), ``platform.*``."""
        gyro, accel = sensor_ranges(str(values.get("imu.grade", "industrial")))

        def pick(name: str, default: float) -> float:
            v = values.get(name, math.nan)
            return default if not isinstance(v, (int, float)) or math.isnan(v) else float(v)

        return cls(
            pick("imu.gyroscope_range", gyro),
            pick("imu.accelerometer_range", accel),
            pick("platform.max_acceleration", math.inf),
            pick("platform.max_speed", math.inf),
        )

    def imu_problem(self, f: ArrayLike, w: ArrayLike) -> str | None:
        """Why a sample's specific force ``f`` (m/s^2) and rate ``w`` (rad/s) cannot be measured, or None."""
        fl = [float(x) for x in np.asarray(f, float).ravel()]
        wl = [float(x) for x in np.asarray(w, float).ravel()]
        if not all(map(math.isfinite, fl + wl)):
            return "not finite"
        w_max, f_max = max(map(abs, wl)), max(map(abs, fl))
        if not w_max <= self.gyroscope_range:
            return f"angular rate {w_max:.3g} rad/s beyond imu.gyroscope_range {self.gyroscope_range:.3g}"
        if not f_max <= self.accelerometer_range:
            return (
                f"specific force {f_max:.3g} m/s^2 beyond imu.accelerometer_range "
                f"{self.accelerometer_range:.3g}"
            )
        norm = math.hypot(*fl)
        if not norm <= GRAVITY + self.max_acceleration:
            return (
                f"specific force {norm:.3g} m/s^2 beyond gravity + platform.max_acceleration "
                f"{self.max_acceleration:.3g}"
            )
        return None

    def imu_mask(self, f: NDArray, w: NDArray) -> NDArray:
        """True where rows of ``f`` (N, 3) m/s^2 and ``w`` (N, 3) rad/s are plausible (see imu_problem)."""
        ok = np.isfinite(f).all(axis=1) & np.isfinite(w).all(axis=1)
        if self.gyroscope_range < math.inf:
            ok &= np.abs(w).max(axis=1, initial=0.0) <= self.gyroscope_range
        if self.accelerometer_range < math.inf:
            ok &= np.abs(f).max(axis=1, initial=0.0) <= self.accelerometer_range
        if self.max_acceleration < math.inf:
            ok &= np.einsum("ij,ij->i", f, f) <= (GRAVITY + self.max_acceleration) ** 2
        return ok


def finite(*arrays: ArrayLike) -> bool:
    """True if every element of every array is finite."""
    return all(np.isfinite(a).all() for a in arrays)


def quaternion_problem(q: ArrayLike) -> str | None:
    """Why ``q`` (x, y, z, w) is not an orientation (finite, norm 1 within :data:`QUATERNION_TOLERANCE`)."""
    q = np.asarray(q, float).ravel()
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        return "quaternion not finite"
    with np.errstate(over="ignore"):
        norm = float(np.linalg.norm(q))
    if not abs(norm - 1.0) <= QUATERNION_TOLERANCE:
        return f"quaternion norm {norm:.3g}, not 1"
    return None


def covariance_problem(c: ArrayLike, what: str = "covariance") -> str | None:
    """Why ``c`` (square) is not a covariance: not finite, negative or huge variances, asymmetric, not PSD."""
    c = np.asarray(c, float)
    if not np.all(np.isfinite(c)):
        return f"{what} not finite"
    d = np.diag(c)
    if not np.all(d >= 0.0):
        return f"{what} has a negative variance ({float(d.min()):.3g})"
    top = float(d.max(initial=0.0))
    if not top <= MAX_VARIANCE:
        return f"{what} has a variance of {top:.3g}, beyond {MAX_VARIANCE:.0e}"
    scale = max(top, 1e-300)
    if not np.any(c - np.diag(d)):  # diagonal: the variances said it all
        return None
    if not np.all(np.abs(c - c.T) <= 1e-6 * scale):
        return f"{what} not symmetric"
    if not float(np.linalg.eigvalsh(0.5 * (c + c.T)).min()) >= -1e-9 * scale:
        return f"{what} not positive semi-definite"
    return None


def velocity_problem(vel: GnssVelocity, limits: Limits) -> str | None:
    """Why a GNSS velocity cannot be fused, or None."""
    if not math.isfinite(vel.t):
        return "stamp not finite"
    v = np.asarray(vel.v_enu, float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        return "velocity not finite"
    with np.errstate(over="ignore"):
        speed = float(np.linalg.norm(v))
    if not speed <= limits.max_speed:
        return f"speed {speed:.3g} m/s beyond platform.max_speed {limits.max_speed:.3g}"
    if vel.cov_enu is not None:
        return covariance_problem(vel.cov_enu, "velocity covariance")
    return None


def pose_problem(pose: PoseStamped) -> str | None:
    """Why a ``set_pose`` cannot be applied, or None.

    The position block of the covariance must be a covariance; the rotation
    block must be one where it is given (finite, variances below 1 rad^2:
    ``FusionComponent.on_set_pose`` then sets the orientation), and no variance
    may be negative.
    """
    p = np.asarray(pose.position, float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return "position not finite"
    with np.errstate(over="ignore"):
        distance = float(np.linalg.norm(p))
    if not distance <= MAX_MAP_DISTANCE:
        return f"position {distance:.3g} m from the datum, beyond {MAX_MAP_DISTANCE:.0e}"
    problem = quaternion_problem(pose.orientation_xyzw)
    if problem is not None:
        return f"orientation {problem}"
    cov = np.asarray(pose.cov, float)
    if cov.shape != (6, 6):
        return "covariance not 6x6"
    problem = covariance_problem(cov[:3, :3], "position covariance")
    if problem is not None:
        return problem
    rot = np.diag(cov)[3:]
    if np.any(rot < 0.0):
        return f"rotation covariance has a negative variance ({float(rot.min()):.3g})"
    if np.all(np.isfinite(rot)) and np.all(rot < 1.0):
        return covariance_problem(cov[3:, 3:], "rotation covariance")
    return None


def odom_problem(odom: Odom, limits: Limits) -> str | None:
    """Why an INS state in ECEF (``/ins/odom``, ``/ins/reset``) cannot be taken, or None."""
    r = np.asarray(odom.position, float)
    if not math.isfinite(odom.t) or not finite(r, odom.linear, odom.angular):
        return "not finite"
    with np.errstate(over="ignore"):
        radius, speed = float(np.linalg.norm(r)), float(np.linalg.norm(odom.linear))
    if not ECEF_RADIUS_RANGE[0] <= radius <= ECEF_RADIUS_RANGE[1]:
        return f"position {radius:.4g} m from the Earth's centre, not near its surface"
    if not speed <= limits.max_speed:
        return f"speed {speed:.3g} m/s beyond platform.max_speed {limits.max_speed:.3g}"
    return quaternion_problem(odom.orientation_xyzw)


def correction_problem(estimate: ImuSample, limits: Limits, scale: bool = False) -> str | None:
    """Why bias estimates (``/ins/imu_bias``, m/s^2 and rad/s) or scale factors (fractions) are unusable."""
    f, w = np.asarray(estimate.f_ib_b, float), np.asarray(estimate.w_ib_b, float)
    if not math.isfinite(estimate.t) or not finite(f, w) or f.shape != (3,) or w.shape != (3,):
        return "not finite"
    if scale:
        top = float(max(np.abs(f).max(), np.abs(w).max()))
        return None if top <= MAX_SCALE else f"scale factor {top:.3g} beyond {MAX_SCALE}"
    if not float(np.abs(w).max()) <= limits.gyroscope_range:
        return f"gyro bias {float(np.abs(w).max()):.3g} rad/s beyond imu.gyroscope_range"
    if not float(np.abs(f).max()) <= limits.accelerometer_range:
        return f"accelerometer bias {float(np.abs(f).max()):.3g} m/s^2 beyond imu.accelerometer_range"
    return None


@dataclass
class Throttle:
    """One log line per cause per :data:`LOG_PERIOD` seconds, in the caller's time.

    Time going back (a restart, a looped bag) allows a line at once; stamps of
    -inf (nothing received yet) count as one instant, so only the first line of
    a cause goes out until time starts.
    """

    period: float = LOG_PERIOD
    _last: dict[str, float] = field(default_factory=dict)

    def allow(self, cause: str, t: float) -> bool:
        """True if a line of ``cause`` may be logged at ``t`` (s); it is then the last one."""
        last = self._last.get(cause)
        if last is not None:
            elapsed = 0.0 if t == last else t - last
            if 0.0 <= elapsed < self.period:
                return False
        self._last[cause] = t
        return True
