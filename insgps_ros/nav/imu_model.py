"""Inertial sensor error model (paper eq. 19-20; Groves section 4.4), grade presets, units.

Two views of the same sensor:

* :class:`ImuNoise` holds the six figures the filter needs, named as in a
  Kalibr ``imu.yaml`` (plus the two turn-on bias sigmas), in SI units. These
  are the ``imu.*`` parameters of DESIGN.md section 4.
* :class:`ImuErrorModel` is the complete simulator-side model: the noise
  figures plus scale factor, misalignment, cross-axis sensitivity and gyro
  g-sensitivity, and the in-run bias process (random walk or first-order
  Gauss-Markov).

:func:`corrupt` draws one realisation of the model and applies it to ideal
IMU output (Groves eq. 4.16 and 4.17)::

    f_meas = (I + M_a) f_ib_b + b_a(t) + n_a
    w_meas = (I + M_g) w_ib_b + S_g f_ib_b + b_g(t) + n_g

The paper writes the scale factor as a factor ``(1 + SF)`` outside the
bracket; to first order in the (small) errors both forms are the same.

Body frame is the IMU frame (FLU, REP-145); specific force includes gravity
(+g up at rest). SI units throughout: m/s^2, rad/s, s. Multiply a datasheet
figure by the matching constant below to get SI, e.g. ``5.0 * DEG_PER_H``.

References
----------
Groves, P. D., *Principles of GNSS, Inertial, and Multisensor Integrated
Navigation Systems*, 2nd ed., Artech House, 2013, sections 4.4.1-4.4.6 and
table 4.1.
IEEE Std 952-1997, *Specification Format Guide and Test Procedure for
Single-Axis Interferometric Fiber Optic Gyros* (Allan-variance terms).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

# --------------------------------------------------------------------------
# Unit conversions: datasheet unit -> SI. Multiply by these.
# --------------------------------------------------------------------------
#: Standard gravity, m/s^2 (used for g-based units only; not the local gravity).
G0 = 9.80665
#: deg/s -> rad/s.
DEG_PER_S = math.pi / 180.0
#: deg/h -> rad/s (gyro bias, bias instability). 1 deg/h = 4.8481e-6 rad/s.
DEG_PER_H = math.pi / 180.0 / 3600.0
#: deg/sqrt(h) (angle random walk) -> rad/s/sqrt(Hz), i.e. rad/sqrt(s). 1 deg/sqrt(h) = 2.9089e-4.
DEG_PER_SQRT_H = math.pi / 180.0 / 60.0
#: deg/h/sqrt(h) (rate random walk) -> rad/s^2/sqrt(Hz).
DEG_PER_H_PER_SQRT_H = DEG_PER_H / 60.0
#: micro-g -> m/s^2 (accel bias); also ug/sqrt(Hz) -> m/s^2/sqrt(Hz) (accel noise density).
MICRO_G = 1e-6 * G0
#: milli-g -> m/s^2.
MILLI_G = 1e-3 * G0
#: mg/sqrt(h) (accel bias random walk) -> m/s^3/sqrt(Hz).
MILLI_G_PER_SQRT_H = MILLI_G / 60.0
#: m/s/sqrt(h) (velocity random walk) -> m/s^2/sqrt(Hz). 1 m/s/sqrt(h) = 1/60.
M_S_PER_SQRT_H = 1.0 / 60.0
#: deg/h/g (gyro g-sensitivity) -> rad/s per m/s^2.
DEG_PER_H_PER_G = DEG_PER_H / G0
#: parts per million -> fraction (scale factor, cross-axis sensitivity).
PPM = 1e-6
#: milliradian -> rad (misalignment).
MRAD = 1e-3

#: Peak of the Allan deviation of a first-order Gauss-Markov process, in units of its
#: steady-state sigma, and the averaging time of the peak in units of its correlation time.
#: From sigma_A^2(T) = sigma^2 (tau/T)^2 (2 T/tau - 3 + 4 exp(-T/tau) - exp(-2 T/tau)).
_GM_ALLAN_PEAK = 0.6173642831
_GM_ALLAN_PEAK_TIME = 1.8926177072

#: Valid grades for :meth:`ImuErrorModel.preset`, worst to best.
GRADES = ("consumer", "industrial", "tactical", "navigation")
#: Valid bias models.
BIAS_MODELS = ("random_walk", "gauss_markov")


def bias_instability_to_gauss_markov(bias_instability: float, t_min: float) -> tuple[float, float]:
    """First-order Gauss-Markov bias that reproduces a datasheet bias instability.

    The Allan deviation of a Gauss-Markov process of steady-state sigma ``s`` and
    correlation time ``tau`` peaks at ``0.6174 s`` for an averaging time of
    ``1.893 tau``. This returns the process whose peak sits at the datasheet's
    bias-instability point (value ``bias_instability`` at averaging time ``t_min``).

    Parameters
    ----------
    bias_instability : float
        Minimum of the Allan deviation (SI: rad/s for a gyro, m/s^2 for an
        accelerometer; e.g. ``2.0 * DEG_PER_H``).
    t_min : float
        Averaging time at that minimum, s.

    Returns
    -------
    random_walk_density, correlation_time : float
        Driving-noise density (rad/s^2/sqrt(Hz) or m/s^3/sqrt(Hz)), for
        ``ImuNoise.*_random_walk``, and the correlation time (s), for
        ``ImuErrorModel.bias_correlation_time`` with ``bias_model="gauss_markov"``.
    """
    if not (bias_instability >= 0.0 and t_min > 0.0):
        raise ValueError("bias_instability must be >= 0 and t_min > 0")
    tau = t_min / _GM_ALLAN_PEAK_TIME
    sigma = bias_instability / _GM_ALLAN_PEAK
    return sigma * math.sqrt(2.0 / tau), tau


# --------------------------------------------------------------------------
# Filter-side figures
# --------------------------------------------------------------------------
_RANDOM_WALK_FIELDS = ("gyroscope_random_walk", "accelerometer_random_walk")


@dataclass(frozen=True)
class ImuNoise:
    """IMU noise figures for the filter (Kalibr ``imu.yaml`` names), SI units, per axis.

    Attributes
    ----------
    gyroscope_noise_density : float
        Angle random walk, white rate noise PSD^0.5, rad/s/sqrt(Hz).
    gyroscope_random_walk : float
        Gyro bias random-walk driving density, rad/s^2/sqrt(Hz).
    accelerometer_noise_density : float
        Velocity random walk, white specific-force noise PSD^0.5, m/s^2/sqrt(Hz).
    accelerometer_random_walk : float
        Accelerometer bias random-walk driving density, m/s^3/sqrt(Hz).
    gyroscope_bias_sigma : float
        Turn-on (initial) gyro bias 1-sigma, rad/s.
    accelerometer_bias_sigma : float
        Turn-on (initial) accelerometer bias 1-sigma, m/s^2.
    """

    gyroscope_noise_density: float
    gyroscope_random_walk: float
    accelerometer_noise_density: float
    accelerometer_random_walk: float
    gyroscope_bias_sigma: float
    accelerometer_bias_sigma: float

    def validate(self) -> ImuNoise:
        """Check every figure is finite and > 0 (random walks >= 0).

        Returns
        -------
        ImuNoise
            ``self``, for chaining.

        Raises
        ------
        ValueError
            Naming the first offending field.
        """
        for f in fields(self):
            v = getattr(self, f.name)
            rw = f.name in _RANDOM_WALK_FIELDS
            ok = isinstance(v, (int, float)) and math.isfinite(v) and (v >= 0.0 if rw else v > 0.0)
            if not ok:
                raise ValueError(f"imu.{f.name} must be finite and {'>=' if rw else '>'} 0, got {v!r}")
        return self

    @classmethod
    def preset(cls, grade: str) -> ImuNoise:
        """The noise figures of :meth:`ImuErrorModel.preset` for ``grade``."""
        return ImuErrorModel.preset(grade).noise


def to_kalibr(noise: ImuNoise) -> dict[str, float]:
    """ImuNoise to a Kalibr-style ``imu.yaml`` mapping.

    The four Kalibr keys map one to one (same names, same SI units); the two
    bias sigmas are extra keys that Kalibr ignores.
    """
    return {k: float(v) for k, v in asdict(noise).items()}


def from_kalibr(d: Mapping[str, Any], *, default: ImuNoise | None = None) -> ImuNoise:
    """Kalibr-style ``imu.yaml`` mapping to a validated :class:`ImuNoise`.

    Parameters
    ----------
    d : mapping
        Keys named as the :class:`ImuNoise` fields; other keys (``rostopic``,
        ``update_rate``, ...) are ignored.
    default : ImuNoise, optional
        Source of the figures ``d`` lacks (a Kalibr file has no bias sigmas).

    Raises
    ------
    ValueError
        A figure is missing (and no default), not a number, or fails
        :meth:`ImuNoise.validate`.
    """
    values: dict[str, float] = {}
    missing = []
    for f in fields(ImuNoise):
        if f.name in d:
            v = d[f.name]
            if isinstance(v, bool):
                raise ValueError(f"imu.{f.name} must be a number, got {v!r}")
            try:
                values[f.name] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"imu.{f.name} must be a number, got {v!r}") from None
        elif default is not None:
            values[f.name] = getattr(default, f.name)
        else:
            missing.append(f.name)
    if missing:
        raise ValueError(f"missing IMU noise figure(s): {', '.join(missing)}")
    return ImuNoise(**values).validate()


@dataclass(frozen=True)
class ImuErrorStates:
    """What the filter models of the IMU beyond :class:`ImuNoise`: scale factors, bias instability.

    Attributes
    ----------
    scale_factors : bool
        Estimate the accelerometer and gyro scale-factor errors (six more error
        states, 21 INS states; Groves 2nd ed. section 14.2.6 with the sensor model
        of eq. 4.16-4.17). Only with sigmas > 0.
    accelerometer_scale_sigma, gyroscope_scale_sigma : float
        Scale-factor error 1-sigma per axis, fraction (1e-6 per ppm).
    accelerometer_bias_instability, gyroscope_bias_instability : float
        Steady-state 1-sigma of the first-order Gauss-Markov in-run bias, m/s^2
        and rad/s (added to the turn-on bias and the random walk); 0: none.
    accelerometer_bias_correlation_time, gyroscope_bias_correlation_time : float
        Its correlation time, s; ``inf`` or 0: no Gauss-Markov part (random walk only).
    gyro_misalignment : bool
        Also estimate the six off-diagonal elements of the gyro error matrix
        (misalignment, non-orthogonality; with ``scale_factors`` only): 27 INS states.
    gyroscope_misalignment_sigma : float
        Their 1-sigma, rad.
    bias_states : bool
        Carry the Gauss-Markov bias instability as six states of its own
        (accelerometer, gyro; Groves section 14.2.7, exact discretisation eq. 14.90),
        whose variance saturates at ``sigma^2``, instead of as extra random-walk
        noise of the bias states, which over-bounds it over spans beyond the
        correlation time (:func:`insgps_ros.nav.error_model.bias_instability_density`).
    """

    scale_factors: bool = False
    accelerometer_scale_sigma: float = 0.0
    gyroscope_scale_sigma: float = 0.0
    accelerometer_bias_instability: float = 0.0
    gyroscope_bias_instability: float = 0.0
    accelerometer_bias_correlation_time: float = math.inf
    gyroscope_bias_correlation_time: float = math.inf
    gyro_misalignment: bool = False
    gyroscope_misalignment_sigma: float = 0.0
    bias_states: bool = False

    @property
    def n_bias_states(self) -> int:
        """6 with Gauss-Markov bias states (``bias_states`` and a Gauss-Markov part), else 0."""
        q_a, q_g = self.gauss_markov_density()
        return 6 if self.bias_states and (q_a > 0.0 or q_g > 0.0) else 0

    @property
    def n_scale_states(self) -> int:
        """6 with scale-factor states, 12 with the gyro misalignment states too, else 0."""
        on = self.scale_factors and (self.accelerometer_scale_sigma > 0.0 or self.gyroscope_scale_sigma > 0.0)
        if not on:
            return 0
        return 12 if self.gyro_misalignment and self.gyroscope_misalignment_sigma > 0.0 else 6

    def gauss_markov_density(self) -> tuple[float, float]:
        """Driving PSD of the Gauss-Markov bias parts, ``2 sigma^2 / tau`` (Groves eq. 14.90 as tau -> 0).

        Returns
        -------
        q_a, q_g : float
            Accelerometer (m^2/s^5) and gyro (rad^2/s^3) PSD; 0 without a Gauss-Markov part.
        """

        def q(sigma: float, tau: float) -> float:
            return 2.0 * sigma * sigma / tau if sigma > 0.0 and 0.0 < tau < math.inf else 0.0

        return (
            q(self.accelerometer_bias_instability, self.accelerometer_bias_correlation_time),
            q(self.gyroscope_bias_instability, self.gyroscope_bias_correlation_time),
        )

    @classmethod
    def preset(cls, grade: str) -> ImuErrorStates:
        """The filter's view of a grade: scale-factor sigmas and bias instability (:data:`_ERROR_STATES`)."""
        ImuErrorModel.preset(grade)  # (validates the name)
        return _ERROR_STATES[grade]


# --------------------------------------------------------------------------
# Simulator-side model
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class ImuErrorModel:
    """Complete IMU error model for simulation, per-axis 1-sigma figures, SI units.

    Each realisation draws every constant error independently per axis (or per
    matrix element) from a zero-mean normal distribution with the given sigma.

    Attributes
    ----------
    noise : ImuNoise
        White noise, bias random-walk densities and turn-on bias sigmas.
    accelerometer_scale_factor_sigma, gyroscope_scale_factor_sigma : float
        Scale-factor error, fraction (diagonal of ``M_a``, ``M_g``).
    accelerometer_misalignment_sigma, gyroscope_misalignment_sigma : float
        Misalignment / non-orthogonality of each sensitive axis, rad
        (off-diagonal elements of ``M_a``, ``M_g``).
    accelerometer_cross_axis_sigma : float
        Accelerometer cross-axis sensitivity, fraction (added to the
        off-diagonal elements of ``M_a``).
    gyroscope_g_sensitivity_sigma : float
        Gyro g-sensitivity, rad/s per m/s^2 (every element of ``S_g``).
    bias_model : {"random_walk", "gauss_markov"}
        In-run bias process added to the turn-on bias. For ``gauss_markov`` the
        ``*_random_walk`` densities ``q`` drive a first-order Gauss-Markov
        process whose steady-state sigma is ``q * sqrt(tau / 2)``.
    bias_correlation_time : float
        Gauss-Markov correlation time ``tau``, s (ignored for ``random_walk``).
    bias_instability : bool
        Add the grade's first-order Gauss-Markov bias instability
        (:meth:`ImuErrorStates.preset`: sigma and correlation time per sensor) on
        top of the turn-on bias and the in-run process, drawn from a stream of
        its own (``rng.bit_generator.jumped()``), so the other errors of a seed
        stay as they are. Off in the presets (the scenarios' sensors as before);
        ``imu: {grade: ..., bias_instability: true}`` in a scenario, and
        ``bench/eval.py``, switch it on.
    """

    noise: ImuNoise
    accelerometer_scale_factor_sigma: float = 0.0
    gyroscope_scale_factor_sigma: float = 0.0
    accelerometer_misalignment_sigma: float = 0.0
    gyroscope_misalignment_sigma: float = 0.0
    accelerometer_cross_axis_sigma: float = 0.0
    gyroscope_g_sensitivity_sigma: float = 0.0
    bias_model: str = "random_walk"
    bias_correlation_time: float = 3600.0
    bias_instability: bool = False

    def validate(self) -> ImuErrorModel:
        """Check all sigmas are finite and >= 0 (zero switches an error off).

        Returns ``self``; raises ValueError naming the offending field.
        """
        figures = [(f"noise.{k}", v) for k, v in asdict(self.noise).items()]
        figures += [(f.name, getattr(self, f.name)) for f in fields(self) if f.name.endswith("_sigma")]
        for name, v in figures:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"ImuErrorModel.{name} must be finite and >= 0, got {v!r}")
        if self.bias_model not in BIAS_MODELS:
            raise ValueError(
                f"ImuErrorModel.bias_model must be one of {BIAS_MODELS}, got {self.bias_model!r}"
            )
        if self.bias_model == "gauss_markov" and not (
            math.isfinite(self.bias_correlation_time) and self.bias_correlation_time > 0.0
        ):
            tau = self.bias_correlation_time
            raise ValueError(f"ImuErrorModel.bias_correlation_time must be finite and > 0, got {tau!r}")
        return self

    @classmethod
    def preset(cls, grade: str) -> ImuErrorModel:
        """Typical figures for an IMU grade.

        Parameters
        ----------
        grade : {"consumer", "industrial", "tactical", "navigation"}

        Raises
        ------
        ValueError
            Unknown grade (the message lists the valid ones).
        """
        try:
            return _PRESETS[grade]
        except (KeyError, TypeError):
            raise ValueError(f"unknown IMU grade {grade!r}; valid grades: {', '.join(GRADES)}") from None


# Sources: PAPER.md (paper table 1): commercial MEMS gyro bias ~100-1000 deg/h, accel 1-10 mg,
# scale factor ~1 %; tactical gyro 1-10 deg/h, accel 0.1-1 mg, 100-1000 ppm; navigation gyro
# < 0.01 deg/h, accel < 50 ug. Groves 2nd ed. table 4.1 and sections 4.4.1-4.4.3 (bias,
# scale-factor, cross-coupling and noise ranges by grade). Noise/random-walk figures are
# representative datasheet values: consumer ~ InvenSense MPU-6500 / Bosch BMI088 class,
# tactical ~ Honeywell HG1700 class, navigation ~ ring-laser-gyro INS (e.g. Honeywell HG9900).
_PRESETS: dict[str, ImuErrorModel] = {
    "consumer": ImuErrorModel(
        noise=ImuNoise(
            gyroscope_noise_density=0.6 * DEG_PER_SQRT_H,  # 0.01 deg/s/sqrt(Hz)
            gyroscope_random_walk=40.0 * DEG_PER_H_PER_SQRT_H,
            accelerometer_noise_density=300.0 * MICRO_G,  # 300 ug/sqrt(Hz)
            accelerometer_random_walk=2.0 * MILLI_G_PER_SQRT_H,
            gyroscope_bias_sigma=500.0 * DEG_PER_H,  # paper: 100-1000 deg/h
            accelerometer_bias_sigma=10.0 * MILLI_G,  # paper: 1-10 mg
        ),
        accelerometer_scale_factor_sigma=10000.0 * PPM,  # paper: ~1 %
        gyroscope_scale_factor_sigma=10000.0 * PPM,
        accelerometer_misalignment_sigma=5.0 * MRAD,
        gyroscope_misalignment_sigma=5.0 * MRAD,
        accelerometer_cross_axis_sigma=10000.0 * PPM,  # ~1 % (MEMS datasheets)
        gyroscope_g_sensitivity_sigma=360.0 * DEG_PER_H_PER_G,  # 0.1 deg/s/g
    ),
    "industrial": ImuErrorModel(
        # DESIGN.md section 4 (contract): the defaults of the imu.* parameters.
        noise=ImuNoise(
            gyroscope_noise_density=4.4e-5,  # 0.15 deg/sqrt(h)
            gyroscope_random_walk=5.9e-7,  # 7.3 deg/h/sqrt(h)
            accelerometer_noise_density=1.0e-3,  # 0.06 m/s/sqrt(h), 102 ug/sqrt(Hz)
            accelerometer_random_walk=4.8e-5,  # 0.29 mg/sqrt(h)
            gyroscope_bias_sigma=2.4e-5,  # 5.0 deg/h
            accelerometer_bias_sigma=9.8e-3,  # 1.0 mg
        ),
        # Kept modest: the 15-state filter estimates neither scale factor nor misalignment.
        accelerometer_scale_factor_sigma=300.0 * PPM,
        gyroscope_scale_factor_sigma=300.0 * PPM,
        accelerometer_misalignment_sigma=0.3 * MRAD,
        gyroscope_misalignment_sigma=0.3 * MRAD,
        accelerometer_cross_axis_sigma=200.0 * PPM,
        gyroscope_g_sensitivity_sigma=3.6 * DEG_PER_H_PER_G,  # 0.001 deg/s/g
    ),
    "tactical": ImuErrorModel(
        noise=ImuNoise(
            gyroscope_noise_density=0.07 * DEG_PER_SQRT_H,
            gyroscope_random_walk=0.5 * DEG_PER_H_PER_SQRT_H,
            accelerometer_noise_density=0.03 * M_S_PER_SQRT_H,  # 51 ug/sqrt(Hz)
            accelerometer_random_walk=0.05 * MILLI_G_PER_SQRT_H,
            gyroscope_bias_sigma=1.0 * DEG_PER_H,  # paper: 1-10 deg/h
            accelerometer_bias_sigma=0.3 * MILLI_G,  # paper: 0.1-1 mg
        ),
        accelerometer_scale_factor_sigma=100.0 * PPM,  # paper: 100-1000 ppm
        gyroscope_scale_factor_sigma=100.0 * PPM,
        accelerometer_misalignment_sigma=0.1 * MRAD,
        gyroscope_misalignment_sigma=0.1 * MRAD,
        accelerometer_cross_axis_sigma=100.0 * PPM,
        gyroscope_g_sensitivity_sigma=1.0 * DEG_PER_H_PER_G,
    ),
    "navigation": ImuErrorModel(
        noise=ImuNoise(
            gyroscope_noise_density=0.002 * DEG_PER_SQRT_H,
            gyroscope_random_walk=0.001 * DEG_PER_H_PER_SQRT_H,
            accelerometer_noise_density=5.0 * MICRO_G,  # 5 ug/sqrt(Hz), 0.003 m/s/sqrt(h)
            accelerometer_random_walk=0.001 * MILLI_G_PER_SQRT_H,
            gyroscope_bias_sigma=0.005 * DEG_PER_H,  # paper: < 0.01 deg/h
            accelerometer_bias_sigma=25.0 * MICRO_G,  # paper: < 50 ug
        ),
        accelerometer_scale_factor_sigma=10.0 * PPM,
        gyroscope_scale_factor_sigma=5.0 * PPM,
        accelerometer_misalignment_sigma=0.02 * MRAD,  # ~4 arcsec
        gyroscope_misalignment_sigma=0.02 * MRAD,
        accelerometer_cross_axis_sigma=10.0 * PPM,
        gyroscope_g_sensitivity_sigma=0.01 * DEG_PER_H_PER_G,
    ),
}


#: Measurement ranges per grade, per axis: (gyroscope rad/s, accelerometer m/s^2). Typical datasheet
#: full scales of the parts each preset stands for: consumer MPU-6500 / BMI088 +-2000 deg/s, +-16 g;
#: industrial ADIS16470 class +-2000 deg/s, +-40 g; tactical HG1700 class +-1000 deg/s, +-50 g;
#: navigation ring-laser INS (HG9900 class) +-400 deg/s, +-25 g.
SENSOR_RANGES: dict[str, tuple[float, float]] = {
    "consumer": (2000.0 * DEG_PER_S, 16.0 * G0),
    "industrial": (2000.0 * DEG_PER_S, 40.0 * G0),
    "tactical": (1000.0 * DEG_PER_S, 50.0 * G0),
    "navigation": (400.0 * DEG_PER_S, 25.0 * G0),
}


def sensor_ranges(grade: str) -> tuple[float, float]:
    """Gyroscope (rad/s) and accelerometer (m/s^2) range per axis of an IMU grade (:data:`SENSOR_RANGES`)."""
    try:
        return SENSOR_RANGES[grade]
    except KeyError:
        raise ValueError(f"unknown IMU grade {grade!r}; valid grades: {', '.join(GRADES)}") from None


# --------------------------------------------------------------------------
# Realisation
# --------------------------------------------------------------------------
def gauss_markov(t: ArrayLike, sigma: ArrayLike, tau: float, z: ArrayLike, *, x0: ArrayLike = 0.0) -> NDArray:
    """First-order Gauss-Markov sequence at arbitrary sample times, exact discretisation.

    ``x[0] = x0`` and, for ``k >= 1`` with ``phi_k = exp(-(t[k] - t[k-1]) / tau)``,
    ``x[k] = phi_k x[k-1] + sigma sqrt(1 - phi_k^2) z[k]``, so that ``sigma`` is
    the steady-state standard deviation. Vectorised (cumulative sums over blocks
    of about 30 correlation times), no per-sample loop.

    Parameters
    ----------
    t : array_like, shape (N,)
        Strictly increasing sample times, s.
    sigma : array_like
        Steady-state 1-sigma, broadcast against ``z[0]`` (e.g. shape (3,)).
    tau : float
        Correlation time, s.
    z : array_like, shape (N, ...)
        Standard-normal draws; ``z[0]`` is not used.
    x0 : array_like, optional
        Value at ``t[0]`` (default 0; pass ``sigma * z[0]`` for a stationary start).

    Returns
    -------
    ndarray, shape (N, ...)
    """
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    n = t.shape[0]
    x = np.empty(z.shape)
    x[0] = x0
    if n < 2:
        return x
    dt = np.diff(t)
    expand = (slice(None),) + (None,) * (z.ndim - 1)
    # Increments w_k = sigma sqrt(1 - phi_k^2) z_k, k >= 1.
    w = np.asarray(sigma, dtype=float) * np.sqrt(-np.expm1(-2.0 * dt / tau))[expand] * z[1:]
    w = np.concatenate([np.zeros((1, *z.shape[1:])), w])
    s = (t - t[0]) / tau
    limit = 30.0  # e^30 keeps the scaled cumulative sums well inside double range
    r = 0  # reference index: x[r] known
    while r < n - 1:
        a = r + 1
        b = max(int(np.searchsorted(s, s[r] + limit, side="right")), a + 1)
        b = min(b, n)
        # x_k = exp(-(s_k - s_r)) x_r + exp(-(s_k - s_e)) * sum_{j=a..k} exp(s_j - s_e) w_j,
        # s_e = s[b-1]: every exponent is <= 0 (no overflow) and >= -limit in a multi-point block.
        e_j = np.exp(s[a:b] - s[b - 1])[expand]
        x[a:b] = np.exp(-(s[a:b] - s[r]))[expand] * x[r] + np.cumsum(e_j * w[a:b], axis=0) / e_j
        r = b - 1
    return x


@dataclass(frozen=True, eq=False)
class ImuOutput:
    """One realisation of a corrupted IMU signal.

    Attributes
    ----------
    f_ib_b : ndarray, shape (N, 3)
        Measured specific force, m/s^2, body FLU.
    w_ib_b : ndarray, shape (N, 3)
        Measured angular rate, rad/s, body FLU.
    b_a : ndarray, shape (N, 3)
        True accelerometer bias (turn-on plus in-run), m/s^2.
    b_g : ndarray, shape (N, 3)
        True gyro bias, rad/s.
    M_a : ndarray, shape (3, 3)
        Accelerometer scale factor (diagonal), misalignment and cross-axis (off-diagonal).
    M_g : ndarray, shape (3, 3)
        Gyro scale factor (diagonal) and misalignment (off-diagonal).
    S_g : ndarray, shape (3, 3)
        Gyro g-sensitivity, rad/s per m/s^2.
    """

    f_ib_b: NDArray
    w_ib_b: NDArray
    b_a: NDArray
    b_g: NDArray
    M_a: NDArray
    M_g: NDArray
    S_g: NDArray


def _off_diagonal(rng: np.random.Generator, sigma: float) -> NDArray:
    m = rng.standard_normal((3, 3)) * sigma
    np.fill_diagonal(m, 0.0)
    return m


def corrupt(
    t: ArrayLike,
    f_ib_b: ArrayLike,
    w_ib_b: ArrayLike,
    model: ImuErrorModel,
    rng: np.random.Generator,
    *,
    enabled: bool = True,
) -> ImuOutput:
    """Apply one realisation of ``model`` to ideal IMU output (paper eq. 19-20).

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times, s, strictly increasing, N >= 2.
    f_ib_b, w_ib_b : array_like, shape (N, 3)
        Ideal mean specific force (m/s^2) and angular rate (rad/s), body FLU,
        over the interval ending at ``t[k]``.
    model : ImuErrorModel
        Error figures (1-sigma).
    rng : numpy.random.Generator
        Source of the realisation.
    enabled : bool, optional
        ``False`` returns the ideal signals (copies) with zero biases and matrices.

    Returns
    -------
    ImuOutput

    Notes
    -----
    The bias at ``t[0]`` is the turn-on bias ``~ N(0, *_bias_sigma)``; the in-run
    part starts at zero there and evolves as a random walk
    ``b_k = b_{k-1} + q sqrt(dt_k) N(0, 1)`` or as a Gauss-Markov process. White
    noise is the mean over each interval: ``sigma_k = noise_density / sqrt(dt_k)``;
    the first sample uses ``dt_0 = t[1] - t[0]``.
    """
    t = np.asarray(t, dtype=float)
    f = np.asarray(f_ib_b, dtype=float)
    w = np.asarray(w_ib_b, dtype=float)
    n = t.shape[0]
    if t.ndim != 1 or f.shape != (n, 3) or w.shape != (n, 3):
        raise ValueError(f"expected t (N,), f_ib_b and w_ib_b (N, 3); got {t.shape}, {f.shape}, {w.shape}")
    if not enabled:
        z3, zn = np.zeros((3, 3)), np.zeros((n, 3))
        return ImuOutput(f.copy(), w.copy(), zn, zn.copy(), z3, z3.copy(), z3.copy())
    model.validate()
    if n < 2:
        raise ValueError("corrupt() needs at least two samples (the first interval is t[1] - t[0])")
    dt = np.diff(t)
    if not np.all(dt > 0.0):
        raise ValueError("sample times t must be strictly increasing")
    nz = model.noise

    # Constant errors of this realisation (fixed draw order: reproducible per seed).
    M_a = (
        np.diag(rng.standard_normal(3) * model.accelerometer_scale_factor_sigma)
        + _off_diagonal(rng, model.accelerometer_misalignment_sigma)
        + _off_diagonal(rng, model.accelerometer_cross_axis_sigma)
    )
    M_g = np.diag(rng.standard_normal(3) * model.gyroscope_scale_factor_sigma) + _off_diagonal(
        rng, model.gyroscope_misalignment_sigma
    )
    S_g = rng.standard_normal((3, 3)) * model.gyroscope_g_sensitivity_sigma
    b_a0 = rng.standard_normal(3) * nz.accelerometer_bias_sigma
    b_g0 = rng.standard_normal(3) * nz.gyroscope_bias_sigma

    # Time-varying errors.
    z_na, z_ng, z_ba, z_bg = (rng.standard_normal((n, 3)) for _ in range(4))
    inv_sqrt_dt = 1.0 / np.sqrt(np.concatenate([dt[:1], dt]))[:, None]
    n_a = nz.accelerometer_noise_density * inv_sqrt_dt * z_na
    n_g = nz.gyroscope_noise_density * inv_sqrt_dt * z_ng

    def in_run(q: float, zb: NDArray) -> NDArray:
        if model.bias_model == "random_walk":
            inc = q * np.sqrt(dt)[:, None] * zb[1:]
            return np.concatenate([np.zeros((1, 3)), np.cumsum(inc, axis=0)])
        tau = model.bias_correlation_time
        return gauss_markov(t, q * math.sqrt(tau / 2.0), tau, zb, x0=0.0)

    b_a = b_a0 + in_run(nz.accelerometer_random_walk, z_ba)
    b_g = b_g0 + in_run(nz.gyroscope_random_walk, z_bg)
    if model.bias_instability:
        grade = next((g for g in GRADES if _PRESETS[g].noise == nz), None)
        es = _ERROR_STATES[grade] if grade is not None else ImuErrorStates()
        gm_rng = np.random.Generator(rng.bit_generator.jumped())
        for b, sigma, tau in (
            (b_a, es.accelerometer_bias_instability, es.accelerometer_bias_correlation_time),
            (b_g, es.gyroscope_bias_instability, es.gyroscope_bias_correlation_time),
        ):
            if sigma > 0.0 and 0.0 < tau < math.inf:
                z = gm_rng.standard_normal((n, 3))
                b += gauss_markov(t, sigma, tau, z, x0=sigma * z[0])

    eye = np.eye(3)
    f_meas = f @ (eye + M_a).T + b_a + n_a
    w_meas = w @ (eye + M_g).T + f @ S_g.T + b_g + n_g
    return ImuOutput(f_meas, w_meas, b_a, b_g, M_a, M_g, S_g)


#: The filter's view of each grade (:meth:`ImuErrorStates.preset`). Scale-factor sigmas are those of
#: the simulator's preset; ``scale_factors`` says whether the filter estimates them by default
#: (measured with ``make eval``: where they pay). Bias instability: datasheet-typical figures
#: (Groves table 4.1 ranges; MEMS ~ 10-30 deg/h, tactical ~ 0.1-1 deg/h), correlation times
#: of the Allan-deviation minimum.
_ERROR_STATES: dict[str, ImuErrorStates] = {
    "consumer": ImuErrorStates(
        scale_factors=True,
        accelerometer_scale_sigma=10000.0 * PPM,
        gyroscope_scale_sigma=10000.0 * PPM,
        accelerometer_bias_instability=0.1 * MILLI_G,
        gyroscope_bias_instability=20.0 * DEG_PER_H,
        accelerometer_bias_correlation_time=100.0,
        gyroscope_bias_correlation_time=100.0,
        gyroscope_misalignment_sigma=5.0 * MRAD,
        bias_states=True,
    ),
    "industrial": ImuErrorStates(
        scale_factors=False,
        accelerometer_scale_sigma=300.0 * PPM,
        gyroscope_scale_sigma=300.0 * PPM,
        accelerometer_bias_instability=0.03 * MILLI_G,
        gyroscope_bias_instability=1.0 * DEG_PER_H,
        accelerometer_bias_correlation_time=300.0,
        gyroscope_bias_correlation_time=300.0,
        gyroscope_misalignment_sigma=0.3 * MRAD,
    ),
    "tactical": ImuErrorStates(
        scale_factors=False,
        accelerometer_scale_sigma=100.0 * PPM,
        gyroscope_scale_sigma=100.0 * PPM,
        accelerometer_bias_instability=0.01 * MILLI_G,
        gyroscope_bias_instability=0.1 * DEG_PER_H,
        accelerometer_bias_correlation_time=600.0,
        gyroscope_bias_correlation_time=600.0,
        gyroscope_misalignment_sigma=0.1 * MRAD,
    ),
    "navigation": ImuErrorStates(
        scale_factors=False,
        accelerometer_scale_sigma=10.0 * PPM,
        gyroscope_scale_sigma=5.0 * PPM,
        accelerometer_bias_instability=1.0 * MICRO_G,
        gyroscope_bias_instability=0.002 * DEG_PER_H,
        accelerometer_bias_correlation_time=3600.0,
        gyroscope_bias_correlation_time=3600.0,
        gyroscope_misalignment_sigma=0.02 * MRAD,
    ),
}


def compensate(x_meas: NDArray, bias: NDArray, scale: NDArray | None) -> NDArray:
    """Remove the estimated bias and scale-factor error from a measured vector (Groves eq. 4.16 inverted).

    ``x = (x_meas - b) / (1 + s)`` per axis (``s`` None or zero: ``x_meas - b``).

    Parameters
    ----------
    x_meas : ndarray, shape (3,)
        Measured specific force (m/s^2) or angular rate (rad/s), body frame.
    bias : ndarray, shape (3,)
        Bias estimate, same unit.
    scale : ndarray, shape (3,) or None
        Scale-factor error estimate, fraction.
    """
    x = x_meas - bias
    return x if scale is None else x / (1.0 + scale)
