"""Tests of the error-state EKF: system matrix, measurement models, update/feedback, a static run."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_ros.nav import earth
from insgps_ros.nav.chi2 import chi2_threshold
from insgps_ros.nav.ekf import ErrorStateEKF
from insgps_ros.nav.error_model import (
    BA,
    BG,
    DR,
    DV,
    EPS,
    PSI,
    GnssErrorProcess,
    ins_noise_density,
    process_noise,
    system_matrix,
    transition_matrix,
)
from insgps_ros.nav.imu_model import ImuNoise
from insgps_ros.nav.loosely_coupled import FilterConfig, LooselyCoupled
from insgps_ros.nav.measurements import position_measurement, velocity_measurement
from insgps_ros.nav.rotation import dcm_to_rotvec, euler_to_dcm, rotvec_to_dcm, skew
from insgps_ros.nav.strapdown import NavState
from insgps_ros.sim.scenario import level

RNG = np.random.default_rng(3)
NOISE = ImuNoise.preset("industrial")
LAT, LON, H = np.deg2rad(59.9), np.deg2rad(10.73), 2.0
C_N_E = earth.C_n_e(LAT, LON)
OMEGA = skew(earth.OMEGA_IE_E)
BLOCKS = {"dr": DR, "dv": DV, "psi": PSI, "ba": BA, "bg": BG}
SIZES = {"dr": 1.0, "dv": 0.01, "psi": 1e-4, "ba": 1e-3, "bg": 1e-5}
LEVER = np.array([-1.0, 0.5, 2.8])  # ~3 m


def _vee(S):
    return np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) / 2.0


def _truth():
    """A moving vessel: position, velocity, attitude and the IMU output (specific force, rate)."""
    r = earth.geodetic_to_ecef(LAT, LON, H)
    v = C_N_E @ np.array([3.0, 4.0, 0.2])
    C = C_N_E @ euler_to_dcm(0.05, -0.02, 0.4)
    a_n = np.array([0.3, -0.2, 0.5])  # kinematic acceleration in ENU
    f = C.T @ (C_N_E @ a_n - earth.gravity_ecef(r) + 2.0 * OMEGA @ v)
    w = np.array([0.02, -0.05, 0.1]) + C.T @ earth.OMEGA_IE_E
    return r, v, C, f, w


def _random_dx(blocks):
    dx = np.zeros(15)
    for name in blocks:
        u = RNG.standard_normal(3)
        dx[BLOCKS[name]] = SIZES[name] * u / np.linalg.norm(u)
    return dx


# --------------------------------------------------------------------------
# System matrix F against the continuous-time error dynamics
# --------------------------------------------------------------------------
def _dynamics(r, v, C, f, w):
    """Continuous-time ECEF INS equations: r' = v, v' = C f + g(r) - 2 Omega v, C' = C [w x] - Omega C."""
    return v, C @ f + earth.gravity_ecef(r) - 2.0 * OMEGA @ v, C @ skew(w) - OMEGA @ C


def _error_rate(dx):
    """Exact derivative of the error state (estimate minus truth) for the estimate truth + dx."""
    r, v, C, f, w = _truth()
    r_hat, v_hat, C_hat = r + dx[DR], v + dx[DV], rotvec_to_dcm(dx[PSI]) @ C
    f_hat, w_hat = f - dx[BA], w - dx[BG]  # db = b_hat - b
    rd, vd, Cd = _dynamics(r, v, C, f, w)
    rd_hat, vd_hat, Cd_hat = _dynamics(r_hat, v_hat, C_hat, f_hat, w_hat)
    # psi from E = C_hat C^T = exp([psi x]): E' E^T = [(J_l(psi) psi') x], J_l^-1 ~ I - [psi x]/2.
    E = C_hat @ C.T
    E_dot = Cd_hat @ C.T + C_hat @ Cd.T
    psi_dot = (np.eye(3) - 0.5 * skew(dx[PSI])) @ _vee(E_dot @ E.T)
    return np.concatenate([rd_hat - rd, vd_hat - vd, psi_dot, np.zeros(6)]), (C_hat, f_hat, r_hat)


@pytest.mark.parametrize("source", list(BLOCKS))
def test_system_matrix_matches_error_dynamics(source):
    dx = _random_dx([source])
    rate, (C_hat, f_hat, r_hat) = _error_rate(dx)
    F = system_matrix(C_hat, f_hat, r_hat)
    assert F.shape == (15, 15)
    lin = F @ dx
    # Second-order terms are ~|psi| = 1e-4 relative; the dr column omits the J2 gravity gradient (~0.5 %).
    rtol = 1e-2 if source == "dr" else 1e-3
    for name, b in BLOCKS.items():
        err = np.linalg.norm(rate[b] - lin[b])
        assert err <= rtol * np.linalg.norm(lin[b]) + 1e-15, (name, rate[b], lin[b])
        if np.linalg.norm(rate[b]) > 1e-13:
            assert np.linalg.norm(lin[b]) > 0.0, name


def test_system_matrix_all_errors_and_signs():
    dx = _random_dx(BLOCKS)
    rate, (C_hat, f_hat, r_hat) = _error_rate(dx)
    lin = system_matrix(C_hat, f_hat, r_hat) @ dx
    for b in (DR, DV, PSI):
        assert np.linalg.norm(rate[b] - lin[b]) <= 1e-3 * np.linalg.norm(lin[b])
    np.testing.assert_array_equal(lin[9:], 0.0)  # biases are random constants here
    # Explicit signs: an accelerometer bias error db_a = b_hat - b > 0 along body x decelerates the INS
    # along C x; a gyro bias error along body z rotates the estimate about -C z.
    F = system_matrix(C_hat, f_hat, r_hat)
    np.testing.assert_allclose(F[DV, BA], -C_hat, atol=0)
    np.testing.assert_allclose(F[PSI, BG], -C_hat, atol=0)
    np.testing.assert_allclose(F[DR, DV], np.eye(3), atol=0)


def test_transition_matrix_is_second_order_exponential():
    from scipy.linalg import expm

    r, _, C, f, _ = _truth()
    F = system_matrix(C, f, r)
    for tau in (0.01, 0.1, 1.0):
        Phi = transition_matrix(F, tau)
        # Error of the second-order truncation is ~ ||F tau||^3 / 6.
        bound = np.linalg.norm(F * tau, 2) ** 3 / 6.0 * 1.1 + 1e-14
        assert np.max(np.abs(Phi - expm(F * tau))) < bound


# --------------------------------------------------------------------------
# Measurement models
# --------------------------------------------------------------------------
def _nav_estimate():
    r, v, C, _, w = _truth()
    dx = _random_dx(["dr", "dv", "psi"])
    return NavState(5.0, r + dx[DR], v + dx[DV], rotvec_to_dcm(dx[PSI]) @ C), w


def _perturbed(nav, block, j, d):
    """The estimate with error-state component j of block increased by d (psi convention)."""
    e = np.zeros(3)
    e[j] = d
    if block == "dr":
        return NavState(nav.t, nav.r_e + e, nav.v_e, nav.C_b_e)
    if block == "dv":
        return NavState(nav.t, nav.r_e, nav.v_e + e, nav.C_b_e)
    if block == "psi":
        return NavState(nav.t, nav.r_e, nav.v_e, rotvec_to_dcm(e) @ nav.C_b_e)
    return nav


def _numerical_H(z_of, nav, block, d):
    J = np.zeros((3, 3))
    for j in range(3):
        J[:, j] = (z_of(_perturbed(nav, block, j, d)) - z_of(_perturbed(nav, block, j, -d))) / (2 * d)
    return J


def test_position_measurement_H_is_jacobian():
    nav, _ = _nav_estimate()
    r_gnss = nav.r_e + RNG.standard_normal(3)
    z, H = position_measurement(nav, LEVER, r_gnss)
    assert H.shape == (3, 18)
    np.testing.assert_allclose(z, nav.r_e + nav.C_b_e @ LEVER - r_gnss, atol=1e-9)

    def z_of(n):
        return position_measurement(n, LEVER, r_gnss)[0]

    # z carries ~1e-9 m of rounding (ECEF coordinates ~6.4e6 m), so the steps are not too small:
    # rounding 1e-9 / 2d plus truncation |l| d^2 / 6 ~ 2e-6 for the attitude step.
    np.testing.assert_allclose(_numerical_H(z_of, nav, "dr", 1e-2), H[:, DR], rtol=0, atol=1e-7)
    np.testing.assert_allclose(_numerical_H(z_of, nav, "psi", 1e-3), H[:, PSI], rtol=0, atol=3e-6)
    np.testing.assert_allclose(_numerical_H(z_of, nav, "dv", 1e-2), H[:, DV], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(H[:, BA], 0.0)
    np.testing.assert_array_equal(H[:, BG], 0.0)
    # eps = r_gnss - r_ant_true: a positive GNSS error lowers z.
    np.testing.assert_array_equal(H[:, EPS], -np.eye(3))
    d = 0.1
    for j in range(3):
        e = np.zeros(3)
        e[j] = d
        np.testing.assert_allclose(position_measurement(nav, LEVER, r_gnss + e)[0] - z, -e, atol=1e-8)
    assert np.linalg.norm(H[:, PSI], 2) == pytest.approx(np.linalg.norm(LEVER), rel=1e-12)


def test_position_measurement_consistent_with_error_state():
    # z = H x for an estimate truth + dx and a GNSS fix truth + eps (to first order).
    r, v, C, _, _ = _truth()
    x = np.zeros(18)
    x[:15] = _random_dx(["dr", "dv", "psi"])
    x[EPS] = RNG.standard_normal(3)
    nav = NavState(0.0, r + x[DR], v + x[DV], rotvec_to_dcm(x[PSI]) @ C)
    z, H = position_measurement(nav, LEVER, r + C @ LEVER + x[EPS])
    np.testing.assert_allclose(z, H @ x, rtol=0, atol=1e-7)
    # Truth and a perfect fix give z = 0.
    z0, _ = position_measurement(NavState(0.0, r, v, C), LEVER, r + C @ LEVER)
    np.testing.assert_allclose(z0, 0.0, atol=1e-8)


def test_velocity_measurement_H_dv_and_gyro_bias_columns():
    nav, w = _nav_estimate()
    v_gnss = nav.v_e + RNG.standard_normal(3) * 0.1
    z, H = velocity_measurement(nav, w, LEVER, v_gnss)
    assert H.shape == (3, 18)
    # Antenna velocity in ECEF relative to the Earth: v + C (w_ib x l) - w_ie x (C l).
    v_ant = nav.v_e + nav.C_b_e @ np.cross(w, LEVER) - np.cross(earth.OMEGA_IE_E, nav.C_b_e @ LEVER)
    np.testing.assert_allclose(z, v_ant - v_gnss, atol=1e-12)

    def z_of(n):
        return velocity_measurement(n, w, LEVER, v_gnss)[0]

    np.testing.assert_allclose(_numerical_H(z_of, nav, "dv", 1e-3), H[:, DV], rtol=0, atol=1e-9)
    np.testing.assert_allclose(_numerical_H(z_of, nav, "dr", 1.0), H[:, DR], rtol=0, atol=1e-12)
    # db_g = b_hat_g - b_g: raising the bias estimate by d lowers the corrected rate w_hat by d.
    d = 1e-4
    J = np.column_stack(
        [
            (
                velocity_measurement(nav, w - d * e, LEVER, v_gnss)[0]
                - velocity_measurement(nav, w + d * e, LEVER, v_gnss)[0]
            )
            / (2 * d)
            for e in np.eye(3)
        ]
    )
    np.testing.assert_allclose(J, H[:, BG], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(H[:, BA], 0.0)
    np.testing.assert_array_equal(H[:, EPS], 0.0)


def test_velocity_measurement_H_psi_exact_in_motion():
    # H[:, PSI] = -[(C (w x l)) x] + Omega [(C l) x]: the exact first-order Jacobian of both
    # lever-arm terms (Groves eq. 14.105 writes the second as -[(Omega C l) x], off by [u x][w_ie x]).
    nav, w = _nav_estimate()
    v_gnss = nav.v_e.copy()
    _, H = velocity_measurement(nav, w, LEVER, v_gnss)

    def z_of(n):
        return velocity_measurement(n, w, LEVER, v_gnss)[0]

    np.testing.assert_allclose(_numerical_H(z_of, nav, "psi", 1e-5), H[:, PSI], rtol=0, atol=1e-9)


def test_velocity_measurement_H_psi_exact_at_rest():
    r = earth.geodetic_to_ecef(LAT, LON, H)
    C = C_N_E @ euler_to_dcm(0.01, 0.02, 1.0)
    nav = NavState(0.0, r, np.zeros(3), C)
    w = C.T @ earth.OMEGA_IE_E  # at rest the gyros see the Earth rate only

    def z_of(n):
        return velocity_measurement(n, w, LEVER, np.zeros(3))[0]

    _, Hm = velocity_measurement(nav, w, LEVER, np.zeros(3))
    np.testing.assert_allclose(_numerical_H(z_of, nav, "psi", 1e-4), Hm[:, PSI], rtol=0, atol=1e-9)


# --------------------------------------------------------------------------
# ErrorStateEKF
# --------------------------------------------------------------------------
P0_DIAG = np.concatenate([[9.0] * 3, [0.01] * 3, [1e-6] * 3, [1e-4] * 3, [1e-9] * 3])


def _ekf(gnss_process=None):
    return ErrorStateEKF(NOISE, P0_DIAG, gnss_process, earth.geodetic_to_ecef(LAT, LON, H))


def _predicted_ekf():
    ekf = _ekf()
    r, v, C, f, _ = _truth()
    nav = NavState(0.0, r, v, C)
    for _ in range(50):
        ekf.predict(nav, f, 0.01)
    return ekf, nav


def test_chi2_threshold():
    assert chi2_threshold(0.95, 1) == pytest.approx(3.841458820694124, rel=1e-12)
    assert chi2_threshold(0.95, 3) == pytest.approx(7.814727903251178, rel=1e-12)
    assert chi2_threshold(0.99, 2) == pytest.approx(-2.0 * np.log(0.01), rel=1e-12)  # exponential


def test_ekf_initial_state():
    ekf = _ekf()
    assert ekf.n == 15
    assert ekf.x.shape == (15,)
    np.testing.assert_array_equal(np.diag(ekf.P), P0_DIAG)
    full = ErrorStateEKF(NOISE, np.diag(P0_DIAG))
    np.testing.assert_array_equal(full.P, ekf.P)
    gm = _ekf(GnssErrorProcess((1.0, 2.0, 3.0), 60.0))
    assert gm.n == 18
    np.testing.assert_allclose(C_N_E.T @ gm.P[EPS, EPS] @ C_N_E, np.diag([1.0, 4.0, 9.0]), atol=1e-12)


def test_update_reduces_covariance_and_keeps_it_spd():
    ekf, nav = _predicted_ekf()
    P_before = ekf.P.copy()
    z, H = position_measurement(nav, LEVER, nav.r_e + nav.C_b_e @ LEVER + np.array([1.0, -2.0, 0.5]))
    R = np.diag([4.0, 4.0, 9.0])
    res = ekf.update(z, H, R)
    assert res.accepted
    assert np.trace(ekf.P) < np.trace(P_before)
    np.testing.assert_array_equal(ekf.P, ekf.P.T)
    assert np.min(np.linalg.eigvalsh(ekf.P)) > 0.0
    # Compare with the textbook (optimal-gain) forms, computed independently.
    Hn = H[:, :15]
    S = Hn @ P_before @ Hn.T + R
    K = P_before @ Hn.T @ np.linalg.inv(S)
    np.testing.assert_allclose(res.S, S, rtol=1e-12)
    np.testing.assert_allclose(res.innovation, z, atol=0)  # x was zero
    np.testing.assert_allclose(res.nis, z @ np.linalg.solve(S, z), rtol=1e-12)
    np.testing.assert_allclose(ekf.x, K @ z, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(ekf.P, P_before - K @ S @ K.T, rtol=0, atol=1e-12 * np.max(P_before))
    # Every variance decreased (or stayed).
    assert np.all(np.diag(ekf.P) <= np.diag(P_before) * (1 + 1e-12))


def test_update_joseph_form_robust_to_suboptimal_gain_rounding():
    # A very accurate fix (R tiny) is where the short form P - KHP loses symmetry/definiteness.
    ekf, nav = _predicted_ekf()
    z, H = position_measurement(nav, LEVER, nav.r_e + nav.C_b_e @ LEVER)
    for _ in range(5):
        ekf.update(z, H, np.eye(3) * 1e-10)
    np.testing.assert_array_equal(ekf.P, ekf.P.T)
    assert np.min(np.linalg.eigvalsh(ekf.P)) > 0.0


def test_gate_rejects_outlier():
    ekf, nav = _predicted_ekf()
    R = np.eye(3) * 4.0
    _, H = position_measurement(nav, LEVER, nav.r_e)
    S = H[:, :15] @ ekf.P @ H[:, :15].T + R
    sigma = np.sqrt(S[0, 0])
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    z = np.array([100.0 * sigma, 0.0, 0.0])
    res = ekf.update(z, H, R, gate_probability=0.9999)
    assert not res.accepted
    assert res.nis > chi2_threshold(0.9999, 3)
    np.testing.assert_array_equal(ekf.x, x0)
    np.testing.assert_array_equal(ekf.P, P0)
    # A 1-sigma innovation passes the same gate.
    res = ekf.update(np.array([sigma, 0.0, 0.0]), H, R, gate_probability=0.9999)
    assert res.accepted
    assert res.nis == pytest.approx(1.0, rel=0.2)
    # Without a gate the outlier is accepted.
    ekf2, _ = _predicted_ekf()
    assert ekf2.update(z, H, R).accepted


def test_correct_feeds_back_with_right_signs():
    r, v, C, _, _ = _truth()
    b_a, b_g = np.array([0.01, -0.02, 0.03]), np.array([1e-5, 2e-5, -3e-5])
    ekf = _ekf(GnssErrorProcess((1.0, 1.0, 1.5), 60.0))
    dx = _random_dx(BLOCKS)
    dx[PSI] *= 100.0  # 0.01 rad: large enough that a sign error or a transposed rotation shows
    eps = np.array([0.3, -0.2, 0.1])
    # The estimate is truth + dx, and the filter's estimate of the error is exactly dx.
    nav = NavState(7.0, r + dx[DR], v + dx[DV], rotvec_to_dcm(dx[PSI]) @ C)
    ekf.x[:15] = dx
    ekf.x[EPS] = eps
    corrected, b_a_new, b_g_new = ekf.correct(nav, b_a + dx[BA], b_g + dx[BG])
    assert corrected.t == 7.0
    np.testing.assert_allclose(corrected.r_e, r, rtol=0, atol=1e-8)
    np.testing.assert_allclose(corrected.v_e, v, rtol=0, atol=1e-14)
    assert np.linalg.norm(dcm_to_rotvec(corrected.C_b_e @ C.T)) < 1e-15
    np.testing.assert_allclose(b_a_new, b_a, rtol=0, atol=1e-16)
    np.testing.assert_allclose(b_g_new, b_g, rtol=0, atol=1e-18)
    np.testing.assert_array_equal(ekf.x[:15], 0.0)
    np.testing.assert_array_equal(ekf.x[EPS], eps)
    # The input solution is untouched.
    np.testing.assert_array_equal(nav.r_e, r + dx[DR])


def test_correct_position_only():
    ekf = _ekf()
    r, v, C, _, _ = _truth()
    d = np.array([1.0, -2.0, 3.0])
    ekf.x[DR] = d
    corrected, _, _ = ekf.correct(NavState(0.0, r, v, C), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(corrected.r_e, r - d, atol=1e-9)
    np.testing.assert_array_equal(corrected.v_e, v)
    np.testing.assert_allclose(corrected.C_b_e, C, atol=1e-15)


def test_gauss_markov_states_stay_at_steady_state():
    process = GnssErrorProcess((1.0, 1.2, 1.5), 60.0)
    ekf = _ekf(process)
    r, v, C, f, _ = _truth()
    nav = NavState(0.0, r, v, C)
    P_ss = ekf.P[EPS, EPS].copy()
    np.testing.assert_allclose(C_N_E.T @ P_ss @ C_N_E, np.diag(np.square(process.sigma_enu)), atol=1e-12)
    for tau in [0.01] * 200 + [1.0] * 100:
        ekf.predict(nav, f, tau)
    np.testing.assert_allclose(ekf.P[EPS, EPS], P_ss, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ekf.P[EPS, :15], 0.0)
    np.testing.assert_array_equal(ekf.P, ekf.P.T)
    # The estimate of the correlated error decays with the correlation time.
    ekf.x[EPS] = [1.0, -1.0, 2.0]
    ekf.predict(nav, f, 30.0)
    np.testing.assert_allclose(ekf.x[EPS], np.array([1.0, -1.0, 2.0]) * np.exp(-0.5), rtol=1e-12)
    # After an update has shrunk P[EPS, EPS], it relaxes back to the steady state.
    ekf.P[EPS, EPS] = 0.1 * P_ss
    ekf.P[EPS, :15] = 0.0
    ekf.P[:15, EPS] = 0.0
    for _ in range(60):
        ekf.predict(nav, f, 10.0)  # 600 s = 10 correlation times
    np.testing.assert_allclose(ekf.P[EPS, EPS], P_ss, rtol=0, atol=1e-8 * np.max(P_ss))


def test_process_noise_symmetric_psd():
    Q_c = ins_noise_density(NOISE)
    assert Q_c.shape == (15, 15)
    np.testing.assert_array_equal(np.diag(Q_c)[:3], 0.0)
    np.testing.assert_allclose(np.diag(Q_c)[3:6], NOISE.accelerometer_noise_density**2)
    np.testing.assert_allclose(np.diag(Q_c)[6:9], NOISE.gyroscope_noise_density**2)
    np.testing.assert_allclose(np.diag(Q_c)[9:12], NOISE.accelerometer_random_walk**2)
    np.testing.assert_allclose(np.diag(Q_c)[12:15], NOISE.gyroscope_random_walk**2)
    r, _, C, f, _ = _truth()
    for tau in (0.01, 1.0):
        Phi = transition_matrix(system_matrix(C, f, r), tau)
        Q = process_noise(Phi, Q_c, tau)
        np.testing.assert_allclose(Q, Q.T, rtol=0, atol=1e-20 * tau)
        assert np.min(np.linalg.eigvalsh(0.5 * (Q + Q.T))) > -1e-18
    # For a short interval Q ~ Q_c tau (velocity random walk: sigma_v^2 = q tau).
    Phi = transition_matrix(system_matrix(C, f, r), 0.01)
    Q = process_noise(Phi, Q_c, 0.01)
    np.testing.assert_allclose(np.diag(Q)[3:], np.diag(Q_c)[3:] * 0.01, rtol=1e-2)
    # And for a random Phi and random PSD Q_c too.
    A = RNG.standard_normal((15, 15))
    Q_rand = process_noise(np.eye(15) + 0.1 * RNG.standard_normal((15, 15)), A @ A.T, 0.5)
    assert np.min(np.linalg.eigvalsh(Q_rand)) > -1e-10


def test_predict_propagates_velocity_random_walk():
    # Starting from P = 0, over t = 1 s: along the specific force the velocity variance grows as
    # q_a t; across it the gyro angle random walk adds |f|^2 q_g t^3 / 3 through F[DV, PSI].
    ekf = ErrorStateEKF(NOISE, np.zeros(15))
    r, v, C, f, _ = _truth()
    nav = NavState(0.0, r, v, C)
    for _ in range(100):
        ekf.predict(nav, f, 0.01)
    q_a, q_g = NOISE.accelerometer_noise_density**2, NOISE.gyroscope_noise_density**2
    u_f = C @ f / np.linalg.norm(f)
    e_perp = np.cross(u_f, [1.0, 0.0, 0.0])
    e_perp /= np.linalg.norm(e_perp)
    P_vv, P_rr = ekf.P[DV, DV], ekf.P[DR, DR]
    assert u_f @ P_vv @ u_f == pytest.approx(q_a, rel=1e-2)
    assert e_perp @ P_vv @ e_perp == pytest.approx(q_a + (f @ f) * q_g / 3.0, rel=1e-2)
    # Position from integrated velocity noise: q_a t^3 / 3 (+ |f|^2 q_g t^5 / 20 across f).
    assert u_f @ P_rr @ u_f == pytest.approx(q_a / 3.0, rel=2e-2)
    assert e_perp @ P_rr @ e_perp == pytest.approx(q_a / 3.0 + (f @ f) * q_g / 20.0, rel=2e-2)
    # Attitude: gyro angle random walk q_g t.
    np.testing.assert_allclose(np.diag(ekf.P)[6:9], q_g, rtol=1e-2)
    assert np.min(np.linalg.eigvalsh(ekf.P)) > -1e-18


# --------------------------------------------------------------------------
# Static closed-loop run
# --------------------------------------------------------------------------
def test_loosely_coupled_static_converges():
    r = earth.geodetic_to_ecef(LAT, LON, H)
    C = C_N_E @ euler_to_dcm(0.0, 0.0, np.deg2rad(30.0))
    f_true = -C.T @ earth.gravity_ecef(r)
    w_true = C.T @ earth.OMEGA_IE_E
    b_a = np.array([5e-3, -4e-3, 8e-3])  # ~0.5-0.8 mg, body FLU (level: z is up)
    f_meas = f_true + b_a
    lever = np.array([-1.0, 0.0, 2.5])
    lat_a, lon_a, alt_a = earth.ecef_to_geodetic(r + C @ lever)
    config = FilterConfig(noise=NOISE, lever_arm_b=tuple(lever))
    # Start as at a quay: levelled on the biased accelerometers, 1 m position error.
    initial = NavState(0.0, r + C_N_E @ np.array([1.0, -0.5, 0.8]), np.zeros(3), level(C, f_meas, f_true))
    lc = LooselyCoupled(config, initial)
    cov_enu = np.diag([0.5**2, 0.5**2, 1.0**2])
    for k in range(1, 30001):  # 300 s at 100 Hz, fixes at 1 Hz
        t = k * 0.01
        lc.add_imu(t, f_meas, w_true)
        if k % 100 == 0:
            res = lc.add_gnss_position(t, float(lat_a), float(lon_a), float(alt_a), cov_enu)
            assert res.accepted
    assert np.linalg.norm(lc.nav.r_e - r) < 0.1
    assert np.linalg.norm(lc.nav.v_e) < 0.01
    # At rest the horizontal bias and tilt are not separable (levelling hid them); the vertical
    # accelerometer bias is observable through the height.
    up_b = C.T @ C_N_E[:, 2]
    assert lc.b_a @ up_b == pytest.approx(b_a @ up_b, rel=0.2)
    # The filter's own uncertainty is consistent with the small errors it has reached.
    sigma_pos = np.sqrt(np.diag(C_N_E.T @ lc.ekf.P[DR, DR] @ C_N_E))
    assert np.all(sigma_pos < 0.5)
    assert np.all(np.isfinite(lc.ekf.P))
