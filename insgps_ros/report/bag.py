"""A replay's output bag as solutions (map frame from /datum), the fixes check, and ``insgps report``."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from insgps_ros.analysis import Solution
from insgps_ros.report.consistency import nees_stats
from insgps_ros.report.errors import plot_errors
from insgps_ros.report.smoothing import plot_smoothing, smoothing_comparison
from insgps_ros.report.trajectory import plot_trajectories


@dataclass
class BagSolutions:
    """What :func:`solutions_from_bag` reads from a replay's output bag.

    Attributes
    ----------
    truth_t : ndarray or None
        Stamps of ``/ground_truth/odom``, s (None if the bag has no truth).
    truth_enu : ndarray or None
        True IMU-origin position in the ``map`` frame, m.
    solutions : dict of Solution
        ``fused`` (``/odometry/filtered``), ``gnss`` (valid ``/gps/fix``), ``ins``
        (``/ins_free/odom``) and, after ``insgps replay --smooth``, ``smoothed``
        (``/odometry/smoothed``), in the ``map`` frame; errors are NaN without truth.
    outages : tuple of (start, end)
        GNSS gaps longer than 2.5 fix intervals, s.
    against_fixes : dict
        :func:`against_fixes`: the fused track against the fixes (no truth needed).
    """

    truth_t: NDArray | None
    truth_enu: NDArray | None
    solutions: dict[str, Solution]
    outages: tuple[tuple[float, float], ...]
    against_fixes: dict[str, float] = field(default_factory=dict)


def against_fixes(fused: list, fixes: list, frame: Any, lever_arm_b: Sequence[float]) -> dict[str, float]:
    """The fused solution against the GNSS fixes: what a recording without truth can tell.

    For every valid fix from the first fused output on: the horizontal distance
    between the fix and the fused antenna position (the output at the fix's
    stamp or just before it, which is the state before the fix is fused, moved
    by the lever arm), and whether it lies within 3 sigma of the fix's stated
    horizontal covariance (``sqrt`` of its larger horizontal variance).

    Returns
    -------
    dict
        ``n``, ``median_h``, ``p95_h``, ``max_h`` (m), ``inside_3sigma`` (fraction,
        NaN if no fix states a covariance); empty without fused output or fixes.
    """
    from insgps_ros.graph.types import COVARIANCE_TYPE_UNKNOWN
    from insgps_ros.nav.earth import geodetic_to_ecef
    from insgps_ros.nav.rotation import quat_to_dcm

    if not fused:
        return {}
    t_f = np.array([o.t for o in fused])
    lever = np.asarray(lever_arm_b, float)
    d_h, inside = [], []
    for f in fixes:
        if not f.is_valid() or f.t < t_f[0]:
            continue
        o = fused[int(np.searchsorted(t_f, f.t + 1e-9, side="right")) - 1]
        ant = o.position + quat_to_dcm(o.orientation_xyzw) @ lever
        d = frame.position(geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m)) - ant
        dist = float(np.hypot(d[0], d[1]))
        d_h.append(dist)
        if f.cov_type != COVARIANCE_TYPE_UNKNOWN:
            sigma = float(np.sqrt(max(f.cov_enu[0, 0], f.cov_enu[1, 1])))
            inside.append(dist <= 3.0 * sigma)
    if not d_h:
        return {}
    a = np.array(d_h)
    return {
        "n": len(a),
        "median_h": float(np.median(a)),
        "p95_h": float(np.percentile(a, 95)),
        "max_h": float(np.max(a)),
        "inside_3sigma": float(np.mean(inside)) if inside else float("nan"),
    }


def _datum_of(datums: list) -> Any:
    """The map frame from the bag's ``/datum`` (the first message), or None without one."""
    from insgps_ros.graph.frames import MapFrame

    if not datums:
        return None
    d = datums[0]
    return MapFrame.at(d.lat_rad, d.lon_rad, d.alt_m)


def _map_frame_of(fused: list, fixes: list):
    """The ``map`` datum, recovered from ``/odometry/filtered`` and ``/gps/filtered`` at one stamp."""
    from insgps_ros.graph.frames import MapFrame
    from insgps_ros.nav.earth import C_e_n, ecef_to_geodetic, geodetic_to_ecef

    o, f = fused[len(fused) // 2], fixes[len(fixes) // 2]
    r_e = geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m)
    lat, lon = f.lat_rad, f.lon_rad
    for _ in range(5):  # r0 = r_e - C_map_e p, with C at the datum; converges in a few steps
        r0 = r_e - C_e_n(lat, lon).T @ o.position
        lat, lon, alt = ecef_to_geodetic(r0)
    return MapFrame.at(float(lat), float(lon), float(alt))


def solutions_from_bag(
    bag: str | Path, lever_arm_b: Sequence[float] = (0.0, 0.0, 0.0), gnss_topic: str = "/gps/fix"
) -> BagSolutions:
    """Read the fused, GNSS-only and free-INS solutions and the truth from an output bag.

    Parameters
    ----------
    bag : str or Path
        Output of ``insgps replay``.
    lever_arm_b : sequence of float
        IMU origin to antenna, body, m: the GNSS error is taken against the
        true antenna position.
    """
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.msgs import fix_from_msg, odom_from_msg
    from insgps_ros.nav.earth import geodetic_to_ecef
    from insgps_ros.nav.rotation import quat_to_dcm

    odoms: dict[str, list] = {
        "/odometry/filtered": [],
        "/odometry/smoothed": [],
        "/ins_free/odom": [],
        "/ground_truth/odom": [],
    }
    fixes: dict[str, list] = {gnss_topic: [], "/gps/filtered": [], "/datum": []}
    with BagReader(bag) as reader:
        present = reader.topics()
        wanted = [t for t in [*odoms, *fixes] if t in present]
        for topic, _, msg in reader.messages(wanted):
            if topic in odoms:
                odoms[topic].append(odom_from_msg(msg))
            else:
                fixes[topic].append(fix_from_msg(msg))
    fused = odoms["/odometry/filtered"]
    if not fused:
        raise ValueError(
            f"{bag}: no /odometry/filtered output (not a replay output, or the filter never aligned)"
        )
    # The map frame is the bag's own (/datum, written by replay and the live fusion_node); older
    # bags: recovered from the fused output and /gps/filtered.
    frame = _datum_of(fixes["/datum"])
    if frame is None:
        if not fixes["/gps/filtered"]:
            raise ValueError(f"{bag}: no /datum (nor /gps/filtered) to place the map frame: record /datum")
        frame = _map_frame_of(fused, fixes["/gps/filtered"])

    truth = odoms["/ground_truth/odom"]
    truth_t = np.array([o.t for o in truth]) if truth else None
    truth_enu = np.array([o.position for o in truth]) if truth else None
    lever = np.asarray(lever_arm_b, float)
    truth_ant = (
        np.array([o.position + quat_to_dcm(o.orientation_xyzw) @ lever for o in truth]) if truth else None
    )

    def error(t: NDArray, p: NDArray, ref: NDArray | None) -> NDArray:
        if ref is None or truth_t is None:
            return np.full_like(p, np.nan)
        return p - np.stack([np.interp(t, truth_t, ref[:, i]) for i in range(3)], axis=-1)

    sols: dict[str, Solution] = {}
    t = np.array([o.t for o in fused])
    p = np.array([o.position for o in fused])
    cov = np.array([o.pose_cov[:3, :3] for o in fused])
    sols["fused"] = Solution("fused", t, p, error(t, p, truth_enu), cov)
    smoothed = odoms["/odometry/smoothed"]
    if smoothed:  # insgps replay --smooth
        t = np.array([o.t for o in smoothed])
        p = np.array([o.position for o in smoothed])
        cov = np.array([o.pose_cov[:3, :3] for o in smoothed])
        sols["smoothed"] = Solution("smoothed", t, p, error(t, p, truth_enu), cov)
    valid = [f for f in fixes[gnss_topic] if f.is_valid()]
    if valid:
        t = np.array([f.t for f in valid])
        p = np.array([frame.position(geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m)) for f in valid])
        sols["gnss"] = Solution("gnss", t, p, error(t, p, truth_ant), np.array([f.cov_enu for f in valid]))
    free = odoms["/ins_free/odom"]
    if free:
        t = np.array([o.t for o in free])
        p = np.array([frame.position(o.position) for o in free])
        sols["ins"] = Solution("ins", t, p, error(t, p, truth_enu))
    outages: tuple[tuple[float, float], ...] = ()
    if len(valid) > 2:
        tf = np.array([f.t for f in valid])
        gaps = np.diff(tf)
        nominal = float(np.median(gaps))
        outages = tuple((float(tf[i]), float(tf[i + 1])) for i in np.flatnonzero(gaps > 2.5 * nominal))
    checked = against_fixes(fused, fixes[gnss_topic], frame, lever)
    return BagSolutions(truth_t, truth_enu, sols, outages, checked)


def report_bag(
    bag: str | Path,
    out_dir: str | Path,
    lever_arm_b: Sequence[float] = (0.0, 0.0, 0.0),
    title: str | None = None,
    after: float = 30.0,
    gnss_topic: str = "/gps/fix",
) -> dict[str, Any]:
    """Figures and error statistics of a replay's output bag (``insgps report``).

    Writes ``OUT/<name>_trajectory.png``, ``OUT/<name>_errors.png`` (with truth)
    and ``OUT/<name>_report.json``; returns the statistics: per solution
    :func:`insgps_ros.analysis.error_stats` when the bag has truth. With a
    smoothed solution (``insgps replay --smooth``) also its NEES,
    ``smoothing`` (:func:`smoothing_comparison`: forward and smoothed side by
    side) and ``OUT/<name>_smoothing.png`` (:func:`plot_smoothing`).
    """
    from insgps_ros.analysis import error_stats

    bag, out_dir = Path(bag), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    b = solutions_from_bag(bag, lever_arm_b, gnss_topic)
    name = title or bag.name
    t0 = float(b.solutions["fused"].t[0]) if b.truth_t is None else float(b.truth_t[0])
    shifted = {k: Solution(s.name, s.t - t0, s.p_enu, s.error_enu, s.cov_enu) for k, s in b.solutions.items()}
    outages = tuple((a - t0, c - t0) for a, c in b.outages)
    stats: dict[str, Any] = {"bag": str(bag), "outages": [list(o) for o in outages], "t0": t0}
    if b.against_fixes:
        stats["fused_vs_fixes"] = b.against_fixes
    if b.truth_enu is not None:
        for key, sol in shifted.items():
            stats[key] = error_stats(sol, outages, after=after)
        if "smoothed" in shifted:
            stats["smoothed"] |= nees_stats(shifted["smoothed"], after)
            stats["smoothing"] = smoothing_comparison(shifted["fused"], shifted["smoothed"], outages, after)
    truth_enu = b.truth_enu if b.truth_enu is not None else np.zeros((0, 3))
    label = name.replace("_", " ")
    figures = {"trajectory": f"{name}_trajectory.png"}
    plot_trajectories(
        out_dir / figures["trajectory"],
        truth_enu,
        shifted,
        f"{label}: trajectories",
        outages,
        truth_t=None if b.truth_t is None else b.truth_t - t0,
    )
    if b.truth_enu is not None:
        figures["errors"] = f"{name}_errors.png"
        plot_errors(out_dir / figures["errors"], shifted, f"{label}: position errors", outages, after=after)
        if "smoothed" in shifted:
            figures["smoothing"] = f"{name}_smoothing.png"
            plot_smoothing(
                out_dir / figures["smoothing"],
                shifted["fused"],
                shifted["smoothed"],
                f"{label}: forward filter and smoother",
                outages,
                after=after,
            )
    stats["figures"] = figures
    (out_dir / f"{name}_report.json").write_text(json.dumps(stats, indent=2) + "\n")
    return stats
