"""Where the offline replay's CPU time goes: a per-stage breakdown (issue 12), without a profiler.

Runs :func:`insgps_ros.replay.replay_bag` on a bag (default: the benchmark's
20-minute one in ``bench/out/``) with the process CPU time (``time.process_time``)
taken around each stage of the block path, nested stages subtracted from their
callers, and prints microseconds per IMU sample. The clock calls add about 1 us
per bag message, so the total is somewhat above an unwrapped replay's; compare
proportions, and runs made at the same load.

Usage::

    python bench/stages.py [BAG]     # BAG: a rosbag2 directory with insgps_params.yaml
"""

from __future__ import annotations

import functools
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bench" / "out" / "harbour_patrol_100hz_1200s_seed0"

_acc: dict[str, float] = defaultdict(float)
_stack: list[float] = []


def _wrap(owner: Any, name: str, label: str) -> None:
    """Time ``owner.name`` (a method or function) under ``label``, the time of stages inside it excluded."""
    f = getattr(owner, name, None)
    if f is None:  # (an older version of the code without this stage)
        return

    @functools.wraps(f)
    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.process_time()
        _stack.append(0.0)
        try:
            return f(*args, **kwargs)
        finally:
            dt = time.process_time() - t0
            inner = _stack.pop()
            _acc[label] += dt - inner
            if _stack:
                _stack[-1] += dt

    setattr(owner, name, timed)


def _wrap_iterator(owner: Any, name: str, label: str) -> None:
    """Time each step of the iterator ``owner.name`` returns (the bag reader)."""
    f: Callable[..., Iterator[Any]] | None = getattr(owner, name, None)
    if f is None:
        return

    def timed(*args: Any, **kwargs: Any) -> Iterator[Any]:
        it = f(*args, **kwargs)
        while True:
            t0 = time.process_time()
            try:
                x = next(it)
            except StopIteration:
                _acc[label] += time.process_time() - t0
                return
            _acc[label] += time.process_time() - t0
            yield x

    setattr(owner, name, timed)


def main(argv: list[str]) -> int:
    bag = Path(argv[0]) if argv else BAG
    import insgps_ros.bag as bag_mod
    import insgps_ros.graph.fusion as fusion_mod
    import insgps_ros.graph.ins as ins_mod
    import insgps_ros.replay as replay_mod

    graph = replay_mod._BlockGraph
    _wrap(graph, "_samples", "decode IMU records")
    _wrap(fusion_mod.FusionComponent, "on_imu_block", "fusion per sample (on_imu_block, INS excl.)")
    _wrap(ins_mod.InsComponent, "step_block", "INS integrations (shared and free)")
    _wrap(graph, "_write_copies", "copy inputs")
    _wrap(graph, "_write_states", "encode IMU-rate outputs")
    _wrap(bag_mod.BagWriter, "write_block", "write_block (outputs and copies)")
    _wrap(fusion_mod.FusionComponent, "on_fix", "fusion GNSS fixes (on_fix)")
    _wrap(graph, "emit", "write the fix outputs (emit)")
    _wrap(graph, "add_records", "hand records to the graph")
    _wrap(graph, "add_imu", "hand records to the graph")
    _wrap(graph, "copy", "hand records to the graph")
    _wrap(bag_mod.BagWriter, "close", "close the output bag")
    _wrap_iterator(bag_mod.BagReader, "record_blocks", "read the input bag")
    if not hasattr(bag_mod.BagReader, "record_blocks"):
        _wrap_iterator(bag_mod.BagReader, "raw_messages", "read the input bag")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        c0 = time.process_time()
        summary = replay_mod.replay_bag(bag, out, bag / replay_mod.SIM_PARAMS_FILE)
        total = time.process_time() - c0
        shutil.rmtree(out, ignore_errors=True)
    n = max(summary.imu_samples, 1)
    duration = n / 100.0
    print(f"{bag.name}: {n} IMU samples; CPU {total:.2f} s = {total / n * 1e6:.1f} us per sample")
    for label, v in sorted(_acc.items(), key=lambda kv: -kv[1]):
        print(f"  {label:46s} {v:6.2f} s {v / n * 1e6:6.1f} us/sample")
    rest = total - sum(_acc.values())
    print(f"  {'the rest (loop, set-up, parameters, ...)':46s} {rest:6.2f} s {rest / n * 1e6:6.1f} us/sample")
    print(f"  (x real time in CPU time, at 100 Hz: {duration / total:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
