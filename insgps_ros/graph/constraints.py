"""When the fusion applies the motion constraints, and which (``constraints.*`` parameters).

The measurements are :mod:`insgps_ros.nav.constraints`'; this module decides,
from the IMU stream alone, when each applies: at most once per
``1 / constraints.rate`` s, on a fixed grid of stamps (so that the block and the
per-sample paths, live and offline, fuse them at the same instants), the
zero-velocity and zero-rate updates while the rest detector says the platform
is still and the filter's own speed is below ``constraints.rest_max_speed`` (an
IMU cannot tell rest from a steady cruise), else the non-holonomic constraint
while the platform moves forward or backward faster than ``constraints.min_speed``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.params import Value
from insgps_ros.nav.constraints import (
    StationaryDetector,
    nonholonomic_measurement,
    zero_rate_measurement,
    zero_velocity_measurement,
)
from insgps_ros.nav.earth import C_e_n, ecef_to_geodetic
from insgps_ros.nav.strapdown import NavState

#: Stamps this close count as the same instant, s.
_TOLERANCE = 1e-6


@dataclass(frozen=True)
class ConstraintMeasurement:
    """One constraint to fuse: its name (``nonholonomic``, ``zero_velocity``, ``zero_rate``), z, H, R."""

    kind: str
    z: NDArray
    H: NDArray
    R: NDArray


class MotionConstraints:
    """The motion constraints of a parameter set (:data:`enabled` False: none configured).

    Parameters
    ----------
    values : dict
        Validated parameters (:func:`insgps_ros.graph.params.load_params`).
    """

    def __init__(self, values: dict[str, Value]) -> None:
        self.nonholonomic = bool(values["constraints.nonholonomic"])
        self.zero_velocity = bool(values["constraints.zero_velocity"])
        self.enabled = self.nonholonomic or self.zero_velocity
        self.rate = float(values["constraints.rate"])
        self.lever_arm = np.asarray(values["constraints.lever_arm"], float)
        self.min_speed = float(values["constraints.min_speed"])
        self.rest_max_speed = float(values["constraints.rest_max_speed"])
        sigmas = (float(values["constraints.lateral_sigma"]), float(values["constraints.vertical_sigma"]))
        self.R_nhc = np.diag(np.square(sigmas))
        self.R_zupt = float(values["constraints.zero_velocity_sigma"]) ** 2 * np.eye(3)
        self.R_zaru = float(values["constraints.zero_rate_sigma"]) ** 2 * np.eye(3)
        self.detector = StationaryDetector(
            float(values["constraints.rest_window"]),
            float(values["constraints.rest_accel_std"]),
            float(values["constraints.rest_rate"]),
        )
        self.current_time = float(values["constraints.current_time"])
        #: Water current (ECEF, horizontal, m/s) the non-holonomic constraint takes out of the
        #: velocity over ground: zero, or the one seen while GNSS is fused (``constraints.current_time``).
        self.current_e = np.zeros(3)
        # Its least-squares estimate, East and North: information and its right-hand side (_track_current).
        self._current_A = np.zeros((2, 2))
        self._current_b = np.zeros(2)
        #: Stamp of the next update, s (the first sample at or after it brings it).
        self.next_t = -math.inf

    def add(self, t: float, f_ib_b: NDArray, w_ib_b: NDArray) -> None:
        """One IMU sample, body frame (raw: the detector compares it with itself)."""
        if self.zero_velocity:
            self.detector.add(t, f_ib_b, w_ib_b)

    def add_many(self, t: NDArray, f_ib_b: NDArray, w_ib_b: NDArray) -> None:
        """:meth:`add` of a block of samples."""
        if self.zero_velocity:
            for k in range(len(t)):
                self.detector.add(float(t[k]), f_ib_b[k], w_ib_b[k])

    def due(self, t: float) -> bool:
        """True if the sample stamped ``t`` brings an update."""
        return self.enabled and t >= self.next_t - _TOLERANCE

    def first_due(self, t: NDArray) -> int | None:
        """Index of the first stamp of ``t`` that brings an update, or None."""
        if not self.enabled:
            return None
        k = int(np.searchsorted(t, self.next_t - _TOLERANCE))
        return k if k < len(t) else None

    def _track_current(self, nav: NavState) -> None:
        """Least-squares water current from the GNSS-aided velocity across the keel, forgetting over
        ``constraints.current_time``.

        A vessel's velocity over ground is its speed through the water along the keel plus an
        earth-fixed current ``c`` (its leeway is small): across the keel, ``v . y_k = c . y_k``
        with ``y_k`` the horizontal port axis. Each update adds that equation, the older ones
        weighted down by ``exp(-dt / T)``; the turns make both components observable (on a straight
        leg only the one across the track is, and a weak prior of no current, 1 m/s, holds the other).
        """
        lat, lon, _ = ecef_to_geodetic(nav.r_e)
        C = C_e_n(float(lat), float(lon))
        y = (C @ nav.C_b_e[:, 1])[:2]
        norm = math.sqrt(float(y @ y))
        if norm < 0.5:  # (heeled over beyond 60 deg: no horizontal port axis)
            return
        y /= norm
        across = float(y @ (C @ nav.v_e)[:2])
        keep = math.exp(-1.0 / (self.rate * self.current_time))
        self._current_A = keep * self._current_A + np.outer(y, y)
        self._current_b = keep * self._current_b + y * across
        prior = 1.0 / (self.rate * self.current_time)  # (about one look's worth of "no current", 1 m/s)
        c_en = np.linalg.solve(self._current_A + prior * np.eye(2), self._current_b)
        self.current_e = C.T @ np.array([c_en[0], c_en[1], 0.0])

    def at_rest(self, nav: NavState) -> bool:
        """True if the zero updates apply: the IMU still and the filter's speed below the limit."""
        speed = math.sqrt(float(nav.v_e @ nav.v_e))
        return self.zero_velocity and speed <= self.rest_max_speed and self.detector.stationary

    def measurements(
        self,
        nav: NavState,
        w_ib_b: NDArray,
        compensate: Callable[[NDArray], NDArray],
        gnss_fused: bool = False,
    ) -> list[ConstraintMeasurement]:
        """The constraints to fuse at ``nav`` (call when :meth:`due`); schedules the next update.

        Parameters
        ----------
        nav : NavState
            The newest INS state.
        w_ib_b : ndarray, shape (3,)
            Its bias-corrected angular rate, rad/s.
        compensate : callable
            Raw body-frame rate -> bias-corrected (for the rest window's mean rate).
        gnss_fused : bool
            Fixes are being fused (no outage): the drift follows the solution.
        """
        self.next_t = (math.floor(nav.t * self.rate + _TOLERANCE) + 1.0) / self.rate
        if self.at_rest(nav):
            z_v, H_v = zero_velocity_measurement(nav)
            z_w, H_w = zero_rate_measurement(nav, compensate(self.detector.mean_rate()))
            return [
                ConstraintMeasurement("zero_velocity", z_v, H_v, self.R_zupt),
                ConstraintMeasurement("zero_rate", z_w, H_w, self.R_zaru),
            ]
        if self.nonholonomic and abs(float(nav.C_b_e[:, 0] @ nav.v_e)) >= self.min_speed:
            if self.current_time > 0.0 and gnss_fused:
                # A vessel in a current: while GNSS is fused the current is what the solution moves
                # beside the keel, and the constraint waits for an outage (fused beside the fixes it
                # would turn the heading to put the current along the keel).
                self._track_current(nav)
                return []
            through_water = NavState(nav.t, nav.r_e, nav.v_e - self.current_e, nav.C_b_e)
            z, H = nonholonomic_measurement(through_water, w_ib_b, self.lever_arm)
            return [ConstraintMeasurement("nonholonomic", z, H, self.R_nhc)]
        return []
