"""Forward against smoothed: the comparison table and its figure."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from insgps_ros.analysis import Solution
from insgps_ros.report.consistency import nees_stats
from insgps_ros.report.style import (
    SIGMA,
    STYLES,
    horizontal_of,
    horizontal_sigma,
    line_style,
    metres_text,
    new_figure,
    rms_of,
    save_figure,
    shade_outages,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes


def smoothing_comparison(
    forward: Solution,
    smoothed: Solution,
    outages: Sequence[tuple[float, float]] = (),
    after: float = 30.0,
) -> dict[str, Any]:
    """Forward and smoothed horizontal errors side by side, m.

    Returns
    -------
    dict
        ``rms_h`` and ``nees_h_mean`` as ``[forward, smoothed]`` over ``t >= after``,
        ``rms_ratio`` (smoothed / forward), and per outage ``start``, ``end``,
        ``max_h`` and ``rms_h`` as ``[forward, smoothed]`` with their ratios.
    """
    fwd_nees = nees_stats(forward, after)["nees_h_mean"] if forward.cov_enu is not None else float("nan")
    sel_f, sel_s = forward.t >= after, smoothed.t >= after
    rms = [rms_of(horizontal_of(forward)[sel_f]), rms_of(horizontal_of(smoothed)[sel_s])]
    out: dict[str, Any] = {
        "rms_h": rms,
        "rms_ratio": rms[1] / rms[0] if rms[0] > 0 else float("nan"),
        "nees_h_mean": [fwd_nees, nees_stats(smoothed, after)["nees_h_mean"]],
        "outages": [],
    }
    for a, b in outages:
        row: dict[str, Any] = {"start": a, "end": b}
        for key, fn in (("max_h", lambda x: float(np.max(x, initial=0.0))), ("rms_h", rms_of)):
            vals = [fn(horizontal_of(s)[(s.t >= a) & (s.t <= b)]) for s in (forward, smoothed)]
            row[key] = vals
            row[key.replace("_h", "_ratio")] = vals[1] / vals[0] if vals[0] > 0 else float("nan")
        out["outages"].append(row)
    return out


def _moving_mean(t: NDArray, x: NDArray, window: float) -> NDArray:
    """Centred moving mean of ``x`` over ``window`` seconds (sample count from the median interval)."""
    if len(x) < 3:
        return x
    dt = float(np.median(np.diff(t)))
    n = int(max(1, min(len(x), round(window / max(dt, 1e-9)))))
    c = np.concatenate([[0.0], np.cumsum(x)])
    half = n // 2
    lo = np.clip(np.arange(len(x)) - half, 0, len(x))
    hi = np.clip(np.arange(len(x)) + n - half, 0, len(x))
    return (c[hi] - c[lo]) / (hi - lo)


def plot_smoothing(
    path: str | Path,
    forward: Solution,
    smoothed: Solution,
    title: str,
    outages: Sequence[tuple[float, float]] = (),
    after: float = 30.0,
    nees_window: float = 10.0,
) -> Path:
    """Forward filter against the smoother: horizontal errors with their 3-sigma bounds, and NEES.

    Panels: the whole run (both horizontal errors, both bounds
    ``3 sqrt(P_EE + P_NN)``, outages shaded); one zoom per GNSS outage (up to
    three, the longest ones) with the forward and smoothed maxima; the
    horizontal NEES of both, moving mean over ``nees_window`` s (2 expected).
    Legend entries give the RMS over ``t >= after``.

    Parameters
    ----------
    path : str or Path
        PNG file to write.
    forward, smoothed : Solution
        ``/odometry/filtered`` and ``/odometry/smoothed`` with their covariances.
    title : str
        Figure title.
    outages : sequence of (start, end)
        GNSS outages, s.
    after : float
        Start of the RMS window, s.
    nees_window : float
        Width of the NEES moving mean, s.

    Returns
    -------
    Path
        The file written.
    """
    from insgps_ros.analysis import horizontal_nees

    outages = tuple((float(a), float(b)) for a, b in outages)
    zooms = sorted(sorted(outages, key=lambda o: o[0] - o[1])[:3])
    sols = (("fused", forward), ("smoothed", smoothed))
    mosaic = [["run"] * max(1, len(zooms))]
    if zooms:
        mosaic.append([f"z{i}" for i in range(len(zooms))])
    mosaic.append(["nees"] * max(1, len(zooms)))
    fig = new_figure(11.0, 10.0 if zooms else 7.0)
    axes = fig.subplot_mosaic(mosaic, height_ratios=[1.2, 1.0, 0.8] if zooms else [1.2, 0.8])

    def draw(ax: Axes, lo: float, hi: float, legend: bool) -> float:
        top = 1.0
        for key, sol in sols:
            st = line_style(key, sol)
            sel = (sol.t >= lo) & (sol.t <= hi)
            h = horizontal_of(sol)
            if legend:
                st["label"] = f"{st['label']} (RMS t ≥ {after:g} s: {metres_text(rms_of(h[sol.t >= after]))})"
            ax.plot(sol.t[sel], h[sel], **st)
            top = max(top, float(np.max(h[sel], initial=0.0)))
            if sol.cov_enu is not None:
                bound = 3.0 * horizontal_sigma(sol)
                ax.plot(
                    sol.t[sel],
                    bound[sel],
                    color=st["color"],
                    ls="--",
                    lw=0.8,
                    label=f"{STYLES[key]['label']} 3{SIGMA}" if legend else None,
                )
                in_win = sel & (sol.t >= min(after, hi))
                top = max(top, float(np.max(bound[in_win], initial=0.0)))
        shade_outages(ax, outages, label=legend)
        ax.set_xlim(lo, hi)
        ax.set_ylim(0.0, 1.3 * top)
        ax.grid(True, alpha=0.4)
        return top

    t_end = float(max(forward.t[-1], smoothed.t[-1])) if len(forward.t) else 1.0
    ax = axes["run"]
    draw(ax, 0.0, t_end, legend=True)
    ax.set_ylabel("Horizontal error [m]")
    ax.set_title(f"Horizontal position error and 3{SIGMA} bound: forward filter and smoother")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9, ncol=2)
    for i, (a, b) in enumerate(zooms):
        ax = axes[f"z{i}"]
        pad = max(5.0, 0.5 * (b - a))
        draw(ax, a - pad, b + pad, legend=False)
        m = [float(np.max(horizontal_of(s)[(s.t >= a) & (s.t <= b)], initial=0.0)) for _, s in sols]
        ax.set_title(
            f"Outage {a:g}-{b:g} s: max {metres_text(m[0])} forward, {metres_text(m[1])} smoothed", fontsize=9
        )
        ax.set_xlabel("Time [s]")
        if i == 0:
            ax.set_ylabel("Horizontal error [m]")
    ax = axes["nees"]
    top = 4.0
    for key, sol in sols:
        if sol.cov_enu is None:
            continue
        nees = horizontal_nees(sol)
        mean = float(np.mean(nees[sol.t >= after])) if np.any(sol.t >= after) else float("nan")
        smooth = _moving_mean(sol.t, nees, nees_window)
        st = line_style(key, sol) | {"label": f"{STYLES[key]['label']} (mean t ≥ {after:g} s: {mean:.2f})"}
        ax.plot(sol.t, smooth, **st)
        sel = sol.t >= after
        if np.any(sel):
            top = max(top, float(np.percentile(smooth[sel], 99.5)))
    ax.axhline(2.0, color="tab:green", ls="--", lw=1.0, label="expected = 2")
    shade_outages(ax, outages, label=False)
    ax.set_xlim(0.0, t_end)
    ax.set_ylim(0.0, 1.2 * top)
    ax.set_xlabel("Time [s]")
    ax.set_ylabel(f"NEES (2 DOF), {nees_window:g} s mean")
    ax.set_title("Consistency: horizontal NEES")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.suptitle(title)
    return save_figure(fig, path)
