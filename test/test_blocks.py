"""The block paths of the offline host (issue 12) against the per-message ones, and ``output.rate``.

The replay decodes IMU records in blocks, integrates the samples between GNSS
messages in one call, shares one mechanisation between the INS and the fusion
and writes its IMU-rate outputs from CDR templates: each piece gives what the
per-sample code gives (bit-identical where the arithmetic is the same), and the
whole replay what the message-at-a-time graph gives.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from insgps_ros import replay as replay_mod
from insgps_ros.bag import BagReader, BagWriter
from insgps_ros.graph import cdr
from insgps_ros.graph import msgs as m
from insgps_ros.graph import types as tp
from insgps_ros.graph.blocks import (
    BLOCK_DECODE,
    Encoder,
    FixTemplate,
    OdomTemplate,
    fused_arrays,
    imu_block_from_cdr,
    imu_samples_from_cdr,
    nav_arrays,
)
from insgps_ros.graph.frames import MapFrame, nav_to_odom
from insgps_ros.graph.ins import InsComponent
from insgps_ros.graph.outputs import FusedRun, FusedState, InsRun
from insgps_ros.nav import strapdown
from insgps_ros.nav.earth import geodetic_to_ecef
from insgps_ros.nav.rotation import euler_to_dcm
from insgps_ros.nav.strapdown import NavState, integrate, mechanise
from insgps_ros.replay import SIM_PARAMS_FILE, Loop, replay_bag

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import bench  # noqa: E402

RNG = np.random.default_rng(12)


def _state(t: float = 0.0) -> NavState:
    r = np.array(geodetic_to_ecef(1.04, 0.18, 12.0))
    return NavState(t, r, np.array([3.0, -1.0, 0.2]), euler_to_dcm(0.1, -0.2, 2.5))


def _samples(n: int, t0: float = 0.0, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = t0 + dt * np.arange(1, n + 1)
    f = RNG.normal(0.0, 0.5, (n, 3)) + np.array([0.0, 0.0, 9.81])
    w = RNG.normal(0.0, 0.05, (n, 3))
    return t, f, w


def test_integrate_is_mechanise_step_by_step():
    """A short block is stepped in floats, bit-identical to :func:`mechanise`."""
    s0 = _state()
    t, f, w = _samples(strapdown.BLOCK_INTEGRATE - 1)
    r, v, C = integrate(s0, t, f, w)
    s = s0
    for k in range(len(t)):
        s = mechanise(s, f[k], w[k], t[k])
        assert np.array_equal(r[k], s.r_e) and np.array_equal(v[k], s.v_e) and np.array_equal(C[k], s.C_b_e)


@pytest.mark.parametrize("n", [strapdown.BLOCK_INTEGRATE, 300, strapdown.BLOCK_MAX + 77])
def test_integrate_as_a_block_is_mechanise_to_rounding(n):
    """A long block (numpy: scan, Coriolis in closed form, gravity passes; pieces past BLOCK_MAX),
    stamps with jitter and turning fast: the step by step solution to rounding."""
    s0 = _state()
    t, f, w = _samples(n)
    t = t + RNG.uniform(-2e-3, 2e-3, n)  # (intervals of 6 to 14 ms)
    w[:, 2] += 0.5  # (30 deg/s of yaw rate: large attitude increments)
    r, v, C = integrate(s0, t, f, w)
    s = s0
    for k in range(n):
        s = mechanise(s, f[k], w[k], t[k])
    assert np.abs(r[-1] - s.r_e).max() < 1e-8 and np.abs(v[-1] - s.v_e).max() < 1e-10  # m, m/s
    assert np.abs(C[-1] - s.C_b_e).max() < 1e-13
    assert np.linalg.norm(r[-1] - s0.r_e) > 0.5 * n * 0.01 * 3.0  # (it moved: ~3 m/s)


def test_ins_step_block_equals_step():
    t, f, w = _samples(400)
    samples = [tp.ImuSample(float(tk), fk, wk) for tk, fk, wk in zip(t, f, w, strict=True)]
    samples.insert(150, samples[149])  # a duplicate stamp: dropped by both
    for free in (False, True):
        one, block = InsComponent(2.0, free=free), InsComponent(2.0, free=free)
        reset = nav_to_odom(_state(samples[0].t))
        for ins in (one, block):
            ins.on_imu(samples[0])
            ins.on_reset(reset)
        navs = [ins_s for s in samples[1:] if (ins_s := one.step(s)) is not None]
        got = block.step_block(samples[1:])
        assert len(got) == len(navs) == 399
        t, r, v, C, _ = got.arrays()
        assert t == [n.t for n in navs] and not got.states  # the states of one integration: arrays only
        assert [n.t for _, n, _ in got.per_sample()] == [n.t for n in navs]
        # (integrated as a block: the per-sample steps to rounding, test_integrate_as_a_block_...)
        np.testing.assert_allclose(r, [n.r_e for n in navs], rtol=0, atol=1e-8)
        np.testing.assert_allclose(v, [n.v_e for n in navs], rtol=0, atol=1e-10)
        np.testing.assert_allclose(C, [n.C_b_e for n in navs], rtol=0, atol=1e-13)
        assert one.counters.dropped_samples == block.counters.dropped_samples == 1
        if not free:  # the same buffer: corrections inside the block's run re-integrate the same way
            bias = m.ImuSample(samples[250].t, np.full(3, 0.01), np.full(3, 1e-4))
            for ins in (one, block):
                assert ins.on_bias(bias) and ins.on_reset(nav_to_odom(_state(samples[300].t)))
            assert np.array_equal(one.nav.r_e, block.nav.r_e) and np.array_equal(one.nav.v_e, block.nav.v_e)
            for a, b in zip(one._history, block._history, strict=True):  # (block-integrated: to rounding)
                assert a[0] == b[0] and np.allclose(a[3].r_e, b[3].r_e, rtol=0, atol=1e-8)
            old = nav_to_odom(_state(samples[1].t))  # older than the buffer (2 s): stale
            assert not one.on_reset(old) and not block.on_reset(old)
            assert one.counters.stale_corrections == block.counters.stale_corrections == 1


def test_imu_block_decoder_equals_the_message_decoder():
    t, f, w = _samples(50, t0=1.7e9)
    records = [
        cdr.imu_to_cdr(tp.ImuSample(float(tk), fk, wk, None, "imu_link"))
        for tk, fk, wk in zip(t, f, w, strict=True)
    ]
    ns, fb, wb, frame = imu_block_from_cdr(records)
    for k, rec in enumerate(records):
        s = cdr.imu_from_cdr(rec)
        assert tp.t_to_ns(s.t) == ns[k] and frame == s.frame_id == "imu_link"
        assert np.array_equal(fb[k], s.f_ib_b) and np.array_equal(wb[k], s.w_ib_b)
    other = cdr.imu_to_cdr(tp.ImuSample(1.0, f[0], w[0], None, "imu_lonk"))
    assert imu_block_from_cdr([records[0], other]) is None  # two frame ids: per message
    oriented = cdr.imu_to_cdr(tp.ImuSample(1.0, f[0], w[0], np.array([0.0, 0.0, 0.0, 1.0]), "imu_link"))
    assert imu_block_from_cdr([records[0], oriented]) is None


@pytest.mark.parametrize("n", [1, BLOCK_DECODE - 1, BLOCK_DECODE, 50])
def test_imu_samples_from_cdr_are_the_message_decoders_samples(n):
    """A few records one by one, many as a block: the same samples either way."""
    t, f, w = _samples(n, t0=1.7e9)
    records = [
        cdr.imu_to_cdr(tp.ImuSample(float(tk), fk, wk, None, "imu_link"))
        for tk, fk, wk in zip(t, f, w, strict=True)
    ]
    got = imu_samples_from_cdr(records)
    want = [cdr.imu_from_cdr(r) for r in records]
    assert len(got) == n
    for a, b in zip(got, want, strict=True):
        assert tp.t_to_ns(a.t) == tp.t_to_ns(b.t) and a.frame_id == b.frame_id == "imu_link"
        assert np.array_equal(a.f_ib_b, b.f_ib_b) and np.array_equal(a.w_ib_b, b.w_ib_b)


def test_templates_and_arrays_equal_the_message_encoders():
    frame = MapFrame.at(1.04, 0.18, 5.0)
    states = []
    for k in range(20):
        nav = _state(1.7e9 + 0.01 * k + 0.000000123)
        A = RNG.standard_normal((9, 9))
        states.append(FusedState(nav, RNG.standard_normal(3), A @ A.T, 1e-3, frame, 5, "base_link", "map"))
    odom, fix = fused_arrays(states)
    ns = np.array([tp.t_to_ns(s.t) for s in states])
    odom_rows = OdomTemplate("map", "base_link").encode(ns, odom)
    fix_rows = FixTemplate("base_link", tp.STATUS_FIX, 5).encode(ns, fix)
    for k, s in enumerate(states):
        ref_o, ref_f = s.odom(), s.fix()
        got_o, got_f = cdr.odom_from_cdr(odom_rows[k].tobytes()), cdr.fix_from_cdr(fix_rows[k].tobytes())
        assert len(odom_rows[k]) == len(cdr.odom_to_cdr(ref_o))
        assert len(fix_rows[k]) == len(cdr.fix_to_cdr(ref_f))
        assert tp.t_to_ns(got_o.t) == tp.t_to_ns(ref_o.t) and got_o.frame_id == "map"
        for name in ("position", "orientation_xyzw", "linear", "angular", "pose_cov", "twist_cov"):
            np.testing.assert_allclose(getattr(got_o, name), getattr(ref_o, name), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose([got_f.lat_rad, got_f.lon_rad], [ref_f.lat_rad, ref_f.lon_rad], atol=1e-15)
        assert abs(got_f.alt_m - ref_f.alt_m) < 1e-6 and got_f.service == 5 and got_f.status == tp.STATUS_FIX
        np.testing.assert_allclose(got_f.cov_enu, ref_f.cov_enu, rtol=1e-12, atol=1e-12)
    ins = nav_arrays([s.nav for s in states], np.array([s.w_ib_b for s in states]))
    rows = OdomTemplate("earth", "base_link").encode(ns, ins)
    for k, s in enumerate(states):
        a, b = cdr.odom_from_cdr(rows[k].tobytes()), nav_to_odom(s.nav, s.w_ib_b)
        np.testing.assert_allclose(a.position, b.position, rtol=0, atol=0)
        np.testing.assert_allclose(a.linear, b.linear, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(a.orientation_xyzw, b.orientation_xyzw, rtol=0, atol=1e-15)


def test_fused_runs_encode_as_their_states():
    """A FusedRun (the block path's arrays) gives the records of its states, mixed with single states."""
    frame = MapFrame.at(1.04, 0.18, 5.0)
    n = 30
    t = [1.7e9 + 0.01 * k for k in range(1, n + 1)]
    tp.STAMPS.remember_many(np.array([tp.t_to_ns(x) for x in t]))
    navs = [_state(x) for x in t]
    P = [A @ A.T for A in RNG.standard_normal((3, 9, 9))]
    index = np.repeat([0, 1, 2], 10)
    w = RNG.standard_normal((n, 3))
    r, v, C = (np.array([getattr(x, k) for x in navs]) for k in ("r_e", "v_e", "C_b_e"))
    run = FusedRun(t[5:], r[5:], v[5:], C[5:], w[5:], P, index[5:], 1e-3, frame, 5, "base_link", "map")
    singles = [
        FusedState(x, wk, P[k], 1e-3, frame, 5, "base_link", "map")
        for x, wk, k in zip(navs, w, index, strict=True)
    ]
    assert [(s.t, s.P is p.P) for s, p in zip(run.states(), singles[5:], strict=True)] == [
        (x, True) for x in t[5:]
    ]
    enc = Encoder()
    ((ns_a, odom_a, fix_a),) = enc.fused(singles)
    ((ns_b, odom_b, fix_b),) = enc.fused([*singles[:5], run])
    assert np.array_equal(ns_a, ns_b) and np.array_equal(odom_a, odom_b) and np.array_equal(fix_a, fix_b)
    ins = InsRun(t, r, v, C, w)
    assert len(ins) == len(run) + 5 == n


@pytest.mark.parametrize("n", [2000, 5000])
def test_write_block_writes_what_write_cdr_writes(tmp_path, n):
    t, f, w = _samples(n, t0=100.0)
    records = [cdr.imu_to_cdr(tp.ImuSample(float(tk), fk, wk)) for tk, fk, wk in zip(t, f, w, strict=True)]
    ns = [tp.t_to_ns(float(tk)) for tk in t]
    for name, block in (("one", False), ("block", True)):
        with BagWriter(tmp_path / name / "bag") as bw:
            bw.add_topic("/imu/data", tp.MSGTYPE_IMU, "sensor")
            if block:
                rows = np.frombuffer(b"".join(records), np.uint8).reshape(len(records), -1)
                step = 101 if n == 2000 else 700  # 101 at 100 Hz: a chunk spans 1 s (CHUNK_SPAN_NS)
                for a in range(0, len(rows), step):
                    bw.write_block("/imu/data", np.array(ns[a : a + step]), rows[a : a + step])
            else:
                for rec, k in zip(records, ns, strict=True):
                    bw.write_cdr("/imu/data", rec, k)
    a, b = (next((tmp_path / name / "bag").glob("*.mcap")).read_bytes() for name in ("one", "block"))
    if n == 2000:  # chunks close where the messages one by one close them: the very same file
        assert a == b
    else:  # chunks close at the end of a block that spans 1 s: other boundaries, the same messages
        assert a != b
    with BagReader(tmp_path / "block" / "bag") as r:
        got = [(k, bytes(d)) for _, k, d in r.raw_messages()]
    assert got == list(zip(ns, records, strict=True))


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    """20 s of harbour patrol at 100 Hz (aligned after ~6 s), as the benchmark makes its bags."""
    return bench.simulated_bag(tmp_path_factory.mktemp("blocks"), 20.0)


def _topics(out: Path) -> dict[str, list[tuple[int, np.ndarray | bytes]]]:
    got: dict[str, list] = {}
    with BagReader(out) as r:
        types = r.topics()
        for topic, ns, msg in r.messages():
            if types[topic] == tp.MSGTYPE_ODOMETRY:
                o = m.odom_from_msg(msg)
                value = np.r_[o.position, o.linear, o.orientation_xyzw, o.pose_cov.ravel()]
            elif types[topic] == tp.MSGTYPE_NAVSATFIX:
                f = m.fix_from_msg(msg)
                value = np.r_[geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m), np.ravel(f.cov_enu)]
            elif types[topic] == tp.MSGTYPE_IMU:
                i = m.imu_from_msg(msg)
                value = np.r_[i.f_ib_b, i.w_ib_b] * 1e6  # (biases: compared as positions, scaled)
            else:
                value = bytes(msg.__cdr__)
            got.setdefault(topic, []).append((ns, value))
    return got


def _replay_both_ways(bag: Path, out: Path, monkeypatch) -> tuple[dict, dict]:
    """The outputs of the block replay and of the message graph, which agree (:func:`_topics` of each)."""
    replay_bag(bag, out / "blocks", bag / SIM_PARAMS_FILE)
    with monkeypatch.context() as mp:
        mp.setattr(replay_mod, "_blocks", lambda loop: False)  # the graph of a loop with latency/loss
        replay_bag(bag, out / "messages", bag / SIM_PARAMS_FILE, loop=Loop())
    a, b = _topics(out / "blocks"), _topics(out / "messages")
    assert set(a) == set(b) and len(a["/odometry/filtered"]) > 1000
    for topic in a:
        assert [n for n, _ in a[topic]] == [n for n, _ in b[topic]], topic  # same messages, same stamps
        for (_, x), (_, y) in zip(a[topic], b[topic], strict=True):
            if isinstance(x, bytes):
                assert topic == "/diagnostics" or x == y, topic
            else:
                same = np.isnan(x[:3]) & np.isnan(y[:3])  # (NO_FIX input fixes)
                assert np.all(same | (np.abs(x[:3] - y[:3]) < 1e-6)), topic  # positions: rounding only
                np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6, err_msg=topic)
    return a, b


def test_block_replay_equals_the_message_graph(bag, tmp_path, monkeypatch):
    _replay_both_ways(bag, tmp_path, monkeypatch)


def test_block_replay_of_a_looped_bag_equals_the_message_graph(bag, tmp_path, monkeypatch):
    """A recorded ``ros2 bag play --loop``: the stamps jump back. The free INS (which takes its samples
    a write at a time once initialised) is cleared by the loop and initialised again, as per message."""
    looped = tmp_path / "looped"
    with BagReader(bag) as r, BagWriter(looped) as w:
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype, "sensor" if name in ("/imu/data", "/gps/fix") else "reliable")
        messages = list(r.messages())
        period = messages[-1][1] - messages[0][1] + 10_000_000
        for k in range(2):  # (the same header stamps again, logged after the first pass)
            for topic, ns, msg in messages:
                w.write(topic, msg, ns + k * period)
    shutil.copy(bag / SIM_PARAMS_FILE, looped / SIM_PARAMS_FILE)
    a, _ = _replay_both_ways(looped, tmp_path, monkeypatch)
    free = [ns for ns, _ in a["/ins_free/odom"]]  # (stamps: the passes' states interleave in the output)
    assert len(free) > 2000 and len(set(free)) == len(free) // 2  # both passes: a free-INS state per stamp


def test_output_rate_decimates_the_fused_outputs(bag, tmp_path):
    params = tmp_path / "p.yaml"
    text = (bag / SIM_PARAMS_FILE).read_text()
    params.write_text(text.replace("ros__parameters:", "ros__parameters:\n    output.rate: 10.0", 1))
    replay_bag(bag, tmp_path / "full", bag / SIM_PARAMS_FILE)
    s = replay_bag(bag, tmp_path / "dec", params)
    full, dec = _topics(tmp_path / "full"), _topics(tmp_path / "dec")
    for topic in ("/odometry/filtered", "/gps/filtered"):
        stamps = np.array([n for n, _ in dec[topic]]) / 1e9
        assert np.allclose(np.diff(stamps), 0.1, atol=1e-6), topic  # 10 Hz of the 100 Hz samples
        ref = dict(full[topic])
        for n, value in dec[topic]:
            np.testing.assert_array_equal(value, ref[n])  # the full-rate output at those stamps
    assert (
        s.written["/odometry/filtered"]
        == len(dec["/odometry/filtered"])
        < len(full["/odometry/filtered"]) / 9
    )
    assert len(dec["/ins/odom"]) == len(full["/ins/odom"])  # the INS's own outputs are not decimated
    bad = tmp_path / "bad.yaml"
    bad.write_text(params.read_text().replace("output.rate: 10.0", "output.rate: -1.0"))
    with pytest.raises(ValueError, match=r"output\.rate"):
        replay_bag(bag, tmp_path / "bad", bad)


def test_record_blocks_are_the_raw_messages(bag, tmp_path):
    """The chunk reader (and its fallback) yields the messages of ``raw_messages``, in the same order."""
    from insgps_ros.bag.blocks import grouped_blocks

    def flat(blocks):
        return [(b.topics[b.topic[i]], int(b.ns[i]), b.record(i)) for b in blocks for i in range(len(b))]

    with BagReader(bag) as r:
        want = [(t, k, bytes(d)) for t, k, d in r.raw_messages()]
        assert flat(r.record_blocks()) == want
        assert flat(grouped_blocks(r.raw_messages(), 333)) == want
        only = [x for x in want if x[0] == "/gps/fix"]
        assert flat(r.record_blocks(["/gps/fix"])) == only
        block = next(iter(r.record_blocks()))
        imu = np.flatnonzero(block.topic == block.topics.index("/imu/data"))
        rows = block.rows(imu)
        assert rows is not None and [bytes(x) for x in rows] == [block.record(i) for i in imu]
    # A bag whose chunks overlap in time is read by rosbags' merge (the fallback), in its order.
    out = tmp_path / "overlap"
    with BagWriter(out) as w:
        w.add_topic("/a", tp.MSGTYPE_IMU, "sensor")
        rec = cdr.imu_to_cdr(tp.ImuSample(1.0, np.zeros(3), np.zeros(3)))
        big = 4000  # > 1 MiB of records: a chunk per call, the second one's stamps between the first's
        rows = np.frombuffer(rec * big, np.uint8).reshape(big, -1)
        w.write_block("/a", np.arange(big) * 2, rows)
        w.write_block("/a", np.arange(big) * 2 + 1, rows)
    with BagReader(out) as r:
        assert r.message_count() == 2 * big
        assert _chunks_overlap(r)
        assert flat(r.record_blocks()) == [(t, k, bytes(d)) for t, k, d in r.raw_messages()]


def _chunks_overlap(r: BagReader) -> bool:
    """True if the bag's chunks overlap in time (the chunk reader then leaves it to rosbags)."""
    from insgps_ros.bag.blocks import single_mcap

    return single_mcap(r.messages().reader) is None


def test_gate_check_run_accepts_what_check_accepts():
    """ImuGate.check_run takes the leading samples check() passes plainly, with the same gate state after."""
    from insgps_ros.graph.inputs import OK, ImuGate

    rng = np.random.default_rng(3)
    t = np.cumsum(rng.choice([0.01, 0.01, 0.01, 0.02, 0.0, 0.7, -0.005], 400))
    finite = rng.random(400) > 0.02
    a, b = ImuGate(), ImuGate()
    i = 0
    while i < len(t):
        k = a.check_run(t[i:], finite[i:])
        for j in range(i, i + k):  # the same samples, one by one
            gaps = b.gaps
            sample = tp.ImuSample(float(t[j]), np.zeros(3) if finite[j] else np.full(3, np.nan), np.zeros(3))
            assert b.check(sample) == OK and b.gaps == gaps
        assert (a.last_t, a.interval, a.missing, a.gaps) == (b.last_t, b.interval, b.missing, b.gaps)
        i += k
        if i < len(t):  # the one it left: check() for both
            s = tp.ImuSample(float(t[i]), np.zeros(3) if finite[i] else np.full(3, np.nan), np.zeros(3))
            assert a.check(s) == b.check(s)
            i += 1
    assert a.counts == b.counts and a.gaps > 0 and a.counts["duplicate"] > 0
