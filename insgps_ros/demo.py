"""The paper's scenarios end to end: simulate, INS alone / GNSS alone / INS+GNSS, figures, summary.

``insgps demo --out DIR`` runs :func:`run_demo`. For every scenario it writes

* ``DIR/<scenario>_trajectory.png``: truth, INS alone, GPS alone, INS+GPS (paper fig. 5-12);
* ``DIR/<scenario>_errors.png``: position errors in time with the filter's 3-sigma bounds;

and for all of them ``DIR/summary.json``::

    {"seed": 0, "after": 30.0, "units": {...},
     "scenarios": {
       "paper_square": {
         "metadata": {"duration": 240.0, "imu_rate": 100.0, "imu_grade": "industrial",
                      "gnss_rate_hz": 1.0, "gnss_sigma_h": 5.0, "gnss_sigma_v": 8.0,
                      "outages": [[105.0, 120.0]], "lever_arm": [0, 0, 0], "seed": 0},
         "ins":   {"n": ..., "rms_h": ..., "max_h": ..., "outage_max_h": [...]},
         "gnss":  {...},
         "fused": {..., "nees_h_mean": ..., "inside_2sigma": ..., "inside_95": ...},
         "figures": {"trajectory": "paper_square_trajectory.png", "errors": "paper_square_errors.png"}}}}

Statistics are the ones of :func:`insgps_ros.analysis.error_stats` over
``t >= after`` (horizontal, m). ``inside_95`` is the fraction of IMU epochs
whose horizontal NEES is below the chi-square(2) 95 % point (5.991), i.e.
inside the filter's 95 % ellipse; a consistent filter gives about 0.95.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from insgps_ros.analysis import error_stats
from insgps_ros.progress import Progress
from insgps_ros.replay import SIM_PARAMS_FILE, replay_bag, simulate_bag
from insgps_ros.report import plot_errors, plot_trajectories, solutions_from_bag
from insgps_ros.sim.scenario import Scenario, load_scenario, preset_grade

__all__ = ["CHI2_2DOF_95", "DEMO_SCENARIOS", "format_table", "run_demo", "run_scenario", "scenario_metadata"]

DEMO_SCENARIOS: tuple[str, ...] = (
    "paper_square",
    "paper_square_outage",
    "paper_planar",
    "paper_planar_outage",
    "harbour_patrol",
    "survey_slow",
)

#: 95 % point of the chi-square distribution with 2 degrees of freedom, ``-2 ln 0.05``.
CHI2_2DOF_95 = -2.0 * math.log(0.05)

#: Start of the statistics window (filter convergence), s.
AFTER = 30.0
#: Scenarios also run live (bringup over DDS, recorded from outside: :mod:`insgps_ros.demo_live`).
LIVE_SCENARIOS: tuple[str, ...] = ("paper_planar",)


def scenario_metadata(scenario: Scenario, seed: int) -> dict[str, Any]:
    """JSON-ready description of a scenario's run: duration, sensors, outages, seed."""
    g = scenario.gnss
    return {
        "duration": float(scenario.profile.duration),
        "imu_rate": float(scenario.profile.rate),
        "imu_grade": preset_grade(scenario.imu) or "custom",
        "gnss_rate_hz": float(g.rate_hz),
        "gnss_sigma_h": float(g.sigma_h),
        "gnss_sigma_v": float(g.sigma_v),
        "gnss_correlated_sigma_h": float(g.correlated_sigma_h),
        "gnss_no_fix_probability": float(g.no_fix_probability),
        "outages": [[float(a), float(b)] for a, b in g.outages],
        "lever_arm": [float(x) for x in scenario.lever_arm_b],
        "seed": int(seed),
    }


def run_scenario(
    source: str | Path,
    out_dir: Path,
    seed: int = 0,
    progress: Progress | None = None,
    after: float = AFTER,
) -> dict[str, Any]:
    """One scenario through the node graph: simulate a bag, replay it, report from the output bag.

    Writes ``OUT/bags/<name>_sim`` (``/imu/data``, ``/gps/fix``, truth, and the
    matching ``insgps_params.yaml``), ``OUT/bags/<name>_out`` (every topic of the
    INS, free-INS and fusion nodes) and the two figures.

    Parameters
    ----------
    source : str or Path
        Scenario name (``config/scenarios/NAME.yaml``) or YAML path.
    out_dir : Path
        Existing directory.
    seed : int
        Seed of the sensor errors.
    progress : Progress, optional
        Reporter with ``total = 1``; updated through the stages.
    after : float
        Start of the statistics window, s.

    Returns
    -------
    dict
        The scenario's entry of ``summary.json`` (``metadata``, ``ins``,
        ``gnss``, ``fused``, ``figures``, ``bags``).
    """

    def step(fraction: float) -> None:
        if progress is not None:
            progress(fraction)

    scenario = load_scenario(source)
    name = scenario.name
    bags = out_dir / "bags"
    bags.mkdir(exist_ok=True)
    sim, out = bags / f"{name}_sim", bags / f"{name}_out"
    for path in (sim, out):
        if path.exists():
            shutil.rmtree(path)
    simulate_bag(source, sim, seed, compress=True)
    step(0.15)
    params = sim / SIM_PARAMS_FILE
    summary = replay_bag(sim, out, params, progress=lambda f: step(0.15 + 0.7 * f), compress=True)
    step(0.85)
    b = solutions_from_bag(out, scenario.lever_arm_b)
    outages = scenario.gnss.outages
    entry: dict[str, Any] = {"metadata": scenario_metadata(scenario, seed)}
    for key in ("ins", "gnss", "fused"):
        entry[key] = error_stats(b.solutions[key], outages, after=after)
    entry["replay"] = {
        "wall_time_s": summary.wall_time,
        "aligned_at_s": summary.aligned_at,
        "corrections": summary.corrections_sent,
    }
    figures = {"trajectory": f"{name}_trajectory.png", "errors": f"{name}_errors.png"}
    label = name.replace("_", " ")
    assert b.truth_enu is not None and b.truth_t is not None  # simulated bags carry the truth
    plot_trajectories(
        out_dir / figures["trajectory"],
        b.truth_enu,
        b.solutions,
        f"{label}: trajectories ({entry['metadata']['imu_grade']} IMU, seed {seed})",
        outages,
        truth_t=b.truth_t,
    )
    step(0.95)
    plot_errors(
        out_dir / figures["errors"],
        b.solutions,
        f"{label}: position errors (seed {seed})",
        outages,
        after=after,
    )
    entry["figures"] = figures
    entry["bags"] = {"simulated": str(sim.relative_to(out_dir)), "output": str(out.relative_to(out_dir))}
    step(1.0)
    return entry


def _fmt(x: float | None, width: int) -> str:
    if x is None or not math.isfinite(x):
        return "-".rjust(width)
    if abs(x) >= 1e4:
        return f"{x / 1000:.1f}k".rjust(width)
    return f"{x:.2f}".rjust(width)


def format_table(summary: dict[str, Any]) -> str:
    """A compact text table of a summary: one row per scenario, horizontal errors in m."""
    head = (
        f"{'scenario':<21} {'INS rms':>9} {'GNSS rms':>9} {'fused rms':>9} {'fused max':>9} "
        f"{'outage max':>10} {'NEES_h':>7} {'in 95%':>7}"
    )
    lines = [head, "-" * len(head)]
    rows = [(name, e) for name, e in summary["scenarios"].items()]
    rows += [(f"{name} live {e['live']['rate']:g}x", e["live"]) for name, e in rows if "live" in e]
    for name, e in rows:
        f = e["fused"]
        outage = max(f["outage_max_h"], default=None)
        in95 = f.get("inside_95")
        ins = e["ins"]["rms_h"] if "ins" in e else None
        lines.append(
            f"{name:<21} {_fmt(ins, 9)} {_fmt(e['gnss']['rms_h'], 9)} {_fmt(f['rms_h'], 9)} "
            f"{_fmt(f['max_h'], 9)} {_fmt(outage, 10)} {_fmt(f.get('nees_h_mean'), 7)} "
            f"{_fmt(100 * in95 if in95 is not None else None, 7)}"
        )
    lines.append(
        f"horizontal errors in m over t >= {summary['after']:g} s; outage max: INS+GNSS; "
        "NEES_h: 2 DOF, expect ~2; in 95%: expect ~95"
    )
    return "\n".join(lines)


def run_demo(
    out_dir: Path,
    scenarios: Sequence[str] = DEMO_SCENARIOS,
    seed: int = 0,
    show_progress: bool = True,
    stdout: TextIO | None = None,
    live: Sequence[str] = LIVE_SCENARIOS,
) -> dict[str, Any]:
    """Run scenarios end to end, write figures and ``summary.json``, print a table.

    Parameters
    ----------
    out_dir : Path
        Output directory (created if missing).
    scenarios : sequence of str
        Scenario names (``config/scenarios/NAME.yaml``) or YAML paths.
    seed : int
        Seed of every run.
    show_progress : bool
        Progress bar per scenario on stderr when it is a terminal.
    stdout : text stream, optional
        Where the table goes; ``sys.stdout`` by default.
    live : sequence of str
        Of the ``scenarios``, those also run live: ``bringup`` over DDS at
        :data:`insgps_ros.demo_live.RATE` x real time, recorded by an outside
        subscriber (entry ``live`` of the scenario; needs rclpy).

    Returns
    -------
    dict
        The content of ``summary.json``.

    Raises
    ------
    FileNotFoundError
        Unknown scenario (checked for all before any is run).
    OSError
        The output directory cannot be created or written.
    """
    out_dir = Path(out_dir)
    loaded = [load_scenario(s) for s in scenarios]  # fail early, before minutes of work
    out_dir.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {
        "seed": int(seed),
        "after": AFTER,
        "units": {"errors": "m, horizontal, local ENU at the start point", "time": "s"},
        "scenarios": {},
    }
    width = max((len(s.name) for s in loaded), default=0)
    for source, scenario in zip(scenarios, loaded, strict=True):
        with Progress(1.0, scenario.name.ljust(width), enabled=show_progress) as progress:
            summary["scenarios"][scenario.name] = run_scenario(source, out_dir, seed, progress)
    for source, scenario in zip(scenarios, loaded, strict=True):
        if scenario.name in live or str(source) in live:
            from insgps_ros.demo_live import run_live

            summary["scenarios"][scenario.name]["live"] = run_live(source, out_dir, seed)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    out = sys.stdout if stdout is None else stdout
    print(format_table(summary), file=out)
    print(f"figures and summary.json in {out_dir}", file=out)
    return summary
