"""Shared drawing and statistics helpers of the report figures: styles, figure, outage shading, RMS."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from insgps_ros.analysis import Solution

if TYPE_CHECKING:
    from matplotlib.axes import Axes


#: Line style and legend name per solution key (the paper's colours).
STYLES: dict[str, dict[str, Any]] = {
    "truth": {"color": "tab:blue", "lw": 2.0, "label": "Truth"},
    "ins": {"color": "tab:green", "lw": 1.3, "label": "INS alone"},
    "gnss": {"color": "black", "marker": ".", "ls": "none", "ms": 3.5, "label": "GPS alone"},
    "fused": {"color": "tab:red", "lw": 1.3, "label": "INS+GPS"},
    "smoothed": {"color": "tab:purple", "lw": 1.3, "label": "INS+GPS smoothed"},
}


OUTAGE_COLOR = "tab:orange"


DPI = 120


SIGMA = "\u03c3"


def line_style(key: str, sol: Solution | None = None) -> dict[str, Any]:
    style = STYLES.get(key) or (STYLES.get(sol.name) if sol is not None else None)
    return dict(style) if style else {"label": key}


def new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


def shade_outages(ax: Axes, outages: Sequence[tuple[float, float]], label: bool = True) -> None:
    for i, (a, b) in enumerate(outages):
        ax.axvspan(a, b, color="0.6", alpha=0.25, lw=0, label="GNSS outage" if (label and i == 0) else None)


def horizontal_sigma(sol: Solution) -> NDArray:
    """Horizontal 1-sigma radius ``sqrt(P_EE + P_NN)`` of a solution's covariance, m."""
    if sol.cov_enu is None:
        raise ValueError(f"solution {sol.name!r} has no covariance")
    return np.sqrt(sol.cov_enu[:, 0, 0] + sol.cov_enu[:, 1, 1])


def rms_after(sol: Solution, after: float, cols: slice | int = slice(0, 2)) -> float:
    sel = sol.t >= after
    if not np.any(sel):
        return float("nan")
    e = sol.error_enu[sel][:, cols]
    e2 = np.sum(e**2, axis=1) if e.ndim == 2 else e**2
    return float(np.sqrt(np.mean(e2)))


def metres_text(x: float) -> str:
    """A distance for a label: ``2.68 m``, ``370 m``, ``17.6 km``."""
    if not np.isfinite(x):
        return "n/a"
    if abs(x) >= 1000.0:
        return f"{x / 1000.0:.1f} km"
    return f"{x:.0f} m" if abs(x) >= 100.0 else f"{x:.2f} m"


def in_outages(t: NDArray, outages: Sequence[tuple[float, float]]) -> NDArray:
    mask = np.zeros(len(t), dtype=bool)
    for a, b in outages:
        mask |= (t >= a) & (t <= b)
    return mask


# ------------------------------------------------------------------------------------------------
# Trajectories
# ------------------------------------------------------------------------------------------------
def figure_extent(points: Sequence[NDArray], margin: float, min_pad: float) -> tuple[NDArray, NDArray]:
    pts = np.concatenate([p for p in points if len(p)])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = margin * max(float(np.max(hi - lo)), 1.0) + min_pad
    return lo - pad, hi + pad


def fit_ratio(lo: NDArray, hi: NDArray, ratio: float) -> tuple[NDArray, NDArray]:
    """Widen the shorter side of a box about its centre so that ``width / height == ratio``."""
    c, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    if half[0] < ratio * half[1]:
        half[0] = ratio * half[1]
    else:
        half[1] = half[0] / ratio
    return c - half, c + half


def horizontal_of(sol: Solution) -> NDArray:
    return np.hypot(sol.error_enu[:, 0], sol.error_enu[:, 1])


def rms_of(x: NDArray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")
