"""Hostile input without ROS (issue 19): no byte string and no field value ends navigation or poisons it.

Property-based (Hypothesis): every CDR decoder takes arbitrary bytes and mutated
records and either decodes or raises :class:`~insgps_ros.graph.cdr.DecodeError`;
every component input takes arbitrary field values (NaN, inf, 1e300, negative
variances, zero quaternions, huge stamps) and no exception escapes, no state or
output is not finite. ``make test`` runs a short profile; ``make fuzz`` sets
``HYPOTHESIS_PROFILE=fuzz`` for many more examples. Besides, one test per defect the
issue measured on main (each fails there).
"""

from __future__ import annotations

import copy
import math
import os
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from insgps_ros.bag import BagReader, BagWriter
from insgps_ros.graph import cdr
from insgps_ros.graph.blocks import imu_samples_from_cdr
from insgps_ros.graph.fusion import FusionComponent
from insgps_ros.graph.inputs import ImuGate
from insgps_ros.graph.ins import InsComponent
from insgps_ros.graph.msgs import fix_from_msg, imu_from_msg
from insgps_ros.graph.outputs import FusedRun, FusionOutput
from insgps_ros.graph.params import FUSION, INS, ParameterError, check_value, load_params
from insgps_ros.graph.plausibility import Limits, Throttle
from insgps_ros.graph.types import (
    COVARIANCE_TYPE_KNOWN,
    GnssFix,
    GnssVelocity,
    ImuSample,
    Odom,
    PoseStamped,
)
from insgps_ros.nav.ekf import ErrorStateEKF
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag

settings.register_profile(
    "default", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("fuzz", max_examples=3000, deadline=None, suppress_health_check=list(HealthCheck))
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

#: Floats a hostile peer sends: anything, with the absurd ones often.
ABSURD = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, -1.0, 1e-300, 1e6, -1e6]),
    st.floats(allow_nan=True, allow_infinity=True),
)


def vec(n: int) -> st.SearchStrategy:
    return st.lists(ABSURD, min_size=n, max_size=n).map(lambda v: np.array(v, float))


# ----------------------------------------------------------------------------------------- data


@pytest.fixture(scope="module")
def planar(tmp_path_factory) -> tuple[Path, list]:
    """20 s of paper_planar: the bag and its IMU samples and fixes in log order."""
    bag = simulate_bag("paper_planar", tmp_path_factory.mktemp("hostile") / "bag", seed=3, duration=20.0)
    with BagReader(bag) as r:
        msgs = [
            ("imu", imu_from_msg(m)) if topic == "/imu/data" else ("fix", fix_from_msg(m))
            for topic, _, m in r.messages(["/imu/data", "/gps/fix"])
        ]
    return bag, msgs


def _values(bag: Path, node: str = FUSION, **over: object) -> dict:
    values = load_params(bag / SIM_PARAMS_FILE, node)
    values.update({"ins.mode": "internal", "imu_topic": "/imu/data", "gnss_topic": "/gps/fix"}, **over)
    return values


def _feed(fusion: FusionComponent, msgs: list, out: FusionOutput | None = None) -> FusionOutput:
    out = out if out is not None else FusionOutput()
    for kind, m in msgs:
        out.extend(fusion.on_imu(m) if kind == "imu" else fusion.on_fix(m))
    return out


def _positions(out: FusionOutput) -> dict[float, np.ndarray]:
    d: dict[float, np.ndarray] = {}
    for f in out.fused:
        if isinstance(f, FusedRun):
            d.update(zip(f.t, f.r_e, strict=True))
        else:
            d[f.nav.t] = f.nav.r_e
    return d


def _all_finite(out: FusionOutput) -> bool:
    """Every number the host would publish is finite."""
    for f in out.fused:
        states = f.states() if isinstance(f, FusedRun) else [f]
        for s in states:
            if not (np.isfinite(s.nav.r_e).all() and np.isfinite(s.nav.v_e).all()
                    and np.isfinite(s.nav.C_b_e).all() and np.isfinite(s.P).all()):  # fmt: skip
                return False
    for o in [*out.reset, *out.gps_odom]:
        if not (np.isfinite(o.position).all() and np.isfinite(o.orientation_xyzw).all()):
            return False
    for b in [*out.bias, *out.scale]:
        if not (np.isfinite(b.f_ib_b).all() and np.isfinite(b.w_ib_b).all()):
            return False
    return all(math.isfinite(d.lat_rad) and math.isfinite(d.alt_m) for d in out.datum)


def _state_finite(fusion: FusionComponent) -> bool:
    if fusion.nav is None or fusion.ekf is None:
        return True
    n = fusion.nav
    return bool(np.isfinite(n.r_e).all() and np.isfinite(n.v_e).all() and np.isfinite(fusion.ekf.P).all())


@pytest.fixture(scope="module")
def aligned(planar) -> tuple[FusionComponent, list, dict[float, np.ndarray]]:
    """A fusion aligned and fusing 10 s into the bag, the messages after that, and the clean outputs."""
    bag, msgs = planar
    split = next(i for i, (k, m) in enumerate(msgs) if m.t >= 10.0)
    fusion = FusionComponent(_values(bag))
    _feed(fusion, msgs[:split])
    assert fusion.aligned and fusion.counters.fixes_accepted > 3
    clean = copy.deepcopy(fusion)
    ref = _positions(_feed(clean, msgs[split:]))
    return fusion, msgs[split:], ref


def _deviation(out: FusionOutput, ref: dict[float, np.ndarray]) -> float:
    got = _positions(out)
    common = [t for t in got if t in ref]
    assert len(common) >= 0.98 * len(ref), f"{len(common)} of {len(ref)} outputs"
    return max(float(np.linalg.norm(got[t] - ref[t])) for t in common)


def _with(
    aligned, kind: str, hostile, at: int = 50, end: int | None = None
) -> tuple[FusionComponent, FusionOutput]:
    """The aligned fusion fed the rest (to ``end``), ``hostile`` at ``at`` (imu, fix, vel, pose, odom)."""
    fusion, rest, _ = aligned
    f = copy.deepcopy(fusion)
    out = _feed(f, rest[:at])
    call = {
        "imu": f.on_imu,
        "fix": f.on_fix,
        "vel": f.on_velocity,
        "pose": f.on_set_pose,
        "odom": f.on_ins_odom,
    }[kind]
    for h in hostile if isinstance(hostile, list) else [hostile]:
        out.extend(call(h))
    _feed(f, rest[at:end], out)
    return f, out


#: Messages after a property test's hostile input (2.5 s: IMU samples and two fixes).
TAIL = 300


def _imu_like(aligned, at: int = 50, **change) -> ImuSample:
    s = aligned[1][at - 1][1]
    s = s if isinstance(s, ImuSample) else aligned[1][at - 2][1]
    fields = {
        "t": s.t + 0.005,
        "f_ib_b": s.f_ib_b.copy(),
        "w_ib_b": s.w_ib_b.copy(),
        "orientation_xyzw": None,
    }
    fields.update(change)
    return ImuSample(**fields)


# --------------------------------------------------------------------------------------- decoders


def _record(aligned) -> tuple[bytes, bytes, bytes]:
    s = _imu_like(aligned)
    fix = GnssFix(12.0, 0.9, 0.2, 10.0, np.eye(3), COVARIANCE_TYPE_KNOWN, 0, 1, "gps")
    odom = Odom(12.0, "earth", "base_link", np.ones(3), np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3),
                np.eye(6), np.eye(6))  # fmt: skip
    return cdr.imu_to_cdr(s), cdr.fix_to_cdr(fix), cdr.odom_to_cdr(odom)


DECODERS = (cdr.imu_from_cdr, cdr.fix_from_cdr, cdr.odom_from_cdr)


@given(data=st.binary(max_size=800))
def test_decoders_take_any_bytes(data):
    for decode in DECODERS:
        try:
            decode(data)
        except cdr.DecodeError:
            pass


@given(which=st.integers(0, 2), cut=st.integers(0, 800), pos=st.integers(0, 800), byte=st.integers(0, 255),
       length=st.sampled_from([0, 1, 2**31, 2**32 - 1, 7, 100]))  # fmt: skip
def test_decoders_take_any_mutation_of_a_record(aligned, which, cut, pos, byte, length):
    record = _record(aligned)[which]
    mutants = [
        record[:cut],
        record[: pos % len(record)] + bytes([byte]) + record[pos % len(record) + 1 :],
        record[:12] + struct.pack("<I", length) + record[16:],
        record + bytes(cut % 40),
    ]
    for m in mutants:
        for decode in DECODERS:
            try:
                decode(m)
            except cdr.DecodeError:
                pass


@given(bad=st.lists(st.binary(max_size=400), min_size=1, max_size=12), n_good=st.integers(0, 20))
def test_a_bad_record_in_a_block_costs_only_itself(aligned, bad, n_good):
    good = [cdr.imu_to_cdr(_imu_like(aligned, t=12.0 + 0.01 * k)) for k in range(n_good)]
    errors: list[cdr.DecodeError] = []
    records = good[: n_good // 2] + bad + good[n_good // 2 :]
    samples = imu_samples_from_cdr(records, errors.append)
    decodable = [r for r in bad if _decodes(r)]
    assert len(samples) == n_good + len(decodable) and len(errors) == len(bad) - len(decodable)
    assert [s.t for s in samples if s.t >= 12.0 - 1e-9][: n_good // 2] == [
        12.0 + 0.01 * k for k in range(n_good // 2)
    ]


def _decodes(record: bytes) -> bool:
    try:
        cdr.imu_from_cdr(record)
    except cdr.DecodeError:
        return False
    return True


@pytest.mark.parametrize(
    "spoil",
    [
        lambda r: r[:8], lambda r: r[:20], lambda r: r[: len(r) // 2], lambda r: bytes(300),
        lambda r: b"\x00\x01\x00\x00" + bytes(4), lambda r: b"\x00\x00" + r[2:],
        lambda r: r[:12] + struct.pack("<I", 0) + r[16:],
        lambda r: r[:12] + struct.pack("<I", 2**31) + r[16:],
        lambda r: r[:12] + struct.pack("<I", 2**32 - 1) + r[16:], lambda r: r[:16] + b"\xff" + r[17:],
        lambda r: r[:8] + struct.pack("<I", 4_000_000_000) + r[12:],
    ],
    ids=["8_bytes", "20_bytes", "half", "300_zeros", "header_only", "big_endian", "frame_len_0",
         "frame_len_2^31", "frame_len_2^32-1", "frame_not_utf8", "nanosec_4e9"],
)  # fmt: skip
def test_the_issues_byte_strings_are_decode_errors(aligned, spoil):
    """Each of these ended fusion_node and ins_node on main (struct.error, UnicodeDecodeError, ...)."""
    for record in _record(aligned):
        with pytest.raises(cdr.DecodeError):
            {0: cdr.imu_from_cdr, 1: cdr.fix_from_cdr}.get(_record(aligned).index(record), cdr.odom_from_cdr)(
                spoil(record)
            )
    imu, fix, _ = _record(aligned)
    with pytest.raises(cdr.DecodeError):
        cdr.imu_from_cdr(fix)  # NavSatFix bytes on /imu/data
    with pytest.raises(cdr.DecodeError):
        cdr.fix_from_cdr(imu)  # and the other way


# ------------------------------------------------------------------------------- component inputs


@given(t=ABSURD, f=vec(3), w=vec(3), q=st.one_of(st.none(), vec(4)))
def test_fusion_takes_any_imu_sample(aligned, t, f, w, q):
    fusion, out = _with(aligned, "imu", ImuSample(t, f, w, q), end=50 + TAIL)
    assert _all_finite(out) and _state_finite(fusion)


@given(t=ABSURD, lat=ABSURD, lon=ABSURD, alt=ABSURD, cov=vec(9), cov_type=st.integers(-5, 10),
       status=st.integers(-5, 200), service=st.integers(-5, 70000))  # fmt: skip
def test_fusion_takes_any_fix(aligned, t, lat, lon, alt, cov, cov_type, status, service):
    fix = GnssFix(t, lat, lon, alt, cov.reshape(3, 3), cov_type, status, service, "gps")
    fusion, out = _with(aligned, "fix", fix, end=50 + TAIL)
    assert _all_finite(out) and _state_finite(fusion)


@given(t=ABSURD, v=vec(3), cov=st.one_of(st.none(), vec(9)))
def test_fusion_takes_any_velocity(aligned, t, v, cov):
    vel = GnssVelocity(t, v, None if cov is None else cov.reshape(3, 3), "gps")
    fusion, out = _with(aligned, "vel", vel, end=50 + TAIL)
    assert _all_finite(out) and _state_finite(fusion)


@given(t=ABSURD, p=vec(3), q=vec(4), cov=vec(36), frame=st.sampled_from(["map", "", "odom"]))
def test_fusion_takes_any_set_pose(aligned, t, p, q, cov, frame):
    fusion, out = _with(aligned, "pose", PoseStamped(t, frame, p, q, cov.reshape(6, 6)), end=50 + TAIL)
    assert _all_finite(out) and _state_finite(fusion)


@given(t=ABSURD, r=vec(3), q=vec(4), v=vec(3), w=vec(3))
def test_fusion_in_external_mode_takes_any_ins_odom(planar, t, r, q, v, w):
    bag, msgs = planar
    fusion = FusionComponent(_values(bag, **{"ins.mode": "external"}))
    out = _feed(fusion, msgs[:300])
    out.extend(fusion.on_ins_odom(Odom(t, "earth", "base_link", r, q, v, w, np.eye(6), np.eye(6))))
    _feed(fusion, msgs[300:400], out)
    assert _all_finite(out) and _state_finite(fusion)


@pytest.fixture(scope="module")
def ins(planar) -> InsComponent:
    """An INS (ins_node's configuration) initialised from the fusion's first reset, 1 s of samples on."""
    bag, msgs = planar
    fusion = FusionComponent(_values(bag))
    ins = InsComponent.from_params(load_params(bag / SIM_PARAMS_FILE, INS))
    for kind, m in msgs:
        if kind == "imu":
            ins.on_imu(m)
            out = fusion.on_imu(m)
        else:
            out = fusion.on_fix(m)
        for reset in out.reset:
            ins.on_reset(reset)
        if ins.initialised and m.t > 12.0:
            break
    assert ins.initialised
    return ins


def _ins_finite(ins: InsComponent) -> bool:
    n = ins.nav
    return n is None or bool(
        np.isfinite(n.r_e).all() and np.isfinite(n.v_e).all() and np.isfinite(n.C_b_e).all()
    )


@given(kind=st.sampled_from(["imu", "reset", "bias", "scale"]), t=ABSURD, a=vec(3), b=vec(3), q=vec(4))
def test_ins_takes_any_input(ins, planar, kind, t, a, b, q):
    ins = copy.deepcopy(ins)
    now = ins.nav.t
    if kind == "imu":
        ins.on_imu(ImuSample(t, a, b))
    elif kind == "reset":
        ins.on_reset(Odom(t, "earth", "base_link", a * 1e7, q, b, b, np.eye(6), np.eye(6)))
    elif kind == "bias":
        ins.on_bias(ImuSample(now if not math.isfinite(t) else t, a, b))
    else:
        ins.on_scale(ImuSample(now, a, b))
    later = [m for k, m in planar[1] if k == "imu" and now < m.t <= now + 1.0]
    ins.step_block(later)
    assert _ins_finite(ins) and (ins.nav is None or ins.nav.t >= now)


@given(datum=st.lists(ABSURD, min_size=0, max_size=4))
def test_datum_is_checked(aligned, datum):
    fusion = copy.deepcopy(aligned[0])
    try:
        out = fusion.set_datum(datum, 15.0)
    except ParameterError:
        return
    assert _all_finite(out) and all(math.isfinite(x) for x in datum) and len(datum) == 3


# ---------------------------------------------------------------------------- the issue's defects


@pytest.mark.parametrize(
    "change", [{"f_ib_b": np.array([1e300, 0.0, 9.8])}, {"w_ib_b": np.array([0.0, 0.0, 1e6])},
               {"f_ib_b": np.array([math.nan, 0.0, 9.8])}, {"w_ib_b": np.array([math.inf, 0.0, 0.0])}],
    ids=["accel_1e300", "gyro_1e6", "accel_nan", "gyro_inf"],
)  # fmt: skip
def test_one_absurd_imu_sample_is_dropped_and_counted(aligned, change):
    """On main: 1e300 m/s^2 made every later output NaN (silently); 1e6 rad/s put it 1.8 km off."""
    fusion, out = _with(aligned, "imu", _imu_like(aligned, **change))
    assert _deviation(out, aligned[2]) < 0.01
    diag = fusion._diagnostics(20.0, force=True).diagnostics[0][1][0].values
    assert int(diag["imu_samples_dropped"]) == 1


@pytest.mark.parametrize(
    "pose",
    [
        PoseStamped(15.0, "map", np.array([math.nan, 0, 0]), np.array([0, 0, 0, 1.0]), np.eye(6)),
        PoseStamped(15.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0]), np.full((6, 6), math.nan)),
        PoseStamped(15.0, "map", np.zeros(3), np.zeros(4), np.eye(6) * 0.01),
        PoseStamped(15.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0]), np.diag([-1, -1, 1, 9, 9, 9])),
        PoseStamped(15.0, "map", np.array([1e300, 0, 0]), np.array([0, 0, 0, 1.0]), np.eye(6)),
    ],
    ids=["position_nan", "covariance_nan", "zero_quaternion", "negative_variances", "position_1e300"],
)  # fmt: skip
def test_an_absurd_set_pose_is_refused_with_the_reason(aligned, pose):
    """On main: a NaN position or covariance or a zero quaternion poisoned the state; -1 variances: 30 m."""
    fusion, out = _with(aligned, "pose", pose)
    assert _deviation(out, aligned[2]) < 0.01
    assert fusion.counters.set_pose_refused == 1
    assert any("set_pose refused" in line for _, line in out.log), out.log


@pytest.mark.parametrize(
    ("v", "cov"),
    [((1e300, 0.0, 0.0), None), ((3.0, 1.0, 0.0), -0.01 * np.eye(3)), ((math.nan, 0, 0), None),
     ((300.0, 0.0, 0.0), 0.01 * np.eye(3))],
    ids=["1e300_m_s", "negative_variances", "nan", "beyond_max_speed"],
)  # fmt: skip
def test_an_absurd_gnss_velocity_is_refused(aligned, v, cov):
    """On main: 1e300 m/s overflowed the NIS to NaN, the update was applied; negative variances were fused."""
    t = aligned[1][49][1].t
    fusion, out = _with(aligned, "vel", GnssVelocity(t, np.array(v, float), cov, "gps"))
    assert _deviation(out, aligned[2]) < 0.01
    assert fusion.counters.velocities_invalid == 1


def test_a_nan_nis_is_a_rejection():
    """The gate compared ``nis > threshold``: False for NaN, so an overflowing innovation was applied."""
    from insgps_ros.nav.imu_model import ImuNoise
    from insgps_ros.nav.strapdown import NavState

    noise = ImuNoise(1e-4, 1e-6, 1e-3, 1e-4, 1e-5, 1e-3)
    nav = NavState(0.0, np.array([6378137.0, 0, 0]), np.zeros(3), np.eye(3))
    ekf = ErrorStateEKF(noise, np.eye(15), None, nav.r_e, 0.1)
    H = np.zeros((3, 15))
    H[:, :3] = np.eye(3)
    for z in (np.array([1e300, 1e300, 0.0]), np.array([math.nan, 0.0, 0.0])):
        result = ekf.update(z, H, np.eye(3), 0.9999)
        assert not result.accepted and np.isfinite(ekf.x).all() and np.isfinite(ekf.P).all()


@pytest.mark.parametrize(
    "datum", [[10.0, 20.0, 1e300], [math.nan, 20.0, 0.0], [10.0, 200.0, 0.0], [10.0, 20.0]],
    ids=["alt_1e300", "lat_nan", "lon_200", "two_elements"],
)  # fmt: skip
def test_an_absurd_datum_is_refused(aligned, datum):
    """On main: an altitude of 1e300 m was accepted (every output then 1e300 m)."""
    with pytest.raises(ParameterError, match="datum"):
        check_value("datum", datum)
    with pytest.raises(ParameterError):
        copy.deepcopy(aligned[0]).set_datum(datum, 15.0)


@pytest.mark.parametrize(
    "t", [lambda t: t - 5.0, lambda t: t + 3600.0, lambda t: 2.0**31, lambda t: -100.0, lambda t: t + 0.3,
          lambda t: t + 4.0],
    ids=["5s_back", "1h_ahead", "2^31_s", "negative", "0.3s_ahead", "nanosec_4e9_as_seconds"],
)  # fmt: skip
def test_a_single_far_stamp_is_dropped_and_counted(aligned, t):
    """On main: "time jumped back ... filter restarted", up to 1 s of outputs lost, 31 m off at the end."""
    s = _imu_like(aligned)
    fusion, out = _with(aligned, "imu", ImuSample(t(s.t), s.f_ib_b, s.w_ib_b))
    assert fusion.loops == 0 and fusion.gate.counts["far_stamp"] == 1
    assert _deviation(out, aligned[2]) < 0.01


def test_a_second_publisher_in_another_time_base_is_ignored_and_named(aligned):
    """On main: a second /imu/data in wall-clock time gave 998 restarts and 4,019 log lines in 10 s."""
    fusion, rest, ref = aligned
    f = copy.deepcopy(fusion)
    f.imu_publishers = 2
    out = FusionOutput()
    for k, (kind, m) in enumerate(rest):
        out.extend(f.on_imu(m) if kind == "imu" else f.on_fix(m))
        if kind == "imu" and 50 <= k < 550:  # 5 s of a driver stamping in Unix time, interleaved
            s = ImuSample(1.79e9 + 0.01 * k, m.f_ib_b, m.w_ib_b)
            out.extend(f.on_imu(s))
    assert f.loops == 0 and _deviation(out, ref) < 0.01
    lines = [line for _, line in out.log if "time bases" in line]
    assert 1 <= len(lines) <= 2 and "2 publishers" in lines[0] and "+1.79e+09" not in lines[0], lines
    assert len(out.log) <= 4, out.log


def test_a_bag_loop_still_restarts_after_a_sustained_jump(aligned):
    fusion, rest, _ = aligned
    f = copy.deepcopy(fusion)
    out = _feed(f, rest[:100])
    back = [(k, m) for k, m in rest[:300]]  # the stamps of 2 s ago again, and on
    shifted = []
    for kind, m in back:
        if kind == "imu":
            shifted.append(("imu", ImuSample(m.t - 8.0, m.f_ib_b, m.w_ib_b)))
    _feed(f, shifted, out)
    assert f.loops == 1 and any("time jumped back" in line for _, line in out.log)


def test_a_non_finite_state_is_never_published_and_the_filter_reinitialises(aligned):
    """The final guard: whatever made the state NaN, nothing of it goes out; ERROR, counted, aligned again."""
    fusion, rest, _ = aligned
    f = copy.deepcopy(fusion)
    out = _feed(f, rest[:20])
    f.ekf.P[0, 0] = math.nan  # (nothing the inputs can do any more: the guard behind the screening)
    _feed(f, rest[20:], out)
    assert _all_finite(out)
    assert f.counters.filter_resets == 1 and f.aligned
    errors = [line for level, line in out.log if level == 2]
    assert len(errors) == 1 and "not finite" in errors[0]


def test_refusals_are_logged_once_per_10_s_per_cause(aligned):
    pose = PoseStamped(15.0, "map", np.array([math.nan, 0, 0]), np.array([0, 0, 0, 1.0]), np.eye(6))
    fusion, out = _with(aligned, "pose", [pose] * 1000)
    assert fusion.counters.set_pose_refused == 1000
    assert sum("set_pose refused" in line for _, line in out.log) == 1
    th = Throttle()
    assert th.allow("x", -math.inf) and not th.allow("x", -math.inf) and th.allow("x", 3.0)
    assert not th.allow("x", 12.9) and th.allow("x", 13.0) and th.allow("x", 1.0)  # back in time: at once


def test_sensor_ranges_come_from_the_grade(planar):
    bag, _ = planar
    consumer = Limits.from_params(_values(bag, **{"imu.grade": "consumer"}))
    assert consumer.gyroscope_range == pytest.approx(math.radians(2000.0))
    assert consumer.accelerometer_range == pytest.approx(16 * 9.80665)
    given_ = Limits.from_params(_values(bag, **{"imu.gyroscope_range": 1.0}))
    assert given_.gyroscope_range == 1.0 and given_.max_speed == 100.0
    gate = ImuGate.from_params(_values(bag, **{"imu.gyroscope_range": 1.0}))
    assert gate.check(ImuSample(1.0, np.array([0, 0, 9.8]), np.array([0, 0, 1.5]))) == "out_of_range"
    assert "imu.gyroscope_range" in gate.last_problem


def test_one_undecodable_imu_record_offline_costs_only_itself(planar, tmp_path):
    """On main: one garbage IMU record among thousands ended insgps replay with 0 outputs (and a fix too)."""
    bag, _ = planar
    spoiled = tmp_path / "spoiled"
    with BagReader(bag) as r, BagWriter(spoiled) as w:
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype, "sensor" if name in ("/imu/data", "/gps/fix") else "reliable")
        for k, (topic, ns, msg) in enumerate(r.messages()):
            if topic == "/imu/data" and k == 1500:
                w.write_cdr(topic, msg.__cdr__[:12] + struct.pack("<I", 2**31) + msg.__cdr__[16:], ns)
            elif topic == "/gps/fix" and 1000 < k < 1200:
                w.write_cdr(topic, bytes(msg.__cdr__[:40]), ns)  # a truncated fix
            else:
                w.write(topic, msg, ns)
    out = tmp_path / "out"
    lines: list[str] = []
    summary = replay_bag(spoiled, out, bag / SIM_PARAMS_FILE, log=lambda level, line: lines.append(line))
    with BagReader(out) as r:
        n = sum(1 for _ in r.messages(["/odometry/filtered"]))
    assert n > 1500
    # One warning per topic in the replay's summary (the fusion counts them on /diagnostics, as live).
    assert summary.undecodable["/imu/data"] == 1 and summary.undecodable["/gps/fix"] >= 1, summary.undecodable
    assert sum("undecodable record" in w for w in summary.warnings) == 2, summary.warnings
    assert not any("message undecodable" in line for line in lines), lines[-5:]
