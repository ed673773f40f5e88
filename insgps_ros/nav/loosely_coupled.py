"""In-process closed-loop INS/GNSS integration (paper fig. 3; Groves section 14.1.1).

:class:`LooselyCoupled` owns one INS solution and one :class:`ErrorStateEKF`.
Feed it IMU samples and GNSS fixes in time order; after every accepted fix the
estimated errors correct the INS and the IMU bias estimates (closed loop).
It is the reference that the two-node graph (INS node + fusion node) must
reproduce.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from insgps_ros.nav.earth import C_n_e, ecef_to_geodetic, geodetic_to_ecef, normal_gravity
from insgps_ros.nav.ekf import ErrorStateEKF, UpdateResult
from insgps_ros.nav.error_model import BA, BG, DR, DV, PSI, GnssErrorProcess
from insgps_ros.nav.imu_model import ImuErrorStates, ImuNoise, compensate
from insgps_ros.nav.measurements import position_measurement
from insgps_ros.nav.strapdown import NavState, mechanise


@dataclass(frozen=True)
class FilterConfig:
    """Configuration of the loosely coupled filter.

    Attributes
    ----------
    noise : ImuNoise
        IMU noise figures (Kalibr style, SI).
    lever_arm_b : tuple of float
        IMU origin to GNSS antenna, body FLU, m.
    gnss_process : GnssErrorProcess or None
        Correlated GNSS error model; None treats fixes as white noise.
    gate_probability : float or None
        Chi-square acceptance probability of the GNSS innovation gate; None disables it.
    gnss_sigma_floor : float
        Lower bound of the white GNSS sigma per axis after removing the correlated part, m.
    init_position_sigma, init_velocity_sigma : float
        Initial 1-sigma per axis, m and m/s.
    init_tilt_sigma : float
        Initial 1-sigma of roll and pitch beyond the levelling error, rad.
    init_heading_sigma : float
        Initial 1-sigma of yaw, rad.
    levelled : bool
        The initial roll and pitch come from levelling the accelerometers at
        rest, so their error is correlated with the accelerometer bias.
    propagation_interval : float
        s between covariance propagations (0: every sample).
    error_states : ImuErrorStates or None
        Scale-factor states and Gauss-Markov bias instability (None: neither).
    """

    noise: ImuNoise
    lever_arm_b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gnss_process: GnssErrorProcess | None = None
    gate_probability: float | None = 0.9999
    gnss_sigma_floor: float = 0.05
    init_position_sigma: float = 3.0
    init_velocity_sigma: float = 0.1
    init_tilt_sigma: float = np.deg2rad(0.01)
    init_heading_sigma: float = np.deg2rad(0.5)
    levelled: bool = True
    propagation_interval: float = 0.1
    error_states: ImuErrorStates | None = None
    lever_arm: NDArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "lever_arm", np.asarray(self.lever_arm_b, dtype=float))

    def initial_covariance(self, nav: NavState, C_level_e: NDArray | None = None) -> NDArray:
        """Initial 15x15 covariance around the initial solution ``nav``.

        With ``levelled``, levelling at rest tilts the solution until the
        horizontal specific-force error vanishes: in ENU, ``g psi_N = d_E`` and
        ``-g psi_E = d_N`` with ``d = C_b_n db_a`` (from Groves eq. 14.48 with
        ``dv_dot = 0``). That ties the tilt to the accelerometer bias,
        ``psi = L db_a``, and ``P0`` carries the correlation. ``C_level_e`` is
        the attitude at the levelling time if the vessel has turned since
        (default ``nav.C_b_e``).
        """
        lat, lon, _ = ecef_to_geodetic(nav.r_e)
        C = C_n_e(lat, lon)
        P_ba = self.noise.accelerometer_bias_sigma**2 * np.eye(3)
        P = np.zeros((15, 15))
        P[DR, DR] = self.init_position_sigma**2 * np.eye(3)
        P[DV, DV] = self.init_velocity_sigma**2 * np.eye(3)
        P[PSI, PSI] = C @ np.diag([self.init_tilt_sigma**2] * 2 + [self.init_heading_sigma**2]) @ C.T
        P[BA, BA] = P_ba
        P[BG, BG] = self.noise.gyroscope_bias_sigma**2 * np.eye(3)
        if self.levelled:
            T = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]) / normal_gravity(lat)
            L = C @ T @ C.T @ (nav.C_b_e if C_level_e is None else C_level_e)
            P[PSI, PSI] += L @ P_ba @ L.T
            P[PSI, BA] = L @ P_ba
            P[BA, PSI] = P[PSI, BA].T
        return P


def white_gnss_covariance_e(cov_enu: NDArray, lat: float, lon: float, config: FilterConfig) -> NDArray:
    """ECEF covariance of the white part of a fix (m^2).

    The receiver reports the total error covariance (ENU, m^2); the part
    carried by the Gauss-Markov states is removed, and each axis floored at
    ``config.gnss_sigma_floor``.
    """
    cov = np.array(cov_enu, dtype=float)
    if config.gnss_process is not None:
        cov -= np.diag(np.square(config.gnss_process.sigma_enu))
    d = np.maximum(np.diag(cov), config.gnss_sigma_floor**2)
    cov[np.diag_indices(3)] = d
    C = C_n_e(lat, lon)
    return C @ cov @ C.T


def fuse_position(
    ekf: ErrorStateEKF,
    nav: NavState,
    config: FilterConfig,
    t: float,
    lat: float,
    lon: float,
    alt: float,
    cov_enu: NDArray,
) -> UpdateResult:
    """Measurement update with a GNSS antenna position fix stamped ``t`` (paper eq. 14-19).

    Parameters
    ----------
    ekf : ErrorStateEKF
        Updated in place (the feedback is left to the caller).
    nav : NavState
        INS solution at or just after the fix time; it is moved back to ``t``
        with its velocity (``z = r_hat - v_hat dt + C_hat l - r_gnss``, so ``H``
        has ``-dt I`` at ``dv``; ``dt`` is below one IMU interval, or the length
        of an IMU gap the fix fell into).
    config : FilterConfig
    t : float
        Fix time, s.
    lat, lon, alt : float
        Antenna geodetic position: rad, rad, m (ellipsoidal).
    cov_enu : ndarray, shape (3, 3)
        Reported covariance in ENU, m^2 (total error).
    """
    dt = nav.t - t
    nav_t = NavState(t, nav.r_e - nav.v_e * dt, nav.v_e, nav.C_b_e)
    z, H = position_measurement(nav_t, config.lever_arm, geodetic_to_ecef(lat, lon, alt))
    # Moved back by dt with the estimated velocity: its error enters as -dt dv.
    H[:, DV] = -dt * np.eye(3)
    R = white_gnss_covariance_e(cov_enu, lat, lon, config)
    return ekf.update(z, H, R, config.gate_probability)


class LooselyCoupled:
    """Closed-loop loosely coupled INS/GNSS integration.

    Parameters
    ----------
    config : FilterConfig
    initial : NavState
        Initial navigation solution.
    b_a, b_g : array_like, optional
        Initial accelerometer (m/s^2) and gyro (rad/s) bias estimates.

    Attributes
    ----------
    nav : NavState
        Current (corrected) INS solution.
    b_a, b_g : ndarray
        Current bias estimates.
    ekf : ErrorStateEKF
    """

    def __init__(
        self,
        config: FilterConfig,
        initial: NavState,
        b_a: ArrayLike | None = None,
        b_g: ArrayLike | None = None,
    ) -> None:
        self.config = config
        self.nav = initial.copy()
        self.b_a = np.zeros(3) if b_a is None else np.asarray(b_a, dtype=float)
        self.b_g = np.zeros(3) if b_g is None else np.asarray(b_g, dtype=float)
        self.ekf = ErrorStateEKF(
            config.noise,
            config.initial_covariance(initial),
            config.gnss_process,
            initial.r_e,
            config.propagation_interval,
            config.error_states,
        )
        self.w_ib_b = np.zeros(3)
        #: Scale-factor estimates (fractions), or None without the states.
        self.s_a = np.zeros(3) if self.ekf.n_scale else None
        self.s_g = np.zeros(3) if self.ekf.n_scale else None

    def add_imu(self, t: float, f_ib_b: ArrayLike, w_ib_b: ArrayLike) -> NavState:
        """Process one IMU sample stamped ``t`` (mean over ``(nav.t, t]``); returns the new solution."""
        f = compensate(np.asarray(f_ib_b, dtype=float), self.b_a, self.s_a)
        w = compensate(np.asarray(w_ib_b, dtype=float), self.b_g, self.s_g)
        self.ekf.predict(self.nav, f, t - self.nav.t, w)
        self.nav = mechanise(self.nav, f, w, t)
        self.w_ib_b = w
        return self.nav

    def add_gnss_position(
        self, t: float, lat: float, lon: float, alt: float, cov_enu: NDArray
    ) -> UpdateResult:
        """Fuse a GNSS antenna position fix stamped ``t`` (at or just before ``nav.t``).

        Parameters
        ----------
        t : float
            Fix time, s.
        lat, lon, alt : float
            Antenna geodetic position: rad, rad, m (ellipsoidal).
        cov_enu : ndarray, shape (3, 3)
            Reported covariance in ENU, m^2 (total error).

        Returns
        -------
        UpdateResult
        """
        result = fuse_position(self.ekf, self.nav, self.config, t, lat, lon, alt, cov_enu)
        if result.accepted:
            self.nav, self.b_a, self.b_g = self.ekf.correct(self.nav, self.b_a, self.b_g)
            if self.s_a is not None and self.s_g is not None:
                self.s_a, self.s_g = self.ekf.correct_scale(self.s_a, self.s_g)
        return result
