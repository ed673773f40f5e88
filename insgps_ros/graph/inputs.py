"""Screening of sensor input, shared by the components: what real drivers and bags deliver.

* IMU samples: NaN/inf values, duplicate and backward stamps are dropped; a
  backward jump of more than ``loop_threshold`` seconds is a loop (``ros2 bag
  play --loop``, a restarted driver) and tells the component to start over;
  gaps longer than ``gap_warning`` are bridged (the next sample's mean rate
  covers the gap) and reported.
* GNSS fixes: NO_FIX and UNKNOWN status (UNKNOWN is Jazzy's default), NaN or
  zero latitude/longitude, and non-finite or negative covariances are rejected
  with a reason.
* Mounting: the IMU frame is rotated into the vessel's body frame
  (``imu.mounting_rpy``: roll, pitch, yaw of the IMU in ``base_link``, deg).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.history import Rows
from insgps_ros.graph.types import (
    COVARIANCE_TYPE_UNKNOWN,
    STATUS_FIX,
    GnssFix,
    ImuSample,
    SampleArrays,
)
from insgps_ros.nav.rotation import dcm_to_quat, euler_to_dcm, quat_to_dcm

OK, INVALID, DUPLICATE, BACKWARD, LOOP = "ok", "invalid", "duplicate", "backward", "loop"


@dataclass
class ImuGate:
    """Classifies IMU samples in arrival order.

    Parameters
    ----------
    loop_threshold : float
        A stamp this much (s) before the last one starts over.
    gap_warning : float
        Gaps longer than this (s) are counted and reported.
    """

    loop_threshold: float = 2.0
    gap_warning: float = 0.5
    last_t: float = -math.inf
    counts: dict[str, int] = field(default_factory=lambda: {INVALID: 0, DUPLICATE: 0, BACKWARD: 0, LOOP: 0})
    gaps: int = 0
    last_gap: float = 0.0
    #: Samples missing between accepted ones (from the stamps: lost by a queue, a driver, a bag).
    missing: int = 0
    #: Running estimate of the sample interval, s (NaN until two samples).
    interval: float = math.nan
    _late_run: int = 0

    def check(self, s: ImuSample) -> str:
        """``ok``, ``invalid``, ``duplicate``, ``backward`` or ``loop`` for sample ``s``."""
        if not (math.isfinite(s.t) and all(map(math.isfinite, (*s.f_ib_b.tolist(), *s.w_ib_b.tolist())))):
            verdict = INVALID
        elif s.t < self.last_t - self.loop_threshold:
            verdict = LOOP
        elif s.t <= self.last_t + 1e-9:
            verdict = DUPLICATE if abs(s.t - self.last_t) <= 1e-9 else BACKWARD
        else:
            if math.isfinite(self.last_t):
                dt = s.t - self.last_t
                self._count_missing(dt)
                if dt > self.gap_warning:
                    self.gaps += 1
                    self.last_gap = dt
            self.last_t = s.t
            return OK
        self.counts[verdict] += 1
        if verdict == LOOP:
            self.last_t = s.t
        return verdict

    def check_run(self, t: NDArray, finite: NDArray) -> int:
        """:meth:`check` of samples in arrival order while each is ``ok`` and opens no gap: how many are.

        The samples a vectorised screen finds plain (finite, each newer than
        the one before by more than 1 ns, no interval beyond ``gap_warning``)
        are accepted as :meth:`check` accepts them, without a call per sample;
        the first one that is not is left to :meth:`check`.

        Parameters
        ----------
        t : ndarray, shape (N,)
            Stamps, s.
        finite : ndarray of bool, shape (N,)
            True where the sample's values are all finite.

        Returns
        -------
        int
            The number of leading samples accepted (``ok``, no gap counted).
        """
        n = len(t)
        if n == 0:
            return 0
        prev = np.empty(n)
        prev[0] = self.last_t
        prev[1:] = t[:-1]
        dt = t - prev
        bad = ~np.asarray(finite, bool) | ~(t > prev + 1e-9)
        if math.isfinite(self.last_t):
            bad |= dt > self.gap_warning
        else:
            bad[1:] |= dt[1:] > self.gap_warning
        stop = np.flatnonzero(bad)
        k = int(stop[0]) if len(stop) else n
        if k == 0:
            return 0
        first = 0 if math.isfinite(self.last_t) else 1
        self._count_missing_many(dt[first:k].tolist())
        self.last_t = float(t[k - 1])
        return k

    def _count_missing(self, dt: float) -> None:
        """:meth:`_count_missing_many` of one interval."""
        self._count_missing_many((dt,))

    def _count_missing_many(self, dts: Sequence[float]) -> None:
        """Count the samples intervals of ``dts`` s (in order) lack, and track the nominal interval.

        The interval estimate follows intervals within half and one and a half
        of it (driver jitter); a longer one lacks ``round(dt / interval) - 1``
        samples. A rate that changes for good (20 long intervals in a row, or a
        short one) resets the estimate.
        """
        est, late, missing = self.interval, self._late_run, self.missing
        for dt in dts:
            if not est > 0.0 or dt < 0.5 * est:
                est, late = dt, 0
            elif dt < 1.5 * est:
                est, late = est + 0.01 * (dt - est), 0
            else:
                missing += round(dt / est) - 1
                late += 1
                if late >= 20:
                    est, late = dt, 0
        self.interval, self._late_run, self.missing = est, late, missing


def fix_problem(fix: GnssFix) -> str | None:
    """Why a fix cannot be used, or None if it can."""
    if fix.status < STATUS_FIX:
        return "no fix (status NO_FIX or UNKNOWN)"
    if not (math.isfinite(fix.lat_rad) and math.isfinite(fix.lon_rad) and math.isfinite(fix.alt_m)):
        return "NaN position"
    if fix.lat_rad == 0.0 and fix.lon_rad == 0.0:
        return "zero latitude and longitude"
    if abs(fix.lat_rad) > math.pi / 2.0:
        return "latitude out of range"
    if fix.cov_type != COVARIANCE_TYPE_UNKNOWN:
        d = np.diag(np.asarray(fix.cov_enu, float))
        if not np.all(np.isfinite(d)) or np.any(d < 0.0):
            return "invalid covariance"
    return None


@dataclass(frozen=True)
class Mounting:
    """Rotation of the IMU frame into the body frame (``C_imu_b``), from roll, pitch, yaw in deg."""

    C_imu_b: NDArray

    @classmethod
    def from_rpy_deg(cls, rpy: list[float] | tuple[float, ...]) -> Mounting:
        """``imu.mounting_rpy``: the IMU's roll, pitch, yaw in the body frame, deg (REP-103)."""
        r, p, y = (math.radians(float(a)) for a in rpy)
        return cls(euler_to_dcm(r, p, y))

    @cached_property
    def identity(self) -> bool:
        """True if the IMU axes are the body axes."""
        return bool(np.allclose(self.C_imu_b, np.eye(3), atol=1e-12))

    def apply_block(
        self, samples: Sequence[ImuSample], arrays: SampleArrays
    ) -> tuple[Sequence[ImuSample], SampleArrays]:
        """:meth:`apply` of many samples: the arrays rotated at once, the samples rotated on access."""
        if self.identity:
            return samples, arrays
        C = self.C_imu_b
        rotated = SampleArrays(arrays.t, arrays.f @ C.T, arrays.w @ C.T, arrays.finite)
        return Rows(self.apply, samples), rotated

    def apply(self, s: ImuSample) -> ImuSample:
        """The sample resolved in the body frame (and its orientation, if any, of the body)."""
        if self.identity:
            return s
        C = self.C_imu_b
        q = None
        if s.orientation_xyzw is not None:
            # orientation of the IMU in the world -> of the body: C_b_w = C_imu_w C_b_imu.
            q = dcm_to_quat(quat_to_dcm(s.orientation_xyzw) @ C.T)
        return ImuSample(s.t, C @ s.f_ib_b, C @ s.w_ib_b, q, s.frame_id)


@dataclass
class StampSkew:
    """Sensor stamps against the host's clock at arrival: one warning when they are far apart.

    Staleness is measured on arrival, so a skew does not disturb the filter; but
    it usually means a bag played without ``--clock`` (stamps of the recording
    day) or a driver stamping in another time base (GPS time is 18 s ahead of
    UTC), which a user wants to know once.

    Parameters
    ----------
    limit : float
        Skew that is reported, s.
    """

    limit: float = 5.0
    warned: bool = False

    def check(self, topic: str, stamp: float, arrival: float) -> str | None:
        """The warning line for a ``topic`` message stamped ``stamp`` arriving at ``arrival`` (s), once."""
        skew = stamp - arrival
        if self.warned or abs(skew) <= self.limit:
            return None
        self.warned = True
        return (
            f"{topic} stamps are {skew:+.1f} s from the node clock: play bags with --clock and "
            "use_sim_time, or check the driver's time base (diagnostics use arrival times)"
        )
