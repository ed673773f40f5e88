"""The live graph in the demo: ``bringup`` with the simulators over real DDS, recorded from outside.

:func:`run_live` starts two processes, as a user would: ``insgps record`` (an
outside subscriber, best effort) and ``bringup --scenario S --rate R`` (the
simulators, the INS, the free INS and the fusion in one process, on a
``/clock`` running R times real time), on a ROS domain of their own. It
reports from the recorded bag against the truth the simulator published, with
the same statistics as the offline replay, so ``summary.json`` holds the two
side by side. Nothing here imports rclpy: the processes do.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from insgps_ros.analysis import Solution, error_stats
from insgps_ros.report import plot_errors, solutions_from_bag
from insgps_ros.sim.scenario import GNSS_VELOCITY_TOPIC, Scenario, load_scenario

#: What the outside subscriber records: the inputs too, so the live bag replays offline (and
#: ``/gps/vel`` when the scenario's receiver gives velocities: :func:`recorded_topics`).
RECORDED = (
    "/imu/data",
    "/gps/fix",
    "/ground_truth/odom",
    "/odometry/filtered",
    "/gps/filtered",
    "/diagnostics",
    "/sim/start_time",
)
#: Subscribers of /imu/data the scenario waits for: the INS, the free INS, the fusion, the recorder.
SUBSCRIBERS = 4
#: Default speed of the live run (x real time, on the simulator's /clock).
RATE = 4.0


def recorded_topics(scenario: Scenario) -> tuple[str, ...]:
    """The topics :func:`run_live` records: :data:`RECORDED`, with ``/gps/vel`` if the run has velocities."""
    return RECORDED + ((GNSS_VELOCITY_TOPIC,) if scenario.gnss.velocity_sigma > 0.0 else ())


def _script(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _wait_for(path: Path, text: str, proc: subprocess.Popen[bytes], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in path.read_text(errors="replace"):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.1)
    return False


def _stop(proc: subprocess.Popen[bytes], timeout: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def _imu_samples_missing(bag: Path) -> int | None:
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.msgs import diagnostics_from_msg

    last = None
    with BagReader(bag) as r:
        for _, _, msg in r.messages(["/diagnostics"]):
            for s in diagnostics_from_msg(msg)[1]:
                last = s.values.get("imu_samples_missing", last)
    return None if last is None else int(last)


def _start_time(bag: Path) -> float:
    """The stamp of scenario time zero, from ``/sim/start_time``, s."""
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.msgs import stamp_to_t

    with BagReader(bag) as r:
        for _, _, msg in r.messages(["/sim/start_time"]):
            return stamp_to_t(msg)
    raise RuntimeError(f"{bag}: no /sim/start_time received")


def run_live(
    source: str | Path, out_dir: Path, seed: int = 0, rate: float = RATE, after: float = 30.0
) -> dict[str, Any]:
    """Run ``bringup`` live on a scenario, record it from outside, report against the truth.

    Writes ``OUT/bags/<name>_live`` (what the outside subscriber received),
    ``OUT/<name>_live_errors.png`` and the processes' logs beside the bag.

    Returns
    -------
    dict
        ``fused`` and ``gnss`` statistics (:func:`insgps_ros.analysis.error_stats`,
        time from the scenario start), ``rate``, ``imu_samples_missing`` (from
        the fusion's last /diagnostics), message counts, figure, bag.

    Raises
    ------
    RuntimeError
        A process failed (its log is named).
    """
    scenario = load_scenario(source)
    name = scenario.name
    bag = out_dir / "bags" / f"{name}_live"
    bag.parent.mkdir(parents=True, exist_ok=True)
    if bag.exists():
        shutil.rmtree(bag)
    env = _env()
    rec_log, run_log = bag.parent / f"{name}_live_record.log", bag.parent / f"{name}_live_bringup.log"
    topics = recorded_topics(scenario)
    record_cmd = [_script("insgps"), "record", "--out", str(bag), *topics, "--idle", "5"]
    bringup_cmd = [
        _script("bringup"), "--scenario", str(source), "--seed", str(seed), "--rate", f"{rate:g}",
        "--ros-args", "-p", f"sim.wait_for_subscribers:={SUBSCRIBERS}",
    ]  # fmt: skip
    with open(rec_log, "wb") as rl, open(run_log, "wb") as bl:
        recorder = subprocess.Popen(record_cmd, stdout=rl, stderr=subprocess.STDOUT, env=env)
        bringup = None
        try:
            if not _wait_for(rec_log, f"recording {topics[-1]}", recorder, 60.0):
                raise RuntimeError(f"insgps record did not start: see {rec_log}")
            bringup = subprocess.Popen(bringup_cmd, stdout=bl, stderr=subprocess.STDOUT, env=env)
            limit = scenario.profile.duration / rate + 120.0
            try:
                recorder.wait(limit)  # ends 5 s after the last message
            except subprocess.TimeoutExpired:
                raise RuntimeError(f"the live run did not end within {limit:.0f} s: see {run_log}") from None
        finally:
            if bringup is not None and _stop(bringup) not in (0, -signal.SIGINT):
                raise RuntimeError(f"bringup failed: see {run_log}")
            _stop(recorder)
    b = solutions_from_bag(bag, scenario.lever_arm_b)
    if b.truth_t is None:
        raise RuntimeError(f"{bag}: no /ground_truth/odom received")
    t0 = _start_time(bag)
    shifted = {k: Solution(s.name, s.t - t0, s.p_enu, s.error_enu, s.cov_enu) for k, s in b.solutions.items()}
    outages = scenario.gnss.outages
    figure = f"{name}_live_errors.png"
    plot_errors(
        out_dir / figure,
        shifted,
        f"{name.replace('_', ' ')}: live graph over DDS at {rate:g}x (seed {seed})",
        outages,
        after=after,
    )
    return {
        "rate": float(rate),
        "fused": error_stats(shifted["fused"], outages, after=after),
        "gnss": error_stats(shifted["gnss"], outages, after=after),
        "messages": {"/odometry/filtered": int(np.size(shifted["fused"].t))},
        "imu_samples_missing": _imu_samples_missing(bag),
        "figure": figure,
        "bag": str(bag.relative_to(out_dir)),
    }
