"""Figures of a run: trajectories, position errors with the filter's bounds, Monte Carlo NEES.

All figures are drawn on a bare :class:`matplotlib.figure.Figure` with the Agg
canvas: no pyplot, no display, no global state, so they can be made from any
thread or a headless machine. Positions and errors are the ones of
:class:`insgps_ros.analysis.Solution`: local ENU at the start point, m; time s.

Solutions are passed as a mapping whose keys pick the style: ``ins`` (INS
alone), ``gnss`` (GNSS alone) and ``fused`` (INS+GNSS), as in the paper's
figures (truth blue, INS green, GPS black dots, INS+GPS red). Other keys are
drawn with the default colour cycle.

Modules, one per figure family: :mod:`.trajectory`, :mod:`.errors`,
:mod:`.consistency`, :mod:`.smoothing`; :mod:`.bag` reads an output bag and
writes the report (:func:`report_bag`); :mod:`.style` holds what they share.
"""

from insgps_ros.report.bag import BagSolutions, against_fixes, report_bag, solutions_from_bag
from insgps_ros.report.consistency import nees_band, plot_nees
from insgps_ros.report.errors import plot_errors
from insgps_ros.report.smoothing import plot_smoothing, smoothing_comparison
from insgps_ros.report.style import STYLES, horizontal_sigma
from insgps_ros.report.trajectory import clipped_note, plot_trajectories

__all__ = [
    "STYLES",
    "BagSolutions",
    "against_fixes",
    "clipped_note",
    "horizontal_sigma",
    "nees_band",
    "plot_errors",
    "plot_nees",
    "plot_smoothing",
    "plot_trajectories",
    "report_bag",
    "smoothing_comparison",
    "solutions_from_bag",
]
