"""A textbook loosely coupled INS/GNSS filter: the independent reference of issue 23.

Written afresh from Groves, *Principles of GNSS, Inertial, and Multisensor Integrated
Navigation Systems*, 2nd ed., Artech House, 2013 (chapters 2, 5 and 14), numpy only and
without any of insgps_ros (no import of the package, none of its filter code read), so
that where it and ``FusionComponent`` disagree on the same inputs, one of them is wrong.

* Strapdown in the local navigation frame (Groves section 5.4): attitude with the Earth and
  transport rates, the specific-force frame transformation of eq. 5.84-5.86, velocity eq. 5.54,
  curvilinear position eq. 5.56; WGS-84 and the Somigliana normal gravity of eq. 2.134,
  2.139 and 2.140.
* Closed-loop error-state EKF (Groves section 14.2.4, 14.3), 15 states (position, velocity,
  attitude, accelerometer and gyro biases) or 21 (also the accelerometer and gyro scale
  factors), the covariance propagated at every IMU sample with the first- or second-order
  transition matrix (eq. 14.72) and the process noise of the noise densities (eq. 14.82).
  Biases as random walks or first-order Gauss-Markov processes (section 14.2.7).
* Loosely coupled GNSS position update with the lever arm (section 14.5, eq. 14.110-14.114),
  Joseph form (eq. 3.58), no innovation gate.
* A Rauch-Tung-Striebel backward pass over the update epochs (section 3.4.3) for a whole-data
  reference of the states at a given instant.

Frames and conventions
----------------------
``n``: local North-East-Down at the IMU; ``b``: the body frame Forward-Right-Down (base_link
FRD). Inputs follow the project's ``/imu/data``: specific force and angular rate in the IMU's own
frame, FLU; they are rotated into base_link by the mounting (``mounting_rpy``, the IMU's roll,
pitch, yaw in base_link, REP-103, so ``C_imu^base = Rz(yaw) Ry(pitch) Rx(roll)``) and flipped to
FRD. The lever arm is given in base_link FLU. Attitudes are ``C_b^n`` (FRD to NED), Euler angles
roll, pitch, yaw (Groves eq. 2.22; yaw clockwise from North).

Error state, in this order (NED metres for the position error, as in most implementations;
Groves writes it in latitude, longitude and height, the same to first order)::

    x = [dr^n (3), dv^n (3), psi^n (3), x_ba (3), x_bg (3)(, x_sa (3), x_sg (3))]

``dr``, ``dv``: estimate minus truth; ``psi``: attitude error, ``C_hat = (I + [psi x]) C``;
``x_ba``, ``x_bg``, ``x_sa``, ``x_sg``: the residual sensor errors, truth minus estimate (what
the compensated output still carries). The feedback after an update (Groves eq. 14.7-14.10):
``r -= dr``, ``v -= dv``, ``C = (I - [psi x]) C``, ``b += x_b``, ``s += x_s``.

Sensor model (Groves eq. 4.16-4.17, per axis): ``f_meas = (1 + s_a) f + b_a + w_a``,
compensated as ``f = (f_meas - b_a_hat) / (1 + s_a_hat)``; the same for the gyros.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

# ------------------------------------------------------------------------------------- WGS-84
R_0 = 6378137.0  #: equatorial radius, m (Groves table 2.1)
FLATTENING = 1.0 / 298.257223563
E2 = FLATTENING * (2.0 - FLATTENING)  #: eccentricity squared
R_P = R_0 * (1.0 - FLATTENING)  #: polar radius, m
OMEGA_IE = 7.292115e-5  #: Earth rotation rate, rad/s
MU = 3.986004418e14  #: Earth gravitational constant, m^3/s^2
_M = OMEGA_IE**2 * R_0**2 * R_P / MU  # the m of Groves eq. 2.139
_I3 = np.eye(3)
#: ENU <-> NED (its own inverse).
ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: FLU <-> FRD (its own inverse).
FLU_FRD = np.diag([1.0, -1.0, -1.0])


def radii(L: float) -> tuple[float, float]:
    """Meridian and transverse radii of curvature ``R_N``, ``R_E`` at latitude ``L`` (rad), m.

    Groves eq. 2.105 and 2.106.
    """
    s2 = math.sin(L) ** 2
    d = 1.0 - E2 * s2
    return R_0 * (1.0 - E2) / d**1.5, R_0 / math.sqrt(d)


def gravity_ned(L: float, h: float) -> NDArray:
    """Acceleration due to gravity (gravitation plus centrifugal), NED, m/s^2.

    Somigliana normal gravity on the ellipsoid (Groves eq. 2.134) scaled with height
    (eq. 2.139), and the small north component of eq. 2.140.

    Parameters
    ----------
    L, h : float
        Geodetic latitude (rad) and ellipsoidal height (m).
    """
    s2 = math.sin(L) ** 2
    g0 = 9.7803253359 * (1.0 + 0.001931853 * s2) / math.sqrt(1.0 - E2 * s2)
    g_d = g0 * (1.0 - 2.0 / R_0 * (1.0 + FLATTENING + _M) * h + 3.0 / R_0**2 * h * h)
    return np.array([-8.08e-9 * h * math.sin(2.0 * L), 0.0, g_d])


def geocentric_radius(L: float) -> float:
    """Geocentric radius of the ellipsoid surface at geodetic latitude ``L``, m (Groves eq. 2.137)."""
    _, R_E = radii(L)
    return R_E * math.sqrt(math.cos(L) ** 2 + (1.0 - E2) ** 2 * math.sin(L) ** 2)


def geodetic_to_ecef(L: float, lam: float, h: float) -> NDArray:
    """Geodetic latitude, longitude (rad), height (m) to ECEF, m (Groves eq. 2.112)."""
    _, R_E = radii(L)
    cL, sL = math.cos(L), math.sin(L)
    return np.array(
        [(R_E + h) * cL * math.cos(lam), (R_E + h) * cL * math.sin(lam), ((1.0 - E2) * R_E + h) * sL]
    )


def ecef_to_geodetic(r: NDArray) -> tuple[float, float, float]:
    """ECEF (m) to geodetic latitude, longitude (rad) and height (m), by fixed-point iteration."""
    x, y, z = (float(c) for c in r)
    p = math.hypot(x, y)
    lam = math.atan2(y, x)
    L = math.atan2(z, p * (1.0 - E2))
    h = 0.0
    for _ in range(8):
        _, R_E = radii(L)
        h = p / math.cos(L) - R_E
        L = math.atan2(z, p * (1.0 - E2 * R_E / (R_E + h)))
    return L, lam, h


def C_e_n(L: float, lam: float) -> NDArray:
    """ECEF to NED rotation at latitude ``L``, longitude ``lam`` (Groves eq. 2.150)."""
    sL, cL, sl, cl = math.sin(L), math.cos(L), math.sin(lam), math.cos(lam)
    return np.array([[-sL * cl, -sL * sl, cL], [-sl, cl, 0.0], [-cL * cl, -cL * sl, -sL]])


def skew(v: NDArray) -> NDArray:
    """Skew-symmetric matrix ``[v x]`` (Groves eq. 2.50)."""
    x, y, z = (float(c) for c in v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rodrigues(a: NDArray) -> NDArray:
    """Rotation matrix of the rotation vector ``a``, rad (Groves eq. 2.178 / 5.73)."""
    m2 = float(a @ a)
    S = skew(a)
    if m2 < 1e-16:
        return _I3 + S + 0.5 * S @ S
    m = math.sqrt(m2)
    return _I3 + math.sin(m) / m * S + (1.0 - math.cos(m)) / m2 * S @ S


def euler_to_dcm(roll: float, pitch: float, yaw: float) -> NDArray:
    """``C_b^n`` of roll, pitch, yaw (rad): ``Rz(yaw) Ry(pitch) Rx(roll)`` (Groves eq. 2.22 transposed).

    The same expression maps REP-103 roll, pitch, yaw of a FLU frame to ``C`` into ENU.
    """
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return np.array(
        [
            [cp * cy, -cr * sy + sr * sp * cy, sr * sy + cr * sp * cy],
            [cp * sy, cr * cy + sr * sp * sy, -sr * cy + cr * sp * sy],
            [-sp, sr * cp, cr * cp],
        ]
    )


def dcm_to_euler(C: NDArray) -> NDArray:
    """Roll, pitch, yaw (rad) of ``C_b^n`` (Groves eq. 2.23), shape (..., 3)."""
    C = np.asarray(C)
    roll = np.arctan2(C[..., 2, 1], C[..., 2, 2])
    pitch = -np.arcsin(np.clip(C[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(C[..., 1, 0], C[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def level(f_b: NDArray) -> tuple[float, float]:
    """Roll and pitch (rad) from the mean specific force at rest, body FRD, m/s^2 (Groves eq. 5.101)."""
    fx, fy, fz = (float(c) for c in f_b)
    return math.atan2(-fy, -fz), math.atan(fx / math.hypot(fy, fz))


def level_in_motion(t: NDArray, f_b: NDArray, w_b: NDArray) -> tuple[float, float]:
    """Roll and pitch (rad) at ``t[-1]`` from specific force averaged while the body rotates.

    Quasi-stationary coarse levelling (Groves section 5.6.1) of a platform that rolls and pitches
    about a fixed position (a vessel in waves at its mooring): every sample of the specific force
    is rotated into the body frame at the end of the window with the attitude the gyros give
    (``C_{b(k-1)}^{b(end)} = C_{b(k)}^{b(end)} C_{b(k-1)}^{b(k)}``, eq. 5.73), the rotated samples
    are averaged, and the mean is levelled (eq. 5.101). The Earth rate over the window is neglected
    (about 1e-4 rad per second of window).

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s (sample k is the mean over ``(t[k-1], t[k]]``).
    f_b, w_b : ndarray, shape (N, 3)
        Specific force (m/s^2) and angular rate (rad/s), body FRD.
    """
    R = _I3.copy()  # C_{b(k)}^{b(end)}
    total = np.zeros(3)
    for k in range(len(t) - 1, 0, -1):
        total += R @ f_b[k]
        R = R @ rodrigues(w_b[k] * (t[k] - t[k - 1])).T
    return level(total)


def imu_to_body(mounting_rpy: NDArray) -> NDArray:
    """The rotation from the IMU's frame (FLU) to the body frame FRD for a mounting (rad, REP-103)."""
    return FLU_FRD @ euler_to_dcm(*(float(a) for a in mounting_rpy))


# ----------------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class ImuFigures:
    """The sensor figures the filter is told, SI, per axis (the project's ``ImuNoise`` fields and more).

    Attributes
    ----------
    gyroscope_noise_density : float
        Angle random walk, rad/s/sqrt(Hz).
    gyroscope_random_walk : float
        Gyro bias random-walk density, rad/s^2/sqrt(Hz).
    accelerometer_noise_density : float
        Velocity random walk, m/s^2/sqrt(Hz).
    accelerometer_random_walk : float
        Accelerometer bias random-walk density, m/s^3/sqrt(Hz).
    gyroscope_bias_sigma, accelerometer_bias_sigma : float
        Turn-on bias 1-sigma (the initial bias covariance), rad/s and m/s^2.
    gyroscope_bias_instability, accelerometer_bias_instability : float
        1-sigma of a first-order Gauss-Markov in-run bias (rad/s, m/s^2); 0: none.
    gyroscope_bias_correlation_time, accelerometer_bias_correlation_time : float
        Its correlation time, s.
    gyroscope_scale_sigma, accelerometer_scale_sigma : float
        Scale-factor error 1-sigma, fraction (the 21-state filter's initial covariance).
    """

    gyroscope_noise_density: float
    gyroscope_random_walk: float
    accelerometer_noise_density: float
    accelerometer_random_walk: float
    gyroscope_bias_sigma: float
    accelerometer_bias_sigma: float
    gyroscope_bias_instability: float = 0.0
    accelerometer_bias_instability: float = 0.0
    gyroscope_bias_correlation_time: float = math.inf
    accelerometer_bias_correlation_time: float = math.inf
    gyroscope_scale_sigma: float = 0.0
    accelerometer_scale_sigma: float = 0.0


@dataclass(frozen=True)
class Options:
    """How the filter is built.

    Attributes
    ----------
    scale_factors : bool
        21 states (with the accelerometer and gyro scale factors) instead of 15.
    bias_model : {"random_walk", "gauss_markov"}
        ``random_walk``: the bias states are random walks driven by the random-walk density
        plus the Gauss-Markov instability taken as white driving noise of PSD
        ``2 sigma^2 / tau`` (Groves eq. 14.90 for short spans; it over-bounds beyond ``tau``).
        ``gauss_markov``: the bias states are first-order Gauss-Markov processes of correlation
        time ``*_bias_correlation_time`` (``F = -1/tau``, Groves section 14.2.7) driven by the
        same PSD.
    phi_order : {1, 2}
        Order of the transition matrix ``Phi = I + F tau (+ F^2 tau^2 / 2)`` (Groves eq. 14.72).
    lever_arm : ndarray, shape (3,)
        IMU origin to antenna, base_link FLU, m.
    mounting_rpy : ndarray, shape (3,)
        Roll, pitch, yaw of the IMU in base_link, rad (REP-103).
    """

    scale_factors: bool = False
    bias_model: str = "random_walk"
    phi_order: int = 2
    lever_arm: NDArray = field(default_factory=lambda: np.zeros(3))
    mounting_rpy: NDArray = field(default_factory=lambda: np.zeros(3))


@dataclass
class InitialState:
    """The navigation solution the filter starts from, at time ``t``, and its 1-sigma.

    Attributes
    ----------
    t : float
        Time of the state, s; the first IMU sample used is the first stamped after it.
    lat, lon, h : float
        Geodetic latitude, longitude (rad) and height (m) of the IMU.
    v_ned : ndarray, shape (3,)
        Velocity over ground, NED, m/s.
    C_b_n : ndarray, shape (3, 3)
        Attitude, base_link FRD to NED.
    sigma_r, sigma_v : ndarray, shape (3,)
        Position (NED, m) and velocity (NED, m/s) 1-sigma.
    sigma_psi : ndarray, shape (3,)
        Attitude 1-sigma about North, East, Down (tilt, tilt, heading), rad.
    b_a, b_g : ndarray, shape (3,)
        Initial bias estimates, body FRD, m/s^2 and rad/s.
    levelled : bool
        The tilt comes from levelling the accelerometers (Groves eq. 5.101), so its error is the
        one that cancels the horizontal accelerometer bias: ``psi_N = -(C x_ba)_E / g``,
        ``psi_E = (C x_ba)_N / g`` (Groves section 14.3.1). The initial covariance then carries
        that part of the tilt, correlated with the bias, plus ``sigma_psi[:2]`` besides it.
    """

    t: float
    lat: float
    lon: float
    h: float
    v_ned: NDArray
    C_b_n: NDArray
    sigma_r: NDArray
    sigma_v: NDArray
    sigma_psi: NDArray
    b_a: NDArray = field(default_factory=lambda: np.zeros(3))
    b_g: NDArray = field(default_factory=lambda: np.zeros(3))
    levelled: bool = False


@dataclass
class Fixes:
    """GNSS position fixes of the antenna (NaN rows are skipped).

    Attributes
    ----------
    t : ndarray, shape (M,)
        Fix times, s, increasing.
    lat, lon, alt : ndarray, shape (M,)
        Geodetic latitude, longitude (rad), ellipsoidal height (m).
    cov_enu : ndarray, shape (M, 3, 3)
        Position covariance in ENU, m^2 (as ``sensor_msgs/NavSatFix`` gives it).
    """

    t: NDArray
    lat: NDArray
    lon: NDArray
    alt: NDArray
    cov_enu: NDArray


# ---------------------------------------------------------------------------------- filter
R, V, PSI, BA, BG, SA, SG = (slice(3 * i, 3 * i + 3) for i in range(7))


@dataclass
class Epoch:
    """The filter at an update epoch: the corrected state and what the smoother needs.

    ``P`` is the covariance after the update; ``P_prior`` before it; ``Phi`` the transition
    matrix from the previous epoch (product of the per-sample ones); ``dx`` the correction
    applied (relative to the propagated state). ``P_prior``, ``Phi`` are kept only with
    ``run(..., smoother=True)``.
    """

    t: float
    lat: float
    lon: float
    h: float
    v: NDArray
    C: NDArray
    b_a: NDArray
    b_g: NDArray
    s_a: NDArray
    s_g: NDArray
    P: NDArray
    dx: NDArray
    P_prior: NDArray | None = None
    Phi: NDArray | None = None
    innovation: NDArray | None = None


@dataclass
class Result:
    """The filter's output.

    Attributes
    ----------
    t : ndarray, shape (N,)
        IMU sample times, s.
    lat, lon, h : ndarray, shape (N,)
        Position of the IMU after each sample (and the updates at or before it), rad, rad, m.
    v_ned : ndarray, shape (N, 3)
        Velocity, NED, m/s.
    C_b_n : ndarray, shape (N, 3, 3)
        Attitude, base_link FRD to NED.
    epochs : list of Epoch
        The initial state, then every update (biases, scale factors, covariance).
    imu_to_body : ndarray, shape (3, 3)
        Rotation of the IMU's FLU axes into the body FRD axes (biases are in body FRD:
        ``imu_to_body.T @ b`` is the bias in the IMU's frame).
    """

    t: NDArray
    lat: NDArray
    lon: NDArray
    h: NDArray
    v_ned: NDArray
    C_b_n: NDArray
    epochs: list[Epoch]
    imu_to_body: NDArray

    def epoch_at(self, t: float) -> Epoch:
        """The last epoch at or before ``t``."""
        times = np.array([e.t for e in self.epochs])
        return self.epochs[int(np.searchsorted(times, t + 1e-9, side="right")) - 1]


class TextbookFilter:
    """The closed-loop loosely coupled filter (see the module docstring).

    Parameters
    ----------
    init : InitialState
    figures : ImuFigures
    options : Options
    """

    def __init__(self, init: InitialState, figures: ImuFigures, options: Options | None = None) -> None:
        self.o = options or Options()
        self.n = 21 if self.o.scale_factors else 15
        self.M = imu_to_body(self.o.mounting_rpy)
        self.lever_b = FLU_FRD @ np.asarray(self.o.lever_arm, dtype=float)
        self.t = float(init.t)
        self.L, self.lam, self.h = float(init.lat), float(init.lon), float(init.h)
        self.v = np.array(init.v_ned, dtype=float)
        self.C = np.array(init.C_b_n, dtype=float)
        self.b_a, self.b_g = np.array(init.b_a, dtype=float), np.array(init.b_g, dtype=float)
        self.s_a, self.s_g = np.zeros(3), np.zeros(3)
        fg = figures
        p0 = [init.sigma_r, init.sigma_v, init.sigma_psi]
        p0 += [np.full(3, fg.accelerometer_bias_sigma), np.full(3, fg.gyroscope_bias_sigma)]
        if self.o.scale_factors:
            p0 += [np.full(3, fg.accelerometer_scale_sigma), np.full(3, fg.gyroscope_scale_sigma)]
        self.P = np.diag(np.concatenate(p0) ** 2)
        if init.levelled:  # tilt = G x_ba + the rest (see InitialState.levelled)
            g = float(gravity_ned(self.L, self.h)[2])
            G = np.zeros((3, 3))
            G[0], G[1] = -self.C[1] / g, self.C[0] / g
            P_ba = self.P[BA, BA]
            self.P[PSI, PSI] += G @ P_ba @ G.T
            self.P[PSI, BA] = G @ P_ba
            self.P[BA, PSI] = self.P[PSI, BA].T

        def gm_psd(sigma: float, tau: float) -> float:
            return 2.0 * sigma * sigma / tau if sigma > 0.0 and 0.0 < tau < math.inf else 0.0

        # Continuous-time PSDs of the noise on each state (Groves eq. 14.82 before the * tau).
        q_ba = fg.accelerometer_random_walk**2 + gm_psd(
            fg.accelerometer_bias_instability, fg.accelerometer_bias_correlation_time
        )
        q_bg = fg.gyroscope_random_walk**2 + gm_psd(
            fg.gyroscope_bias_instability, fg.gyroscope_bias_correlation_time
        )
        q = np.zeros(self.n)
        q[V] = fg.accelerometer_noise_density**2
        q[PSI] = fg.gyroscope_noise_density**2
        q[BA], q[BG] = q_ba, q_bg
        self.q = q
        self.beta = np.zeros(self.n)  # Gauss-Markov 1/tau of each state (0: random walk)
        if self.o.bias_model == "gauss_markov":
            for sl, tau in (
                (BA, fg.accelerometer_bias_correlation_time),
                (BG, fg.gyroscope_bias_correlation_time),
            ):
                self.beta[sl] = 1.0 / tau if 0.0 < tau < math.inf else 0.0
        elif self.o.bias_model != "random_walk":
            raise ValueError(f"bias_model must be random_walk or gauss_markov, got {self.o.bias_model!r}")
        if self.o.phi_order not in (1, 2):
            raise ValueError(f"phi_order must be 1 or 2, got {self.o.phi_order!r}")
        self.F = np.zeros((self.n, self.n))
        self.Phi_acc = np.eye(self.n)
        self.f_b = np.zeros(3)  # last compensated specific force and rate, body FRD
        self.w_b = np.zeros(3)

    # ------------------------------------------------------------------------------ strapdown
    def compensate(self, f_imu: NDArray, w_imu: NDArray) -> tuple[NDArray, NDArray]:
        """Body-FRD specific force and rate from an IMU sample (FLU, IMU frame), errors removed."""
        f = (self.M @ f_imu - self.b_a) / (1.0 + self.s_a)
        w = (self.M @ w_imu - self.b_g) / (1.0 + self.s_g)
        return f, w

    def mechanise(self, f_b: NDArray, w_b: NDArray, tau: float) -> None:
        """One strapdown step over ``tau`` s with the mean specific force and rate (Groves section 5.4).

        Attitude: ``C(+) = (I - Omega_in tau) C(-) C_{b+}^{b-}``, the body rotation exact (eq. 5.73),
        the navigation-frame rotation to first order (eq. 5.76; Earth and transport rates are
        1e-4 rad/s, so the neglected term is 1e-12 per step); specific force: ``f^n = C_bar f^b``
        (eq. 5.84-5.86);
        velocity: eq. 5.54; position: eq. 5.56.
        """
        L, h, v, C = self.L, self.h, self.v, self.C
        sL, cL = math.sin(L), math.cos(L)
        R_N, R_E = radii(L)
        vN, vE, vD = v.tolist()
        w_ie = (OMEGA_IE * cL, 0.0, -OMEGA_IE * sL)  # eq. 5.41
        w_en = (vE / (R_E + h), -vN / (R_N + h), -vE * sL / cL / (R_E + h))  # eq. 5.44
        Om_in = skew(np.add(w_ie, w_en))
        alpha = w_b * tau
        m2 = float(alpha @ alpha)
        S = skew(alpha)
        S2 = S @ S
        if m2 > 1e-16:
            m = math.sqrt(m2)
            a1, a2 = (1.0 - math.cos(m)) / m2, (1.0 - math.sin(m) / m) / m2
            r1, r2 = math.sin(m) / m, a1
        else:
            a1, a2, r1, r2 = 0.5, 1.0 / 6.0, 1.0, 0.5
        OmC = Om_in @ C
        C_bar = C @ (_I3 + a1 * S + a2 * S2) - (0.5 * tau) * OmC  # eq. 5.84-5.86
        f_n = C_bar @ f_b
        # eq. 5.73 (body rotation, exact) and the nav-frame rotation (eq. 5.76, to first order in tau)
        self.C = C @ (_I3 + r1 * S + r2 * S2) - tau * (OmC @ (_I3 + r1 * S + r2 * S2))
        # eq. 5.54: Coriolis and transport-rate term (Omega_en + 2 Omega_ie) v
        wx, wy, wz = w_en[0] + 2.0 * w_ie[0], w_en[1], w_en[2] + 2.0 * w_ie[2]
        cor = np.array([wy * vD - wz * vE, wz * vN - wx * vD, wx * vE - wy * vN])
        v_new = v + (f_n + gravity_ned(L, h) - cor) * tau
        vN1, vE1, vD1 = v_new.tolist()
        h_new = h - 0.5 * tau * (vD + vD1)  # eq. 5.56
        L_new = L + 0.5 * tau * (vN / (R_N + h) + vN1 / (R_N + h_new))
        R_E_new = radii(L_new)[1]
        self.lam += 0.5 * tau * (vE / ((R_E + h) * cL) + vE1 / ((R_E_new + h_new) * math.cos(L_new)))
        self.L, self.h, self.v = L_new, h_new, v_new

    # ----------------------------------------------------------------------------- covariance
    def system_matrix(self, f_b: NDArray, w_b: NDArray) -> NDArray:
        """The error-state system matrix ``F`` at the current state (Groves eq. 14.63-14.71).

        Groves writes the position error as latitude, longitude and height; here the partial
        derivatives with respect to those are taken in the same way and mapped to the NED-metre
        position error by ``T = d(L, lambda, h) / d(r_N, r_E, r_D)``:

        * attitude: ``F_psi,psi = -[w_in x]``, ``F_psi,v = -d w_en / d v``,
          ``F_psi,r = -(d w_ie / dp + d w_en / dp) T``, ``F_psi,bg = C``, ``F_psi,sg = C diag(w)``
          (both divided by ``1 + s_g``, the compensation's factor; the same for the accelerometers);
        * velocity: ``F_v,psi = -[(C f) x]``, ``F_v,v = -[(2 w_ie + w_en) x] + [v x] d w_en / d v``,
          ``F_v,r = ([v x] (2 d w_ie / dp + d w_en / dp) + d g / dp) T`` (with
          ``d g_D / dh = -2 g / r_eS`` as Groves, and the small latitude and north-component terms
          of the gravity model), ``F_v,ba = C``, ``F_v,sa = C diag(f)``;
        * position: ``F_r,v = I`` and ``F_r,r`` from differentiating the NED-metre error
          ``((R_N + h) dL, (R_E + h) cos L dlambda, -dh)`` along eq. 5.56;
        * sensor states: ``-1/tau`` on the diagonal for Gauss-Markov biases, else 0.
        """
        L, h, v, C = self.L, self.h, self.v, self.C
        sL, cL = math.sin(L), math.cos(L)
        tL = sL / cL
        R_N, R_E = radii(L)
        rn, re = R_N + h, R_E + h
        vN, vE, vD = float(v[0]), float(v[1]), float(v[2])
        w_ie = np.array([OMEGA_IE * cL, 0.0, -OMEGA_IE * sL])
        w_en = np.array([vE / re, -vN / rn, -vE * tL / re])
        dwen_dv = np.array([[0.0, 1.0 / re, 0.0], [-1.0 / rn, 0.0, 0.0], [0.0, -tL / re, 0.0]])
        # Columns: d/dL, d/dlambda, d/dh.
        dwie_dp = np.array([[-OMEGA_IE * sL, 0.0, 0.0], [0.0, 0.0, 0.0], [-OMEGA_IE * cL, 0.0, 0.0]])
        dwen_dp = np.array(
            [[0.0, 0.0, -vE / re**2], [0.0, 0.0, vN / rn**2], [-vE / (re * cL * cL), 0.0, vE * tL / re**2]]
        )
        g_d = gravity_ned(L, h)[2]
        # The gravity model (eq. 2.134, 2.139, 2.140) differentiated; Groves's F keeps the vertical
        # gradient only, as -2 g / r_eS, which is this to 0.7 %.
        g0 = g_d / (1.0 - 2.0 / R_0 * (1.0 + FLATTENING + _M) * h + 3.0 / R_0**2 * h * h)
        dg_dp = np.zeros((3, 3))
        dg_dp[0, 0] = -8.08e-9 * h * 2.0 * math.cos(2.0 * L)
        dg_dp[0, 2] = -8.08e-9 * math.sin(2.0 * L)
        dg_dp[2, 0] = (
            g_d * sL * cL * (2.0 * 0.001931853 / (1.0 + 0.001931853 * sL * sL) + E2 / (1.0 - E2 * sL * sL))
        )
        dg_dp[2, 2] = -g0 * (2.0 / R_0 * (1.0 + FLATTENING + _M) - 6.0 * h / R_0**2)
        T = np.diag([1.0 / rn, 1.0 / (re * cL), -1.0])
        F = self.F
        F[:] = 0.0
        F[R, R] = [
            [-vD / rn, 0.0, vN / rn],
            [vE * tL / rn, -vD / re - vN * tL / rn, vE / re],
            [0.0, 0.0, 0.0],
        ]
        F[R, V] = _I3
        V_x = skew(v)
        F[V, R] = (V_x @ (2.0 * dwie_dp + dwen_dp) + dg_dp) @ T
        F[V, V] = -skew(2.0 * w_ie + w_en) + V_x @ dwen_dv
        F[V, PSI] = -skew(C @ f_b)
        # The residual errors pass through the compensation f = (f_meas - b) / (1 + s): a residual
        # bias x_b gives x_b / (1 + s), a residual scale factor x_s gives f x_s / (1 + s).
        ka, kg = 1.0 / (1.0 + self.s_a), 1.0 / (1.0 + self.s_g)
        F[V, BA] = C * ka  # C diag(1 / (1 + s_a))
        F[PSI, R] = -(dwie_dp + dwen_dp) @ T
        F[PSI, V] = -dwen_dv
        F[PSI, PSI] = -skew(w_ie + w_en)
        F[PSI, BG] = C * kg
        if self.n == 21:
            F[V, SA] = C * (f_b * ka)  # C diag(f / (1 + s_a))
            F[PSI, SG] = C * (w_b * kg)
        F[np.arange(self.n), np.arange(self.n)] -= self.beta
        return F

    def propagate(self, f_imu: NDArray, w_imu: NDArray, t: float, keep_phi: bool = False) -> None:
        """An IMU sample stamped ``t`` (mean over the interval since the last one): state and covariance.

        ``Phi = I + F tau + (F tau)^2 / 2`` (Groves eq. 14.72; first order with ``phi_order=1``),
        ``Q = diag(PSDs) tau`` (eq. 14.82), ``P = Phi P Phi^T + Q`` (eq. 3.11), every sample.
        """
        tau = t - self.t
        if tau <= 0.0:
            return
        f_b, w_b = self.compensate(f_imu, w_imu)
        self.f_b, self.w_b = f_b, w_b
        F = self.system_matrix(f_b, w_b)  # at the state before the step
        self.mechanise(f_b, w_b, tau)
        Ft = F * tau
        Phi = np.eye(self.n) + Ft
        if self.o.phi_order == 2:
            Phi += 0.5 * Ft @ Ft
        P = Phi @ self.P @ Phi.T
        P[np.diag_indices(self.n)] += self.q * tau
        self.P = 0.5 * (P + P.T)
        if keep_phi:
            self.Phi_acc = Phi @ self.Phi_acc
        self.t = t

    # --------------------------------------------------------------------------------- update
    def update(self, t_fix: float, lat: float, lon: float, alt: float, cov_enu: NDArray) -> tuple:
        """GNSS position update with the lever arm (Groves section 14.5), Joseph form (eq. 3.58).

        Innovation (NED metres): the fix minus the predicted antenna position
        ``r_hat + C l^b + v_hat (t_fix - t)`` (eq. 14.110-14.111, the state taken to the fix
        time with the velocity). ``H = [-I, 0, [(C l^b) x], 0, ...]`` (eq. 14.114, the signs for
        the error state here). The correction is fed back at once and the error state reset.

        Returns
        -------
        dx : ndarray, shape (n,)
            The correction applied.
        P_prior : ndarray, shape (n, n)
        innovation : ndarray, shape (3,)
        """
        R_N, R_E = radii(self.L)
        cL = math.cos(self.L)
        lever_n = self.C @ self.lever_b
        dt = t_fix - self.t
        dz = np.array(
            [(lat - self.L) * (R_N + self.h), (lon - self.lam) * (R_E + self.h) * cL, -(alt - self.h)]
        )
        dz -= lever_n + self.v * dt
        H = np.zeros((3, self.n))
        H[:, R] = -_I3
        H[:, PSI] = skew(lever_n)
        Rm = ENU_NED @ np.asarray(cov_enu, dtype=float) @ ENU_NED
        P = self.P
        PHt = P @ H.T
        K = PHt @ np.linalg.inv(H @ PHt + Rm)
        dx = K @ dz
        IKH = np.eye(self.n) - K @ H
        P_prior = P
        self.P = IKH @ P @ IKH.T + K @ Rm @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        self.apply(dx)
        return dx, P_prior, dz

    def apply(self, dx: NDArray) -> None:
        """Closed-loop correction of the navigation solution and sensor errors by ``dx`` (eq. 14.7-14.10)."""
        R_N, R_E = radii(self.L)
        self.L -= dx[0] / (R_N + self.h)
        self.lam -= dx[1] / ((R_E + self.h) * math.cos(self.L))
        self.h += dx[2]
        self.v = self.v - dx[V]
        self.C = rodrigues(-dx[PSI]) @ self.C
        self.b_a = self.b_a + dx[BA]
        self.b_g = self.b_g + dx[BG]
        if self.n == 21:
            self.s_a = self.s_a + dx[SA]
            self.s_g = self.s_g + dx[SG]

    def epoch(self, dx: NDArray, P_prior: NDArray | None = None, innovation: NDArray | None = None) -> Epoch:
        """The current state as an :class:`Epoch`."""
        return Epoch(
            self.t,
            self.L,
            self.lam,
            self.h,
            self.v.copy(),
            self.C.copy(),
            self.b_a.copy(),
            self.b_g.copy(),
            self.s_a.copy(),
            self.s_g.copy(),
            self.P.copy(),
            dx,
            P_prior,
            None,
            innovation,
        )


def run(
    t: NDArray,
    f_ib: NDArray,
    w_ib: NDArray,
    fixes: Fixes,
    init: InitialState,
    figures: ImuFigures,
    options: Options | None = None,
    smoother: bool = False,
) -> Result:
    """Run the filter over IMU samples and GNSS fixes.

    Parameters
    ----------
    t : ndarray, shape (N,)
        IMU sample times, s; each sample is the mean over the interval since the previous one.
    f_ib, w_ib : ndarray, shape (N, 3)
        Specific force (m/s^2) and angular rate (rad/s), the IMU's frame, FLU (``/imu/data``).
    fixes : Fixes
        Fixes are applied after the IMU sample stamped at or after them (at their own time: the
        state is taken back by the velocity).
    init : InitialState
    figures : ImuFigures
    options : Options, optional
    smoother : bool
        Keep what :func:`rts_smooth` needs (the prior covariance and the transition matrix between
        epochs).

    Returns
    -------
    Result
    """
    kf = TextbookFilter(init, figures, options)
    t = np.asarray(t, dtype=float)
    k0 = int(np.searchsorted(t, init.t + 1e-9, side="right"))
    n = len(t) - k0
    lat, lon, h = np.empty(n), np.empty(n), np.empty(n)
    v_out, C_out = np.empty((n, 3)), np.empty((n, 3, 3))
    epochs = [kf.epoch(np.zeros(kf.n), kf.P.copy() if smoother else None)]
    if smoother:
        epochs[0].Phi = np.eye(kf.n)
    ok = np.isfinite(fixes.lat) & np.isfinite(fixes.lon) & np.isfinite(fixes.alt)
    ft, flat, flon, falt, fcov = (
        np.asarray(a)[ok] for a in (fixes.t, fixes.lat, fixes.lon, fixes.alt, fixes.cov_enu)
    )
    j = int(np.searchsorted(ft, init.t + 1e-9, side="right"))
    for i in range(n):
        k = k0 + i
        kf.propagate(f_ib[k], w_ib[k], float(t[k]), keep_phi=smoother)
        while j < len(ft) and ft[j] <= t[k] + 1e-9:
            dx, P_prior, dz = kf.update(float(ft[j]), float(flat[j]), float(flon[j]), float(falt[j]), fcov[j])
            e = kf.epoch(dx, P_prior if smoother else None, dz)
            if smoother:
                e.Phi = kf.Phi_acc
                kf.Phi_acc = np.eye(kf.n)
            epochs.append(e)
            j += 1
        lat[i], lon[i], h[i] = kf.L, kf.lam, kf.h
        v_out[i], C_out[i] = kf.v, kf.C
    return Result(t[k0:], lat, lon, h, v_out, C_out, epochs, kf.M)


def rts_smooth(result: Result) -> list[Epoch]:
    """Rauch-Tung-Striebel smoothing of the update epochs (Groves section 3.4.3, eq. 3.73-3.74).

    With closed-loop feedback every epoch's error state is zero after the update, relative to
    the corrected state ``X_k``; the propagated state ``X_{k+1}^-`` differs from ``X_{k+1}`` by the
    correction ``dx_{k+1}``. So, with ``A_k = P_k Phi_{k+1}^T (P_{k+1}^-)^{-1}``, the smoothed error
    relative to ``X_k`` is ``x_k^s = A_k (x_{k+1}^s + dx_{k+1})`` and
    ``P_k^s = P_k + A_k (P_{k+1}^s - P_{k+1}^-) A_k^T``; the smoothed state is ``X_k`` corrected
    by ``x_k^s``.

    Returns
    -------
    list of Epoch
        The smoothed epochs (state and ``P``), same order as ``result.epochs``.
    """
    eps = result.epochs
    if any(e.P_prior is None or e.Phi is None for e in eps):
        raise ValueError("rts_smooth needs run(..., smoother=True)")
    n = eps[0].P.shape[0]
    x_next = np.zeros(n)
    P_next = eps[-1].P
    out: list[Epoch] = [eps[-1]]
    for k in range(len(eps) - 2, -1, -1):
        e, nxt = eps[k], eps[k + 1]
        A = np.linalg.solve(nxt.P_prior.T, (e.P @ nxt.Phi.T).T).T  # P_k Phi^T (P^-)^-1
        x = A @ (x_next + nxt.dx)
        P = e.P + A @ (P_next - nxt.P_prior) @ A.T
        out.append(_corrected(e, x, 0.5 * (P + P.T)))
        x_next, P_next = x, out[-1].P
    return out[::-1]


def _corrected(e: Epoch, dx: NDArray, P: NDArray) -> Epoch:
    """Epoch ``e`` corrected by the error estimate ``dx`` (as :meth:`TextbookFilter.apply`), with ``P``."""
    R_N, R_E = radii(e.lat)
    lat = e.lat - dx[0] / (R_N + e.h)
    sa, sg = (e.s_a + dx[SA], e.s_g + dx[SG]) if len(dx) == 21 else (e.s_a, e.s_g)
    return Epoch(
        e.t,
        lat,
        e.lon - dx[1] / ((R_E + e.h) * math.cos(lat)),
        e.h + dx[2],
        e.v - dx[V],
        rodrigues(-dx[PSI]) @ e.C,
        e.b_a + dx[BA],
        e.b_g + dx[BG],
        sa,
        sg,
        P,
        dx,
    )


# ------------------------------------------------------------------------------- comparison
def ned_error(lat: NDArray, lon: NDArray, h: NDArray, lat0: NDArray, lon0: NDArray, h0: NDArray) -> NDArray:
    """NED difference (m) of positions ``(lat, lon, h)`` from ``(lat0, lon0, h0)``, shape (..., 3)."""
    lat0 = np.asarray(lat0, dtype=float)
    s2 = np.sin(lat0) ** 2
    d = 1.0 - E2 * s2
    R_N, R_E = R_0 * (1.0 - E2) / d**1.5, R_0 / np.sqrt(d)
    dn = (np.asarray(lat) - lat0) * (R_N + h0)
    de = (np.asarray(lon) - lon0) * (R_E + h0) * np.cos(lat0)
    return np.stack([dn, de, -(np.asarray(h) - h0)], axis=-1)


def attitude_error(C_hat: NDArray, C_true: NDArray) -> NDArray:
    """``psi`` with ``C_hat = (I + [psi x]) C_true`` (small angles), NED, rad: ``[tilt N, E, heading]``."""
    D = C_hat @ np.swapaxes(C_true, -1, -2)
    return 0.5 * np.stack(
        [D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1
    )
