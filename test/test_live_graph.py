"""The live graph as a user runs it: console scripts as processes over real DDS, against the offline result.

Every test runs on a ROS domain of its own (``domain_id``). Bags are played
with ``insgps play`` (paced by their log time, faster than real time on the
bag's ``/clock``) and what reaches an outside subscriber is recorded with
``insgps record``; the recordings are then held against ``insgps replay`` of
the same bag, or against the truth, with the offline tools.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy")

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistWithCovarianceStamped
from live import Listener, NodeProcess
from nav_msgs.msg import Odometry
from rcl_interfaces.srv import GetParameters
from sensor_msgs.msg import NavSatFix

from insgps_ros.bag import BagReader
from insgps_ros.demo_live import run_live
from insgps_ros.graph.msgs import (
    diagnostics_from_msg,
    odom_from_msg,
    stamp_to_ns,
    stamp_to_t,
    velocity_from_msg,
)
from insgps_ros.graph.types import DIAG_ERROR, t_to_ns
from insgps_ros.nav.rotation import quat_to_dcm
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag
from insgps_ros.report import report_bag
from insgps_ros.ros.common import OUTPUT_QOS, SENSOR_QOS, START_TIME_QOS, START_TIME_TOPIC
from insgps_ros.sim.scenario import GNSS_VELOCITY_TOPIC, load_scenario, load_scenario_dict, simulate

pytestmark = pytest.mark.live  # node processes over DDS: make test runs these alone

#: Speed of the played bags and of the simulators: fast, with room on a loaded 2-core machine.
RATE = "4"
#: Outputs recorded from the live graph.
OUTPUTS = ("/odometry/filtered", "/gps/filtered", "/diagnostics")


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory) -> Path:
    """40 s of paper_planar (alignment at 2 s, surge and sway from 2 s on) with its parameter file."""
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("live") / "planar", seed=2, duration=40.0)


def _params(bag: Path, tmp: Path, **overrides: object) -> Path:
    """The bag's parameter file with ``overrides`` (under ``/**``, as users write them)."""
    doc = yaml.safe_load((bag / SIM_PARAMS_FILE).read_text())
    doc["/**"]["ros__parameters"].update(overrides)
    path = tmp / "params.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _record(domain_id: int, out: Path, *topics: str, idle: float = 3.0) -> NodeProcess:
    """``insgps record`` of ``topics`` into ``out`` (stops ``idle`` s after the last message)."""
    args = ["record", "--out", str(out), *topics, "--idle", str(idle)]
    return NodeProcess("insgps", *args, domain_id=domain_id)


def _wait_recording(rec: NodeProcess, *topics: str) -> None:
    for topic in topics:
        assert rec.wait_for_text(f"recording {topic}", timeout=60), rec.output()


def _odometry(bag: Path, topic: str = "/odometry/filtered") -> dict[int, np.ndarray]:
    """Position per stamp (ns) of an Odometry topic."""
    out = {}
    with BagReader(bag) as r:
        for _, _, msg in r.messages([topic]):
            out[stamp_to_ns(msg.header.stamp)] = odom_from_msg(msg).position
    return out


def _diagnostics(bag: Path, until_ns: int | None = None) -> list[tuple[int, str, dict[str, str]]]:
    """(level, message, values) of the /diagnostics messages recorded (log time) before ``until_ns``."""
    rows = []
    with BagReader(bag) as r:
        for _, log_ns, msg in r.messages(["/diagnostics"]):
            if until_ns is None or log_ns < until_ns:
                _, statuses = diagnostics_from_msg(msg)
                rows += [(s.level, s.message, s.values) for s in statuses]
    return rows


def _no_traceback(proc: NodeProcess) -> None:
    assert "Traceback" not in proc.output(), proc.output()


# ----------------------------------------------------------------------------- live equals offline


@pytest.mark.parametrize("mode", ["internal", "external"])
def test_a_played_bag_through_the_nodes_equals_insgps_replay(domain_id, sim_bag, tmp_path, mode):
    """fusion_node alone (internal INS), or ins_node + fusion_node as two processes, on the bag's /clock."""
    params = _params(sim_bag, tmp_path, **{"ins.mode": mode})
    offline = tmp_path / "offline"
    replay_bag(sim_bag, offline, params)
    node_args = ["--ros-args", "--params-file", str(params), "-p", "use_sim_time:=true"]
    nodes = [NodeProcess("fusion_node", *node_args, domain_id=domain_id)]
    if mode == "external":
        nodes.append(NodeProcess("ins_node", *node_args, domain_id=domain_id))
    live = tmp_path / "live"
    try:
        for n in nodes:
            n.start()
        with _record(domain_id, live, *OUTPUTS) as rec:
            _wait_recording(rec, *OUTPUTS)
            play = NodeProcess(
                "insgps", "play", str(sim_bag), "--rate", RATE, "--clock", "--wait-for-subscribers",
                "--topics", "/imu/data", "/gps/fix", "--no-progress", domain_id=domain_id,
            )  # fmt: skip
            with play:
                assert play.wait(timeout=120) == 0, play.output()
            assert rec.wait(timeout=60) == 0, rec.output()
        for n in nodes:
            assert n.interrupt() == 0, n.output()
            _no_traceback(n)
    finally:
        for n in nodes:
            n.kill()
    got, want = _odometry(live), _odometry(offline)
    diag = _diagnostics(live)
    assert diag and diag[-1][2]["imu_samples_missing"] == "0", diag[-1]
    # Stamps equal to the ns. (On a starved machine a reliable depth-10 output may still drop a
    # message for a recorder that fell more than 10 behind: compare what arrived.)
    assert set(got) <= set(want) and len(got) >= 0.98 * len(want), f"{len(got)} live, {len(want)} offline"
    stamps = np.array(sorted(got))
    diff = np.array([np.linalg.norm(got[k] - want[k]) for k in stamps])
    # Equal, but for the outputs published in the moment between a fix's stamp and its arrival, if DDS
    # delivered later IMU samples before it (a fix is fused at its own epoch, but what was published
    # before it came cannot be taken back): each such stretch is short, and the two merge again after.
    with BagReader(sim_bag) as r:
        fixes = np.array([stamp_to_ns(m.header.stamp) for _, _, m in r.messages(["/gps/fix"])])
    after_fix = stamps - fixes[np.searchsorted(fixes, stamps, side="right") - 1]
    apart = diff > 0.01
    assert np.mean(apart) < 0.05, f"{np.mean(apart):.1%} of the outputs differ by more than 1 cm"
    late = after_fix[apart].max(initial=0) / 1e9
    assert late <= 0.2, f"outputs {late:.2f} s of bag time after a fix differ by more than 1 cm"


def _shortened(scenario: str, duration: float, tmp: Path, **gnss: object) -> Path:
    """``scenario`` cut to ``duration`` s, its receiver changed by ``gnss`` (e.g. ``velocity_sigma``)."""
    d = load_scenario_dict(scenario)
    d["duration"] = duration
    d["gnss"] = {**d.get("gnss", {}), **gnss}
    path = tmp / f"{scenario}.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


@pytest.mark.parametrize(("scenario", "duration"), [("paper_planar", 90.0), ("paper_square", 130.0)])
def test_live_bringup_scores_as_the_offline_replay_of_the_same_run(domain_id, tmp_path, scenario, duration):
    """bringup with the simulators at 4x on their /clock, against truth, beside the offline replay.

    The live run is the demo's (:func:`insgps_ros.demo_live.run_live`: ``insgps record`` and
    ``bringup`` as processes on a domain of their own).
    """
    yaml_path = _shortened(scenario, duration, tmp_path)
    sim = simulate_bag(yaml_path, tmp_path / "sim", seed=0)
    offline = tmp_path / "offline"
    replay_bag(sim, offline, sim / SIM_PARAMS_FILE)
    want = report_bag(offline, tmp_path / "offline_report")["fused"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ROS_DOMAIN_ID", str(domain_id))
        live = run_live(yaml_path, tmp_path, seed=0, rate=float(RATE))
    got = live["fused"]
    assert live["imu_samples_missing"] <= 0.001 * duration * 100  # none, but on a starved machine
    assert got["rms_h"] == pytest.approx(want["rms_h"], rel=0.10), (got, want)
    assert got["nees_h_mean"] == pytest.approx(want["nees_h_mean"], rel=0.25), (got, want)
    assert got["n"] >= 0.99 * want["n"], (got, want)
    assert (tmp_path / live["figure"]).is_file()


def _velocities_match_the_simulator(received: list, scenario: Path, t0: float) -> None:
    """GNSS velocities received live are the offline simulator's (same scenario, seed 0), epoch by epoch.

    ``received``: the live ``geometry_msgs/TwistWithCovarianceStamped`` messages; ``t0``: the stamp
    of scenario time zero. Every one is a valid epoch's velocity with its stamp (to 1 us), its ENU
    value and covariance exactly (float64 through CDR), frame ``gnss_link``, no angular part;
    none is missing (but one, best effort on a starved machine) and none comes from an epoch without
    a fix.
    """
    g = simulate(load_scenario(scenario), 0).gnss
    ok = np.flatnonzero(g.valid)
    want = {t_to_ns(t0 + float(g.t[k])): k for k in ok}
    got = {}
    for m in received:
        v = velocity_from_msg(m)
        assert v.frame_id == "gnss_link" and not np.any(list(m.twist.covariance)[21:]), m
        ns = stamp_to_ns(m.header.stamp)
        near = min(want, key=lambda w: abs(w - ns))
        assert abs(near - ns) < 1000, f"no valid epoch at stamp {v.t - t0:.6f} s"
        k = want[near]
        np.testing.assert_array_equal(v.v_enu, g.v_enu[k])
        np.testing.assert_array_equal(v.cov_enu, g.v_cov_enu[k])
        assert (m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z) == (0.0, 0.0, 0.0)
        got[k] = got.get(k, 0) + 1
    assert set(got.values()) <= {1}, "an epoch's velocity came twice"
    assert len(got) >= len(ok) - 1, f"{len(got)} of {len(ok)} valid epochs' velocities received"


def _velocity_rms(bag: Path, after: float = 30.0) -> float:
    """Horizontal RMS of /odometry/filtered's velocity minus the truth's (map ENU, m/s), from ``after`` s."""

    def velocities(topic: str) -> dict[int, np.ndarray]:
        with BagReader(bag) as r:
            out = {}
            for _, _, m in r.messages([topic]):
                o = odom_from_msg(m)
                # twist in base_link, rotated into map
                out[stamp_to_ns(m.header.stamp)] = quat_to_dcm(o.orientation_xyzw) @ o.linear
            return out

    fused, truth = velocities("/odometry/filtered"), velocities("/ground_truth/odom")
    start = min(truth) + int(after * 1e9)
    err = np.array([fused[k][:2] - truth[k][:2] for k in sorted(fused) if k in truth and k >= start])
    assert len(err) > 1000, len(err)
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def test_live_bringup_publishes_the_simulated_gnss_velocity_and_fuses_it(domain_id, tmp_path):
    """A Doppler receiver (0.1 m/s): bringup's gps_sim_node publishes /gps/vel, its fusion fuses it.

    ``insgps record`` (an outside subscriber) gets the offline simulator's velocities; the live
    fused velocity and position score as the offline replay with the velocities, far better than
    the replay of the same bag without them.
    """
    yaml_path = _shortened("paper_planar", 90.0, tmp_path, velocity_sigma=0.1)
    sim = simulate_bag(yaml_path, tmp_path / "sim", seed=0)
    with_velocity, positions_only = tmp_path / "offline", tmp_path / "offline_positions_only"
    replay_bag(sim, with_velocity, sim / SIM_PARAMS_FILE)
    replay_bag(sim, positions_only, _params(sim, tmp_path, gnss_velocity_topic=""))
    want = report_bag(with_velocity, tmp_path / "offline_report")["fused"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ROS_DOMAIN_ID", str(domain_id))
        live = run_live(yaml_path, tmp_path, seed=0, rate=float(RATE))
    bag = tmp_path / live["bag"]
    with BagReader(bag) as r:
        t0 = next(stamp_to_t(m) for _, _, m in r.messages(["/sim/start_time"]))
        received = [m for _, _, m in r.messages([GNSS_VELOCITY_TOPIC])]
    _velocities_match_the_simulator(received, yaml_path, t0)
    diag = _diagnostics(bag)[-1][2]
    offline_diag = _diagnostics(with_velocity)[-1][2]
    assert int(diag["velocities_accepted"]) >= int(offline_diag["velocities_accepted"]) - 2, diag
    assert int(diag["corrections_lost"]) <= 2, diag  # a velocity fused out of order: one per epoch
    got_v, want_v, without_v = _velocity_rms(bag), _velocity_rms(with_velocity), _velocity_rms(positions_only)
    assert got_v == pytest.approx(want_v, rel=0.25), (got_v, want_v)
    assert got_v < 0.5 * without_v, (got_v, without_v)
    got = live["fused"]
    assert got["rms_h"] == pytest.approx(want["rms_h"], rel=0.10), (got, want)
    without = report_bag(positions_only, tmp_path / "positions_only_report")["fused"]
    assert got["rms_h"] < 0.5 * without["rms_h"], (got, without)


def test_gps_sim_node_alone_publishes_the_velocities_only_with_a_velocity_receiver(domain_id, tmp_path):
    """gps_sim_node as its own process (no gnss_velocity_topic: /gps/vel), on the test's /sim/start_time.

    The test stands in for imu_sim_node: once the node's publishers are matched it announces scenario
    time zero (one second ahead) on the latched /sim/start_time, as imu_sim_node does.
    """
    yaml_path = _shortened("paper_planar", 15.0, tmp_path, velocity_sigma=0.1, outages=[[5.0, 9.0]])
    with Listener(domain_id) as ls:
        ls.listen(GNSS_VELOCITY_TOPIC, TwistWithCovarianceStamped, SENSOR_QOS)
        ls.listen("/gps/fix", NavSatFix, SENSOR_QOS)
        start = ls.publisher(START_TIME_TOPIC, Time, START_TIME_QOS)
        args = ["--ros-args", "-p", f"scenario:={yaml_path}"]
        with NodeProcess("gps_sim_node", *args, domain_id=domain_id) as node:
            for topic in (GNSS_VELOCITY_TOPIC, "/gps/fix"):
                assert ls.wait_for_publishers(topic, timeout=60), node.output()
            assert ls.wait_for_subscribers(start, timeout=60), node.output()
            t0_ns = time.time_ns() + 1_000_000_000
            stamp = Time(sec=t0_ns // 1_000_000_000, nanosec=t0_ns % 1_000_000_000)
            start.publish(stamp)
            assert node.wait_for_text("scenario finished", timeout=90), node.output()
            ls.wait_quiet(GNSS_VELOCITY_TOPIC, 2.0, timeout=10)
            assert node.interrupt() == 0, node.output()
        received = [m for _, m in ls.messages(GNSS_VELOCITY_TOPIC)]
        _velocities_match_the_simulator(received, yaml_path, stamp_to_t(stamp))
        assert len(ls.messages("/gps/fix")) >= 15  # NO_FIX epochs inside the outage too
        # A receiver without velocity: no /gps/vel publisher.
        deadline = time.monotonic() + 30.0  # the first node's publisher leaves the graph
        while ls.publishers_info(GNSS_VELOCITY_TOPIC) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not ls.publishers_info(GNSS_VELOCITY_TOPIC), ls.publishers_info(GNSS_VELOCITY_TOPIC)
        plain = ["--ros-args", "-p", "scenario:=paper_planar"]
        with NodeProcess("gps_sim_node", *plain, domain_id=domain_id) as node:
            assert ls.wait_for_publishers("/gps/fix", timeout=60), node.output()
            assert node.wait_for_text("GNSS epochs", timeout=60), node.output()
            assert ls.publishers_info(GNSS_VELOCITY_TOPIC) == [], ls.publishers_info(GNSS_VELOCITY_TOPIC)
            assert node.interrupt() == 0, node.output()


def test_bringup_reaches_a_best_effort_subscriber_at_the_imu_rate(domain_id):
    with Listener(domain_id) as ls:
        for topic in ("/odometry/filtered", "/ins_free/odom"):
            ls.listen(topic, Odometry, SENSOR_QOS)  # best effort: what an autopilot may ask for
        ls.listen("/diagnostics", DiagnosticArray, OUTPUT_QOS)
        with NodeProcess("bringup", "--scenario", "paper_planar", "--rate", "2", domain_id=domain_id) as b:
            assert ls.wait_for("/odometry/filtered", 800, timeout=120), b.output()
            assert ls.wait_for("/ins_free/odom", 100, timeout=30), b.output()
            assert b.interrupt() == 0, b.output()
            _no_traceback(b)
        fused = [m for _, m in ls.messages("/odometry/filtered")]
        diags = [s for _, d in ls.messages("/diagnostics") for s in d.status]
    assert {(m.header.frame_id, m.child_frame_id) for m in fused} == {("map", "base_link")}
    stamps = np.array([stamp_to_ns(m.header.stamp) for m in fused])
    steps = np.diff(stamps) / 1e9
    assert np.mean(np.abs(steps - 0.01) < 1e-6) > 0.99, np.unique(np.round(steps, 4), return_counts=True)
    assert ls.messages("/ins_free/odom")[-1][1].header.frame_id == "earth"
    aligned = [s for s in diags if any(kv.key == "aligned" and kv.value == "true" for kv in s.values)]
    assert aligned and all(int.from_bytes(s.level, "little") < DIAG_ERROR for s in aligned)


# ----------------------------------------------------------------------------- diagnostics, time base


def test_stamps_in_another_time_base_warn_once_and_never_make_a_fusing_filter_stale(
    domain_id, sim_bag, tmp_path
):
    """The bag played without --clock: its stamps start near 0 s, the node clock is near 1.8e9 s."""
    params = _params(sim_bag, tmp_path, **{"ins.mode": "internal"})
    live = tmp_path / "live"
    args = ["--ros-args", "--params-file", str(params)]
    with NodeProcess("fusion_node", *args, domain_id=domain_id) as fusion:
        with _record(domain_id, live, "/odometry/filtered", "/diagnostics") as rec:
            _wait_recording(rec, "/odometry/filtered", "/diagnostics")
            play = NodeProcess(
                "insgps", "play", str(sim_bag), "--rate", RATE, "--wait-for-subscribers",
                "--topics", "/imu/data", "/gps/fix", "--no-progress", domain_id=domain_id,
            )  # fmt: skip
            with play:
                assert play.wait(timeout=120) == 0, play.output()
            played = time.time_ns()  # the recorder's log time is the wall clock
            assert rec.interrupt() == 0, rec.output()
        assert fusion.interrupt() == 0
        log = fusion.stderr
    warnings = [line for line in log.splitlines() if "stamps are" in line]
    assert len(warnings) == 1 and "s from the node clock" in warnings[0] and "WARN" in warnings[0], log
    rows = _diagnostics(live, until_ns=played)  # later, the input has stopped: that is an ERROR
    fusing = [r for r in rows if r[2]["aligned"] == "true"]
    assert fusing, rows[-3:]
    assert all(level < DIAG_ERROR for level, _, _ in fusing), [r[:2] for r in rows[-6:]]
    assert all(float(r[2]["gnss_age_s"]) < 5.0 for r in fusing), [r[2]["gnss_age_s"] for r in fusing]


# ----------------------------------------------------------------------------- command lines

NODE_CASES = {
    # node: (-p overrides, remapped input or output, what it should be on, expected parameter values)
    "fusion_node": (["ins.mode:=internal"], "sub", {"ins.mode": "internal", "gnss.default_sigma_h": 3.5}),
    "ins_node": (["ins.buffer_length:=2.0"], "sub", {"ins.buffer_length": 2.0}),
    "imu_sim_node": (["scenario:=paper_planar"], "pub", {"scenario": "paper_planar", "seed": 7}),
}


def _get_parameters(ls: Listener, node: str, names: list[str]) -> dict[str, object]:
    client = ls._call(lambda: ls.node.create_client(GetParameters, f"{node}/get_parameters"))
    assert client.wait_for_service(timeout_sec=30.0), f"no parameter service of {node}"
    future = ls._call(lambda: client.call_async(GetParameters.Request(names=names)))
    deadline = time.monotonic() + 30.0
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.05)
    values = future.result().values
    assert len(values) == len(names), (names, values)
    out = {}
    for name, v in zip(names, values, strict=True):
        out[name] = {1: v.bool_value, 2: v.integer_value, 3: v.double_value, 4: v.string_value}.get(v.type)
    return out


@pytest.mark.parametrize("node", sorted(NODE_CASES))
def test_a_node_takes_params_file_p_remaps_and_namespace(domain_id, tmp_path, node):
    overrides, side, expected = NODE_CASES[node]
    params = tmp_path / "p.yaml"
    params.write_text(
        yaml.safe_dump({"/**": {"ros__parameters": {"gnss.default_sigma_h": 3.5}}})
        if node == "fusion_node"
        else yaml.safe_dump({"/**": {"ros__parameters": {"seed": 7} if node == "imu_sim_node" else {}}})
    )
    args = ["--ros-args", "--params-file", str(params), "-r", "__ns:=/boat", "-r", "/imu/data:=/sensors/imu"]
    for o in overrides:
        args += ["-p", o]
    with Listener(domain_id) as ls, NodeProcess(node, *args, domain_id=domain_id) as proc:
        found = ls.wait_for_graph("/sensors/imu", node=node, kind=side, timeout=60)
        assert found and found[0].node_namespace == "/boat", (found, proc.output())
        assert _get_parameters(ls, f"/boat/{node}", list(expected)) == expected
        assert proc.interrupt() == 0, proc.output()
        _no_traceback(proc)


BAD = [
    ("fusion_node", ["-p", "gnss.default_sigma_h:=-1.0"], "gnss.default_sigma_h"),
    ("fusion_node", ["-p", "imu.grde:=consumer"], "imu.grde"),
    ("ins_node", ["-p", "ins.buffer_length:=-2.0"], "ins.buffer_length"),
    ("imu_sim_node", ["-p", "scenario:=nope"], "scenario"),
    ("gps_sim_node", ["-p", "scenario:=nope"], "scenario"),
]


@pytest.mark.parametrize(("node", "args", "key"), BAD, ids=[f"{n}-{k}" for n, _, k in BAD])
def test_a_bad_parameter_is_one_line_and_status_2(domain_id, node, args, key):
    with NodeProcess(node, "--ros-args", *args, domain_id=domain_id) as proc:
        assert proc.wait(timeout=60) == 2, proc.output()
        errors = [line for line in proc.output().splitlines() if "ERROR" in line or "rror" in line]
        assert len(errors) == 1 and key in errors[0], proc.output()
        _no_traceback(proc)


@pytest.mark.parametrize("node", ["fusion_node", "ins_node", "gps_sim_node", "bringup"])
def test_ctrl_c_ends_a_node_with_status_0_and_no_traceback(domain_id, node):
    started = {"fusion_node": "ins.mode", "ins_node": "waiting", "gps_sim_node": "GNSS epochs"}
    args = {
        "bringup": ["--scenario", "paper_planar"],
        "gps_sim_node": ["--ros-args", "-p", "scenario:=paper_planar"],
    }.get(node, [])
    with NodeProcess(node, *args, domain_id=domain_id) as proc:
        assert proc.wait_for_text(started.get(node, "started"), timeout=60), proc.output()
        assert proc.interrupt() == 0, proc.output()
        _no_traceback(proc)
