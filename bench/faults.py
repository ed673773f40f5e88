"""Fault evaluation (issue 10): how the filter comes back from IMU gaps, GNSS faults and frozen fixes.

``make faults`` runs it (not part of ``make test``; the tests run a seed or two of
the same cases). For every case and seed it simulates a scenario, edits the bag
(:mod:`insgps_ros.faults`), replays it with the matching parameters and reports
the largest horizontal error during the fault; over the 10 s from 30 s after its
end the RMS error, the largest NEES (inside the 3-sigma ellipse: < 11.8) and the
largest distance from the same run without the fault; the share of epochs
inside the 3-sigma ellipse from then on; and the re-initialisations.

Usage::

    python bench/faults.py [--seeds 0 1 2] [--case gap_2s ...] [--work DIR]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import yaml

from insgps_ros.faults import (
    STRAIGHT_5,
    TURN_WAVES,
    Edit,
    drop_imu,
    freeze_fixes,
    offset_fixes,
    recovery,
    rewrite,
)
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag

#: name -> (scenario, extra GNSS outages, edit, fault interval)
CASES: dict[str, tuple[dict, tuple[tuple[float, float], ...], Edit | None, tuple[float, float]]] = {
    "none": (TURN_WAVES, (), None, (70.0, 70.0)),
    "gap_0.5s": (TURN_WAVES, (), drop_imu(70.0, 0.5), (70.0, 70.5)),
    "gap_2s": (TURN_WAVES, (), drop_imu(70.0, 2.0), (70.0, 72.0)),
    "gap_5s": (TURN_WAVES, (), drop_imu(70.0, 5.0), (70.0, 75.0)),
    "gap_0.6s_in_outage": (TURN_WAVES, ((60.0, 90.0),), drop_imu(75.0, 0.6), (60.0, 90.0)),
    "offset_300m_40s": (TURN_WAVES, (), offset_fixes(70.0, 110.0, 300.0), (70.0, 110.0)),
    "frozen_20s_5mps": (STRAIGHT_5, (), freeze_fixes(60.0, 80.0), (60.0, 80.0)),
}


def run_case(name: str, seed: int, work: Path) -> dict[str, float]:
    """Simulate, spoil, replay and measure one case (see :data:`CASES`)."""
    scenario, outages, edit, fault = CASES[name]
    d = work / f"{name}_{seed}"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    (d / "s.yaml").write_text(yaml.safe_dump(scenario))
    bag = simulate_bag(d / "s.yaml", d / "sim", seed=seed, outages=outages)
    reference = d / "reference"
    replay_bag(bag, reference, bag / SIM_PARAMS_FILE)
    spoiled = rewrite(bag, d / "spoiled", edit) if edit is not None else bag
    out = d / "out"
    replay_bag(spoiled, out, bag / SIM_PARAMS_FILE)
    # The frozen receiver is judged 20 s after it (issue 10), the others 30 s after.
    result = recovery(out, fault, reference, settle=20.0 if name.startswith("frozen") else 30.0)
    shutil.rmtree(d, ignore_errors=True)
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--case", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--work", type=Path, default=None)
    args = p.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="insgps_faults_"))
    print(
        f"{'case':22s} {'seed':>4s} {'max in':>8s} {'h +30s':>7s} {'NEES +30s':>9s} {'d +30s':>7s} "
        f"{'in 3sig after':>13s} {'max after':>9s} {'reinit':>6s} {'rms':>6s}"
    )
    for name in args.case:
        for seed in args.seeds:
            r = run_case(name, seed, work)
            print(
                f"{name:22s} {seed:4d} {r['max_during']:8.1f} {r['h_back']:7.2f} {r['nees_back']:9.1f} "
                f"{r['d_back']:7.2f} {100 * r['inside_3sigma_after']:12.1f}% {r['max_after']:9.2f} "
                f"{r['reinitialisations']:6.0f} {r['rms']:6.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
