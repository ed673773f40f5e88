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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.history import Rows
from insgps_ros.graph.plausibility import ALTITUDE_RANGE, Limits, covariance_problem, quaternion_problem
from insgps_ros.graph.types import (
    COVARIANCE_TYPE_KNOWN,
    COVARIANCE_TYPE_UNKNOWN,
    STATUS_FIX,
    GnssFix,
    ImuSample,
    SampleArrays,
)
from insgps_ros.nav.rotation import dcm_to_quat, euler_to_dcm, quat_to_dcm

OK, INVALID, DUPLICATE, BACKWARD, LOOP = "ok", "invalid", "duplicate", "backward", "loop"
#: Verdicts of :meth:`ImuGate.check` besides those: a value beyond the sensor's range or the
#: platform's acceleration; a stamp far from its neighbours (dropped); a sample held until the next
#: ones tell whether the stamps jumped; and the release of the held samples (:meth:`ImuGate.take_released`).
RANGE, FAR, HELD, RELEASE = "out_of_range", "far_stamp", "held", "release"
#: A jump of the stamps by ``imu.loop_threshold`` or more (a looped bag, a restarted driver) is believed
#: once this many samples in a row agree with each other over at least :data:`JUMP_SPAN` seconds.
JUMP_SAMPLES = 5
JUMP_SPAN = 0.5
#: A jump forward longer than this (s) is no gap to bridge: once believed, the filter starts over.
MAX_BRIDGE = 30.0


@dataclass
class ImuGate:
    """Classifies IMU samples in arrival order.

    Parameters
    ----------
    loop_threshold : float
        A stamp this much (s) before the last one starts over (once the stamps
        after it agree, with ``confirm``).
    gap_warning : float
        Gaps longer than this (s) are counted and reported.
    limits : Limits
        Measurement ranges and the platform's acceleration: samples beyond them
        are dropped (``out_of_range``).
    confirm : bool
        Believe a jump of the stamps only when the samples after it agree: a
        sample more than a few intervals (or ``gap_warning``) after the last one
        is held until the next sample (before it: a stamp far from its
        neighbours, dropped as ``far_stamp``; after it: a gap); a jump of
        ``loop_threshold`` or more, either way, needs :data:`JUMP_SAMPLES`
        samples in a row over :data:`JUMP_SPAN` s with none of the filter's
        time base between them (another publisher in another time base is so
        ignored: :attr:`other_base`). Held samples go on with
        :meth:`take_released` when :meth:`check` says ``release``.
    """

    loop_threshold: float = 2.0
    gap_warning: float = 0.5
    limits: Limits = field(default_factory=Limits)
    confirm: bool = False
    last_t: float = -math.inf
    counts: dict[str, int] = field(
        default_factory=lambda: {INVALID: 0, RANGE: 0, DUPLICATE: 0, BACKWARD: 0, LOOP: 0, FAR: 0}
    )
    gaps: int = 0
    last_gap: float = 0.0
    #: Samples missing between accepted ones (from the stamps: lost by a queue, a driver, a bag).
    missing: int = 0
    #: Running estimate of the sample interval, s (NaN until two samples).
    interval: float = math.nan
    #: The last sample dropped for its value, and why (``out_of_range``, ``invalid``).
    last_problem: str = ""
    #: Offset of the last run of stamps in another time base from the filter's, s, and how many
    #: samples of such runs were ignored (``confirm``).
    other_base: float = math.nan
    other_samples: int = 0
    #: The last accepted stamp before the last ``loop``, s.
    jump_from: float = math.nan
    _late_run: int = 0
    _far_offset: float = math.nan  # offset of the last far stamp dropped from the filter's time base, s
    _held: list[ImuSample] = field(default_factory=list)
    _released: list[tuple[ImuSample, str, int]] = field(default_factory=list)

    @classmethod
    def from_params(cls, values: Mapping[str, object]) -> ImuGate:
        """The gate of a node: ``imu.loop_threshold``, ``imu.gap_warning``, the limits, jumps confirmed."""
        return cls(
            float(values["imu.loop_threshold"]),  # type: ignore[arg-type]
            float(values["imu.gap_warning"]),  # type: ignore[arg-type]
            Limits.from_params(values),
            confirm=True,
        )

    def check(self, s: ImuSample) -> str:
        """The verdict on sample ``s``: ``ok``, ``loop`` (start over), ``release`` or ``held`` (``confirm``)
        to take it; ``invalid``, ``out_of_range``, ``duplicate``, ``backward`` or ``far_stamp`` to drop it."""
        if not math.isfinite(s.t):
            return self._drop(INVALID, "stamp not finite")
        problem = self.limits.imu_problem(s.f_ib_b, s.w_ib_b)
        if problem is not None:
            return self._drop(INVALID if problem == "not finite" else RANGE, problem)
        if not self.confirm:
            return self._plain(s)
        if self._held:
            return self._after_held(s)
        dt = s.t - self.last_t
        if math.isfinite(self.last_t) and not (-self.loop_threshold <= dt <= self._step()):
            self._held.append(s)
            return HELD
        return self._plain(s)

    def take_released(self) -> list[tuple[ImuSample, str, int]]:
        """After ``release``: the samples that go on, in order, as ``(sample, verdict, gaps_before)``.

        The verdicts are those :meth:`check` would have given them had the stamps
        after them been known (the first one ``loop``, or ``ok`` with its gap
        counted); ``gaps_before`` is :attr:`gaps` before it (the one that opened a
        gap has ``gaps_before < gaps``). The sample that released them is the last
        one, unless it is held in turn.
        """
        out, self._released = self._released, []
        return out

    def _drop(self, verdict: str, problem: str) -> str:
        self.counts[verdict] += 1
        self.last_problem = problem
        return verdict

    def _step(self) -> float:
        """The longest step forward taken without waiting for the next sample, s."""
        est = self.interval
        return min(2.5 * est, self.gap_warning) if est > 0.0 else self.gap_warning

    def _plain(self, s: ImuSample) -> str:
        """The verdict on a valid sample from its stamp alone (and the gate's state after it)."""
        if s.t < self.last_t - self.loop_threshold:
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
            self.jump_from, self.last_t = self.last_t, s.t
        return verdict

    def _after_held(self, s: ImuSample) -> str:
        """``check`` of a valid sample while samples are held."""
        held = self._held
        first, newest = held[0].t, held[-1].t
        if abs(first - self.last_t) < self.loop_threshold:  # a step forward: the next sample decides
            if s.t > newest + 1e-9:  # after it: a gap
                return self._release(s)
            if s.t > self.last_t + 1e-9:  # between the last stamp and it: it was a stamp far from both
                self._drop_held(other_base=False)
            return self._plain(s)
        if newest + 1e-9 < s.t <= newest + self.loop_threshold:  # the run after a jump goes on
            held.append(s)
            if len(held) >= JUMP_SAMPLES and s.t - first >= JUMP_SPAN:
                return self._release(None)
            return HELD
        self._drop_held(other_base=True)  # the filter's time base (or a third) came between: no jump
        return self.check(s)

    def _drop_held(self, other_base: bool) -> None:
        """Drop the held samples; far ones whose offset repeats the last such drop's are another time base."""
        held, self._held = self._held, []
        self.counts[FAR] += len(held)
        self.last_problem = "stamp far from its neighbours"
        if other_base:
            offset = held[0].t - self.last_t
            if abs(offset - self._far_offset) < self.loop_threshold or len(held) > 1:
                self.other_base = offset
                self.other_samples += len(held)
            self._far_offset = offset

    def _release(self, s: ImuSample | None) -> str:
        """The held samples go on (and ``s`` after them, if given): ``release``."""
        held, self._held = self._held, []
        released = []
        if held[0].t - self.last_t > MAX_BRIDGE:  # too long to bridge: start over
            self.counts[LOOP] += 1
            self.jump_from, self.last_t = self.last_t, held[0].t
            released.append((held.pop(0), LOOP, self.gaps))
        for h in held:
            gaps = self.gaps
            released.append((h, self._plain(h), gaps))
        if s is not None:
            gaps = self.gaps
            verdict = self.check(s)
            if verdict != HELD:
                released.append((s, verdict, gaps))
        self._released = released
        return RELEASE

    def check_run(
        self, t: NDArray, finite: NDArray, f: NDArray | None = None, w: NDArray | None = None
    ) -> int:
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
        f, w : ndarray, shape (N, 3), optional
            Specific force (m/s^2) and rate (rad/s), for the gate's limits (none without them).

        Returns
        -------
        int
            The number of leading samples accepted (``ok``, no gap counted).
        """
        n = len(t)
        if n == 0 or self._held:
            return 0
        prev = np.empty(n)
        prev[0] = self.last_t
        prev[1:] = t[:-1]
        dt = t - prev
        bad = ~np.asarray(finite, bool) | ~(t > prev + 1e-9)
        if f is not None and w is not None:
            bad |= ~self.limits.imu_mask(f, w)
        step = min(self._step(), self.gap_warning) if self.confirm else self.gap_warning
        if math.isfinite(self.last_t):
            bad |= dt > step
        else:
            bad[1:] |= dt[1:] > step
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
    if fix.status > 2:
        return f"unknown status {fix.status}"
    if not math.isfinite(fix.t):
        return "stamp not finite"
    if not (math.isfinite(fix.lat_rad) and math.isfinite(fix.lon_rad) and math.isfinite(fix.alt_m)):
        return "NaN position"
    if fix.lat_rad == 0.0 and fix.lon_rad == 0.0:
        return "zero latitude and longitude"
    if abs(fix.lat_rad) > math.pi / 2.0:
        return "latitude out of range"
    if abs(fix.lon_rad) > math.pi:
        return "longitude out of range"
    if not ALTITUDE_RANGE[0] <= fix.alt_m <= ALTITUDE_RANGE[1]:
        return f"altitude {fix.alt_m:.3g} m out of range"
    if not 0 <= fix.service <= 0xFFFF:
        return f"service {fix.service} out of range"
    if not 0 <= fix.cov_type <= COVARIANCE_TYPE_KNOWN:
        return f"unknown covariance type {fix.cov_type}"
    if fix.cov_type != COVARIANCE_TYPE_UNKNOWN:
        cov = np.asarray(fix.cov_enu, float).reshape(3, 3)
        # The filter takes the diagonal only, unless the type is KNOWN.
        problem = covariance_problem(cov if fix.cov_type == COVARIANCE_TYPE_KNOWN else np.diag(np.diag(cov)))
        if problem is not None:
            return f"invalid covariance ({problem})"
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
        """The sample resolved in the body frame (and its orientation, if any, of the body).

        An orientation that is not a unit quaternion is taken as none.
        """
        if s.orientation_xyzw is not None and quaternion_problem(s.orientation_xyzw) is not None:
            s = ImuSample(s.t, s.f_ib_b, s.w_ib_b, None, s.frame_id)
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
