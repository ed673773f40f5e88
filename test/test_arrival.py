"""What live transport does to the inputs, without ROS: arrival order, late fixes, lost samples, stamps.

DDS gives no order between two topics, so a fix may reach the fusion before
or after the IMU sample of its stamp, or a few samples late; a best-effort
queue may lose samples; float seconds cannot hold a Unix-time stamp to the
nanosecond. The component must give the offline result in every case.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from insgps_ros.bag import BagReader
from insgps_ros.graph.cdr import imu_from_cdr, imu_to_cdr
from insgps_ros.graph.fusion import FusionComponent
from insgps_ros.graph.inputs import ImuGate, StampSkew
from insgps_ros.graph.ins import InsComponent
from insgps_ros.graph.msgs import fix_from_msg, imu_from_msg, velocity_from_msg
from insgps_ros.graph.params import FUSION, INS, load_params
from insgps_ros.graph.types import DIAG_ERROR, STAMPS, ImuSample, ns_to_t, t_to_ns
from insgps_ros.replay import SIM_PARAMS_FILE, simulate_bag
from insgps_ros.sim.scenario import GNSS_VELOCITY_TOPIC

#: Message kind of each bag topic and its decoder.
KINDS = {
    "/imu/data": ("imu", imu_from_msg),
    "/gps/fix": ("fix", fix_from_msg),
    GNSS_VELOCITY_TOPIC: ("vel", velocity_from_msg),
}


def _messages(bag: Path) -> list:
    """A bag's IMU samples, fixes and GNSS velocities in log order (IMU first at equal stamps)."""
    with BagReader(bag) as r:
        topics = [t for t in KINDS if t in r.topics()]
        return [(KINDS[topic][0], KINDS[topic][1](m)) for topic, _, m in r.messages(topics)]


@pytest.fixture(scope="module")
def planar(tmp_path_factory) -> tuple[list, Path]:
    """30 s of paper_planar: its messages in log order (IMU first at equal stamps) and its parameters."""
    bag = simulate_bag("paper_planar", tmp_path_factory.mktemp("arrival") / "bag", seed=1, duration=30.0)
    return _messages(bag), bag / SIM_PARAMS_FILE


@pytest.fixture(scope="module")
def planar_velocity(tmp_path_factory) -> tuple[list, Path]:
    """The same with the receiver's velocities (0.1 m/s, ``/gps/vel`` after each valid fix)."""
    path = tmp_path_factory.mktemp("arrival_velocity") / "planar_velocity.yaml"
    path.write_text("base: paper_planar\nduration: 30.0\ngnss: {velocity_sigma: 0.1}\n")
    bag = simulate_bag(path, path.parent / "bag", seed=1)
    return _messages(bag), bag / SIM_PARAMS_FILE


def _delayed(msgs: list, delay: int) -> list:
    """The messages with every fix (and velocity) ``delay`` IMU samples late (-1: before the IMU
    sample of its stamp; a velocity then also before its epoch's fix)."""
    out: list = []
    late: list = []  # [samples still to come, message]
    for kind, m in msgs:
        if kind != "imu" and delay < 0:
            i = next((j for j in range(len(out) - 1, -1, -1) if out[j][1].t < m.t - 1e-6), -1)
            out.insert(i + 1, (kind, m))
        elif kind != "imu":
            late.append([delay, (kind, m)])
        else:
            out.append((kind, m))
            for item in late:
                item[0] -= 1
        while late and late[0][0] <= 0:
            out.append(late.pop(0)[1])
    return out


def _run(msgs: list, params: Path, mode: str, ins_first: bool = False) -> dict[int, np.ndarray]:
    """Fused position per IMU sample index, the graph wired as the live one (external: INS component).

    ``ins_first``: the INS gets each IMU sample and its state reaches the fusion before the fusion's
    own copy of the sample does (they subscribe to the same topic in two processes).
    """
    values = load_params(params, FUSION)
    values["ins.mode"] = mode
    fusion = FusionComponent(values)
    ins = InsComponent.from_params(load_params(params, INS), free=False) if mode == "external" else None
    out: dict[int, np.ndarray] = {}

    def emit(o) -> None:
        for odom in o.odom:
            out[round(odom.t * 100)] = odom.position
        if ins is not None:
            for reset, bias in zip(o.reset, o.bias, strict=True):
                ins.on_bias(bias)
                ins.on_reset(reset)

    for kind, m in msgs:
        if kind == "fix":
            emit(fusion.on_fix(m))
            continue
        if kind == "vel":
            emit(fusion.on_velocity(m))
            continue
        odom = ins.on_imu(m) if ins is not None else None
        if ins_first and odom is not None:
            emit(fusion.on_ins_odom(odom))
        emit(fusion.on_imu(m))
        if not ins_first and odom is not None:
            emit(fusion.on_ins_odom(odom))
    return out


@pytest.mark.parametrize("mode", ["internal", "external"])
def test_a_fix_before_or_after_the_imu_sample_of_its_stamp_gives_the_same_output(planar, mode):
    msgs, params = planar
    imu_first = _run(msgs, params, mode)
    fix_first = _run(_delayed(msgs, -1), params, mode)
    assert imu_first.keys() == fix_first.keys() and len(imu_first) > 2500
    diff = max(float(np.linalg.norm(imu_first[k] - fix_first[k])) for k in imu_first)
    assert diff == 0.0


@pytest.mark.parametrize("mode", ["internal", "external"])
def test_a_velocity_before_its_imu_sample_its_ins_state_or_its_fix_gives_the_same_output(
    planar_velocity, mode
):
    """Each epoch's velocity is fused at the state of its stamp and after that epoch's fix, in any order."""
    msgs, params = planar_velocity
    in_order = _run(msgs, params, mode)
    for got in (_run(_delayed(msgs, -1), params, mode), _run(msgs, params, mode, ins_first=True)):
        assert got.keys() == in_order.keys() and len(got) > 2500
        assert max(float(np.linalg.norm(in_order[k] - got[k])) for k in in_order) == 0.0
    positions_only = _run([m for m in msgs if m[0] != "vel"], params, mode)
    assert max(float(np.linalg.norm(in_order[k] - positions_only[k])) for k in in_order) > 0.1


def test_an_ins_state_before_its_imu_sample_waits_for_it(planar):
    msgs, params = planar
    fusion_first = _run(msgs, params, "external")
    ins_first = _run(msgs, params, "external", ins_first=True)
    assert fusion_first.keys() == ins_first.keys()
    assert max(float(np.linalg.norm(fusion_first[k] - ins_first[k])) for k in fusion_first) == 0.0


@pytest.mark.parametrize("mode", ["internal", "external"])
def test_a_late_fix_is_fused_at_its_epoch(planar, mode):
    """Three samples late: only the outputs in between differ (published before the fix could be fused)."""
    msgs, params = planar
    on_time = _run(msgs, params, mode)
    late = _run(_delayed(msgs, 3), params, mode)
    assert on_time.keys() == late.keys()
    k = np.array(sorted(on_time))
    d = np.array([np.linalg.norm(on_time[i] - late[i]) for i in k])
    between = (k % 100 >= 1) & (k % 100 <= 3)  # fixes at whole seconds, fused 3 samples later
    assert np.max(d[~between]) < 0.02, np.max(d[~between])
    assert np.median(d) < 0.01  # the update used the covariance three samples later


def test_missing_imu_samples_are_counted_from_the_stamps():
    gate = ImuGate()
    rng = np.random.default_rng(0)
    t, kept = 0.0, 0
    lost = 0
    for k in range(2000):
        t = k * 0.005 + rng.normal(0.0, 2e-4)  # 200 Hz with driver jitter
        if (500 <= k < 600 and k % 3 == 0) or 1200 <= k < 1231:
            lost += 1
            continue
        assert gate.check(ImuSample(t, np.zeros(3), np.zeros(3))) == "ok"
        kept += 1
    assert gate.missing == lost
    assert gate.interval == pytest.approx(0.005, rel=0.02)
    # A rate that halves for good is taken as the new rate after a few intervals.
    before = gate.missing
    for k in range(100):
        gate.check(ImuSample(t + 0.01 * (k + 1), np.zeros(3), np.zeros(3)))
    assert gate.missing - before == 20
    assert gate.interval == pytest.approx(0.01, rel=0.02)


def test_lost_samples_show_in_the_diagnostics(planar):
    msgs, params = planar
    values = load_params(params, FUSION)
    values["ins.mode"] = "internal"
    fusion = FusionComponent(values)
    drop = {k for k in range(1000, 1400) if k % 4 == 0}
    reports = []
    imu_k = 0
    for kind, m in msgs:
        if kind == "imu":
            imu_k += 1
            if imu_k in drop:
                continue
            out = fusion.on_imu(m)
        else:
            out = fusion.on_fix(m)
        reports += [s for _, statuses in out.diagnostics for s in statuses]
    assert reports[-1].values["imu_samples_missing"] == str(len(drop))
    warned = [s for s in reports if "IMU samples missing" in s.message]
    assert warned and all(s.level == 1 for s in warned)
    assert reports[-1].level == 0  # and back to OK once the loss has been reported


def test_the_first_ins_state_after_alignment_is_awaited_for_ins_timeout(planar):
    """External INS: its first /ins/odom can only follow the reset sent at alignment (a round trip).

    The live timer's check before it arrives (``ins_silence`` None) is no ERROR for ``ins.timeout``
    of sensor time after the alignment; after that, with still nothing, it names the missing node.
    """
    msgs, params = planar
    values = load_params(params, FUSION)
    values["ins.mode"] = "external"
    fusion = FusionComponent(values)
    aligned_at = None
    levels: list[tuple[float, int, str]] = []
    for kind, m in msgs:
        fusion.on_fix(m) if kind == "fix" else fusion.on_imu(m)
        if kind == "imu" and fusion.aligned:
            aligned_at = m.t if aligned_at is None else aligned_at
            if round(m.t * 100) % 50 == 0:
                (_, statuses), *_ = fusion.check_inputs(m.t, 0.0, None).diagnostics
                levels.append((m.t - aligned_at, statuses[0].level, statuses[0].message))
    timeout = float(values["ins.timeout"])
    assert aligned_at is not None and levels[-1][0] > timeout + 1.0
    assert all(level < DIAG_ERROR for since, level, _ in levels if since <= timeout), levels
    late = [(level, message) for since, level, message in levels if since > timeout + 0.05]
    assert late and all(level == DIAG_ERROR and "no /ins/odom received" in message for level, message in late)


def test_stamps_survive_float_seconds_to_the_nanosecond():
    ns = 1_797_365_701_123_456_789  # Unix time in 2026: a float step is 238 ns here
    sample = imu_from_cdr(_cdr_at(ns))
    assert round(sample.t * 1e9) != ns  # arithmetic alone misses it by tens of ns...
    assert t_to_ns(sample.t) == ns  # ...the stamp book does not
    assert ns_to_t(ns) == sample.t
    assert STAMPS.get(sample.t) == ns
    assert t_to_ns(12.5) == 12_500_000_000  # times no message carried are rounded
    with pytest.raises(ValueError):
        t_to_ns(math.nan)


def _cdr_at(ns: int) -> bytes:
    data = bytearray(imu_to_cdr(ImuSample(0.0, np.zeros(3), np.zeros(3), None, "imu_link")))
    sec, nanosec = divmod(ns, 1_000_000_000)
    data[4:12] = sec.to_bytes(4, "little") + nanosec.to_bytes(4, "little")
    return bytes(data)


def test_a_stamp_far_from_the_clock_is_reported_once():
    skew = StampSkew()
    assert skew.check("/imu/data", 100.0, 102.0) is None
    line = skew.check("/imu/data", 10.0, 1.8e9)
    assert line is not None and "/imu/data" in line and "--clock" in line
    assert skew.check("/imu/data", 10.0, 1.8e9) is None


def _transport(msgs: list, params: Path, seed: int, max_latency: float) -> tuple[dict, FusionComponent]:
    """The external-mode graph with random transport latencies (FIFO per topic), as DDS gives them.

    Every link (IMU -> INS, IMU -> fusion, fix -> fusion, /ins/odom -> fusion, corrections -> INS)
    delays each message by a random time up to ``max_latency`` s of stamp time, keeping the order
    within a link. Returns the fused positions per sample index and the fusion.
    """
    import heapq

    rng = np.random.default_rng(seed)
    values = load_params(params, FUSION)
    values["ins.mode"] = "external"
    fusion = FusionComponent(values)
    ins = InsComponent.from_params(load_params(params, INS), free=False)
    queue: list = []  # (delivery time, sequence, link, message)
    last: dict[str, float] = {}
    seq = [0]
    out: dict[int, np.ndarray] = {}

    def send(link: str, t: float, msg: object) -> None:
        due = max(t + rng.uniform(0.0, max_latency), last.get(link, -np.inf))  # FIFO per link
        last[link] = due
        seq[0] += 1
        heapq.heappush(queue, (due, seq[0], link, msg))

    def emit(o) -> None:
        for odom in o.odom:
            out[round(odom.t * 100)] = odom.position
        for reset, bias in zip(o.reset, o.bias, strict=True):
            send("correction", reset.t, (reset, bias))

    def deliver_until(t: float) -> None:
        while queue and queue[0][0] <= t:
            _, _, link, msg = heapq.heappop(queue)
            if link == "imu->ins":
                odom = ins.on_imu(msg)
                if odom is not None:
                    send("odom", msg.t, odom)
            elif link == "imu->fusion":
                emit(fusion.on_imu(msg))
            elif link == "fix":
                emit(fusion.on_fix(msg))
            elif link == "odom":
                emit(fusion.on_ins_odom(msg))
            else:
                ins.on_bias(msg[1])
                ins.on_reset(msg[0])

    for kind, m in msgs:
        deliver_until(m.t)
        if kind == "imu":
            send("imu->ins", m.t, m)
            send("imu->fusion", m.t, m)
        else:
            send("fix", m.t, m)
    deliver_until(np.inf)
    return out, fusion


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_transport_latencies_leave_the_closed_loop_exact(planar, seed):
    """Up to 30 ms on every link, in any interleaving: no correction taken for lost, outputs as offline."""
    msgs, params = planar
    offline = _run(msgs, params, "external")
    live, fusion = _transport(msgs, params, seed, max_latency=0.03)
    assert fusion.counters.corrections_lost == 0
    assert offline.keys() == live.keys()
    k = np.array(sorted(offline))
    d = np.array([np.linalg.norm(offline[i] - live[i]) for i in k])
    assert np.median(d) < 0.01 and np.mean(d > 0.05) < 0.05, (np.median(d), np.mean(d > 0.05))
