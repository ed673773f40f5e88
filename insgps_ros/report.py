"""Figures of a run: trajectories, position errors with the filter's bounds, Monte Carlo NEES.

All figures are drawn on a bare :class:`matplotlib.figure.Figure` with the Agg
canvas: no pyplot, no display, no global state, so they can be made from any
thread or a headless machine. Positions and errors are the ones of
:class:`insgps_ros.analysis.Solution`: local ENU at the start point, m; time s.

Solutions are passed as a mapping whose keys pick the style: ``ins`` (INS
alone), ``gnss`` (GNSS alone) and ``fused`` (INS+GNSS), as in the paper's
figures (truth blue, INS green, GPS black dots, INS+GPS red). Other keys are
drawn with the default colour cycle.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import ArrayLike, NDArray

from insgps_ros.analysis import Solution

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = [
    "STYLES",
    "BagSolutions",
    "horizontal_sigma",
    "plot_errors",
    "plot_nees",
    "plot_smoothing",
    "plot_trajectories",
    "report_bag",
    "smoothing_comparison",
    "solutions_from_bag",
]

#: Line style and legend name per solution key (the paper's colours).
STYLES: dict[str, dict[str, Any]] = {
    "truth": {"color": "tab:blue", "lw": 2.0, "label": "Truth"},
    "ins": {"color": "tab:green", "lw": 1.3, "label": "INS alone"},
    "gnss": {"color": "black", "marker": ".", "ls": "none", "ms": 3.5, "label": "GPS alone"},
    "fused": {"color": "tab:red", "lw": 1.3, "label": "INS+GPS"},
    "smoothed": {"color": "tab:purple", "lw": 1.3, "label": "INS+GPS smoothed"},
}
_OUTAGE_COLOR = "tab:orange"
_DPI = 120
_SIGMA = "\u03c3"


def _style(key: str, sol: Solution | None = None) -> dict[str, Any]:
    style = STYLES.get(key) or (STYLES.get(sol.name) if sol is not None else None)
    return dict(style) if style else {"label": key}


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=_DPI)
    return path


def _shade_outages(ax: Axes, outages: Sequence[tuple[float, float]], label: bool = True) -> None:
    for i, (a, b) in enumerate(outages):
        ax.axvspan(a, b, color="0.6", alpha=0.25, lw=0, label="GNSS outage" if (label and i == 0) else None)


def horizontal_sigma(sol: Solution) -> NDArray:
    """Horizontal 1-sigma radius ``sqrt(P_EE + P_NN)`` of a solution's covariance, m."""
    if sol.cov_enu is None:
        raise ValueError(f"solution {sol.name!r} has no covariance")
    return np.sqrt(sol.cov_enu[:, 0, 0] + sol.cov_enu[:, 1, 1])


def _rms_after(sol: Solution, after: float, cols: slice | int = slice(0, 2)) -> float:
    sel = sol.t >= after
    if not np.any(sel):
        return float("nan")
    e = sol.error_enu[sel][:, cols]
    e2 = np.sum(e**2, axis=1) if e.ndim == 2 else e**2
    return float(np.sqrt(np.mean(e2)))


def _metres(x: float) -> str:
    """A distance for a label: ``2.68 m``, ``370 m``, ``17.6 km``."""
    if not np.isfinite(x):
        return "n/a"
    if abs(x) >= 1000.0:
        return f"{x / 1000.0:.1f} km"
    return f"{x:.0f} m" if abs(x) >= 100.0 else f"{x:.2f} m"


def _in_outages(t: NDArray, outages: Sequence[tuple[float, float]]) -> NDArray:
    mask = np.zeros(len(t), dtype=bool)
    for a, b in outages:
        mask |= (t >= a) & (t <= b)
    return mask


# ------------------------------------------------------------------------------------------------
# Trajectories
# ------------------------------------------------------------------------------------------------
def _extent(points: Sequence[NDArray], margin: float, min_pad: float) -> tuple[NDArray, NDArray]:
    pts = np.concatenate([p for p in points if len(p)])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = margin * max(float(np.max(hi - lo)), 1.0) + min_pad
    return lo - pad, hi + pad


def _fit_ratio(lo: NDArray, hi: NDArray, ratio: float) -> tuple[NDArray, NDArray]:
    """Widen the shorter side of a box about its centre so that ``width / height == ratio``."""
    c, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    if half[0] < ratio * half[1]:
        half[0] = ratio * half[1]
    else:
        half[1] = half[0] / ratio
    return c - half, c + half


def clipped_note(sol: Solution, fused: Solution | None) -> str:
    """Legend note of a track that leaves the plot: its largest error, else its distance from fused."""
    err = np.hypot(sol.error_enu[:, 0], sol.error_enu[:, 1])
    if np.any(np.isfinite(err)):
        return f"clipped; error up to {_metres(float(np.nanmax(err)))}"
    if fused is not None and len(fused.t) > 1 and len(sol.t):
        ref = np.stack([np.interp(sol.t, fused.t, fused.p_enu[:, i]) for i in range(2)], axis=-1)
        inside = (sol.t >= fused.t[0]) & (sol.t <= fused.t[-1])
        if np.any(inside):
            off = np.hypot(*(sol.p_enu[inside, :2] - ref[inside]).T)
            return f"clipped; up to {_metres(float(np.max(off)))} from INS+GPS"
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
                color=_OUTAGE_COLOR,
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
        style = _style(key, sol)
        p = sol.p_enu[:, :2]
        if key == "ins" or sol.name == "ins":
            if np.any((p < lo) | (p > hi)):
                style["label"] = f"{style['label']} ({clipped_note(sol, solutions.get('fused'))})"
        if key == "gnss" and len(p) > 400:  # long runs: lighter dots so the tracks stay visible
            style |= {"ms": 2.5, "alpha": 0.6}
        zorder = {"gnss": 3, "fused": 4}.get(key, 2.5)
        ax.plot(p[:, 0], p[:, 1], zorder=zorder, **style)
        if key == "fused" and outages:
            sel = _in_outages(sol.t, outages)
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
    lo, hi = _extent(fit, margin, 5.0)

    # Equal scale on both axes: widen the data box to the panel's shape so no space is wasted.
    if zoom:
        fig = _new_figure(14.0, 7.0)
        ax, axz = fig.subplots(1, 2, width_ratios=[1.6, 1.0])
        lo, hi = _fit_ratio(lo, hi, 1.3)
    else:
        fig = _new_figure(9.0, 7.0)
        ax, axz = fig.add_subplot(), None
        lo, hi = _fit_ratio(lo, hi, 1.3)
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
        zlo, zhi = _fit_ratio(*_extent(win, 0.15, 3.0), 0.8)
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
    return _save(fig, path)


# ------------------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------------------
def plot_errors(
    path: str | Path,
    solutions: Mapping[str, Solution],
    title: str,
    outages: Sequence[tuple[float, float]] = (),
    after: float = 30.0,
) -> Path:
    """Position errors in time: horizontal, INS alone (log scale), East and North with 3-sigma bounds.

    Four panels sharing the time axis:

    1. horizontal error of GNSS alone and INS+GNSS, with the filter's bound
       ``3 sqrt(P_EE + P_NN)``;
    2. horizontal error of INS alone on a log axis (it diverges), INS+GNSS
       and GNSS for scale;
    3. East error of INS+GNSS with ``+-3 sqrt(P_EE)`` (and GNSS);
    4. North error of INS+GNSS with ``+-3 sqrt(P_NN)`` (and GNSS).

    GNSS outages are shaded. Legend entries give the RMS over ``t >= after``.

    Parameters
    ----------
    path : str or Path
        PNG file to write.
    solutions : mapping of str to Solution
        Keys ``ins``, ``gnss``, ``fused`` (any subset).
    title : str
        Figure title.
    outages : sequence of (start, end)
        GNSS outages, s.
    after : float
        Start of the RMS window (the filter's convergence), s.

    Returns
    -------
    Path
        The file written.
    """
    outages = tuple((float(a), float(b)) for a, b in outages)
    fig = _new_figure(9.0, 10.0)
    axes = fig.subplots(4, 1, sharex=True, height_ratios=[1.3, 1.0, 1.0, 1.0])
    ins, gnss, fused = (solutions.get(k) for k in ("ins", "gnss", "fused"))
    rms_note = f"RMS t ≥ {after:g} s"

    def h(sol: Solution) -> NDArray:
        return np.hypot(sol.error_enu[:, 0], sol.error_enu[:, 1])

    def label(key: str, sol: Solution, cols: slice | int = slice(0, 2)) -> str:
        return f"{_style(key, sol)['label']} ({rms_note}: {_metres(_rms_after(sol, after, cols))})"

    # 1: horizontal, linear.
    ax = axes[0]
    top = 1.0
    if gnss is not None:
        st = _style("gnss", gnss) | {"label": label("gnss", gnss), "ms": 3.0}
        if len(gnss.t) > 400:  # long runs: lighter dots so the filter's curves stay visible
            st |= {"ms": 2.2, "alpha": 0.6}
        ax.plot(gnss.t, h(gnss), **st)
        top = max(top, float(np.percentile(h(gnss), 99.5)))
    if fused is not None:
        ax.plot(fused.t, h(fused), **(_style("fused", fused) | {"label": label("fused", fused)}))
        top = max(top, float(np.max(h(fused))))
        if fused.cov_enu is not None:
            bound = 3.0 * horizontal_sigma(fused)
            ax.plot(
                fused.t,
                bound,
                color="tab:red",
                ls="--",
                lw=0.8,
                label=f"INS+GPS 3{_SIGMA}: 3\u221a(P_EE+P_NN)",
            )
            top = max(top, float(np.max(bound[fused.t >= min(after, fused.t[-1])])))
    _shade_outages(ax, outages)
    ax.set_ylim(0.0, 1.35 * top)  # headroom for the legend
    ax.set_ylabel("Horizontal error [m]")
    ax.set_title("Horizontal position error")

    # 2: INS alone, log.
    ax = axes[1]
    if ins is not None:
        ax.semilogy(ins.t, np.maximum(h(ins), 1e-3), **(_style("ins", ins) | {"label": label("ins", ins)}))
    if fused is not None:
        ax.semilogy(fused.t, np.maximum(h(fused), 1e-3), color="tab:red", lw=0.8, alpha=0.7, label="INS+GPS")
    if gnss is not None:
        ax.semilogy(
            gnss.t,
            np.maximum(h(gnss), 1e-3),
            color="black",
            marker=".",
            ls="none",
            ms=2.0,
            alpha=0.5,
            label="GPS alone",
        )
    _shade_outages(ax, outages, label=False)
    ax.set_ylim(bottom=0.1)
    ax.set_ylabel("Horizontal error [m]\n(log scale)")
    ax.set_title("INS alone (free inertial) against the integrated solution")

    # 3, 4: East and North with +-3 sigma.
    for ax, i, name in ((axes[2], 0, "East"), (axes[3], 1, "North")):
        lim = 1.0
        if gnss is not None:
            ax.plot(
                gnss.t,
                gnss.error_enu[:, i],
                color="black",
                marker=".",
                ls="none",
                ms=2.5,
                alpha=0.45,
                label=label("gnss", gnss, i),
            )
            lim = max(lim, float(np.percentile(np.abs(gnss.error_enu[:, i]), 99.5)))
        if fused is not None:
            ax.plot(fused.t, fused.error_enu[:, i], color="tab:red", lw=1.1, label=label("fused", fused, i))
            lim = max(lim, float(np.max(np.abs(fused.error_enu[:, i]))))
            if fused.cov_enu is not None:
                s3 = 3.0 * np.sqrt(fused.cov_enu[:, i, i])
                ax.fill_between(
                    fused.t, -s3, s3, color="tab:red", alpha=0.13, lw=0, label=f"INS+GPS \u00b13{_SIGMA}"
                )
                ax.plot(fused.t, s3, color="tab:red", lw=0.6, alpha=0.7)
                ax.plot(fused.t, -s3, color="tab:red", lw=0.6, alpha=0.7)
                lim = max(lim, float(np.max(s3[fused.t >= min(after, fused.t[-1])])))
        _shade_outages(ax, outages, label=False)
        ax.axhline(0.0, color="0.3", lw=0.6)
        ax.set_ylim(-1.15 * lim, 1.5 * lim)  # headroom for the legend
        ax.set_ylabel(f"{name} error [m]")
        ax.set_title(f"{name} position error")

    for ax in axes:
        ax.grid(True, alpha=0.4, which="major")
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9, ncol=3)
    t_end = max((s.t[-1] for s in (ins, gnss, fused) if s is not None), default=1.0)
    axes[-1].set_xlim(0.0, t_end)
    axes[-1].set_xlabel("Time [s]")
    fig.suptitle(title)
    return _save(fig, path)


# ------------------------------------------------------------------------------------------------
# Monte Carlo consistency
# ------------------------------------------------------------------------------------------------
def nees_band(dof: int, n_runs: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square interval of the mean NEES over ``n_runs`` runs.

    ``n_runs * mean`` is chi-square with ``n_runs * dof`` degrees of freedom
    for a consistent filter (Bar-Shalom, ch. 5.4).
    """
    from scipy.stats import chi2

    alpha = 1.0 - confidence
    k = n_runs * dof
    return float(chi2.ppf(alpha / 2, k) / n_runs), float(chi2.ppf(1 - alpha / 2, k) / n_runs)


def plot_nees(
    path: str | Path,
    t: ArrayLike,
    nees_mean: ArrayLike,
    dof: int = 2,
    n_runs: int = 1,
    title: str = "Filter consistency: mean horizontal NEES",
    outages: Sequence[tuple[float, float]] = (),
) -> Path:
    """Mean NEES against time with its chi-square 95 % band.

    Parameters
    ----------
    path : str or Path
        PNG file to write.
    t : array_like, shape (N,)
        Times, s.
    nees_mean : array_like, shape (N,)
        NEES averaged over the Monte Carlo runs at each time.
    dof : int
        Degrees of freedom of one NEES sample (2 for horizontal position).
    n_runs : int
        Number of runs averaged (sets the width of the band).
    title : str
        Figure title.
    outages : sequence of (start, end)
        GNSS outages to shade, s.

    Returns
    -------
    Path
        The file written.
    """
    t = np.asarray(t, dtype=float)
    nees = np.asarray(nees_mean, dtype=float)
    lo, hi = nees_band(dof, n_runs)
    inside = float(np.mean((nees >= lo) & (nees <= hi))) if len(nees) else float("nan")
    fig = _new_figure(9.0, 5.0)
    ax = fig.add_subplot()
    ax.axhspan(
        lo,
        hi,
        color="tab:green",
        alpha=0.15,
        lw=0,
        label=f"95 % band, {n_runs} run{'s' if n_runs != 1 else ''}: [{lo:.2f}, {hi:.2f}]",
    )
    ax.axhline(dof, color="tab:green", lw=1.2, ls="--", label=f"expected = {dof}")
    ax.plot(
        t,
        nees,
        color="tab:red",
        lw=1.0,
        label=f"mean NEES (time average {np.mean(nees):.2f}, {100 * inside:.0f} % inside band)",
    )
    _shade_outages(ax, tuple(outages))
    top = max(hi * 1.5, float(np.percentile(nees, 99.5)) * 1.1 if len(nees) else 1.0)
    ax.set_ylim(0.0, top)
    if len(t):
        ax.set_xlim(t[0], t[-1])
    ax.set_xlabel("Time [s]")
    ax.set_ylabel(f"NEES ({dof} DOF) [-]")
    ax.set_title(title)
    ax.grid(True, alpha=0.4)
    ax.legend(loc="upper right", fontsize=9, framealpha=0.9)
    return _save(fig, path)


# ------------------------------------------------------------------------------------------------
# Forward filter and smoother side by side
# ------------------------------------------------------------------------------------------------
def _consistency(sol: Solution, after: float) -> dict[str, float]:
    """Horizontal NEES statistics over ``t >= after`` (as :func:`insgps_ros.analysis.error_stats`)."""
    from insgps_ros.analysis import horizontal_nees
    from insgps_ros.nav.ekf import chi2_threshold

    nees = horizontal_nees(sol)[sol.t >= after]
    if not len(nees):
        return {"nees_h_mean": float("nan"), "inside_2sigma": float("nan"), "inside_95": float("nan")}
    return {
        "nees_h_mean": float(np.mean(nees)),
        "inside_2sigma": float(np.mean(nees < 4.0)),
        "inside_95": float(np.mean(nees < chi2_threshold(0.95, 2))),
    }


def _h(sol: Solution) -> NDArray:
    return np.hypot(sol.error_enu[:, 0], sol.error_enu[:, 1])


def _rms(x: NDArray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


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
    fwd_nees = _consistency(forward, after)["nees_h_mean"] if forward.cov_enu is not None else float("nan")
    sel_f, sel_s = forward.t >= after, smoothed.t >= after
    rms = [_rms(_h(forward)[sel_f]), _rms(_h(smoothed)[sel_s])]
    out: dict[str, Any] = {
        "rms_h": rms,
        "rms_ratio": rms[1] / rms[0] if rms[0] > 0 else float("nan"),
        "nees_h_mean": [fwd_nees, _consistency(smoothed, after)["nees_h_mean"]],
        "outages": [],
    }
    for a, b in outages:
        row: dict[str, Any] = {"start": a, "end": b}
        for key, fn in (("max_h", lambda x: float(np.max(x, initial=0.0))), ("rms_h", _rms)):
            vals = [fn(_h(s)[(s.t >= a) & (s.t <= b)]) for s in (forward, smoothed)]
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
    fig = _new_figure(11.0, 10.0 if zooms else 7.0)
    axes = fig.subplot_mosaic(mosaic, height_ratios=[1.2, 1.0, 0.8] if zooms else [1.2, 0.8])

    def draw(ax: Axes, lo: float, hi: float, legend: bool) -> float:
        top = 1.0
        for key, sol in sols:
            st = _style(key, sol)
            sel = (sol.t >= lo) & (sol.t <= hi)
            h = _h(sol)
            if legend:
                st["label"] = f"{st['label']} (RMS t ≥ {after:g} s: {_metres(_rms(h[sol.t >= after]))})"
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
                    label=f"{STYLES[key]['label']} 3{_SIGMA}" if legend else None,
                )
                in_win = sel & (sol.t >= min(after, hi))
                top = max(top, float(np.max(bound[in_win], initial=0.0)))
        _shade_outages(ax, outages, label=legend)
        ax.set_xlim(lo, hi)
        ax.set_ylim(0.0, 1.3 * top)
        ax.grid(True, alpha=0.4)
        return top

    t_end = float(max(forward.t[-1], smoothed.t[-1])) if len(forward.t) else 1.0
    ax = axes["run"]
    draw(ax, 0.0, t_end, legend=True)
    ax.set_ylabel("Horizontal error [m]")
    ax.set_title(f"Horizontal position error and 3{_SIGMA} bound: forward filter and smoother")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9, ncol=2)
    for i, (a, b) in enumerate(zooms):
        ax = axes[f"z{i}"]
        pad = max(5.0, 0.5 * (b - a))
        draw(ax, a - pad, b + pad, legend=False)
        m = [float(np.max(_h(s)[(s.t >= a) & (s.t <= b)], initial=0.0)) for _, s in sols]
        ax.set_title(
            f"Outage {a:g}-{b:g} s: max {_metres(m[0])} forward, {_metres(m[1])} smoothed", fontsize=9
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
        st = _style(key, sol) | {"label": f"{STYLES[key]['label']} (mean t ≥ {after:g} s: {mean:.2f})"}
        ax.plot(sol.t, smooth, **st)
        sel = sol.t >= after
        if np.any(sel):
            top = max(top, float(np.percentile(smooth[sel], 99.5)))
    ax.axhline(2.0, color="tab:green", ls="--", lw=1.0, label="expected = 2")
    _shade_outages(ax, outages, label=False)
    ax.set_xlim(0.0, t_end)
    ax.set_ylim(0.0, 1.2 * top)
    ax.set_xlabel("Time [s]")
    ax.set_ylabel(f"NEES (2 DOF), {nees_window:g} s mean")
    ax.set_title("Consistency: horizontal NEES")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.suptitle(title)
    return _save(fig, path)


# ------------------------------------------------------------------------------------------------
# Reports from output bags (``insgps report``)
# ------------------------------------------------------------------------------------------------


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
    from insgps_ros.graph.msgs import COVARIANCE_TYPE_UNKNOWN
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
            stats["smoothed"] |= _consistency(shifted["smoothed"], after)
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
