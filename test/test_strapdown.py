"""Tests of the ECEF strapdown mechanisation, its exact inverse, and its linearisation (the EKF's Phi)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from insgps_ros.nav import earth
from insgps_ros.nav.error_model import BA, BG, DR, DV, PSI, system_matrix, transition_matrix
from insgps_ros.nav.rotation import dcm_to_rotvec, euler_to_dcm, rotvec_to_dcm, skew
from insgps_ros.nav.strapdown import (
    NavState,
    body_rotation,
    earth_rotation,
    integrate,
    inverse_mechanise,
    mechanise,
)
from insgps_ros.sim.scenario import load_scenario
from insgps_ros.sim.trajectory import ideal_imu, make_trajectory

RNG = np.random.default_rng(11)
ARCSEC = np.deg2rad(1.0 / 3600.0)


@pytest.fixture(scope="module")
def harbour():
    """Truth of the 20-minute harbour patrol and its ideal IMU output."""
    truth = make_trajectory(load_scenario("harbour_patrol").profile)
    t, f, w = ideal_imu(truth)
    return truth, t, f, w


def _rest_state(lat_deg=59.9, lon_deg=10.73, h=3.0, rpy=(0.02, -0.01, 0.7)):
    lat, lon = np.deg2rad(lat_deg), np.deg2rad(lon_deg)
    r = earth.geodetic_to_ecef(lat, lon, h)
    C = earth.C_n_e(lat, lon) @ euler_to_dcm(*rpy)
    return NavState(0.0, r, np.zeros(3), C)


# --------------------------------------------------------------------------
# Stationary IMU
# --------------------------------------------------------------------------
@pytest.mark.parametrize("lat_deg", [59.9, 0.0, -45.0, 89.5])
def test_inverse_mechanise_at_rest(lat_deg):
    s = _rest_state(lat_deg=lat_deg)
    n, dt = 11, 0.01
    t = np.arange(n) * dt
    r = np.broadcast_to(s.r_e, (n, 3))
    v = np.zeros((n, 3))
    C = np.broadcast_to(s.C_b_e, (n, 3, 3))
    f, w = inverse_mechanise(t, r, v, C)
    assert f.shape == w.shape == (n - 1, 3)
    # Gyros see the Earth rate; accelerometers see the reaction to gravity (+g up, REP-145).
    w_expected = s.C_b_e.T @ np.array([0.0, 0.0, earth.OMEGA_IE])
    # (the rate comes from a DCM increment of 7e-7 rad: ~1e-16 rad of rounding / 0.01 s)
    np.testing.assert_allclose(w, np.broadcast_to(w_expected, w.shape), rtol=0, atol=1e-13)
    f_expected = -s.C_b_e.T @ earth.gravity_ecef(s.r_e)
    np.testing.assert_allclose(f, np.broadcast_to(f_expected, f.shape), rtol=0, atol=1e-9)
    # In ENU the specific force is (almost) straight up with the local gravity magnitude.
    lat, lon, _ = earth.ecef_to_geodetic(s.r_e)
    f_n = earth.C_e_n(lat, lon) @ s.C_b_e @ f[0]
    assert f_n[2] == pytest.approx(float(earth.normal_gravity(lat, 3.0)), abs=1.5e-4)
    assert np.hypot(f_n[0], f_n[1]) < 1e-4
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), earth.OMEGA_IE, rtol=1e-9)


def test_mechanise_keeps_rest():
    s0 = _rest_state()
    # Independently computed stationary IMU output.
    f = -s0.C_b_e.T @ earth.gravity_ecef(s0.r_e)
    w = s0.C_b_e.T @ earth.OMEGA_IE_E
    s = s0.copy()
    for k in range(1, 1001):
        s = mechanise(s, f, w, k * 0.01)
    assert s.t == pytest.approx(10.0)
    assert np.linalg.norm(s.r_e - s0.r_e) < 1e-3
    assert np.linalg.norm(s.v_e) < 1e-6
    assert np.linalg.norm(dcm_to_rotvec(s.C_b_e @ s0.C_b_e.T)) < 1e-10
    # No re-orthonormalisation: rounding may accumulate linearly, ~1e-16 per step.
    np.testing.assert_allclose(s.C_b_e @ s.C_b_e.T, np.eye(3), atol=1e-12)
    # The input state was not modified.
    np.testing.assert_array_equal(s0.v_e, np.zeros(3))


def test_mechanise_detects_missing_earth_rate():
    # Counter-check of the rest test: without the Earth rate the attitude drifts by w_ie t.
    s0 = _rest_state()
    f = -s0.C_b_e.T @ earth.gravity_ecef(s0.r_e)
    s = s0.copy()
    for k in range(1, 101):
        s = mechanise(s, f, np.zeros(3), k * 0.01)
    drift = np.linalg.norm(dcm_to_rotvec(s.C_b_e @ s0.C_b_e.T))
    assert drift == pytest.approx(earth.OMEGA_IE * 1.0, rel=1e-6)


def test_earth_rotation():
    for tau in (0.01, 1.0, 3600.0):
        np.testing.assert_allclose(
            earth_rotation(tau), rotvec_to_dcm([0.0, 0.0, -earth.OMEGA_IE * tau]), atol=1e-15
        )
    R = earth_rotation(np.array([0.01, 0.02]))
    assert R.shape == (2, 3, 3)
    np.testing.assert_allclose(R[1], earth_rotation(0.02), atol=0)


def test_navstate_copy_is_deep():
    s = _rest_state()
    c = s.copy()
    c.r_e[0] += 1.0
    c.C_b_e[0, 0] = 5.0
    assert c.r_e[0] != s.r_e[0]
    assert s.C_b_e[0, 0] != 5.0


# --------------------------------------------------------------------------
# Attitude increment
# --------------------------------------------------------------------------
def _c_avg_quadrature(alpha):
    """int_0^1 exp(s [alpha x]) ds by 12-point Gauss-Legendre (exact to ~1e-16 for |alpha| < 1)."""
    x, wq = np.polynomial.legendre.leggauss(12)
    A = skew(alpha)
    return sum(0.5 * wi * expm(0.5 * (xi + 1.0) * A) for xi, wi in zip(x, wq, strict=True))


@pytest.mark.parametrize("a", [0.0, 1e-9, 1e-5, 9.99e-5, 1.0001e-4, 1e-3, 0.05, 0.5, 2.0, 3.1])
def test_body_rotation_matches_expm(a):
    u = np.array([0.3, -0.5, 0.8])
    alpha = a * u / np.linalg.norm(u)
    C_new_old, C_avg = body_rotation(alpha)
    np.testing.assert_allclose(C_new_old, expm(skew(alpha)), rtol=0, atol=2e-15)
    np.testing.assert_allclose(C_new_old @ C_new_old.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(C_new_old) == pytest.approx(1.0, abs=1e-14)
    # Groves eq. 5.86 is the mean of exp(s [alpha x]) over the interval. Tolerance: the closed
    # form (1 - cos a) / a^2 loses digits to cancellation just above the series switch
    # (a = 1e-4): eps / a^2 relative, times |A| = a, ~2e-12 (see the xfail test below).
    np.testing.assert_allclose(C_avg, _c_avg_quadrature(alpha), rtol=0, atol=2e-12)


def test_body_rotation_series_branch_is_continuous():
    # The series branch is taken for |alpha|^2 < 1e-8; the two sides of the switch must agree
    # (to the ~eps/|alpha| ~ 2e-12 accuracy of the closed form there).
    u = np.array([1.0, 2.0, -2.0]) / 3.0
    # Two increments a few ulps apart that straddle |alpha|^2 = 1e-8.
    a_lo = a_hi = 1e-4
    while (u * a_lo) @ (u * a_lo) >= 1e-8:
        a_lo = np.nextafter(a_lo, 0.0)
    while (u * a_hi) @ (u * a_hi) < 1e-8:
        a_hi = np.nextafter(a_hi, 1.0)
    assert a_hi - a_lo < 1e-18
    below, above = body_rotation(u * a_lo), body_rotation(u * a_hi)
    np.testing.assert_allclose(below[0], above[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(below[1], above[1], rtol=0, atol=2e-12)
    # Each side against expm as well.
    for a2 in (1e-8 * (1 - 1e-6), 1e-8 * (1 + 1e-6)):
        alpha = u * np.sqrt(a2)
        np.testing.assert_allclose(body_rotation(alpha)[0], expm(skew(alpha)), rtol=0, atol=3e-16)
    # Series branch (below the switch) against the quadrature, tightly.
    alpha = u * 0.99e-4
    np.testing.assert_allclose(body_rotation(alpha)[1], _c_avg_quadrature(alpha), rtol=0, atol=1e-15)


@pytest.mark.parametrize("a", [1.0001e-4, 2e-4, 3e-4])
def test_body_rotation_c_avg_full_precision(a):
    u = np.array([1.0, 2.0, -2.0]) / 3.0
    alpha = u * a
    np.testing.assert_allclose(body_rotation(alpha)[1], _c_avg_quadrature(alpha), rtol=0, atol=1e-14)


def test_body_rotation_vectorised_equals_single():
    alpha = np.concatenate(
        [
            RNG.standard_normal((20, 3)) * 1e-5,
            RNG.standard_normal((20, 3)) * 0.01,
            RNG.standard_normal((5, 3)),
        ]
    )
    C_b, A_b = body_rotation(alpha)
    assert C_b.shape == A_b.shape == (45, 3, 3)
    for i in range(45):
        C_i, A_i = body_rotation(alpha[i])
        np.testing.assert_allclose(C_b[i], C_i, rtol=0, atol=1e-15)
        np.testing.assert_allclose(A_b[i], A_i, rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        C_b @ np.swapaxes(C_b, -1, -2), np.broadcast_to(np.eye(3), C_b.shape), atol=1e-14
    )


# --------------------------------------------------------------------------
# Consistency on the harbour patrol (acceptance)
# --------------------------------------------------------------------------
def test_ideal_imu_reproduces_harbour_patrol(harbour):
    truth, t, f, w = harbour
    assert t.shape == (120000,)
    np.testing.assert_allclose(np.diff(t), 0.01, rtol=1e-9)
    r, v, C = integrate(truth.state(0), t, f, w)
    # Horizontal error in the local ENU frame of each truth sample.
    C_e_n = earth.C_e_n(truth.lat[1:], truth.lon[1:])
    d_n = (C_e_n @ (r - truth.r_e[1:])[..., None])[..., 0]
    horizontal = np.hypot(d_n[:, 0], d_n[:, 1])
    assert np.max(horizontal) < 1.0
    assert np.max(np.abs(d_n[:, 2])) < 1.0
    psi = dcm_to_rotvec(C @ np.swapaxes(truth.C_b_e[1:], -1, -2))
    assert np.max(np.linalg.norm(psi, axis=1)) < 10.0 * ARCSEC
    assert np.max(np.linalg.norm(v - truth.v_e[1:], axis=1)) < 1e-2
    # The trajectory is not trivial: it moves kilometres and turns.
    assert np.linalg.norm(truth.r_e[-1] - truth.r_e[0]) > 1000.0
    assert np.ptp(truth.rpy[:, 2]) > 2.0


def test_integrate_equals_repeated_mechanise(harbour):
    truth, t, f, w = harbour
    k0, n = 9000, 300
    s = truth.state(k0)
    r, v, C = integrate(s, t[k0 : k0 + n], f[k0 : k0 + n], w[k0 : k0 + n])
    assert r.shape == v.shape == (n, 3)
    assert C.shape == (n, 3, 3)
    for k in range(n):
        s = mechanise(s, f[k0 + k], w[k0 + k], t[k0 + k])
        np.testing.assert_allclose(r[k], s.r_e, rtol=0, atol=1e-9)
        np.testing.assert_allclose(v[k], s.v_e, rtol=0, atol=1e-12)
        np.testing.assert_allclose(C[k], s.C_b_e, rtol=0, atol=1e-14)  # (a block: to rounding)
    assert s.t == pytest.approx(t[k0 + n - 1])


# --------------------------------------------------------------------------
# Linearisation: numerical Jacobian of the discrete mechanisation vs Phi
# --------------------------------------------------------------------------
K0 = 10000  # t = 100 s: inside the 4 deg/s turn at 4.25 m/s, with waves
N_STEPS = 100  # 1 s
BLOCKS = {"dr": DR, "dv": DV, "psi": PSI, "ba": BA, "bg": BG}
SIZES = {"dr": 1.0, "dv": 0.01, "psi": 1e-4, "ba": 1e-3, "bg": 1e-5}
# Noise floors of the extracted errors (rounding of ECEF coordinates of ~6.4e6 m etc.).
FLOOR = {"dr": 1e-8, "dv": 1e-10, "psi": 1e-14}


def _propagate_error(harbour, dx0, k0=K0, n=N_STEPS):
    """Integrate truth and estimate = truth + dx0 over n steps; return (dx_final, Phi_total)."""
    truth, t, f, w = harbour
    s = truth.state(k0)
    e = NavState(s.t, s.r_e + dx0[DR], s.v_e + dx0[DV], rotvec_to_dcm(dx0[PSI]) @ s.C_b_e)
    Phi = np.eye(15)
    for k in range(k0, k0 + n):
        # db = b_hat - b: the estimated INS is driven by f_true - db_a, w_true - db_g.
        f_hat, w_hat = f[k] - dx0[BA], w[k] - dx0[BG]
        Phi = transition_matrix(system_matrix(e.C_b_e, f_hat, e.r_e), t[k] - e.t) @ Phi
        s = mechanise(s, f[k], w[k], t[k])
        e = mechanise(e, f_hat, w_hat, t[k])
    psi = dcm_to_rotvec(e.C_b_e @ s.C_b_e.T)
    dx = np.concatenate([e.r_e - s.r_e, e.v_e - s.v_e, psi, dx0[BA], dx0[BG]])
    return dx, Phi


def _random_dx(blocks):
    dx = np.zeros(15)
    for name in blocks:
        u = RNG.standard_normal(3)
        dx[BLOCKS[name]] = SIZES[name] * u / np.linalg.norm(u)
    return dx


def test_transition_matrix_matches_mechanisation_all_errors(harbour):
    dx0 = _random_dx(SIZES)
    dx, Phi = _propagate_error(harbour, dx0)
    lin = Phi @ dx0
    for name, b in BLOCKS.items():
        assert np.linalg.norm(dx[b] - lin[b]) <= 0.02 * np.linalg.norm(lin[b]), name
    # The errors did evolve (the comparison is not trivially dx0 == dx0).
    assert np.linalg.norm(dx[DV] - dx0[DV]) > 0.1 * SIZES["dv"]


@pytest.mark.parametrize("source", list(BLOCKS))
def test_transition_matrix_matches_mechanisation_per_error(harbour, source):
    # Stricter: compare the *change* of the error over 1 s, (dx - dx0) vs (Phi - I) dx0, for one
    # error source at a time, so that every block of F is exercised on its own. Linearisation
    # errors are second order (e.g. |psi|^2 |f| / |psi||f| ~ 1e-4); the omitted J2 gravity
    # gradient makes the dr column ~0.5 % off. Tolerance 2 %.
    dx0 = _random_dx([source])
    dx, Phi = _propagate_error(harbour, dx0)
    inc_num = dx - dx0
    inc_lin = (Phi - np.eye(15)) @ dx0
    for name in ("dr", "dv", "psi"):
        b = BLOCKS[name]
        err = np.linalg.norm(inc_num[b] - inc_lin[b])
        assert err <= 0.02 * np.linalg.norm(inc_lin[b]) + FLOOR[name], (name, inc_num[b], inc_lin[b])
    # Each source has a visible effect on the velocity error after 1 s.
    assert np.linalg.norm(inc_lin[DV]) > 1e-7  # the smallest: Coriolis of dv, 2 w_ie 0.01 m/s


def test_transition_matrix_sign_conventions(harbour):
    # Direct checks of the signs of the error model, from the mechanisation only.
    # An accelerometer bias error db_a = b_hat - b > 0 means the INS under-reads the specific force.
    truth, *_ = harbour
    dx0 = np.zeros(15)
    dx0[BA] = [1e-3, 0.0, 0.0]
    dx, _ = _propagate_error(harbour, dx0)
    # dv ~ -C_mean db_a t over 1 s (C_mean: the mean attitude of the turn and waves over the second).
    C_mean = truth.C_b_e[K0 : K0 + N_STEPS + 1].mean(axis=0)
    np.testing.assert_allclose(dx[DV], -C_mean @ dx0[BA] * 1.0, rtol=0, atol=0.02 * 1e-3)
    dx0 = np.zeros(15)
    dx0[BG] = [0.0, 0.0, 1e-5]
    dx, _ = _propagate_error(harbour, dx0)
    # psi ~ -C_mean db_g t.
    np.testing.assert_allclose(dx[PSI], -C_mean @ dx0[BG] * 1.0, rtol=0, atol=0.02 * 1e-5)
