"""Simulated GNSS Doppler velocity (``gnss.velocity_sigma``): receiver model, scenario, bag, evaluation."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from insgps_ros.graph.gps_sim import GpsSimComponent
from insgps_ros.nav.earth import C_e_n, ecef_to_geodetic, geodetic_to_ecef
from insgps_ros.sim.gnss import GnssErrorModel, fix_times, simulate_gnss
from insgps_ros.sim.scenario import GNSS_VELOCITY_TOPIC, load_scenario, matching_parameters, simulate

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _short(duration: float = 120.0, **gnss):
    sc = load_scenario("harbour_patrol")
    sc = replace(sc, profile=replace(sc.profile, duration=duration))
    return replace(sc, gnss=replace(sc.gnss, **gnss))


def test_velocity_noise_statistics_outages_and_positions_unchanged():
    n, sigma = 20000, 0.1
    t = fix_times(0.0, n - 1.0, 1.0)
    lat, lon = np.radians(59.9), np.radians(10.7)
    r = np.tile(geodetic_to_ecef(lat, lon, 0.0), (n, 1))
    v_enu = np.array([3.0, -2.0, 0.5])
    v_e = np.tile(C_e_n(lat, lon).T @ v_enu, (n, 1))
    model = GnssErrorModel(outages=((100.0, 200.0),), no_fix_probability=0.05, velocity_sigma=sigma)
    rng_v = np.random.default_rng(7)
    fixes = simulate_gnss(t, r, model, np.random.default_rng(1), v_ant_e=v_e, rng_velocity=rng_v)
    ok = fixes.valid
    err = fixes.v_enu[ok] - v_enu
    np.testing.assert_allclose(err, fixes.v_error_enu[ok], atol=1e-9)
    m = ok.sum()
    assert np.all(np.abs(err.mean(axis=0)) < 4.0 * sigma / np.sqrt(m))
    np.testing.assert_allclose(err.std(axis=0), sigma, rtol=4.0 / np.sqrt(2 * m))
    np.testing.assert_allclose(fixes.v_cov_enu[0], sigma**2 * np.eye(3))
    # None inside the outage nor on NO_FIX epochs.
    assert np.all(np.isnan(fixes.v_enu[~ok])) and not ok[(t > 100.0) & (t < 200.0)].any()
    # The positions are those of the same seed without velocities.
    plain = simulate_gnss(t, r, replace(model, velocity_sigma=0.0), np.random.default_rng(1))
    assert plain.v_enu is None and plain.v_cov_enu is None
    np.testing.assert_array_equal(plain.error_enu, fixes.error_enu)
    np.testing.assert_array_equal(plain.valid, fixes.valid)
    with pytest.raises(ValueError, match="velocity_sigma"):
        replace(model, velocity_sigma=-0.1).validate()
    with pytest.raises(ValueError, match="v_ant_e"):
        simulate_gnss(t, r, model, np.random.default_rng(1))


def test_scenario_velocity_is_the_antenna_velocity_and_leaves_the_rest_unchanged():
    sc = _short(velocity_sigma=0.1, outages=((40.0, 50.0),))
    run = simulate(sc, 3)
    ref = simulate(replace(sc, gnss=replace(sc.gnss, velocity_sigma=0.0)), 3)
    # Every other draw of the seed is the same.
    np.testing.assert_array_equal(run.imu.f_ib_b, ref.imu.f_ib_b)
    np.testing.assert_array_equal(run.gnss.error_enu, ref.gnss.error_enu)
    np.testing.assert_array_equal(run.initial.r_e, ref.initial.r_e)
    assert ref.gnss.v_enu is None
    # The true antenna velocity (Groves eq. 14.105) equals the central difference of the
    # true antenna positions (IMU position plus the rotated lever arm).
    tr, rate = run.truth, sc.profile.rate
    k = np.round(run.gnss.t * rate).astype(int)[1:-1]
    lever = np.asarray(sc.lever_arm_b)

    def r_ant(j):
        return tr.r_e[j] + tr.C_b_e[j] @ lever

    fd = (r_ant(k + 1) - r_ant(k - 1)) * rate / 2.0
    np.testing.assert_allclose(run.v_ant_e[1:-1], fd, atol=1e-4)
    assert np.max(np.linalg.norm(run.v_ant_e - tr.v_e[np.round(run.gnss.t * rate).astype(int)], axis=1)) > 0.1
    # Measured minus the truth's antenna velocity (ENU at the antenna) is the noise.
    g = run.gnss
    lat, lon, _ = ecef_to_geodetic(run.r_ant_e)
    v_true = np.einsum("nij,nj->ni", C_e_n(lat, lon), run.v_ant_e)
    e = (g.v_enu - v_true)[g.valid]
    assert np.all(np.abs(e.mean(axis=0)) < 4.0 * 0.1 / np.sqrt(len(e)))
    assert np.all(np.abs(e.std(axis=0) / 0.1 - 1.0) < 0.25)
    inside = (g.t > 40.0) & (g.t < 50.0)
    assert inside.sum() == 9 and np.all(np.isnan(g.v_enu[inside]))
    # Released once per valid epoch, none inside the outage.
    gps = GpsSimComponent(run)
    assert gps.has_velocity and not GpsSimComponent(ref).has_velocity
    vels = gps.velocities_until(1e9)
    assert len(vels) == int(g.valid.sum()) and not any(40.0 < v.t < 50.0 for v in vels)
    assert GpsSimComponent(ref).velocities_until(1e9) == []
    # The parameters point the fusion at the topic only when there are velocities.
    p = matching_parameters(run)
    assert p["gnss_velocity_topic"] == GNSS_VELOCITY_TOPIC and p["gnss.velocity_sigma"] == 0.1
    assert "gnss_velocity_topic" not in matching_parameters(ref)


def test_scenario_yaml_takes_velocity_sigma(tmp_path):
    path = tmp_path / "vel.yaml"
    path.write_text("base: harbour_patrol\ngnss: {velocity_sigma: 0.2}\n")
    assert load_scenario(path).gnss.velocity_sigma == 0.2
    assert load_scenario("harbour_patrol").gnss.velocity_sigma == 0.0


def test_simulated_bag_carries_the_velocities_and_replay_fuses_them(tmp_path):
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.msgs import velocity_from_msg
    from insgps_ros.graph.params import load_params
    from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag

    path = tmp_path / "vel.yaml"
    path.write_text(
        "base: harbour_patrol\nduration: 60.0\ngnss: {velocity_sigma: 0.1, outages: [[40, 50]]}\n"
    )
    bag = simulate_bag(path, tmp_path / "bag", seed=2)
    params = bag / SIM_PARAMS_FILE
    assert load_params(params)["gnss_velocity_topic"] == GNSS_VELOCITY_TOPIC
    run = simulate(load_scenario(path), 2)
    with BagReader(bag) as r:
        assert r.message_count(GNSS_VELOCITY_TOPIC) == int(run.gnss.valid.sum())
        msgs = [velocity_from_msg(m) for _, _, m in r.messages([GNSS_VELOCITY_TOPIC])]
    ok = np.flatnonzero(run.gnss.valid)
    np.testing.assert_allclose([m.t for m in msgs], run.gnss.t[ok])
    np.testing.assert_allclose([m.v_enu for m in msgs], run.gnss.v_enu[ok])
    np.testing.assert_allclose(msgs[0].cov_enu, 0.01 * np.eye(3))
    summary = replay_bag(bag, tmp_path / "out", params=params)
    assert summary.fixes_fused > 0 and not summary.warnings


def test_eval_gnss_velocity_sigma_sets_the_scenario(monkeypatch):
    sys.path.insert(0, str(BENCH))
    import eval as ev

    monkeypatch.setattr(ev, "WITHOUT", ())
    monkeypatch.setattr(ev, "GNSS_WHITE_SCALE", 1.0)
    monkeypatch.setattr(ev, "GNSS_VELOCITY_SIGMA", 0.0)
    assert ev.scenario("consumer").gnss.velocity_sigma == 0.0
    assert ev.ablate((), 1.0, 0.1) == " vel 0.1 m/s"
    assert ev.scenario("consumer").gnss.velocity_sigma == 0.1
