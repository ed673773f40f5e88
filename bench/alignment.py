"""Alignment evaluation (issue 10): how soon the filter finds its heading from the GNSS track.

``make faults`` runs it with ``bench/faults.py``. For each IMU preset and speed, over seeds the
tests do not use, it simulates :func:`insgps_ros.faults.alignment_scenario` (moored 10 s, then
under way; 1 m fixes at 1 Hz), replays it without ``initial_heading`` and reports when the
first fused message came (s after the vessel started), the heading error at that epoch against
its published 1-sigma, and the horizontal RMS from 10 s after alignment.

Usage::

    python bench/alignment.py [--seeds 0 1 2 3 4]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml

from insgps_ros.faults import alignment_scenario, first_fused_heading, fused_errors
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag

#: (preset, speed m/s, moving from s)
CASES = [
    ("consumer", 0.4, 10.0),
    ("industrial", 0.4, 10.0),
    ("consumer", 5.0, 0.0),
    ("industrial", 5.0, 0.0),
    ("industrial", 0.0, 0.0),
]


def run(
    grade: str, speed: float, start_at: float, seed: int, work: Path
) -> tuple[float, float, float, float] | None:
    d = work / f"{grade}_{speed:g}_{seed}"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    (d / "s.yaml").write_text(yaml.safe_dump(alignment_scenario(grade, speed, start_at, 90.0)))
    bag = simulate_bag(d / "s.yaml", d / "sim", seed=seed)
    doc = yaml.safe_load((bag / SIM_PARAMS_FILE).read_text())
    for k in ("initial_heading", "init.levelling_time"):
        doc["/**"]["ros__parameters"].pop(k, None)
    (d / "p.yaml").write_text(yaml.safe_dump(doc))
    replay_bag(bag, d / "out", d / "p.yaml")
    first = first_fused_heading(d / "out")
    if first is None:
        shutil.rmtree(d, ignore_errors=True)
        return None
    t, e, _ = fused_errors(d / "out")
    after = t > first[0] + 10.0
    rms = float(np.sqrt(np.mean(np.sum(e[after] ** 2, axis=1)))) if after.any() else float("nan")
    shutil.rmtree(d, ignore_errors=True)
    return first[0] - start_at, first[1], first[2], rms


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--work", type=Path, default=None)
    args = p.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="insgps_align_"))
    print(
        f"{'IMU':10s} {'speed':>6s} {'aligned after moving, s':>24s} {'max |err|/sigma':>16s} "
        f"{'sigma, deg':>11s} {'RMS after, m':>13s}"
    )
    for grade, speed, start_at in CASES:
        res = [run(grade, speed, start_at, s, work) for s in args.seeds]
        ok = [r for r in res if r is not None]
        if not ok:
            print(f"{grade:10s} {speed:6.1f} {'never (all ' + str(len(res)) + ' seeds)':>24s}", flush=True)
            continue
        after = [r[0] for r in ok]
        z = max(abs(r[1]) / r[2] for r in ok)
        print(
            f"{grade:10s} {speed:6.1f} {f'{min(after):.0f}-{max(after):.0f} ({len(ok)}/{len(res)})':>24s} "
            f"{z:16.2f} {np.mean([r[2] for r in ok]):11.1f} {np.mean([r[3] for r in ok]):13.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
