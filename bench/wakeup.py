"""What a wake-up costs: the CPU of one call right after the thread slept, against the same call warm.

A live node sleeps between the messages (or between two ``spin_period`` wake-ups) and
then runs its whole path once: decode, fuse, encode, publish. On the 2-core VM of the
README every call of that path costs several times more CPU right after a sleep than
when it is repeated at once (caches and branch predictors shared with the host's other
tenants); that, not the filter's arithmetic, is most of ``fusion_node``'s live load, and
why the offline replay does the same work per sample 10-20x cheaper. This measures it
for a few calls of the live path, on the machine at hand::

    python bench/wakeup.py [--sleep 0.02] [--repeats 200]

Each row: the thread CPU (``time.thread_time``) of the call right after a sleep of
``--sleep`` s ("cold"), of the same call again at once ("warm"), both averaged over
``--repeats`` sleeps, and their ratio.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np

from insgps_ros.graph.blocks import imu_samples_from_cdr
from insgps_ros.graph.cdr import imu_from_cdr, imu_to_cdr
from insgps_ros.graph.types import ImuSample


def cold_warm(call: Callable[[], object], sleep: float, repeats: int) -> tuple[float, float]:
    """Mean thread CPU of ``call`` right after sleeping ``sleep`` s, and of a second call at once, us."""
    cold = warm = 0.0
    for _ in range(repeats):
        time.sleep(sleep)
        t0 = time.thread_time()
        call()
        t1 = time.thread_time()
        call()
        t2 = time.thread_time()
        cold += t1 - t0
        warm += t2 - t1
    return cold / repeats * 1e6, warm / repeats * 1e6


def live_path_calls(ros: bool = True) -> dict[str, Callable[[], object]]:
    """Calls of the live path, with inputs like a 100 Hz IMU's (two samples per wake-up).

    ``ros``: also rclpy's clock and ``publish`` (this initialises rclpy's default context).
    """
    records = [
        imu_to_cdr(ImuSample(100.0 + 0.01 * k, np.array([0.1, -0.2, 9.8]), np.array([1e-3, 2e-3, 0.1])))
        for k in range(2)
    ]
    calls: dict[str, Callable[[], object]] = {
        "time.monotonic_ns()": time.monotonic_ns,
        "numpy: zeros(3) + ones(3)": lambda: np.zeros(3) + np.ones(3),
        "2 IMU records, per-message decode": lambda: [imu_from_cdr(r) for r in records],
        "2 IMU records, numpy block decode": lambda: imu_samples_from_cdr(records),
    }
    if not ros:
        return calls
    try:
        import rclpy
        from rclpy.node import Node
        from sensor_msgs.msg import Imu
    except ImportError:  # the offline venv: no rclpy rows
        return calls
    os.environ.setdefault("ROS_DOMAIN_ID", "231")  # a domain of its own: nobody subscribes
    rclpy.init()
    node = Node("insgps_wakeup_bench")
    pub = node.create_publisher(Imu, "/insgps_wakeup_bench/imu", 10)
    clock = node.get_clock()
    calls["rclpy: node clock now()"] = lambda: clock.now().nanoseconds
    calls["rclpy: publish CDR bytes"] = lambda: pub.publish(records[0])
    return calls


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sleep", type=float, default=0.02, help="s slept before the cold call")
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--no-ros", action="store_true", help="without the rclpy rows")
    args = p.parse_args(argv)
    print(f"thread CPU per call, us: right after a {args.sleep:g} s sleep (cold) and repeated at once (warm)")
    print(f"{'call':38s} {'cold':>8s} {'warm':>8s} {'ratio':>6s}")
    for name, call in live_path_calls(ros=not args.no_ros).items():
        cold, warm = cold_warm(call, args.sleep, args.repeats)
        print(f"{name:38s} {cold:8.1f} {warm:8.1f} {cold / max(warm, 1e-3):6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
