"""The filter's error state and its system model ``F``, ``Phi``, ``Q`` (paper eq. 7-10; Groves section 14.2).

Error state (paper eq. 7; Groves section 14.2 with the paper's ordering)::

    x = [dr_e, dv_e, psi_e, db_a, db_g, (eps_e), (ds_a, ds_g, (dm_g))]   15 (+3) (+6 (+6)) states

Every error is *estimate minus truth*: ``dr = r_hat - r``, ``dv = v_hat - v``,
``db = b_hat - b``, and the attitude error ``psi`` (rad, resolved in ECEF) is
defined by ``C_hat_b_e = exp([psi x]) C_b_e``. The optional states ``eps_e``
are the time-correlated part of the GNSS position error (first-order
Gauss-Markov, Groves section 14.2.7 "state augmentation", :class:`GnssErrorProcess`);
receivers' errors are correlated over tens of seconds, and treating them as
white makes the filter overconfident. The optional states ``ds_a, ds_g``
(``ImuErrorStates.scale_factors``) are the accelerometer and gyro scale-factor
errors, estimate minus truth, as fractions: the IMU is compensated as
``f = (f_meas - b_a) / (1 + s_a)`` per axis, so ``df = -db_a - diag(f) ds_a``
(Groves 2nd ed. section 14.2.6, sensor model eq. 4.16-4.17). They come last,
so the GNSS states stay at ``EPS``; with them the INS part has 21 states.
``dm_g`` (``ImuErrorStates.gyro_misalignment``) are the six off-diagonal
elements of the gyro error matrix ``M_g`` (misalignment, :data:`MISALIGNMENT`),
compensated with ``(I + M_g)^-1`` (:func:`gyro_compensation`): 27 INS states.
The filter lays the optional states out (:class:`insgps_ros.nav.ekf.ErrorStateEKF`,
its slices ``SA``, ``SG``, ``MG``).

The in-run biases are random walks (Kalibr ``*_random_walk``) plus, optionally,
a first-order Gauss-Markov instability, carried in the bias process noise
(:func:`bias_instability_density`).

System model, named after Groves: ``F`` system matrix (:func:`system_matrix`,
:func:`system_matrix_e`, :data:`F_CONSTANT`; Groves eq. 14.48-14.49, and
:func:`scale_factor_coupling`, section 14.2.6), ``Phi`` transition matrix
(:func:`transition_matrix`, eq. 14.72), ``Q`` process noise
(:func:`process_noise`, eq. 14.81; its density :func:`ins_noise_density`,
eq. 14.80, and :func:`bias_instability_density`, eq. 14.90). The measurement
models are in :mod:`insgps_ros.nav.measurements`, the filter that propagates
and updates with them in :mod:`insgps_ros.nav.ekf`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from insgps_ros.nav.earth import OMEGA_IE_SKEW, gravity_gradient_ecef
from insgps_ros.nav.imu_model import ImuErrorStates, ImuNoise

#: Slices of the error state: position (m), velocity (m/s) and attitude (rad) errors, resolved in ECEF;
#: accelerometer (m/s^2) and gyro (rad/s) bias errors, body frame; correlated GNSS position error (m, ECEF).
DR, DV, PSI, BA, BG, EPS = (slice(3 * i, 3 * i + 3) for i in range(6))
#: The INS error states ``DR`` to ``BG``.
N_INS_STATES = 15
#: Scale-factor states (accelerometer, gyro), after the INS and GNSS states when enabled.
N_SCALE_STATES = 6
#: Row and column of the gyro error matrix for each misalignment state (the off-diagonal elements).
MISALIGNMENT = (np.array([0, 0, 1, 1, 2, 2]), np.array([1, 2, 0, 2, 0, 1]))


def gyro_compensation(s_g: NDArray, m_g: NDArray | None) -> NDArray:
    """``(I + M_g)^-1``, which takes ``w_meas - b_g`` to the angular rate (Groves eq. 4.17 inverted).

    Parameters
    ----------
    s_g : ndarray, shape (3,)
        Gyro scale-factor estimates (diagonal of ``M_g``), fractions.
    m_g : ndarray, shape (6,) or None
        Misalignment estimates (off-diagonal of ``M_g`` at :data:`MISALIGNMENT`), rad.
    """
    M = np.diag(np.asarray(s_g, float))
    if m_g is not None:
        M[MISALIGNMENT] = m_g
    return np.linalg.inv(np.eye(3) + M)


_I3 = np.eye(3)
#: The constant blocks of the INS system matrix ``F`` (15x15; Groves eq. 14.48-14.49):
#: ``dr_dot = dv``, ``dv_dot = -2 Omega_ie dv``, ``psi_dot = -Omega_ie psi``. :func:`system_matrix_e`
#: and :class:`insgps_ros.nav.ekf.ErrorStateEKF` add the blocks that depend on the motion.
F_CONSTANT = np.zeros((N_INS_STATES, N_INS_STATES))
F_CONSTANT[DR, DV] = _I3
F_CONSTANT[DV, DV] = -2.0 * OMEGA_IE_SKEW
F_CONSTANT[PSI, PSI] = -OMEGA_IE_SKEW


@dataclass(frozen=True)
class GnssErrorProcess:
    """First-order Gauss-Markov model of the correlated GNSS position error.

    Attributes
    ----------
    sigma_enu : tuple of float
        Steady-state 1-sigma per East, North, Up axis, m.
    correlation_time : float
        Correlation time, s.
    """

    sigma_enu: tuple[float, float, float]
    correlation_time: float


def system_matrix(C_b_e: NDArray, f_ib_b: NDArray, r_e: NDArray) -> NDArray:
    """Continuous-time system matrix ``F`` of the INS errors (paper eq. 8-10; Groves eq. 14.48).

    Parameters
    ----------
    C_b_e : ndarray, shape (3, 3)
        Estimated attitude, body to ECEF.
    f_ib_b : ndarray, shape (3,)
        Bias-corrected specific force, body frame, m/s^2.
    r_e : ndarray, shape (3,)
        Estimated ECEF position, m.

    Returns
    -------
    F : ndarray, shape (15, 15)
    """
    return system_matrix_e(C_b_e, C_b_e @ f_ib_b, r_e)


def system_matrix_e(C_b_e: NDArray, f_ib_e: NDArray, r_e: NDArray) -> NDArray:
    """:func:`system_matrix` with the specific force already resolved in ECEF (m/s^2)."""
    F = F_CONSTANT.copy()
    F[DV, DR] = gravity_gradient_ecef(r_e)
    fx, fy, fz = np.asarray(f_ib_e, float).tolist()
    F[DV, PSI] = ((0.0, fz, -fy), (-fz, 0.0, fx), (fy, -fx, 0.0))  # -[f x]
    F[DV, BA] = F[PSI, BG] = -C_b_e
    return F


def scale_factor_coupling(C_f_b: NDArray, C_w_b: NDArray) -> tuple[NDArray, NDArray]:
    """Columns of ``F`` for the scale-factor states (Groves 2nd ed. section 14.2.6; eq. 14.48 extended).

    With ``f = (f_meas - b_a) / (1 + s_a)``, a scale-factor error ``ds_a`` enters
    the velocity-error equation as ``dv_dot = ... - C_b_e diag(f_ib_b) ds_a``, and
    ``ds_g`` the attitude-error equation as ``psi_dot = ... - C_b_e diag(w_ib_b) ds_g``.

    Parameters
    ----------
    C_f_b : ndarray, shape (3, 3)
        ``C_b_e diag(f_ib_b)`` (mean over the propagation interval), m/s^2.
    C_w_b : ndarray, shape (3, 3)
        ``C_b_e diag(w_ib_b)``, rad/s.

    Returns
    -------
    F_v_sa, F_psi_sg : ndarray, shape (3, 3)
        ``d(dv_dot)/d(ds_a)`` and ``d(psi_dot)/d(ds_g)``.
    """
    return -C_f_b, -C_w_b


def transition_matrix(F: NDArray, tau: float) -> NDArray:
    """Second-order transition matrix ``Phi = I + F tau + (F tau)^2 / 2`` (Groves eq. 14.72)."""
    Ft = F * tau
    return np.eye(len(F)) + Ft + 0.5 * (Ft @ Ft)


def process_noise(Phi: NDArray, Q_c: NDArray, tau: float) -> NDArray:
    """Discrete process noise, trapezoidal ``Q = (Phi Q_c Phi^T + Q_c) tau / 2`` (Groves eq. 14.81).

    ``Q_c`` is the noise density in state space, ``G Q_c' G^T``.
    """
    return 0.5 * tau * (Phi @ Q_c @ Phi.T + Q_c)


def ins_noise_density(noise: ImuNoise) -> NDArray:
    """``G Q_c G^T`` for the 15 INS states (Groves eq. 14.80), per second.

    White specific-force and rate noise enter through ``-C_b_e``; the noise is
    isotropic, so ``C Q C^T`` reduces to a diagonal independent of attitude.
    Biases are random walks.
    """
    q = np.concatenate(
        [
            np.zeros(3),
            np.full(3, noise.accelerometer_noise_density**2),
            np.full(3, noise.gyroscope_noise_density**2),
            np.full(3, noise.accelerometer_random_walk**2),
            np.full(3, noise.gyroscope_random_walk**2),
        ]
    )
    return np.diag(q)


def bias_instability_density(Q_c: NDArray, error_states: ImuErrorStates) -> NDArray:
    """``Q_c`` (15 x 15) with the Gauss-Markov bias instability added to the bias random walks.

    The in-run bias is a random walk plus a first-order Gauss-Markov process of
    steady-state sigma ``s`` and correlation time ``T`` (Groves section 14.2.7,
    eq. 14.90). The filter holds the bias estimate constant between updates
    (it is fed to the INS as a constant), so the Gauss-Markov part is carried
    as extra driving noise of the bias error, PSD ``2 s^2 / T`` (the increment
    variance ``2 s^2 (1 - exp(-tau / T))`` of the process to first order in
    ``tau / T``). Over spans beyond ``T`` this over-bounds the Gauss-Markov
    part (whose variance saturates at ``s^2``): honest, never overconfident.

    Parameters
    ----------
    Q_c : ndarray, shape (15, 15)
        :func:`ins_noise_density`, per second.
    error_states : ImuErrorStates

    Returns
    -------
    ndarray, shape (15, 15)
    """
    q_a, q_g = error_states.gauss_markov_density()
    Q_c = Q_c.copy()
    Q_c[BA, BA] += q_a * _I3
    Q_c[BG, BG] += q_g * _I3
    return Q_c
