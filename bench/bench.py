"""Speed and memory benchmark of insgps_ros (issue 5); ``make bench`` runs it.

What it measures, on the 20-minute ``harbour_patrol`` scenario (seed 0):

(a) offline replay of the whole graph (``insgps_ros.replay.replay_bag``: INS,
    free INS and fusion, reading the input bag and writing the output bag) in a
    fresh process: wall and CPU time, IMU samples per second, the factor over
    real time;
(b) per IMU message, the processing time of the ins and fusion components
    (``InsComponent.on_imu`` + ``FusionComponent.on_imu`` + ``on_ins_odom``,
    and the corrections they exchange), driven directly with the bag's
    samples: median, 99th percentile and maximum, at 100 Hz and at 400 Hz
    input (the same scenario with ``imu_rate: 400``);
(c) peak resident memory (VmHWM) of the replay process for a 20-minute and a
    60-minute bag;

and checks that the replayed path equals the reference path of
``bench/reference/`` (recorded with the code before the speed work:
``--write-reference``; its input is checked by a fingerprint, :func:`input_fingerprint`)
and its accuracy against the ground truth. It prints a table and writes ``bench/results.json``.

Bags are simulated into ``bench/out/`` (git-ignored) and reused while the package's
sources stay the same; the output bags are deleted after each measurement.

Usage::

    python bench/bench.py [--quick] [--work DIR] [--json FILE]
    python bench/bench.py --offline [N]          # (a) N times (least CPU), (c), accuracy only
    python bench/bench.py --write-reference      # re-record the reference path
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
try:
    import insgps_ros  # noqa: F401  (installed, e.g. the editable install of `make venv`)
except ImportError:  # a plain checkout
    sys.path.append(str(ROOT))

BENCH_DIR = ROOT / "bench"
REFERENCE_DIR = BENCH_DIR / "reference"
#: Durations (s) with a recorded reference path: the benchmark's bag, and a short one for the tests.
REFERENCE_DURATIONS = (1200.0, 120.0)
SCENARIO = "harbour_patrol"
SEED = 0

#: Targets of issues 5 and 12.
TARGETS = {
    "realtime_factor": 200.0,  # replay at least this many times faster than real time (issue 12)
    "median_ms": 0.2,  # ins + fusion per IMU message (issue 5)
    "p99_ms": 1.0,
    "rss_mb": 200.0,  # peak RSS of the replay, whatever the length (issue 12)
    "live_cpu_100hz_percent": 5.0,  # fusion_node internal at 100 Hz, % of a core (issue 12)
}
#: Live runs (``live_bench.run_live``): IMU rate (Hz), ins.mode, the nodes' spin_period (s; None: the
#: default); loss must be zero in each.
LIVE_RUNS: tuple[tuple[float, str, float | None], ...] = (
    (100.0, "internal", None),
    (100.0, "internal", 0.0),
    (100.0, "internal", 0.05),
    (100.0, "internal", 0.2),  # the longest wait: where the 5 % of a core is met, and at what latency
    (400.0, "internal", None),
    (400.0, "external", None),
    (1000.0, "internal", None),
)
LIVE_DURATION = 60.0
#: Samples before this time are not compared with the truth (alignment and convergence), s.
SETTLE_TIME = 30.0


@dataclass
class Config:
    """What to run (the defaults are the full benchmark; ``quick`` is for tests)."""

    work: Path = BENCH_DIR / "out"
    replay_duration: float = 1200.0  # (a), (c): 20 minutes
    long_duration: float = 3600.0  # (c): 60 minutes
    timing: dict[float, float] = field(default_factory=lambda: {100.0: 1200.0, 400.0: 400.0})  # rate -> s
    compare_reference: bool = True
    live: tuple[tuple[float, str, float | None], ...] = LIVE_RUNS
    live_duration: float = LIVE_DURATION
    replay_repeats: int = 3  # (a) in this many fresh processes: the least CPU time is reported (as timeit)
    smooth: bool = True  # (a) once more with the smoother (``insgps replay --smooth``)
    variants: bool = True  # (a) with the filter settings of VARIANTS too

    @classmethod
    def offline(cls, work: Path, repeats: int = 3) -> Config:
        """(a), (c) and the accuracy only (no per-message timing, no live runs): the replay's figures."""
        return cls(work, timing={}, live=(), replay_repeats=repeats)

    @classmethod
    def quick(cls, work: Path) -> Config:
        """A few seconds of everything (smoke test)."""
        live = ((100.0, "internal", None),)
        return cls(work, 40.0, 60.0, {100.0: 30.0, 400.0: 15.0}, False, live, 15.0, 1, variants=False)


# --------------------------------------------------------------------------- bags


def scenario_file(work: Path, rate: float) -> str:
    """The scenario at IMU rate ``rate``: its name at 100 Hz, else a YAML with ``imu_rate`` set."""
    if rate == 100.0:
        return SCENARIO
    path = work / f"{SCENARIO}_{rate:g}hz.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"base: {SCENARIO}\nname: {SCENARIO}_{rate:g}hz\nimu_rate: {rate}\n")
    return str(path)


def sources_digest() -> str:
    """SHA-256 of the package's sources, configuration and numpy version: what a simulation depends on."""
    h = hashlib.sha256(np.__version__.encode())
    package = ROOT / "insgps_ros"
    files = [*package.rglob("*.py"), *package.rglob("*.yaml"), *(ROOT / "config").rglob("*.yaml")]
    for path in sorted(files):
        h.update(str(path.relative_to(ROOT)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def simulated_bag(work: Path, duration: float, rate: float = 100.0) -> Path:
    """The simulated bag of ``duration`` s at ``rate`` Hz, made in a subprocess, reused while the code stays.

    The bag is simulated anew when the package's sources or numpy changed since it was made
    (:func:`sources_digest`): a cached bag of an older simulator once became a reference's input.
    """
    from insgps_ros.replay import SIM_PARAMS_FILE

    bag = work / f"{SCENARIO}_{rate:g}hz_{duration:g}s_seed{SEED}"
    stamp = bag / "bench_input.json"
    want = {"scenario": SCENARIO, "rate": rate, "duration": duration, "seed": SEED}
    want["sources"] = sources_digest()
    if stamp.is_file() and json.loads(stamp.read_text()) == want and (bag / SIM_PARAMS_FILE).is_file():
        return bag
    if bag.exists():
        shutil.rmtree(bag)
    scenario = scenario_file(work, rate)
    # A subprocess: the simulation holds the whole run in memory, the benchmark process should not.
    code = (
        "import sys; from insgps_ros.replay import simulate_bag; "
        "simulate_bag(sys.argv[1], sys.argv[2], seed=int(sys.argv[3]), duration=float(sys.argv[4]))"
    )
    subprocess.run(
        [sys.executable, "-c", code, scenario, str(bag), str(SEED), str(duration)], check=True, env=_env()
    )
    stamp.write_text(json.dumps(want))
    return bag


def _env() -> dict[str, str]:
    env = dict(os.environ)
    # The checkout last: an installed or PYTHONPATH package comes first, as in this process.
    env["PYTHONPATH"] = os.pathsep.join([*filter(None, [env.get("PYTHONPATH")]), str(ROOT)])
    return env


# --------------------------------------------------------------------------- (a), (c): replay


def child_replay(bag: str, out: str, params: str, smooth: bool = False) -> dict[str, Any]:
    """Replay in this (fresh) process; what :func:`replay_in_subprocess` reads back."""
    from insgps_ros.replay import replay_bag

    t0, c0 = time.perf_counter(), time.process_time()
    s = replay_bag(bag, out, params, smooth=smooth)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "wall_s": wall,
        "cpu_s": cpu,
        "imu_samples": s.imu_samples,
        "fixes": s.fixes,
        "written": s.written,
        "peak_rss_mb": peak_rss_mb(),
    }


def peak_rss_mb() -> float:
    """Peak resident set size of this process, MB (VmHWM; ru_maxrss where there is no /proc)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 / (1024.0 if sys.platform == "darwin" else 1.0)


def replay_in_subprocess(
    bag: Path, out: Path, keep: bool = False, smooth: bool = False, params: Path | None = None
) -> dict[str, Any]:
    """Replay ``bag`` into ``out`` in a fresh Python process (``insgps replay --smooth`` with ``smooth``);
    wall/CPU time, samples, peak RSS. ``params``: the bag's own parameter file unless given."""
    from insgps_ros.replay import SIM_PARAMS_FILE

    if out.exists():
        shutil.rmtree(out)
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child-replay",
        str(bag),
        str(out),
        str(params or bag / SIM_PARAMS_FILE),
        *(["--smooth"] if smooth else []),
    ]
    proc = subprocess.run(cmd, check=True, capture_output=True, text=True, env=_env())
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    duration = _bag_duration(bag)
    result["bag_duration_s"] = duration
    result["samples_per_s"] = result["imu_samples"] / result["wall_s"]
    result["realtime_factor"] = duration / result["wall_s"]
    result["realtime_factor_cpu"] = duration / result["cpu_s"]
    if not keep:
        shutil.rmtree(out, ignore_errors=True)
    return result


#: Filter settings that must keep the replay at full speed (issue 23): label -> parameter overrides
#: (a mounting also rotates the bag's IMU into that frame, so the filter sees the same motion).
VARIANTS: dict[str, dict[str, Any]] = {
    "consumer preset: 30 states (scale factors, Gauss-Markov bias states)": {"imu.grade": "consumer"},
    "27 INS states (gyro misalignment)": {
        "filter.scale_factors": True,
        "filter.gyro_misalignment": True,
        "imu.gyroscope_scale_sigma": 300.0,
        "ins.mode": "internal",
    },
    "IMU mounted at roll 10, pitch -5, yaw 30 deg": {"imu.mounting_rpy": [10.0, -5.0, 30.0]},
    "non-holonomic constraint at 2 Hz": {"constraints.nonholonomic": True},
}


def variant_input(work: Path, bag: Path, label: str) -> tuple[Path, Path]:
    """The bag (rotated into the variant's IMU frame if it has a mounting) and its parameter file."""
    import yaml

    from insgps_ros.bag import BagReader, BagWriter
    from insgps_ros.graph.cdr import imu_from_cdr, imu_to_cdr
    from insgps_ros.graph.types import ImuSample
    from insgps_ros.nav.rotation import euler_to_dcm
    from insgps_ros.replay import SIM_PARAMS_FILE

    overrides = VARIANTS[label]
    doc = yaml.safe_load((bag / SIM_PARAMS_FILE).read_text())
    doc["/**"]["ros__parameters"].update(overrides)
    key = hashlib.sha256(label.encode()).hexdigest()[:8]
    params = work / f"variant_{key}.yaml"
    params.write_text(yaml.safe_dump(doc))
    rpy = overrides.get("imu.mounting_rpy")
    if rpy is None:
        return bag, params
    rotated = work / f"{bag.name}_imu_{key}"
    stamp = rotated / "bench_input.json"
    want = {"from": json.loads((bag / "bench_input.json").read_text()), "mounting_rpy": rpy}
    if stamp.is_file() and json.loads(stamp.read_text()) == want:
        return rotated, params
    shutil.rmtree(rotated, ignore_errors=True)
    C_b_imu = euler_to_dcm(*np.radians(rpy)).T  # body -> IMU axes
    with BagReader(bag) as r, BagWriter(rotated) as w:
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype, "sensor")
        for topic, ns, data in r.raw_messages():
            if topic == "/imu/data":
                x = imu_from_cdr(data)
                data = imu_to_cdr(ImuSample(x.t, C_b_imu @ x.f_ib_b, C_b_imu @ x.w_ib_b, None, x.frame_id))
            w.write_cdr(topic, data, ns)
    stamp.write_text(json.dumps(want))
    return rotated, params


def _bag_duration(bag: Path) -> float:
    from insgps_ros.bag import BagReader

    with BagReader(bag) as r:
        return (r.end_ns - r.start_ns) / 1e9


# --------------------------------------------------------------------------- (b): per message


def read_inputs(bag: Path, params: Path) -> list[tuple[bool, Any]]:
    """The bag's IMU samples and fixes as plain data, in log-time order: ``(is_imu, item)``."""
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.msgs import fix_from_msg, imu_from_msg
    from insgps_ros.graph.params import FUSION, load_params

    values = load_params(params, FUSION)
    imu_topic, gnss_topic = str(values["imu_topic"]), str(values["gnss_topic"])
    events: list[tuple[bool, Any]] = []
    with BagReader(bag) as r:
        for topic, _, msg in r.messages([imu_topic, gnss_topic]):
            events.append((True, imu_from_msg(msg)) if topic == imu_topic else (False, fix_from_msg(msg)))
    return events


def time_components(events: list[tuple[bool, Any]], params: Path) -> dict[str, Any]:
    """Drive the ins and fusion components as the graph does; time every message.

    The wiring is that of ``replay._Graph`` (external INS, corrections delivered
    at once): per IMU sample ``ins.on_imu``, ``fusion.on_imu`` and
    ``fusion.on_ins_odom`` with the INS's state, and the corrections the fusion
    sends (``ins.on_bias``/``on_reset``, re-integration included). The free INS,
    message conversion and bag I/O are not part of it. Wall time with
    ``time.perf_counter_ns``, garbage collection enabled as in a running node;
    also the thread's CPU time (``time.thread_time_ns``, ~0.5 us per reading),
    which leaves out the time other processes took the core (on a busy
    machine the wall-time tail is mostly that).

    Returns
    -------
    dict
        Median, p99, max (ms) of the wall time per IMU message, the same of
        its CPU time (``cpu_*``), the medians of its parts, and the median and
        p99 per GNSS message.
    """
    from insgps_ros.graph.fusion import FusionComponent
    from insgps_ros.graph.ins import InsComponent
    from insgps_ros.graph.params import FUSION, INS, load_params

    values, ins_values = load_params(params, FUSION), load_params(params, INS)
    fusion = FusionComponent(values)
    ins = None if fusion.internal else InsComponent(float(ins_values["ins.buffer_length"]))
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns

    def deliver(out: Any) -> None:
        if ins is not None:
            for reset, bias in zip(out.reset, out.bias, strict=True):
                ins.on_bias(bias)
                ins.on_reset(reset)

    n_imu = sum(1 for is_imu, _ in events if is_imu)
    total = np.empty(n_imu, dtype=np.int64)
    cpu = np.empty(n_imu, dtype=np.int64)
    parts = np.empty((n_imu, 3), dtype=np.int64)  # ins, fusion.on_imu, fusion.on_ins_odom (+ corrections)
    fix_ns: list[int] = []
    k = 0
    for is_imu, item in events:
        if not is_imu:
            t0 = clock()
            deliver(fusion.on_fix(item))
            fix_ns.append(clock() - t0)
            continue
        c0 = cpu_clock()
        t0 = clock()
        odom = ins.on_imu(item) if ins is not None else None
        t1 = clock()
        deliver(fusion.on_imu(item))
        t2 = clock()
        if odom is not None:
            deliver(fusion.on_ins_odom(odom))
        t3 = clock()
        cpu[k] = cpu_clock() - c0
        total[k] = t3 - t0
        parts[k] = (t1 - t0, t2 - t1, t3 - t2)
        k += 1
    if not fusion.aligned:
        raise RuntimeError("the fusion never aligned: check the parameters")
    ms = total / 1e6
    fixes = np.array(fix_ns) / 1e6 if fix_ns else np.zeros(1)
    return {
        "imu_messages": int(n_imu),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(np.max(ms)),
        "mean_ms": float(np.mean(ms)),
        "cpu_median_ms": float(np.median(cpu) / 1e6),
        "cpu_p99_ms": float(np.percentile(cpu, 99) / 1e6),
        "cpu_max_ms": float(np.max(cpu) / 1e6),
        "parts_median_ms": {
            name: float(np.median(parts[:, i]) / 1e6)
            for i, name in enumerate(("ins.on_imu", "fusion.on_imu", "fusion.on_ins_odom"))
        },
        "fix_messages": len(fix_ns),
        "fix_median_ms": float(np.median(fixes)),
        "fix_p99_ms": float(np.percentile(fixes, 99)),
    }


# --------------------------------------------------------------------------- accuracy


#: IMU-rate topics whose whole-second rows the reference also holds (positions compared to 1 mm).
REFERENCE_TOPICS = ("/ins/odom", "/ins_free/odom", "/gps/filtered")


def path_rows(out_bag: Path, topic: str = "/odometry/filtered") -> list[list[float]]:
    """``[t, x, y, z, vx, vy, vz]`` of an Odometry topic at whole seconds (its frames), or of a NavSatFix
    topic ``[t, x, y, z]`` (ECEF of its latitude, longitude, altitude, m)."""
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.msgs import fix_from_msg, odom_from_msg
    from insgps_ros.nav.earth import geodetic_to_ecef

    rows = []
    with BagReader(out_bag) as r:
        if topic not in r.topics():
            return rows
        fix = r.topics()[topic] == "sensor_msgs/msg/NavSatFix"
        for _, _, msg in r.messages([topic]):
            if fix:
                f = fix_from_msg(msg)
                if abs(f.t - round(f.t)) < 1e-6:
                    rows.append([round(f.t, 6), *geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m).tolist()])
                continue
            o = odom_from_msg(msg)
            if abs(o.t - round(o.t)) < 1e-6:
                rows.append([round(o.t, 6), *o.position.tolist(), *o.linear.tolist()])
    return rows


def _max_deviation(rows: list[list[float]], ref_rows: list[list[float]]) -> tuple[int, float, float]:
    """Epochs in common, max position and (Odometry) velocity deviation of ``rows`` from ``ref_rows``."""
    mine = {r[0]: np.array(r[1:]) for r in rows}
    common = [r for r in ref_rows if r[0] in mine]
    dp = [float(np.linalg.norm(mine[r[0]][:3] - np.array(r[1:4]))) for r in common]
    dv = [float(np.linalg.norm(mine[r[0]][3:] - np.array(r[4:]))) for r in common if len(r) > 4]
    return len(common), max(dp, default=math.nan), max(dv, default=0.0)


def truth_rms(out_bag: Path, rows: list[list[float]]) -> float:
    """RMS horizontal distance of the path rows from ``/ground_truth/odom`` after :data:`SETTLE_TIME`, m."""
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.msgs import odom_from_msg

    want = {round(r[0], 6): r for r in rows if r[0] >= SETTLE_TIME}
    d2 = []
    with BagReader(out_bag) as r:
        if "/ground_truth/odom" not in r.topics():
            return math.nan
        for _, _, msg in r.messages(["/ground_truth/odom"]):
            o = odom_from_msg(msg)
            row = want.get(round(o.t, 6))
            if row is not None:
                d2.append((row[1] - o.position[0]) ** 2 + (row[2] - o.position[1]) ** 2)
    return float(math.sqrt(np.mean(d2))) if d2 else math.nan


#: Input fingerprints agree when every column sum does to this (relative; absolute 1e-6): a newer numpy
#: may move the simulation's last bits, a change of the simulation moves the sums by far more.
FINGERPRINT_RTOL = 1e-9


def input_fingerprint(bag: Path) -> dict[str, Any]:
    """Counts and column sums of the bag's ``/imu/data`` and ``/gps/fix`` (is it the reference's input?).

    ``imu``: ``[t (s), f_ib_b (m/s^2, 3), w_ib_b (rad/s, 3)]``; ``fix``: ``[t (s), lat, lon (rad),
    alt (m), status, ENU variances (m^2, 3)]``; each with ``count``, ``sum`` and ``sum_sq`` of the columns.
    """
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.cdr import fix_from_cdr, imu_from_cdr

    imu, fix = [], []
    with BagReader(bag) as r:
        for topic, _, data in r.raw_messages(["/imu/data", "/gps/fix"]):
            if topic == "/imu/data":
                s = imu_from_cdr(data)
                imu.append([s.t, *s.f_ib_b, *s.w_ib_b])
            else:
                g = fix_from_cdr(data)
                fix.append([g.t, g.lat_rad, g.lon_rad, g.alt_m, g.status, *np.diag(g.cov_enu)])

    def columns(rows: list[list[float]]) -> dict[str, Any]:
        a = np.nan_to_num(np.array(rows, float).reshape(len(rows), -1))
        return {"count": len(rows), "sum": a.sum(axis=0).tolist(), "sum_sq": (a * a).sum(axis=0).tolist()}

    return {"imu": columns(imu), "fix": columns(fix)}


def input_difference(mine: dict[str, Any], ref: dict[str, Any]) -> str | None:
    """Where two :func:`input_fingerprint` differ (None: the same input, to :data:`FINGERPRINT_RTOL`)."""
    for topic in ("imu", "fix"):
        a, b = mine[topic], ref[topic]
        if a["count"] != b["count"]:
            return f"{topic}: {a['count']} messages, the reference's {b['count']}"
        for key in ("sum", "sum_sq"):
            x, y = np.array(a[key]), np.array(b[key])
            bad = ~np.isclose(x, y, rtol=FINGERPRINT_RTOL, atol=1e-6)
            if bad.any():
                k = int(np.argmax(bad))
                return f"{topic} column {k} {key}: {x[k]:.12g}, the reference's {y[k]:.12g}"
    return None


def reference_file(duration: float) -> Path:
    """The recorded reference path of the replay of ``duration`` s of the scenario."""
    return REFERENCE_DIR / f"{SCENARIO}_seed{SEED}_{duration:g}s.json"


def compare_reference(out_bag: Path, fingerprint: dict[str, Any], reference: Path) -> dict[str, Any]:
    """Deviation of the replayed path from the reference path, and both accuracies against the truth."""
    rows = path_rows(out_bag)
    result: dict[str, Any] = {"rms_h_m": truth_rms(out_bag, rows), "epochs": len(rows)}
    if not reference.is_file():
        result["status"] = f"no reference file {reference.relative_to(ROOT)}"
        return result
    ref = json.loads(reference.read_text())
    result["reference_rms_h_m"] = ref["rms_h_m"]
    differs = input_difference(fingerprint, ref["input"]) if "input" in ref else "it has no input fingerprint"
    if differs:
        result["status"] = (
            f"INPUT DIFFERS from the reference's ({differs}): the simulation changed; "
            "re-record it with bench.py --write-reference"
        )
        return result
    mine = {r[0]: np.array(r[1:]) for r in rows}
    common = [r for r in ref["rows"] if r[0] in mine]
    dp = [float(np.linalg.norm(mine[r[0]][:3] - np.array(r[1:4]))) for r in common]
    dv = [float(np.linalg.norm(mine[r[0]][3:] - np.array(r[4:7]))) for r in common]
    result["compared_epochs"] = len(common)
    result["reference_epochs"] = len(ref["rows"])
    result["max_dp_m"] = max(dp, default=math.nan)
    result["max_dv_m_s"] = max(dv, default=math.nan)
    same = len(common) == len(ref["rows"]) == len(rows) and result["max_dp_m"] < 1e-3
    result["topics"] = {}
    for topic, ref_rows in ref.get("topics", {}).items():
        rows_t = path_rows(out_bag, topic)
        n, dp_t, dv_t = _max_deviation(rows_t, ref_rows)
        result["topics"][topic] = {"epochs": n, "max_dp_m": dp_t, "max_dv_m_s": dv_t}
        same = same and n == len(ref_rows) == len(rows_t) and dp_t < 1e-3
    result["status"] = "same path as the reference (< 1 mm)" if same else "PATH DIFFERS from the reference"
    return result


def write_reference(out_bag: Path, fingerprint: dict[str, Any], reference: Path) -> None:
    """Record ``out_bag``'s path as the reference (run with the code before an optimisation)."""
    rows = path_rows(out_bag)
    doc = {
        "what": f"/odometry/filtered of replay_bag on {SCENARIO} seed {SEED}, at whole seconds: "
        "[t, x, y, z (map, m), vx, vy, vz (base_link, m/s)]; topics: the same of /ins/odom and "
        "/ins_free/odom (earth, base_link), /gps/filtered [t, x, y, z (ECEF of lat, lon, alt, m)]",
        "input": fingerprint,
        "rms_h_m": truth_rms(out_bag, rows),
        "rows": [[round(x, 9) for x in r] for r in rows],
        "topics": {t: [[round(x, 9) for x in r] for r in path_rows(out_bag, t)] for t in REFERENCE_TOPICS},
    }
    reference.parent.mkdir(parents=True, exist_ok=True)
    reference.write_text(json.dumps(doc, separators=(",", ":")) + "\n")


def record_reference(work: Path, duration: float) -> Path:
    """Simulate, replay and record the reference path of ``duration`` s; returns the file."""
    from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag

    bag = simulated_bag(work, duration)  # anew if the code changed since it was cached
    out = work / "reference_out"
    shutil.rmtree(out, ignore_errors=True)
    replay_bag(bag, out, bag / SIM_PARAMS_FILE)
    path = reference_file(duration)
    write_reference(out, input_fingerprint(bag), path)
    shutil.rmtree(out, ignore_errors=True)
    print(f"wrote {path}")
    return path


# --------------------------------------------------------------------------- the run


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def machine() -> dict[str, Any]:
    """The machine and software the benchmark ran on."""
    import scipy

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return {
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "system": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "rosbags": _version("rosbags"),
        "load_average_at_start": [round(x, 2) for x in load],
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def run(config: Config, log: Any = print) -> dict[str, Any]:
    """Run the benchmark; returns the results (see :func:`format_table`)."""
    from insgps_ros.replay import SIM_PARAMS_FILE

    work = config.work
    work.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"machine": machine(), "targets": TARGETS, "scenario": SCENARIO, "seed": SEED}
    t_start = time.perf_counter()

    log(f"simulating {config.replay_duration:g} s of {SCENARIO} at 100 Hz (once; cached in {work})")
    bag = simulated_bag(work, config.replay_duration)
    log("(a) replaying it in a fresh process")
    out = work / "replay_out"
    runs = [
        replay_in_subprocess(bag, out, keep=k == config.replay_repeats - 1)
        for k in range(config.replay_repeats)
    ]
    replay = dict(min(runs, key=lambda r: r["cpu_s"]))
    replay["runs"] = len(runs)
    replay["cpu_s_all"] = [r["cpu_s"] for r in runs]
    replay["wall_s_all"] = [r["wall_s"] for r in runs]
    results["replay"] = replay
    if config.compare_reference:
        fingerprint = input_fingerprint(bag)
        results["accuracy"] = compare_reference(out, fingerprint, reference_file(config.replay_duration))
    else:
        rows = path_rows(out)
        results["accuracy"] = {"rms_h_m": truth_rms(out, rows), "epochs": len(rows), "status": "no reference"}
    shutil.rmtree(out, ignore_errors=True)
    if config.smooth:
        log("(a) and with --smooth")
        results["replay_smooth"] = replay_in_subprocess(bag, out, smooth=True)
    results["replay_variants"] = {}
    for label in VARIANTS if config.variants else ():
        log(f"(a) with {label}")
        vbag, vparams = variant_input(work, bag, label)
        runs = [replay_in_subprocess(vbag, out, params=vparams) for _ in range(config.replay_repeats)]
        results["replay_variants"][label] = min(runs, key=lambda r: r["cpu_s"])

    results["timing"] = {}
    for rate, duration in config.timing.items():
        log(f"(b) ins + fusion per message at {rate:g} Hz ({duration:g} s)")
        tb = (
            bag
            if (rate == 100.0 and duration == config.replay_duration)
            else simulated_bag(work, duration, rate)
        )
        events = read_inputs(tb, tb / SIM_PARAMS_FILE)
        results["timing"][f"{rate:g}"] = time_components(events, tb / SIM_PARAMS_FILE) | {
            "duration_s": duration
        }
        del events

    log(f"(c) peak memory: replay of {config.long_duration:g} s")
    long_bag = simulated_bag(work, config.long_duration)
    long = replay_in_subprocess(long_bag, work / "replay_long_out")
    results["memory"] = {
        f"{config.replay_duration:g}": replay["peak_rss_mb"],
        f"{config.long_duration:g}": long["peak_rss_mb"],
    }
    results["replay_long"] = long
    results["live"] = []
    for rate, mode, period in config.live:
        spin = "" if period is None else f", spin_period {period:g} s"
        log(f"(d) live over DDS: {rate:g} Hz, ins.mode {mode}{spin} ({config.live_duration:g} s)")
        results["live"].append(live_run(work, rate, mode, config.live_duration, period))
    results["bench_wall_s"] = time.perf_counter() - t_start
    return results


def live_run(
    work: Path, rate: float, mode: str, duration: float, spin_period: float | None = None
) -> dict[str, Any]:
    """One :func:`live_bench.run_live` on the scenario at ``rate``; loss against the replay of the bag."""
    from insgps_ros.graph.params import PARAMETERS

    sys.path.insert(0, str(BENCH_DIR))
    from live_bench import run_live  # type: ignore[import-not-found]

    bag = simulated_bag(work, duration, rate)
    expected = replay_in_subprocess(bag, work / "live_replay_out")["written"]["/odometry/filtered"]
    default = next(p.default for p in PARAMETERS if p.name == "spin_period")
    period = float(default if spin_period is None else spin_period)  # type: ignore[arg-type]
    res = run_live(
        bag, mode, work / f"live_{rate:g}hz_{mode}_{period:g}", node_params={"spin_period": f"{period:g}"}
    )
    res["spin_period_s"] = period
    res["expected_outputs"] = expected
    res["lost"] = expected - res["outputs"]
    return res


def _span(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds >= 120 else f"{seconds:.0f} s"


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def format_table(res: dict[str, Any]) -> str:
    """The results as the plain-text table the README quotes."""
    m, a, T = res["machine"], res["replay"], res["targets"]
    lines = [
        f"insgps_ros benchmark: {res['scenario']} (seed {res['seed']})",
        f"machine: {m['cpu']}, {m['cpus']} CPUs, {m['system']}; Python {m['python']}, numpy {m['numpy']}, "
        f"rosbags {m['rosbags']}; load average at start {m['load_average_at_start'][0]}; {m.get('date', '')}",
        "",
        f"(a) offline replay, {_span(a['bag_duration_s'])} bag at 100 Hz, "
        "whole graph incl. bag reading and writing",
        f"    wall time             {a['wall_s']:8.1f} s      (CPU {a['cpu_s']:.1f} s)",
        f"    IMU samples per s     {a['samples_per_s']:8.0f}        ({a['imu_samples']} samples)",
        f"    x real time           {a['realtime_factor']:8.1f}        "
        f"(CPU time: {a['realtime_factor_cpu']:.1f}; target >= {T['realtime_factor']:g}: "
        f"{_verdict(a['realtime_factor'] >= T['realtime_factor'])})",
    ]
    if a.get("runs", 1) > 1:
        cpus = ", ".join(f"{c:.1f}" for c in a["cpu_s_all"])
        walls = ", ".join(f"{c:.1f}" for c in a["wall_s_all"])
        lines.append(f"    {a['runs']} runs, the one of least CPU time shown; CPU {cpus} s, wall {walls} s")
    if "replay_smooth" in res:
        sm = res["replay_smooth"]
        lines.append(
            f"    with --smooth: CPU {sm['cpu_s']:.1f} s, {sm['cpu_s'] / a['cpu_s']:.2f}x the forward "
            f"replay's, {sm['realtime_factor_cpu']:.1f}x real time"
        )
    for label, v in res.get("replay_variants", {}).items():
        ok = v["realtime_factor"] >= T["realtime_factor"]
        lines.append(
            f"    {label}: {v['realtime_factor']:.1f}x (CPU {v['realtime_factor_cpu']:.1f}x; {_verdict(ok)})"
        )
    if res["timing"]:
        lines += [
            "",
            "(b) ins + fusion per IMU message, wall median      p99      max   "
            f"(target {T['median_ms']:g} / {T['p99_ms']:g} ms)",
        ]
    for rate, t in res["timing"].items():
        ok = t["median_ms"] <= T["median_ms"] and t["p99_ms"] <= T["p99_ms"]
        lines.append(
            f"    {rate:>4} Hz ({_span(t['duration_s'])}, {t['imu_messages']} msgs)".ljust(38)
            + f"{t['median_ms']:7.3f}  {t['p99_ms']:7.3f}  {t['max_ms']:7.2f} ms  {_verdict(ok)}"
        )
        lines.append(
            "      thread CPU time".ljust(38)
            + f"{t['cpu_median_ms']:7.3f}  {t['cpu_p99_ms']:7.3f}  {t['cpu_max_ms']:7.2f} ms"
        )
        p = t["parts_median_ms"]
        lines.append(
            "      median parts: "
            + ", ".join(f"{k} {v * 1000:.0f} us" for k, v in p.items())
            + f"; per GNSS fix {t['fix_median_ms']:.2f} ms"
        )
    lines += ["", "(c) peak RSS of the replay process"]
    for dur, mb in res["memory"].items():
        tag = f"   (target <= {T['rss_mb']:g} MB: {_verdict(mb <= T['rss_mb'])})"
        lines.append(f"    {_span(float(dur)):>7} bag            {mb:8.0f} MB{tag}")
    live = res.get("live") or []
    if live:
        goal = T.get("live_cpu_100hz_percent", 5.0)
        lines += [
            "",
            "(d) live: player -> node(s) -> subscriber over Fast DDS (raw CDR), CPU % of one core,",
            "    fused outputs lost against the replay, latency IMU publish -> /odometry/filtered received",
            "    rate  ins.mode  spin   CPU per node                   lost / outputs"
            "   latency median   p99    max ms",
        ]
        for r in live:
            cpu = ", ".join(f"{n} {v:.1f}" for n, v in r["cpu_percent"].items())
            lat = r["latency_ms"]
            lines.append(
                f"    {r['imu_rate_hz']:4.0f}  {r['mode']:9s} {r.get('spin_period_s', 0.0):5.2f}  {cpu:30s} "
                f"{r['lost']:5d} / {r['expected_outputs']:<6d}"
                f"    {lat['median']:8.2f}  {lat['p99']:7.2f} {lat['max']:6.1f}"
            )
        first = next((r for r in live if r["imu_rate_hz"] < 150 and r["mode"] == "internal"), None)
        if first is not None:
            cpu100 = first["cpu_percent"]["fusion_node"]
            lines.append(
                f"    fusion_node at 100 Hz, spin_period {first.get('spin_period_s', 0.0):g} s (default): "
                f"{cpu100:.1f} % (target <= {goal:g} %: {_verdict(cpu100 <= goal)}); "
                f"zero loss: {_verdict(all(r['lost'] <= 0 for r in live))}"
            )
            at_100 = [r for r in live if r["imu_rate_hz"] < 150 and r["mode"] == "internal"]
            within = [r for r in at_100 if r["cpu_percent"]["fusion_node"] <= goal]
            if within:
                r = min(within, key=lambda r: r["latency_ms"]["median"])
                cpu, latency = r["cpu_percent"]["fusion_node"], r["latency_ms"]["median"]
                lines.append(
                    f"    <= {goal:g} % at 100 Hz with spin_period {r.get('spin_period_s', 0.0):g} s: "
                    f"{cpu:.1f} %, latency median {latency:.0f} ms"
                )
    acc = res["accuracy"]
    lines += ["", f"accuracy: {acc['status']}"]
    if "max_dp_m" in acc:
        lines.append(
            f"    max |p - p_ref| {acc['max_dp_m'] * 1000:.3g} mm, "
            f"|v - v_ref| {acc['max_dv_m_s'] * 1000:.3g} mm/s "
            f"over {acc['compared_epochs']} of {acc['reference_epochs']} epochs"
        )
    ref = f" (reference {acc['reference_rms_h_m']:.3f} m)" if "reference_rms_h_m" in acc else ""
    lines.append(f"    RMS horizontal error vs truth after {SETTLE_TIME:g} s: {acc['rms_h_m']:.3f} m{ref}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--work", type=Path, default=BENCH_DIR / "out", help="bags and outputs (default bench/out)"
    )
    p.add_argument("--json", type=Path, default=BENCH_DIR / "results.json", help="results file")
    p.add_argument("--quick", action="store_true", help="seconds-long bags: a smoke test, not the benchmark")
    p.add_argument(
        "--offline",
        type=int,
        nargs="?",
        const=3,
        metavar="N",
        help="only (a) (N fresh replays, default 3: the least CPU time), (c) and the accuracy; "
        "results in bench/results_offline.json unless --json",
    )
    p.add_argument(
        "--write-reference",
        action="store_true",
        help="replay and record the reference paths (with the code before an optimisation)",
    )
    p.add_argument("--child-replay", nargs=3, metavar=("BAG", "OUT", "PARAMS"), help=argparse.SUPPRESS)
    p.add_argument("--smooth", action="store_true", help=argparse.SUPPRESS)  # (with --child-replay)
    args = p.parse_args(argv)
    if args.child_replay:
        print(json.dumps(child_replay(*args.child_replay, smooth=args.smooth)))
        return 0
    if args.write_reference:
        for duration in REFERENCE_DURATIONS:
            record_reference(args.work, duration)
        return 0
    if args.quick:
        config = Config.quick(args.work)
    elif args.offline:
        config = Config.offline(args.work, args.offline)
        if args.json == BENCH_DIR / "results.json":
            args.json = BENCH_DIR / "results_offline.json"
    else:
        config = Config(args.work)

    def log(line: str) -> None:
        print(f"bench: {line}", file=sys.stderr, flush=True)

    results = run(config, log)
    table = format_table(results)
    print(table)
    results["table"] = table
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nresults in {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
