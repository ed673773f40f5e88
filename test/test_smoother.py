"""Forward-backward smoother for recorded bags (issue 6): formulation, storage, replay, report."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from insgps_ros.bag import BagReader, BagWriter
from insgps_ros.cli import main
from insgps_ros.graph.msgs import fix_from_msg, odom_from_msg
from insgps_ros.graph.outputs import EpochRecord
from insgps_ros.nav.strapdown import NavState
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag
from insgps_ros.report import smoothing_comparison, solutions_from_bag
from insgps_ros.report.consistency import nees_stats
from insgps_ros.smoother import EpochStore, bytes_per_epoch, bytes_per_hour, rts_backward
from insgps_ros.smoother import store as epoch_store
from insgps_ros.smoother.layout import Tri

AFTER = 30.0  # convergence of the forward filter, s (as the report)
#: Horizontal NEES band for one short run. Its time average is a noisy statistic (the errors are
#: correlated over tens of seconds: a few independent samples per run); the acceptance band
#: [1, 3] is for the 20 min harbour_patrol (test_harbour_patrol_full_acceptance).
SHORT_RUN_NEES = (0.5, 4.0)

STRAIGHT = """\
# A straight run at constant heading, correlated GNSS errors, a 30 s outage.
name: straight_run
duration: 120.0
imu_rate: 100.0
start: {lat: 59.43, lon: 10.47, alt: 0.0, heading: 30.0, speed: 0.0}
pulses:
  - {start: 5.0, end: 20.0, surge_accel: 0.3}
waves: []
lever_arm: [0.0, 0.0, 1.5]
imu: {grade: industrial}
gnss:
  rate_hz: 1.0
  sigma_h: 3.0
  sigma_v: 5.0
  correlated_sigma_h: 0.5
  correlated_sigma_v: 1.0
  correlation_time: 60.0
  outages: [[60.0, 90.0]]
initial_error: {position: 3.0, velocity: 0.05, heading: 0.5, levelling_time: 1.0}
"""


# ------------------------------------------------------------------------------------------------
# The formulation, on a linear system
# ------------------------------------------------------------------------------------------------
def _linear_problem(rng: np.random.Generator, N: int):
    """A linear closed-loop error-state filter with 15 fed-back states and 3 kept ones, and the truth."""
    n, na = 18, 15
    P0 = np.diag(rng.uniform(0.5, 2.0, n))
    Phis, Qs = [], []
    for _ in range(N):
        Pa = np.eye(na) + 0.1 * rng.standard_normal((na, na))
        Phi = np.zeros((n, n))
        Phi[:na, :na] = Pa
        Phi[na:, na:] = 0.9 * np.eye(3)
        G = 0.2 * rng.standard_normal((n, n))
        Phis.append(Phi)
        Qs.append(G @ G.T + 1e-3 * np.eye(n))
    Ha = np.zeros((3, na))
    Ha[:, :3] = np.eye(3)
    Ha[:, 6:9] = 0.3 * rng.standard_normal((3, 3))  # a lever-arm-like attitude term
    R = np.diag([0.4, 0.5, 0.6])
    return n, na, P0, Phis, Qs, Ha, R


def _kf_rts(x0, P0, Phis, Qs, Hs, R, zs):
    """Textbook KF + RTS on a state (reference)."""
    xf, Pf, xp, Pp = [x0], [P0], [x0], [P0]
    for Phi, Q, H, z in zip(Phis, Qs, Hs, zs, strict=True):
        x, P = Phi @ xf[-1], Phi @ Pf[-1] @ Phi.T + Q
        xp.append(x)
        Pp.append(P)
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        xf.append(x + K @ (z - H @ x))
        Pf.append((np.eye(len(x)) - K @ H) @ P)
    xs, Ps = [xf[-1]], [Pf[-1]]
    for k in range(len(Phis) - 1, -1, -1):
        C = Pf[k] @ Phis[k].T @ np.linalg.inv(Pp[k + 1])
        xs.insert(0, xf[k] + C @ (xs[0] - xp[k + 1]))
        Ps.insert(0, Pf[k] + C @ (Ps[0] - Pp[k + 1]) @ C.T)
    return np.array(xs), np.array(Ps)


def _nav0() -> NavState:
    return NavState(0.0, np.zeros(3), np.zeros(3), np.eye(3))


def test_backward_pass_equals_the_total_state_rts_smoother_for_a_linear_system(tmp_path):
    """With feedback and reset at every epoch, the smoothed total state is the textbook RTS one."""
    rng = np.random.default_rng(1)
    N = 40
    n, na, P0, Phis, Qs, Ha, R = _linear_problem(rng, N)
    # Truth X = [X_a, X_b]; the nominal carries X_a, the error state is xi = [nominal - X_a, X_b].
    X = rng.multivariate_normal(np.zeros(n), P0)
    nominal = np.zeros(na)  # the prior mean of X_a
    x_t, P = np.zeros(n), P0.copy()
    H = np.hstack([Ha, -np.eye(3)])  # z = Ha nominal - y = Ha (nominal - X_a) - X_b - v
    S = np.diag([-1.0] * na + [1.0] * 3)  # xi = S X + [nominal, 0]: Cov(xi) = S Cov(X) S
    records, nominals, ys = [], [], []
    with EpochStore(tmp_path, max_in_memory=7) as store:
        store(EpochRecord(0.0, _nav0(), np.zeros(3), np.zeros(3), x_t, P, x_t, P, np.eye(n)))
        nominals.append(nominal.copy())
        for k in range(N):
            Phi, Q = Phis[k], Qs[k]
            X = Phi @ X + rng.multivariate_normal(np.zeros(n), Q)
            y = Ha @ X[:na] + X[na:] + rng.multivariate_normal(np.zeros(3), R)
            ys.append(y)
            nominal = Phi[:na, :na] @ nominal
            x_m, P_m = Phi @ x_t, Phi @ P @ Phi.T + S @ Q @ S  # xi_a = nominal - X_a: noise -w_a
            z = Ha @ nominal - y
            K = P_m @ H.T @ np.linalg.inv(H @ P_m @ H.T + R)
            x_p = x_m + K @ (z - H @ x_m)
            IKH = np.eye(n) - K @ H
            P = IKH @ P_m @ IKH.T + K @ R @ K.T
            store(EpochRecord(k + 1.0, _nav0(), np.zeros(3), np.zeros(3), x_m, P_m, x_p, P, Phi))
            nominal = nominal - x_p[:na]  # feedback
            nominals.append(nominal.copy())
            x_t = x_p.copy()
            x_t[:na] = 0.0  # reset
        assert store.spilled
        records.append(store.records())
        sm = rts_backward(records[0], store.allocate_smoothed())
        s = np.array(sm["s"])
        tri = Tri(n)
        P_s = np.array([tri.unpack(p) for p in sm["P"]])
    total = np.hstack([np.array(nominals) - s[:, :na], s[:, na:]])
    x0 = np.zeros(n)
    ref_x, ref_P = _kf_rts(x0, P0, Phis, Qs, [np.hstack([Ha, np.eye(3)])] * N, R, ys)
    np.testing.assert_allclose(total, ref_x, atol=1e-9, rtol=1e-7)
    np.testing.assert_allclose(P_s, S @ ref_P @ S, atol=1e-9, rtol=1e-7)
    # Smoothing never loses information; the last epoch is the filter's.
    assert np.all(np.linalg.eigvalsh(np.array([tri.unpack(r["P_plus"]) for r in records[0]]) - P_s) > -1e-9)
    np.testing.assert_allclose(P_s[-1], P)


def test_an_update_the_filter_did_not_record_splits_the_smoothing():
    """E.g. a fused GNSS velocity without an epoch record: the chain breaks there, nothing is wrong."""
    rng = np.random.default_rng(3)
    N = 12
    n, na, P0, Phis, Qs, Ha, R = _linear_problem(rng, N)
    H = np.hstack([Ha, -np.eye(3)])
    x_t, P = np.zeros(n), P0.copy()
    store = EpochStore()
    store(EpochRecord(0.0, _nav0(), np.zeros(3), np.zeros(3), x_t, P, x_t, P, np.eye(n)))
    for k in range(N):
        Phi = Phis[k]
        x_m, P_m = Phi @ x_t, Phi @ P @ Phi.T + Qs[k]
        if k == 6:  # an update and reset nobody recorded: the next record starts from it (Phi = I)
            K = P_m @ H.T @ np.linalg.inv(H @ P_m @ H.T + R)
            P_m = (np.eye(n) - K @ H) @ P_m
            x_m, Phi = np.zeros(n), np.eye(n)
        K = P_m @ H.T @ np.linalg.inv(H @ P_m @ H.T + R)
        x_p = x_m + K @ rng.standard_normal(3)
        P = (np.eye(n) - K @ H) @ P_m
        store(EpochRecord(k + 1.0, _nav0(), np.zeros(3), np.zeros(3), x_m, P_m, x_p, P, Phi))
        x_t = x_p.copy()
        x_t[:na] = 0.0
    sm = rts_backward(store.records())
    assert list(np.flatnonzero(~sm["linked"])) == [6, N]


def test_a_new_segment_is_smoothed_on_its_own():
    rng = np.random.default_rng(2)
    n = 15
    key = [0]
    store = EpochStore(segment=lambda: key[0])
    for k in range(6):
        A = rng.standard_normal((n, n))
        P = A @ A.T + np.eye(n)
        x = rng.standard_normal(n)
        key[0] = 0 if k < 3 else 1
        store(EpochRecord(float(k), _nav0(), np.zeros(3), np.zeros(3), x, P + np.eye(n), x, P, np.eye(n)))
    rec = store.records()
    assert list(rec["segment"]) == [0, 0, 0, 1, 1, 1]
    sm = rts_backward(rec)
    assert not sm["linked"][2] and not sm["linked"][5]
    assert np.all(sm["d_next"][[2, 5]] == 0.0)  # each segment ends on its filtered epoch
    np.testing.assert_array_equal(sm["P"][2], rec["P_plus"][2])


def test_storage_is_compact_and_spills_to_disk(tmp_path):
    assert bytes_per_epoch(18) == 5800 + 1665
    assert bytes_per_hour(1.0, 18) == pytest.approx(26.9e6, rel=0.01)
    with EpochStore(tmp_path, max_in_memory=3) as store:
        for k in range(8):
            x, eye = np.full(18, float(k)), np.eye(18)
            store(EpochRecord(float(k), _nav0(), np.zeros(3), np.zeros(3), x, eye, x, eye, eye))
        assert store.spilled and len(list(tmp_path.iterdir())) == 1
        rec = store.records()
        assert isinstance(rec, np.memmap) and len(rec) == 8
        np.testing.assert_array_equal(rec["x_plus"][:, 0], np.arange(8.0))
    assert list(tmp_path.iterdir()) == []  # removed on close


# ------------------------------------------------------------------------------------------------
# Replays
# ------------------------------------------------------------------------------------------------
def _read(bag: Path, topic: str) -> list:
    conv = fix_from_msg if topic.startswith("/gps") else odom_from_msg
    with BagReader(bag) as r:
        return [conv(m) for _, _, m in r.messages([topic])]


def _replay(bag: Path, out: Path, **kw):
    return replay_bag(bag, out, bag / SIM_PARAMS_FILE if (bag / SIM_PARAMS_FILE).exists() else None, **kw)


def _check_outputs(out: Path) -> None:
    """Same stamps, frames and message types as the filtered topics; continuous at IMU rate."""
    fo, so = _read(out, "/odometry/filtered"), _read(out, "/odometry/smoothed")
    ff, sf = _read(out, "/gps/filtered"), _read(out, "/gps/smoothed")
    assert len(so) == len(fo) == len(sf) == len(ff) > 0
    assert [o.t for o in so] == [o.t for o in fo]
    assert {(o.frame_id, o.child_frame_id) for o in so} == {(o.frame_id, o.child_frame_id) for o in fo}
    assert {f.frame_id for f in sf} == {f.frame_id for f in ff} and {f.cov_type for f in sf} == {3}
    t = np.array([o.t for o in so])
    p = np.array([o.position for o in so])
    v = np.array([o.orientation_xyzw for o in so])
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(v))
    # No jump at the epochs: position steps follow the speed (trapezoid), to a centimetre.
    speed = np.linalg.norm([o.linear for o in so], axis=1)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert np.max(np.abs(step - 0.5 * (speed[1:] + speed[:-1]) * np.diff(t))) < 0.01
    cov = np.array([o.pose_cov for o in so])
    assert np.all(np.linalg.eigvalsh(cov[:, :3, :3]) > 0.0)


def _stats(out: Path, lever) -> tuple[dict, dict]:
    b = solutions_from_bag(out, lever)
    t0 = float(b.truth_t[0])
    for s in b.solutions.values():
        s.t = s.t - t0
    outages = tuple((a - t0, c - t0) for a, c in b.outages)
    cmp = smoothing_comparison(b.solutions["fused"], b.solutions["smoothed"], outages, AFTER)
    return cmp, nees_stats(b.solutions["smoothed"], AFTER)


def test_straight_run_spilled_to_disk(tmp_path, monkeypatch):
    scenario = tmp_path / "straight_run.yaml"
    scenario.write_text(STRAIGHT)
    bag = simulate_bag(scenario, tmp_path / "bag", seed=4)
    monkeypatch.setattr(epoch_store, "MAX_IN_MEMORY", 25)  # 90 epochs: three spills (EpochStore reads it)
    summary = _replay(bag, tmp_path / "out", smooth=True)
    assert summary.written["/odometry/smoothed"] == summary.written["/odometry/filtered"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".insgps_smooth_")]
    _check_outputs(tmp_path / "out")
    cmp, cons = _stats(tmp_path / "out", [0.0, 0.0, 1.5])
    (outage,) = cmp["outages"]
    assert outage["max_h"][1] < 0.5 * outage["max_h"][0], cmp
    assert cmp["rms_h"][1] < cmp["rms_h"][0]
    lo, hi = SHORT_RUN_NEES
    assert lo <= cons["nees_h_mean"] <= hi, cons
    # The smoothed covariance is never above the filter's; at the end both are the same.
    fo, so = _read(tmp_path / "out", "/odometry/filtered"), _read(tmp_path / "out", "/odometry/smoothed")
    pf = np.array([np.trace(o.pose_cov[:2, :2]) for o in fo])
    ps = np.array([np.trace(o.pose_cov[:2, :2]) for o in so])
    assert np.all(ps <= pf * (1 + 1e-6) + 1e-9)
    # Official MCAP reader: the smoothed topics (written after the forward ones) come in log-time order.
    from mcap.reader import make_reader

    with next((tmp_path / "out").glob("*.mcap")).open("rb") as f:
        times = [m.log_time for _, ch, m in make_reader(f).iter_messages(log_time_order=True)]
    assert times == sorted(times)


def test_turn_inside_an_outage_and_the_cli(tmp_path, capsys):
    """paper_square_outage: the 15 s outage spans the second turn (110-120 s)."""
    bag = simulate_bag("paper_square_outage", tmp_path / "bag", seed=0, duration=135.0)
    out = tmp_path / "out"
    params = bag / SIM_PARAMS_FILE
    argv = ["replay", str(bag), "--out", str(out), "--params", str(params), "--smooth", "--no-progress"]
    assert main(argv) == 0
    assert "/odometry/smoothed" in capsys.readouterr().out
    _check_outputs(out)
    assert main(["report", str(out), "--params", str(params)]) == 0
    printed = capsys.readouterr().out
    assert '"smoothed"' in printed
    report_dir = tmp_path / "out_report"
    assert (report_dir / "out_smoothing.png").stat().st_size > 10_000
    stats = json.loads((report_dir / "out_report.json").read_text())
    cmp = stats["smoothing"]
    (outage,) = cmp["outages"]
    assert outage["start"] < 110.0 and outage["end"] > 119.0
    assert outage["max_ratio"] < 0.5, cmp
    assert cmp["rms_h"][1] < cmp["rms_h"][0]
    lo, hi = SHORT_RUN_NEES
    assert lo <= stats["smoothed"]["nees_h_mean"] <= hi, stats["smoothed"]


def _copy(src: Path, dst: Path, keep) -> Path:
    with BagReader(src) as r, BagWriter(dst) as w:
        topics = r.topics()
        names = [t for t in topics if keep(t, None)]
        for name in names:
            w.add_topic(name, topics[name], "sensor")
        for topic, ns, msg in r.messages(names):
            if keep(topic, ns):
                w.write(topic, msg, ns)
    (dst / SIM_PARAMS_FILE).write_text((src / SIM_PARAMS_FILE).read_text())
    return dst


@pytest.fixture(scope="module")
def planar(tmp_path_factory) -> Path:
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("planar") / "bag", seed=2, duration=45.0)


def test_no_gnss_at_all_gives_no_output_and_no_error(planar, tmp_path):
    bag = _copy(planar, tmp_path / "imu_only", lambda t, ns: t != "/gps/fix")
    summary = _replay(bag, tmp_path / "out", smooth=True)
    assert summary.warnings and summary.written["/odometry/filtered"] == 0
    assert summary.written["/odometry/smoothed"] == summary.written["/gps/smoothed"] == 0
    with BagReader(tmp_path / "out") as r:
        assert "/odometry/smoothed" in r.topics()


def test_after_the_last_fix_the_smoother_reproduces_the_filter(planar, tmp_path):
    """GNSS for the first 20 s only: from the last update on, smoothed = filtered."""
    cut = 20.0
    t_start = None

    def keep(topic, ns):
        nonlocal t_start
        if ns is None or topic != "/gps/fix":
            return True
        t_start = ns if t_start is None else t_start
        return ns - t_start < cut * 1e9

    bag = _copy(planar, tmp_path / "short_gnss", keep)
    records: list[EpochRecord] = []
    _replay(bag, tmp_path / "out", smooth=True, recorder=records.append)
    assert len(records) > 5
    fo, so = _read(tmp_path / "out", "/odometry/filtered"), _read(tmp_path / "out", "/odometry/smoothed")
    assert [o.t for o in so] == [o.t for o in fo]
    t = np.array([o.t for o in fo])
    tail = t > records[-1].t + 1e-6  # at the epoch itself the filter published its prediction
    assert tail.sum() > 2000
    pf, ps = np.array([o.position for o in fo]), np.array([o.position for o in so])
    np.testing.assert_allclose(ps[tail], pf[tail], atol=1e-6)
    cf, cs = np.array([o.pose_cov for o in fo]), np.array([o.pose_cov for o in so])
    np.testing.assert_allclose(cs[tail], cf[tail], rtol=1e-6, atol=1e-12)
    qf, qs = np.array([o.orientation_xyzw for o in fo]), np.array([o.orientation_xyzw for o in so])
    np.testing.assert_allclose(np.abs(np.sum(qf[tail] * qs[tail], axis=1)), 1.0, atol=1e-12)
    # Before it, the smoother changed the solution.
    assert np.max(np.linalg.norm(ps[~tail] - pf[~tail], axis=1)) > 0.1


def _acceptance(tmp_path: Path, duration: float | None, nees: tuple[float, float]) -> dict:
    bag = simulate_bag("harbour_patrol", tmp_path / "bag", seed=0, duration=duration)
    summary = _replay(bag, tmp_path / "out", smooth=True)
    forward_time = summary.wall_time - summary.smoothing_time
    cmp, cons = _stats(tmp_path / "out", [-1.0, 0.0, 2.5])
    print(
        f"\nharbour_patrol ({duration or 1200:g} s): forward {forward_time:.1f} s, smoother "
        f"{summary.smoothing_time:.1f} s; {json.dumps(cmp)}; smoothed {json.dumps(cons)}"
    )
    # No timing assertion (numbers come from make bench): the forward pass got 1.5x faster in
    # issue 12 and the smoother now takes about 2x its time.
    assert cmp["outages"], "no outage"
    for outage in cmp["outages"]:
        assert outage["max_h"][1] <= 0.3 * outage["max_h"][0], outage
    assert cmp["rms_h"][1] < cmp["rms_h"][0]
    assert nees[0] <= cons["nees_h_mean"] <= nees[1], cons
    return cmp


def test_harbour_patrol_acceptance(tmp_path):
    """The first outage of harbour_patrol (300-315 s); the full run: the test below."""
    _acceptance(tmp_path, 340.0, SHORT_RUN_NEES)


@pytest.mark.skipif(
    not os.environ.get("INSGPS_FULL_ACCEPTANCE"), reason="3 min: set INSGPS_FULL_ACCEPTANCE=1"
)
def test_harbour_patrol_full_acceptance(tmp_path):
    """The issue's acceptance on the 20 min run: both outages (the second during a turn)."""
    cmp = _acceptance(tmp_path, None, (1.0, 3.0))
    assert len(cmp["outages"]) == 2
