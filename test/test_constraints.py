"""Motion constraints (issue 23): the measurement models against the nonlinear INS, the rest detector,
and the fusion with them: same outputs on the block and per-sample paths, and an outage bridged better."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from insgps_ros.bag import BagReader
from insgps_ros.graph.fusion import FusionComponent
from insgps_ros.graph.gps_sim import GpsSimComponent
from insgps_ros.graph.imu_sim import ImuSimComponent
from insgps_ros.graph.params import parse
from insgps_ros.graph.types import sample_arrays
from insgps_ros.nav.constraints import (
    StationaryDetector,
    nonholonomic_measurement,
    zero_rate_measurement,
    zero_velocity_measurement,
)
from insgps_ros.nav.earth import OMEGA_IE_E, C_e_n, ecef_to_enu, geodetic_to_ecef
from insgps_ros.nav.error_model import BG, DV, PSI
from insgps_ros.nav.imu_model import ImuErrorModel
from insgps_ros.nav.rotation import euler_to_dcm, rotvec_to_dcm
from insgps_ros.nav.strapdown import NavState
from insgps_ros.sim.scenario import load_scenario, matching_parameters, simulate


def _state() -> NavState:
    lat, lon = math.radians(59.9), math.radians(10.7)
    C_n_e = C_e_n(lat, lon).T
    C_b_e = C_n_e @ euler_to_dcm(math.radians(3.0), math.radians(-2.0), math.radians(40.0))
    v_e = C_n_e @ np.array([3.0, 2.5, 0.2])
    return NavState(0.0, geodetic_to_ecef(lat, lon, 10.0), v_e, C_b_e)


def _body_velocity(nav: NavState, w: np.ndarray, lever: np.ndarray) -> np.ndarray:
    C_e_b = nav.C_b_e.T
    return C_e_b @ nav.v_e + np.cross(w - C_e_b @ OMEGA_IE_E, lever)


def test_nonholonomic_H_is_the_derivative_of_the_body_velocity():
    """z(x_hat) - z(x) = H dx for small errors of velocity, attitude and gyro bias (estimate minus truth)."""
    rng = np.random.default_rng(3)
    true, w_true = _state(), np.array([0.02, -0.01, 0.3])
    lever = np.array([-1.2, 0.4, -0.8])
    z_true, _ = nonholonomic_measurement(true, w_true, lever)
    for _ in range(5):
        dv, psi, dbg = rng.normal(0, 0.01, 3), rng.normal(0, 1e-3, 3), rng.normal(0, 1e-4, 3)
        hat = NavState(0.0, true.r_e, true.v_e + dv, rotvec_to_dcm(psi) @ true.C_b_e)
        z_hat, H = nonholonomic_measurement(hat, w_true - dbg, lever)  # w_hat = w - db_g
        dx = np.zeros(15)
        dx[DV], dx[PSI], dx[BG] = dv, psi, dbg
        assert np.allclose(z_hat - z_true, H @ dx, rtol=0.0, atol=1e-4)  # (second order: ~3e-5)
        assert np.allclose(z_hat, _body_velocity(hat, w_true - dbg, lever)[1:])


def test_zero_updates_measure_the_velocity_and_the_rate_relative_to_the_earth():
    nav = _state()
    z, H = zero_velocity_measurement(nav)
    assert np.allclose(z, nav.v_e) and np.allclose(H[:, DV], np.eye(3)) and np.count_nonzero(H) == 3
    at_rest = nav.C_b_e.T @ OMEGA_IE_E  # a still gyro reads the Earth's rate only
    z, H = zero_rate_measurement(nav, at_rest + np.array([1e-4, 0.0, -2e-4]))
    assert np.allclose(z, [1e-4, 0.0, -2e-4]) and np.allclose(H[:, BG], -np.eye(3))


def test_rest_detector_tells_a_parked_platform_from_one_in_waves():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 3.0, 0.01)
    g = np.array([0.0, 0.0, 9.81])
    still = StationaryDetector(window=1.0, accel_std=0.05, rate=0.02)
    for tk in t:  # a consumer IMU at rest: white noise only
        still.add(tk, g + rng.normal(0, 0.02, 3), rng.normal(0, 2e-3, 3))
    assert still.stationary
    waves = StationaryDetector(window=1.0, accel_std=0.05, rate=0.02)
    for tk in t:  # moored in a light sea: 0.3 m heave at 5 s, 2 deg roll
        heave = 0.3 * (2 * math.pi / 5.0) ** 2 * math.sin(2 * math.pi * tk / 5.0)
        roll_rate = math.radians(2.0) * (2 * math.pi / 5.0) * math.cos(2 * math.pi * tk / 5.0)
        waves.add(tk, g + np.array([0.0, 0.0, heave]), np.array([roll_rate, 0.0, 0.0]))
    assert not waves.stationary
    short = StationaryDetector(window=1.0)
    for tk in t[:50]:  # half a window is no verdict
        short.add(tk, g, np.zeros(3))
    assert not short.stationary


def _values(run, **extra):
    p = matching_parameters(run)
    p.update({"ins.mode": "internal", **extra})
    return parse(p)


def _replay(run, values, block: bool, outage: tuple[float, float] | None = None):
    """FusionComponent over a simulated run; the IMU per sample or in blocks between fixes."""
    fc = FusionComponent(values, share_ins=True)
    imu, gps = ImuSimComponent(run), GpsSimComponent(run)
    out_t, out_r = [], []
    pending = []

    def take(out):
        for f in out.fused:
            out_t.append(f.nav.t)
            out_r.append(f.nav.r_e)

    def flush():
        if pending:
            take(fc.on_imu_block(pending, sample_arrays(pending)))
            pending.clear()

    for k in range(len(run.t_imu)):
        t = float(run.t_imu[k])
        for s, _ in imu.until(t):
            if block:
                pending.append(s)
            else:
                take(fc.on_imu(s))
        fixes = [f for f in gps.until(t) if outage is None or not outage[0] <= f.t < outage[1]]
        if fixes:
            flush()
            for f in fixes:
                take(fc.on_fix(f))
    flush()
    return fc, np.array(out_t), np.array(out_r)


@pytest.fixture(scope="module")
def straight_run():
    """harbour_patrol's first 300 s (a vessel in waves, turns) with a consumer IMU."""
    sc = load_scenario("harbour_patrol")
    sc = replace(sc, profile=replace(sc.profile, duration=300.0), imu=ImuErrorModel.preset("consumer"))
    return simulate(sc, 4)


def test_block_and_per_sample_paths_fuse_the_constraints_alike(straight_run):
    values = _values(straight_run, **{"constraints.nonholonomic": True, "constraints.zero_velocity": True})
    a, t_a, r_a = _replay(straight_run, values, block=False)
    b, t_b, r_b = _replay(straight_run, values, block=True)
    assert a.counters.constraints_accepted.get("nonholonomic", 0) > 100
    assert a.counters.constraints_accepted == b.counters.constraints_accepted
    assert np.array_equal(t_a, t_b)
    assert np.max(np.abs(r_a - r_b)) < 1e-6


def test_the_nonholonomic_constraint_bridges_an_outage(straight_run):
    outage = (230.0, 270.0)
    off = _values(straight_run)
    on = _values(straight_run, **{"constraints.nonholonomic": True, "constraints.lateral_sigma": 0.3,
                                  "constraints.vertical_sigma": 0.6})
    err = {}
    for name, values in (("off", off), ("on", on)):
        _, t, r = _replay(straight_run, values, block=True, outage=outage)
        k = int(np.searchsorted(t, outage[1] - 1e-6))  # the output just before the first fix after it
        truth = straight_run.truth.r_e[round(t[k] * straight_run.scenario.profile.rate)]
        e = ecef_to_enu(np.array([r[k], truth]), straight_run.truth.r_e[0])
        err[name] = math.hypot(*(e[0, :2] - e[1, :2]))
    assert err["on"] < 0.7 * err["off"], err


ROOT = Path(__file__).resolve().parents[1]
HUSKY = ROOT.parent / "shared" / "data" / "husky_gps_imu"
sys.path.insert(0, str(ROOT / "bench"))


@pytest.mark.skipif(not HUSKY.exists(), reason="../shared/data/husky_gps_imu not here")
def test_eval_real_cuts_an_outage_into_the_husky_recording_and_bridges_it(tmp_path):
    """make eval-real's measurement on one cut: the withheld fixes are the reference, the replay with
    config/husky.yaml (non-holonomic constraint) ends the 30 s outage closer than both baselines."""
    from eval_real import cut_bag, evaluate, read_fixes

    fixes, _ = read_fixes(HUSKY, "/fix")
    with BagReader(HUSKY) as r:
        t0 = r.start_ns * 1e-9
    dropped = cut_bag(HUSKY, tmp_path / "cut", "/fix", t0 + 250.0, t0 + 280.0)
    assert dropped == int(((fixes.t >= t0 + 250.0) & (fixes.t < t0 + 280.0)).sum()) > 60
    assert len(read_fixes(tmp_path / "cut", "/fix")[0].t) == len(fixes.t) - dropped
    r = evaluate("husky_gps_imu", str(HUSKY), str(ROOT / "config" / "husky.yaml"), 250.0, 30.0)
    assert r.fixes == dropped
    assert r.end_h < 5.0 and r.end_h < r.cv_end_h and r.end_h < r.hold_end_h, r
    assert r.misleading_s == 0.0 and 0.1 < r.nees_h < 3.0, r
    # The README's eval-real table (bench/eval_real.json, `make eval-real`) is what the code measures.
    stored = next(
        x for x in json.loads((ROOT / "bench" / "eval_real.json").read_text())
        if x["start"] == 250.0 and x["duration"] == 30.0
    )
    assert abs(stored["end_h"] - r.end_h) < 0.05 and abs(stored["max_h"] - r.max_h) < 0.05, (stored, r)


def test_the_readme_eval_real_table_is_bench_eval_real_json():
    from eval_real import OutageResult, table

    text = (ROOT / "README.md").read_text()
    rows = text.split("<!-- eval-real table -->\n", 1)[1].split("<!-- end of the eval-real table -->", 1)[0]
    results = [OutageResult(**x) for x in json.loads((ROOT / "bench" / "eval_real.json").read_text())]
    assert rows.strip() == table(results).strip(), "README: paste the table make eval-real prints"


def test_a_vessel_in_a_current_estimates_the_current_from_the_turns_and_holds_it():
    """Over ground = speed along the keel + an earth-fixed current: across the keel, while GNSS is fused,
    the current comes out of a turn in both components; in an outage it is what the constraint removes."""
    from insgps_ros.graph.constraints import MotionConstraints

    mc = MotionConstraints(
        parse({"constraints.nonholonomic": True, "constraints.current_time": 120.0, "constraints.rate": 1.0})
    )
    lat, lon = math.radians(43.3), math.radians(5.35)
    C_n_e = C_e_n(lat, lon).T
    r_e = geodetic_to_ecef(lat, lon, 0.0)
    current = np.array([0.3, -0.27, 0.0])
    for k in range(240):  # 4 minutes at 1 Hz, a 180 deg turn in the middle
        yaw = math.radians(30.0 + (180.0 if k > 140 else 180.0 * max(0, k - 100) / 40.0))
        C_b_n = euler_to_dcm(0.0, 0.0, yaw)
        v_n = C_b_n @ np.array([6.0, 0.0, 0.0]) + current
        nav = NavState(float(k), r_e, C_n_e @ v_n, C_n_e @ C_b_n)
        assert mc.measurements(nav, np.zeros(3), lambda w: w, gnss_fused=True) == []  # waits for an outage
    assert np.allclose(C_e_n(lat, lon) @ mc.current_e, current, atol=0.02), C_e_n(lat, lon) @ mc.current_e
    (m,) = mc.measurements(nav, np.zeros(3), lambda w: w, gnss_fused=False)  # outage: through the water
    assert m.kind == "nonholonomic" and np.all(np.abs(m.z) < 0.02), m.z
