"""Trajectory figures: truth, INS alone, GNSS and the fused track in the map frame (the paper's Fig. 5-7)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from insgps_ros.analysis import Solution
from insgps_ros.report.style import (
    OUTAGE_COLOR,
    STYLES,
    figure_extent,
    fit_ratio,
    in_outages,
    line_style,
    metres_text,
    new_figure,
    save_figure,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes


def clipped_note(sol: Solution, fused: Solution | None) -> str:
    """Legend note of a track that leaves the plot: its largest error, else its distance from fused."""
    err = np.hypot(sol.error_enu[:, 0], sol.error_enu[:, 1])
    if np.any(np.isfinite(err)):
        return f"clipped; error up to {metres_text(float(np.nanmax(err)))}"
    if fused is not None and len(fused.t) > 1 and len(sol.t):
        ref = np.stack([np.interp(sol.t, fused.t, fused.p_enu[:, i]) for i in range(2)], axis=-1)
        inside = (sol.t >= fused.t[0]) & (sol.t <= fused.t[-1])
        if np.any(inside):
            off = np.hypot(*(sol.p_enu[inside, :2] - ref[inside]).T)
            return f"clipped; up to {metres_text(float(np.max(off)))} from INS+GPS"
    return "clipped"


def _draw_tracks(
    ax: Axes,
    truth: NDArray,
    truth_t: NDArray | None,
    solutions: Mapping[str, Solution],
    outages: tuple[tuple[float, float], ...],
    lo: NDArray,
    hi: NDArray,
    annotate: bool,
) -> None:
    """Truth, outage highlights and solutions on ``ax``, limited to the box ``lo``..``hi``."""
    if len(truth):  # a real recording has no truth
        ax.plot(truth[:, 0], truth[:, 1], zorder=2, **STYLES["truth"])
    if truth_t is not None:
        for i, (a, b) in enumerate(outages):
            sel = (truth_t >= a) & (truth_t <= b)
            label = ("GNSS outage" + ("s" if len(outages) > 1 else "")) if i == 0 else None
            ax.plot(
                truth[sel, 0],
                truth[sel, 1],
                color=OUTAGE_COLOR,
                lw=9,
                alpha=0.35,
                solid_capstyle="round",
                zorder=1,
                label=label,
            )
            if annotate and np.any(sel):
                ax.annotate(
                    f"outage {a:g}-{b:g} s",
                    tuple(truth[sel][0]),
                    xytext=(10, -14),
                    textcoords="offset points",
                    fontsize=8,
                    color="0.2",
                    bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.7", "alpha": 0.85},
                )
    for key, sol in solutions.items():
        style = line_style(key, sol)
        p = sol.p_enu[:, :2]
        if key == "ins" or sol.name == "ins":
            if np.any((p < lo) | (p > hi)):
                style["label"] = f"{style['label']} ({clipped_note(sol, solutions.get('fused'))})"
        if key == "gnss" and len(p) > 400:  # long runs: lighter dots so the tracks stay visible
            style |= {"ms": 2.5, "alpha": 0.6}
        zorder = {"gnss": 3, "fused": 4}.get(key, 2.5)
        ax.plot(p[:, 0], p[:, 1], zorder=zorder, **style)
        if key == "fused" and outages:
            sel = in_outages(sol.t, outages)
            ax.plot(
                np.where(sel, p[:, 0], np.nan),
                np.where(sel, p[:, 1], np.nan),
                color="darkred",
                lw=2.4,
                zorder=4.5,
                label="INS+GPS during outage",
            )
    start = truth[0] if len(truth) else next(iter(solutions.values())).p_enu[0, :2]
    ax.plot(*start, marker="o", ms=8, mfc="white", mec="k", ls="none", zorder=5, label="Start")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("East [m]")
    ax.set_ylabel("North [m]")
    ax.grid(True, alpha=0.4)


def plot_trajectories(
    path: str | Path,
    truth_enu: ArrayLike,
    solutions: Mapping[str, Solution],
    title: str,
    outages: Sequence[tuple[float, float]] = (),
    truth_t: ArrayLike | None = None,
    margin: float = 0.06,
    zoom: bool = True,
) -> Path:
    """The paper's trajectory figure: truth, INS alone, GPS alone and INS+GPS, East/North.

    The axes are fitted to the truth and GNSS (and INS+GNSS) extent plus a
    margin, at equal scale; an INS-alone track that leaves that area is
    clipped and its legend entry says so, with its largest error. Positions
    during GNSS outages are highlighted on the truth and the INS+GNSS track.
    With outages (and ``truth_t``) a second panel zooms on the longest one.

    Parameters
    ----------
    path : str or Path
        PNG file to write.
    truth_enu : array_like, shape (N, 2 or 3)
        True positions, local ENU, m.
    solutions : mapping of str to Solution
        Keys ``ins``, ``gnss``, ``fused`` (any subset; others get default styles).
    title : str
        Figure title.
    outages : sequence of (start, end)
        GNSS outages, s.
    truth_t : array_like, shape (N,), optional
        Times of ``truth_enu``, s; needed to highlight the truth during
        outages and for the zoom panel.
    margin : float
        Margin around the fitted extent, fraction of the larger span.
    zoom : bool
        Add the zoom panel on the longest outage.

    Returns
    -------
    Path
        The file written.
    """
    truth = np.asarray(truth_enu, dtype=float)[:, :2]
    tt = None if truth_t is None else np.asarray(truth_t, dtype=float)
    outages = tuple((float(a), float(b)) for a, b in outages)
    zoom = zoom and tt is not None and len(outages) > 0
    fit = [truth] + [solutions[k].p_enu[:, :2] for k in ("gnss", "fused") if k in solutions]
    lo, hi = figure_extent(fit, margin, 5.0)

    # Equal scale on both axes: widen the data box to the panel's shape so no space is wasted.
    if zoom:
        fig = new_figure(14.0, 7.0)
        ax, axz = fig.subplots(1, 2, width_ratios=[1.6, 1.0])
        lo, hi = fit_ratio(lo, hi, 1.3)
    else:
        fig = new_figure(9.0, 7.0)
        ax, axz = fig.add_subplot(), None
        lo, hi = fit_ratio(lo, hi, 1.3)
    _draw_tracks(ax, truth, tt, solutions, outages, lo, hi, annotate=True)
    if axz is not None:
        ax.set_title("Whole run")
    ax.legend(loc="best", fontsize=9, framealpha=0.9)

    if axz is not None and tt is not None:
        a, b = max(outages, key=lambda o: o[1] - o[0])
        pad_t = max(5.0, 0.5 * (b - a))
        win = [truth[(tt >= a - pad_t) & (tt <= b + pad_t)]]
        if "fused" in solutions:
            s = solutions["fused"]
            win.append(s.p_enu[(s.t >= a - pad_t) & (s.t <= b + pad_t), :2])
        zlo, zhi = fit_ratio(*figure_extent(win, 0.15, 3.0), 0.8)
        _draw_tracks(axz, truth, tt, solutions, outages, zlo, zhi, annotate=False)
        if "fused" in solutions:  # where the solution stands when GNSS returns
            s = solutions["fused"]
            k = int(np.searchsorted(s.t, b))
            if k < len(s.t):
                e = float(np.hypot(*s.error_enu[k, :2]))
                axz.plot(*s.p_enu[k, :2], marker="X", ms=9, color="darkred", ls="none", zorder=6)
                axz.annotate(
                    f"INS+GPS at {b:g} s\n(end of outage): {e:.1f} m off",
                    tuple(s.p_enu[k, :2]),
                    xytext=(12, 12),
                    textcoords="offset points",
                    fontsize=8.5,
                    bbox={"boxstyle": "round,pad=0.25", "fc": "white", "ec": "0.6", "alpha": 0.9},
                    arrowprops={"arrowstyle": "-", "color": "0.4"},
                )
        axz.set_title(f"Zoom on the {b - a:g} s outage ({a:g}-{b:g} s, ±{pad_t:g} s)")
    fig.suptitle(title)
    return save_figure(fig, path)
