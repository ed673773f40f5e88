"""Position-error figures: horizontal, INS alone, East and North with the filter's 3-sigma bounds."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from insgps_ros.analysis import Solution
from insgps_ros.report.style import (
    SIGMA,
    horizontal_sigma,
    line_style,
    metres_text,
    new_figure,
    rms_after,
    save_figure,
    shade_outages,
)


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
    fig = new_figure(9.0, 10.0)
    axes = fig.subplots(4, 1, sharex=True, height_ratios=[1.3, 1.0, 1.0, 1.0])
    ins, gnss, fused = (solutions.get(k) for k in ("ins", "gnss", "fused"))
    rms_note = f"RMS t ≥ {after:g} s"

    def h(sol: Solution) -> NDArray:
        return np.hypot(sol.error_enu[:, 0], sol.error_enu[:, 1])

    def label(key: str, sol: Solution, cols: slice | int = slice(0, 2)) -> str:
        return f"{line_style(key, sol)['label']} ({rms_note}: {metres_text(rms_after(sol, after, cols))})"

    # 1: horizontal, linear.
    ax = axes[0]
    top = 1.0
    if gnss is not None:
        st = line_style("gnss", gnss) | {"label": label("gnss", gnss), "ms": 3.0}
        if len(gnss.t) > 400:  # long runs: lighter dots so the filter's curves stay visible
            st |= {"ms": 2.2, "alpha": 0.6}
        ax.plot(gnss.t, h(gnss), **st)
        top = max(top, float(np.percentile(h(gnss), 99.5)))
    if fused is not None:
        ax.plot(fused.t, h(fused), **(line_style("fused", fused) | {"label": label("fused", fused)}))
        top = max(top, float(np.max(h(fused))))
        if fused.cov_enu is not None:
            bound = 3.0 * horizontal_sigma(fused)
            ax.plot(
                fused.t,
                bound,
                color="tab:red",
                ls="--",
                lw=0.8,
                label=f"INS+GPS 3{SIGMA}: 3\u221a(P_EE+P_NN)",
            )
            top = max(top, float(np.max(bound[fused.t >= min(after, fused.t[-1])])))
    shade_outages(ax, outages)
    ax.set_ylim(0.0, 1.35 * top)  # headroom for the legend
    ax.set_ylabel("Horizontal error [m]")
    ax.set_title("Horizontal position error")

    # 2: INS alone, log.
    ax = axes[1]
    if ins is not None:
        ax.semilogy(
            ins.t, np.maximum(h(ins), 1e-3), **(line_style("ins", ins) | {"label": label("ins", ins)})
        )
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
    shade_outages(ax, outages, label=False)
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
                    fused.t, -s3, s3, color="tab:red", alpha=0.13, lw=0, label=f"INS+GPS \u00b13{SIGMA}"
                )
                ax.plot(fused.t, s3, color="tab:red", lw=0.6, alpha=0.7)
                ax.plot(fused.t, -s3, color="tab:red", lw=0.6, alpha=0.7)
                lim = max(lim, float(np.max(s3[fused.t >= min(after, fused.t[-1])])))
        shade_outages(ax, outages, label=False)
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
    return save_figure(fig, path)
