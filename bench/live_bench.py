"""Live benchmark (issue 12): player -> node(s) -> subscriber over real DDS, CPU per node, loss, latency.

Three kinds of process on one ROS domain of their own (``test/live.py``'s
``free_domain_id``):

* the **player** (``--player``, this file): publishes the bag's ``/imu/data``
  and ``/gps/fix`` CDR bytes at the pace of their log times (best effort,
  ``SENSOR_QOS``), and notes the wall time (``time.time_ns``) each IMU sample
  was published;
* the **nodes**: ``fusion_node`` with ``ins.mode: internal``, or ``ins_node``
  and ``fusion_node`` (external) as two processes, from ``.venv/bin``;
* the **probe** (``--probe``, this file): subscribes ``/odometry/filtered``
  raw (reliable, queue 1000), notes its stamp and the wall time it arrived.

CPU per node is its ``utime + stime`` (``/proc/PID/stat``) from the first
published sample to the last, over that wall time (% of one core); loss is
the fused outputs the replay of the same bag gives minus those the probe got;
latency is probe arrival minus player publication of the IMU sample with the
same stamp (median, p99, max, ms). The nodes can write a cProfile of their
spinning (``INSGPS_PROFILE``).

Usage (``bench.py`` calls :func:`run_live`)::

    python bench/live_bench.py BAG [--mode internal|external] [--profile DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
#: Seconds the player waits once the nodes and the probe have matched (discovery settles).
SETTLE = 2.0


# --------------------------------------------------------------------------- player and probe


def _stamp_ns(data: bytes) -> int:
    """``header.stamp`` of a CDR message with a header, ns."""
    return int.from_bytes(data[4:8], "little", signed=True) * 10**9 + int.from_bytes(data[8:12], "little")


def player(bag: str, log: str) -> int:
    """Publish the bag's IMU and GNSS messages at their log-time pace; write IMU stamp -> publish time."""
    import rclpy
    from rclpy.node import Node

    from insgps_ros.bag import BagReader
    from insgps_ros.ros.common import SENSOR_QOS

    rclpy.init()
    node = Node("bench_player")
    from sensor_msgs.msg import Imu, NavSatFix

    pub_imu = node.create_publisher(Imu, "/imu/data", SENSOR_QOS)
    pub_fix = node.create_publisher(NavSatFix, "/gps/fix", SENSOR_QOS)
    need = int(os.environ.get("BENCH_SUBSCRIBERS", "1"))
    deadline = time.monotonic() + 60.0
    while pub_imu.get_subscription_count() < need and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(SETTLE)
    with BagReader(bag) as r:
        msgs = [(t, ns, bytes(d)) for t, ns, d in r.raw_messages(["/imu/data", "/gps/fix"])]
    stamps, published = [], []
    Path(log + ".start").touch()
    t0_ns, wall0 = msgs[0][1], time.perf_counter_ns()
    epoch0 = time.time_ns() - wall0
    for topic, ns, data in msgs:
        due = wall0 + (ns - t0_ns)
        while True:
            now = time.perf_counter_ns()
            if now >= due:
                break
            if due - now > 2_000_000:
                time.sleep((due - now - 1_000_000) / 1e9)
        if topic == "/imu/data":
            pub_imu.publish(data)
            stamps.append(_stamp_ns(data))
            published.append(epoch0 + time.perf_counter_ns())
        else:
            pub_fix.publish(data)
    Path(log + ".end").touch()
    time.sleep(1.0)
    np.save(log, np.array([stamps, published], np.int64))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def probe(log: str, idle: float) -> int:
    """Receive ``/odometry/filtered`` raw until ``idle`` s without one; write stamp -> arrival time."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rclpy.init()
    node = Node("bench_probe")
    got: list[tuple[int, int]] = []

    def on_odom(data: bytes) -> None:
        now = time.time_ns()
        got.append((_stamp_ns(data), now))

    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=1000,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )
    node.create_subscription(Odometry, "/odometry/filtered", on_odom, qos, raw=True)
    from insgps_ros.ros.executor import LeanExecutor

    ex = LeanExecutor()
    ex.add_node(node)
    last = time.monotonic() + 120.0  # the first output comes after discovery, settling and alignment
    stop = False

    def on_term(*_: Any) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    while not stop and time.monotonic() < last:
        n = len(got)
        ex.spin_once(0.2)
        if len(got) > n:
            last = time.monotonic() + idle
    np.save(log, np.array(got, np.int64).reshape(-1, 2).T)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


# --------------------------------------------------------------------------- the run


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _threads_cpu(pid: int) -> dict[str, float]:
    """CPU seconds per thread name of a process (DDS threads against the Python thread)."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def run_live(
    bag: Path,
    mode: str = "internal",
    work: Path | None = None,
    profile: Path | None = None,
    node_env: dict[str, str] | None = None,
    node_params: dict[str, str] | None = None,
) -> dict:
    """Play ``bag`` into the node(s) over DDS; CPU per node, outputs received, latency.

    Parameters
    ----------
    bag : Path
        Input bag (``/imu/data``, ``/gps/fix``) with ``insgps_params.yaml``.
    mode : {"internal", "external"}
        ``fusion_node`` alone, or ``ins_node`` + ``fusion_node`` as two processes.
    work : Path, optional
        Directory for the logs (a temporary one if None).
    profile : Path, optional
        Directory for the nodes' cProfile files.
    node_env : dict, optional
        Extra environment of the nodes (e.g. ``RMW_FASTRTPS_PUBLICATION_MODE``).
    node_params : dict, optional
        Parameters of every node (``-p NAME:=VALUE``), e.g. ``{"spin_period": "0.05"}``.

    Returns
    -------
    dict
        ``cpu_percent`` per node, ``duration_s``, ``imu_published``, ``outputs``
        (received), ``latency_ms`` (median, p99, max).
    """
    import tempfile

    sys.path.insert(0, str(ROOT / "test"))
    from live import free_domain_id  # type: ignore[import-not-found]

    work = Path(tempfile.mkdtemp(prefix="insgps_live_")) if work is None else work
    work.mkdir(parents=True, exist_ok=True)
    domain = free_domain_id()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    params = bag / "insgps_params.yaml"
    nodes: dict[str, subprocess.Popen] = {}
    extra = [a for k, v in (node_params or {}).items() for a in ("-p", f"{k}:={v}")]
    ros = ["--ros-args", "--params-file", str(params), "-p", f"ins.mode:={mode}", *extra]
    names = ["fusion_node"] if mode == "internal" else ["ins_node", "fusion_node"]
    for name in names:
        this_env = dict(env, **(node_env or {}))
        if profile is not None:
            profile.mkdir(parents=True, exist_ok=True)
            this_env["INSGPS_PROFILE"] = str(profile / f"{name}_{mode}.prof")
        args = (
            [str(BIN / name), *ros]
            if name == "fusion_node"
            else [str(BIN / name), "--ros-args", "--params-file", str(params), *extra]
        )
        nodes[name] = subprocess.Popen(
            args, env=this_env, stdout=subprocess.DEVNULL, stderr=open(work / f"{name}.log", "w")
        )
    me = [sys.executable, str(Path(__file__).resolve())]
    probe_p = subprocess.Popen([*me, "--probe", str(work / "probe.npy")], env=env)
    subscribers = len(names)  # fusion (and ins) subscribe the IMU
    env_player = dict(env, BENCH_SUBSCRIBERS=str(subscribers))
    log = work / "player.npy"
    start, end = Path(str(log) + ".start"), Path(str(log) + ".end")
    for marker in (start, end):  # a run before in the same directory left its own
        marker.unlink(missing_ok=True)
    player_p = subprocess.Popen([*me, "--player", str(bag), str(log)], env=env_player)
    while not start.exists() and player_p.poll() is None:
        time.sleep(0.01)
    cpu0 = {n: _cpu_s(p.pid) for n, p in nodes.items()}
    threads0 = {n: _threads_cpu(p.pid) for n, p in nodes.items()}
    t0 = time.monotonic()
    while not end.exists() and player_p.poll() is None:
        time.sleep(0.01)
    wall = time.monotonic() - t0
    cpu1 = {n: _cpu_s(p.pid) for n, p in nodes.items()}
    threads = {
        n: {k: round(100.0 * (v - threads0[n].get(k, 0.0)) / wall, 2) for k, v in _threads_cpu(p.pid).items()}
        for n, p in nodes.items()
    }
    if player_p.wait(timeout=120) != 0:
        raise RuntimeError("the player failed")
    probe_p.wait(timeout=300)
    for p in nodes.values():
        p.send_signal(signal.SIGINT)
    for p in nodes.values():
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
    stamps, published = np.load(work / "player.npy")
    got = np.load(work / "probe.npy")
    pub = dict(zip(stamps.tolist(), published.tolist(), strict=True))
    lat = np.array(
        [(arr - pub[s]) / 1e6 for s, arr in zip(got[0].tolist(), got[1].tolist(), strict=True) if s in pub]
    )
    play = (published[-1] - published[0]) / 1e9 if stamps.size else wall
    return {
        "mode": mode,
        "imu_rate_hz": float((len(stamps) - 1) / max((stamps[-1] - stamps[0]) / 1e9, 1e-9)),
        "duration_s": float(play),
        "imu_published": len(stamps),
        "outputs": int(got.shape[1]),
        "cpu_percent": {n: 100.0 * (cpu1[n] - cpu0[n]) / wall for n in nodes},
        "cpu_wall_s": float(wall),
        "cpu_percent_by_thread": {n: {k: v for k, v in t.items() if v > 0.0} for n, t in threads.items()},
        "latency_ms": {
            "median": float(np.median(lat)) if lat.size else float("nan"),
            "p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            "max": float(np.max(lat)) if lat.size else float("nan"),
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bag", nargs="?", type=Path)
    p.add_argument("--mode", default="internal", choices=("internal", "external"))
    p.add_argument("--profile", type=Path, default=None)
    p.add_argument(
        "--node-env", action="append", default=[], metavar="KEY=VALUE", help="environment of the nodes"
    )
    p.add_argument(
        "-p", "--param", action="append", default=[], metavar="NAME:=VALUE", help="a parameter of every node"
    )
    p.add_argument("--player", nargs=2, metavar=("BAG", "LOG"), help=argparse.SUPPRESS)
    p.add_argument("--probe", metavar="LOG", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.player:
        return player(*args.player)
    if args.probe:
        return probe(args.probe, idle=3.0)
    extra = dict(kv.split("=", 1) for kv in args.node_env)
    node_params = dict(kv.split(":=", 1) for kv in args.param)
    res = run_live(args.bag, args.mode, profile=args.profile, node_env=extra, node_params=node_params)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
