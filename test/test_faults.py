"""Field robustness II (issue 10): alignment at any speed, and coming back from every fault.

Each case is a crafted input that failed on the main branch before issue 10 (numbers in the
docstrings: measured there). Faults are judged over the 10 s that start 30 s after the fault
ends (:func:`insgps_ros.faults.recovery`): RMS horizontal error below 5 m (5 m GNSS), the error
inside the published 3-sigma ellipse, at most one re-initialisation. ``make faults`` runs the
same cases over more seeds.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from insgps_ros.bag import BagReader, BagWriter, msg_types
from insgps_ros.cli import main
from insgps_ros.faults import (
    STRAIGHT_5,
    TURN_WAVES,
    alignment_scenario,
    drop_imu,
    first_fused_heading,
    freeze_fixes,
    fused_errors,
    invalid_fixes,
    last_diagnostics,
    offset_fixes,
    read_topic,
    recovery,
    rewrite,
)
from insgps_ros.graph.fusion import FusionComponent
from insgps_ros.graph.msgs import diagnostics_from_msg, fix_from_msg, fix_to_msg, imu_from_msg, imu_to_msg
from insgps_ros.graph.params import parse
from insgps_ros.graph.types import COVARIANCE_TYPE_UNKNOWN, STATUS_UNKNOWN, ImuSample
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag


def _scenario(tmp: Path, doc: dict[str, Any], seed: int, **changes: Any) -> Path:
    doc = copy.deepcopy(doc)
    doc.update(changes)
    (tmp / "s.yaml").write_text(yaml.safe_dump(doc))
    return simulate_bag(tmp / "s.yaml", tmp / "sim", seed=seed)


def _params(bag: Path, dst: Path, drop: tuple[str, ...] = (), **changes: Any) -> Path:
    doc = yaml.safe_load((bag / SIM_PARAMS_FILE).read_text())
    p = doc["/**"]["ros__parameters"]
    for k in drop:
        p.pop(k, None)
    p.update({k.replace("__", "."): v for k, v in changes.items()})
    dst.write_text(yaml.safe_dump(doc))
    return dst


def _assert_back(
    out: Path, fault: tuple[float, float], reference: Path, settle: float = 30.0
) -> dict[str, float]:
    """Back 30 s after the fault: inside the 3-sigma ellipse and below 5 m RMS over 10 s.

    The fault-free run itself is not below 5 m everywhere with 5 m GNSS (its RMS is ~3 m): where
    it is above, the faulty run must be within 1 m of it.
    """
    r = recovery(out, fault, reference, settle=settle)
    ref = recovery(reference, fault, settle=settle)
    assert r["h_back"] < max(5.0, ref["h_back"] + 1.0), (r, ref)
    assert r["inside_back"] >= 0.9, r
    assert r["reinitialisations"] <= 1, r
    return r


# ------------------------------------------------------------------ faults under way


@pytest.fixture(scope="module")
def turn(tmp_path_factory) -> Path:
    """TURN_WAVES at 50 Hz (half the samples of the bench's 100 Hz: a faster test)."""
    return _scenario(tmp_path_factory.mktemp("turn"), TURN_WAVES, 3, imu_rate=50.0, duration=151.0)


@pytest.fixture(scope="module")
def turn_reference(turn) -> Path:
    out = turn.parent / "reference"
    replay_bag(turn, out, turn / SIM_PARAMS_FILE)
    return out


@pytest.mark.parametrize("gap", [0.5, 2.0, 5.0])
def test_imu_gap_in_a_turn_in_waves(turn, turn_reference, gap, tmp_path):
    """Main: a 2 s gap gave 10-15 m errors 30 s later (every fix rejected, 2.7x the RMS), 5 s
    diverged for good (7 re-initialisations, 1.5 km). The covariance now covers the bridge."""
    out = tmp_path / "out"
    replay_bag(rewrite(turn, tmp_path / "gap", drop_imu(70.0, gap)), out, turn / SIM_PARAMS_FILE)
    _assert_back(out, (70.0, 70.0 + gap), turn_reference)
    d = last_diagnostics(out)
    assert int(d["imu_gaps"]) == 1 and int(d["position_reinitialisations"]) == 0
    assert int(d["fixes_rejected_by_gate"]) <= 2


def test_short_imu_loss_inside_an_outage(tmp_path):
    """0.6 s of IMU lost inside a 30 s GNSS outage (main: rejections and 10-15 m 30 s later)."""
    bag = _scenario(tmp_path, TURN_WAVES, 4, imu_rate=50.0, duration=131.0, gnss={"outages": [[60.0, 90.0]]})
    out, reference = tmp_path / "out", tmp_path / "reference"
    replay_bag(bag, reference, bag / SIM_PARAMS_FILE)
    replay_bag(rewrite(bag, tmp_path / "gap", drop_imu(75.0, 0.6)), out, bag / SIM_PARAMS_FILE)
    _assert_back(out, (60.0, 90.0), reference)
    assert int(last_diagnostics(out)["fixes_rejected_by_gate"]) <= 2


def test_gnss_offset_of_300_m_for_40_s(turn, turn_reference, tmp_path):
    """Main: re-initialised onto the offset after 10 s and back after it (2 re-initialisations).
    A jump right after an accepted fix is the receiver's: the INS holds until it ends."""
    out = tmp_path / "out"
    lines: list[str] = []
    replay_bag(
        rewrite(turn, tmp_path / "offset", offset_fixes(70.0, 110.0, 300.0)),
        out,
        turn / SIM_PARAMS_FILE,
        log=lambda level, line: lines.append(line),
    )
    r = _assert_back(out, (70.0, 110.0), turn_reference)
    d = last_diagnostics(out)
    assert int(d["fixes_jumped"]) == 1 and int(d["position_reinitialisations"]) == 0
    assert r["max_during"] < 50.0  # the INS coasted 40 s; it never followed the offset
    assert any("jumped" in line for line in lines)


def test_frozen_receiver(tmp_path):
    """20 s of frozen fixes at 5 m/s (main: re-initialised onto the stale position, 93-100 m off)."""
    bag = _scenario(tmp_path, STRAIGHT_5, 2, imu_rate=50.0, duration=111.0)
    out, reference = tmp_path / "out", tmp_path / "reference"
    replay_bag(bag, reference, bag / SIM_PARAMS_FILE)
    replay_bag(rewrite(bag, tmp_path / "frozen", freeze_fixes(60.0, 80.0)), out, bag / SIM_PARAMS_FILE)
    r = _assert_back(out, (60.0, 80.0), reference, settle=20.0)
    assert r["max_during"] < 15.0, r
    d = last_diagnostics(out)
    assert int(d["fixes_frozen"]) >= 18 and int(d["position_reinitialisations"]) == 0


def test_static_hold_is_not_frozen(tmp_path):
    """A receiver that holds its position while the vessel is at rest is right: its fixes are used."""
    still = {**{k: v for k, v in STRAIGHT_5.items()}, "start": {"speed": 0.0}, "pulses": [], "waves": []}
    bag = _scenario(tmp_path, still, 1, imu_rate=50.0, duration=60.0)
    out = tmp_path / "out"
    replay_bag(rewrite(bag, tmp_path / "hold", freeze_fixes(20.0, 60.0)), out, bag / SIM_PARAMS_FILE)
    d = last_diagnostics(out)
    assert int(d["fixes_frozen"]) == 0 and int(d["fixes_accepted"]) > 50


# ------------------------------------------------------------------ levelling


def test_levelling_while_the_vessel_accelerates(tmp_path):
    """paper_planar with initial_heading 45 and the default 5 s levelling while the vessel already
    accelerates (from 2 s). Main: 17.0 m RMS, NEES 46, a 66.9 m re-initialisation."""
    bag = simulate_bag("paper_planar", tmp_path / "sim", seed=7, duration=90.0)
    reference, out = tmp_path / "reference", tmp_path / "out"
    replay_bag(bag, reference, bag / SIM_PARAMS_FILE)  # levelled over the 2 s at rest
    lines: list[str] = []
    params = _params(bag, tmp_path / "p.yaml", drop=("init.levelling_time",))
    replay_bag(bag, out, params, log=lambda level, line: lines.append(line))
    aligned = next(line for line in lines if line.startswith("aligned"))
    assert "carried by the gyros" in aligned or "in motion" in aligned

    def stats(bag_out: Path) -> tuple[float, float]:
        t, e, P = fused_errors(bag_out)
        s = t >= 30.0
        nees = np.einsum("ni,nij,nj->n", e[s], np.linalg.inv(P[s]), e[s])
        return float(np.sqrt(np.mean(np.sum(e[s] ** 2, axis=1)))), float(nees.mean())

    (rms_ref, _), (rms, nees) = stats(reference), stats(out)
    assert rms < 1.2 * rms_ref and nees < 3.5
    assert int(last_diagnostics(out)["position_reinitialisations"]) == 0


# ------------------------------------------------------------------ alignment at any speed


@pytest.mark.parametrize(("grade", "seed"), [("consumer", 21), ("industrial", 22)])
def test_aligns_at_walking_speed(grade, seed, tmp_path):
    """0.4 m/s, no heading given. Main: never (it waited for 2 m/s on a straight run)."""
    bag = _scenario(tmp_path, alignment_scenario(grade, 0.4), seed)
    out = tmp_path / "out"
    lines: list[str] = []
    replay_bag(
        bag,
        out,
        _params(bag, tmp_path / "p.yaml", drop=("initial_heading", "init.levelling_time")),
        log=lambda level, line: lines.append(line),
    )
    t_a, err, sigma = first_fused_heading(out)
    assert t_a - 10.0 <= 60.0  # within 60 s of moving
    assert abs(err) < 3.0 * sigma and sigma <= 5.0 + 1e-6
    assert any("GNSS track" in line for line in lines if line.startswith("aligned"))
    t, e, _ = fused_errors(out)
    after = t > t_a + 10.0
    assert np.sqrt(np.mean(np.sum(e[after] ** 2, axis=1))) < 2.0


@pytest.mark.parametrize(("grade", "seed"), [("consumer", 23), ("industrial", 24)])
def test_aligns_fast_at_5_mps(grade, seed, tmp_path):
    bag = _scenario(tmp_path, alignment_scenario(grade, 5.0, start_at=0.0, duration=30.0), seed)
    out = tmp_path / "out"
    replay_bag(bag, out, _params(bag, tmp_path / "p.yaml", drop=("initial_heading", "init.levelling_time")))
    t_a, err, sigma = first_fused_heading(out)
    assert t_a <= 15.0 and abs(err) < 3.0 * sigma


def test_a_platform_that_does_not_move_waits_and_says_so(tmp_path, capsys):
    bag = _scenario(tmp_path, alignment_scenario("industrial", 0.0, duration=90.0), 25)
    params = _params(bag, tmp_path / "p.yaml", drop=("initial_heading",))
    assert (
        main(["replay", str(bag), "--out", str(tmp_path / "out"), "--params", str(params), "--no-progress"])
        == 1
    )
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert "nothing fused: never aligned: waiting for heading: not moving" in err[-1]
    assert "(0 fused)" in captured.out and "/odometry/filtered: 0 messages" in captured.out
    _, statuses = diagnostics_from_msg(read_topic(tmp_path / "out", "/diagnostics")[-1])
    assert "not moving" in statuses[0].message and statuses[0].values["aligned"] == "false"


# ------------------------------------------------------------------ inputs that cannot give a solution


@pytest.fixture(scope="module")
def short(tmp_path_factory) -> Path:
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("short") / "sim", seed=3, duration=30.0)


def test_all_fixes_invalid_says_so(short, tmp_path, capsys):
    """Every fix STATUS_UNKNOWN (Jazzy's default). Main: exit 0, '0 messages', the reason in /diagnostics."""
    bag = rewrite(short, tmp_path / "unknown", invalid_fixes(STATUS_UNKNOWN))
    argv = ["replay", str(bag), "--out", str(tmp_path / "out"), "--params", str(short / SIM_PARAMS_FILE)]
    assert main([*argv, "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "nothing fused" in err[0] and "fixes on /gps/fix were invalid" in err[0] and "UNKNOWN" in err[0]


def test_gnss_on_another_topic_names_the_fix_topics(short, tmp_path, capsys):
    params = _params(short, tmp_path / "p.yaml", gnss_topic="/fix")
    assert (
        main(["replay", str(short), "--out", str(tmp_path / "o"), "--params", str(params), "--no-progress"])
        == 1
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no /fix in" in err[0] and "NavSatFix topics: /gps/fix" in err[0]


def test_a_bag_without_imu_messages_is_an_error(short, tmp_path, capsys):
    empty = tmp_path / "empty"
    with BagReader(short) as r, BagWriter(empty) as w:
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype, "sensor")
    assert main(["replay", str(empty), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no messages on /imu/data" in err[0]
    assert not (tmp_path / "o").exists()


def test_identity_orientation_without_covariance_is_no_heading(short, tmp_path):
    """Drivers that fill nothing publish the identity with a zero covariance. Main took it for the
    heading (due East: 45 deg off here, 5.0 m RMS, NEES 6)."""

    def fill_nothing(stream):
        types = msg_types()
        for topic, ns, msg in stream:
            if topic == "/imu/data":
                s = imu_from_msg(msg)
                m = imu_to_msg(types, ImuSample(s.t, s.f_ib_b, s.w_ib_b, np.array([0.0, 0.0, 0.0, 1.0])))
                m.orientation_covariance = np.zeros(9)
                msg = m
            yield topic, ns, msg

    bag = rewrite(short, tmp_path / "identity", fill_nothing)
    with BagReader(bag) as r:
        msg = next(m for _, _, m in r.messages(["/imu/data"]))
        assert imu_from_msg(msg).orientation_xyzw is None
    lines: list[str] = []
    params = _params(short, tmp_path / "p.yaml", drop=("initial_heading",))
    replay_bag(bag, tmp_path / "out", params, log=lambda level, line: lines.append(line))
    assert not any("IMU orientation" in line for line in lines)


def test_fallback_fix_sigma_is_logged_once(short, tmp_path):
    def unknown_covariance(stream):
        types = msg_types()
        for topic, ns, msg in stream:
            if topic == "/gps/fix":
                f = fix_from_msg(msg)
                f.cov_type = COVARIANCE_TYPE_UNKNOWN
                msg = fix_to_msg(types, f)
            yield topic, ns, msg

    lines: list[str] = []
    replay_bag(
        rewrite(short, tmp_path / "nocov", unknown_covariance),
        tmp_path / "out",
        short / SIM_PARAMS_FILE,
        log=lambda level, line: lines.append(line),
    )
    said = [line for line in lines if "covariance type UNKNOWN" in line]
    assert len(said) == 1 and "gnss.default_sigma_h 2.50 m" in said[0]


def test_live_node_repeats_why_it_is_silent():
    """No GNSS at all: the node says so when it starts and again every 10 s (once is easy to miss)."""
    fc = FusionComponent(parse({"ins.mode": "internal"}))
    said = []
    for k in range(3001):
        t = 100.0 + 0.01 * k
        out = fc.on_imu(ImuSample(t, np.array([0.0, 0.0, 9.81]), np.zeros(3)))
        if k % 100 == 0:
            out.extend(fc.check_inputs(t, 0.0))
        said += [(t, line) for _, line in out.log if "nothing received on /gps/fix" in line]
    assert len(said) == 4 and said[1][0] - said[0][0] == pytest.approx(10.0, abs=1.0)  # 100, 110, 120, 130 s


def test_stale_stamps_are_rejected_and_counted(short, tmp_path):
    """Every fix sent twice with the same stamp (a driver republishing): the repeats are not fused."""

    def twice(stream):
        for topic, ns, msg in stream:
            yield topic, ns, msg
            if topic == "/gps/fix":
                yield topic, ns + 1000, msg

    reference, out = tmp_path / "reference", tmp_path / "out"
    replay_bag(short, reference, short / SIM_PARAMS_FILE)
    replay_bag(rewrite(short, tmp_path / "twice", twice), out, short / SIM_PARAMS_FILE)
    d, ref = last_diagnostics(out), last_diagnostics(reference)
    assert int(d["fixes_stale"]) >= int(ref["fixes_accepted"]) - 1
    assert d["fixes_accepted"] == ref["fixes_accepted"]
    e, er = fused_errors(out)[1], fused_errors(reference)[1]
    assert np.max(np.abs(e - er)) < 1e-9
