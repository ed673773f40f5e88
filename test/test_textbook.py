"""The textbook loosely coupled filter (test/textbook_lc.py) and insgps_ros's filter on the same inputs.

The textbook filter is an independent reference (Groves ch. 5 and 14, written without reading
insgps_ros's filter): these tests check it against the simulator's truth and its own linearisation,
then hold ``FusionComponent`` to it at the end of a GNSS outage (issue 23). The full side-by-side
comparison, with KF-GINS and the Husky recording, is ``bench/compare_filters.py``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import textbook_lc as tb

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))

#: The run of the comparison: harbour_patrol's first 300 s with a 30 s outage after the 165 deg
#: turn at 200-236 s, the consumer IMU (21 states and Gauss-Markov bias states in ours).
GRADE, SEED, OUTAGE, DURATION = "consumer", 0, (250.0, 280.0), 300.0


def _sim(grade: str = GRADE, duration: float = DURATION, outage: tuple[float, float] | None = OUTAGE):
    import compare_filters as cf

    cf.ev.configure("harbour_patrol")
    run = cf.ev.simulate(cf.ev.scenario(grade, outage=outage, duration=duration), SEED)
    values = cf.ev.fusion_values(run, grade, cf.ev.CONFIGS["default"])
    figures, scale = cf.figures_of(values)
    g = run.gnss
    inp = cf.Inputs(
        f"harbour_patrol {grade}",
        run.t_imu,
        run.imu.f_ib_b,
        run.imu.w_ib_b,
        tb.Fixes(g.t, g.lat, g.lon, g.alt, g.cov_enu),
        values,
        figures,
        cf.options_of(values, scale),
        outage or (duration, duration),
    )
    return run, inp


def _truth_ned(run, k: int) -> tuple[np.ndarray, np.ndarray]:
    tr = run.truth
    Cen = tb.C_e_n(tr.lat[k], tr.lon[k])
    return Cen @ tr.v_e[k], Cen @ tr.C_b_e[k] @ tb.FLU_FRD


def test_wgs84_helpers_round_trip_and_gravity():
    """Geodetic <-> ECEF round trip; normal gravity at the equator and the pole (Groves eq. 2.134)."""
    for L, lam, h in ((0.3, -1.2, 35.0), (1.4, 2.9, -20.0), (-0.9, 0.1, 1000.0)):
        assert np.allclose(tb.ecef_to_geodetic(tb.geodetic_to_ecef(L, lam, h)), (L, lam, h), atol=1e-9)
    assert tb.gravity_ned(0.0, 0.0)[2] == pytest.approx(9.7803253359)
    assert tb.gravity_ned(math.pi / 2, 0.0)[2] == pytest.approx(9.8321849378, abs=1e-7)
    assert tb.gravity_ned(0.7, 1000.0)[2] == pytest.approx(tb.gravity_ned(0.7, 0.0)[2] - 3.086e-3, abs=2e-5)
    C = tb.euler_to_dcm(0.1, -0.2, 2.5)
    assert np.allclose(tb.dcm_to_euler(C), [0.1, -0.2, 2.5]) and np.allclose(C @ C.T, np.eye(3))
    # At rest, FRD: the specific force reads -g along the body's down axis.
    assert np.allclose(tb.level(C.T @ np.array([0.0, 0.0, -9.81])), (0.1, -0.2))


def test_strapdown_follows_the_simulated_truth():
    """The error-free IMU output of the simulator, mechanised from the true state, stays on the truth.

    The simulator's gravity (a J2 model) differs from the normal gravity here by 5.7e-5 m/s^2 north
    at 60 deg N, 0.1 m over 60 s; a Coriolis, transport-rate or frame error would be metres.
    """
    from insgps_ros.sim.trajectory import ideal_imu

    run, _ = _sim("industrial", 61.0, None)
    tr = run.truth
    t, f, w = ideal_imu(tr)
    v0, C0 = _truth_ned(run, 0)
    init = tb.InitialState(0.0, tr.lat[0], tr.lon[0], tr.alt[0], v0, C0, np.ones(3), np.ones(3), np.ones(3))
    kf = tb.TextbookFilter(init, tb.ImuFigures(1e-4, 1e-6, 1e-3, 1e-5, 1e-4, 1e-2))
    for k in range(6000):
        kf.mechanise(*kf.compensate(f[k], w[k]), t[k] - kf.t)
        kf.t = t[k]
    k = 6000
    d = tb.ned_error(kf.L, kf.lam, kf.h, tr.lat[k], tr.lon[k], tr.alt[k])
    v, C = _truth_ned(run, k)
    assert np.hypot(d[0], d[1]) < 0.15 and abs(d[2]) < 0.02
    assert np.linalg.norm(kf.v - v) < 5e-3
    assert np.linalg.norm(tb.attitude_error(kf.C, C)) < 1e-6


@pytest.mark.parametrize("name", ["r", "v", "psi", "b_a", "b_g", "s_a", "s_g"])
def test_transition_matrix_predicts_the_nonlinear_error_growth(name):
    """``Phi`` (from ``F``, eq. 14.63-14.71) against two mechanisations 20 s apart in their errors.

    A true and an estimated state differing by one error (each block in turn) are mechanised with
    the same measurements for 20 s at 100 m/s; the position, velocity and attitude differences must
    each be ``Phi dx`` to 0.3 % of their size: every block's sign and frame convention, the
    sensor-error columns, and the Earth-rate and transport-rate terms (which a 3 % check misses).
    """
    rng = np.random.default_rng(1)
    L, lam, h = 0.9, 0.2, 50.0
    v = np.array([80.0, -60.0, 1.0])
    C = tb.euler_to_dcm(0.05, -0.03, 1.0)
    b_a, b_g = np.array([0.02, -0.01, 0.03]), np.array([1e-3, -2e-3, 5e-4])
    s_a, s_g = np.array([1e-3, -2e-3, 3e-3]), np.array([-2e-3, 1e-3, 4e-3])
    f_true = np.array([0.3, -0.2, -9.8])  # body FRD
    w_true = np.array([0.01, -0.02, 0.06])
    M = tb.imu_to_body(np.zeros(3))  # FLU -> FRD
    f_meas = M.T @ ((1.0 + s_a) * f_true + b_a)  # the IMU's output, FLU
    w_meas = M.T @ ((1.0 + s_g) * w_true + b_g)
    size = {"r": 1000.0, "v": 0.5, "psi": 2e-4, "b_a": 2e-4, "b_g": 2e-6, "s_a": 1e-4, "s_g": 1e-4}[name]
    dx = np.zeros(21)
    sl = {"r": tb.R, "v": tb.V, "psi": tb.PSI, "b_a": tb.BA, "b_g": tb.BG, "s_a": tb.SA, "s_g": tb.SG}[name]
    dx[sl] = size * rng.standard_normal(3)

    figures = tb.ImuFigures(
        1e-4, 1e-6, 1e-3, 1e-5, 1e-4, 1e-2, gyroscope_scale_sigma=1e-2, accelerometer_scale_sigma=1e-2
    )
    options = tb.Options(scale_factors=True)

    def filt(x: np.ndarray) -> tb.TextbookFilter:
        """The estimate that is the truth with error ``x`` (the error-state conventions of the module)."""
        R_N, R_E = tb.radii(L)
        init = tb.InitialState(
            0.0,
            L + x[0] / (R_N + h),
            lam + x[1] / ((R_E + h) * math.cos(L)),
            h - x[2],
            v + x[tb.V],
            tb.rodrigues(x[tb.PSI]) @ C,
            np.ones(3),
            np.ones(3),
            np.ones(3),
            b_a - x[tb.BA],
            b_g - x[tb.BG],
        )
        kf = tb.TextbookFilter(init, figures, options)
        kf.s_a, kf.s_g = s_a - x[tb.SA], s_g - x[tb.SG]
        return kf

    truth, est = filt(np.zeros(21)), filt(dx)
    for k in range(1, 2001):
        truth.propagate(f_meas, w_meas, 0.01 * k)
        est.propagate(f_meas, w_meas, 0.01 * k, keep_phi=True)
    got = np.zeros(21)
    got[tb.R] = tb.ned_error(est.L, est.lam, est.h, truth.L, truth.lam, truth.h)
    got[tb.V] = est.v - truth.v
    got[tb.PSI] = tb.attitude_error(est.C, truth.C)
    want = est.Phi_acc @ dx
    for block, floor in ((tb.R, 1e-6), (tb.V, 1e-7), (tb.PSI, 1e-11)):
        size = max(float(np.abs(want[block]).max()), floor)
        assert np.allclose(got[block], want[block], rtol=0.0, atol=3e-3 * size), (
            block,
            got[block],
            want[block],
        )


@pytest.fixture(scope="module")
def comparison():
    """The run of the comparison through the textbook filter (from the truth and as a user starts it)
    and through ``FusionComponent`` as bench/eval.py runs it."""
    import compare_filters as cf

    run, inp = _sim()
    t0, t1 = inp.outage
    truth = cf.truth_start(run, inp)
    tb_truth, res_truth = cf.run_textbook(inp, truth, "tb-truth", smoother=True)
    tb_user, _ = cf.run_textbook(inp, cf.sim_user_start(inp), "tb-user")
    ours = cf.run_ours(inp)
    times = cf.checkpoint_times(t0, t1, 0.01)
    tr = run.truth
    err = {
        trk.name: cf.horizontal_errors(trk, tr.t, tr.lat, tr.lon, tr.alt, times)
        for trk in (tb_truth, tb_user, ours)
    }
    return {"run": run, "inp": inp, "res_truth": res_truth, "tracks": (tb_truth, tb_user, ours), "err": err}


def test_textbook_filter_from_the_truth_is_plausible(comparison):
    """Started from the truth with the scenario's sensor figures: well inside the fixes' scatter outside
    the outage, an end-of-outage error inside its own 3-sigma, the attitude, accelerometer and
    acceleration errors at the outage start inside 4 sigma, forward and smoothed, the smoother the
    tighter."""
    import compare_filters as cf

    run, res = comparison["run"], comparison["res_truth"]
    t0, t1 = comparison["inp"].outage
    tr = run.truth
    k = np.round(res.t * 100).astype(int)
    d = tb.ned_error(res.lat, res.lon, res.h, tr.lat[k], tr.lon[k], tr.alt[k])
    h = np.hypot(d[:, 0], d[:, 1])
    fixes = (res.t > 60.0) & ~((res.t > t0) & (res.t < t1))
    rms = float(np.sqrt(np.mean(h[fixes] ** 2)))
    g = run.gnss
    e = g.error_enu[g.valid & (g.t > 60.0)]
    rms_fixes = float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2)))  # 7.2 m: 4.9 m white per axis
    assert rms < 0.7 * rms_fixes, (rms, rms_fixes)
    # The predicted covariance at the first fix after the outage: the prior of that update.
    after = next(e for e in res.epochs if e.t >= t1 - 1e-6)
    P_h = after.P_prior[:2, :2]
    e_end = d[np.argmin(np.abs(res.t - (t1 - 0.01))), :2]
    nees = float(e_end @ np.linalg.solve(P_h, e_end))
    assert nees < 11.8, nees  # chi-square 2 dof, 99.7 %
    sm = tb.rts_smooth(res)
    i = int(np.searchsorted([e.t for e in res.epochs], t0 + 1e-9)) - 1
    fwd, smo = res.epochs[i], sm[i]
    assert np.all(np.diag(smo.P) <= np.diag(fwd.P) * (1 + 1e-9))
    ref = cf.truth_held(run, t0)
    window = cf.window_of(comparison["inp"], *cf.true_imu(run))
    for e in (fwd, smo):
        # The attitude; the effective accelerometer error (the bias, and what the scale factors and
        # the unmodelled misalignment and cross-axis terms make of the motion) against the bias
        # sigma; and the horizontal acceleration error they make together (what an outage starts
        # with): each inside 4 sigma.
        held = cf._held_tb(e, res.imu_to_body)
        errors = cf.held_errors(held, ref, res.imu_to_body, window)
        psi = tb.attitude_error(e.C, ref.C_b_n)
        assert np.all(np.abs(psi) < 4.0 * held.sig_psi), psi
        assert np.all(np.abs(errors["ba"]) < 4.0 * np.array(errors["sig_ba"])), errors
        assert np.all(np.abs(errors["acc"]) < 4.0 * np.array(errors["sig_acc"])), errors


#: Agreement asked of the two filters at the end of the outage: 25 % of the textbook's error + 1 m.
AGREE_REL, AGREE_ABS = 0.25, 1.0


def test_ours_and_the_textbook_agree_at_the_end_of_the_outage(comparison):
    """Issue 23: on the same inputs, ``FusionComponent`` (its own alignment) and the textbook filter
    started with the same information (first fix, levelled, ``initial_heading`` and its sigma) end the
    30 s outage with the same horizontal error, within 25 % + 1 m, and both within 25 % + 1 m of the
    textbook started from the truth."""
    err = comparison["err"]
    ours, user, truth = err["ours"][-1], err["tb-user"][-1], err["tb-truth"][-1]
    assert abs(ours - user) <= AGREE_REL * user + AGREE_ABS, (ours, user, truth)
    assert abs(ours - truth) <= AGREE_REL * truth + AGREE_ABS, (ours, user, truth)
    assert abs(user - truth) <= AGREE_REL * truth + AGREE_ABS, (ours, user, truth)


def test_the_textbook_filter_takes_the_lever_arm_and_mounting(comparison):
    """The same run with the IMU mounted rotated (samples rotated into its frame) and told so: the
    textbook filter's track is the same to centimetres."""
    inp = comparison["inp"]
    rpy = np.radians([90.0, 0.0, -90.0])
    C_imu_base = tb.euler_to_dcm(*rpy)
    sub = slice(0, 9000)  # 90 s
    t, f, w = inp.t[sub], inp.f[sub] @ C_imu_base, inp.w[sub] @ C_imu_base  # f_imu = C_base^imu f_base
    init = tb.InitialState(0.0, *_start(comparison))
    a = tb.run(t, inp.f[sub], inp.w[sub], inp.fixes, init, inp.figures, inp.options)
    b = tb.run(t, f, w, inp.fixes, init, inp.figures, replace(inp.options, mounting_rpy=rpy))
    d = tb.ned_error(a.lat, a.lon, a.h, b.lat, b.lon, b.h)
    assert np.abs(d).max() < 0.02


def _start(comparison) -> tuple:
    run = comparison["run"]
    tr = run.truth
    v, C = _truth_ned(run, 0)
    return (
        tr.lat[0],
        tr.lon[0],
        tr.alt[0],
        v,
        C,
        np.full(3, 0.5),
        np.full(3, 0.05),
        np.radians([0.05, 0.05, 0.5]),
    )
