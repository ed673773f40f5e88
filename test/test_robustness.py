"""Field robustness (issue 4): each case a crafted input that fails without its fix."""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from insgps_ros.analysis import error_stats, filter_config, run_fused
from insgps_ros.bag import BagReader, BagWriter
from insgps_ros.cli import main
from insgps_ros.graph.fusion import FusionComponent
from insgps_ros.graph.msgs import (
    diagnostics_from_msg,
    fix_from_msg,
    fix_to_msg,
    imu_from_msg,
    imu_to_msg,
    odom_from_msg,
)
from insgps_ros.graph.params import load_params, parse
from insgps_ros.graph.types import COVARIANCE_TYPE_UNKNOWN, STATUS_NO_FIX, STATUS_UNKNOWN, GnssFix
from insgps_ros.nav.rotation import dcm_to_euler, quat_to_dcm
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag
from insgps_ros.sim.scenario import load_scenario, simulate

HUSKY = Path(__file__).resolve().parents[2] / "shared" / "data" / "husky_gps_imu"
CONFIG = Path(__file__).resolve().parents[1] / "config"

Message = tuple[str, int, Any]


def rewrite(src: Path, dst: Path, edit: Callable[[Iterator[Message]], Iterator[Message]]) -> Path:
    """Copy a bag through ``edit``, which maps the message stream (topic, log ns, msg) to a new one."""
    with BagReader(src) as r, BagWriter(dst) as w:
        topics = r.topics()
        for name, msgtype in topics.items():
            w.add_topic(name, msgtype, "sensor" if name in ("/imu/data", "/gps/fix") else "reliable")
        for topic, ns, msg in edit(r.messages()):
            w.write(topic, msg, ns)
    return dst


def read(bag: Path, topic: str) -> list:
    with BagReader(bag) as r:
        return [m for _, _, m in r.messages([topic])]


def last_diagnostics(bag: Path) -> dict[str, str]:
    _, statuses = diagnostics_from_msg(read(bag, "/diagnostics")[-1])
    return statuses[0].values


def fused_error(out: Path, after: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """Stamps and horizontal errors of /odometry/filtered against the truth."""
    truth = {round(o.t, 6): o.position for o in map(odom_from_msg, read(out, "/ground_truth/odom"))}
    fused = [odom_from_msg(m) for m in read(out, "/odometry/filtered")]
    t = np.array([o.t for o in fused])
    e = np.array([o.position - truth[round(o.t, 6)] for o in fused])
    assert np.all(np.isfinite(e))
    sel = t >= after
    return t[sel], np.hypot(e[sel, 0], e[sel, 1])


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.fixture(scope="module")
def planar(tmp_path_factory) -> Path:
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("planar") / "sim", seed=5)


@pytest.fixture(scope="module")
def planar_reference(planar, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("planar_ref") / "out"
    replay_bag(planar, out, planar / SIM_PARAMS_FILE)
    return out


def params_without(src: Path, dst: Path, *keys: str, **changes: Any) -> Path:
    doc = yaml.safe_load(src.read_text())
    p = doc["/**"]["ros__parameters"]
    for k in keys:
        p.pop(k)
    p.update({k.replace("__", "."): v for k, v in changes.items()})
    dst.write_text(yaml.safe_dump(doc))
    return dst


# ------------------------------------------------------------------ 1. alignment without truth


def test_alignment_without_heading_on_harbour_patrol(tmp_path):
    """No heading at all: levelling at rest, heading from the GNSS course once under way."""
    bag = simulate_bag("harbour_patrol", tmp_path / "sim", seed=1, duration=250.0)
    known, unknown = tmp_path / "known", tmp_path / "unknown"
    replay_bag(bag, known, bag / SIM_PARAMS_FILE)
    lines: list[str] = []
    no_heading = params_without(bag / SIM_PARAMS_FILE, tmp_path / "p.yaml", "initial_heading")
    replay_bag(bag, unknown, no_heading, log=lambda level, line: lines.append(line))
    assert any("GNSS track" in line for line in lines if line.startswith("aligned"))
    # Nothing fused before alignment; /diagnostics says what it waits for, then that it is aligned.
    diags = [diagnostics_from_msg(m) for m in read(unknown, "/diagnostics")]
    first_fused = odom_from_msg(read(unknown, "/odometry/filtered")[0]).t
    before = [s[0] for t, s in diags if t < first_fused - 1e-6]
    assert before and all(s.values["aligned"] == "false" for s in before)
    assert any("waiting for heading" in s.message for s in before)
    assert all(s[0].values["aligned"] == "true" for t, s in diags if t > first_fused)
    assert 5.0 < first_fused < 28.0  # under way from 5 s (main waited for 2 m/s on a straight run: 28 s)
    # From 120 s on the solution is as good as with the true heading.
    ka = {round(o.t, 6): o.position for o in map(odom_from_msg, read(known, "/odometry/filtered"))}
    diff = [
        np.hypot(*(o.position - ka[round(o.t, 6)])[:2])
        for o in map(odom_from_msg, read(unknown, "/odometry/filtered"))
        if o.t >= 120.0
    ]
    assert max(diff) < 1.5


# ------------------------------------------------------------------ 2. mounting and lever arm


def test_mounting_and_lever_arm(tmp_path):
    bag = simulate_bag("mast_roll", tmp_path / "sim", seed=2)
    params = bag / SIM_PARAMS_FILE
    assert yaml.safe_load(params.read_text())["/**"]["ros__parameters"]["imu.mounting_rpy"] == [
        180.0,
        0.0,
        90.0,
    ]
    good, no_lever, unmounted = tmp_path / "good", tmp_path / "no_lever", tmp_path / "unmounted"
    replay_bag(bag, good, params)
    replay_bag(bag, no_lever, params_without(params, tmp_path / "a.yaml", gnss__lever_arm=[0.0, 0.0, 0.0]))
    replay_bag(bag, unmounted, params_without(params, tmp_path / "b.yaml", imu__mounting_rpy=[0.0, 0.0, 0.0]))

    def vertical_bias(out: Path) -> float:
        truth = {round(o.t, 6): o.position for o in map(odom_from_msg, read(out, "/ground_truth/odom"))}
        return float(
            np.mean(
                [
                    o.position[2] - truth[round(o.t, 6)][2]
                    for o in map(odom_from_msg, read(out, "/odometry/filtered"))
                    if o.t > 30
                ]
            )
        )

    _, h_good = fused_error(good)
    _, h_none = fused_error(no_lever)
    assert rms(h_good) < 0.25
    assert rms(h_none) > 1.15 * rms(h_good)  # the mast's sway through the 5 deg roll
    assert abs(vertical_bias(good)) < 0.3 and vertical_bias(no_lever) > 2.5  # the 3 m mast
    # Without the mounting the IMU is upside down: nothing sensible comes out.
    fused = read(unmounted, "/odometry/filtered")
    assert not fused or rms(fused_error(unmounted)[1]) > 10.0 * rms(h_good)


# ------------------------------------------------------------------ 3. GNSS input


def test_unusable_fixes_are_counted_and_ignored(planar, planar_reference, tmp_path):
    def spoil(stream: Iterator[Message]) -> Iterator[Message]:
        from insgps_ros.bag import msg_types

        types = msg_types()
        n = 0
        for topic, ns, msg in stream:
            if topic == "/gps/fix" and msg.status.status >= 0:
                n += 1
                f = fix_from_msg(msg)
                if n % 7 == 0:
                    f.status = STATUS_NO_FIX
                elif n % 11 == 0:
                    f.status = STATUS_UNKNOWN
                elif n == 40:
                    f.lat_rad = math.nan
                elif n == 50:
                    f.lat_rad = f.lon_rad = 0.0
                msg = fix_to_msg(types, f)
            yield topic, ns, msg

    out = tmp_path / "out"
    replay_bag(rewrite(planar, tmp_path / "spoiled", spoil), out, planar / SIM_PARAMS_FILE)
    d, ref = last_diagnostics(out), last_diagnostics(planar_reference)
    assert int(d["fixes_invalid"]) - int(ref["fixes_invalid"]) >= 150 // 7 + 150 // 11 - 3
    assert rms(fused_error(out)[1]) < 1.3 * rms(fused_error(planar_reference)[1])


def test_covariance_types():
    values = parse({"gnss.default_sigma_h": 3.0, "gnss.default_sigma_v": 6.0})
    fc = FusionComponent(values)
    full = np.array([[4.0, 1.0, 0.0], [1.0, 9.0, 0.0], [0.0, 0.0, 16.0]])
    fix = GnssFix(0.0, 1.0, 0.2, 0.0, full, COVARIANCE_TYPE_UNKNOWN, 0, 1, "gps")
    np.testing.assert_allclose(fc._fix_covariance(fix), np.diag([9.0, 9.0, 36.0]))
    for cov_type, expected in ((1, np.diag([4.0, 9.0, 16.0])), (2, np.diag([4.0, 9.0, 16.0])), (3, full)):
        fix.cov_type = cov_type
        np.testing.assert_allclose(fc._fix_covariance(fix), expected)


def _shift_fixes(
    stream: Iterator[Message], east_m: float, when: Callable[[float], bool]
) -> Iterator[Message]:
    from insgps_ros.bag import msg_types

    types = msg_types()
    for topic, ns, msg in stream:
        if topic == "/gps/fix" and msg.status.status >= 0 and when(ns * 1e-9):
            f = fix_from_msg(msg)
            f.lon_rad += east_m / (6378137.0 * math.cos(f.lat_rad))
            msg = fix_to_msg(types, f)
        yield topic, ns, msg


def test_outlier_fix_is_gated(planar, planar_reference, tmp_path):
    spoiled = rewrite(
        planar, tmp_path / "b", lambda s: _shift_fixes(s, 200.0, lambda t: abs(t - 80.0) < 0.01)
    )
    out = tmp_path / "out"
    replay_bag(spoiled, out, planar / SIM_PARAMS_FILE)
    d = last_diagnostics(out)
    assert int(d["fixes_rejected_by_gate"]) >= 1 + int(
        last_diagnostics(planar_reference)["fixes_rejected_by_gate"]
    )
    assert fused_error(out)[1].max() < 10.0


def test_persistent_rejection_reinitialises_position(planar, tmp_path):
    """The fixes jump 300 m for good (a receiver switching datum). A jump right after an
    accepted fix is the receiver's: it is believed after ``gnss.jump_reinit_after`` (here
    30 s), then followed after one re-initialisation."""
    spoiled = rewrite(planar, tmp_path / "b", lambda s: _shift_fixes(s, 300.0, lambda t: t >= 60.0))
    out = tmp_path / "out"
    params = params_without(planar / SIM_PARAMS_FILE, tmp_path / "p.yaml", gnss__jump_reinit_after=30.0)
    replay_bag(spoiled, out, params)
    d = last_diagnostics(out)
    assert int(d["position_reinitialisations"]) == 1 and int(d["fixes_jumped"]) >= 1
    t, h = fused_error(out)
    assert np.all(h[(t > 62.0) & (t < 89.0)] < 20.0)  # the INS holds meanwhile
    shifted = np.abs(h[t > 100.0] - 300.0)  # then it follows the (shifted) fixes
    assert np.median(shifted) < 5.0


def test_long_outage_reacquires_without_locking_out(tmp_path):
    bag = simulate_bag("paper_planar", tmp_path / "sim", seed=4, outages=((40.0, 100.0),))
    out = tmp_path / "out"
    replay_bag(bag, out, bag / SIM_PARAMS_FILE)
    t, h = fused_error(out)
    assert int(last_diagnostics(out)["position_reinitialisations"]) == 0
    assert np.max(h[t > 115.0]) < 10.0  # back on the fixes within 15 s


def test_late_fixes_are_used_at_their_stamp(planar, planar_reference, tmp_path):
    """The receiver's fixes reach the bag 0.35 s after their stamp."""

    def delay(stream: Iterator[Message]) -> Iterator[Message]:
        held: list[Message] = []
        for topic, ns, msg in stream:
            if topic == "/gps/fix":
                held.append((topic, ns + 350_000_000, msg))
                continue
            while held and held[0][1] <= ns:
                yield held.pop(0)
            yield topic, ns, msg
        yield from held

    out = tmp_path / "out"
    replay_bag(rewrite(planar, tmp_path / "late", delay), out, planar / SIM_PARAMS_FILE)
    assert int(last_diagnostics(out)["fixes_accepted"]) > 140
    assert rms(fused_error(out)[1]) < 1.1 * rms(fused_error(planar_reference)[1])


# ------------------------------------------------------------------ 4. IMU input


def test_bad_imu_samples_gaps_and_disorder(planar, planar_reference, tmp_path):
    def spoil(stream: Iterator[Message]) -> Iterator[Message]:
        from insgps_ros.bag import msg_types

        types = msg_types()
        n, swapped = 0, None
        for topic, ns, msg in stream:
            if topic != "/imu/data":
                yield topic, ns, msg
                continue
            n += 1
            t = ns * 1e-9
            if 70.0 <= t < 71.5:  # a 1.5 s gap
                continue
            if n % 97 == 0:
                s = imu_from_msg(msg)
                s.f_ib_b = np.array([math.nan, 0.0, 9.8])
                msg = imu_to_msg(types, s)
            if n % 50 == 0:
                yield topic, ns, msg  # duplicate stamp
            if n == 3000:
                swapped = (topic, ns, msg)  # comes one sample late: a backward stamp
                continue
            yield topic, ns, msg
            if swapped is not None and n == 3001:
                yield swapped
                swapped = None

    out = tmp_path / "out"
    lines: list[str] = []
    replay_bag(
        rewrite(planar, tmp_path / "bad", spoil),
        out,
        planar / SIM_PARAMS_FILE,
        log=lambda level, line: lines.append(line),
    )
    d = last_diagnostics(out)
    assert int(d["imu_samples_dropped"]) >= 0.95 * (15000 // 97 + 15000 // 50)
    assert int(d["imu_gaps"]) == 1 and any("IMU gap of 1.5" in line for line in lines)
    assert rms(fused_error(out)[1]) < 1.5 * rms(fused_error(planar_reference)[1])
    for m in read(out, "/odometry/filtered"):
        assert np.all(np.isfinite(np.asarray(m.pose.covariance)))


def test_looped_bag_restarts_cleanly(planar, tmp_path):
    """``ros2 bag play --loop``: the stamps jump back to the start of the recording."""
    with BagReader(planar) as r:
        messages = list(r.messages())
    period = messages[-1][1] - messages[0][1] + 10_000_000

    def twice(stream: Iterator[Message]) -> Iterator[Message]:
        yield from messages
        for topic, ns, msg in messages:  # the same stamps again, logged after the first pass
            yield topic, ns + period, msg

    out = tmp_path / "out"
    lines: list[str] = []
    replay_bag(
        rewrite(planar, tmp_path / "loop", twice),
        out,
        planar / SIM_PARAMS_FILE,
        log=lambda level, line: lines.append(line),
    )
    assert int(last_diagnostics(out)["restarts"]) == 1
    assert any("time jumped back" in line for line in lines)
    aligned = [line for line in lines if line.startswith("aligned")]
    assert len(aligned) == 2
    fused = [odom_from_msg(m) for m in read(out, "/odometry/filtered")]
    assert all(np.all(np.isfinite(o.position)) for o in fused)
    assert sum(o.t > 140.0 for o in fused) >= 2 * 100  # both passes reached the end


@pytest.mark.parametrize("rate", [10.0, 1000.0])
def test_imu_rates_from_10_hz_to_1_khz(rate, tmp_path):
    doc = yaml.safe_load((CONFIG / "scenarios" / "paper_planar.yaml").read_text())
    doc.update(name=f"planar_{int(rate)}hz", imu_rate=rate, duration=60.0)
    scenario = tmp_path / "s.yaml"
    scenario.write_text(yaml.safe_dump(doc))
    bag = simulate_bag(scenario, tmp_path / "sim", seed=1)
    out = tmp_path / "out"
    replay_bag(bag, out, bag / SIM_PARAMS_FILE)
    t, h = fused_error(out, after=20.0)
    assert len(t) > 0.6 * 40.0 * rate and h.max() < 10.0


# ------------------------------------------------------------------ 5. offline runner


def test_truncated_bag_replays_its_readable_part(planar, tmp_path, capsys):
    """Issue 19: a bag cut in half is replayed up to the cut, with one warning saying what was lost."""
    cut = tmp_path / "cut"
    shutil.copytree(planar, cut)
    mcap = next(cut.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    params = str(cut / SIM_PARAMS_FILE)
    assert main(["replay", str(cut), "--out", str(tmp_path / "o"), "--params", params]) == 0
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "incomplete" in line]
    assert len(err) == 1 and "a chunk cut short" in err[0] and "lost: at least" in err[0]


# ------------------------------------------------------------------ 7. honest covariance


def test_correlated_gnss_error_keeps_the_covariance_honest():
    """3 m of error correlated over 60 s: modelled, NEES stays near 2; as white noise it is ~19."""
    scenario = load_scenario("correlated_gnss")
    run = simulate(scenario, seed=0)
    modelled = error_stats(run_fused(run), scenario.gnss.outages)
    white = error_stats(
        run_fused(run, replace(filter_config(scenario), gnss_process=None)), scenario.gnss.outages
    )
    assert 1.0 <= modelled["nees_h_mean"] <= 3.0
    assert white["nees_h_mean"] > 5.0


def test_default_parameters_model_a_correlated_receiver():
    values = load_params(None)
    assert float(values["gnss.correlated_sigma_h"]) > 0.0 and float(values["gnss.correlation_time"]) > 0.0


# ------------------------------------------------------------------ 8. the real recording


@pytest.mark.skipif(not HUSKY.exists(), reason="shared/data/husky_gps_imu not present")
def test_husky_real_recording(tmp_path):
    out = tmp_path / "husky"
    summary = replay_bag(HUSKY, out, CONFIG / "husky.yaml")
    assert summary.aligned_at is not None
    fixes = [fix_from_msg(m) for m in read(out, "/fix")]
    fused = [fix_from_msg(m) for m in read(out, "/gps/filtered")]
    tf = np.array([f.t for f in fused])
    from insgps_ros.nav.earth import C_e_n, geodetic_to_ecef

    C = C_e_n(fixes[0].lat_rad, fixes[0].lon_rad)
    r_fused = np.array([geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m) for f in fused])
    assert np.all(np.isfinite(r_fused))
    inside = []
    for f in fixes:
        k = int(np.searchsorted(tf, f.t))
        if 0 < k < len(tf):
            e = C @ (geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m) - r_fused[k])
            inside.append(math.hypot(e[0], e[1]) <= 3.0 * math.sqrt(f.cov_enu[0, 0]))
    assert len(inside) > 800 and np.mean(inside) >= 0.95
    # The heading follows the turns: its changes over 10 s match the IMU driver's own orientation.
    odo = [odom_from_msg(m) for m in read(out, "/odometry/filtered")]
    imu = [imu_from_msg(m) for m in read(out, "/imu/data")]
    t_o = np.array([o.t for o in odo])
    yaw_o = np.unwrap([dcm_to_euler(quat_to_dcm(o.orientation_xyzw))[2] for o in odo])
    t_i = np.array([s.t for s in imu])
    # The driver's orientation is the IMU's; the heading of its x axis turns with the robot.
    yaw_i = np.unwrap([dcm_to_euler(quat_to_dcm(s.orientation_xyzw))[2] for s in imu])
    grid = np.arange(t_o[0], t_o[-1] - 10.0, 10.0)
    d_fused = np.interp(grid + 10.0, t_o, yaw_o) - np.interp(grid, t_o, yaw_o)
    d_imu = np.interp(grid + 10.0, t_i, yaw_i) - np.interp(grid, t_i, yaw_i)
    turning = np.abs(d_imu) > math.radians(20.0)
    assert turning.sum() >= 5
    assert np.median(np.abs(np.degrees(d_fused - d_imu))[turning]) < 10.0


def test_gnss_velocity_is_fused(tmp_path):
    """A receiver's velocity over ground (TwistWithCovarianceStamped, ENU), here through a
    position-only outage (velocity keeps coming, as Doppler does under a bridge's edge)."""
    from insgps_ros.bag import typestore

    bag = simulate_bag("paper_planar_outage", tmp_path / "sim", seed=6)
    ts = typestore()
    T = ts.types
    rng = np.random.default_rng(0)
    outage = (20.0, 35.0)

    def add_velocity(stream: Iterator[Message]) -> Iterator[Message]:
        for topic, ns, msg in stream:
            yield topic, ns, msg
            t = ns * 1e-9
            if topic == "/ground_truth/odom" and abs(t - round(t)) < 1e-6:
                o = odom_from_msg(msg)
                v = quat_to_dcm(o.orientation_xyzw) @ o.linear + 0.05 * rng.standard_normal(3)
                cov = np.zeros(36)
                cov[[0, 7, 14]] = 0.05**2
                twist = T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=v[0], y=v[1], z=v[2]),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                )
                m = T["geometry_msgs/msg/TwistWithCovarianceStamped"](
                    header=msg.header,
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
                )
                yield "/gps/vel", ns, m

    with_vel = tmp_path / "with"
    with BagReader(bag) as r, BagWriter(with_vel) as w:
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype, "sensor" if name in ("/imu/data", "/gps/fix") else "reliable")
        w.add_topic("/gps/vel", "geometry_msgs/msg/TwistWithCovarianceStamped", "sensor")
        for topic, ns, msg in add_velocity(r.messages()):
            w.write(topic, msg, ns)
    params = params_without(bag / SIM_PARAMS_FILE, tmp_path / "p.yaml", gnss_velocity_topic="/gps/vel")
    out_pos, out_vel = tmp_path / "pos", tmp_path / "vel"
    replay_bag(with_vel, out_pos, bag / SIM_PARAMS_FILE)
    replay_bag(with_vel, out_vel, params)
    assert int(last_diagnostics(out_vel)["velocities_accepted"]) > 100
    # Through the position outage the error grows from the velocity error it starts with.
    growth = {}
    for name, out in (("pos", out_pos), ("vel", out_vel)):
        truth = {round(o.t, 6): o.position for o in map(odom_from_msg, read(out, "/ground_truth/odom"))}
        fused = [
            o for o in map(odom_from_msg, read(out, "/odometry/filtered")) if outage[0] <= o.t < outage[1]
        ]
        e = np.array([(o.position - truth[round(o.t, 6)])[:2] for o in fused])
        growth[name] = float(np.max(np.linalg.norm(e - e[0], axis=1)))
    assert growth["vel"] < 0.5 * growth["pos"]
