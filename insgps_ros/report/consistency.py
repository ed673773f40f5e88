"""Consistency figures and statistics: NEES against its chi-square band (Monte Carlo and one run)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from insgps_ros.analysis import Solution
from insgps_ros.report.style import new_figure, save_figure, shade_outages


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
    fig = new_figure(9.0, 5.0)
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
    shade_outages(ax, tuple(outages))
    top = max(hi * 1.5, float(np.percentile(nees, 99.5)) * 1.1 if len(nees) else 1.0)
    ax.set_ylim(0.0, top)
    if len(t):
        ax.set_xlim(t[0], t[-1])
    ax.set_xlabel("Time [s]")
    ax.set_ylabel(f"NEES ({dof} DOF) [-]")
    ax.set_title(title)
    ax.grid(True, alpha=0.4)
    ax.legend(loc="upper right", fontsize=9, framealpha=0.9)
    return save_figure(fig, path)


# ------------------------------------------------------------------------------------------------
# Forward filter and smoother side by side
# ------------------------------------------------------------------------------------------------
def nees_stats(sol: Solution, after: float) -> dict[str, float]:
    """Horizontal NEES statistics over ``t >= after`` (as :func:`insgps_ros.analysis.error_stats`)."""
    from insgps_ros.analysis import horizontal_nees
    from insgps_ros.nav.chi2 import chi2_threshold

    nees = horizontal_nees(sol)[sol.t >= after]
    if not len(nees):
        return {"nees_h_mean": float("nan"), "inside_2sigma": float("nan"), "inside_95": float("nan")}
    return {
        "nees_h_mean": float(np.mean(nees)),
        "inside_2sigma": float(np.mean(nees < 4.0)),
        "inside_95": float(np.mean(nees < chi2_threshold(0.95, 2))),
    }
