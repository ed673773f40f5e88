"""Issue 11: scale-factor states, Gauss-Markov bias instability, the error budget (fast checks).

The Monte Carlo itself is ``make eval`` (``bench/eval.py``), not part of the tests.
"""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from insgps_ros.graph.ins import InsComponent
from insgps_ros.graph.params import ParameterError, imu_error_states, parse
from insgps_ros.graph.types import ImuSample
from insgps_ros.nav.ekf import ErrorStateEKF
from insgps_ros.nav.error_model import DV, PSI, GnssErrorProcess, bias_instability_density, ins_noise_density
from insgps_ros.nav.imu_model import (
    DEG_PER_H,
    PPM,
    ImuErrorModel,
    ImuErrorStates,
    ImuNoise,
    compensate,
    corrupt,
)
from insgps_ros.nav.strapdown import NavState

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _nav() -> NavState:
    r = np.array([6378137.0 * 0.5, 0.0, 6356752.0 * math.sqrt(3.0) / 2.0])
    return NavState(0.0, r, np.zeros(3), np.eye(3))


def test_scale_states_add_six_and_couple_through_f_and_w():
    """21 INS states (24 with the GNSS ones, which stay at 15:18); F couples ds_a via f, ds_g via w."""
    noise = ImuNoise.preset("consumer")
    es = ImuErrorStates(scale_factors=True, accelerometer_scale_sigma=1e-3, gyroscope_scale_sigma=2e-3)
    ekf = ErrorStateEKF(noise, np.ones(15), GnssErrorProcess((0.5, 0.5, 1.0), 60.0), _nav().r_e, 0.0, es)
    assert ekf.n == 24 and (ekf.SA, ekf.SG) == (slice(18, 21), slice(21, 24))
    assert np.allclose(np.diag(ekf.P)[ekf.SA], 1e-6) and np.allclose(np.diag(ekf.P)[ekf.SG], 4e-6)
    assert ErrorStateEKF(noise, np.ones(15), None, None, 0.0, es).n == 21
    assert ErrorStateEKF(noise, np.ones(15), None, None, 0.0, replace(es, scale_factors=False)).n == 15
    f, w, tau = np.array([0.5, -0.2, 9.8]), np.array([0.01, 0.0, 0.1]), 0.01
    ekf.predict(_nav(), f, tau, w)
    Phi = ekf.Phi_since
    # Groves eq. 14.48 extended: dv_dot = -C diag(f) ds_a, psi_dot = -C diag(w) ds_g (C = I here).
    assert np.allclose(Phi[DV, ekf.SA], -np.diag(f) * tau, rtol=1e-3, atol=1e-7)
    assert np.allclose(Phi[PSI, ekf.SG], -np.diag(w) * tau, rtol=1e-3, atol=1e-7)
    # A fix sees no scale-factor column; the feedback resets the states and moves the estimate.
    ekf.x[ekf.SA] = [1e-4, 0.0, 0.0]
    s_a, s_g = ekf.correct_scale(np.zeros(3), np.zeros(3))
    assert s_a[0] == -1e-4 and not ekf.x[ekf.SA].any() and not s_g.any()


def test_gauss_markov_instability_in_the_bias_noise():
    noise = ImuNoise.preset("industrial")
    es = ImuErrorStates(gyroscope_bias_instability=1.0 * DEG_PER_H, gyroscope_bias_correlation_time=300.0)
    Q = bias_instability_density(ins_noise_density(noise), es)
    q_g = 2.0 * (1.0 * DEG_PER_H) ** 2 / 300.0
    assert Q[12, 12] == pytest.approx(noise.gyroscope_random_walk**2 + q_g)
    assert Q[9, 9] == pytest.approx(noise.accelerometer_random_walk**2)  # no accelerometer part given
    for tau in (0.0, math.inf):
        off = replace(es, gyroscope_bias_correlation_time=tau)
        assert bias_instability_density(ins_noise_density(noise), off)[12, 12] == pytest.approx(
            noise.gyroscope_random_walk**2
        )


def test_parameters_choose_the_states_per_preset():
    assert imu_error_states(parse({"imu.grade": "consumer"})).n_scale_states == 6
    assert imu_error_states(parse({"imu.grade": "industrial"})).n_scale_states == 0
    on = imu_error_states(parse({"imu.grade": "industrial", "imu.gyroscope_scale_sigma": 300}))
    assert on.n_scale_states == 6 and on.gyroscope_scale_sigma == pytest.approx(300 * PPM)
    off = parse({"imu.grade": "consumer", "filter.scale_factors": False})
    assert imu_error_states(off).n_scale_states == 0
    rw_only = imu_error_states(parse({"imu.grade": "consumer", "imu.gyroscope_bias_correlation_time": 0.0}))
    assert rw_only.gyroscope_bias_correlation_time == math.inf and rw_only.gauss_markov_density()[1] == 0.0
    with pytest.raises(ParameterError, match=r"imu\.accelerometer_scale_sigma"):
        parse({"imu.accelerometer_scale_sigma": -1.0})


def test_ins_applies_the_scale_estimates():
    """/ins/imu_scale: (x - b) / (1 + s) per axis; a 15-state fusion never sends one (no change)."""
    ins = InsComponent()
    ins.on_reset(__import__("insgps_ros.graph.frames", fromlist=["nav_to_odom"]).nav_to_odom(_nav()))
    s = ImuSample(0.01, np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, 0.1]))
    ins.on_scale(ImuSample(0.0, np.array([0.0, 0.0, 0.01]), np.array([0.0, 0.0, -0.02])))
    ins.on_imu(s)
    assert ins.w_ib_b[2] == pytest.approx(0.1 / 0.98)
    assert np.allclose(compensate(np.array([2.0]), np.array([1.0]), np.array([0.25])), 0.8)


def test_simulator_adds_gauss_markov_instability_without_changing_the_rest():
    t = np.arange(0.0, 600.0, 0.01)
    f = np.tile([0.0, 0.0, 9.81], (len(t), 1))
    w = np.zeros((len(t), 3))
    model = ImuErrorModel.preset("consumer")
    plain = corrupt(t, f, w, model, np.random.default_rng(3))
    gm = corrupt(t, f, w, replace(model, bias_instability=True), np.random.default_rng(3))
    assert np.array_equal(plain.M_g, gm.M_g)
    extra = gm.b_g - plain.b_g
    sigma = ImuErrorStates.preset("consumer").gyroscope_bias_instability
    assert 0.3 * sigma < float(np.std(extra)) < 3.0 * sigma
    # The rest of a seed's draws (the GNSS errors come after the IMU's) is as before.
    r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
    corrupt(t, f, w, model, r1)
    corrupt(t, f, w, replace(model, bias_instability=True), r2)
    assert r1.standard_normal() == r2.standard_normal()


@pytest.fixture(scope="module")
def consumer_run():
    """paper_square (240 s, four 90 deg turns) with a consumer IMU, through the fusion and smoother."""
    sys.path.insert(0, str(BENCH))
    import eval as ev

    from insgps_ros.sim.scenario import load_scenario, simulate

    sc = load_scenario("paper_square")
    sc = replace(sc, imu=replace(ImuErrorModel.preset("consumer"), bias_instability=True))
    run = simulate(sc, 1)
    return run, ev


def test_closed_loop_estimates_the_gyro_scale_factor_and_smooths(consumer_run, tmp_path):
    run, ev = consumer_run
    from insgps_ros.graph.fusion import FusionComponent
    from insgps_ros.graph.gps_sim import GpsSimComponent
    from insgps_ros.graph.imu_sim import ImuSimComponent
    from insgps_ros.smoother import EpochStore, rts_backward, smoothed_states

    values = ev.fusion_values(run, "consumer", {})
    fc = FusionComponent(values)
    store = EpochStore(tmp_path)
    fc.recorder = store
    imu, gps = ImuSimComponent(run), GpsSimComponent(run)
    samples = []
    for t in run.t_imu:
        for s, _ in imu.until(float(t)):
            fc.on_imu(s)
            samples.append(s)
        for fix in gps.until(float(t)):
            fc.on_fix(fix)
    assert fc.ekf is not None and fc.ekf.n_scale == 6 and fc.s_g is not None
    assert fc.ekf.n_gm == 6  # the consumer preset's Gauss-Markov bias states
    assert fc.ins is not None and np.array_equal(fc.ins.s_g, fc.s_g)  # carried to the INS
    # Weakly observable with 5 m fixes (make eval: the gyro z sigma falls by a few per cent over a
    # 20-minute run), but consistent: the estimates within 3 sigma of the truth, the sigmas below the prior.
    ekf = fc.ekf
    for sl, true, s_hat, prior in (
        (ekf.SA, np.diag(run.imu.M_a), fc.s_a, ekf.error_states.accelerometer_scale_sigma),
        (ekf.SG, np.diag(run.imu.M_g), fc.s_g, ekf.error_states.gyroscope_scale_sigma),
    ):
        sigma = np.sqrt(np.diag(ekf.P)[sl])
        assert np.all(np.abs(s_hat - true) < 3.0 * sigma), (s_hat, true, sigma)
        assert np.all(sigma < prior) and np.any(sigma < 0.999 * prior)
    records = store.records()
    assert "s_g" in records.dtype.names and "gm_states" in records.dtype.names
    sm = rts_backward(records, store.allocate_smoothed())
    out = list(smoothed_states(records, sm, fc.config, samples))
    assert len(out) > 0.8 * len(samples) and all(np.isfinite(o.nav.r_e).all() for o in out[::500])
    store.close()


def test_error_budget_adds_up_to_the_filter_error(consumer_run):
    """From the truth, one source at a time: the terms add up (as vectors) to the total, the filter's own."""
    run, ev = consumer_run
    from insgps_ros.graph.fusion import FusionComponent
    from insgps_ros.graph.gps_sim import GpsSimComponent
    from insgps_ros.graph.imu_sim import ImuSimComponent
    from insgps_ros.nav.earth import C_e_n, ecef_to_geodetic

    t0, t1 = 150.0, 170.0  # a 20 s span with a turn (165-175 s), fixes ignored from t0 on
    fc = FusionComponent(ev.fusion_values(run, "consumer", {"filter.scale_factors": False}))
    imu, gps = ImuSimComponent(run), GpsSimComponent(run)
    start = end = None
    for t in run.t_imu:
        t = float(t)
        if t > t1 + 1e-9:
            break
        for s, _ in imu.until(t):
            fc.on_imu(s)
        for fix in gps.until(t):
            if fix.t <= t0 + 1e-9:
                fc.on_fix(fix)
        if abs(t - t0) < 1e-6:
            start = (fc.nav, fc.b_a.copy(), fc.b_g.copy(), ev._scale_estimates(fc))
        end = fc.nav
    budget = ev.error_budget(run, start, t0, t1)
    Cn = C_e_n(*ecef_to_geodetic(run.truth.r_e[0])[:2])
    own = (Cn @ (end.r_e - run.truth.r_e[round(t1 * 100)]))[:2]
    total = np.array(budget["total"])
    assert np.linalg.norm(total - own) < 0.05 * np.linalg.norm(own) + 0.05
    parts = sum(np.array(budget[k]) for k in ev.BUDGET_TERMS)
    assert np.linalg.norm(parts - total) < 0.1 * np.linalg.norm(total) + 0.1


def test_gyro_misalignment_states_model_the_off_diagonal_errors():
    """filter.gyro_misalignment: six more states; F predicts the attitude error of a misaligned gyro."""
    from insgps_ros.graph.fusion import FusionComponent
    from insgps_ros.nav.earth import C_n_e, geodetic_to_ecef
    from insgps_ros.nav.error_model import MISALIGNMENT, gyro_compensation
    from insgps_ros.nav.rotation import dcm_to_rotvec, euler_to_dcm
    from insgps_ros.nav.strapdown import mechanise

    lat, lon = math.radians(59.9), math.radians(10.7)
    r = geodetic_to_ecef(lat, lon, 0.0)
    C = C_n_e(lat, lon) @ euler_to_dcm(0.05, -0.02, 0.7)
    nav = NavState(0.0, r, np.zeros(3), C)
    es = ImuErrorStates(True, 1e-2, 1e-2, gyro_misalignment=True, gyroscope_misalignment_sigma=5e-3)
    ekf = ErrorStateEKF(ImuNoise.preset("consumer"), np.full(15, 1e-6), None, r, 0.0, es)
    assert ekf.n == 27 and ekf.MG == slice(21, 27)
    w, f = np.array([0.02, -0.01, 0.1]), np.array([0.1, 0.3, 9.81])
    M = np.zeros((3, 3))
    M[0, 2], M[2, 0], M[1, 0] = 1e-3, -2e-3, 0.5e-3
    truth = est = nav
    for k in range(100):
        ekf.predict(est, f, 0.01, w + M @ w)
        truth = mechanise(truth, f, w, 0.01 * (k + 1))
        est = mechanise(est, f, w + M @ w, 0.01 * (k + 1))
    ekf.flush()
    x = np.zeros(ekf.n)
    x[ekf.MG] = -M[MISALIGNMENT]  # estimate (zero) minus truth
    psi = dcm_to_rotvec(est.C_b_e @ truth.C_b_e.T)
    assert np.allclose((ekf.Phi_since @ x)[PSI], psi, rtol=0.02, atol=1e-7)
    assert np.allclose(gyro_compensation(np.zeros(3), M[MISALIGNMENT]) @ (np.eye(3) + M), np.eye(3))
    with pytest.raises(ParameterError, match=r"ins\.mode: internal"):
        FusionComponent(parse({"filter.gyro_misalignment": True}))


def test_external_ins_with_imu_scale_equals_the_in_process_loop(consumer_run):
    """ins_node + fusion_node (/ins/reset, /ins/imu_bias, /ins/imu_scale) = the in-process loop."""
    run, ev = consumer_run
    from insgps_ros.graph.fusion import FusionComponent
    from insgps_ros.graph.gps_sim import GpsSimComponent
    from insgps_ros.graph.imu_sim import ImuSimComponent

    def drive(mode: str) -> tuple[np.ndarray, int]:
        values = ev.fusion_values(run, "consumer", {})
        values["ins.mode"] = mode
        fc = FusionComponent(values)
        ins = InsComponent() if mode == "external" else None
        imu, gps = ImuSimComponent(run), GpsSimComponent(run)
        scales = 0

        def deliver(out) -> None:
            nonlocal scales
            if ins is None:
                return
            for sc in out.scale:
                ins.on_scale(sc)
                scales += 1
            for b in out.bias:
                ins.on_bias(b)
            for r in out.reset:
                ins.on_reset(r)

        for t in run.t_imu[:9000]:
            for s, _ in imu.until(float(t)):
                odom = ins.on_imu(s) if ins is not None else None
                deliver(fc.on_imu(s))
                if odom is not None:
                    deliver(fc.on_ins_odom(odom))
            for fix in gps.until(float(t)):
                deliver(fc.on_fix(fix))
        assert fc.nav is not None and fc.s_g is not None
        return fc.nav.r_e, scales

    r_int, _ = drive("internal")
    r_ext, scales = drive("external")
    assert scales > 50
    assert np.linalg.norm(r_ext - r_int) < 1e-3


def test_gauss_markov_bias_states_saturate_and_feed_back():
    """filter.bias_states: six states of their own, exact discretisation (Groves eq. 14.90), fed back."""
    noise = ImuNoise.preset("consumer")
    sigma, T = 20.0 * DEG_PER_H, 100.0
    es = ImuErrorStates(
        gyroscope_bias_instability=sigma,
        gyroscope_bias_correlation_time=T,
        accelerometer_bias_instability=1e-3,
        accelerometer_bias_correlation_time=T,
        bias_states=True,
    )
    assert es.n_bias_states == 6 and replace(es, bias_states=False).n_bias_states == 0
    gm = ErrorStateEKF(noise, np.full(15, 1e-12), None, None, 0.0, es)
    assert gm.n == 21 and (gm.GA, gm.GG) == (slice(15, 18), slice(18, 21))
    assert np.allclose(np.diag(gm.P)[gm.GG], sigma**2)
    white = ErrorStateEKF(noise, np.full(15, 1e-12), None, None, 0.0, replace(es, bias_states=False))
    assert white.n == 15
    f, w = np.array([0.0, 0.0, 9.8]), np.zeros(3)
    gm.predict(_nav(), f, 1.0, w)
    assert np.allclose(np.diag(gm.Phi_since)[gm.GG], math.exp(-1.0 / T))
    # The gyro part couples into psi as the bias does: psi_dot = -C db_g (C = I here).
    assert np.allclose(gm.Phi_since[PSI, gm.GG], gm.Phi_since[PSI, 12:15], rtol=0.01)
    for _ in range(999):
        gm.predict(_nav(), f, 1.0, w)
        white.predict(_nav(), f, 1.0, w)
    # After 10 correlation times the instability's variance is still sigma^2 (it saturates) ...
    assert np.allclose(np.diag(gm.P)[gm.GG], sigma**2, rtol=0.01)
    # ... whereas as driving noise of the bias it has grown to 2 sigma^2 t / T = 20 sigma^2.
    total_gm = gm.P[12, 12] + gm.P[18, 18] + 2 * gm.P[12, 18]
    assert white.P[12, 12] > 15.0 * sigma**2 > 3.0 * total_gm
    # Feedback: the bias error is x[BA] + x[GA]; both reset.
    gm.x[9] = 1e-4
    gm.x[gm.GA] = [2e-4, 0.0, 0.0]
    _, b_a, _ = gm.correct(_nav(), np.zeros(3), np.zeros(3))
    assert b_a[0] == pytest.approx(-3e-4) and not gm.x.any()


def test_parameters_choose_the_bias_states_per_preset():
    assert imu_error_states(parse({"imu.grade": "consumer"})).n_bias_states == 6
    assert imu_error_states(parse({"imu.grade": "industrial"})).n_bias_states == 0
    off = parse({"imu.grade": "consumer", "filter.bias_states": False})
    assert imu_error_states(off).n_bias_states == 0
    # a datasheet's instability given for a preset that does not carry the states switches them on
    given = {"imu.grade": "industrial", "imu.gyroscope_bias_instability": 5e-6}
    on = imu_error_states(parse(given))
    assert on.n_bias_states == 6 and on.gyroscope_bias_instability == 5e-6
    assert imu_error_states(parse({**given, "filter.bias_states": False})).n_bias_states == 0


def test_multipath_jump_offsets_the_fixes_inside_its_interval_only():
    from insgps_ros.sim.gnss import GnssErrorModel, simulate_gnss

    t = np.arange(0.0, 20.0)
    r = np.tile([6378137.0, 0.0, 0.0], (len(t), 1))
    plain = GnssErrorModel(sigma_h=1.0, sigma_v=2.0)
    jumped = replace(plain, jumps=((5.0, 8.0, 20.0, 15.0, 0.0),))
    a = simulate_gnss(t, r, plain, np.random.default_rng(3))
    b = simulate_gnss(t, r, jumped, np.random.default_rng(3))
    d = b.error_enu - a.error_enu
    inside = (t >= 5.0) & (t < 8.0)
    assert np.allclose(d[inside], [20.0, 15.0, 0.0]) and np.allclose(d[~inside], 0.0)
    assert np.array_equal(a.cov_enu, b.cov_enu)  # the receiver does not know
    with pytest.raises(ValueError, match="jumps"):
        replace(plain, jumps=((5.0, 1.0, 0.0, 0.0, 0.0),)).validate()


def test_eval_ablation_takes_error_sources_out_of_the_simulation_only(monkeypatch):
    """bench/eval.py --sim-without: the named sensor terms zeroed in the simulated IMU (the filter's
    priors kept), the instabilities out of both, the white GNSS error scaled."""
    sys.path.insert(0, str(BENCH))
    import eval as ev

    from insgps_ros.nav import imu_model

    monkeypatch.setattr(imu_model, "_ERROR_STATES", dict(imu_model._ERROR_STATES))
    monkeypatch.setattr(ev, "WITHOUT", ())
    monkeypatch.setattr(ev, "GNSS_WHITE_SCALE", 1.0)
    full = ev.sensor_model("consumer", ablated=True)
    sigma_h = ev.scenario("consumer").gnss.sigma_h
    suffix = ev.ablate(("gyro_misalignment", "accel_misalignment", "gyro_instability"), 0.5)
    assert suffix == " -gyro_misalignment -accel_misalignment -gyro_instability gnss x0.5"
    sim = ev.sensor_model("consumer", ablated=True)
    assert sim.gyroscope_misalignment_sigma == 0.0 and full.gyroscope_misalignment_sigma > 0.0
    assert sim.accelerometer_misalignment_sigma == sim.accelerometer_cross_axis_sigma == 0.0
    assert sim.gyroscope_g_sensitivity_sigma == full.gyroscope_g_sensitivity_sigma > 0.0
    assert ev.sensor_model("consumer") == full  # the filter's priors are of the real sensor
    es = ImuErrorStates.preset("consumer")
    assert es.gyroscope_bias_instability == 0.0 and es.accelerometer_bias_instability > 0.0
    assert ev.scenario("consumer").gnss.sigma_h == pytest.approx(0.5 * sigma_h)
    with pytest.raises(ValueError, match="unknown"):
        ev.ablate(("heading",))


def test_gnss_draw_chi2_normalises_the_mean_error_around_the_outage():
    """bench/eval.py: the mean error of the fixes either side of the outage over its model variance."""
    from types import SimpleNamespace

    sys.path.insert(0, str(BENCH))
    import eval as ev

    t = np.arange(0.0, 200.0, 1.0)
    err = np.zeros((len(t), 3))
    model = SimpleNamespace(sigma_h=4.0, correlated_sigma_h=1.0, correlation_time=60.0)
    gnss = SimpleNamespace(t=t, valid=np.ones(len(t), bool), error_enu=err)
    run = SimpleNamespace(gnss=gnss, scenario=SimpleNamespace(gnss=model))
    assert ev.gnss_draw_chi2(run, 100.0, 140.0, window=20.0) == 0.0
    sel = ((t >= 80) & (t < 100)) | ((t > 140) & (t <= 160))
    n = int(sel.sum())
    ts = t[sel]
    var = 16.0 / n + np.exp(-np.abs(ts[:, None] - ts[None]) / 60.0).mean()
    err[sel, 0] = 2.0 * math.sqrt(var)  # 2 sigma east inside the windows; outside ignored
    err[~sel, 1] = 100.0
    assert ev.gnss_draw_chi2(run, 100.0, 140.0, window=20.0) == pytest.approx(4.0)
    gnss.valid[sel] = False
    assert math.isnan(ev.gnss_draw_chi2(run, 100.0, 140.0, window=20.0))
